// The stage-1/2 kinematic losses (include/fcm/repr/kinematic_loss.hpp): gradients of every term and of the
// weighted total by finite differences, zero at pred == target, padding inert, short samples, known values.
#include <fcm/repr/kinematic_loss.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <cmath>
#include <vector>

using fcm::Index;
using fcm::KinematicLoss;
using fcm::KinematicLossConfig;
using fcm::KinematicTerm;
using fcm::Matrix;
using fcm::Padding;

namespace {

constexpr Index kD = 263;

// Random statistics: mean N(0, 0.3^2), std in [0.1, 0.6], a smaller std on dim 0 (half-angle yaw steps).
fcm::motion::Normalizer random_normalizer(std::uint64_t seed) {
  fcm::Rng rng(seed);
  fcm::RowVector<double> mean(kD), stddev(kD);
  for (Index d = 0; d < kD; ++d) {
    mean(d) = 0.3 * rng.normal();
    stddev(d) = 0.1 + 0.5 * rng.uniform();
  }
  stddev(0) = 0.15;
  return fcm::motion::Normalizer(mean, stddev);
}

fcm::motion::Normalizer identity_normalizer() {
  return fcm::motion::Normalizer(fcm::RowVector<double>::Zero(kD), fcm::RowVector<double>::Ones(kD));
}

KinematicLossConfig all_terms(bool smooth_l1, bool height) {
  KinematicLossConfig c;
  c.rec = 0.7;
  c.fk = 0.3;
  c.vel = 0.6;
  c.acc = 0.4;
  c.jerk = 0.2;
  c.global = 1.5;
  c.rec_kind = smooth_l1 ? fcm::ReconstructionKind::SmoothL1 : fcm::ReconstructionKind::Mse;
  c.smooth_l1_beta = 0.4;
  c.global_height = height;
  return c;
}

// Finite differences of a scalar loss of pred (the target is a constant).
template <class Eval>
fcm::testing::GradCheckReport check_scalar(const Matrix<double>& pred, Eval&& eval) {
  fcm::testing::NoParameters none;
  return fcm::testing::check_gradients(
      none, {pred},
      [&](const std::vector<Matrix<double>>& in) {
        fcm::Loss<double> l = eval(in[0]);
        return std::pair<Matrix<double>, Matrix<double>>(Matrix<double>::Constant(1, 1, l.value), std::move(l.grad));
      },
      [&](const Matrix<double>& grad, const Matrix<double>& dy) { return std::vector<Matrix<double>>{dy(0, 0) * grad}; });
}

const KinematicTerm kAllTerms[] = {KinematicTerm::Rec, KinematicTerm::Fk,   KinematicTerm::Vel,
                                   KinematicTerm::Acc, KinematicTerm::Jerk, KinematicTerm::Global};

}  // namespace

TEST_CASE("Kinematic loss presets carry the paper's stage weights", "[repr][kinematic]") {
  const KinematicLossConfig s1 = KinematicLossConfig::stage1(), s2 = KinematicLossConfig::stage2();
  CHECK(s1.rec == 1.0);
  CHECK(s1.fk == 0.5);
  CHECK((s1.vel == 0.0 && s1.acc == 0.0 && s1.jerk == 0.0 && s1.global == 0.0));
  CHECK(s2.rec == 1.0);
  CHECK(s2.fk == 0.1);
  CHECK(s2.vel == 0.2);
  CHECK(s2.acc == 0.05);
  CHECK(s2.jerk == 0.01);
  CHECK(s2.global == 1.0);
  CHECK(s1.rec_kind == fcm::ReconstructionKind::Mse);
  CHECK(s2.rec_kind == fcm::ReconstructionKind::Mse);
}

