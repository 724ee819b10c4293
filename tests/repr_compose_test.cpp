// The latent branch, the coupling networks and the compile-time composition of representations
// (include/fcm/repr/{gaussian,coupling,concepts,representation}.hpp; docs/repr.md).
#include <fcm/repr/representation.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <cmath>
#include <string>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::testing::check_gradients;
using fcm::testing::GradCheckReport;
using fcm::testing::random_matrix;

namespace {

// The quantiser's codebook and EMA buffers are Parameters with trainable = false that no gradient reaches
// (stop-gradient): the checker must see only the trainable ones.
template <class M>
struct TrainableOnly {
  M& m;
  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    m.visit_parameters(
        [&](const std::string& n, fcm::Parameter<double>& p) {
          if (p.trainable) f(n, p);
        },
        prefix);
  }
};

// [N, D] and scalars -> one row [1, N*D + k], so that the checker's random functional also weights the
// scalar losses: L = sum(z * R_z) + r_1 s_1 + ... (the scalars' weights are then the r's).
Matrix<double> flatten(const Matrix<double>& z, std::initializer_list<double> scalars) {
  Matrix<double> out(1, z.size() + static_cast<Index>(scalars.size()));
  std::copy(z.data(), z.data() + z.size(), out.data());
  Index i = z.size();
  for (double s : scalars) out(0, i++) = s;
  return out;
}
Matrix<double> unflatten(const Matrix<double>& flat, Index rows, Index cols) {
  Matrix<double> m(rows, cols);
  std::copy(flat.data(), flat.data() + rows * cols, m.data());
  return m;
}

void randomize(auto& module, std::uint64_t seed, double scale = 0.5) {
  fcm::Rng rng(seed);
  module.visit_parameters([&](const std::string&, fcm::Parameter<double>& p) {
    if (!p.trainable) return;
    for (Index i = 0; i < p.value.size(); ++i) p.value.data()[i] = scale * rng.normal();
  });
}

// A forward + backward through a Representation with a fixed-seed Rng re-created in each forward.
template <class R>
GradCheckReport check_representation(R& rep, const Matrix<double>& h, const Padding& pad, bool with_rng) {
  using Ctx = typename R::Context;
  TrainableOnly<R> params{rep};
  const Index n = h.rows(), d = rep.out_dim();
  return check_gradients(
      params, {h},
      [&](const std::vector<Matrix<double>>& in) {
        fcm::Rng rng(77);
        Ctx c;
        auto out = rep.forward(in[0], pad, with_rng ? &rng : nullptr, &c);
        return std::pair<Matrix<double>, Ctx>(flatten(out.z, {out.commit, out.kl}), std::move(c));
      },
      [&](const Ctx& c, const Matrix<double>& dy) {
        const fcm::LossWeights w{dy(0, n * d), dy(0, n * d + 1)};
        return std::vector<Matrix<double>>{rep.backward(c, unflatten(dy, n, d), w)};
      });
}

// The straight-through estimator differentiates z_q = z_e + sg(f - z_e): its value f is piecewise constant in
// z_e, so finite differences of the real quantiser see 0 where the STE passes dz_q through. This subclass
// of the REAL quantiser makes the value follow the STE's surrogate around an anchor point z_e0 (the
// checker's unperturbed input): z_q = f(z_e) + (z_e - z_e0) on valid rows. At z_e0 it is exactly the real
// quantiser; near it (no code changes) its derivative is what the STE claims. Its codes, commitment loss,
// backward and update are the real ones, so the checker verifies the STE, the commitment gradient and
// everything the composite wires around them.
template <class Q>
struct SteSurrogate : Q {
  using Scalar = double;
  using Q::Q;
  Matrix<double> anchor;  // z_e0; empty: the plain quantiser
  auto forward(const Matrix<double>& z_e, const Padding& pad, fcm::Rng* rng, typename Q::Context* ctx) const {
    auto out = Q::forward(z_e, pad, rng, ctx);
    if (anchor.size() != 0) {
      Matrix<double> d = z_e - anchor;
      fcm::zero_padding(d, pad);
      out.z_q += d;
    }
    return out;
  }
};

