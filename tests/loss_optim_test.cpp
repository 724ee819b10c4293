// Losses (gradient checks, reductions, masking, stability) and the optimisation tools: AdamW, the
// warmup-cosine schedule, gradient-norm clipping and the parameter EMA.
#include <fcm/core.hpp>
#include <fcm/nn/linear.hpp>
#include <fcm/nn/loss.hpp>
#include <fcm/optim/adamw.hpp>
#include <fcm/optim/clip.hpp>
#include <fcm/optim/ema.hpp>
#include <fcm/optim/schedule.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <cmath>

using fcm::Index;
using fcm::Matrix;
using fcm::testing::random_matrix;

namespace {

using Grads = std::vector<Matrix<double>>;

// Checks a loss through the generic checker: fn(inputs) returns {value, gradient per input} (an empty
// matrix for a non-differentiable input); the checked function is the 1x1 matrix holding the value.
template <class Fn>
fcm::testing::GradCheckReport check_loss(const std::vector<Matrix<double>>& inputs, Fn&& fn) {
  fcm::testing::NoParameters none;
  return fcm::testing::check_gradients(
      none, inputs,
      [&](const std::vector<Matrix<double>>& in) {
        auto [value, grads] = fn(in);
        Matrix<double> y(1, 1);
        y(0, 0) = value;
        return std::pair<Matrix<double>, Grads>(std::move(y), std::move(grads));
      },
      [](const Grads& g, const Matrix<double>& dy) {
        Grads out;
        for (const auto& m : g) out.push_back(m.size() ? Matrix<double>(m * dy(0, 0)) : Matrix<double>());
        return out;
      });
}

// pred = target + d with every |d| at least 0.1 away from beta, so central differences do not straddle
// smooth L1's kink.
std::pair<Matrix<double>, Matrix<double>> away_from_kink(Index rows, Index cols, double beta, std::uint64_t seed) {
  Matrix<double> target = random_matrix(rows, cols, seed);
  Matrix<double> d = random_matrix(rows, cols, seed + 1, 1.5 * std::max(beta, 0.5));
  for (Index i = 0; i < d.size(); ++i) {
    double& x = d.data()[i];
    if (std::abs(std::abs(x) - beta) < 0.1) x += (x >= 0 ? 0.25 : -0.25);
  }
  return {target + d, target};
}

}  // namespace

