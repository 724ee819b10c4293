// Generation metrics (R-precision, MM-Dist, FID, diversity, MModality, intervals) against the NumPy/SciPy
// reference of tests/parity/gen_metrics.py, that they can fail, and the physical metrics on hand-made joint
// tracks (include/fcm/eval/metrics.hpp).
#include <fcm/eval/metrics.hpp>

#include "parity/fixture.hpp"

#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numeric>
#include <set>
#include <string>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::parity::Fixture;
using Catch::Matchers::Contains;
namespace ev = fcm::eval;

namespace {

constexpr double kTol = 1e-9;

bool close(double got, double want, double tol = kTol) { return std::abs(got - want) <= tol * std::max(1.0, std::abs(want)); }

std::vector<Index> indices(const Fixture& fx, const std::string& key) { return fx.integers(key); }

// gen_metrics.py's splitmix_uniform: splitmix64 of a counter, 53 bits to [0, 1); integer arithmetic, so both
// sides draw the same numbers without storing them.
Matrix<double> splitmix_uniform(std::uint64_t seed, Index rows, Index cols) {
  Matrix<double> m(rows, cols);
  for (Index i = 0; i < rows * cols; ++i) {
    std::uint64_t z = seed + (static_cast<std::uint64_t>(i) + 1) * 0x9E3779B97F4A7C15ULL;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    z ^= z >> 31;
    m.data()[i] = static_cast<double>(z >> 11) * (1.0 / 9007199254740992.0);
  }
  return m;
}

Matrix<double> gaussian(fcm::Rng& rng, Index rows, Index cols, double mean = 0.0) {
  Matrix<double> m(rows, cols);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = rng.normal(mean, 1.0);
  return m;
}

// A standing SMPL-22 figure: every joint at its own fixed place, the feet (ankles 7, 8 at 8 cm, toes 10, 11
// on the floor) apart from the rest at 0.5 m and up.
Matrix<double> standing(Index frames) {
  Matrix<double> j(frames, 66);
  for (Index t = 0; t < frames; ++t)
    for (Index k = 0; k < 22; ++k) {
      j(t, 3 * k) = 0.01 * static_cast<double>(k);
      j(t, 3 * k + 1) = 0.5 + 0.05 * static_cast<double>(k);
      j(t, 3 * k + 2) = -0.02 * static_cast<double>(k);
    }
  for (int k : {7, 8}) j.col(3 * k + 1).setConstant(0.08);
  for (int k : {10, 11}) j.col(3 * k + 1).setConstant(0.0);
  return j;
}

}  // namespace

TEST_CASE("euclidean_distance_matrix matches the original's formula and clamps rounding below zero", "[eval][metrics]") {
  const Fixture fx("metrics_small");
  const Matrix<double> text = fx.matrix("text"), motion = fx.matrix("motion");
  Fixture::check_close("dist", ev::euclidean_distance_matrix(text.topRows(40), motion.topRows(24)), fx.matrix("dist"), kTol);
  // identical rows: the expanded square may round below zero; the result must be a number, and tiny
  const Matrix<double> same = Matrix<double>::Constant(3, 16, 1.0 / 3.0);
  const Matrix<double> d = ev::euclidean_distance_matrix(same, same);
  CHECK(d.allFinite());
  CHECK(d.maxCoeff() < 1e-6);
  CHECK_THROWS_AS(ev::euclidean_distance_matrix(text, Matrix<double>::Zero(2, 15)), fcm::ShapeError);
}

TEST_CASE("r_precision and MM-Dist match the reference over whole batches of 32", "[eval][metrics]") {
  const Fixture fx("metrics_small");
  const Matrix<double> text = fx.matrix("text"), motion = fx.matrix("motion");
  const ev::RPrecision r = ev::r_precision(text, motion);
  CHECK(r.rows == 96);
  CHECK(r.dropped == 4);
  const auto counts = indices(fx, "r_counts");
  REQUIRE(r.counts.size() == 3);
  CHECK(r.counts == counts);
  const Matrix<double> top = fx.matrix("r_top");
  for (Index k = 0; k < 3; ++k) CHECK(close(r.top[static_cast<size_t>(k)], top(0, k)));
  CHECK(close(r.mm_dist, fx.scalar("mm_dist")));
  // cumulative: top-2 includes top-1
  CHECK(r.counts[0] <= r.counts[1]);
  CHECK(r.counts[1] <= r.counts[2]);
  // the dropped rows do not matter, whatever they hold
  Matrix<double> junk = motion;
  junk.bottomRows(4).setConstant(1e3);
  CHECK(ev::r_precision(text, junk).counts == counts);
}

