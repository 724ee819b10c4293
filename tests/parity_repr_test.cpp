// PyTorch parity of the latent branch and the residual-MLP coupling (fixtures from tests/parity/gen_repr.py).
#include <fcm/repr/coupling.hpp>
#include <fcm/repr/gaussian.hpp>

#include "parity/fixture.hpp"

using fcm::Index;
using fcm::Matrix;
using fcm::parity::Fixture;

TEST_CASE("GaussianBranch (given eps, padded, clamped) matches the torch port", "[parity][repr]") {
  const Fixture fx("repr_gaussian");
  const std::vector<Index> lengths = fx.integers("lengths");
  const fcm::Padding pad(3, lengths);
  const double kl_weight = 0.3;
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::GaussianBranchConfig cfg;
    cfg.in = 5;
    cfg.dim = 4;
    cfg.logvar_min = -1.5;
    cfg.logvar_max = 1.0;
    fcm::GaussianBranch<T> g(cfg);
    fx.load_parameters<T>(g);
    typename fcm::GaussianBranch<T>::Context ctx;
    const Matrix<T> eps = fx.matrix("eps").cast<T>();
    const auto out = g.forward_with_noise(fx.matrix("h").cast<T>(), pad, &eps, &ctx);
    Fixture::check_close("z", out.z_c.template cast<double>(), fx.matrix("z"), tol);
    Fixture::check_close("mu", out.mu.template cast<double>(), fx.matrix("mu"), tol);
    Fixture::check_close("logvar", out.logvar.template cast<double>(), fx.matrix("logvar"), tol);
    CHECK(static_cast<double>(out.kl) == Approx(fx.scalar("kl")).epsilon(tol));
    const Matrix<T> dh = g.backward(ctx, fx.matrix("dz").cast<T>(), kl_weight);
    Fixture::check_close("dh", dh.template cast<double>(), fx.matrix("dh"), tol);
    fx.check_parameter_grads<T>(g, tol);
  };
  SECTION("double") { run(double{}, 1e-10); }
  SECTION("float") { run(float{}, 2e-5); }
}

TEST_CASE("ResidualMlpCoupling matches the torch port (pre-norm residual MLP blocks on the concatenation)",
          "[parity][repr]") {
  const Fixture fx("repr_coupling");
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::ResidualMlpCoupling<T> c(fcm::ResidualMlpCouplingConfig{3, 4, 6, 2});
    fx.load_parameters<T>(c);
    typename fcm::ResidualMlpCoupling<T>::Context ctx;
    const Matrix<T> z = c.forward(fx.matrix("z_q").cast<T>(), fx.matrix("z_c").cast<T>(), &ctx);
    Fixture::check_close("z", z.template cast<double>(), fx.matrix("z"), tol);
    const auto g = c.backward(ctx, fx.matrix("dz").cast<T>());
    Fixture::check_close("dz_q", g.dz_q.template cast<double>(), fx.matrix("dz_q"), tol);
    Fixture::check_close("dz_c", g.dz_c.template cast<double>(), fx.matrix("dz_c"), tol);
    fx.check_parameter_grads<T>(c, tol);
  };
  SECTION("double") { run(double{}, 1e-10); }
  SECTION("float") { run(float{}, 2e-5); }
}
