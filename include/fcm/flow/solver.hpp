// Fixed-step ODE solvers for dz/dt = f(z, t) on a [B*n, D] state, and the time grid they step over.
//
// A solver advances z from t to t + h in place, calling the velocity callable
//     f(const Matrix<T>& z, T t, Matrix<T>& v)      // writes v = dz/dt at (z, t), v shaped like z
// `evaluations` times. Its stage buffers are members sized by reserve() (or by the first step), so a run of
// many steps on one shape allocates nothing after the first step: every update below is coefficient-wise
// and evaluates straight into a buffer of the right size. All four are ExplicitRungeKutta with their tableau:
//
//   Euler     order 1, 1 evaluation:  z += h k1
//   Midpoint  order 2, 2 evaluations: z += h f(z + h/2 k1, t + h/2)
//   Heun      order 2, 2 evaluations: z += h/2 (k1 + f(z + h k1, t + h))     (explicit trapezoid)
//   RK4       order 4, 4 evaluations: z += h/6 (k1 + 2 k2 + 2 k3 + k4)       (classical Runge-Kutta)
// with k1 = f(z, t). The flow head integrates t = 0 (noise) -> 1 (data); the paper uses 40 Euler steps.
//
// The Solver contract (the concept below; a solver of one's own, e.g. examples/custom_component.cpp's
// Ralston, needs only this): `using Scalar`, `static constexpr int order, evaluations`, `static constexpr
// const char* name`, reserve(rows, cols), step(f, z, t, h). Optional: buffers(), its stage matrices, which
// FlowMatching then reports to a progress callback with the others (the allocation tests use it).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"

#include <array>
#include <cstddef>
#include <cmath>
#include <concepts>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

// The step points t_0 = 0 < t_1 < ... < t_N = 1 (uniform by default).
class TimeGrid {
 public:
  static TimeGrid uniform(int steps) {
    if (steps < 1) throw ConfigError("TimeGrid::uniform: steps must be >= 1, got " + std::to_string(steps));
    std::vector<double> p(static_cast<size_t>(steps) + 1);
    // i / N rather than an accumulated sum, so the last point is exactly 1.
    for (int i = 0; i <= steps; ++i) p[static_cast<size_t>(i)] = static_cast<double>(i) / steps;
    return TimeGrid(std::move(p));
  }

  // Any grid: at least two points, strictly increasing, from exactly 0 to exactly 1.
  explicit TimeGrid(std::vector<double> points) : points_(std::move(points)) {
    if (points_.size() < 2)
      throw ConfigError("TimeGrid: needs at least 2 points (0 and 1), got " + std::to_string(points_.size()));
    if (points_.front() != 0.0 || points_.back() != 1.0)
      throw ConfigError("TimeGrid: must start at exactly 0 and end at exactly 1, got " +
                                  std::to_string(points_.front()) + " .. " + std::to_string(points_.back()));
    for (size_t i = 1; i < points_.size(); ++i)
      if (!(points_[i] > points_[i - 1]))
        throw ConfigError("TimeGrid: points must increase strictly; point " + std::to_string(i) + " = " +
                                    std::to_string(points_[i]) + " follows " + std::to_string(points_[i - 1]));
  }

  int steps() const { return static_cast<int>(points_.size()) - 1; }
  double operator[](int i) const { return points_[static_cast<size_t>(i)]; }
  const std::vector<double>& points() const { return points_; }

 private:
  std::vector<double> points_;
};

// The Butcher tableau of an explicit Runge-Kutta method with S stages:
//   k_i = f(z + h sum_{j<i} a[i][j] k_j, t + c[i] h),   then   z += (h / b_den) sum_i b[i] k_i.
// The weights are integers over one denominator so that the update rounds as the textbook formula does:
// h/6 (k1 + 2 k2 + 2 k3 + k4), not h/6 k1 + h/3 k2 + ... (h/6 is not h times the double nearest 1/6).
template <size_t S>
struct ButcherTableau {
  const char* name;
  int order;
  double a[S][S], c[S];  // the stages' weights and times
  int b[S], b_den;       // the update's weights, over their common denominator
};

inline constexpr ButcherTableau<1> kEulerTableau{"euler", 1, {{0}}, {0}, {1}, 1};
inline constexpr ButcherTableau<2> kMidpointTableau{"midpoint", 2, {{0}, {0.5}}, {0, 0.5}, {0, 1}, 1};
inline constexpr ButcherTableau<2> kHeunTableau{"heun", 2, {{0}, {1}}, {0, 1}, {1, 1}, 2};  // explicit trapezoid
inline constexpr ButcherTableau<4> kRk4Tableau{"rk4", 4, {{0}, {0.5}, {0, 0.5}, {0, 0, 1}}, {0, 0.5, 0.5, 1},
                                               {1, 2, 2, 1}, 6};

