// Token branch: fcm::MultiScaleRvq (include/fcm/repr/quantizer.hpp). Straight-through and commitment-loss
// gradients, reconstruction over scales, exact reproduction, padding, EMA codebook updates, usage statistics.
#include <fcm/repr/quantizer.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>


using fcm::Index;
using fcm::Matrix;
using fcm::MultiScaleRvq;
using fcm::MultiScaleRvqConfig;
using fcm::Padding;
using Q = MultiScaleRvq<double>;

namespace {

MultiScaleRvqConfig small_config(Index k, Index d, std::vector<Index> scales = {8, 4, 2, 1}) {
  MultiScaleRvqConfig cfg;
  cfg.codebook_size = k;
  cfg.code_dim = d;
  cfg.scales = std::move(scales);
  return cfg;
}

// Inputs that sit on a code at every position with a small offset: each r_down row is then far from the
// Voronoi boundaries, so finite-difference steps never change a code.
Matrix<double> near_codes(const Matrix<double>& codebook, const Padding& pad, std::uint64_t seed, double noise) {
  fcm::Rng rng(seed);
  Matrix<double> z = Matrix<double>::Zero(pad.rows(), codebook.cols());
  for (Index i = 0; i < z.rows(); ++i) {
    if (!pad.valid(i)) {
      for (Index j = 0; j < z.cols(); ++j) z(i, j) = 100.0 * rng.normal();  // garbage the quantiser must ignore
      continue;
    }
    z.row(i) = codebook.row(static_cast<Index>(rng.below(static_cast<std::uint64_t>(codebook.rows()))));
    for (Index j = 0; j < z.cols(); ++j) z(i, j) += noise * rng.normal();
  }
  return z;
}

Q with_codebook(const MultiScaleRvqConfig& cfg, const Matrix<double>& cb) {
  Q q(cfg);
  q.set_codebook(cb);
  return q;
}

}  // namespace

TEST_CASE("MultiScaleRvq: config and shape errors name the layer and the argument", "[repr][quantizer]") {
  CHECK_THROWS_AS(Q(small_config(0, 4)), fcm::ShapeError);
  CHECK_THROWS_AS(Q(small_config(4, 4, {})), fcm::ShapeError);
  CHECK_THROWS_AS(Q(small_config(4, 4, {2, 0})), fcm::ShapeError);
  Q q(small_config(4, 3));
  const Padding pad = Padding::full(2, 5);
  CHECK_THROWS_WITH(q.forward(Matrix<double>::Zero(10, 4), pad), Catch::Contains("MultiScaleRvq.forward z_e"));
  CHECK_THROWS_AS(q.forward(Matrix<double>::Zero(9, 3), pad), fcm::ShapeError);
  CHECK_THROWS_WITH(q.set_codebook(Matrix<double>::Zero(3, 3)), Catch::Contains("set_codebook"));
  auto out = q.forward(Matrix<double>::Zero(10, 3), pad);
  out.codes[1].ids[0] = 7;
  CHECK_THROWS_WITH(q.dequantize(out.codes, pad), Catch::Contains("outside [0, 4)"));
  CHECK_THROWS_AS(q.dequantize(out.codes, Padding::full(2, 6)), fcm::ShapeError);
}

TEST_CASE("MultiScaleRvq: the codebook is named, frozen state", "[repr][quantizer]") {
  Q q(small_config(5, 3));
  const auto params = fcm::named_parameters<double>(q, "token.");
  REQUIRE(params.size() == 3);
  CHECK(params[0].first == "token.codebook");
  CHECK(params[1].first == "token.code_sum");
  CHECK(params[2].first == "token.code_count");
  CHECK(params[0].second->shape == std::vector<Index>{5, 3});
  CHECK(params[2].second->shape == std::vector<Index>{5});
  for (auto& [n, p] : params) CHECK_FALSE(p->trainable);
  CHECK_FALSE(q.initialized());
  q.set_codebook(Matrix<double>::Ones(5, 3));
  CHECK(q.initialized());
}

