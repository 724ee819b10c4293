// ODE solvers, the flow-matching generator with classifier-free guidance, and the diffusion baseline.
//
// The velocity models below are not mocks: each is the exact optimal field of its objective for Gaussian
// data, whose transport is known in closed form, so a sampler's output can be compared with the truth.
//
// Built alone with -DFCM_FLOW_EIGEN_MALLOC_GUARD (see the last test case), this file also runs the
// sampling loops under Eigen's runtime malloc guard. That define changes Eigen's inline allocation functions,
// so it must never be set in one translation unit of the shared fcm_tests executable only (ODR).
#ifdef FCM_FLOW_EIGEN_MALLOC_GUARD
#define EIGEN_RUNTIME_NO_MALLOC
#include <stdexcept>
#define eigen_assert(x)                                                          \
  do {                                                                           \
    if (!(x)) throw std::runtime_error("Eigen assertion failed: " #x);          \
  } while (false)
#endif

#include <fcm/core/rng.hpp>
#include <fcm/core/tensor.hpp>
#include <fcm/flow/diffusion.hpp>
#include <fcm/flow/flow_matching.hpp>
#include <fcm/flow/solver.hpp>

#include <catch2/catch.hpp>

#include <cmath>
#include <tuple>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;

namespace {

using Catch::Matchers::Contains;

Matrix<double> random_normal(Index rows, Index cols, std::uint64_t seed, double scale = 1.0) {
  fcm::Rng rng(seed);
  Matrix<double> m(rows, cols);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = scale * rng.normal();
  return m;
}

// [B, E]: the mean of each sample's valid text rows (0 for a sample without text, and for zeroed text).
template <class T>
Matrix<T> text_means(const Matrix<T>& text, const Padding& text_pad) {
  Matrix<T> mu = Matrix<T>::Zero(text_pad.batch, text.cols());
  for (Index b = 0; b < text_pad.batch; ++b)
    if (text_pad.length(b) > 0)
      mu.row(b) = text.middleRows(b * text_pad.time, text_pad.length(b)).colwise().sum() / T(text_pad.length(b));
  return mu;
}

// The exact flow-matching velocity between N(0, I) and N(mu_b, sigma^2 I), mu_b = mean of sample b's text
// features (so zeroed text is the target N(0, sigma^2 I)). On the path z_t = t z1 + (1 - t) z0:
//   v(z, t) = E[z1 - z0 | z_t = z] = mu + k(t) (z - t mu),  k(t) = (t sigma^2 - (1 - t)) / (t^2 sigma^2 + (1 - t)^2)
// whose flow is z(t) = t mu + sqrt(t^2 sigma^2 + (1 - t)^2) z(0), so z(1) = mu + sigma z(0) exactly. v is
// affine in mu, so CFG with scale s is the field of the target mean s mu. It writes its formula on padded
// rows too (non-zero there), which the sampler must mask.
template <class T>
struct GaussianFlowField {
  double sigma = 0.5;
  struct Cond {
    Matrix<T> mu;  // [B, D]
  };
  mutable int prepare_calls = 0;
  mutable Index prepare_batch = -1;
  mutable int velocity_calls = 0;
  mutable Index velocity_rows = -1;

  Cond prepare(const Matrix<T>& text, const Padding& text_pad) const {
    ++prepare_calls;
    prepare_batch = text_pad.batch;
    return Cond{text_means(text, text_pad)};
  }

  void velocity(const Matrix<T>& z, const Padding& pad, const Matrix<T>& t, const Cond& c, Matrix<T>& out) const {
    ++velocity_calls;
    velocity_rows = z.rows();
    out.resize(z.rows(), z.cols());
    const double s2 = sigma * sigma;
    for (Index b = 0; b < pad.batch; ++b) {
      const double tb = static_cast<double>(t(b, 0));
      const T k = static_cast<T>((tb * s2 - (1.0 - tb)) / (tb * tb * s2 + (1.0 - tb) * (1.0 - tb)));
      for (Index r = b * pad.time; r < (b + 1) * pad.time; ++r)
        out.row(r) = c.mu.row(b) + k * (z.row(r) - T(tb) * c.mu.row(b));
    }
  }
};

// The exact denoiser of x0 ~ N(mu_b, sigma^2 I) under x_k = a x0 + s eps (a^2 = abar_k, s^2 = 1 - abar_k):
//   E[eps | x] = s (x - a mu) / V,  E[x0 | x] = mu + a sigma^2 (x - a mu) / V,  V = a^2 sigma^2 + s^2,
// and E[v | x] = a E[eps | x] - s E[x0 | x]. The step k is recovered from the network time tau = k / K.
template <class T>
struct GaussianDenoiser {
  const fcm::Diffusion<T>* diffusion = nullptr;
  double sigma = 0.5;
  using Cond = typename GaussianFlowField<T>::Cond;

  Cond prepare(const Matrix<T>& text, const Padding& text_pad) const { return Cond{text_means(text, text_pad)}; }

  void velocity(const Matrix<T>& x, const Padding& pad, const Matrix<T>& t, const Cond& c, Matrix<T>& out) const {
    out.resize(x.rows(), x.cols());
    const double s2 = sigma * sigma;
    for (Index b = 0; b < pad.batch; ++b) {
      const int k = diffusion->step_of(static_cast<double>(t(b, 0)));
      const double ab = diffusion->alpha_bar()[static_cast<size_t>(k)];
      const double a = std::sqrt(ab), s = std::sqrt(1.0 - ab), V = ab * s2 + (1.0 - ab);
      const bool eps = diffusion->config().prediction == fcm::Prediction::Epsilon;
      // out = ce (x - a mu) + cm mu, both predictions being affine in (x - a mu) and mu.
      const T ce = static_cast<T>(eps ? s / V : a * s / V - s * a * s2 / V);
      const T cm = static_cast<T>(eps ? 0.0 : -s);
      for (Index r = b * pad.time; r < (b + 1) * pad.time; ++r)
        out.row(r) = ce * (x.row(r) - T(a) * c.mu.row(b)) + cm * c.mu.row(b);
    }
  }
};

// A batch of four samples of different lengths, 3-d latents, and text whose per-sample means are the
// targets' means.
struct Scene {
  Padding pad{60, {60, 45, 60, 30}};
  Padding text_pad{5, {5, 3, 4, 2}};
  Index dim = 3;
  Matrix<double> text = random_normal(20, 3, 11, 2.0);
  Matrix<double> mu() const { return text_means(text, text_pad); }
};

// z0 as the samplers draw it from Rng(seed).
Matrix<double> noise_of(const Padding& pad, Index dim, std::uint64_t seed) {
  fcm::Rng rng(seed);
  Matrix<double> z(pad.rows(), dim);
  fcm::detail::fill_gaussian(z, pad, rng);
  return z;
}

double max_abs_valid(const Matrix<double>& d, const Padding& pad) {
  double m = 0.0;
  for (Index r = 0; r < d.rows(); ++r)
    if (pad.valid(r)) m = std::max(m, d.row(r).cwiseAbs().maxCoeff());
  return m;
}

bool padded_rows_zero(const Matrix<double>& x, const Padding& pad) {
  for (Index r = 0; r < x.rows(); ++r)
    if (!pad.valid(r) && x.row(r).cwiseAbs().maxCoeff() != 0.0) return false;
  return true;
}

// Per sample b: mean and (population) std of its valid rows, per latent dim.
std::pair<Matrix<double>, Matrix<double>> sample_moments(const Matrix<double>& x, const Padding& pad) {
  Matrix<double> mean(pad.batch, x.cols()), sd(pad.batch, x.cols());
  for (Index b = 0; b < pad.batch; ++b) {
    const auto rows = x.middleRows(b * pad.time, pad.length(b));
    mean.row(b) = rows.colwise().mean();
    for (Index d = 0; d < x.cols(); ++d)
      sd(b, d) = std::sqrt((rows.col(d).array() - mean(b, d)).square().mean());
  }
  return {mean, sd};
}

// ---- solvers ---------------------------------------------------------------------------------------------

// dz/dt = lambda_j z + c cos(w t) per column j; closed form by variation of constants.
struct ForcedLinear {
  std::vector<double> lambda{-2.0, 0.5, -1.0};
  double c = 1.5, w = 3.0;
  void operator()(const Matrix<double>& z, double t, Matrix<double>& v) const {
    v.resize(z.rows(), z.cols());
    for (Index r = 0; r < z.rows(); ++r)
      for (Index j = 0; j < z.cols(); ++j) v(r, j) = lambda[size_t(j)] * z(r, j) + c * std::cos(w * t);
  }
  Matrix<double> exact(const Matrix<double>& z0, double t) const {
    Matrix<double> z(z0.rows(), z0.cols());
    for (Index j = 0; j < z0.cols(); ++j) {
      const double l = lambda[size_t(j)], A = -l * c / (w * w + l * l), B = c * w / (w * w + l * l);
      for (Index r = 0; r < z0.rows(); ++r)
        z(r, j) = std::exp(l * t) * (z0(r, j) - A) + A * std::cos(w * t) + B * std::sin(w * t);
    }
    return z;
  }
};

template <class S, class F>
double solve_error(const F& f, const Matrix<double>& z0, const Matrix<double>& exact, int steps, int* calls) {
  S solver;
  Matrix<double> z = z0;
  int n = 0;
  auto counted = [&](const Matrix<double>& x, double t, Matrix<double>& v) {
    ++n;
    f(x, t, v);
  };
  fcm::integrate(solver, counted, z, fcm::TimeGrid::uniform(steps));
  if (calls) *calls = n;
  return (z - exact).cwiseAbs().maxCoeff();
}

template <class S>
void check_order(int n_base) {
  INFO("solver " << S::name);
  const Matrix<double> z0 = random_normal(4, 3, 5);
  ForcedLinear ode;
  int calls = 0;
  const double e1 = solve_error<S>(ode, z0, ode.exact(z0, 1.0), n_base, &calls);
  const double e2 = solve_error<S>(ode, z0, ode.exact(z0, 1.0), 2 * n_base, nullptr);
  CHECK(calls == n_base * S::evaluations);
  const double observed = std::log2(e1 / e2);
  INFO("forced linear ODE: e_N = " << e1 << ", e_2N = " << e2 << ", observed order " << observed);
  CHECK(observed > S::order - 0.15);
  CHECK(observed < S::order + 0.35);

  // The exact flow-matching field of N(0, I) -> N(mu, sigma^2 I), a non-linear function of t.
  GaussianFlowField<double> field{0.3};
  const Padding pad = Padding::full(2, 3);
  typename GaussianFlowField<double>::Cond cond{random_normal(2, 3, 6, 2.0)};
  auto f = [&](const Matrix<double>& z, double t, Matrix<double>& v) {
    const Matrix<double> tt = Matrix<double>::Constant(2, 1, t);
    field.velocity(z, pad, tt, cond, v);
  };
  const Matrix<double> x0 = random_normal(6, 3, 7);
  Matrix<double> x1(6, 3);
  for (Index r = 0; r < 6; ++r) x1.row(r) = cond.mu.row(r / 3) + field.sigma * x0.row(r);
  const double g1 = solve_error<S>(f, x0, x1, n_base, nullptr);
  const double g2 = solve_error<S>(f, x0, x1, 2 * n_base, nullptr);
  const double observed_g = std::log2(g1 / g2);
  // Only a lower bound here: on this field the leading error terms of Midpoint cancel (it shows ~3), and
  // RK4 is still above its asymptotic slope at these step counts.
  INFO("Gaussian flow: e_N = " << g1 << ", e_2N = " << g2 << ", observed order " << observed_g);
  CHECK(observed_g > S::order - 0.2);
}

struct NotASolver {};
struct SolverWithoutStep {
  using Scalar = double;
  static constexpr int order = 1;
  static constexpr int evaluations = 1;
  void reserve(Index, Index) {}
};

// Reallocates its stage buffer on every step (the new buffer exists before the old one is freed, so its
// address changes): the workspace check must catch it.
template <class T>
class ReallocatingEuler {
 public:
  using Scalar = T;
  static constexpr int order = 1;
  static constexpr int evaluations = 1;
  static constexpr const char* name = "reallocating-euler";
  void reserve(Index rows, Index cols) { k_.resize(rows, cols); }
  template <class F>
  void step(F&& f, Matrix<T>& z, T t, T h) {
    Matrix<T> fresh(z.rows(), z.cols());
    k_.swap(fresh);
    f(static_cast<const Matrix<T>&>(z), t, k_);
    z += h * k_;
  }
  std::array<const Matrix<T>*, 1> buffers() const { return {&k_}; }

 private:
  Matrix<T> k_;
};

// Records every workspace matrix's storage after step 1 and flags any change at a later step.
struct StorageWatch {
  std::vector<std::tuple<const double*, Index, Index>> first;
  int later_steps = 0;
  int moved = 0;
  int last_step = 0;
  StorageWatch() { first.reserve(32); }
  void operator()(const fcm::SampleStep<double>& s) {
    last_step = s.step;
    if (s.step == 1) {
      first.clear();
      for (const Matrix<double>* m : s.workspace) first.emplace_back(m->data(), m->rows(), m->cols());
      return;
    }
    ++later_steps;
    for (size_t i = 0; i < s.workspace.size(); ++i) {
      const Matrix<double>* m = s.workspace[i];
      if (std::make_tuple(static_cast<const double*>(m->data()), m->rows(), m->cols()) != first[i]) ++moved;
    }
  }
};

template <class S>
StorageWatch watch_flow(bool cfg) {
  Scene sc;
  GaussianFlowField<double> field;
  fcm::FlowMatchingConfig cfgs;
  cfgs.steps = 6;
  cfgs.cfg = cfg;
  fcm::FlowMatching<S> fm(cfgs);
  StorageWatch watch;
  fcm::Rng rng(3);
  fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, rng, watch);
  return watch;
}

// One driver for either generator: Table 4's comparison needs nothing but the type.
template <class G, class Model>
std::pair<fcm::TrainingPair<double>, Matrix<double>> train_pair_and_sample(G& gen, const Model& model,
                                                                            const Scene& sc,
                                                                            const Matrix<double>& z1) {
  fcm::Rng rng(21);
  auto pair = gen.training_pair(z1, sc.pad, sc.text, sc.text_pad, rng);
  auto l = gen.loss(pair.target, pair, sc.pad);  // a perfect prediction
  REQUIRE(l.value == 0.0);
  return {std::move(pair), gen.sample(model, sc.text, sc.text_pad, sc.pad, sc.dim, rng)};
}

}  // namespace