fcm::MultiScaleRvqConfig small_rvq(Index code_dim) {
  fcm::MultiScaleRvqConfig q;
  q.codebook_size = 8;
  q.code_dim = code_dim;
  q.scales = {2, 1};
  return q;
}
template <class Q>
void seed_codebook(Q& q, std::uint64_t seed) {
  q.set_codebook(random_matrix(q.config().codebook_size, q.config().code_dim, seed));
}

using Rvq = fcm::MultiScaleRvq<double>;
using HybridD = fcm::Hybrid<Rvq, fcm::GaussianBranch<double>, fcm::ResidualMlpCoupling<double>>;
using HybridConcatD = fcm::Hybrid<Rvq, fcm::GaussianBranch<double>, fcm::ConcatCoupling<double>>;
using LatentOnlyD = fcm::LatentOnly<fcm::GaussianBranch<double>>;
using TokenOnlyD = fcm::TokenOnly<Rvq>;
// The same composites around the STE surrogate, for the gradient checker only.
using HybridSteD = fcm::Hybrid<SteSurrogate<Rvq>, fcm::GaussianBranch<double>, fcm::ResidualMlpCoupling<double>>;
using HybridConcatSteD = fcm::Hybrid<SteSurrogate<Rvq>, fcm::GaussianBranch<double>, fcm::ConcatCoupling<double>>;
using TokenOnlySteD = fcm::TokenOnly<SteSurrogate<Rvq>>;

constexpr Index kModel = 6, kTok = 3, kLat = 4;

template <class H>
H make_hybrid(std::uint64_t seed) {
  auto cfg = H::Config::make(kModel, kTok, kLat);
  cfg.quantizer = small_rvq(kTok);
  if constexpr (requires { cfg.coupling.hidden; }) {
    cfg.coupling.hidden = 5;
    cfg.coupling.blocks = 2;
  }
  cfg.latent.logvar_min = -2.0;  // narrow, so that the clamp is exercised
  cfg.latent.logvar_max = 1.0;
  H h(cfg);
  randomize(h, seed);
  seed_codebook(h.quantizer(), seed + 1);
  return h;
}
LatentOnlyD make_latent_only(std::uint64_t seed) {
  LatentOnlyD r(LatentOnlyD::Config::make(kModel, 5));
  randomize(r, seed);
  return r;
}
template <class R = TokenOnlyD>
R make_token_only(std::uint64_t seed) {
  auto cfg = R::Config::make(kModel, 4);
  cfg.quantizer = small_rvq(4);
  R r(cfg);
  randomize(r, seed);
  seed_codebook(r.quantizer(), seed + 1);
  return r;
}

// ---- a broken component per slot, for the concept checks
struct NoCommitWeightQuantizer {  // the classic slip: backward without the commitment weight
  struct Config {};
  struct Context {};
  explicit NoCommitWeightQuantizer(const Config&) {}
  fcm::QuantizerOutput<double> forward(const Matrix<double>&, const Padding&, fcm::Rng*, Context*) const { return {}; }
  Matrix<double> backward(const Context&, const Matrix<double>& dz) const { return dz; }
  void update_codebook(const Context&, fcm::Rng&) {}
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};
struct NoCommitLossOutput {
  Matrix<double> z_q;
};
struct NoCommitLossQuantizer {
  struct Config {};
  struct Context {};
  explicit NoCommitLossQuantizer(const Config&) {}
  NoCommitLossOutput forward(const Matrix<double>&, const Padding&, fcm::Rng*, Context*) const { return {}; }
  Matrix<double> backward(const Context&, const Matrix<double>& dz, double) const { return dz; }
  void update_codebook(const Context&, fcm::Rng&) {}
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};
struct NonConstForwardCoupling {  // forward must be const: one module, several forwards before backwards
  struct Config {};
  struct Context {};
  explicit NonConstForwardCoupling(const Config&) {}
  Matrix<double> forward(const Matrix<double>& a, const Matrix<double>&, Context*) { return a; }
  fcm::CouplingGrads<double> backward(const Context&, const Matrix<double>& dz) { return {dz, dz}; }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};

}  // namespace