TEST_CASE("r_precision resolves exact ties by the lower index, as a stable argsort", "[eval][metrics]") {
  // every motion of the batch the same: all 32 distances of a text tie, so motion i has rank i
  fcm::Rng rng(3);
  const Matrix<double> text = gaussian(rng, 64, 8);
  const Matrix<double> motion = Matrix<double>::Constant(64, 8, 0.25);
  const ev::RPrecision r = ev::r_precision(text, motion, 32, 5);
  CHECK(r.counts == std::vector<Index>{2, 4, 6, 8, 10});  // per batch: ranks 0..4 are texts 0..4
}

TEST_CASE("r_precision refuses bad settings and shapes", "[eval][metrics]") {
  const Matrix<double> x = Matrix<double>::Zero(64, 4);
  CHECK_THROWS_AS(ev::r_precision(x, x, 0), fcm::ConfigError);
  CHECK_THROWS_AS(ev::r_precision(x, x, 32, 0), fcm::ConfigError);
  CHECK_THROWS_AS(ev::r_precision(x, x, 4, 5), fcm::ConfigError);
  CHECK_THROWS_AS(ev::r_precision(x, Matrix<double>::Zero(64, 5)), fcm::ShapeError);
  CHECK_THROWS_AS(ev::r_precision(x.topRows(31), x.topRows(31)), fcm::ShapeError);
  Matrix<double> nan = x;
  nan(3, 1) = std::nan("");
  CHECK_THROWS_WITH(ev::r_precision(nan, x), Contains("non-finite"));
}

TEST_CASE("activation_statistics and frechet_distance match np.cov and scipy.linalg.sqrtm", "[eval][metrics]") {
  const Fixture fx("metrics_small");
  const ev::ActivationStatistics m = ev::activation_statistics(fx.matrix("motion").topRows(96));
  const ev::ActivationStatistics r = ev::activation_statistics(fx.matrix("real"));
  Fixture::check_close("mu motion", m.mu, fx.matrix("mu_motion"), kTol);
  Fixture::check_close("sigma motion", m.sigma, fx.matrix("sigma_motion"), kTol);
  Fixture::check_close("mu real", r.mu, fx.matrix("mu_real"), kTol);
  Fixture::check_close("sigma real", r.sigma, fx.matrix("sigma_real"), kTol);
  CHECK(close(ev::frechet_distance(r, m), fx.scalar("fid")));
  CHECK(close(ev::frechet_distance(m, r), fx.scalar("fid")));  // symmetric, like the Frechet distance
  CHECK(close(ev::fid(fx.matrix("real"), fx.matrix("motion").topRows(96)), fx.scalar("fid")));
  CHECK(std::abs(ev::frechet_distance(m, m)) < 1e-9);
}

TEST_CASE("the metrics match the reference on 512-wide embeddings", "[eval][metrics]") {
  const Fixture fx("metrics_d512");
  const Index n = 640, d = 512;
  const Matrix<double> w = (splitmix_uniform(1, d, d).array() - 0.5).matrix() / std::sqrt(double(d));
  const Matrix<double> text = (splitmix_uniform(2, n, d).array() - 0.5).matrix() * w;
  const Matrix<double> motion = text + 4.0 * ((splitmix_uniform(3, n, d).array() - 0.5).matrix() * w);
  const Matrix<double> real = (1.1 * ((splitmix_uniform(4, 704, d).array() - 0.5).matrix() * w)).array() + 0.01;
  Fixture::check_close("construction", motion.topLeftCorner(3, 5), fx.matrix("corner"), 1e-12);
  Fixture::check_close("dist corner", ev::euclidean_distance_matrix(text.topRows(4), motion.topRows(4)),
                       fx.matrix("dist_corner"), kTol);
  const ev::RPrecision r = ev::r_precision(text, motion);
  CHECK(r.rows == 640);
  CHECK(r.dropped == 0);
  CHECK(r.counts == indices(fx, "r_counts"));
  CHECK(close(r.mm_dist, fx.scalar("mm_dist")));
  const ev::ActivationStatistics sr = ev::activation_statistics(real), sm = ev::activation_statistics(motion);
  CHECK(close(sr.sigma.trace(), fx.scalar("trace_sigma_real")));
  CHECK(close(sm.sigma.trace(), fx.scalar("trace_sigma_motion")));
  // ill-conditioned covariances (condition ~1e7): the smallest eigenvalues of sqrt(S1) S2 sqrt(S1) are near
  // 1e-16 and their roots still count at this tolerance, so none may be dropped as rounding
  const double fid = ev::frechet_distance(sr, sm), want = fx.scalar("fid");
  INFO("fid " << fid << " reference " << want);
  CHECK(close(fid, want));
  CHECK(close(ev::diversity(motion, indices(fx, "div_first"), indices(fx, "div_second")), fx.scalar("diversity")));
}