TEST_CASE("Euler Midpoint Heun and RK4 reach orders 1 2 2 and 4", "[flow][solver]") {
  check_order<fcm::Euler<double>>(32);
  check_order<fcm::Midpoint<double>>(32);
  check_order<fcm::Heun<double>>(32);
  check_order<fcm::RK4<double>>(16);
}

TEST_CASE("TimeGrid is uniform by default and validates custom points", "[flow][solver]") {
  const auto g = fcm::TimeGrid::uniform(40);
  REQUIRE(g.steps() == 40);
  CHECK(g[0] == 0.0);
  CHECK(g[40] == 1.0);
  CHECK(g[10] == Approx(0.25));
  const fcm::TimeGrid custom({0.0, 0.1, 0.5, 1.0});
  CHECK(custom.steps() == 3);
  CHECK_THROWS_WITH(fcm::TimeGrid::uniform(0), Contains("steps must be >= 1"));
  CHECK_THROWS_WITH(fcm::TimeGrid({0.0, 0.5, 0.5, 1.0}), Contains("increase strictly"));
  CHECK_THROWS_WITH(fcm::TimeGrid({0.1, 1.0}), Contains("start at exactly 0"));
  CHECK_THROWS_WITH(fcm::TimeGrid({0.0, 0.9}), Contains("end at exactly 1"));
  CHECK_THROWS_WITH(fcm::TimeGrid({0.0}), Contains("at least 2 points"));
}