TEST_CASE("Every kinematic term and the weighted total pass the gradient checker", "[repr][kinematic][gradcheck]") {
  // B = 3, T = 4, lengths 4, 3, 1: padding, one jerk term, a sample without jerk, one without any difference.
  const Padding pad(4, {4, 3, 1});
  const Matrix<double> target = fcm::testing::random_matrix(pad.rows(), kD, 11);
  const Matrix<double> pred = target + fcm::testing::random_matrix(pad.rows(), kD, 12, 0.5);
  for (bool smooth : {false, true})
    for (bool height : {false, true}) {
      const KinematicLoss<double> loss(all_terms(smooth, height), random_normalizer(13));
      for (KinematicTerm which : kAllTerms) {
        // The joint terms do not depend on the reconstruction kind, only global on the height flag.
        if (smooth && which != KinematicTerm::Rec) continue;
        if (height && which != KinematicTerm::Global) continue;
        INFO("term " << static_cast<int>(which) << " smooth_l1 " << smooth << " height " << height);
        auto rep = check_scalar(pred, [&](const Matrix<double>& p) { return loss.term(which, p, target, pad); });
        INFO(rep);
        CHECK(rep.ok);
        CHECK(rep.checked == pad.rows() * kD);
      }
      INFO("total, smooth_l1 " << smooth << " height " << height);
      auto rep = check_scalar(pred, [&](const Matrix<double>& p) {
        auto r = loss(p, target, pad);
        return fcm::Loss<double>{r.total, r.grad};
      });
      INFO(rep);
      CHECK(rep.ok);
    }
}

TEST_CASE("The total is the weighted sum of the terms, value and gradient", "[repr][kinematic]") {
  const Padding pad(6, {6, 4});
  const Matrix<double> target = fcm::testing::random_matrix(pad.rows(), kD, 21);
  const Matrix<double> pred = target + fcm::testing::random_matrix(pad.rows(), kD, 22, 0.3);
  const KinematicLossConfig c = all_terms(false, false);
  const KinematicLoss<double> loss(c, random_normalizer(23));
  const auto r = loss(pred, target, pad);
  const double w[] = {c.rec, c.fk, c.vel, c.acc, c.jerk, c.global};
  const double v[] = {r.terms.rec, r.terms.fk, r.terms.vel, r.terms.acc, r.terms.jerk, r.terms.global};
  double total = 0;
  Matrix<double> grad = Matrix<double>::Zero(pad.rows(), kD);
  for (int k = 0; k < 6; ++k) {
    const fcm::Loss<double> t = loss.term(kAllTerms[k], pred, target, pad);
    CHECK(t.value == Approx(v[k]).epsilon(1e-13));
    CHECK(v[k] > 0);
    total += w[k] * t.value;
    grad += w[k] * t.grad;
  }
  CHECK(r.total == Approx(total).epsilon(1e-13));
  CHECK((r.grad - grad).cwiseAbs().maxCoeff() <= 1e-13 * grad.cwiseAbs().maxCoeff());
}

TEST_CASE("pred == target gives zero loss and exactly zero gradient", "[repr][kinematic]") {
  const Padding pad(5, {5, 2});
  const Matrix<double> x = fcm::testing::random_matrix(pad.rows(), kD, 31);
  for (bool smooth : {false, true}) {
    const KinematicLoss<double> loss(all_terms(smooth, true), random_normalizer(32));
    const auto r = loss(x, x, pad);
    CHECK(r.total == 0.0);
    CHECK((r.terms.rec == 0.0 && r.terms.fk == 0.0 && r.terms.vel == 0.0 && r.terms.acc == 0.0 &&
           r.terms.jerk == 0.0 && r.terms.global == 0.0));
    CHECK(r.grad.cwiseAbs().maxCoeff() == 0.0);
  }
}

TEST_CASE("Padded rows get zero gradient and have no influence", "[repr][kinematic]") {
  const Padding pad(6, {6, 3, 1});
  const Matrix<double> target = fcm::testing::random_matrix(pad.rows(), kD, 41);
  const Matrix<double> pred = target + fcm::testing::random_matrix(pad.rows(), kD, 42, 0.5);
  Matrix<double> pred2 = pred, target2 = target;
  const Matrix<double> junk_p = fcm::testing::random_matrix(pad.rows(), kD, 43, 100.0);
  const Matrix<double> junk_t = fcm::testing::random_matrix(pad.rows(), kD, 44, 100.0);
  for (Index r = 0; r < pad.rows(); ++r)
    if (!pad.valid(r)) {
      pred2.row(r) = junk_p.row(r);
      target2.row(r) = junk_t.row(r);
    }
  const KinematicLoss<double> loss(all_terms(false, false), random_normalizer(45));
  const auto a = loss(pred, target, pad), b = loss(pred2, target2, pad);
  for (Index r = 0; r < pad.rows(); ++r)
    if (!pad.valid(r)) {
      CHECK(a.grad.row(r).cwiseAbs().maxCoeff() == 0.0);
      CHECK(b.grad.row(r).cwiseAbs().maxCoeff() == 0.0);
    }
  CHECK(b.total == a.total);
  CHECK(b.terms.vel == a.terms.vel);
  CHECK(b.terms.jerk == a.terms.jerk);
  CHECK(b.terms.global == a.terms.global);
  CHECK((b.grad - a.grad).cwiseAbs().maxCoeff() == 0.0);
  // Differences never cross samples: only sample 0 has jerk terms (6 - 3 = 3 rows; the others are shorter
  // than 4 frames), so its jerk alone equals the batch's.
  const Padding one(6, {6});
  const auto s0 = loss(pred.topRows(6), target.topRows(6), one);
  CHECK(s0.terms.jerk == Approx(a.terms.jerk).epsilon(1e-13));
}

