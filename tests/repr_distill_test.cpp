// Multi-view distillation: views, projection head, pair-averaged DINO loss, schedules, teacher update.
#include <fcm/optim/ema.hpp>
#include <fcm/repr/distill.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <cmath>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::testing::check_gradients;
using fcm::testing::random_matrix;

namespace {

Padding varied_padding() { return Padding(40, {40, 23, 10, 7}); }

bool row_is_zero(const Matrix<double>& m, Index r) { return m.row(r).cwiseAbs().maxCoeff() == 0.0; }

fcm::ProjectionHead<double> make_head(Index in, Index hidden, Index bottleneck, Index out, Index layers, bool wn,
                                      std::uint64_t seed) {
  fcm::ProjectionHead<double> head(fcm::ProjectionHeadConfig{in, hidden, bottleneck, out, layers, wn});
  fcm::Rng rng(seed);
  // Larger than DINO's 0.02 so the GELUs and the normalisations are exercised away from their linear regime.
  for (auto& [n, p] : fcm::named_parameters<double>(head))
    for (Index i = 0; i < p->value.size(); ++i) p->value.data()[i] = 0.6 * rng.normal();
  return head;
}

}  // namespace

TEST_CASE("make_views: 2 global full-length views and 4 local crops of 30-70%, time-warped 0.8-1.25", "[repr][distill]") {
  const Padding pad = varied_padding();
  const Matrix<double> x = random_matrix(pad.rows(), 263, 1);
  fcm::ViewConfig cfg;
  fcm::Rng rng(7);
  for (int trial = 0; trial < 20; ++trial) {
    const auto views = fcm::make_views(x, pad, cfg, rng);
    REQUIRE(views.size() == 6);
    for (size_t v = 0; v < 2; ++v) {
      CHECK(views[v].global);
      CHECK(views[v].pad.lengths == pad.lengths);
      Matrix<double> want = x;
      fcm::zero_padding(want, pad);
      CHECK(views[v].x == want);  // identical, clean copies
    }
    for (size_t v = 2; v < 6; ++v) {
      const auto& w = views[v];
      CHECK_FALSE(w.global);
      REQUIRE(w.pad.batch == pad.batch);
      REQUIRE(w.x.rows() == w.pad.rows());
      REQUIRE(w.x.cols() == 263);
      for (Index b = 0; b < pad.batch; ++b) {
        const double len = static_cast<double>(pad.length(b));
        const Index crop = w.crop_length[b], out = w.pad.length(b);
        INFO("view " << v << " sample " << b << " len " << len << " crop " << crop << " warp " << w.warp[b]
                     << " out " << out);
        // 30-70% up to rounding, or the 4-frame floor for short samples
        CHECK(crop >= std::min<Index>(4, pad.length(b)));
        CHECK((crop >= std::llround(0.3 * len) || crop == std::min<Index>(4, pad.length(b))));
        CHECK(crop <= std::max<Index>(std::llround(0.7 * len), std::min<Index>(4, pad.length(b))));
        CHECK(w.crop_start[b] + crop <= pad.length(b));
        CHECK(w.warp[b] >= 0.8 - 1e-12);
        CHECK(w.warp[b] <= 1.25 + 1e-12);
        if (out != std::min<Index>(4, crop)) CHECK(std::abs(static_cast<double>(out) - w.warp[b] * crop) <= 0.5 + 1e-9);
        CHECK(out >= std::min<Index>(4, crop));
        // masking: one span of round(0.2 * out) zero frames, every other valid frame noisy (non-zero)
        CHECK(w.mask_length[b] == std::llround(0.2 * out));
        Index zeros = 0;
        for (Index t = 0; t < out; ++t) {
          const bool z = row_is_zero(w.x, b * w.pad.time + t);
          zeros += z;
          CHECK(z == (t >= w.mask_start[b] && t < w.mask_start[b] + w.mask_length[b]));
        }
        CHECK(zeros == w.mask_length[b]);
        for (Index t = out; t < w.pad.time; ++t) CHECK(row_is_zero(w.x, b * w.pad.time + t));
      }
    }
  }
}