TEST_CASE("Solver and VelocityModel concepts accept the library types and reject others", "[flow][solver]") {
  STATIC_REQUIRE(fcm::Solver<fcm::Euler<float>>);
  STATIC_REQUIRE(fcm::Solver<fcm::Midpoint<double>>);
  STATIC_REQUIRE(fcm::Solver<fcm::Heun<float>>);
  STATIC_REQUIRE(fcm::Solver<fcm::RK4<double>>);
  STATIC_REQUIRE(fcm::Solver<ReallocatingEuler<double>>);
  STATIC_REQUIRE_FALSE(fcm::Solver<NotASolver>);
  STATIC_REQUIRE_FALSE(fcm::Solver<SolverWithoutStep>);
  STATIC_REQUIRE_FALSE(fcm::Solver<int>);
  STATIC_REQUIRE(fcm::VelocityModel<GaussianFlowField<double>, double>);
  STATIC_REQUIRE(fcm::VelocityModel<GaussianDenoiser<float>, float>);
  // The scalar must match exactly: a double model is not a float velocity model.
  STATIC_REQUIRE_FALSE(fcm::VelocityModel<GaussianFlowField<double>, float>);
  STATIC_REQUIRE_FALSE(fcm::VelocityModel<NotASolver, double>);
}

TEST_CASE("RK4 on the exact optimal velocity transports N(0 I) to N(mu sigma^2 I)", "[flow][sampling]") {
  Scene sc;
  GaussianFlowField<double> field{0.5};
  fcm::FlowMatchingConfig cfg;
  cfg.cfg = false;
  fcm::FlowMatching<fcm::RK4<double>> fm(cfg);
  fcm::Rng rng(42);
  const Matrix<double> z1 = fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, rng);
  const Matrix<double> z0 = noise_of(sc.pad, sc.dim, 42);
  const Matrix<double> mu = sc.mu();

  // Sample by sample, the closed-form transport z1 = mu + sigma z0.
  Matrix<double> exact(z0.rows(), z0.cols());
  for (Index r = 0; r < z0.rows(); ++r) exact.row(r) = mu.row(r / sc.pad.time) + field.sigma * z0.row(r);
  const double err = max_abs_valid(z1 - exact, sc.pad);
  INFO("max |z1 - (mu + sigma z0)| = " << err);
  CHECK(err < 1e-7);

  // And the distribution: per-sample mean / std within a few standard errors (n = 90..180 values).
  const auto [mean, sd] = sample_moments(z1, sc.pad);
  for (Index b = 0; b < sc.pad.batch; ++b) {
    const double se = field.sigma / std::sqrt(double(sc.pad.length(b)));
    for (Index d = 0; d < sc.dim; ++d) {
      INFO("sample " << b << " dim " << d << ": mean " << mean(b, d) << " vs " << mu(b, d) << ", std " << sd(b, d));
      CHECK(std::abs(mean(b, d) - mu(b, d)) < 4 * se);
      CHECK(std::abs(sd(b, d) - field.sigma) < 4 * se);
    }
  }
  CHECK(padded_rows_zero(z1, sc.pad));
}

TEST_CASE("CFG scale 1 is the conditional velocity and scale 0 the unconditional one", "[flow][cfg]") {
  Scene sc;
  GaussianFlowField<double> field;
  const Matrix<double> z = random_normal(sc.pad.rows(), sc.dim, 8);
  const Matrix<double> t = Matrix<double>::Constant(sc.pad.batch, 1, 0.3);

  Matrix<double> v_c, v_u, out;
  field.velocity(z, sc.pad, t, field.prepare(sc.text, sc.text_pad), v_c);
  field.velocity(z, sc.pad, t, field.prepare(Matrix<double>::Zero(20, 3), sc.text_pad), v_u);
  REQUIRE((v_c - v_u).cwiseAbs().maxCoeff() > 0.1);  // the text matters

  field.prepare_calls = 0;
  fcm::GuidedModel<double, GaussianFlowField<double>> one(field, sc.text, sc.text_pad, sc.pad, sc.dim, 1.0, true);
  CHECK_FALSE(one.stacked());  // s = 1 needs no unconditional branch: one batch of B
  one(z, 0.3, out);
  CHECK(field.prepare_batch == sc.pad.batch);
  CHECK(field.velocity_rows == sc.pad.rows());
  CHECK((out - v_c).cwiseAbs().maxCoeff() == 0.0);

  fcm::GuidedModel<double, GaussianFlowField<double>> zero(field, sc.text, sc.text_pad, sc.pad, sc.dim, 0.0, true);
  CHECK(zero.stacked());
  zero(z, 0.3, out);
  CHECK(field.prepare_batch == 2 * sc.pad.batch);
  CHECK(field.velocity_rows == 2 * sc.pad.rows());
  CHECK((out - v_u).cwiseAbs().maxCoeff() == 0.0);

  fcm::GuidedModel<double, GaussianFlowField<double>> off(field, sc.text, sc.text_pad, sc.pad, sc.dim, 2.0, false);
  CHECK_FALSE(off.stacked());
  off(z, 0.3, out);
  CHECK((out - v_c).cwiseAbs().maxCoeff() == 0.0);
  CHECK(field.prepare_calls == 3);
}