namespace detail {

// The j < n with w[j] != 0, in order: the terms of a tableau sum that are not multiplied by zero (skipped, not
// added as 0 * k, so that an inf in k or the sign of a zero does not leak into the sum).
template <size_t S>
struct TableauTerms {
  size_t index[S]{}, count = 0;
};
template <class W, size_t S>
constexpr TableauTerms<S> nonzero_terms(const W (&w)[S], size_t n) {
  TableauTerms<S> r;
  for (size_t j = 0; j < n; ++j)
    if (w[j] != 0) r.index[r.count++] = j;
  return r;
}

}  // namespace detail

// The explicit Runge-Kutta step of `Tableau`. Each stage and the update is one coefficient-wise Eigen
// expression, unrolled at compile time with the zero coefficients left out, so a step evaluates straight into
// its buffers (k_1..k_S and one stage state) and does exactly the arithmetic of the hand-written formulas above.
template <class T, const auto& Tableau>
class ExplicitRungeKutta {
  static constexpr size_t S = std::size(Tableau.c);
  static constexpr size_t kBuffers = S > 1 ? S + 1 : 1;  // k_1 .. k_S, then the stage state when there are stages

 public:
  using Scalar = T;
  static constexpr int order = Tableau.order;
  static constexpr int evaluations = static_cast<int>(S);
  static constexpr const char* name = Tableau.name;

  void reserve(Index rows, Index cols) { for (Matrix<T>& m : buffers_) m.resize(rows, cols); }

  template <class F>
  void step(F&& f, Matrix<T>& z, T t, T h) {
    f(std::as_const(z), t, buffers_[0]);
    [&]<size_t... I>(std::index_sequence<I...>) { (stage<I + 1>(f, z, t, h), ...); }(std::make_index_sequence<S - 1>{});
    static constexpr auto terms = detail::nonzero_terms(Tableau.b, S);
    [&]<size_t... J>(std::index_sequence<J...>) {
      z += (h / T(Tableau.b_den)) * (... + weighted<Tableau.b[terms.index[J]], terms.index[J]>());
    }(std::make_index_sequence<terms.count>{});
  }

  std::array<const Matrix<T>*, kBuffers> buffers() const {
    std::array<const Matrix<T>*, kBuffers> r;
    for (size_t i = 0; i < r.size(); ++i) r[i] = &buffers_[i];
    return r;
  }

 private:
  // k_I = f(z + h sum_j a[I][j] k_j, t + c[I] h)
  template <size_t I, class F>
  void stage(F& f, const Matrix<T>& z, T t, T h) {
    static constexpr auto terms = detail::nonzero_terms(Tableau.a[I], I);
    Matrix<T>& state = buffers_[S];
    [&]<size_t... J>(std::index_sequence<J...>) {
      state = (z + ... + ((h * T(Tableau.a[I][terms.index[J]])) * buffers_[terms.index[J]]));
    }(std::make_index_sequence<terms.count>{});
    constexpr double c = Tableau.c[I];
    f(std::as_const(state), c == 0 ? t : t + h * T(c), buffers_[I]);
  }

  // w k_j as an expression; k_j itself when w = 1, so that e.g. Euler's update is z += h k1 as written.
  template <int W, size_t J>
  decltype(auto) weighted() const {
    if constexpr (W == 1) return static_cast<const Matrix<T>&>(buffers_[J]);
    else return T(W) * buffers_[J];
  }

  std::array<Matrix<T>, kBuffers> buffers_;
};

// No EDM-style shortcut on Heun's last step: that one exists because sigma_next = 0 is singular in EDM's
// parameterisation; at t = 1 the flow velocity is regular.
template <class T> using Euler = ExplicitRungeKutta<T, kEulerTableau>;
template <class T> using Midpoint = ExplicitRungeKutta<T, kMidpointTableau>;
template <class T> using Heun = ExplicitRungeKutta<T, kHeunTableau>;
template <class T> using RK4 = ExplicitRungeKutta<T, kRk4Tableau>;

