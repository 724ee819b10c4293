// Compile-failure test: a representation of one's own without a fcm::run::component_name (the name a run
// directory records for it, which Model::load compares) must stop the build with fcm's sentence saying how
// to give it one (include/fcm/run/components.hpp). Built twice by ctest: as is (must compile) and with
// -DFCM_SHOULD_FAIL (the specialisation left out).
#include <fcm/model.hpp>

struct MyHybrid : fcm::HybridRepr<float> {
  using Hybrid::Hybrid;
};
#ifndef FCM_SHOULD_FAIL
template <>
struct fcm::run::component_name<MyHybrid> {
  static constexpr std::string_view value = "my_hybrid";
};
#endif

int main(int argc, char** argv) {
  using M = fcm::Model<MyHybrid, fcm::OrbitBlock<float>, fcm::FlowMatching<fcm::Euler<float>>>;
  if (argc > 1) return static_cast<int>(M::load(argv[1]).max_frames());
  return 0;
}