TEST_CASE("The 2B guided batch equals separate conditional and unconditional calls", "[flow][cfg]") {
  Scene sc;
  GaussianFlowField<double> field;
  const double s = 2.5;
  const Matrix<double> zero_text = Matrix<double>::Zero(sc.text.rows(), sc.text.cols());
  const auto cond_c = field.prepare(sc.text, sc.text_pad);
  const auto cond_u = field.prepare(zero_text, sc.text_pad);
  auto separate = [&](const Matrix<double>& z, double t, Matrix<double>& v) {
    const Matrix<double> tt = Matrix<double>::Constant(sc.pad.batch, 1, t);
    Matrix<double> vc, vu;
    field.velocity(z, sc.pad, tt, cond_c, vc);
    field.velocity(z, sc.pad, tt, cond_u, vu);
    v = vu + s * (vc - vu);
  };

  const Matrix<double> z = random_normal(sc.pad.rows(), sc.dim, 9);
  fcm::GuidedModel<double, GaussianFlowField<double>> guided(field, sc.text, sc.text_pad, sc.pad, sc.dim, s, true);
  Matrix<double> a, b;
  guided(z, 0.7, a);
  separate(z, 0.7, b);
  CHECK((a - b).cwiseAbs().maxCoeff() == 0.0);

  // End to end: the sampler (Euler, 12 steps) against a hand-written Euler loop over separate calls.
  fcm::FlowMatchingConfig cfg;
  cfg.steps = 12;
  cfg.cfg_scale = s;
  fcm::FlowMatching<fcm::Euler<double>> fm(cfg);
  field.prepare_calls = field.velocity_calls = 0;
  fcm::Rng rng(5);
  const Matrix<double> out = fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, rng);
  CHECK(field.prepare_calls == 1);  // once, on the 2B text batch, before the loop
  CHECK(field.prepare_batch == 2 * sc.pad.batch);
  CHECK(field.velocity_calls == 12);
  CHECK(field.velocity_rows == 2 * sc.pad.rows());

  Matrix<double> ref = noise_of(sc.pad, sc.dim, 5), v;
  for (int i = 0; i < 12; ++i) {
    separate(ref, i / 12.0, v);
    ref += (1.0 / 12.0) * v;
    fcm::zero_padding(ref, sc.pad);
  }
  CHECK((out - ref).cwiseAbs().maxCoeff() < 1e-12);

  // CFG of this affine field is the field of the target mean s mu: RK4 lands on s mu + sigma z0.
  fcm::FlowMatching<fcm::RK4<double>> rk(cfg);
  fcm::Rng rng2(6);
  const Matrix<double> z1 = rk.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, rng2);
  const Matrix<double> z0 = noise_of(sc.pad, sc.dim, 6), mu = sc.mu();
  Matrix<double> exact(z0.rows(), z0.cols());
  for (Index r = 0; r < z0.rows(); ++r) exact.row(r) = s * mu.row(r / sc.pad.time) + field.sigma * z0.row(r);
  CHECK(max_abs_valid(z1 - exact, sc.pad) < 1e-6);
}

TEST_CASE("Padded latent rows are zero after every solver update", "[flow][sampling]") {
  Scene sc;
  GaussianFlowField<double> field;  // writes non-zero velocities on padded rows
  fcm::FlowMatchingConfig cfg;
  cfg.steps = 10;
  fcm::FlowMatching<fcm::Heun<double>> fm(cfg);
  int steps_seen = 0, dirty = 0;
  auto check = [&](const fcm::SampleStep<double>& s) {
    ++steps_seen;
    CHECK(s.steps == 10);
    if (!padded_rows_zero(s.state, sc.pad)) ++dirty;
  };
  fcm::Rng rng(1);
  const Matrix<double> z = fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, rng, check);
  CHECK(steps_seen == 10);
  CHECK(dirty == 0);
  CHECK(padded_rows_zero(z, sc.pad));

  // The mask is what keeps them zero: one unmasked Heun step of this field makes them non-zero.
  Matrix<double> probe = noise_of(sc.pad, sc.dim, 1);
  fcm::Heun<double> heun;
  fcm::GuidedModel<double, GaussianFlowField<double>> g(field, sc.text, sc.text_pad, sc.pad, sc.dim, 2.0, true);
  heun.step(g, probe, 0.0, 0.1);
  CHECK_FALSE(padded_rows_zero(probe, sc.pad));
}

TEST_CASE("The same seed gives the same sample and another seed another", "[flow][sampling]") {
  Scene sc;
  GaussianFlowField<double> field;
  fcm::FlowMatching<fcm::Midpoint<double>> fm;
  fcm::Rng a(77), b(77), c(78);
  const Matrix<double> za = fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, a);
  const Matrix<double> zb = fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, b);
  const Matrix<double> zc = fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, c);
  CHECK((za - zb).cwiseAbs().maxCoeff() == 0.0);
  CHECK((za - zc).cwiseAbs().maxCoeff() > 0.1);
  CHECK(fm.steps() == 40);
  CHECK(fm.evaluations() == 80);

  fcm::DiffusionConfig dc;
  dc.steps = 50;
  fcm::Diffusion<double> diff(dc);
  GaussianDenoiser<double> den{&diff};
  fcm::Rng d1(9), d2(9);
  const Matrix<double> xa = diff.sample(den, sc.text, sc.text_pad, sc.pad, sc.dim, d1);
  const Matrix<double> xb = diff.sample(den, sc.text, sc.text_pad, sc.pad, sc.dim, d2);
  CHECK((xa - xb).cwiseAbs().maxCoeff() == 0.0);
}

