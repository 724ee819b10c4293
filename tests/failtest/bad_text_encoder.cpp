// Compile-failure test: a text encoder without dim() (the width the flow network's text input is built for),
// put in fcm::run::FlowHead's text slot, must stop the build with fcm's sentence naming the member
// (include/fcm/text/concepts.hpp). Built twice by ctest: as is (must compile) and with -DFCM_SHOULD_FAIL.
#include <fcm/run/flow_head.hpp>

struct ConstantText {
  using Scalar = float;
  struct Context {};
  fcm::text::TextFeatures<float> encode(const std::vector<std::string>& c) const {
    const auto b = static_cast<fcm::Index>(c.size());
    return {fcm::Matrix<float>::Ones(b, 8), fcm::Padding(1, std::vector<fcm::Index>(c.size(), 1))};
  }
  fcm::text::TextFeatures<float> forward(const std::vector<std::string>& c, fcm::Rng*, Context*) const { return encode(c); }
  void backward(const Context&, const fcm::Matrix<float>&) {}
#ifndef FCM_SHOULD_FAIL
  fcm::Index dim() const { return 8; }
#endif
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};

int main() {
  fcm::run::FlowStageConfig f;
  f.d_model = 16, f.depth = 1, f.heads = 2, f.text.dim = 8;
  fcm::run::FlowHead<fcm::OrbitBlock<float>, ConstantText> head(ConstantText{}, f, 4);
  return head.latent_dim() == 4 ? 0 : 1;
}