namespace detail {

// Stands for any velocity callable when a solver's step() is checked; declared only, never called.
template <class T>
struct VelocityArchetype {
  void operator()(const Matrix<T>& z, T t, Matrix<T>& v) const;
};

template <class S>
concept SolverScalar = requires { typename S::Scalar; } &&
                       (std::same_as<typename S::Scalar, float> || std::same_as<typename S::Scalar, double>);

template <class S>
concept SolverTraits = requires {
  { S::order } -> std::convertible_to<int>;
  { S::evaluations } -> std::convertible_to<int>;
};

template <class S>
concept SolverName = requires {
  { S::name } -> std::convertible_to<std::string_view>;
};

template <class S>
concept SolverStep = requires(S& s, VelocityArchetype<typename S::Scalar>& f, Matrix<typename S::Scalar>& z,
                              typename S::Scalar t, Index n) {
  s.reserve(n, n);
  s.step(f, z, t, t);
};

// S::Scalar when S names one, else Fallback: lets a class template name its T before it has checked its
// Solver argument, so the checks print their sentences instead of a substitution error.
template <class S, class Fallback>
struct solver_scalar_or {
  using type = Fallback;
};
template <class S, class Fallback>
  requires requires { typename S::Scalar; }
struct solver_scalar_or<S, Fallback> {
  using type = typename S::Scalar;
};

}  // namespace detail

template <class S>
concept Solver = detail::SolverScalar<S> && detail::SolverTraits<S> && detail::SolverName<S> && detail::SolverStep<S>;

namespace detail {

// The Solver contract's first broken clause as one sentence (the later clauses usually fail only because of
// it). Always true, so that the caller's static_assert(detail::check_solver<S>()) adds no message of its own.
template <class S>
constexpr bool check_solver() {
  if constexpr (!SolverScalar<S>)
    static_assert(SolverScalar<S>,
                  "the Solver must name its scalar as a nested `using Scalar = float;` (or double), e.g. "
                  "fcm::Euler<float>, not fcm::Euler; see docs/flow-sampling.md");
  else if constexpr (!SolverTraits<S>)
    static_assert(SolverTraits<S>,
                  "the Solver needs `static constexpr int order` and `static constexpr int evaluations` "
                  "(velocity calls per step); see docs/flow-sampling.md");
  else if constexpr (!SolverName<S>)
    static_assert(SolverName<S>,
                  "the Solver needs `static constexpr const char* name` (what a run's flow.solver and the "
                  "command line call it, e.g. \"euler\"); see docs/flow-sampling.md");
  else
    static_assert(SolverStep<S>,
                  "the Solver needs reserve(rows, cols) and step(f, z, t, h) that advances z (Matrix<Scalar>&) "
                  "from t to t + h in place, calling f(const Matrix<Scalar>& z, Scalar t, Matrix<Scalar>& v); "
                  "see docs/flow-sampling.md");
  return true;
}

}  // namespace detail

// The library's solvers by name, the one list that configs, Model and the command line accept.
inline constexpr std::array<std::string_view, 4> kSolverNames = {"euler", "heun", "midpoint", "rk4"};

// "euler, heun, midpoint or rk4", for messages.
inline std::string solver_names_text() { return choices_text(kSolverNames); }

// Calls f(std::type_identity<S>{}) with S the solver named `name` over scalar T, and returns its result;
// ConfigError naming the value and the choices otherwise.
template <class T, class F>
decltype(auto) visit_solver(std::string_view name, F&& f) {
  if (name == Euler<T>::name) return f(std::type_identity<Euler<T>>{});
  if (name == Heun<T>::name) return f(std::type_identity<Heun<T>>{});
  if (name == Midpoint<T>::name) return f(std::type_identity<Midpoint<T>>{});
  if (name == RK4<T>::name) return f(std::type_identity<RK4<T>>{});
  throw ConfigError("solver '" + std::string(name) + "' (expected " + solver_names_text() + ")");
}

// Step i of `grid`: z from t_i to t_{i+1}, with the times in S::Scalar as every sampler passes them.
template <class S, class F>
void grid_step(S& solver, F&& f, Matrix<typename S::Scalar>& z, const TimeGrid& grid, int i) {
  using T = typename S::Scalar;
  const double t0 = grid[i], t1 = grid[i + 1];
  solver.step(f, z, static_cast<T>(t0), static_cast<T>(t1 - t0));
}

// Integrates z from grid[0] to grid[N] with `solver`; after each step calls after_step(i, t_{i+1}, z), i
// 1-based, where the caller re-applies masks or reports progress.
template <class S, class F, class After>
void integrate(S& solver, F&& f, Matrix<typename S::Scalar>& z, const TimeGrid& grid, After&& after_step) {
  static_assert(detail::check_solver<S>());
  solver.reserve(z.rows(), z.cols());
  for (int i = 0; i < grid.steps(); ++i) {
    grid_step(solver, f, z, grid, i);
    after_step(i + 1, grid[i + 1], z);
  }
}

template <class S, class F>
void integrate(S& solver, F&& f, Matrix<typename S::Scalar>& z, const TimeGrid& grid) {
  integrate(solver, std::forward<F>(f), z, grid, [](int, double, Matrix<typename S::Scalar>&) {});
}

}  // namespace fcm
