// Fixed-step ODE solvers for dz/dt = f(z, t) on a [B*n, D] state, and the time grid they step over.
//
// A solver advances z from t to t + h in place, calling the velocity callable
//     f(const Matrix<T>& z, T t, Matrix<T>& v)      // writes v = dz/dt at (z, t), v shaped like z
// `evaluations` times. Its stage buffers are members sized by reserve() (or by the first step), so a run of
// many steps on one shape allocates nothing after the first step: every update below is coefficient-wise
// and evaluates straight into a buffer of the right size.
//
//   Euler     order 1, 1 evaluation:  z += h k1
//   Midpoint  order 2, 2 evaluations: z += h f(z + h/2 k1, t + h/2)
//   Heun      order 2, 2 evaluations: z += h/2 (k1 + f(z + h k1, t + h))     (explicit trapezoid)
//   RK4       order 4, 4 evaluations: z += h/6 (k1 + 2 k2 + 2 k3 + k4)       (classical Runge-Kutta)
// with k1 = f(z, t). The flow head integrates t = 0 (noise) -> 1 (data); the paper uses 40 Euler steps.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"

#include <array>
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

template <class T>
class Euler {
 public:
  using Scalar = T;
  static constexpr int order = 1;
  static constexpr int evaluations = 1;
  static constexpr const char* name = "euler";

  void reserve(Index rows, Index cols) { k1_.resize(rows, cols); }

  template <class F>
  void step(F&& f, Matrix<T>& z, T t, T h) {
    f(static_cast<const Matrix<T>&>(z), t, k1_);
    z += h * k1_;
  }

  std::array<const Matrix<T>*, 1> buffers() const { return {&k1_}; }

 private:
  Matrix<T> k1_;
};

template <class T>
class Midpoint {
 public:
  using Scalar = T;
  static constexpr int order = 2;
  static constexpr int evaluations = 2;
  static constexpr const char* name = "midpoint";

  void reserve(Index rows, Index cols) {
    k1_.resize(rows, cols);
    k2_.resize(rows, cols);
    stage_.resize(rows, cols);
  }

  template <class F>
  void step(F&& f, Matrix<T>& z, T t, T h) {
    const T half = h / T(2);
    f(static_cast<const Matrix<T>&>(z), t, k1_);
    stage_ = z + half * k1_;
    f(static_cast<const Matrix<T>&>(stage_), t + half, k2_);
    z += h * k2_;
  }

  std::array<const Matrix<T>*, 3> buffers() const { return {&k1_, &k2_, &stage_}; }

 private:
  Matrix<T> k1_, k2_, stage_;
};

template <class T>
class Heun {
 public:
  using Scalar = T;
  static constexpr int order = 2;
  static constexpr int evaluations = 2;
  static constexpr const char* name = "heun";

  void reserve(Index rows, Index cols) {
    k1_.resize(rows, cols);
    k2_.resize(rows, cols);
    stage_.resize(rows, cols);
  }

  // No EDM-style shortcut on the last step: that one exists because sigma_next = 0 is singular in EDM's
  // parameterisation; at t = 1 the flow velocity is regular.
  template <class F>
  void step(F&& f, Matrix<T>& z, T t, T h) {
    f(static_cast<const Matrix<T>&>(z), t, k1_);
    stage_ = z + h * k1_;
    f(static_cast<const Matrix<T>&>(stage_), t + h, k2_);
    z += (h / T(2)) * (k1_ + k2_);
  }

  std::array<const Matrix<T>*, 3> buffers() const { return {&k1_, &k2_, &stage_}; }

 private:
  Matrix<T> k1_, k2_, stage_;
};

template <class T>
class RK4 {
 public:
  using Scalar = T;
  static constexpr int order = 4;
  static constexpr int evaluations = 4;
  static constexpr const char* name = "rk4";

  void reserve(Index rows, Index cols) {
    for (Matrix<T>* m : {&k1_, &k2_, &k3_, &k4_, &stage_}) m->resize(rows, cols);
  }

  template <class F>
  void step(F&& f, Matrix<T>& z, T t, T h) {
    const T half = h / T(2);
    f(static_cast<const Matrix<T>&>(z), t, k1_);
    stage_ = z + half * k1_;
    f(static_cast<const Matrix<T>&>(stage_), t + half, k2_);
    stage_ = z + half * k2_;
    f(static_cast<const Matrix<T>&>(stage_), t + half, k3_);
    stage_ = z + h * k3_;
    f(static_cast<const Matrix<T>&>(stage_), t + h, k4_);
    z += (h / T(6)) * (k1_ + T(2) * k2_ + T(2) * k3_ + k4_);
  }

  std::array<const Matrix<T>*, 5> buffers() const { return {&k1_, &k2_, &k3_, &k4_, &stage_}; }

 private:
  Matrix<T> k1_, k2_, k3_, k4_, stage_;
};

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
concept Solver = detail::SolverScalar<S> && detail::SolverTraits<S> && detail::SolverStep<S>;

// One sentence per broken clause of the Solver contract.
#define FCM_FLOW_CHECK_SOLVER(WHO, S)                                                                            \
  static_assert(::fcm::detail::SolverScalar<S>,                                                                  \
                WHO ": the Solver must name its scalar as a nested `using Scalar = float;` (or double), e.g. "   \
                    "fcm::Euler<float>, not fcm::Euler; see docs/flow-sampling.md");                             \
  static_assert(::fcm::detail::SolverTraits<S>,                                                                  \
                WHO ": the Solver needs `static constexpr int order` and `static constexpr int evaluations` "   \
                    "(velocity calls per step); see docs/flow-sampling.md");                                     \
  static_assert(::fcm::detail::SolverStep<S>,                                                                    \
                WHO ": the Solver needs reserve(rows, cols) and step(f, z, t, h) that advances z (Matrix<Scalar>&) " \
                    "from t to t + h in place, calling f(const Matrix<Scalar>& z, Scalar t, Matrix<Scalar>& v); " \
                    "see docs/flow-sampling.md")

// The library's solvers by name, the one list that configs, Model and the command line accept.
inline constexpr std::array<std::string_view, 4> kSolverNames = {"euler", "heun", "midpoint", "rk4"};

// "euler, heun, midpoint or rk4", for messages.
inline std::string solver_names_text() {
  std::string s;
  for (size_t i = 0; i < kSolverNames.size(); ++i) {
    if (i) s += i + 1 == kSolverNames.size() ? " or " : ", ";
    s += kSolverNames[i];
  }
  return s;
}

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

// Integrates z from grid[0] to grid[N] with `solver`; after each step calls after_step(i, t_{i+1}, z), i
// 1-based, where the caller re-applies masks or reports progress.
template <class S, class F, class After>
void integrate(S& solver, F&& f, Matrix<typename S::Scalar>& z, const TimeGrid& grid, After&& after_step) {
  FCM_FLOW_CHECK_SOLVER("fcm::integrate", S);
  using T = typename S::Scalar;
  solver.reserve(z.rows(), z.cols());
  for (int i = 0; i < grid.steps(); ++i) {
    const double t0 = grid[i], t1 = grid[i + 1];
    solver.step(f, z, static_cast<T>(t0), static_cast<T>(t1 - t0));
    after_step(i + 1, t1, z);
  }
}

template <class S, class F>
void integrate(S& solver, F&& f, Matrix<typename S::Scalar>& z, const TimeGrid& grid) {
  integrate(solver, std::forward<F>(f), z, grid, [](int, double, Matrix<typename S::Scalar>&) {});
}

}  // namespace fcm
