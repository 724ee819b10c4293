// Where tests find the shared data (real motion capture, HumanML3D statistics) and the golden reference
// outputs. Never baked into library code: the environment (FCM_DATA_DIR, FCM_GOLDEN_DIR) wins, then the
// directories CMake was configured with (-DFCM_DATA_DIR=..., -DFCM_GOLDEN_DIR=..., default ../shared/*).
// A test that needs data it cannot find fails with a message saying how to provide it; it never skips.
#pragma once

#include <cstdlib>
#include <filesystem>
#include <stdexcept>
#include <string>

namespace fcm::test {

inline std::filesystem::path configured_dir(const char* env, const char* fallback, const char* what) {
  const char* v = std::getenv(env);
  std::filesystem::path p = (v && *v) ? std::filesystem::path(v) : std::filesystem::path(fallback);
  if (p.empty() || !std::filesystem::is_directory(p))
    throw std::runtime_error(std::string(what) + " directory '" + p.string() + "' not found: set " + env +
                             " or configure with -D" + env + "=DIR (scripts/fetch-data.sh obtains the data)");
  return p;
}

#ifndef FCM_TEST_DATA_DIR
#define FCM_TEST_DATA_DIR ""
#endif
#ifndef FCM_TEST_GOLDEN_DIR
#define FCM_TEST_GOLDEN_DIR ""
#endif

// ../shared/data: bandai/, cmu/, humanml3d/, sentencepiece/
inline std::filesystem::path data_dir() { return configured_dir("FCM_DATA_DIR", FCM_TEST_DATA_DIR, "data"); }
// ../shared/golden: humanml3d/
inline std::filesystem::path golden_dir() { return configured_dir("FCM_GOLDEN_DIR", FCM_TEST_GOLDEN_DIR, "golden"); }

}  // namespace fcm::test