// ------------------------------------------------------------------------------------------------ concepts
TEST_CASE("The concepts accept the library's components and reject broken ones", "[repr][concepts]") {
  STATIC_REQUIRE(fcm::Quantizer<fcm::MultiScaleRvq<float>, float>);
  STATIC_REQUIRE(fcm::Quantizer<fcm::MultiScaleRvq<double>, double>);
  STATIC_REQUIRE(fcm::LatentBranch<fcm::GaussianBranch<float>, float>);
  STATIC_REQUIRE(fcm::Coupling<fcm::ResidualMlpCoupling<float>, float>);
  STATIC_REQUIRE(fcm::Coupling<fcm::ConcatCoupling<double>, double>);
  STATIC_REQUIRE(fcm::Representation<fcm::HybridRepr<float>, float>);
  STATIC_REQUIRE(fcm::Representation<fcm::LatentOnlyRepr<float>, float>);
  STATIC_REQUIRE(fcm::Representation<fcm::TokenOnlyRepr<double>, double>);
  STATIC_REQUIRE(fcm::Representation<HybridConcatD, double>);

  STATIC_REQUIRE(!fcm::Quantizer<NoCommitWeightQuantizer, double>);
  STATIC_REQUIRE(!fcm::detail::QuantizerBackward<NoCommitWeightQuantizer, double>);
  STATIC_REQUIRE(fcm::detail::QuantizerForward<NoCommitWeightQuantizer, double>);  // only the broken clause fails
  STATIC_REQUIRE(!fcm::Quantizer<NoCommitLossQuantizer, double>);
  STATIC_REQUIRE(!fcm::detail::QuantizerForward<NoCommitLossQuantizer, double>);
  STATIC_REQUIRE(!fcm::Coupling<NonConstForwardCoupling, double>);
  STATIC_REQUIRE(!fcm::Quantizer<fcm::GaussianBranch<double>, double>);  // slots are not interchangeable
  STATIC_REQUIRE(!fcm::LatentBranch<fcm::MultiScaleRvq<double>, double>);
  STATIC_REQUIRE(!fcm::Coupling<fcm::GaussianBranch<double>, double>);
  STATIC_REQUIRE(!fcm::Representation<fcm::GaussianBranch<double>, double>);
  STATIC_REQUIRE(!fcm::Quantizer<fcm::MultiScaleRvq<float>, double>);  // the scalar is part of the contract
}

// ------------------------------------------------------------------------------------------------ Gaussian
namespace {
fcm::GaussianBranch<double> make_gaussian(Index in, Index dim, std::uint64_t seed) {
  fcm::GaussianBranchConfig cfg;
  cfg.in = in;
  cfg.dim = dim;
  cfg.logvar_min = -1.5;
  cfg.logvar_max = 1.0;
  fcm::GaussianBranch<double> g(cfg);
  randomize(g, seed, 0.7);
  return g;
}

GradCheckReport check_gaussian(fcm::GaussianBranch<double>& g, const Matrix<double>& h, const Padding& pad,
                               bool with_rng) {
  using Ctx = fcm::GaussianBranch<double>::Context;
  const Index n = h.rows(), d = g.out_dim();
  return check_gradients(
      g, {h},
      [&](const std::vector<Matrix<double>>& in) {
        fcm::Rng rng(5);  // the same eps in every forward
        Ctx c;
        auto out = g.forward(in[0], pad, with_rng ? &rng : nullptr, &c);
        return std::pair<Matrix<double>, Ctx>(flatten(out.z_c, {out.kl}), std::move(c));
      },
      [&](const Ctx& c, const Matrix<double>& dy) {
        return std::vector<Matrix<double>>{g.backward(c, unflatten(dy, n, d), dy(0, n * d))};
      });
}
}  // namespace

