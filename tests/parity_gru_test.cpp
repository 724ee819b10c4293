// PyTorch parity of Gru and BiGru (fixtures from tests/parity/gen_gru.py): torch.nn.GRU over ragged batches
// through pack_padded_sequence, with a learned initial state repeated over the batch as in the T2M evaluator.
#include <fcm/nn/gru.hpp>

#include "parity/fixture.hpp"

#include <string>

using fcm::Index;
using fcm::Matrix;
using fcm::parity::Fixture;

namespace {
constexpr double kTolDouble = 1e-10;
constexpr double kTolFloat = 2e-5;

// Loads the fixture into the layer (every parameter, the learned h0 included, must be in it), runs forward
// and backward with its dy and dlast, and compares y, last, dx and every parameter gradient.
template <template <class> class Layer, class Config>
void check_gru(const std::string& name, const Config& cfg) {
  const Fixture fx(name);
  const auto s = fx.shape("x");
  REQUIRE(s.size() == 3);
  const fcm::Padding pad(s[1], fx.integers("lengths"));
  REQUIRE(pad.batch == s[0]);
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    Layer<T> layer(cfg);
    fx.load_parameters<T>(layer);
    fcm::zero_grad<T>(layer);
    typename Layer<T>::Context ctx;
    const auto out = layer.forward(fx.matrix("x").cast<T>(), pad, &ctx);
    Fixture::check_close(name + " y", out.y.template cast<double>(), fx.matrix("y"), tol);
    Fixture::check_close(name + " last", out.last.template cast<double>(), fx.matrix("last"), tol);
    const Matrix<T> dx = layer.backward(ctx, fx.matrix("dy").cast<T>(), fx.matrix("dlast").cast<T>());
    Fixture::check_close(name + " dx", dx.template cast<double>(), fx.matrix("dx"), tol);
    fx.check_parameter_grads<T>(layer, tol);
  };
  SECTION("double") { run(double{}, kTolDouble); }
  SECTION("float") { run(float{}, kTolFloat); }
}
}  // namespace

TEST_CASE("Gru matches torch.nn.GRU on a packed ragged batch with a learned initial state", "[parity][gru]") {
  check_gru<fcm::Gru>("gru_packed_h0", fcm::GruConfig{4, 3, true, true, false});
}

TEST_CASE("Gru matches torch.nn.GRU on a full batch from a zero initial state", "[parity][gru]") {
  check_gru<fcm::Gru>("gru_full_zero_h0", fcm::GruConfig{3, 3, true, false, false});
}

TEST_CASE("BiGru matches bidirectional torch.nn.GRU on a packed ragged batch with learned initial states",
          "[parity][gru]") {
  check_gru<fcm::BiGru>("bigru_packed_h0", fcm::BiGruConfig{3, 4, true, true});
}

TEST_CASE("BiGru matches bidirectional torch.nn.GRU without biases on a packed batch", "[parity][gru]") {
  check_gru<fcm::BiGru>("bigru_packed_nobias", fcm::BiGruConfig{2, 3, false, false});
}