TEST_CASE("MultiScaleRvq: straight-through gradient is exactly dz_q + w * dcommit, masked", "[repr][quantizer]") {
  const auto cfg = small_config(6, 4);
  const Q q = with_codebook(cfg, fcm::testing::random_matrix(6, 4, 1));
  const Padding pad(9, {9, 5});
  const Matrix<double> z = fcm::testing::random_matrix(18, 4, 2);
  Q::Context ctx;
  const auto out = q.forward(z, pad, nullptr, &ctx);
  const Matrix<double> dz = fcm::testing::random_matrix(18, 4, 3);
  const Matrix<double> ste = q.backward(ctx, dz, 0.0);
  const Matrix<double> dcommit = q.backward(ctx, Matrix<double>::Zero(18, 4), 1.0);
  const double w = 0.37;
  const Matrix<double> total = q.backward(ctx, dz, w);
  for (Index i = 0; i < 18; ++i) {
    INFO("row " << i);
    if (pad.valid(i)) {
      CHECK(ste.row(i) == dz.row(i));  // identity through the straight-through estimator
    } else {
      CHECK(ste.row(i).isZero(0.0));
      CHECK(dcommit.row(i).isZero(0.0));
      CHECK(out.z_q.row(i).isZero(0.0));
    }
  }
  CHECK(total == Matrix<double>(ste + w * dcommit));
  CHECK(dcommit.norm() > 0.0);
}

TEST_CASE("MultiScaleRvq: commitment-loss gradient matches finite differences", "[repr][quantizer]") {
  const auto cfg = small_config(8, 3);
  const Matrix<double> cb = fcm::testing::random_matrix(8, 3, 11, 2.0);
  const Q q = with_codebook(cfg, cb);
  const Padding pad(10, {10, 7, 3});
  const Matrix<double> z = near_codes(cb, pad, 12, 0.05);
  const auto codes0 = q.forward(z, pad).codes;
  fcm::testing::NoParameters none;
  fcm::testing::GradCheckOptions opt;
  opt.check_interleaved = true;
  const auto rep = fcm::testing::check_gradients(
      none, {z},
      [&](const std::vector<Matrix<double>>& in) {
        Q::Context c;
        const auto out = q.forward(in[0], pad, nullptr, &c);
        return std::pair<Matrix<double>, Q::Context>(Matrix<double>::Constant(1, 1, out.commit_loss), std::move(c));
      },
      [&](const Q::Context& c, const Matrix<double>& dy) {
        return std::vector<Matrix<double>>{q.backward(c, Matrix<double>::Zero(pad.rows(), 3), dy(0, 0))};
      },
      opt);
  CHECK(rep);
  INFO(rep);
  CHECK(rep.checked == z.size());
  // The argmin really was fixed: a step of eps changes no code.
  Matrix<double> zp = z.array() + 1e-6;
  const auto codes1 = q.forward(zp, pad).codes;
  for (size_t s = 0; s < codes0.size(); ++s) CHECK(codes0[s].ids == codes1[s].ids);
}

TEST_CASE("MultiScaleRvq: adding scales never increases the residual on data near codes", "[repr][quantizer]") {
  // A zero code lets a scale with nothing left to explain add nothing.
  for (std::uint64_t seed = 1; seed <= 5; ++seed) {
    Matrix<double> cb = fcm::testing::random_matrix(16, 4, 100 + seed);
    cb.row(0).setZero();
    const Padding pad(16, {16, 12, 9});
    // z = a coarse code sequence + finer code detail + noise: what multi-scale quantisation models.
    const Matrix<double> coarse = near_codes(cb, Padding(2, {2, 2, 2}), seed, 0.0);
    Matrix<double> z = near_codes(cb, pad, 200 + seed, 0.02) * 0.3;
    for (Index b = 0; b < 3; ++b)
      for (Index t = 0; t < pad.length(b); ++t) z.row(b * 16 + t) += coarse.row(b * 2 + (2 * t) / pad.length(b));
    double prev = 0.0;
    for (Index b = 0; b < 3; ++b) prev += z.middleRows(b * 16, pad.length(b)).squaredNorm();
    const std::vector<Index> all = {8, 4, 2, 1};
    for (size_t k = 1; k <= all.size(); ++k) {
      const Q q = with_codebook(small_config(16, 4, std::vector<Index>(all.begin(), all.begin() + k)), cb);
      const Matrix<double> res = z - q.forward(z, pad).z_q;
      double norm = 0.0;
      for (Index b = 0; b < 3; ++b) norm += res.middleRows(b * 16, pad.length(b)).squaredNorm();
      INFO("seed " << seed << ", " << k << " scales: residual " << norm << ", before " << prev);
      CHECK(norm <= prev + 1e-12);
      prev = norm;
    }
  }
}

