// Compile-failure test: a generator without `evaluations()` (the network calls per sample that cost tables
// report), put in fcm::Model, must stop the build with fcm's sentence naming it
// (include/fcm/flow/concepts.hpp). Built twice by ctest: as is (must compile) and with -DFCM_SHOULD_FAIL.
#include <fcm/model.hpp>

// Flow matching with Euler under another objective name: the smallest generator of one's own.
struct RenamedFlow {
  using Scalar = float;
  template <class Net, class OnStep = fcm::NoProgress>
  fcm::Matrix<float> sample_from(const Net& net, const fcm::Matrix<float>& text, const fcm::Padding& text_pad,
                                 const fcm::Padding& pad, fcm::Matrix<float> z, fcm::Rng* rng, OnStep&& on_step = {}) {
    return inner.sample_from(net, text, text_pad, pad, std::move(z), rng, std::forward<OnStep>(on_step));
  }
#ifndef FCM_SHOULD_FAIL
  int evaluations() const { return inner.evaluations(); }
#endif
  static RenamedFlow from_run(const fcm::run::FlowStageConfig& f) { return {fcm::FlowMatching<fcm::Euler<float>>(fcm::run::flow_matching_config(f))}; }
  fcm::FlowMatching<fcm::Euler<float>> inner;
};
template <>
struct fcm::run::component_name<RenamedFlow> {
  static constexpr std::string_view value = "renamed_flow";
};

int main(int argc, char** argv) {
  using M = fcm::Model<fcm::HybridRepr<float>, fcm::OrbitBlock<float>, RenamedFlow>;
  if (argc > 1) return static_cast<int>(M::load(argv[1]).max_frames());
  return 0;
}
