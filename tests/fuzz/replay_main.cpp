// fcm_fuzz_replay TARGET PATH...: runs every file (a directory: every file in it, sorted) through the named fuzz
// target once, as libFuzzer would on a crash reproducer. ctest replays the kept corpora with it, so a fixed
// crash stays fixed in every build, with or without clang. Exit 0: every input handled; a bug aborts.
#include "targets.hpp"

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

int main(int argc, char** argv) {
  namespace fs = std::filesystem;
  if (argc < 3) {
    std::fprintf(stderr, "usage: %s TARGET PATH...\ntargets:", argv[0]);
    for (const auto& t : fcm_fuzz::kTargets) std::fprintf(stderr, " %s", t.name);
    std::fprintf(stderr, "\n");
    return 2;
  }
  const auto* target = std::find_if(std::begin(fcm_fuzz::kTargets), std::end(fcm_fuzz::kTargets),
                                    [&](const auto& t) { return std::strcmp(t.name, argv[1]) == 0; });
  if (target == std::end(fcm_fuzz::kTargets)) {
    std::fprintf(stderr, "%s: unknown target '%s'\n", argv[0], argv[1]);
    return 2;
  }
  std::vector<fs::path> inputs;
  for (int i = 2; i < argc; ++i) {
    const fs::path p(argv[i]);
    if (fs::is_directory(p)) {
      for (const auto& e : fs::directory_iterator(p))
        if (e.is_regular_file()) inputs.push_back(e.path());
    } else if (fs::is_regular_file(p)) {
      inputs.push_back(p);
    } else {
      std::fprintf(stderr, "%s: '%s' is neither a file nor a directory\n", argv[0], argv[i]);
      return 2;
    }
  }
  std::sort(inputs.begin(), inputs.end());
  if (inputs.empty()) {
    std::fprintf(stderr, "%s: no inputs for target '%s'\n", argv[0], argv[1]);
    return 2;
  }
  for (const auto& p : inputs) {
    std::ifstream in(p, std::ios::binary);
    const std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    if (!in.good() && !in.eof()) {
      std::fprintf(stderr, "%s: cannot read '%s'\n", argv[0], p.c_str());
      return 2;
    }
    target->run(bytes);
  }
  std::printf("%s: %zu inputs handled\n", argv[1], inputs.size());
  return 0;
}