TEST_CASE("Known latent rows follow the training path and end exactly known, the others as sampled", "[flow][control]") {
  Scene sc;
  GaussianFlowField<double> field;  // row-independent: a row's path depends on that row alone
  const Matrix<double> z0 = noise_of(sc.pad, sc.dim, 5);
  fcm::KnownLatent<double> known{random_normal(sc.pad.rows(), sc.dim, 21, 1.0),
                                 std::vector<std::uint8_t>(static_cast<size_t>(sc.pad.rows()), 0)};
  // a prefix of sample 0, a gap-and-keyframe pattern in sample 1, nothing in sample 2, all of sample 3
  for (Index r = 0; r < 10; ++r) known.rows[static_cast<size_t>(r)] = 1;
  for (Index r : {Index(60 + 5), Index(60 + 6), Index(60 + 30)}) known.rows[static_cast<size_t>(r)] = 1;
  for (Index r = 180; r < 180 + 30; ++r) known.rows[static_cast<size_t>(r)] = 1;
  fcm::FlowMatching<fcm::Heun<double>> fm;
  const Matrix<double> free = fm.sample_from(field, sc.text, sc.text_pad, sc.pad, z0);
  int steps_seen = 0;
  bool on_path = true;
  const Matrix<double> z = fm.sample_known(field, sc.text, sc.text_pad, sc.pad, z0, known, [&](const auto& st) {
    ++steps_seen;
    const double t = fm.grid()[st.step];
    for (Index r = 0; r < z0.rows(); ++r)
      if (known.rows[static_cast<size_t>(r)] &&
          (st.state.row(r) - (t * known.value.row(r) + (1 - t) * z0.row(r))).cwiseAbs().maxCoeff() > 1e-12)
        on_path = false;  // (not ==: a -march=native build may contract the two sides into FMAs differently)
  });
  CHECK(steps_seen == fm.steps());
  CHECK(on_path);
  for (Index r = 0; r < z.rows(); ++r) {
    INFO("row " << r);
    if (known.rows[static_cast<size_t>(r)])
      CHECK(z.row(r) == known.value.row(r));  // exactly
    else
      CHECK(z.row(r) == free.row(r));  // bit for bit: nothing reached the row from the known ones
  }
  CHECK(padded_rows_zero(z, sc.pad));
  // No marks: sample_from's bits.
  fcm::KnownLatent<double> none{known.value, std::vector<std::uint8_t>(static_cast<size_t>(sc.pad.rows()), 0)};
  CHECK((fm.sample_known(field, sc.text, sc.text_pad, sc.pad, z0, none) - free).cwiseAbs().maxCoeff() == 0.0);
  // Shapes are checked, naming both.
  fcm::KnownLatent<double> bad{Matrix<double>::Zero(3, sc.dim), {1, 0, 1}};
  CHECK_THROWS_WITH(fm.sample_known(field, sc.text, sc.text_pad, sc.pad, z0, bad),
                    Contains("known latent must be [240, 3] with one mark per row, got [3, 3] and 3 marks"));
}

TEST_CASE("Sampling loops keep their buffers after the first step", "[flow][alloc]") {
  for (bool cfg : {true, false}) {
    INFO("cfg " << cfg);
    for (const StorageWatch& w : {watch_flow<fcm::Euler<double>>(cfg), watch_flow<fcm::Midpoint<double>>(cfg),
                                  watch_flow<fcm::Heun<double>>(cfg), watch_flow<fcm::RK4<double>>(cfg)}) {
      CHECK(w.later_steps == 5);
      CHECK(w.moved == 0);
    }
  }
  // The watch can fail: a solver that reallocates its stage every step is caught (malloc hands the freed
  // block back every other step, so not at every step).
  const StorageWatch bad = watch_flow<ReallocatingEuler<double>>(true);
  CHECK(bad.later_steps == 5);
  CHECK(bad.moved >= 2);

  Scene sc;
  for (auto sampler : {fcm::DiffusionSampler::Ddpm, fcm::DiffusionSampler::Ddim}) {
    fcm::DiffusionConfig dc;
    dc.steps = 8;
    dc.sampler = sampler;
    fcm::Diffusion<double> diff(dc);
    GaussianDenoiser<double> den{&diff};
    StorageWatch w;
    fcm::Rng rng(4);
    diff.sample(den, sc.text, sc.text_pad, sc.pad, sc.dim, rng, w);
    CHECK(w.later_steps == 7);
    CHECK(w.moved == 0);
  }
}

TEST_CASE("Flow training pairs follow the linear path with masks and condition dropout", "[flow][training]") {
  Scene sc;
  Matrix<double> z1 = random_normal(sc.pad.rows(), sc.dim, 12, 1.5);
  fcm::FlowMatchingConfig cfg;
  cfg.p_uncond = 0.5;
  fcm::FlowMatching<fcm::Euler<double>> fm(cfg);
  fcm::Rng rng(13);
  const auto pair = fm.training_pair(z1, sc.pad, sc.text, sc.text_pad, rng);
  REQUIRE(pair.input.rows() == sc.pad.rows());
  REQUIRE(pair.input.cols() == sc.dim);
  REQUIRE(pair.t.rows() == sc.pad.batch);
  REQUIRE(pair.t.cols() == 1);
  REQUIRE(pair.text.rows() == sc.text.rows());
  REQUIRE(pair.dropped.size() == size_t(sc.pad.batch));
  for (const auto* m : {&pair.input, &pair.target, &pair.noise}) CHECK(padded_rows_zero(*m, sc.pad));

  for (Index b = 0; b < sc.pad.batch; ++b) {
    const double t = pair.t(b, 0);
    CHECK(t >= 0.0);
    CHECK(t < 1.0);
    for (Index r = b * sc.pad.time; r < b * sc.pad.time + sc.pad.length(b); ++r) {
      CHECK((pair.input.row(r) - (t * z1.row(r) + (1 - t) * pair.noise.row(r))).cwiseAbs().maxCoeff() < 1e-15);
      CHECK((pair.target.row(r) - (z1.row(r) - pair.noise.row(r))).cwiseAbs().maxCoeff() < 1e-15);
    }
    const auto rows = [&](const Matrix<double>& m) { return m.middleRows(b * sc.text_pad.time, sc.text_pad.time); };
    if (pair.dropped[size_t(b)])
      CHECK(rows(pair.text).cwiseAbs().maxCoeff() == 0.0);
    else
      CHECK((rows(pair.text) - rows(sc.text)).cwiseAbs().maxCoeff() == 0.0);
  }
  // The noise is standard normal on the valid rows (585 values).
  double sum = 0, sq = 0;
  for (Index r = 0; r < pair.noise.rows(); ++r)
    if (sc.pad.valid(r)) {
      sum += pair.noise.row(r).sum();
      sq += pair.noise.row(r).squaredNorm();
    }
  const double count = double(sc.pad.valid_rows() * sc.dim);
  CHECK(std::abs(sum / count) < 0.15);
  CHECK(std::sqrt(sq / count) == Approx(1.0).margin(0.1));

  // Loss: mean over valid rows x D, gradient 2 (pred - target) / count there, 0 on padding.
  const Matrix<double> pred = random_normal(sc.pad.rows(), sc.dim, 14);
  const auto l = fm.loss(pred, pair, sc.pad);
  double want = 0.0;
  Matrix<double> grad = Matrix<double>::Zero(pred.rows(), pred.cols());
  for (Index r = 0; r < pred.rows(); ++r)
    if (sc.pad.valid(r)) {
      want += (pred.row(r) - pair.target.row(r)).squaredNorm() / count;
      grad.row(r) = 2.0 * (pred.row(r) - pair.target.row(r)) / count;
    }
  CHECK(l.value == Approx(want).epsilon(1e-12));
  CHECK((l.grad - grad).cwiseAbs().maxCoeff() < 1e-15);

  // Dropout rate over many samples; p = 0 and p = 1 are exact.
  const Padding many = Padding::full(4000, 1);
  const Padding many_text = Padding::full(4000, 1);
  const Matrix<double> ones = Matrix<double>::Ones(4000, 2), z = random_normal(4000, 2, 15);
  int dropped = 0;
  fcm::Rng r2(16);
  for (bool d : fm.training_pair(z, many, ones, many_text, r2).dropped) dropped += d;
  CHECK(dropped / 4000.0 == Approx(0.5).margin(0.03));
  for (double p : {0.0, 1.0}) {
    fcm::FlowMatchingConfig c2;
    c2.p_uncond = p;
    fcm::FlowMatching<fcm::Euler<double>> g(c2);
    fcm::Rng r3(17);
    const auto pp = g.training_pair(z, many, ones, many_text, r3);
    int n = 0;
    for (bool d : pp.dropped) n += d;
    CHECK(n == (p == 0.0 ? 0 : 4000));
    CHECK(pp.text.sum() == (p == 0.0 ? 8000.0 : 0.0));
  }
  // Default p_uncond is the paper-adjacent 0.1.
  CHECK(fcm::FlowMatchingConfig{}.p_uncond == 0.1);
}