TEST_CASE("GaussianBranch passes the gradient checker (sampled and deterministic, padded, clamped)",
          "[repr][gaussian][gradcheck]") {
  auto g = make_gaussian(5, 4, 11);
  const Padding pad(4, {4, 2});
  const Matrix<double> h = random_matrix(8, 5, 12, 1.5);
  // The narrow clamp range must actually bite on some valid entries, and leave others free.
  const auto probe = g.forward(h, pad, nullptr);
  Index clamped = 0, free = 0;
  for (Index r = 0; r < 8; ++r)
    for (Index c = 0; c < 4; ++c)
      if (pad.valid(r)) (probe.logvar(r, c) == -1.5 || probe.logvar(r, c) == 1.0 ? clamped : free)++;
  CHECK(clamped > 0);
  CHECK(free > 0);
  for (bool with_rng : {true, false}) {
    INFO("with rng: " << with_rng);
    auto rep = check_gaussian(g, h, pad, with_rng);
    INFO(rep);
    CHECK(rep.ok);
    CHECK(rep.checked == 8 * 5 + 2 * (5 * 4 + 4));
  }
}

TEST_CASE("GaussianBranch: reparameterisation, evaluation mode, masked KL and inert padding", "[repr][gaussian]") {
  auto g = make_gaussian(5, 4, 21);
  const Padding pad(3, {3, 1});
  Matrix<double> h = random_matrix(6, 5, 22);
  fcm::Rng a(9), b(9);
  const auto s1 = g.forward(h, pad, &a);
  const auto s2 = g.forward(h, pad, &b);
  CHECK(s1.z_c == s2.z_c);  // the noise is the seed's

  // z = mu + exp(logvar / 2) eps with eps the Rng's normals drawn row-major over all rows.
  fcm::Rng c(9);
  Matrix<double> eps(6, 4);
  for (Index i = 0; i < eps.size(); ++i) eps.data()[i] = c.normal();
  const auto given = g.forward_with_noise(h, pad, &eps);
  CHECK(given.z_c == s1.z_c);
  for (Index r = 0; r < 6; ++r)
    for (Index k = 0; k < 4; ++k)
      if (pad.valid(r))
        CHECK(s1.z_c(r, k) == Approx(s1.mu(r, k) + std::exp(0.5 * s1.logvar(r, k)) * eps(r, k)).epsilon(1e-14));

  const auto det = g.forward(h, pad, nullptr);
  CHECK(det.z_c == det.mu);
  CHECK(det.mu == s1.mu);

  // KL: the mean over valid rows x dim of 0.5 (mu^2 + exp(logvar) - 1 - logvar).
  double kl = 0;
  for (Index r = 0; r < 6; ++r)
    if (pad.valid(r))
      for (Index k = 0; k < 4; ++k)
        kl += 0.5 * (det.mu(r, k) * det.mu(r, k) + std::exp(det.logvar(r, k)) - 1 - det.logvar(r, k));
  CHECK(det.kl == Approx(kl / (4 * 4)).epsilon(1e-13));

  // Padded rows: zero outputs, zero dh, and no influence of their inputs on anything.
  fcm::GaussianBranch<double>::Context ctx1, ctx2;
  fcm::Rng r1(3), r2(3);
  const auto o1 = g.forward(h, pad, &r1, &ctx1);
  Matrix<double> h2 = h;
  for (Index r = 0; r < 6; ++r)
    if (!pad.valid(r)) h2.row(r).setConstant(1e3);
  const auto o2 = g.forward(h2, pad, &r2, &ctx2);
  CHECK(o1.z_c == o2.z_c);
  CHECK(o1.kl == o2.kl);
  const Matrix<double> dz = random_matrix(6, 4, 23);
  const Matrix<double> dh1 = g.backward(ctx1, dz, 0.3);
  const Matrix<double> dh2 = g.backward(ctx2, dz, 0.3);
  CHECK(dh1 == dh2);
  for (Index r = 0; r < 6; ++r)
    if (!pad.valid(r)) {
      CHECK(o1.z_c.row(r).isZero(0));
      CHECK(o1.mu.row(r).isZero(0));
      CHECK(o1.logvar.row(r).isZero(0));
      CHECK(dh1.row(r).isZero(0));
    }
}