TEST_CASE("Derivative terms on samples shorter than 4 frames use only the differences that exist",
          "[repr][kinematic]") {
  // Identity statistics, zero yaw; every sample's root moves along x by a per-frame step set in dim 1.
  const KinematicLoss<double> loss(all_terms(false, false), identity_normalizer());
  SECTION("lengths 1, 2, 3: vel has 0 + 1 + 2 terms, acc 0 + 0 + 1, jerk none") {
    const Padding pad(3, {1, 2, 3});
    const Matrix<double> target = Matrix<double>::Zero(pad.rows(), kD);
    Matrix<double> pred = target;
    // Sample 2 (rows 6..8): the root x step is 0.1 then 0.3, so root x = 0, 0.1, 0.4, and every joint follows.
    pred(6, 1) = 0.1;
    pred(7, 1) = 0.3;
    const auto r = loss(pred, target, pad);
    // Velocity errors: x of all 22 joints is 0.1 then 0.3 (sample 2); samples 0 and 1 have error 0.
    CHECK(r.terms.vel == Approx(22 * (0.01 + 0.09) / (3.0 * 66)).epsilon(1e-12));
    CHECK(r.terms.acc == Approx(22 * 0.04 / (1.0 * 66)).epsilon(1e-12));
    CHECK(r.terms.jerk == 0.0);
    CHECK(std::isfinite(r.total));
    auto rep = check_scalar(pred, [&](const Matrix<double>& p) {
      auto q = loss(p, target, pad);
      return fcm::Loss<double>{q.total, q.grad};
    });
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("every sample of one frame: no derivative at all, no error") {
    const Padding pad(2, {1, 1});
    const Matrix<double> target = fcm::testing::random_matrix(pad.rows(), kD, 51, 0.3);
    const Matrix<double> pred = fcm::testing::random_matrix(pad.rows(), kD, 52, 0.3);
    const auto r = loss(pred, target, pad);
    CHECK((r.terms.vel == 0.0 && r.terms.acc == 0.0 && r.terms.jerk == 0.0));
    CHECK(r.terms.fk > 0);
    const fcm::Loss<double> v = loss.term(KinematicTerm::Vel, pred, target, pad);
    CHECK(v.grad.cwiseAbs().maxCoeff() == 0.0);
  }
}

TEST_CASE("Known values on hand-made sequences", "[repr][kinematic]") {
  const Padding pad(6, {6, 4});
  SECTION("a constant offset c in every feature gives rec = c^2 (MSE) and 0.5 c^2 / beta (smooth L1)") {
    const Matrix<double> target = fcm::testing::random_matrix(pad.rows(), kD, 61);
    const Matrix<double> pred = (target.array() + 0.25).matrix();
    KinematicLossConfig c = all_terms(false, false);
    CHECK(KinematicLoss<double>(c, random_normalizer(62)).term(KinematicTerm::Rec, pred, target, pad).value ==
          Approx(0.0625).epsilon(1e-12));
    c.rec_kind = fcm::ReconstructionKind::SmoothL1;
    c.smooth_l1_beta = 0.5;
    CHECK(KinematicLoss<double>(c, random_normalizer(62)).term(KinematicTerm::Rec, pred, target, pad).value ==
          Approx(0.5 * 0.0625 / 0.5).epsilon(1e-12));
  }
  SECTION("an offset of the root height moves only joint 0's y: FK, global xyz, and no derivative error") {
    const fcm::motion::Normalizer norm = random_normalizer(63);
    const Matrix<double> target = fcm::testing::random_matrix(pad.rows(), kD, 64, 0.5);
    Matrix<double> pred = target;
    pred.col(3).array() += 0.2;  // normalised: the height moves by 0.2 * std(3) metres
    const double dh = 0.2 * norm.stddev()(3);
    KinematicLossConfig c = all_terms(false, true);
    const auto r = KinematicLoss<double>(c, norm)(pred, target, pad);
    CHECK(r.terms.fk == Approx(dh * dh / 66).epsilon(1e-9));
    CHECK(r.terms.global == Approx(dh * dh / 3).epsilon(1e-9));
    CHECK(r.terms.vel <= 1e-24);
    CHECK(r.terms.acc <= 1e-24);
    CHECK(r.terms.jerk <= 1e-24);
    c.global_height = false;
    CHECK(KinematicLoss<double>(c, norm).term(KinematicTerm::Global, pred, target, pad).value <= 1e-24);
  }
  SECTION("constant-velocity roots: acceleration and jerk vanish, velocity and trajectory are known") {
    // Zero yaw, zero ric: the root (and every joint) moves by (vx, 0, 0) per frame.
    const Padding p1(6, {6});
    Matrix<double> target = Matrix<double>::Zero(6, kD), pred = target;
    target.col(1).setConstant(0.05);
    pred.col(1).setConstant(0.08);
    const KinematicLoss<double> loss(all_terms(false, false), identity_normalizer());
    const auto self = loss(pred, pred, p1);
    CHECK(self.terms.acc == 0.0);
    const auto r = loss(pred, target, p1);
    const double dv = 0.03;
    CHECK(r.terms.vel == Approx(22 * dv * dv / 66).epsilon(1e-12));
    CHECK(r.terms.acc <= 1e-28);
    CHECK(r.terms.jerk <= 1e-28);
    // Root x error t * dv at frame t, t = 0..5; global on x, z: sum_t (t dv)^2 / (6 * 2).
    CHECK(r.terms.global == Approx(dv * dv * 55 / 12.0).epsilon(1e-12));
    // The FK error is the same t * dv on the x of all 22 joints.
    CHECK(r.terms.fk == Approx(22 * dv * dv * 55 / (6.0 * 66)).epsilon(1e-12));
  }
}

TEST_CASE("The float instantiation agrees with double", "[repr][kinematic]") {
  const Padding pad(5, {5, 3});
  const Matrix<double> target = fcm::testing::random_matrix(pad.rows(), kD, 71);
  const Matrix<double> pred = target + fcm::testing::random_matrix(pad.rows(), kD, 72, 0.5);
  const KinematicLossConfig c = KinematicLossConfig::stage2();
  const auto d = KinematicLoss<double>(c, random_normalizer(73))(pred, target, pad);
  const auto f = KinematicLoss<float>(c, random_normalizer(73))(pred.cast<float>(), target.cast<float>(), pad);
  CHECK(f.total == Approx(d.total).epsilon(1e-5));
  CHECK(f.terms.jerk == Approx(d.terms.jerk).epsilon(1e-5));
  CHECK((f.grad.cast<double>() - d.grad).cwiseAbs().maxCoeff() <= 1e-5 * d.grad.cwiseAbs().maxCoeff());
}

TEST_CASE("Kinematic loss rejects bad arguments", "[repr][kinematic]") {
  const Padding pad(4, {4, 2});
  const Matrix<double> x = fcm::testing::random_matrix(pad.rows(), kD, 81);
  const KinematicLoss<double> loss(KinematicLossConfig::stage2(), random_normalizer(82));
  CHECK_THROWS_AS(loss(Matrix<double>::Zero(pad.rows(), 262), x, pad), fcm::ShapeError);
  CHECK_THROWS_AS(loss(x, x.topRows(7), pad), fcm::ShapeError);
  CHECK_THROWS_AS(loss(x.topRows(4), x.topRows(4), pad), fcm::ShapeError);
  CHECK_THROWS_AS(loss(x, x, Padding(4, {0, 0})), fcm::ShapeError);
  CHECK_THROWS_WITH(loss(x, x.leftCols(200), pad), Catch::Contains("KinematicLoss target"));
  const fcm::motion::Normalizer small(fcm::RowVector<double>::Zero(10), fcm::RowVector<double>::Ones(10));
  CHECK_THROWS_AS(KinematicLoss<double>(KinematicLossConfig::stage1(), small), fcm::ShapeError);
  KinematicLossConfig bad = KinematicLossConfig::stage2();
  bad.jerk = -0.01;
  CHECK_THROWS_WITH(KinematicLoss<double>(bad, random_normalizer(82)), Catch::Contains("jerk"));
  bad = KinematicLossConfig::stage1();
  bad.smooth_l1_beta = -1;
  CHECK_THROWS_AS(KinematicLoss<double>(bad, random_normalizer(82)), fcm::ConfigError);
}