TEST_CASE("make_views: local views are the linear resample of the crop, and noise has the configured std", "[repr][distill]") {
  const Padding pad(30, {30, 17});
  const Matrix<double> x = random_matrix(pad.rows(), 5, 2);
  fcm::ViewConfig cfg;
  cfg.noise_std = 0.0;
  cfg.mask_fraction = 0.0;
  fcm::Rng rng(3);
  const auto views = fcm::make_views(x, pad, cfg, rng);
  for (size_t v = 2; v < views.size(); ++v)
    for (Index b = 0; b < pad.batch; ++b) {
      const Index crop = views[v].crop_length[b], out = views[v].pad.length(b);
      const Matrix<double> want =
          fcm::resample_weights(fcm::ResampleMode::Linear, crop, out) * x.middleRows(b * 30 + views[v].crop_start[b], crop);
      CHECK((views[v].x.middleRows(b * views[v].pad.time, out) - want).cwiseAbs().maxCoeff() < 1e-14);
    }

  // With noise and no mask, view - clean resample is N(0, std^2).
  cfg.noise_std = 0.3;
  const Padding big = Padding::full(2, 200);
  const Matrix<double> xb = random_matrix(big.rows(), 50, 4);
  fcm::Rng r2(5);
  const auto nv = fcm::make_views(xb, big, cfg, r2);
  double ss = 0.0, n = 0.0;
  for (size_t v = 2; v < nv.size(); ++v)
    for (Index b = 0; b < 2; ++b) {
      const Index crop = nv[v].crop_length[b], out = nv[v].pad.length(b);
      const Matrix<double> clean =
          fcm::resample_weights(fcm::ResampleMode::Linear, crop, out) * xb.middleRows(b * 200 + nv[v].crop_start[b], crop);
      ss += (nv[v].x.middleRows(b * nv[v].pad.time, out) - clean).squaredNorm();
      n += static_cast<double>(clean.size());
    }
  CHECK(std::sqrt(ss / n) == Approx(0.3).epsilon(0.03));
}

TEST_CASE("make_views is deterministic per seed and differs across seeds", "[repr][distill]") {
  const Padding pad = varied_padding();
  const Matrix<double> x = random_matrix(pad.rows(), 8, 3);
  fcm::ViewConfig cfg;
  cfg.global_noise_std = 0.01;
  fcm::Rng a(11), b(11), c(12);
  const auto va = fcm::make_views(x, pad, cfg, a), vb = fcm::make_views(x, pad, cfg, b), vc = fcm::make_views(x, pad, cfg, c);
  bool differs = false;
  for (size_t v = 0; v < va.size(); ++v) {
    CHECK(va[v].x == vb[v].x);
    CHECK(va[v].pad.lengths == vb[v].pad.lengths);
    CHECK(va[v].crop_start == vb[v].crop_start);
    differs = differs || va[v].x.rows() != vc[v].x.rows() || va[v].x != vc[v].x;
  }
  CHECK(differs);
  CHECK(va[0].x != va[1].x);  // jittered globals differ from each other when global_noise_std > 0
}

TEST_CASE("make_views: empty samples stay empty and bad configs throw", "[repr][distill]") {
  const Padding pad(12, {12, 0, 2});
  const Matrix<double> x = random_matrix(pad.rows(), 3, 5);
  fcm::Rng rng(1);
  const auto views = fcm::make_views(x, pad, fcm::ViewConfig{}, rng);
  for (size_t v = 2; v < views.size(); ++v) {
    CHECK(views[v].pad.length(1) == 0);
    CHECK(views[v].pad.length(2) >= 1);
    CHECK(views[v].pad.length(2) <= 3);  // the floor is min(4, len) = 2, then warped by at most 1.25
  }
  fcm::ViewConfig bad;
  bad.crop_min = 0.8;
  CHECK_THROWS_AS(fcm::make_views(x, pad, bad, rng), fcm::ShapeError);
  bad = {};
  bad.mask_fraction = 1.0;
  CHECK_THROWS_AS(fcm::make_views(x, pad, bad, rng), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::make_views(random_matrix(5, 3, 1), pad, fcm::ViewConfig{}, rng), fcm::ShapeError);
}

TEST_CASE("ProjectionHead passes the gradient checker (weight-normalised and plain last layer)", "[repr][distill][gradcheck]") {
  const Padding pad(5, {5, 3, 1});
  for (bool wn : {true, false})
    for (Index layers : {1, 3}) {
      auto head = make_head(6, 7, 4, 9, layers, wn, 10 + layers);
      using Ctx = fcm::ProjectionHead<double>::Context;
      Matrix<double> x = random_matrix(pad.rows(), 6, 20);
      auto rep = check_gradients(
          head, {x},
          [&](const std::vector<Matrix<double>>& in) {
            Ctx c;
            Matrix<double> y = head.forward(in[0], pad, &c);
            return std::pair<Matrix<double>, Ctx>(std::move(y), std::move(c));
          },
          [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{head.backward(c, dy)}; });
      INFO("weight norm " << wn << " layers " << layers << "\n" << rep);
      CHECK(rep.ok);
      CHECK(rep.checked == x.size() + fcm::parameter_count<double>(head));
    }
}