TEST_CASE("GaussianBranch rejects bad shapes and configs, naming the argument", "[repr][gaussian]") {
  auto g = make_gaussian(5, 4, 31);
  const Padding pad = Padding::full(2, 3);
  CHECK_THROWS_WITH(g.forward(random_matrix(6, 4, 1), pad, nullptr), Catch::Contains("GaussianBranch.forward h"));
  CHECK_THROWS_AS(g.forward(random_matrix(5, 5, 1), pad, nullptr), fcm::ShapeError);
  const Matrix<double> eps = random_matrix(6, 3, 2);
  CHECK_THROWS_WITH(g.forward_with_noise(random_matrix(6, 5, 1), pad, &eps), Catch::Contains("eps"));
  fcm::GaussianBranchConfig bad;
  bad.logvar_min = 2.0;
  bad.logvar_max = 1.0;
  CHECK_THROWS_AS(fcm::GaussianBranch<float>(bad), fcm::ShapeError);
}

// ------------------------------------------------------------------------------------------------ couplings
namespace {
template <class Cp>
GradCheckReport check_coupling(Cp& cp, const Matrix<double>& zq, const Matrix<double>& zc) {
  using Ctx = typename Cp::Context;
  return check_gradients(
      cp, {zq, zc},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        Matrix<double> z = cp.forward(in[0], in[1], &c);
        return std::pair<Matrix<double>, Ctx>(std::move(z), std::move(c));
      },
      [&](const Ctx& c, const Matrix<double>& dz) {
        auto g = cp.backward(c, dz);
        return std::vector<Matrix<double>>{g.dz_q, g.dz_c};
      });
}
}  // namespace

TEST_CASE("ResidualMlpCoupling and ConcatCoupling pass the gradient checker", "[repr][coupling][gradcheck]") {
  fcm::ResidualMlpCoupling<double> res(fcm::ResidualMlpCouplingConfig{3, 4, 6, 2});
  randomize(res, 41);  // non-zero output layers, so that the MLP path is checked
  const Matrix<double> zq = random_matrix(5, 3, 42), zc = random_matrix(5, 4, 43);
  auto rep = check_coupling(res, zq, zc);
  INFO(rep);
  CHECK(rep.ok);
  CHECK(rep.checked == 5 * 7 + 2 * (2 * 7 + 7 * 6 + 6 + 6 * 7 + 7));

  fcm::ConcatCoupling<double> cat(fcm::ConcatCouplingConfig{3, 4});
  auto rep2 = check_coupling(cat, zq, zc);
  INFO(rep2);
  CHECK(rep2.ok);
  CHECK(rep2.checked == 5 * 7);
}

