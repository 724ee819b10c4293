// One prompt through the compile-time variants of fcm/model.hpp, with their timings. Each variant needs a
// run directory trained for it (representation and flow block are properties of the weights; the solver is
// only the sampler's), so pass the directories you have; variants without one are skipped.
//   variants [--hybrid-orbit DIR] [--hybrid-nova DIR] [--latent-orbit DIR] [--token-orbit DIR]
//            [--text "..."] [--frames N] [--seed K]
// The hybrid-orbit directory also runs the four ODE solvers (Euler = the paper's, Heun, midpoint, RK4).
#include "fcm/model.hpp"

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <map>
#include <string>

namespace {

template <class M>
void run(const char* name, const std::string& dir, const std::string& text, fcm::Index frames, std::uint64_t seed) {
  try {
    const M model = M::load(dir);
    const fcm::Generated g = model.generate(text, std::min(frames, model.max_frames()), seed);
    const double travel = (g.joints.row(g.joints.rows() - 1).head(3) - g.joints.row(0).head(3)).norm();
    std::printf("%-16s %-40s text %7.4f s  sampling %7.4f s  decoding %7.4f s  root travel %.2f m\n", name,
                M::generator_name().c_str(), g.seconds.text, g.seconds.sampling, g.seconds.decoding, travel);
  } catch (const std::exception& e) {
    std::printf("%-16s failed: %s\n", name, e.what());
  }
}

}  // namespace

int main(int argc, char** argv) {
  std::map<std::string, std::string> opt = {{"--text", "a person walks forward, then turns left"}, {"--frames", "120"},
                                            {"--seed", "0"}};
  for (int i = 1; i + 1 < argc; i += 2) opt[argv[i]] = argv[i + 1];
  const std::string text = opt["--text"];
  const fcm::Index frames = std::atol(opt["--frames"].c_str());
  const std::uint64_t seed = std::strtoull(opt["--seed"].c_str(), nullptr, 10);
  const auto dir = [&](const char* key) { return opt.count(key) ? opt[key] : std::string(); };
  std::printf("\"%s\", %ld frames, seed %llu\n", text.c_str(), static_cast<long>(frames),
              static_cast<unsigned long long>(seed));
  int ran = 0;
  if (const std::string d = dir("--hybrid-orbit"); !d.empty()) {
    run<fcm::PaperOrbit>("PaperOrbit", d, text, frames, seed);
    run<fcm::OrbitHeun>("OrbitHeun", d, text, frames, seed);
    run<fcm::OrbitMidpoint>("OrbitMidpoint", d, text, frames, seed);
    run<fcm::OrbitRK4>("OrbitRK4", d, text, frames, seed);
    ++ran;
  }
  if (const std::string d = dir("--hybrid-nova"); !d.empty()) run<fcm::PaperNova>("PaperNova", d, text, frames, seed), ++ran;
  if (const std::string d = dir("--latent-orbit"); !d.empty())
    run<fcm::LatentOnlyOrbit>("LatentOnlyOrbit", d, text, frames, seed), ++ran;
  if (const std::string d = dir("--token-orbit"); !d.empty())
    run<fcm::TokenOnlyOrbit>("TokenOnlyOrbit", d, text, frames, seed), ++ran;
  if (ran == 0) std::printf("no run directory given: pass --hybrid-orbit DIR and/or the others\n");
  return 0;
}