TEST_CASE("MultiScaleRvq: a constant sequence equal to one code is reproduced exactly", "[repr][quantizer]") {
  // Dyadic values and n = 8 with power-of-two scales keep every resampling weight a power of two, so the
  // arithmetic is exact; the zero code absorbs the (exactly zero) residual after the first scale.
  Matrix<double> cb(4, 3);
  cb << 0.0, 0.0, 0.0, 0.5, -1.25, 2.0, -3.0, 0.75, 0.125, 1.0, 1.0, -1.0;
  const Q q = with_codebook(small_config(4, 3), cb);
  const Padding pad(8, {8});
  const Matrix<double> z = cb.row(1).replicate(8, 1);
  Q::Context ctx;
  const auto out = q.forward(z, pad, nullptr, &ctx);
  CHECK(out.z_q == z);
  CHECK(out.commit_loss == 0.0);
  CHECK(out.codes[0].ids == std::vector<Index>{1});
  CHECK(out.codes[1].ids == std::vector<Index>{0, 0});
  CHECK(out.codes[3].ids == std::vector<Index>(8, 0));
  CHECK(q.backward(ctx, Matrix<double>::Zero(8, 3), 1.0).isZero(0.0));
}

TEST_CASE("MultiScaleRvq: padded rows are inert and samples are independent", "[repr][quantizer]") {
  const Matrix<double> cb = fcm::testing::random_matrix(10, 3, 7);
  const Q q = with_codebook(small_config(10, 3), cb);
  const Padding pad(9, {9, 4, 0, 1});
  const Matrix<double> z = near_codes(cb, pad, 8, 0.3);
  Matrix<double> z2 = z;
  for (Index i = 0; i < z2.rows(); ++i)
    if (!pad.valid(i)) z2.row(i).setConstant(-55.0);
  Q::Context c1, c2;
  const auto a = q.forward(z, pad, nullptr, &c1);
  const auto b = q.forward(z2, pad, nullptr, &c2);
  CHECK(a.z_q == b.z_q);
  CHECK(a.commit_loss == b.commit_loss);
  CHECK(c1.dcommit == c2.dcommit);
  CHECK(c1.vectors == c2.vectors);
  for (size_t s = 0; s < a.codes.size(); ++s) CHECK(a.codes[s].ids == b.codes[s].ids);
  // Layout of the codes: max(1, n / s) per sample, -1 in the padded slots, nothing for an empty sample.
  CHECK(a.codes[0].padding.time == 1);
  CHECK(a.codes[0].padding.lengths == std::vector<Index>{1, 1, 0, 1});
  CHECK(a.codes[1].padding.lengths == std::vector<Index>{2, 1, 0, 1});
  CHECK(a.codes[2].padding.lengths == std::vector<Index>{4, 2, 0, 1});
  CHECK(a.codes[1].ids[3] == -1);
  CHECK(a.vectors == (1 + 1 + 1) + (2 + 1 + 1) + (4 + 2 + 1) + (9 + 4 + 1));
  // Each sample alone gives the same rows.
  for (Index s = 0; s < 4; ++s) {
    const Index n = pad.length(s);
    if (n == 0) continue;
    const auto alone = q.forward(z.middleRows(s * 9, n), Padding(n, {n}));
    CHECK((alone.z_q - a.z_q.middleRows(s * 9, n)).cwiseAbs().maxCoeff() == 0.0);
  }
  // Decoding the codes reproduces z_q exactly.
  CHECK(q.dequantize(a.codes, pad) == a.z_q);
}