TEST_CASE("ProjectionHead: padded rows are ignored and get zero gradient, and prototypes have unit norm", "[repr][distill]") {
  auto head = make_head(6, 8, 4, 10, 3, true, 1);
  const Padding pad(5, {5, 2});
  Matrix<double> x = random_matrix(pad.rows(), 6, 2), x2 = x;
  x2.row(5 + 3) += Matrix<double>::Ones(1, 6) * 100.0;  // a padded row of sample 1
  fcm::ProjectionHead<double>::Context ctx;
  const Matrix<double> y = head.forward(x, pad, &ctx);
  CHECK(y == head.forward(x2, pad));
  const Matrix<double> dx = head.backward(ctx, random_matrix(2, 10, 3));
  for (Index t = 2; t < 5; ++t) CHECK(row_is_zero(dx, 5 + t));
  CHECK((head.last_weight().rowwise().norm().array() - 1.0).abs().maxCoeff() < 1e-14);
  // unit-norm bottleneck and prototypes: every logit is a cosine
  CHECK(y.cwiseAbs().maxCoeff() <= 1.0 + 1e-12);
  CHECK_THROWS_AS(head.forward(random_matrix(10, 5, 1), pad), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::ProjectionHead<double>(fcm::ProjectionHeadConfig{0}), fcm::ShapeError);
}

TEST_CASE("Pair-averaged DINO loss: gradient w.r.t. student logits and the pair count", "[repr][distill][gradcheck]") {
  const Index B = 3, K = 6;
  fcm::MultiViewDistillation<double> mv(fcm::MultiViewDistillationConfig{K});
  mv.center() = random_matrix(1, K, 1, 0.1);
  const std::vector<Matrix<double>> teacher{random_matrix(B, K, 2, 0.3), random_matrix(B, K, 3, 0.3)};
  std::vector<Matrix<double>> student;
  for (int v = 0; v < 6; ++v) student.push_back(random_matrix(B, K, 10 + v, 0.3));
  const auto l = mv.loss(teacher, student);
  CHECK(l.pairs == 10);
  // value = mean over the 10 pairs of fcm::dino_loss
  double sum = 0.0;
  for (size_t i = 0; i < 2; ++i)
    for (size_t v = 0; v < 6; ++v)
      if (v != i) sum += fcm::dino_loss<double>(teacher[i], student[v], mv.center(), mv.config().dino).value;
  CHECK(l.value == Approx(sum / 10).epsilon(1e-14));
  // weight scales the gradient only
  const auto lw = mv.loss(teacher, student, 0.25);
  CHECK(lw.value == l.value);
  CHECK((lw.grad[3] - 0.25 * l.grad[3]).cwiseAbs().maxCoeff() < 1e-16);

  fcm::testing::NoParameters none;
  auto rep = check_gradients(
      none, student,
      [&](const std::vector<Matrix<double>>& in) {
        auto r = mv.loss(teacher, in);
        return std::pair<Matrix<double>, std::vector<Matrix<double>>>(Matrix<double>::Constant(1, 1, r.value), r.grad);
      },
      [&](const std::vector<Matrix<double>>& g, const Matrix<double>& dy) {
        std::vector<Matrix<double>> out;
        for (const auto& m : g) out.push_back(m * dy(0, 0));
        return out;
      });
  INFO(rep);
  CHECK(rep.ok);
  CHECK_THROWS_AS(mv.loss(teacher, {student[0]}), fcm::ShapeError);
  CHECK_THROWS_AS(mv.loss(teacher, {student[0], student[1], random_matrix(B, K + 1, 1)}), fcm::ShapeError);
}