TEST_CASE("diversity and MModality match the reference on the same index lists", "[eval][metrics]") {
  const Fixture fx("metrics_small");
  const Matrix<double> motion = fx.matrix("motion").topRows(96);
  CHECK(close(ev::diversity(motion, indices(fx, "div_first"), indices(fx, "div_second")), fx.scalar("diversity")));
  const Matrix<double> mm = fx.matrix("mm");  // [6 * 12, 16], caption-major
  const auto first = indices(fx, "mm_first"), second = indices(fx, "mm_second");
  CHECK(close(ev::multimodality(mm, 12, first, second), fx.scalar("mmodality")));
  std::vector<Matrix<double>> per_caption;
  for (Index c = 0; c < 6; ++c) per_caption.emplace_back(mm.middleRows(c * 12, 12));
  CHECK(close(ev::multimodality(per_caption, first, second), fx.scalar("mmodality")));
  CHECK_THROWS_AS(ev::diversity(motion, {0, 1}, {2}), fcm::ShapeError);
  CHECK_THROWS_AS(ev::diversity(motion, {0, 96}, {2, 3}), fcm::ShapeError);
  CHECK_THROWS_AS(ev::multimodality(mm, 7, first, second), fcm::ShapeError);
  per_caption[2] = Matrix<double>::Zero(11, 16);
  CHECK_THROWS_WITH(ev::multimodality(per_caption, first, second), Contains("caption 2"));
}

TEST_CASE("the Rng versions of diversity and MModality are deterministic and draw distinct indices in range",
          "[eval][metrics]") {
  fcm::Rng g(11);
  const Matrix<double> x = gaussian(g, 301, 16);
  fcm::Rng a(5), b(5), c(6);
  const double da = ev::diversity(x, 300, a), db = ev::diversity(x, 300, b), dc = ev::diversity(x, 300, c);
  CHECK(da == db);
  CHECK(da != dc);
  CHECK(da > 4.0);  // two N(0, I_16) rows lie about sqrt(2 * 16) = 5.7 apart
  CHECK(da < 7.0);
  fcm::Rng r(9);
  for (int trial = 0; trial < 20; ++trial) {
    const auto idx = ev::choose_without_replacement(30, 10, r);
    REQUIRE(idx.size() == 10);
    CHECK(std::set<Index>(idx.begin(), idx.end()).size() == 10);
    CHECK(*std::min_element(idx.begin(), idx.end()) >= 0);
    CHECK(*std::max_element(idx.begin(), idx.end()) < 30);
  }
  // each of 0..29 is drawn: the choice covers the range
  std::set<Index> seen;
  for (int trial = 0; trial < 50; ++trial)
    for (Index i : ev::choose_without_replacement(30, 10, r)) seen.insert(i);
  CHECK(seen.size() == 30);
  const Matrix<double> mm = gaussian(g, 4 * 30, 8);
  fcm::Rng m1(2), m2(2);
  CHECK(ev::multimodality(mm, 30, 10, m1) == ev::multimodality(mm, 30, 10, m2));
  // the original asserts n > times and repeats > times: equality is refused too
  fcm::Rng e(0);
  CHECK_THROWS_AS(ev::diversity(x.topRows(300), 300, e), fcm::ShapeError);
  CHECK_THROWS_AS(ev::diversity(x, 0, e), fcm::ConfigError);
  CHECK_THROWS_AS(ev::multimodality(mm, 30, 30, e), fcm::ShapeError);
  CHECK_THROWS_AS(ev::choose_without_replacement(3, 4, e), fcm::ConfigError);
}