TEST_CASE("Time-sampling policies have the right ranges and moments", "[flow][training]") {
  const int n = 20000;
  auto draws = [&](const fcm::TimeSampling& p) {
    fcm::Rng rng(99);
    std::vector<double> v(n);
    for (double& x : v) x = fcm::sample_time(p, rng);
    return v;
  };
  auto mean_var = [](const std::vector<double>& v) {
    double m = 0, q = 0;
    for (double x : v) m += x;
    m /= double(v.size());
    for (double x : v) q += (x - m) * (x - m);
    return std::pair<double, double>(m, q / double(v.size()));
  };
  {
    const auto v = draws(fcm::UniformTime{});
    for (double x : v) REQUIRE((x >= 0.0 && x < 1.0));
    const auto [m, var] = mean_var(v);
    CHECK(m == Approx(0.5).margin(0.01));
    CHECK(var == Approx(1.0 / 12).margin(0.003));
  }
  {
    const auto v = draws(fcm::UniformTime{0.2, 0.6});
    for (double x : v) REQUIRE((x >= 0.2 && x < 0.6));
    const auto [m, var] = mean_var(v);
    CHECK(m == Approx(0.4).margin(0.005));
    CHECK(var == Approx(0.16 / 12).margin(0.001));
  }
  {
    const auto v = draws(fcm::LogitNormalTime{0.5, 0.8});
    std::vector<double> logits;
    for (double x : v) {
      REQUIRE((x > 0.0 && x < 1.0));
      logits.push_back(std::log(x / (1 - x)));
    }
    const auto [m, var] = mean_var(logits);
    CHECK(m == Approx(0.5).margin(0.03));
    CHECK(std::sqrt(var) == Approx(0.8).margin(0.02));
  }
  CHECK_THROWS_WITH(fcm::validate_time_sampling(fcm::UniformTime{0.5, 0.5}, "X"), Contains("0 <= lo < hi <= 1"));
  CHECK_THROWS_WITH(fcm::validate_time_sampling(fcm::LogitNormalTime{0.0, 0.0}, "X"), Contains("s > 0"));
}

TEST_CASE("DDIM with the exact epsilon or v predictor of Gaussian data lands on that Gaussian", "[flow][diffusion]") {
  Scene sc;
  const Matrix<double> mu = sc.mu();
  const double sigma = 0.5;
  for (auto schedule : {fcm::BetaSchedule::Linear, fcm::BetaSchedule::Cosine})
    for (auto prediction : {fcm::Prediction::Epsilon, fcm::Prediction::Velocity}) {
      INFO("schedule " << int(schedule) << ", prediction " << int(prediction));
      // The deterministic DDIM map of Gaussian data is affine, x0 = m + c x_T, with c -> sigma as the step
      // count grows (first order). Measure c and m per sample from the run itself.
      auto run = [&](int steps, const Matrix<double>& xT) {
        fcm::DiffusionConfig dc;
        dc.schedule = schedule;
        dc.prediction = prediction;
        dc.sampler = fcm::DiffusionSampler::Ddim;
        dc.steps = steps;
        dc.cfg = false;
        fcm::Diffusion<double> diff(dc);
        GaussianDenoiser<double> den{&diff, sigma};
        return diff.sample_from(den, sc.text, sc.text_pad, sc.pad, xT);  // eta = 0: no Rng needed
      };
      const Matrix<double> xT = noise_of(sc.pad, sc.dim, 31);
      const Matrix<double> zero = Matrix<double>::Zero(xT.rows(), xT.cols());
      double c_err[2];
      for (int j = 0; j < 2; ++j) {
        const int steps = j == 0 ? 100 : 200;
        const Matrix<double> m = run(steps, zero), x0 = run(steps, xT);
        // slope per element where x_T is not tiny
        double c_sum = 0;
        int c_n = 0;
        for (Index r = 0; r < xT.rows(); ++r)
          for (Index d = 0; d < sc.dim; ++d)
            if (sc.pad.valid(r) && std::abs(xT(r, d)) > 0.5) {
              c_sum += (x0(r, d) - m(r, d)) / xT(r, d);
              ++c_n;
            }
        const double c = c_sum / c_n;
        c_err[j] = std::abs(c / sigma - 1.0);
        INFO(steps << " steps: slope " << c << " vs sigma " << sigma);
        CHECK(c_err[j] < 0.03);
        for (Index r = 0; r < m.rows(); ++r)
          if (sc.pad.valid(r)) {
            const auto want = mu.row(r / sc.pad.time);
            CHECK((m.row(r) - want).cwiseAbs().maxCoeff() < 0.01 * want.cwiseAbs().maxCoeff() + 1e-3);
          }
        CHECK(padded_rows_zero(x0, sc.pad));
      }
      CHECK(c_err[1] < 0.6 * c_err[0]);  // the error halves with twice the steps
    }

  // From random x_T drawn by sample(): per-sample mean and std of the outputs.
  fcm::DiffusionConfig dc;
  dc.sampler = fcm::DiffusionSampler::Ddim;
  dc.steps = 200;
  dc.cfg = false;
  fcm::Diffusion<double> diff(dc);
  GaussianDenoiser<double> den{&diff, sigma};
  const Padding big(2000, {2000, 1500});
  const Padding tpad(5, {5, 3});
  const Matrix<double> text = sc.text.topLeftCorner(10, 2);  // E = D = 2
  fcm::Rng rng(32);
  const Matrix<double> x0 = diff.sample(den, text, tpad, big, 2 /*dim*/, rng);
  const Matrix<double> mu2 = text_means(text, tpad);
  const auto [mean, sd] = sample_moments(x0, big);
  for (Index b = 0; b < 2; ++b)
    for (Index d = 0; d < 2; ++d) {
      CHECK(mean(b, d) == Approx(mu2(b, d)).margin(0.05));
      CHECK(sd(b, d) == Approx(sigma).epsilon(0.05));
    }
}

