// PyTorch parity of the token branch (fixtures from tests/parity/gen_quantizer.py): MoMask++'s HR quantiser
// forward in eval mode with a given codebook (z_q, codes, commitment loss, and the gradient w.r.t. z_e through
// the straight-through estimator and the commitment loss), and one EMA codebook step of MoMask's formula.
#include <fcm/repr/quantizer.hpp>

#include "parity/fixture.hpp"

#include <string>

using fcm::Index;
using fcm::Matrix;
using fcm::parity::Fixture;

namespace {
constexpr double kTolDouble = 1e-10;
constexpr double kTolFloat = 2e-5;

template <class Body>
void in_both_precisions(Body&& body) {
  SECTION("double") { body(double{}, kTolDouble); }
  SECTION("float") { body(float{}, kTolFloat); }
}

fcm::MultiScaleRvqConfig config_for(const Fixture& fx, std::vector<Index> scales) {
  const Matrix<double> cb = fx.matrix("codebook");
  fcm::MultiScaleRvqConfig cfg;
  cfg.codebook_size = cb.rows();
  cfg.code_dim = cb.cols();
  cfg.scales = std::move(scales);
  return cfg;
}

void check_forward(const std::string& name, double commit_weight) {
  const Fixture fx(name);
  const auto shape = fx.shape("z_e");
  REQUIRE(shape.size() == 3);
  const fcm::Padding pad(shape[1], fx.integers("lengths"));
  const auto cfg = config_for(fx, {8, 4, 2, 1});
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::MultiScaleRvq<T> q(cfg);
    q.set_codebook(fx.matrix("codebook").cast<T>());
    typename fcm::MultiScaleRvq<T>::Context ctx;
    const auto out = q.forward(fx.matrix("z_e").cast<T>(), pad, nullptr, &ctx);
    Fixture::check_close(name + " z_q", out.z_q.template cast<double>(), fx.matrix("z_q"), tol);
    Fixture::check_close(name + " commit", Matrix<double>::Constant(1, 1, static_cast<double>(out.commit_loss)),
                         fx.matrix("commit"), tol);
    REQUIRE(out.codes.size() == 4);
    for (size_t s = 0; s < out.codes.size(); ++s) {
      INFO(name << " codes of scale " << cfg.scales[s]);
      CHECK(out.codes[s].ids == fx.integers("codes." + std::to_string(s)));
    }
    const Matrix<T> dz_e = q.backward(ctx, fx.matrix("dz_q").cast<T>(), commit_weight);
    Fixture::check_close(name + " dz_e", dz_e.template cast<double>(), fx.matrix("dz_e"), tol);
    // Decoding the codes gives the forward's z_q.
    Fixture::check_close(name + " dequantize", q.dequantize(out.codes, pad).template cast<double>(), fx.matrix("z_q"),
                         tol);
  });
}
}  // namespace

TEST_CASE("parity: MoMask++ HR quantiser forward on a full batch (batched F.interpolate loop)", "[parity][repr]") {
  check_forward("quantizer_full", 0.02);
}

TEST_CASE("parity: HR quantiser on a padded batch, per-sample lengths", "[parity][repr]") {
  check_forward("quantizer_padded", 0.7);
}

TEST_CASE("parity: one EMA codebook step (MoMask QuantizeEMAReset, no dead code)", "[parity][repr]") {
  const Fixture fx("quantizer_ema");
  const auto shape = fx.shape("z_e");
  const fcm::Padding pad = fcm::Padding::full(shape[0], shape[1]);
  auto cfg = config_for(fx, {4, 2, 1});
  cfg.ema_decay = 0.9;
  cfg.reset = fcm::DeadCodeReset::Always;  // nothing may be reset: every count stays >= 1
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::MultiScaleRvq<T> q(cfg);
    q.codebook_parameter().value = fx.matrix("codebook").cast<T>();
    q.code_sum_parameter().value = fx.parameter("code_sum").cast<T>();
    q.code_count_parameter().value = fx.parameter("code_count").cast<T>();
    typename fcm::MultiScaleRvq<T>::Context ctx;
    q.forward(fx.matrix("z_e").cast<T>(), pad, nullptr, &ctx);
    CHECK(ctx.ids == fx.integers("ids"));
    fcm::Rng rng(1);
    const auto st = q.update_codebook(ctx, rng);
    CHECK_FALSE(st.initialized_now);
    CHECK(st.reset_codes == 0);
    CHECK(st.ema_usage == 1.0);
    Fixture::check_close("ema code_sum", q.code_sum().template cast<double>(), fx.parameter("new_code_sum"), tol);
    Fixture::check_close("ema code_count", q.code_count().template cast<double>(), fx.parameter("new_code_count"),
                         tol);
    Fixture::check_close("ema codebook", q.codebook().template cast<double>(), fx.parameter("new_codebook"), tol);
  });
}
