// PyTorch parity of multi-head attention and adaLN modulation (fixtures from tests/parity/gen_attention.py).
#include <fcm/nn/attention.hpp>
#include <fcm/nn/modulation.hpp>

#include "parity/fixture.hpp"

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::parity::Fixture;

namespace {

Padding padding_of(const Fixture& fx, const std::string& tensor, const std::string& lengths) {
  return Padding(fx.shape(tensor)[1], fx.integers(lengths));
}

// Runs the fixture's case through forward/forward_self and, for cross cases, through forward_cached too.
void check_attention_parity(const std::string& name, const fcm::AttentionConfig& cfg, bool self_attention) {
  const Fixture fx(name);
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::MultiHeadAttention<T> m(cfg);
    fx.load_parameters<T>(m);
    const Padding qpad = padding_of(fx, "x", "qlen");
    const Matrix<T> x = fx.matrix("x").cast<T>(), dy = fx.matrix("dy").cast<T>();
    typename fcm::MultiHeadAttention<T>::Context ctx;
    if (self_attention) {
      const Matrix<T> y = m.forward_self(x, qpad, &ctx);
      Fixture::check_close(name + " y", y.template cast<double>(), fx.matrix("y"), tol);
      const auto g = m.backward(ctx, dy);
      Fixture::check_close(name + " dx", g.dx.template cast<double>(), fx.matrix("dx"), tol);
      fx.check_parameter_grads<T>(m, tol);
      return;
    }
    const Padding kpad = padding_of(fx, "memory", "klen");
    const Matrix<T> mem = fx.matrix("memory").cast<T>();
    const Matrix<T> y = m.forward(x, qpad, mem, kpad, &ctx);
    Fixture::check_close(name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const auto g = m.backward(ctx, dy);
    Fixture::check_close(name + " dx", g.dx.template cast<double>(), fx.matrix("dx"), tol);
    Fixture::check_close(name + " dmemory", g.dmemory.template cast<double>(), fx.matrix("dmemory"), tol);
    fx.check_parameter_grads<T>(m, tol);

    // The cached path: same output, same dx, and torch's gradients for the query-side parameters.
    fcm::zero_grad<T>(m);
    typename fcm::MultiHeadAttention<T>::Context cctx;
    const Matrix<T> yc = m.forward_cached(x, qpad, m.precompute_kv(mem, kpad), &cctx);
    Fixture::check_close(name + " cached y", yc.template cast<double>(), fx.matrix("y"), tol);
    const auto gc = m.backward(cctx, dy);
    Fixture::check_close(name + " cached dx", gc.dx.template cast<double>(), fx.matrix("dx"), tol);
    for (auto& [n, p] : fcm::named_parameters<T>(m)) {
      if (n.rfind("q_", 0) == 0 || n.rfind("out_proj", 0) == 0)
        Fixture::check_close(name + " cached grad." + n, p->grad.template cast<double>(), fx.parameter("grad." + n),
                             tol);
      else
        CHECK(p->grad.isZero(0));
    }
  };
  SECTION("double") { run(double{}, 1e-10); }
  SECTION("float") { run(float{}, 5e-5); }
}

}  // namespace

TEST_CASE("Self attention with key/query padding matches the torch reference", "[parity][attention]") {
  check_attention_parity("attention_self", fcm::AttentionConfig{8, 2}, true);
}
TEST_CASE("Self attention with QK RMSNorm matches the torch reference", "[parity][attention]") {
  check_attention_parity("attention_self_qknorm", fcm::AttentionConfig{8, 2, 0, true}, true);
}
TEST_CASE("Cross attention (kv_dim != dim, Tq != Tk) matches the torch reference, cached too", "[parity][attention]") {
  check_attention_parity("attention_cross", fcm::AttentionConfig{8, 2, 6}, false);
}
TEST_CASE("Cross attention with QK RMSNorm matches the torch reference, cached too", "[parity][attention]") {
  check_attention_parity("attention_cross_qknorm", fcm::AttentionConfig{8, 2, 6, true}, false);
}

TEST_CASE("modulate and gate match DiT's definitions in torch", "[parity][adaln]") {
  auto run = [](auto tag, double tol) {
    using T = decltype(tag);
    {
      const Fixture fx("modulation_modulate");
      const Index time = fx.shape("x")[1];
      fcm::ModulateContext<T> ctx;
      const Matrix<T> y = fcm::modulate<T>(fx.matrix("x").cast<T>(), fx.matrix("shift").cast<T>(),
                                           fx.matrix("scale").cast<T>(), time, &ctx);
      Fixture::check_close("modulate y", y.template cast<double>(), fx.matrix("y"), tol);
      const auto g = fcm::modulate_backward(ctx, Matrix<T>(fx.matrix("dy").cast<T>()));
      Fixture::check_close("modulate dx", g.dx.template cast<double>(), fx.matrix("dx"), tol);
      Fixture::check_close("modulate dshift", g.dshift.template cast<double>(), fx.matrix("dshift"), tol);
      Fixture::check_close("modulate dscale", g.dscale.template cast<double>(), fx.matrix("dscale"), tol);
    }
    {
      const Fixture fx("modulation_gate");
      const Index time = fx.shape("x")[1];
      fcm::GateContext<T> ctx;
      const Matrix<T> y = fcm::gate<T>(fx.matrix("x").cast<T>(), fx.matrix("g").cast<T>(), time, &ctx);
      Fixture::check_close("gate y", y.template cast<double>(), fx.matrix("y"), tol);
      const auto g = fcm::gate_backward(ctx, Matrix<T>(fx.matrix("dy").cast<T>()));
      Fixture::check_close("gate dx", g.dy.template cast<double>(), fx.matrix("dx"), tol);
      Fixture::check_close("gate dg", g.dg.template cast<double>(), fx.matrix("dg"), tol);
    }
  };
  SECTION("double") { run(double{}, 1e-12); }
  SECTION("float") { run(float{}, 2e-6); }
}

TEST_CASE("AdaLnModulation matches SiLU -> Linear in torch", "[parity][adaln]") {
  fcm::parity::check_unary_parity<fcm::AdaLnModulation>("modulation_adaln", fcm::AdaLnModulationConfig{5, 4, 3});
}
