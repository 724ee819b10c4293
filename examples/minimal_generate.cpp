// The smallest text-to-motion program: load a trained run directory, generate six seconds, write a BVH.
//   minimal_generate MODEL_DIR ["a person walks forward, then turns left"] [out.bvh]
#include "fcm/model.hpp"
#include "fcm/motion/bvh_export.hpp"

#include <algorithm>
#include <iostream>
#include <string>

int main(int argc, char** argv) {
  if (argc < 2) {
    std::cerr << "usage: minimal_generate MODEL_DIR [TEXT] [OUT.bvh]\n";
    return 2;
  }
  try {
    const fcm::PaperOrbit model = fcm::PaperOrbit::load(argv[1]);
    const std::string text = argc > 2 ? argv[2] : "a person walks forward, then turns left";
    const fcm::Generated g = model.generate(text, std::min<fcm::Index>(120, model.max_frames()), /*seed=*/0);
    fcm::write_file_atomically(argc > 3 ? argv[3] : "motion.bvh", fcm::motion::format_smpl22_bvh(g.joints));
    std::cout << g.frames << " frames in " << g.seconds.total() << " s\n";
  } catch (const std::exception& e) {
    std::cerr << "minimal_generate: " << e.what() << "\n";
    return 1;
  }
}