TEST_CASE("mean_ci95 is get_metric_statistics: the mean, and 1.96 np.std (ddof 0) over sqrt(n)", "[eval][metrics]") {
  const Fixture fx("metrics_small");
  const Matrix<double> reps = fx.matrix("reps");
  const std::vector<double> v(reps.data(), reps.data() + reps.size());
  const ev::MeanCi m = ev::mean_ci95(v);
  CHECK(close(m.mean, fx.scalar("rep_mean")));
  CHECK(close(m.ci95, fx.scalar("rep_ci")));
  const ev::MeanCi two = ev::mean_ci95({1.0, 3.0});  // std 1 with ddof 0
  CHECK(two.mean == 2.0);
  CHECK(close(two.ci95, 1.96 / std::sqrt(2.0), 1e-15));
  CHECK(ev::mean_ci95({4.0}).ci95 == 0.0);
  CHECK_THROWS_AS(ev::mean_ci95({}), fcm::ShapeError);
}

TEST_CASE("shuffled captions drop R-precision to chance", "[eval][metrics]") {
  // matched pairs close together: text and motion share a sample, the motion with a little noise
  fcm::Rng rng(42);
  const Index n = 3200, d = 16;
  const Matrix<double> text = gaussian(rng, n, d);
  const Matrix<double> motion = text + 0.1 * gaussian(rng, n, d);
  const ev::RPrecision matched = ev::r_precision(text, motion);
  CHECK(matched.top[0] > 0.99);
  std::vector<Index> perm(static_cast<size_t>(n));
  std::iota(perm.begin(), perm.end(), Index{0});
  for (Index i = n - 1; i > 0; --i) std::swap(perm[static_cast<size_t>(i)], perm[rng.below(static_cast<std::uint64_t>(i + 1))]);
  Matrix<double> shuffled(n, d);
  for (Index i = 0; i < n; ++i) shuffled.row(i) = text.row(perm[static_cast<size_t>(i)]);
  const ev::RPrecision chance = ev::r_precision(shuffled, motion);
  // chance is k / 32; the standard error of a fraction near 1/32 over 3200 rows is about 0.003
  INFO("shuffled top-1 " << chance.top[0] << ", top-3 " << chance.top[2]);
  CHECK(std::abs(chance.top[0] - 1.0 / 32) < 0.015);
  CHECK(std::abs(chance.top[2] - 3.0 / 32) < 0.025);
  CHECK(chance.mm_dist > 4 * matched.mm_dist);
}

TEST_CASE("FID: two halves of one Gaussian sample are near 0, a constant embedding is far", "[eval][metrics]") {
  // Two independent samples of m rows from N(0, I_d): E|mu1 - mu2|^2 = 2d/m, and the covariance term is about
  // |S1 - S2|_F^2 / 4 with E|S1 - S2|_F^2 = 2d(d+1)/m: E[FID] ~ 2d/m + d(d+1)/(2m) = 0.013 for d = 8, m = 4000.
  fcm::Rng rng(7);
  const Index d = 8, m = 4000;
  const Matrix<double> all = gaussian(rng, 2 * m, d);
  const double near = ev::fid(all.topRows(m), all.bottomRows(m));
  const double expected = 2.0 * d / m + d * (d + 1.0) / (2.0 * m);
  INFO("real vs real FID " << near << ", expected about " << expected);
  CHECK(near >= -1e-12);
  CHECK(near < 3 * expected);
  // a constant pose: every row equal, covariance 0; FID = |mu_r - c|^2 + Tr(S_r) ~ 8 + 8
  const Matrix<double> constant = Matrix<double>::Constant(m, d, 1.0);
  const double far = ev::fid(all.topRows(m), constant);
  INFO("constant vs real FID " << far);
  CHECK(std::isfinite(far));
  CHECK(far > 100 * expected);
  CHECK(std::abs(far - 16.0) < 1.0);
  // a shifted Gaussian: FID ~ |shift|^2 = d
  const Matrix<double> shifted = gaussian(rng, m, d, 1.0);
  CHECK(std::abs(ev::fid(all.topRows(m), shifted) - 8.0) < 0.5);
}