TEST_CASE("ResidualMlpCoupling starts as the concatenation and then learns a residual", "[repr][coupling]") {
  fcm::ResidualMlpCoupling<double> res(fcm::ResidualMlpCouplingConfig{3, 4, 6, 2});
  fcm::initialize<double>(res, 51);
  const Matrix<double> zq = random_matrix(5, 3, 52), zc = random_matrix(5, 4, 53);
  const Matrix<double> cat = fcm::ConcatCoupling<double>(fcm::ConcatCouplingConfig{3, 4}).forward(zq, zc);
  CHECK(res.forward(zq, zc) == cat);
  // The zero-initialised output layers still receive gradient, so C can move away from concatenation.
  fcm::ResidualMlpCoupling<double>::Context ctx;
  res.forward(zq, zc, &ctx);
  fcm::zero_grad<double>(res);
  res.backward(ctx, random_matrix(5, 7, 54));
  CHECK(res.blocks()[1].mlp.fc2().weight().grad.norm() > 0);
  CHECK(res.blocks()[0].mlp.fc1().weight().grad.norm() == 0);  // behind a zero fc2: no signal yet
  CHECK(res.out_dim() == 7);
  CHECK(fcm::parameter_count<double>(res) == 2 * (2 * 7 + 7 * 6 + 6 + 6 * 7 + 7));
  CHECK_THROWS_WITH(res.forward(zc, zq), Catch::Contains("ResidualMlpCoupling.forward z_q"));
  CHECK_THROWS_WITH(res.forward(zq, random_matrix(4, 4, 1)), Catch::Contains("z_c"));
}