TEST_CASE("The whole student path (head + pair-averaged loss) passes the gradient checker w.r.t. features", "[repr][distill][gradcheck]") {
  const Index d = 5, K = 7;
  auto student = make_head(d, 6, 4, K, 3, true, 30);
  auto teacher = make_head(d, 6, 4, K, 3, true, 31);
  fcm::MultiViewDistillation<double> mv(fcm::MultiViewDistillationConfig{K});
  mv.center() = random_matrix(1, K, 4, 0.1);
  const std::vector<Padding> tpads{Padding(4, {4, 3}), Padding(4, {4, 3})};
  const std::vector<Padding> spads{Padding(4, {4, 3}), Padding(4, {4, 3}), Padding(2, {2, 1}),
                                   Padding(3, {1, 3}), Padding(2, {2, 2}), Padding(1, {1, 1})};
  std::vector<Matrix<double>> tf, sf;
  for (size_t i = 0; i < 2; ++i) tf.push_back(random_matrix(tpads[i].rows(), d, 40 + i));
  for (size_t v = 0; v < 6; ++v) sf.push_back(random_matrix(spads[v].rows(), d, 50 + v));
  const double weight = 0.02;
  struct Ctx {
    std::vector<Matrix<double>> dfeatures;
  };
  auto rep = check_gradients(
      student, sf,
      [&](const std::vector<Matrix<double>>& in) {
        // The step itself does the backward; its gradient must not enter the checker's prefilled buffers here,
        // so forward runs it on a copy of the head and the real head's backward happens in `backward`.
        auto copy = student;
        auto r = mv.step(copy, teacher, tf, tpads, in, spads, weight);
        return std::pair<Matrix<double>, Ctx>(Matrix<double>::Constant(1, 1, weight * r.value), Ctx{{}});
      },
      [&](const Ctx&, const Matrix<double>& dy) {
        auto r = mv.step(student, teacher, tf, tpads, sf, spads, weight * dy(0, 0));
        return r.dfeatures;
      },
      [] {
        fcm::testing::GradCheckOptions o;
        o.check_interleaved = false;  // the step is a forward+backward in one call; interleaving is the head's, checked above
        return o;
      }());
  INFO(rep);
  CHECK(rep.ok);
  CHECK(rep.checked == [&] {
    Index n = 0;
    for (auto& m : sf) n += m.size();
    return n + fcm::parameter_count<double>(student);
  }());
}

TEST_CASE("The loss is minimal, with zero gradient, when every student view matches the sharpened target", "[repr][distill]") {
  const Index B = 4, K = 8;
  fcm::MultiViewDistillation<double> mv(fcm::MultiViewDistillationConfig{K});
  mv.center() = random_matrix(1, K, 1, 0.2);
  const Matrix<double> t = random_matrix(B, K, 2, 0.5);
  const std::vector<Matrix<double>> teacher{t, t};  // identical global views, as make_views produces
  const double ts = mv.config().dino.teacher_temp, ss = mv.config().dino.student_temp;
  // softmax(s / tau_s) == softmax((t - c) / tau_t)  <=>  s = (t - c) tau_s / tau_t (+ a per-row constant)
  const Matrix<double> match = ((t.rowwise() - mv.center().row(0)) * (ss / ts)).array().colwise() +
                               Eigen::ArrayXd::LinSpaced(B, -1.0, 2.0);
  const auto best = mv.loss(teacher, std::vector<Matrix<double>>(6, match));
  for (const auto& g : best.grad) CHECK(g.cwiseAbs().maxCoeff() < 1e-12);
  // value = entropy of the teacher distribution
  const Matrix<double> lp = fcm::detail::log_softmax_rows<double>((t.rowwise() - mv.center().row(0)) / ts);
  CHECK(best.value == Approx(-(lp.array().exp() * lp.array()).sum() / B).epsilon(1e-12));
  // anything else is worse, and moving toward the target lowers the loss monotonically
  const Matrix<double> away = random_matrix(B, K, 9, 0.5);
  double prev = 1e300;
  for (double a : {0.0, 0.25, 0.5, 0.75, 1.0}) {
    const Matrix<double> s = (1.0 - a) * away + a * match;
    const double v = mv.loss(teacher, std::vector<Matrix<double>>(6, s)).value;
    CHECK(v < prev);
    CHECK(v >= best.value - 1e-12);
    prev = v;
  }
  // one gradient step on the student logits lowers the loss
  std::vector<Matrix<double>> s(6, away);
  const auto l0 = mv.loss(teacher, s);
  for (size_t v = 0; v < 6; ++v) s[v] -= 1e-3 * l0.grad[v];
  CHECK(mv.loss(teacher, s).value < l0.value);
}

