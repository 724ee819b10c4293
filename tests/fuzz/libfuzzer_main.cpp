// libFuzzer's entry point for one target, chosen at compile time: -DFCM_FUZZ_TARGET=bvh (see CMakeLists.txt).
#include "targets.hpp"

#include <string_view>

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  fcm_fuzz::FCM_FUZZ_TARGET(std::string_view(reinterpret_cast<const char*>(data), size));
  return 0;
}