TEST_CASE("FID stays exact and finite on singular covariances", "[eval][metrics]") {
  // 6 samples in 10 dimensions: rank 5, the product singular (where the original has to retry with eps)
  fcm::Rng rng(1);
  const Matrix<double> x = gaussian(rng, 6, 10);
  const ev::ActivationStatistics s = ev::activation_statistics(x);
  // each of the 5 null directions returns rounding of about d * eps * lambda_max, whose root is ~1e-7 relative
  const double self = ev::frechet_distance(s, s);
  INFO("rank-deficient self FID " << self << ", trace " << s.sigma.trace());
  CHECK(std::isfinite(self));
  CHECK(std::abs(self) < 1e-6 * s.sigma.trace());
  // commuting diagonal covariances: Tr sqrt(S1 S2) = sum sqrt(a_i b_i), zeros included
  Matrix<double> a = Matrix<double>::Zero(3, 3), b = Matrix<double>::Zero(3, 3);
  a.diagonal() << 4.0, 0.0, 1.0;
  b.diagonal() << 1.0, 9.0, 0.0;
  const fcm::RowVector<double> z = fcm::RowVector<double>::Zero(3);
  CHECK(close(ev::frechet_distance(z, a, z, b), 5.0 + 10.0 - 2.0 * 2.0, 1e-12));
  CHECK_THROWS_AS(ev::frechet_distance(z, a, fcm::RowVector<double>::Zero(2), b), fcm::ShapeError);
  Matrix<double> asym = a;
  asym(0, 1) = 1.0;
  CHECK_THROWS_WITH(ev::frechet_distance(z, asym, z, b), Contains("symmetric"));
  CHECK_THROWS_AS(ev::activation_statistics(x.topRows(1)), fcm::ShapeError);
}

TEST_CASE("diversity of identical rows is 0", "[eval][metrics]") {
  const Matrix<double> same = Matrix<double>::Constant(301, 512, 0.37);
  fcm::Rng rng(0);
  CHECK(ev::diversity(same, 300, rng) == 0.0);
  std::vector<Matrix<double>> mm(3, Matrix<double>::Constant(30, 16, -2.0));
  CHECK(ev::multimodality(mm, 10, rng) == 0.0);
}

TEST_CASE("generation_metrics runs the original's loop: whole batches, FID against real, diversity", "[eval][metrics]") {
  const Fixture fx("metrics_small");
  const Matrix<double> text = fx.matrix("text"), motion = fx.matrix("motion"), real = fx.matrix("real");
  fcm::Rng a(4), b(4);
  ev::GenerationOptions opt;
  opt.diversity_times = 50;
  const ev::GenerationMetrics g = ev::generation_metrics(real, motion, text, a, opt);
  CHECK(g.rows == 96);
  const Matrix<double> top = fx.matrix("r_top");
  for (Index k = 0; k < 3; ++k) CHECK(close(g.r_precision[static_cast<size_t>(k)], top(0, k)));
  CHECK(close(g.mm_dist, fx.scalar("mm_dist")));
  // real's 120 rows are cut to its 3 whole batches, as its loader's drop_last does
  CHECK(close(g.fid, ev::fid(real.topRows(96), motion.topRows(96)), 1e-12));
  CHECK(close(g.diversity, ev::diversity(motion.topRows(96), 50, b), 1e-15));
  CHECK_FALSE(g.mmodality.has_value());
  std::vector<Matrix<double>> mm;
  for (Index c = 0; c < 6; ++c) mm.emplace_back(fx.matrix("mm").middleRows(c * 12, 12));
  opt.mm_times = 5;
  fcm::Rng c(4);
  const ev::GenerationMetrics h = ev::generation_metrics(real, motion, text, mm, c, opt);
  REQUIRE(h.mmodality.has_value());
  CHECK(h.diversity == g.diversity);  // diversity draws first, then MModality
  CHECK(*h.mmodality > 0);

  // the Real row: real motions against themselves through the same function
  fcm::Rng r(1);
  const ev::GenerationMetrics self = ev::generation_metrics(motion, motion, text, r, opt);
  CHECK(std::abs(self.fid) < 1e-9);

  const ev::GenerationSummary s = ev::summarize({g, g, g});
  CHECK(s.replications == 3);
  CHECK(close(s.fid.mean, g.fid, 1e-14));
  CHECK(s.fid.ci95 < 1e-12);
  CHECK_FALSE(s.mmodality.has_value());
  CHECK(ev::summarize({h, h}).mmodality.has_value());
  CHECK_THROWS_AS(ev::summarize({g, h}), fcm::ShapeError);
  CHECK_THROWS_AS(ev::summarize({}), fcm::ShapeError);
}