// ------------------------------------------------------------------------------------------------ representations
TEST_CASE("Hybrid (residual-MLP and concat couplings), LatentOnly and TokenOnly pass the gradient checker",
          "[repr][compose][gradcheck]") {
  const Padding pad(4, {4, 3});
  const Matrix<double> h = random_matrix(8, kModel, 61);
  // The anchor of the STE surrogate: the quantiser's input at the checker's unperturbed point.
  auto anchored = [&](auto& r) {
    r.quantizer().anchor = r.token_head().forward(h);
    return check_representation(r, h, pad, true);
  };
  SECTION("Hybrid<MultiScaleRvq, GaussianBranch, ResidualMlpCoupling>") {
    auto r = make_hybrid<HybridSteD>(62);
    for (bool with_rng : {true, false}) {
      r.quantizer().anchor = r.token_head().forward(h);
      auto rep = check_representation(r, h, pad, with_rng);
      INFO(rep);
      CHECK(rep.ok);
    }
    // The surrogate is the real quantiser at its anchor.
    auto plain = make_hybrid<HybridD>(62);
    fcm::Rng a(1), b(1);
    CHECK(r.forward(h, pad, &a).z == plain.forward(h, pad, &b).z);
  }
  SECTION("Hybrid<MultiScaleRvq, GaussianBranch, ConcatCoupling>") {
    auto r = make_hybrid<HybridConcatSteD>(63);
    auto rep = anchored(r);
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("LatentOnly<GaussianBranch>") {
    auto r = make_latent_only(64);
    auto rep = check_representation(r, h, pad, true);
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("TokenOnly<MultiScaleRvq>") {
    auto r = make_token_only<TokenOnlySteD>(65);
    auto rep = anchored(r);
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("without the surrogate, finite differences see the quantiser's flat steps") {
    // The reason for the surrogate, asserted: the real quantiser's value does not move with its input.
    auto r = make_token_only(65);
    const Matrix<double> z1 = r.forward(h, pad, nullptr).z;
    Matrix<double> h2 = h;
    h2(0, 0) += 1e-6;
    CHECK(r.forward(h2, pad, nullptr).z == z1);
  }
}

TEST_CASE("The composites wire their pieces as documented", "[repr][compose]") {
  const Padding pad(4, {4, 3});
  const Matrix<double> h = random_matrix(8, kModel, 71);
  auto r = make_hybrid<HybridD>(72);
  fcm::Rng rng(1);
  const auto out = r.forward(h, pad, &rng);
  // z = C(Q(token_head h), G(h)), with the Rng handed to Q first (it draws nothing at temperature 0).
  fcm::Rng rng2(1);
  const auto q = r.quantizer().forward(r.token_head().forward(h), pad, &rng2);
  const auto g = r.latent().forward(h, pad, &rng2);
  Matrix<double> z = r.coupling().forward(q.z_q, g.z_c);
  fcm::zero_padding(z, pad);
  CHECK((out.z - z).cwiseAbs().maxCoeff() == 0);
  CHECK(out.commit == q.commit_loss);
  CHECK(out.kl == g.kl);
  CHECK(out.quantizer.codes.size() == 2);
  CHECK(out.latent.mu == g.mu);
  CHECK(r.out_dim() == kTok + kLat);

  auto names = fcm::named_parameters<double>(r);
  CHECK(names.front().first == "token_head.weight");
  bool has_codebook = false, has_mu = false, has_coupling = false;
  for (auto& [n, p] : names) {
    has_codebook |= n == "quantizer.codebook";
    has_mu |= n == "latent.mu.weight";
    has_coupling |= n == "coupling.blocks.1.mlp.fc2.bias";
  }
  CHECK(has_codebook);
  CHECK(has_mu);
  CHECK(has_coupling);
}

TEST_CASE("Padded rows are inert in every representation", "[repr][compose]") {
  const Padding pad(4, {2, 4, 0});
  Matrix<double> h = random_matrix(12, kModel, 81);
  Matrix<double> h_garbage = h;
  for (Index r = 0; r < 12; ++r)
    if (!pad.valid(r)) h_garbage.row(r).setConstant(-50.0);
  auto check = [&](auto& rep) {
    using R = std::remove_reference_t<decltype(rep)>;
    typename R::Context c1, c2;
    fcm::Rng a(4), b(4);
    const auto o1 = rep.forward(h, pad, &a, &c1);
    const auto o2 = rep.forward(h_garbage, pad, &b, &c2);
    CHECK(o1.z == o2.z);
    CHECK(o1.commit == o2.commit);
    CHECK(o1.kl == o2.kl);
    const Matrix<double> dz = random_matrix(12, rep.out_dim(), 82);
    const Matrix<double> d1 = rep.backward(c1, dz, fcm::LossWeights{0.5, 0.25});
    const Matrix<double> d2 = rep.backward(c2, dz, fcm::LossWeights{0.5, 0.25});
    CHECK(d1 == d2);
    for (Index r = 0; r < 12; ++r)
      if (!pad.valid(r)) {
        CHECK(o1.z.row(r).isZero(0));
        CHECK(d1.row(r).isZero(0));
      }
  };
  SECTION("Hybrid") {
    auto r = make_hybrid<HybridD>(83);
    check(r);
  }
  SECTION("LatentOnly") {
    auto r = make_latent_only(84);
    check(r);
  }
  SECTION("TokenOnly") {
    auto r = make_token_only(85);
    check(r);
  }
}

TEST_CASE("update_codebook reaches the quantiser, and LatentOnly has nothing to update", "[repr][compose]") {
  const Padding pad = Padding::full(2, 4);
  const Matrix<double> h = random_matrix(8, kModel, 91);
  auto cfg = HybridD::Config::make(kModel, kTok, kLat);
  cfg.quantizer = small_rvq(kTok);
  HybridD r(cfg);
  fcm::initialize<double>(r, 92);
  HybridD::Context ctx;
  fcm::Rng rng(93);
  r.forward(h, pad, &rng, &ctx);
  CHECK_FALSE(r.quantizer().initialized());
  const fcm::CodebookUpdateStats st = r.update_codebook(ctx, rng);
  CHECK(st.initialized_now);
  CHECK(r.quantizer().initialized());
  // Later calls take EMA steps on the codebook, which no gradient touches.
  const Matrix<double> cb = r.quantizer().codebook();
  HybridD::Context ctx2;
  r.forward(h, pad, &rng, &ctx2);
  const fcm::CodebookUpdateStats st2 = r.update_codebook(ctx2, rng);
  CHECK_FALSE(st2.initialized_now);
  CHECK(r.quantizer().codebook() != cb);

  auto lo = make_latent_only(94);
  LatentOnlyD::Context lctx;
  lo.forward(h, pad, &rng, &lctx);
  lo.update_codebook(lctx, rng);  // compiles and does nothing
  CHECK(lo.forward(h, pad, nullptr).commit == 0.0);
}

TEST_CASE("Table 3's three rows instantiate with the paper's widths", "[repr][compose]") {
  const Index d_model = 16;
  fcm::HybridRepr<float> hybrid(fcm::table3_hybrid_config<float>(d_model));
  fcm::LatentOnlyRepr<float> latent(fcm::table3_latent_only_config<float>(d_model));
  fcm::TokenOnlyRepr<float> token(fcm::table3_token_only_config<float>(d_model));
  CHECK(hybrid.config().token_dim == 64);
  CHECK(hybrid.config().latent_dim == 192);
  CHECK(hybrid.quantizer().config().code_dim == 64);
  CHECK(hybrid.quantizer().config().codebook_size == 1024);
  CHECK(hybrid.quantizer().config().scales == std::vector<Index>{8, 4, 2, 1});
  CHECK(token.quantizer().config().code_dim == 256);
  fcm::initialize<float>(hybrid, 1);
  fcm::initialize<float>(latent, 2);
  fcm::initialize<float>(token, 3);
  const Padding pad(8, {8, 5});
  const Matrix<float> h = random_matrix(16, d_model, 101).cast<float>();
  fcm::Rng rng(7);
  fcm::HybridRepr<float>::Context hc;
  const auto ho = hybrid.forward(h, pad, &rng, &hc);
  hybrid.update_codebook(hc, rng);  // fills the codebook from the batch
  const auto ho2 = hybrid.forward(h, pad, &rng);
  const auto lo = latent.forward(h, pad, &rng);
  const auto to = token.forward(h, pad, &rng);
  for (const Matrix<float>* z : {&ho.z, &ho2.z, &lo.z, &to.z}) {
    CHECK(z->rows() == 16);
    CHECK(z->cols() == 256);
    CHECK(z->allFinite());
  }
  CHECK(ho2.commit > 0.0f);
  CHECK(lo.kl > 0.0f);
  CHECK(fcm::parameter_count<float>(latent) == 2 * (d_model * 256 + 256));
}

TEST_CASE("Inconsistent configs and shapes are refused with the component named", "[repr][compose]") {
  auto cfg = HybridD::Config::make(kModel, kTok, kLat);
  cfg.quantizer.code_dim = kTok + 1;
  CHECK_THROWS_WITH(HybridD(cfg), Catch::Contains("Hybrid: the quantizer's code_dim"));
  cfg = HybridD::Config::make(kModel, kTok, kLat);
  cfg.latent.in = kModel + 1;
  CHECK_THROWS_WITH(HybridD(cfg), Catch::Contains("latent branch's input width"));
  cfg = HybridD::Config::make(kModel, kTok, kLat);
  cfg.coupling.latent_dim = kLat + 2;
  CHECK_THROWS_WITH(HybridD(cfg), Catch::Contains("coupling's latent_dim"));
  auto lcfg = LatentOnlyD::Config::make(kModel, 5);
  lcfg.latent.dim = 4;
  CHECK_THROWS_AS(LatentOnlyD(lcfg), fcm::ShapeError);

  auto r = make_hybrid<HybridD>(111);
  const Padding pad = Padding::full(2, 4);
  CHECK_THROWS_WITH(r.forward(random_matrix(8, kModel + 1, 1), pad, nullptr), Catch::Contains("Hybrid.forward h"));
  CHECK_THROWS_AS(r.forward(random_matrix(7, kModel, 1), pad, nullptr), fcm::ShapeError);
  HybridD::Context ctx;
  r.forward(random_matrix(8, kModel, 1), pad, nullptr, &ctx);
  CHECK_THROWS_WITH(r.backward(ctx, random_matrix(8, 3, 1)), Catch::Contains("Hybrid.backward dz"));
}