TEST_CASE("DDPM ancestral sampling with the exact predictor lands on the Gaussian", "[flow][diffusion]") {
  const double sigma = 0.7;
  const Padding big(3000, {3000, 2500});
  const Padding tpad(2, {2, 1});
  const Matrix<double> text = random_normal(4, 2, 41, 1.5);
  const Matrix<double> mu = text_means(text, tpad);
  for (auto prediction : {fcm::Prediction::Epsilon, fcm::Prediction::Velocity}) {
    fcm::DiffusionConfig dc;  // DDPM over all 1000 steps, linear betas: the defaults
    dc.prediction = prediction;
    dc.cfg = false;
    fcm::Diffusion<double> diff(dc);
    REQUIRE(diff.timesteps().size() == 1000);
    GaussianDenoiser<double> den{&diff, sigma};
    fcm::Rng rng(43);
    const Matrix<double> x0 = diff.sample(den, text, tpad, big, 2, rng);
    const auto [mean, sd] = sample_moments(x0, big);
    for (Index b = 0; b < 2; ++b)
      for (Index d = 0; d < 2; ++d) {
        INFO("prediction " << int(prediction) << " sample " << b << " dim " << d);
        CHECK(mean(b, d) == Approx(mu(b, d)).margin(0.05));
        CHECK(sd(b, d) == Approx(sigma).epsilon(0.05));
      }
    CHECK(padded_rows_zero(x0, big));
  }
}

TEST_CASE("DDIM with eta 1 takes the DDPM step", "[flow][diffusion]") {
  Scene sc;
  const Matrix<double> xT = noise_of(sc.pad, sc.dim, 51);
  Matrix<double> out[2];
  for (int j = 0; j < 2; ++j) {
    fcm::DiffusionConfig dc;
    dc.schedule = fcm::BetaSchedule::Cosine;
    dc.steps = 60;
    dc.sampler = j == 0 ? fcm::DiffusionSampler::Ddpm : fcm::DiffusionSampler::Ddim;
    dc.eta = 1.0;
    fcm::Diffusion<double> diff(dc);
    GaussianDenoiser<double> den{&diff, 0.4};
    fcm::Rng rng(52);
    out[j] = diff.sample_from(den, sc.text, sc.text_pad, sc.pad, xT, &rng);
  }
  CHECK((out[0] - out[1]).cwiseAbs().maxCoeff() < 1e-9);
  CHECK((out[0] - xT).cwiseAbs().maxCoeff() > 0.1);
}

TEST_CASE("Diffusion schedules and training pairs", "[flow][diffusion]") {
  fcm::Diffusion<double> lin;
  REQUIRE(lin.betas().size() == 1000);
  CHECK(lin.betas().front() == Approx(1e-4));
  CHECK(lin.betas().back() == Approx(0.02));
  fcm::DiffusionConfig cc;
  cc.schedule = fcm::BetaSchedule::Cosine;
  fcm::Diffusion<double> cos(cc);
  for (const auto* d : {&lin, &cos}) {
    const auto& ab = d->alpha_bar();
    for (size_t k = 1; k < ab.size(); ++k) REQUIRE(ab[k] < ab[k - 1]);
    CHECK(ab.front() < 1.0);
    CHECK(ab.back() < 1e-3);  // x_{K-1} is (almost) pure noise
    CHECK(d->timesteps().front() == 999);
    CHECK(d->timesteps().back() == 0);
  }
  // Cosine: abar_k = f(k + 1) / f(0) with f(u) = cos^2((u / K + s) / (1 + s) pi / 2), away from the clip.
  auto f = [](double u) { return std::pow(std::cos((u / 1000 + 0.008) / 1.008 * 1.5707963267948966), 2); };
  for (int k : {0, 100, 500, 900}) CHECK(cos.alpha_bar()[size_t(k)] == Approx(f(k + 1) / f(0)).epsilon(1e-9));
  // Trailing spacing of 50 steps: 999, 979, ..., 19.
  fcm::DiffusionConfig c50;
  c50.steps = 50;
  fcm::Diffusion<double> d50(c50);
  CHECK(d50.timesteps().front() == 999);
  CHECK(d50.timesteps()[1] == 979);
  CHECK(d50.timesteps().back() == 19);
  CHECK(d50.network_time(500) == 0.5);
  CHECK(d50.step_of(0.5) == 500);

  Scene sc;
  const Matrix<double> x0 = random_normal(sc.pad.rows(), sc.dim, 61);
  for (auto prediction : {fcm::Prediction::Epsilon, fcm::Prediction::Velocity}) {
    fcm::DiffusionConfig dc;
    dc.prediction = prediction;
    fcm::Diffusion<double> diff(dc);
    fcm::Rng rng(62);
    const auto pair = diff.training_pair(x0, sc.pad, sc.text, sc.text_pad, rng);
    for (const auto* m : {&pair.input, &pair.target, &pair.noise}) CHECK(padded_rows_zero(*m, sc.pad));
    for (Index b = 0; b < sc.pad.batch; ++b) {
      const int k = diff.step_of(pair.t(b, 0));
      REQUIRE(k >= 0);
      REQUIRE(k < 1000);
      CHECK(pair.t(b, 0) == k / 1000.0);
      const double a = std::sqrt(diff.alpha_bar()[size_t(k)]), s = std::sqrt(1 - diff.alpha_bar()[size_t(k)]);
      for (Index r = b * sc.pad.time; r < b * sc.pad.time + sc.pad.length(b); ++r) {
        const auto eps = pair.noise.row(r);
        CHECK((pair.input.row(r) - (a * x0.row(r) + s * eps)).cwiseAbs().maxCoeff() < 1e-14);
        const Matrix<double> want = prediction == fcm::Prediction::Epsilon ? Matrix<double>(eps)
                                                                          : Matrix<double>(a * eps - s * x0.row(r));
        CHECK((pair.target.row(r) - want).cwiseAbs().maxCoeff() < 1e-14);
      }
    }
  }
}

TEST_CASE("Flow matching and diffusion are interchangeable generator types", "[flow][diffusion]") {
  Scene sc;
  const Matrix<double> z1 = random_normal(sc.pad.rows(), sc.dim, 71);
  fcm::FlowMatching<fcm::Euler<double>> flow;
  GaussianFlowField<double> field;
  fcm::DiffusionConfig dc;
  dc.sampler = fcm::DiffusionSampler::Ddim;
  dc.steps = 20;
  fcm::Diffusion<double> diff(dc);
  GaussianDenoiser<double> den{&diff};
  const auto [fp, fs] = train_pair_and_sample(flow, field, sc, z1);
  const auto [dp, ds] = train_pair_and_sample(diff, den, sc, z1);
  CHECK(fs.rows() == ds.rows());
  CHECK(fs.cols() == ds.cols());
  CHECK(fp.input.rows() == dp.input.rows());
  // The same Rng stream gives both the same per-sample dropout decisions.
  CHECK(fp.dropped == dp.dropped);
}

