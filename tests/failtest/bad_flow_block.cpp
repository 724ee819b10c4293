// Compile-failure test: a flow block with the training path only (no precompute_kv / infer, the sampling
// path), stacked by fcm::FlowTransformer, must stop the build with fcm's sentence naming the missing part and
// how to get it (include/fcm/flow/concepts.hpp). Built twice by ctest: as is (must compile: the block
// derives from the library's Orbit block) and with -DFCM_SHOULD_FAIL (a block written from scratch).
#include <fcm/flow/blocks.hpp>
#include <fcm/flow/transformer.hpp>

#ifdef FCM_SHOULD_FAIL
struct TrainingOnlyBlock {
  using Scalar = float;
  using Config = fcm::OrbitBlockConfig;
  struct Context {};
  struct Grads {
    fcm::Matrix<float> dx, dc, dmemory;
  };
  explicit TrainingOnlyBlock(const Config&) {}
  fcm::Matrix<float> forward(const fcm::Matrix<float>& x, const fcm::Padding&, const fcm::Matrix<float>&,
                             const fcm::Matrix<float>&, const fcm::Padding&, fcm::Rng*, Context*) const {
    return x;
  }
  Grads backward(const Context&, const fcm::Matrix<float>& dy) { return {dy, dy, dy}; }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};
#else
struct TrainingOnlyBlock : fcm::OrbitBlock<float> {
  using OrbitBlock::OrbitBlock;
};
#endif

int main() {
  fcm::FlowTransformerConfig c;
  c.latent_dim = 8;
  c.d_model = 16;
  c.depth = 1;
  c.heads = 2;
  c.text_dim = 8;
  fcm::FlowTransformer<TrainingOnlyBlock> net(c);
  return net.config().depth == 1 ? 0 : 1;
}