TEST_CASE("MultiScaleRvq: the EMA update moves used codes toward their vectors", "[repr][quantizer]") {
  auto cfg = small_config(6, 3, {2, 1});
  cfg.ema_decay = 0.8;
  cfg.reset = fcm::DeadCodeReset::Never;
  const Matrix<double> cb = fcm::testing::random_matrix(6, 3, 21, 2.0);
  Q q = with_codebook(cfg, cb);
  const Padding pad = Padding::full(2, 6);
  const Matrix<double> z = near_codes(cb, pad, 22, 0.4);
  Q::Context ctx;
  q.forward(z, pad, nullptr, &ctx);
  fcm::Rng rng(3);
  const auto st = q.update_codebook(ctx, rng);
  CHECK_FALSE(st.initialized_now);
  CHECK(st.reset_codes == 0);
  for (Index k = 0; k < 6; ++k) {
    Matrix<double> sum = Matrix<double>::Zero(1, 3);
    double n = 0.0;
    for (size_t i = 0; i < ctx.ids.size(); ++i)
      if (ctx.ids[i] == k) {
        sum += ctx.vectors.row(static_cast<Index>(i));
        n += 1.0;
      }
    INFO("code " << k << " assigned " << n << " vectors");
    // set_codebook made code_sum = codebook, count = 1.
    const Matrix<double> want = (0.8 * cb.row(k) + 0.2 * sum) / (0.8 + 0.2 * n);
    CHECK((q.codebook().row(k) - want).cwiseAbs().maxCoeff() < 1e-14);
    CHECK(q.code_count()(0, k) == Approx(0.8 + 0.2 * n));
    if (n > 0) {
      const Matrix<double> mean = sum / n;
      CHECK((q.codebook().row(k) - mean).norm() < (cb.row(k) - mean).norm());
    } else {
      // Unused: code_sum and code_count decay together, so the ratio (the code) stays, up to rounding.
      CHECK((q.codebook().row(k) - cb.row(k)).cwiseAbs().maxCoeff() < 1e-14);
    }
  }
}

TEST_CASE("MultiScaleRvq: dead codes are reset to batch vectors, deterministically per seed", "[repr][quantizer]") {
  auto cfg = small_config(8, 2, {1});
  cfg.reset = fcm::DeadCodeReset::Always;
  Matrix<double> cb(8, 2);
  cb << 0, 0, 10, 10, -10, 10, 10, -10, 50, 50, 60, 60, 70, 70, 80, 80;
  const Padding pad = Padding::full(1, 6);
  Matrix<double> z(6, 2);
  z << 0.1, 0, 10, 9.9, -10, 10.2, 0, 0.2, 10.1, 10, 9.8, -10;  // codes 4..7 unused
  auto run = [&](std::uint64_t seed, fcm::DeadCodeReset policy) {
    auto c = cfg;
    c.reset = policy;
    Q q = with_codebook(c, cb);
    Q::Context ctx;
    q.forward(z, pad, nullptr, &ctx);
    // Counts start at 1: after one step an unused code has 0.99 < 1 and is dead.
    fcm::Rng rng(seed);
    const auto st = q.update_codebook(ctx, rng);
    return std::make_pair(Matrix<double>(q.codebook()), st);
  };
  const auto [a, sa] = run(5, fcm::DeadCodeReset::Always);
  const auto [b, sb] = run(5, fcm::DeadCodeReset::Always);
  const auto [c, sc] = run(6, fcm::DeadCodeReset::Always);
  CHECK(sa.reset_codes == 4);
  CHECK(sa.ema_usage == Approx(4.0 / 8.0));
  CHECK(a == b);
  CHECK(a != c);
  // Reset codes are batch vectors (6 < 8 vectors: tiled with noise of std 0.01 / sqrt(2), MoMask's _tile).
  for (Index k = 4; k < 8; ++k) {
    double best = 1e9;
    for (Index i = 0; i < 6; ++i) best = std::min(best, (a.row(k) - z.row(i)).norm());
    CHECK(best < 0.05);
  }
  // Live codes are not touched by the reset.
  const auto [n, sn] = run(5, fcm::DeadCodeReset::Never);
  CHECK(sn.reset_codes == 0);
  CHECK(a.topRows(4) == n.topRows(4));
  CHECK(n.bottomRows(4) == cb.bottomRows(4));
  // MoMask++'s policy resets only for batches of more than 5 * K vectors: 6 <= 40.
  const auto [m, sm] = run(5, fcm::DeadCodeReset::IfEnoughVectors);
  CHECK(sm.reset_codes == 0);
  CHECK(m == n);
}