TEST_CASE("Bad configurations and inputs throw clear errors", "[flow][errors]") {
  using FM = fcm::FlowMatching<fcm::Euler<double>>;
  auto fm_with = [](auto edit) {
    fcm::FlowMatchingConfig c;
    edit(c);
    return FM(c);
  };
  CHECK_THROWS_WITH(fm_with([](auto& c) { c.steps = 0; }), Contains("steps must be >= 1"));
  CHECK_THROWS_WITH(fm_with([](auto& c) { c.p_uncond = 1.5; }), Contains("p_uncond must be in [0, 1]"));
  CHECK_THROWS_WITH(fm_with([](auto& c) { c.cfg_scale = std::nan(""); }), Contains("cfg_scale must be finite"));
  CHECK_THROWS_WITH(fm_with([](auto& c) { c.cfg_scale = -1.0; }), Contains("cfg_scale"));
  CHECK_THROWS_WITH(fm_with([](auto& c) { c.time = fcm::LogitNormalTime{0.0, -1.0}; }), Contains("LogitNormalTime"));
  CHECK_THROWS_WITH(fm_with([](auto& c) { c.grid = {0.0, 0.7, 0.6, 1.0}; }), Contains("increase strictly"));
  CHECK(fm_with([](auto& c) { c.grid = {0.0, 0.5, 0.9, 1.0}; }).steps() == 3);

  auto diff_with = [](auto edit) {
    fcm::DiffusionConfig c;
    edit(c);
    return fcm::Diffusion<double>(c);
  };
  CHECK_THROWS_WITH(diff_with([](auto& c) { c.train_steps = 1; }), Contains("train_steps must be >= 2"));
  CHECK_THROWS_WITH(diff_with([](auto& c) { c.steps = 1001; }), Contains("steps must be in [1, train_steps = 1000]"));
  CHECK_THROWS_WITH(diff_with([](auto& c) { c.steps = 0; }), Contains("steps must be in"));
  CHECK_THROWS_WITH(diff_with([](auto& c) { c.beta_end = 1e-5; }), Contains("beta_start <= beta_end"));
  CHECK_THROWS_WITH(diff_with([](auto& c) {
                      c.schedule = fcm::BetaSchedule::Cosine;
                      c.max_beta = 1.0;
                    }),
                    Contains("max_beta"));
  CHECK_THROWS_WITH(diff_with([](auto& c) { c.eta = 2.0; }), Contains("eta must be in [0, 1]"));
  CHECK_THROWS_WITH(diff_with([](auto& c) { c.p_uncond = -0.1; }), Contains("p_uncond"));

  Scene sc;
  GaussianFlowField<double> field;
  FM fm;
  fcm::Rng rng(1);
  // Text of the wrong number of rows, a text batch that does not match the latent batch, a bad z0.
  CHECK_THROWS_AS(fm.sample(field, sc.text.topRows(19), sc.text_pad, sc.pad, sc.dim, rng), fcm::ShapeError);
  CHECK_THROWS_WITH(fm.sample(field, sc.text.topRows(15), Padding(5, {5, 3, 4}), sc.pad, sc.dim, rng),
                    Contains("text has 3 samples, the latent 4"));
  CHECK_THROWS_WITH(fm.sample(field, sc.text, sc.text_pad, sc.pad, 0, rng), Contains("latent dim must be >= 1"));
  CHECK_THROWS_AS(fm.sample_from(field, sc.text, sc.text_pad, sc.pad, Matrix<double>::Zero(10, 3)), fcm::ShapeError);
  CHECK_THROWS_AS(fm.training_pair(Matrix<double>::Zero(10, 3), sc.pad, sc.text, sc.text_pad, rng), fcm::ShapeError);

  fcm::Diffusion<double> ddpm;
  GaussianDenoiser<double> den{&ddpm};
  CHECK_THROWS_WITH(ddpm.sample_from(den, sc.text, sc.text_pad, sc.pad, Matrix<double>::Zero(sc.pad.rows(), 3)),
                    Contains("need an Rng"));
}

TEST_CASE("Float instantiations sample and build training pairs", "[flow][sampling]") {
  const Padding pad(4, {4, 2});
  const Padding tpad(3, {3, 1});
  const Matrix<float> text = random_normal(6, 2, 81).cast<float>();
  GaussianFlowField<float> field{0.5};
  fcm::FlowMatching<fcm::RK4<float>> fm;
  fcm::Rng rng(82);
  const Matrix<float> z = fm.sample(field, text, tpad, pad, 2, rng);
  CHECK(z.allFinite());
  const auto pair = fm.training_pair(z, pad, text, tpad, rng);
  CHECK(pair.input.rows() == 8);
  fcm::Diffusion<float> diff;
  GaussianDenoiser<float> den{&diff};
  CHECK(diff.sample(den, text, tpad, pad, 2, rng).allFinite());
}

#ifdef FCM_FLOW_EIGEN_MALLOC_GUARD
// Only in a build of this file alone (see the top): Eigen itself reports any heap allocation it is asked for
// from step 2 on, which catches temporaries that the storage watch above cannot see.
namespace {
struct AllowMallocOnExit {
  ~AllowMallocOnExit() { Eigen::internal::set_is_malloc_allowed(true); }
};
struct ForbidAfterFirstStep {
  template <class S>
  void operator()(const S& s) const {
    Eigen::internal::set_is_malloc_allowed(s.step == s.steps);  // allowed again for returning the result
  }
};
template <class S>
void guarded_flow(bool cfg) {
  Scene sc;
  GaussianFlowField<double> field;
  fcm::FlowMatchingConfig c;
  c.steps = 6;
  c.cfg = cfg;
  fcm::FlowMatching<S> fm(c);
  fcm::Rng rng(3);
  AllowMallocOnExit restore;
  fm.sample(field, sc.text, sc.text_pad, sc.pad, sc.dim, rng, ForbidAfterFirstStep{});
}
}  // namespace

TEST_CASE("Eigen malloc guard sees no allocation in the sampling loops", "[flow][alloc]") {
  {  // the guard is live in this build
    AllowMallocOnExit restore;
    Eigen::internal::set_is_malloc_allowed(false);
    CHECK_THROWS_WITH(Matrix<double>(100, 100), Contains("heap allocation is forbidden"));
  }
  for (bool cfg : {true, false}) {
    CHECK_NOTHROW(guarded_flow<fcm::Euler<double>>(cfg));
    CHECK_NOTHROW(guarded_flow<fcm::Midpoint<double>>(cfg));
    CHECK_NOTHROW(guarded_flow<fcm::Heun<double>>(cfg));
    CHECK_NOTHROW(guarded_flow<fcm::RK4<double>>(cfg));
  }
  CHECK_THROWS_WITH(guarded_flow<ReallocatingEuler<double>>(true), Contains("heap allocation is forbidden"));
  Scene sc;
  for (auto sampler : {fcm::DiffusionSampler::Ddpm, fcm::DiffusionSampler::Ddim}) {
    fcm::DiffusionConfig dc;
    dc.steps = 8;
    dc.sampler = sampler;
    fcm::Diffusion<double> diff(dc);
    GaussianDenoiser<double> den{&diff};
    fcm::Rng rng(4);
    AllowMallocOnExit restore;
    CHECK_NOTHROW(diff.sample(den, sc.text, sc.text_pad, sc.pad, sc.dim, rng, ForbidAfterFirstStep{}));
  }
}
#endif