TEST_CASE("MSE and smooth L1 pass the gradient checker (prediction and target)", "[loss][gradcheck]") {
  {
    auto rep = check_loss({random_matrix(4, 5, 1), random_matrix(4, 5, 2)}, [](const Grads& in) {
      auto l = fcm::mse_loss(in[0], in[1]);
      return std::pair{l.value, Grads{l.grad, -l.grad}};
    });
    INFO(rep);
    CHECK(rep.ok);
    CHECK(rep.checked == 40);
  }
  for (double beta : {1.0, 0.5, 2.0}) {
    auto [pred, target] = away_from_kink(4, 5, beta, 3);
    auto rep = check_loss({pred, target}, [beta = beta](const Grads& in) {
      auto l = fcm::smooth_l1_loss(in[0], in[1], beta);
      return std::pair{l.value, Grads{l.grad, -l.grad}};
    });
    INFO("beta " << beta << "\n" << rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("MSE and smooth L1 take the mean and follow PyTorch's piecewise definition", "[loss]") {
  Matrix<double> p(1, 4), t = Matrix<double>::Zero(1, 4);
  p << -2.0, -0.5, 0.0, 3.0;
  const auto mse = fcm::mse_loss(p, t);
  CHECK(mse.value == Approx((4.0 + 0.25 + 0.0 + 9.0) / 4));
  CHECK(mse.grad(0, 3) == Approx(2.0 * 3.0 / 4));
  // beta = 1: |d| < 1 -> 0.5 d^2, else |d| - 0.5
  const auto s1 = fcm::smooth_l1_loss(p, t);
  CHECK(s1.value == Approx((1.5 + 0.125 + 0.0 + 2.5) / 4));
  CHECK(s1.grad(0, 0) == Approx(-0.25));
  CHECK(s1.grad(0, 1) == Approx(-0.5 / 4));
  // beta = 0 is the L1 loss
  const auto l1 = fcm::smooth_l1_loss(p, t, 0.0);
  CHECK(l1.value == Approx(5.5 / 4));
  CHECK(std::isfinite(l1.grad(0, 2)));
  CHECK_THROWS_AS(fcm::smooth_l1_loss(p, t, -1.0), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::mse_loss(p, Matrix<double>(2, 2)), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::mse_loss(Matrix<double>(0, 3), Matrix<double>(0, 3)), fcm::ShapeError);
}

TEST_CASE("Masked losses average over valid rows only and give padded rows zero gradient",
          "[loss][gradcheck]") {
  const fcm::Padding pad(4, {4, 1, 3});  // B = 3, T = 4
  const Index D = 3;
  auto [pred, target] = away_from_kink(pad.rows(), D, 1.0, 5);
  const Matrix<double> per_row = random_matrix(pad.rows(), 1, 7);

  // The checker perturbs padded entries too, so it also verifies they do not move the value.
  auto rep_mse = check_loss({pred, target}, [&](const Grads& in) {
    auto l = fcm::masked_mse_loss(in[0], in[1], pad);
    return std::pair{l.value, Grads{l.grad, -l.grad}};
  });
  INFO(rep_mse);
  CHECK(rep_mse.ok);
  auto rep_sl1 = check_loss({pred, target}, [&](const Grads& in) {
    auto l = fcm::masked_smooth_l1_loss(in[0], in[1], pad, 1.0);
    return std::pair{l.value, Grads{l.grad, -l.grad}};
  });
  INFO(rep_sl1);
  CHECK(rep_sl1.ok);
  auto rep_mean = check_loss({per_row}, [&](const Grads& in) {
    auto l = fcm::masked_mean(in[0], pad);
    return std::pair{l.value, Grads{l.grad}};
  });
  INFO(rep_mean);
  CHECK(rep_mean.ok);

  // The value is the plain loss of the valid rows gathered together.
  Matrix<double> vp(pad.valid_rows(), D), vt(pad.valid_rows(), D);
  Index k = 0;
  for (Index r = 0; r < pad.rows(); ++r)
    if (pad.valid(r)) {
      vp.row(k) = pred.row(r);
      vt.row(k++) = target.row(r);
    }
  const auto m = fcm::masked_mse_loss(pred, target, pad);
  CHECK(m.value == Approx(fcm::mse_loss(vp, vt).value).epsilon(1e-14));
  CHECK(fcm::masked_smooth_l1_loss(pred, target, pad).value ==
        Approx(fcm::smooth_l1_loss(vp, vt).value).epsilon(1e-14));
  for (Index r = 0; r < pad.rows(); ++r)
    if (!pad.valid(r)) CHECK(m.grad.row(r).isZero(0.0));

  // Garbage (even NaN) in padded rows changes nothing.
  Matrix<double> dirty = pred;
  dirty.row(5).setConstant(std::nan(""));
  const auto md = fcm::masked_mse_loss(dirty, target, pad);
  CHECK(md.value == m.value);
  CHECK(md.grad == m.grad);

  // No padding: the masked loss is the plain loss.
  const fcm::Padding full = fcm::Padding::full(3, 4);
  CHECK(fcm::masked_mse_loss(pred, target, full).value == Approx(fcm::mse_loss(pred, target).value).epsilon(1e-14));

  CHECK_THROWS_AS(fcm::masked_mean(per_row, fcm::Padding(4, {0, 0, 0})), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::masked_mse_loss(pred.topRows(6).eval(), target.topRows(6).eval(), pad), fcm::ShapeError);
}

TEST_CASE("Gaussian KL passes the gradient checker in both reductions, masked and not", "[loss][gradcheck]") {
  const Matrix<double> mu = random_matrix(6, 4, 11), logvar = random_matrix(6, 4, 12);
  const fcm::Padding pad(3, {3, 1});
  for (auto red : {fcm::KlReduction::Mean, fcm::KlReduction::SumDims}) {
    auto rep = check_loss({mu, logvar}, [&](const Grads& in) {
      auto l = fcm::gaussian_kl(in[0], in[1], red);
      return std::pair{l.value, Grads{l.grad1, l.grad2}};
    });
    INFO(rep);
    CHECK(rep.ok);
    auto rep_m = check_loss({mu, logvar}, [&](const Grads& in) {
      auto l = fcm::gaussian_kl(in[0], in[1], pad, red);
      return std::pair{l.value, Grads{l.grad1, l.grad2}};
    });
    INFO(rep_m);
    CHECK(rep_m.ok);
  }
  // Reductions differ by the factor D; N(0, I) itself has zero KL.
  CHECK(fcm::gaussian_kl(mu, logvar, fcm::KlReduction::SumDims).value ==
        Approx(4.0 * fcm::gaussian_kl(mu, logvar).value).epsilon(1e-14));
  const Matrix<double> z = Matrix<double>::Zero(2, 3);
  CHECK(fcm::gaussian_kl(z, z).value == 0.0);
  // One element, mu = 1, logvar = log 2: 0.5 (1 + 2 - 1 - log 2)
  Matrix<double> m1(1, 1), l1(1, 1);
  m1 << 1.0;
  l1 << std::log(2.0);
  CHECK(fcm::gaussian_kl(m1, l1).value == Approx(0.5 * (2.0 - std::log(2.0))).epsilon(1e-14));
}

TEST_CASE("DINO loss passes the gradient checker (student only: teacher and centre are stop-gradient)",
          "[loss][gradcheck]") {
  const Matrix<double> t = random_matrix(5, 6, 21, 0.3), s = random_matrix(5, 6, 22, 0.3),
                       c = random_matrix(1, 6, 23, 0.1);
  auto rep = check_loss({t, s, c}, [](const Grads& in) {
    auto l = fcm::dino_loss(in[0], in[1], in[2]);
    return std::pair{l.value, Grads{Matrix<double>(), l.grad, Matrix<double>()}};
  });
  INFO(rep);
  CHECK(rep.ok);
  CHECK(rep.checked == 30);
}

TEST_CASE("DINO loss: definition, minimum at the teacher's distribution, large-logit stability", "[loss]") {
  const Matrix<double> t = random_matrix(4, 5, 31, 0.3), s = random_matrix(4, 5, 32, 0.3),
                       c = random_matrix(1, 5, 33, 0.1);
  const fcm::DinoLossConfig cfg;
  // Naive definition, fine for small logits.
  double naive = 0.0;
  for (Index n = 0; n < 4; ++n) {
    Eigen::ArrayXd pt = ((t.row(n) - c.row(0)).transpose().array() / cfg.teacher_temp).exp();
    pt /= pt.sum();
    Eigen::ArrayXd q = (s.row(n).transpose().array() / cfg.student_temp).exp();
    q /= q.sum();
    naive += -(pt * q.log()).sum();
  }
  const auto l = fcm::dino_loss(t, s, c);
  CHECK(l.value == Approx(naive / 4).epsilon(1e-13));
  CHECK(l.grad.rowwise().sum().cwiseAbs().maxCoeff() < 1e-14);  // softmax gradients sum to zero per row

  // A student equal to the teacher's tempered distribution: zero gradient, value = the teacher's entropy.
  const Matrix<double> s_eq = ((t.rowwise() - c.row(0)) * (cfg.student_temp / cfg.teacher_temp)).eval();
  const auto at_min = fcm::dino_loss(t, s_eq, c);
  CHECK(at_min.grad.cwiseAbs().maxCoeff() < 1e-15);
  CHECK(at_min.value < l.value);

  // Logits in the thousands: exp would overflow without the max shift; softmax is shift-invariant.
  const Matrix<double> big_t = (t.array() * 1000.0 + 5000.0).matrix(), big_s = (s.array() * 1000.0 + 3000.0).matrix();
  const auto big = fcm::dino_loss(big_t, big_s, c);
  const auto ref = fcm::dino_loss((t * 1000.0).eval(), (s * 1000.0).eval(), c);
  CHECK(std::isfinite(big.value));
  CHECK(big.value == Approx(ref.value).epsilon(1e-9));
  const auto big_f = fcm::dino_loss<float>(big_t.cast<float>(), big_s.cast<float>(), c.cast<float>());
  CHECK(std::isfinite(big_f.value));
  CHECK(big_f.grad.allFinite());
  CHECK(big_f.value == Approx(ref.value).epsilon(1e-3));

  CHECK_THROWS_AS(fcm::dino_loss(t, s, Matrix<double>(1, 4)), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::dino_loss(t, s, c, fcm::DinoLossConfig{0.0, 0.07}), fcm::ShapeError);
}

TEST_CASE("DINO centre update is the EMA of the batch mean of the teacher", "[loss]") {
  Matrix<double> c(1, 2), t(2, 2);
  c << 1.0, -1.0;
  t << 0.0, 2.0, 4.0, 6.0;  // batch mean (2, 4)
  fcm::update_dino_center(c, t);
  CHECK(c(0, 0) == Approx(0.9 * 1.0 + 0.1 * 2.0));
  CHECK(c(0, 1) == Approx(0.9 * -1.0 + 0.1 * 4.0));
  fcm::update_dino_center(c, t, 0.0);
  CHECK(c(0, 0) == 2.0);
  CHECK_THROWS_AS(fcm::update_dino_center(c, Matrix<double>(2, 3)), fcm::ShapeError);
}

namespace {

// A linear-regression problem with a known exact solution.
struct Regression {
  Matrix<double> x, y, w_true, b_true;
  Regression() : x(random_matrix(64, 3, 41)), w_true(random_matrix(2, 3, 42)), b_true(random_matrix(1, 2, 43)) {
    y = x * w_true.transpose();
    y.rowwise() += b_true.row(0);
  }
};

template <class T>
T train_step(fcm::Linear<T>& lin, fcm::AdamW<T>& opt, const Matrix<T>& x, const Matrix<T>& y) {
  fcm::zero_grad<T>(lin);
  typename fcm::Linear<T>::Context ctx;
  const auto l = fcm::mse_loss(lin.forward(x, &ctx), y);
  lin.backward(ctx, l.grad);
  opt.step(lin);
  return l.value;
}

}  // namespace

TEST_CASE("AdamW's first step is the closed form: decay, then lr * g / (|g| + eps)", "[optim]") {
  fcm::Linear<double> lin(3, 2);
  fcm::initialize<double>(lin, 1);
  lin.bias().value << 0.5, -0.5;
  const Matrix<double> w0 = lin.weight().value;
  lin.weight().grad = random_matrix(2, 3, 2);
  lin.bias().grad = random_matrix(1, 2, 3);
  const fcm::AdamWConfig cfg{0.1, 0.9, 0.999, 1e-8, 0.2};
  fcm::AdamW<double> opt(cfg);
  opt.step(lin);
  const Matrix<double>& g = lin.weight().grad;
  const Matrix<double> want =
      (w0.array() * (1 - cfg.lr * cfg.weight_decay) - cfg.lr * g.array() / (g.array().abs() + cfg.eps)).matrix();
  CHECK((lin.weight().value - want).cwiseAbs().maxCoeff() < 1e-15);
  CHECK(opt.steps() == 1);
  REQUIRE(opt.state().count("weight") == 1);
  CHECK(opt.state().at("weight").step == 1);
  CHECK((opt.state().at("weight").exp_avg - 0.1 * g).cwiseAbs().maxCoeff() < 1e-16);
}

TEST_CASE("AdamW, driven by the warmup-cosine schedule, solves a linear regression (double and float)", "[optim]") {
  const Regression r;
  const fcm::WarmupCosineSchedule sched({0.05, 1e-4, 20, 1500});
  auto run = [&](auto tag) {
    using T = decltype(tag);
    fcm::Linear<T> lin(3, 2);
    fcm::initialize<T>(lin, 7);
    fcm::AdamW<T> opt({0.05, 0.9, 0.999, 1e-8, 0.0});
    const Matrix<T> x = r.x.cast<T>(), y = r.y.cast<T>();
    const double first = train_step(lin, opt, x, y);  // lr(0) = 0: a step that only fills the moments
    for (std::int64_t s = 1; s < 1500; ++s) {
      opt.set_lr(sched(opt.steps()));
      train_step(lin, opt, x, y);
    }
    fcm::zero_grad<T>(lin);
    const double last = fcm::mse_loss(lin.forward(x), y).value;
    INFO("loss " << first << " -> " << last);
    CHECK(last < 1e-6 * first);
    CHECK((lin.weight().value.template cast<double>() - r.w_true).cwiseAbs().maxCoeff() < 1e-3);
    CHECK((lin.bias().value.template cast<double>() - r.b_true).cwiseAbs().maxCoeff() < 1e-3);
  };
  SECTION("double") { run(double{}); }
  SECTION("float") { run(float{}); }
}

TEST_CASE("AdamW skips frozen parameters: no update, no state", "[optim]") {
  fcm::Linear<double> lin(3, 2);
  fcm::initialize<double>(lin, 1);
  lin.bias().trainable = false;
  const Matrix<double> w0 = lin.weight().value, b0 = lin.bias().value;
  lin.weight().grad.setOnes();
  lin.bias().grad.setOnes();
  fcm::AdamW<double> opt;
  opt.step(lin);
  opt.step(lin);
  CHECK(lin.bias().value == b0);
  CHECK(lin.weight().value != w0);
  CHECK(opt.state().count("bias") == 0);
  CHECK(opt.state().at("weight").step == 2);
  // Unfrozen later, the bias starts its own step count (torch keeps the count per parameter).
  lin.bias().trainable = true;
  opt.step(lin);
  CHECK(opt.state().at("bias").step == 1);
  CHECK(opt.state().at("weight").step == 3);
  CHECK(lin.bias().value != b0);
}

TEST_CASE("AdamW state round-trips: a fresh optimiser given the exported state continues bit-identically",
          "[optim]") {
  const Regression r;
  const Matrix<float> x = r.x.cast<float>(), y = r.y.cast<float>();
  fcm::Linear<float> a(3, 2);
  fcm::initialize<float>(a, 3);
  const fcm::AdamWConfig cfg{0.01, 0.9, 0.999, 1e-8, 0.01};
  fcm::AdamW<float> opt_a(cfg);
  for (int i = 0; i < 5; ++i) train_step(a, opt_a, x, y);

  // "Checkpoint": parameters, per-parameter state and the step count, copied out and back in.
  const auto saved_state = opt_a.state();
  const std::int64_t saved_steps = opt_a.steps();
  fcm::Linear<float> b(3, 2), c(3, 2);
  fcm::copy_parameters<float, float>(b, a);
  fcm::copy_parameters<float, float>(c, a);
  fcm::AdamW<float> opt_b(cfg), opt_c(cfg);
  opt_b.state() = saved_state;
  opt_b.set_steps(saved_steps);

  for (int i = 0; i < 5; ++i) {
    train_step(a, opt_a, x, y);
    train_step(b, opt_b, x, y);
    train_step(c, opt_c, x, y);  // fresh moments: must diverge, or the test proves nothing
  }
  CHECK(b.weight().value == a.weight().value);
  CHECK(b.bias().value == a.bias().value);
  CHECK(opt_b.steps() == opt_a.steps());
  CHECK(opt_b.state().at("weight").exp_avg_sq == opt_a.state().at("weight").exp_avg_sq);
  CHECK(c.weight().value != a.weight().value);
}

namespace {
struct Twice {  // a module that (wrongly) exposes one name twice
  fcm::Linear<double> l{2, 2};
  template <class F>
  void visit_parameters(F&& f, const std::string& p = "") {
    l.visit_parameters(f, p);
    l.visit_parameters(f, p);
  }
};
}  // namespace

TEST_CASE("AdamW rejects bad hyperparameters, mismatched state and duplicate names", "[optim]") {
  CHECK_THROWS_AS(fcm::AdamW<double>({-1.0}), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::AdamW<double>({1e-3, 1.0}), fcm::ShapeError);
  fcm::AdamW<double> opt;
  CHECK_THROWS_AS(opt.set_lr(std::nan("")), fcm::ShapeError);
  fcm::Linear<double> lin(3, 2);
  opt.state()["weight"].exp_avg = Matrix<double>::Zero(3, 3);
  opt.state()["weight"].exp_avg_sq = Matrix<double>::Zero(3, 3);
  CHECK_THROWS_AS(opt.step(lin), fcm::ShapeError);

  Twice twice;
  fcm::AdamW<double> opt2;
  CHECK_THROWS_AS(opt2.step(twice), fcm::ShapeError);
}

TEST_CASE("Warmup-cosine schedule at known steps", "[optim]") {
  const fcm::WarmupCosineSchedule s({1.0, 0.1, 10, 110});
  CHECK(s(0) == 0.0);
  CHECK(s(5) == Approx(0.5).epsilon(1e-15));
  CHECK(s(10) == 1.0);                                                  // end of warmup: base
  CHECK(s(60) == Approx(0.55).epsilon(1e-14));                           // half-way down: (base + min) / 2
  CHECK(s(35) == Approx(0.1 + 0.9 * 0.5 * (1 + std::cos(M_PI / 4))).epsilon(1e-14));
  CHECK(s(109) > 0.1);
  CHECK(s(110) == 0.1);                                                 // end: min_lr, then held
  CHECK(s(100000) == 0.1);
  for (std::int64_t i = 10; i < 110; ++i) CHECK(s(i + 1) <= s(i));     // monotone decay
  const fcm::WarmupCosineSchedule no_warmup({2.0, 0.0, 0, 4});
  CHECK(no_warmup(0) == 2.0);
  CHECK(no_warmup(2) == Approx(1.0).epsilon(1e-15));
  CHECK(no_warmup(4) == 0.0);
  CHECK_THROWS_AS(s(-1), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::WarmupCosineSchedule({1.0, 0.0, 20, 10}), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::WarmupCosineSchedule({1.0, 0.0, 0, 0}), fcm::ShapeError);
}

TEST_CASE("Gradient clipping: small gradients untouched, large ones scaled to the max norm", "[optim]") {
  fcm::Linear<double> lin(4, 3);
  lin.weight().grad = random_matrix(3, 4, 1);
  lin.bias().grad = random_matrix(1, 3, 2);
  const double norm = std::sqrt(lin.weight().grad.squaredNorm() + lin.bias().grad.squaredNorm());
  CHECK(fcm::grad_norm<double>(lin) == Approx(norm).epsilon(1e-15));

  const Matrix<double> gw = lin.weight().grad, gb = lin.bias().grad;
  CHECK(fcm::clip_grad_norm<double>(lin, 2.0 * norm) == Approx(norm).epsilon(1e-15));
  CHECK(lin.weight().grad == gw);  // bit-identical
  CHECK(lin.bias().grad == gb);

  const double max_norm = 0.25 * norm;
  CHECK(fcm::clip_grad_norm<double>(lin, max_norm) == Approx(norm).epsilon(1e-15));
  const double coef = max_norm / (norm + 1e-6);
  CHECK(fcm::grad_norm<double>(lin) == Approx(max_norm).epsilon(1e-6));
  CHECK((lin.weight().grad - coef * gw).cwiseAbs().maxCoeff() < 1e-15);  // direction kept
  CHECK((lin.bias().grad - coef * gb).cwiseAbs().maxCoeff() < 1e-15);

  // Frozen parameters are neither counted nor scaled.
  lin.weight().grad = gw;
  lin.bias().grad = gb * 1000.0;
  lin.bias().trainable = false;
  CHECK(fcm::clip_grad_norm<double>(lin, 1e6) == Approx(gw.norm()).epsilon(1e-15));
  CHECK(fcm::clip_grad_norm<double>(lin, 1e-3) == Approx(gw.norm()).epsilon(1e-15));
  CHECK(lin.bias().grad == gb * 1000.0);
  CHECK_THROWS_AS(fcm::clip_grad_norm<double>(lin, -1.0), fcm::ShapeError);
}

TEST_CASE("EMA converges to a constant parameter, copies into a teacher and swaps for evaluation", "[optim]") {
  fcm::Linear<double> student(3, 2);
  fcm::initialize<double>(student, 5);
  fcm::Ema<double> ema(0.9);
  ema.reset(student);
  const Matrix<double> s0 = student.weight().value;
  student.weight().value.setConstant(0.7);  // the "trained" value, constant from now on
  for (int i = 0; i < 10; ++i) ema.update(student);
  // shadow = c + (s0 - c) d^n
  const Matrix<double> want = (0.7 + (s0.array() - 0.7) * std::pow(0.9, 10)).matrix();
  CHECK((ema.shadow().at("weight") - want).cwiseAbs().maxCoeff() < 1e-14);
  for (int i = 0; i < 400; ++i) ema.update(student);
  CHECK((ema.shadow().at("weight").array() - 0.7).abs().maxCoeff() < 1e-15 + 1e-12);
  CHECK(ema.updates() == 410);

  fcm::Linear<double> teacher(3, 2);
  ema.copy_to(teacher);
  CHECK(teacher.weight().value == ema.shadow().at("weight"));
  CHECK(teacher.bias().value == ema.shadow().at("bias"));

  student.weight().value.setConstant(-3.0);
  const Matrix<double> live = student.weight().value, avg = ema.shadow().at("weight");
  ema.swap(student);
  CHECK(student.weight().value == avg);
  CHECK(ema.shadow().at("weight") == live);
  ema.swap(student);
  CHECK(student.weight().value == live);
  CHECK(ema.shadow().at("weight") == avg);

  // A frozen parameter's shadow is its value, bit for bit.
  student.bias().trainable = false;
  student.bias().value << 0.123456789, -1.0 / 3.0;
  ema.update(student, 0.5);
  CHECK(ema.shadow().at("bias") == student.bias().value);

  fcm::Linear<double> other(3, 4);
  CHECK_THROWS_AS(ema.copy_to(other), fcm::ShapeError);
  CHECK_THROWS_AS(ema.copy_to(teacher, "teacher."), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::Ema<double>(1.5), fcm::ShapeError);
}
