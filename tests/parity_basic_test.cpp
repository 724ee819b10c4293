// PyTorch parity of the basic layers (fixtures from tests/parity/gen_basic.py).
#include <fcm/nn.hpp>

#include "parity/fixture.hpp"

using fcm::parity::check_unary_parity;

TEST_CASE("Linear matches torch.nn.Linear", "[parity]") {
  check_unary_parity<fcm::Linear>("linear", fcm::LinearConfig{12, 7});
}
TEST_CASE("Linear without bias matches torch.nn.Linear(bias=False)", "[parity]") {
  check_unary_parity<fcm::Linear>("linear_nobias", fcm::LinearConfig{12, 7, false});
}
TEST_CASE("LayerNorm matches torch.nn.LayerNorm", "[parity]") {
  check_unary_parity<fcm::LayerNorm>("layernorm", fcm::LayerNormConfig{10});
}
TEST_CASE("LayerNorm without affine matches torch.nn.LayerNorm(elementwise_affine=False)", "[parity]") {
  check_unary_parity<fcm::LayerNorm>("layernorm_noaffine", fcm::LayerNormConfig{10, false});
}
TEST_CASE("RMSNorm matches the SD3 definition", "[parity]") {
  check_unary_parity<fcm::RmsNorm>("rmsnorm", fcm::RmsNormConfig{8});
}
TEST_CASE("GELU (erf) matches torch.nn.GELU()", "[parity]") {
  check_unary_parity<fcm::Gelu>("gelu_erf", fcm::GeluForm::Erf);
}
TEST_CASE("GELU (tanh) matches torch.nn.GELU(approximate='tanh')", "[parity]") {
  check_unary_parity<fcm::Gelu>("gelu_tanh", fcm::GeluForm::Tanh);
}
TEST_CASE("SiLU matches torch.nn.SiLU", "[parity]") {
  check_unary_parity<fcm::Silu>("silu", fcm::SiluConfig{});
}
TEST_CASE("MLP matches Linear-GELU(tanh)-Linear", "[parity]") {
  check_unary_parity<fcm::Mlp>("mlp", fcm::MlpConfig{8, 32, 8});
}

TEST_CASE("Dropout follows torch's inverted-dropout convention in forward and backward", "[parity]") {
  const fcm::parity::Fixture fx("dropout");
  const double p = 0.25;
  const fcm::Matrix<double> x = fx.matrix("x"), y = fx.matrix("y");
  // torch's mask, in the library's Context form: 0 where dropped, 1/(1-p) where kept.
  fcm::Dropout<double>::Context ctx;
  ctx.mask = (y.array() != 0).cast<double>() / (1 - p);
  fcm::parity::Fixture::check_close("dropout y = x * mask", (x.array() * ctx.mask.array()).matrix(), y, 1e-12);
  const fcm::Dropout<double> d(p);
  fcm::parity::Fixture::check_close("dropout dx", d.backward(ctx, fx.matrix("dy")), fx.matrix("dx"), 1e-12);
  // Our own forward keeps the same convention: every survivor is exactly x / (1 - p).
  fcm::Rng rng(3);
  const fcm::Matrix<double> ours = d.forward(x, rng);
  for (fcm::Index i = 0; i < ours.size(); ++i)
    if (ours.data()[i] != 0) REQUIRE(ours.data()[i] == Approx(x.data()[i] / (1 - p)).epsilon(1e-15));
}