TEST_CASE("MultiScaleRvq: an uninitialised codebook is filled from the first batch", "[repr][quantizer]") {
  const Padding pad(5, {5, 3});
  const Matrix<double> z = fcm::testing::random_matrix(10, 3, 31);
  SECTION("more vectors than codes: the first K batch vectors") {
    Q q(small_config(4, 3, {2, 1}));
    Q::Context ctx;
    q.forward(z, pad, nullptr, &ctx);
    fcm::Rng rng(1);
    const auto st = q.update_codebook(ctx, rng);
    CHECK(st.initialized_now);
    CHECK(q.initialized());
    CHECK(q.codebook() == ctx.vectors.topRows(4));
    CHECK(q.code_sum() == q.codebook());
    CHECK(q.code_count() == Matrix<double>::Ones(1, 4));
    // The next update is an EMA step.
    q.forward(z, pad, nullptr, &ctx);
    CHECK_FALSE(q.update_codebook(ctx, rng).initialized_now);
  }
  SECTION("fewer vectors than codes: tiled with small noise") {
    Q q(small_config(40, 3, {1}));
    Q::Context ctx;
    q.forward(z, pad, nullptr, &ctx);
    fcm::Rng rng(1);
    CHECK(q.update_codebook(ctx, rng).initialized_now);
    for (Index k = 0; k < 40; ++k) {
      const Matrix<double> diff = q.codebook().row(k) - ctx.vectors.row(k % 8);
      CHECK(diff.norm() > 0.0);
      CHECK(diff.norm() < 0.05);
    }
  }
}

TEST_CASE("MultiScaleRvq: perplexity of a uniform assignment is the number of codes used", "[repr][quantizer]") {
  Matrix<double> cb = fcm::testing::random_matrix(8, 3, 41, 3.0);
  const Q q = with_codebook(small_config(8, 3, {1}), cb);
  const Padding pad = Padding::full(2, 6);
  Matrix<double> z(12, 3);
  const Index used[] = {0, 2, 5};
  for (Index i = 0; i < 12; ++i) z.row(i) = cb.row(used[i % 3]);
  const auto out = q.forward(z, pad);
  CHECK(out.perplexity == Approx(3.0).epsilon(1e-12));
  CHECK(out.batch_usage == Approx(3.0 / 8.0));
  CHECK(out.vectors == 12);
  // A skewed assignment has lower perplexity than the number of codes it uses.
  for (Index i = 0; i < 8; ++i) z.row(i) = cb.row(0);
  CHECK(q.forward(z, pad).perplexity < 3.0);
}

TEST_CASE("MultiScaleRvq: Gumbel sampling only with a temperature and an Rng, reproducible", "[repr][quantizer]") {
  auto cfg = small_config(8, 3, {2, 1});
  const Matrix<double> cb = fcm::testing::random_matrix(8, 3, 51);
  const Padding pad = Padding::full(2, 8);
  const Matrix<double> z = fcm::testing::random_matrix(16, 3, 52);
  const Q greedy = with_codebook(cfg, cb);
  fcm::Rng r0(1);
  const auto a = greedy.forward(z, pad, &r0);  // temperature 0: the Rng is ignored
  const auto ref = greedy.forward(z, pad);
  for (size_t s = 0; s < a.codes.size(); ++s) CHECK(a.codes[s].ids == ref.codes[s].ids);
  cfg.sample_temperature = 5.0;
  const Q hot = with_codebook(cfg, cb);
  fcm::Rng r1(9), r2(9);
  const auto b = hot.forward(z, pad, &r1);
  const auto c = hot.forward(z, pad, &r2);
  bool differs = false;
  for (size_t s = 0; s < b.codes.size(); ++s) {
    CHECK(b.codes[s].ids == c.codes[s].ids);
    differs = differs || b.codes[s].ids != ref.codes[s].ids;
  }
  CHECK(differs);
  CHECK(hot.dequantize(b.codes, pad) == b.z_q);
}
