// PyTorch parity of the pre-LN TransformerLayer, the skip stack and the motion VAE's encoder and decoder
// (fixtures from tests/parity/gen_vae.py; eval mode, dropout off). Each fixture's padded input rows hold
// garbage, so parity also shows that they have no influence.
#include <fcm/nn/transformer.hpp>
#include <fcm/repr/vae.hpp>

#include "parity/fixture.hpp"

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::parity::Fixture;

namespace {

// For a module with forward(x, Padding, Rng*, Context*) and backward(ctx, dy) -> dx, built by make<T>().
template <class Make>
void check_padded_parity(const std::string& case_name, const Padding& pad, Make make, double tol_double = 1e-10,
                         double tol_float = 5e-5) {
  const Fixture fx(case_name);
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    auto m = make(tag);
    using M = decltype(m);
    fx.load_parameters<T>(m);
    typename M::Context ctx;
    const Matrix<T> y = m.forward(fx.matrix("x").cast<T>(), pad, nullptr, &ctx);
    Fixture::check_close(case_name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dx = m.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close(case_name + " dx", dx.template cast<double>(), fx.matrix("dx"), tol);
    fx.check_parameter_grads<T>(m, tol);
  };
  SECTION("double") { run(double{}, tol_double); }
  SECTION("float") { run(float{}, tol_float); }
}

}  // namespace

TEST_CASE("TransformerLayer matches a torch pre-LN layer with key padding", "[parity]") {
  for (bool qk : {false, true}) {
    DYNAMIC_SECTION("qk_norm " << qk) {
      check_padded_parity(qk ? "transformer_layer_qknorm" : "transformer_layer", Padding(5, {5, 3}), [&](auto tag) {
        return fcm::TransformerLayer<decltype(tag)>(fcm::TransformerLayerConfig{8, 2, 16, 0.1, qk});
      });
    }
  }
}

TEST_CASE("SkipTransformer (4 layers: the skips pair last in, first out) matches torch", "[parity]") {
  check_padded_parity("transformer_skip4", Padding(6, {6, 4}), [](auto tag) {
    return fcm::SkipTransformer<decltype(tag)>(fcm::SkipTransformerConfig{8, 2, 16, 4, 0.1});
  });
}

TEST_CASE("MotionEncoder matches torch (T 13 with lengths 13, 9)", "[parity]") {
  fcm::MotionEncoderConfig c;
  c.in = 7;
  c.d_model = 8;
  c.heads = 2;
  c.mlp_hidden = 16;
  c.layers = 3;
  c.max_latent_len = 4;
  check_padded_parity("vae_encoder", Padding(13, {13, 9}), [&](auto tag) { return fcm::MotionEncoder<decltype(tag)>(c); });
}

TEST_CASE("MotionDecoder matches torch (target T 15 with lengths 15, 10)", "[parity]") {
  fcm::MotionDecoderConfig c;
  c.latent = 6;
  c.d_model = 8;
  c.out = 7;
  c.heads = 2;
  c.mlp_hidden = 16;
  c.layers = 2;
  c.max_latent_len = 4;
  check_padded_parity("vae_decoder", Padding(15, {15, 10}), [&](auto tag) { return fcm::MotionDecoder<decltype(tag)>(c); });
}