TEST_CASE("foot skating: a sliding toe on the floor skates, a planted one does not", "[eval][metrics]") {
  Matrix<double> planted = standing(40);
  CHECK(ev::foot_skating_ratio(planted) == 0.0);
  Matrix<double> slide = planted;
  for (Index t = 0; t < 40; ++t) slide(t, 3 * 10) += 0.05 * static_cast<double>(t);  // left toe 5 cm a frame
  CHECK(ev::foot_skating_ratio(slide) == 1.0);
  // the same slide lifted above the contact height is a swing, not a skate
  Matrix<double> swing = slide;
  swing.col(3 * 10 + 1).setConstant(0.06);
  CHECK(ev::foot_skating_ratio(swing) == 0.0);
  // sliding during the second half only: 20 of the 39 transitions
  Matrix<double> half = planted;
  for (Index t = 20; t < 40; ++t) half(t, 3 * 11 + 2) += 0.03 * static_cast<double>(t - 19);
  CHECK(ev::foot_skating_ratio(half) == Approx(20.0 / 39.0));
  // 2 cm a frame: 0.4 m/s at 20 fps is under 0.5 m/s; the same 2 cm a frame at 40 fps is 0.8 m/s
  Matrix<double> slow = planted;
  for (Index t = 0; t < 40; ++t) slow(t, 3 * 10) += 0.02 * static_cast<double>(t);
  CHECK(ev::foot_skating_ratio(slow, 20.0) == 0.0);
  CHECK(ev::foot_skating_ratio(slow, 40.0) == 1.0);
  ev::PhysicalThresholds th;
  th.skate_step_m = 0.01;
  CHECK(ev::foot_skating_ratio(slow, 20.0, th) == 1.0);
  CHECK_THROWS_AS(ev::foot_skating_ratio(planted.topRows(1)), fcm::ShapeError);
  CHECK_THROWS_AS(ev::foot_skating_ratio(Matrix<double>::Zero(5, 63)), fcm::ShapeError);
  CHECK_THROWS_AS(ev::foot_skating_ratio(planted, 0.0), fcm::ConfigError);
  th.contact_height_m = -1;
  CHECK_THROWS_AS(ev::foot_skating_ratio(planted, 20.0, th), fcm::ConfigError);
}

TEST_CASE("floor penetration: mean depth of the lowest foot joint and the frames deeper than 1 cm", "[eval][metrics]") {
  Matrix<double> j = standing(10);
  ev::FloorPenetration p = ev::floor_penetration(j);
  CHECK(p.mean_m == 0.0);
  CHECK(p.ratio == 0.0);
  for (Index t = 0; t < 4; ++t) j(t, 3 * 11 + 1) = -0.03;  // right toe 3 cm under the floor in frames 0..3
  j(5, 3 * 8 + 1) = -0.005;                                  // right ankle 5 mm under in frame 5: shallow
  p = ev::floor_penetration(j);
  CHECK(p.mean_m == Approx((4 * 0.03 + 0.005) / 10.0));
  CHECK(p.ratio == Approx(0.4));
  const ev::PhysicalMetrics all = ev::physical_metrics(j);
  CHECK(all.penetration_m == p.mean_m);
  CHECK(all.penetration_ratio == p.ratio);
}

TEST_CASE("jerk: zero for constant acceleration, 6c for the cubic c t^3", "[eval][metrics]") {
  const double fps = 20.0;
  Matrix<double> quad = standing(30), cubic = standing(30);
  for (Index t = 0; t < 30; ++t) {
    const double s = static_cast<double>(t) / fps;
    for (Index k = 0; k < 22; ++k) {
      quad(t, 3 * k) += 0.5 * 9.81 * s * s + 0.3 * s;  // constant acceleration along x
      cubic(t, 3 * k + 2) += 2.0 * s * s * s;           // jerk 12 m/s^3 along z
    }
  }
  CHECK(ev::mean_jerk(standing(8), fps) == 0.0);
  CHECK(ev::mean_jerk(quad, fps) < 1e-8);
  CHECK(ev::mean_jerk(cubic, fps) == Approx(12.0).epsilon(1e-9));
  // the same cubic sampled at 40 fps has the same jerk: fps^3 turns differences into m/s^3
  Matrix<double> fast = standing(30);
  for (Index t = 0; t < 30; ++t)
    for (Index k = 0; k < 22; ++k) fast(t, 3 * k + 2) += 2.0 * std::pow(static_cast<double>(t) / 40.0, 3);
  CHECK(ev::mean_jerk(fast, 40.0) == Approx(12.0).epsilon(1e-9));
  CHECK_THROWS_AS(ev::mean_jerk(quad.topRows(3)), fcm::ShapeError);
}
