// flowcomotion prepare-dataset --preset {bandai|generic} --source DIR [--captions FILE] --out DIR [--variants N]
//                              [--max-clips N] [--skeleton NAME] [--min-frames N] [--max-frames N]
//
// Writes a HumanML3D-format folder (new_joints/, new_joint_vecs/, texts/, Mean.npy, Std.npy, train/val/test/
// all.txt) from BVH clips with captions (fcm/data/prepare.hpp): the Bandai-Namco root with generated captions
// and its split by take, or a folder of BVH files with a captions JSON file. Prints how many clips were
// written per split and how many were filtered, and why.
#include "common.hpp"

#include "fcm/data/prepare.hpp"
#include "fcm/motion/bvh_map.hpp"

#include <iostream>

namespace fcm_cli {
namespace {

struct PrepareArgs {
  std::string preset, source, captions, out;
  std::string skeleton = "bandai";
  std::uint64_t variants = 3;
  size_t max_clips = 0;
  Index min_frames = 40, max_frames = 0;
};

void run_prepare(const PrepareArgs& a) {
  if (!fs::is_directory(a.source)) throw UsageError("--source " + a.source + ": not a directory");
  if (a.preset == "generic" && a.captions.empty()) throw UsageError("--preset generic needs --captions FILE (a JSON file)");
  if (a.preset == "bandai" && !a.captions.empty()) throw UsageError("--captions applies to --preset generic only (bandai captions are generated)");
  if (a.preset == "bandai" && a.skeleton != "bandai") throw UsageError("--skeleton applies to --preset generic only");
  if (a.max_frames > 0 && a.max_frames < a.min_frames) throw UsageError("--max-frames must be 0 or >= --min-frames");
  const fs::path out = a.out;
  if (fs::exists(out) && !fs::is_directory(out)) throw UsageError("--out " + a.out + ": exists and is not a directory");
  std::vector<fcm::data::PrepareClip> clips = a.preset == "bandai"
                                                  ? fcm::data::bandai_prepare_clips(a.source, a.variants, a.max_clips)
                                                  : fcm::data::generic_prepare_clips(a.source, a.captions, a.max_clips);
  if (clips.empty()) throw fcm::FormatError("--source " + a.source + ": no .bvh clips found");
  fcm::data::PrepareConfig cfg;
  cfg.min_frames = a.min_frames;
  cfg.max_frames = a.max_frames;
  const fcm::motion::JointMap map = fcm::motion::joint_map_preset(a.skeleton);
  size_t done = 0;
  cfg.features = [&](const fs::path& p) {
    if (++done % 50 == 0) std::cerr << "flowcomotion: processed " << done << "/" << clips.size() << " clips" << std::endl;
    return fcm::data::bvh_clip_features(p, map);
  };
  std::cerr << "flowcomotion: preparing " << clips.size() << " clips into " << out.string() << std::endl;
  const fcm::data::PrepareReport r = fcm::data::write_humanml3d_folder(std::move(clips), out, cfg);
  for (const std::string& f : r.filtered) std::cerr << "flowcomotion: filtered " << f << std::endl;
  std::cout << "prepare-dataset: wrote " << r.written << " clips to " << out.string() << " (train " << r.split_sizes.at("train")
            << ", val " << r.split_sizes.at("val") << ", test " << r.split_sizes.at("test") << "); filtered " << r.filtered_count()
            << " (" << r.too_short << " too short, " << r.too_long << " too long, " << r.no_captions << " without captions)";
  if (r.over_loader_limit > 0)
    std::cout << "; " << r.over_loader_limit << " written clips have >= 200 frames, which HumanML3D's loader filter drops";
  std::cout << std::endl;
}

}  // namespace

void add_prepare_dataset(CLI::App& app) {
  auto a = std::make_shared<PrepareArgs>();
  CLI::App* cmd = app.add_subcommand("prepare-dataset", "write a HumanML3D-format dataset folder from BVH clips with captions");
  cmd->add_option("--preset", a->preset, "bandai: a Bandai-Namco root with generated captions; generic: a BVH folder + --captions JSON")
      ->required()
      ->check(CLI::IsMember({"bandai", "generic"}));
  cmd->add_option("--source", a->source, "the Bandai-Namco root (dataset-1/, dataset-2/) or the folder of .bvh files")->required();
  cmd->add_option("--captions", a->captions, "generic: JSON mapping clip name -> list of captions (docs/evaluator.md)");
  cmd->add_option("--out", a->out, "output folder (created)")->required();
  cmd->add_option("--variants", a->variants, "bandai: generated captions per clip (default 3)")->check(CLI::Range(1, 64));
  cmd->add_option("--max-clips", a->max_clips, "only the first N clips, in name order")->check(CLI::PositiveNumber);
  cmd->add_option("--skeleton", a->skeleton, "generic: skeleton preset of the BVH files (default bandai)")
      ->check(CLI::IsMember({"bandai", "cmu", "smpl22"}));
  cmd->add_option("--min-frames", a->min_frames, "filter clips with fewer feature frames at 20 fps (default 40)")->check(CLI::PositiveNumber);
  cmd->add_option("--max-frames", a->max_frames, "filter clips with more feature frames (default 0: no limit)")->check(CLI::NonNegativeNumber);
  cmd->callback([a] { run_prepare(*a); });
}

}  // namespace fcm_cli