TEST_CASE("update_center: EMA of the mean over all teacher rows of both global views", "[repr][distill]") {
  fcm::MultiViewDistillation<double> mv(fcm::MultiViewDistillationConfig{3});
  CHECK(mv.center() == Matrix<double>::Zero(1, 3));
  Matrix<double> a(2, 3), b(2, 3);
  a << 1, 2, 3, 3, 2, 1;
  b << 0, 0, 4, 4, 0, 0;
  mv.update_center({a, b});
  Matrix<double> want(1, 3);
  want << 0.2, 0.1, 0.2;  // 0.1 * mean rows = 0.1 * [2, 1, 2]
  CHECK((mv.center() - want).cwiseAbs().maxCoeff() < 1e-15);
  mv.update_center({a, b});
  CHECK((mv.center() - 1.9 * want).cwiseAbs().maxCoeff() < 1e-15);  // 0.9 c + 0.1 m = 0.18 + 0.2
  CHECK_THROWS_AS(mv.update_center({}), fcm::ShapeError);
}

TEST_CASE("Distillation weight: linear warmup to 0.02, hold, linear decay to 0", "[repr][distill]") {
  fcm::DistillWeightSchedule w{0.02, 100, 50, 200};
  CHECK(w(0) == 0.0);
  CHECK(w(50) == Approx(0.01).epsilon(1e-14));
  CHECK(w(99) == Approx(0.0198).epsilon(1e-12));
  CHECK(w(100) == 0.02);
  CHECK(w(149) == 0.02);
  CHECK(w(150) == 0.02);
  CHECK(w(250) == Approx(0.01).epsilon(1e-14));
  CHECK(w(349) == Approx(0.0001).epsilon(1e-10));
  CHECK(w(350) == 0.0);
  CHECK(w(100000) == 0.0);
  CHECK(fcm::DistillWeightSchedule{0.02, 0, 10, 0}(0) == 0.02);  // no warmup: starts at the peak
  CHECK_THROWS_AS(w(-1), fcm::ShapeError);
  fcm::MultiViewDistillationConfig cfg;
  cfg.weight = w;
  CHECK(fcm::MultiViewDistillation<float>(cfg).weight(250) == Approx(0.01));
}

TEST_CASE("Teacher momentum: cosine from 0.996 to 1 (DINO)", "[repr][distill]") {
  CHECK(fcm::teacher_momentum(0, 1000) == Approx(0.996).epsilon(1e-15));
  CHECK(fcm::teacher_momentum(500, 1000) == Approx(0.998).epsilon(1e-15));
  CHECK(fcm::teacher_momentum(1000, 1000) == 1.0);
  CHECK(fcm::teacher_momentum(5000, 1000) == 1.0);
  double prev = 0.0;
  for (int s = 0; s <= 1000; s += 50) {
    const double m = fcm::teacher_momentum(s, 1000);
    CHECK(m >= prev);
    prev = m;
  }
  CHECK_THROWS_AS(fcm::teacher_momentum(0, 0), fcm::ShapeError);
  fcm::MultiViewDistillationConfig cfg;
  cfg.total_steps = 10;
  CHECK(fcm::MultiViewDistillation<double>(cfg).teacher_momentum(10) == 1.0);
}

TEST_CASE("update_teacher lerps every named parameter and matches fcm::Ema", "[repr][distill]") {
  auto student = make_head(4, 5, 3, 6, 3, true, 1);
  auto teacher = make_head(4, 5, 3, 6, 3, true, 2);
  auto teacher2 = teacher;
  fcm::Ema<double> ema;
  ema.reset(teacher2);
  const auto before = fcm::named_parameters<double>(teacher);
  std::vector<Matrix<double>> old;
  for (auto& [n, p] : before) old.push_back(p->value);
  fcm::update_teacher<double>(teacher, student, 0.9);
  ema.update(student, 0.9);
  ema.copy_to(teacher2);
  auto t = fcm::named_parameters<double>(teacher), s = fcm::named_parameters<double>(student),
       t2 = fcm::named_parameters<double>(teacher2);
  for (size_t i = 0; i < t.size(); ++i) {
    CHECK((t[i].second->value - (0.9 * old[i] + 0.1 * s[i].second->value)).cwiseAbs().maxCoeff() < 1e-15);
    CHECK((t[i].second->value - t2[i].second->value).cwiseAbs().maxCoeff() < 1e-15);
  }
  fcm::update_teacher<double>(teacher, student, 0.0);  // momentum 0 copies the student
  for (size_t i = 0; i < t.size(); ++i) CHECK(t[i].second->value == s[i].second->value);
  auto other = make_head(4, 5, 3, 7, 3, true, 3);
  CHECK_THROWS_AS(fcm::update_teacher<double>(other, student, 0.5), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::update_teacher<double>(teacher, student, 1.5), fcm::ShapeError);
}
