// Parameters and the one visitor through which every module exposes them.
//
// A module owns its Parameters as members and provides
//     template <class F> void visit_parameters(F&& f, const std::string& prefix);
// which calls f(prefix + local_name, parameter) for each parameter it owns and forwards
// prefix + "child." to each child module. Optimisers, zeroing, counting, initialisation and
// serialisation are all written once, on top of that visitor (docs/conventions.md).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <concepts>
#include <functional>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

// How a parameter is initialised; held by the parameter so that one `initialize(module, rng)` serves all.
struct Init {
  enum class Kind { Zeros, Ones, Constant, Normal, Uniform, XavierUniform, XavierNormal };
  Kind kind = Kind::Zeros;
  double a = 0.0;  // Constant: value; Normal: stddev; Uniform: lower bound; Xavier: gain
  double b = 0.0;  // Uniform: upper bound
  Index fan_in = 0, fan_out = 0;  // Xavier

  static Init zeros() { return {Kind::Zeros}; }
  static Init ones() { return {Kind::Ones}; }
  static Init constant(double v) { return {Kind::Constant, v}; }
  static Init normal(double stddev) { return {Kind::Normal, stddev}; }
  static Init uniform(double lo, double hi) { return {Kind::Uniform, lo, hi}; }
  static Init xavier_uniform(Index fan_in, Index fan_out, double gain = 1.0) {
    return {Kind::XavierUniform, gain, 0.0, fan_in, fan_out};
  }
  static Init xavier_normal(Index fan_in, Index fan_out, double gain = 1.0) {
    return {Kind::XavierNormal, gain, 0.0, fan_in, fan_out};
  }
};

// A learnable tensor: value, gradient of the same shape, its logical shape (for serialisation: a bias is
// [N], a Conv1d weight [out, in, k], stored as a rows x cols matrix with rows = shape[0]) and its init.
template <class T>
struct Parameter {
  std::string name;             // local name inside its module: "weight", "bias", ...
  std::vector<Index> shape;     // logical shape, row-major
  Matrix<T> value;
  Matrix<T> grad;
  Init init;
  bool trainable = true;        // frozen parameters keep their gradient but the optimiser skips them

  Parameter() = default;
  Parameter(std::string name_, std::vector<Index> shape_, Init init_)
      : name(std::move(name_)), shape(std::move(shape_)), init(init_) {
    Index rows = shape.empty() ? 1 : (shape.size() == 1 ? 1 : shape[0]);
    Index cols = 1;
    for (size_t i = (shape.size() == 1 ? 0 : 1); i < shape.size(); ++i) cols *= shape[i];
    value = Matrix<T>::Zero(rows, cols);
    grad = Matrix<T>::Zero(rows, cols);
  }

  Index size() const { return value.size(); }
  void zero_grad() { grad.setZero(); }
};

// The contract of a module, checked where a generic algorithm takes one.
template <class M, class T>
concept HasParameters = requires(M& m) {
  m.visit_parameters([](const std::string&, Parameter<T>&) {}, std::string{});
};

namespace detail {
template <class T>
using ParamCallback = std::function<void(const std::string&, Parameter<T>&)>;
}

// Calls f(full_name, parameter) for every parameter of the module tree.
template <class T, class M, class F>
void for_each_parameter(M& module, F&& f, const std::string& prefix = "") {
  static_assert(HasParameters<M, T>,
                "fcm: this type is not a module: it must provide "
                "`template <class F> void visit_parameters(F&& f, const std::string& prefix)` "
                "calling f(name, Parameter<T>&) for each parameter (see docs/conventions.md)");
  if constexpr (HasParameters<M, T>) module.visit_parameters(f, prefix);  // else only the sentence above
}

template <class T, class M>
std::vector<std::pair<std::string, Parameter<T>*>> named_parameters(M& module, const std::string& prefix = "") {
  std::vector<std::pair<std::string, Parameter<T>*>> out;
  for_each_parameter<T>(module, [&](const std::string& n, Parameter<T>& p) { out.emplace_back(n, &p); }, prefix);
  return out;
}

template <class T, class M>
Index parameter_count(M& module) {
  Index n = 0;
  for_each_parameter<T>(module, [&](const std::string&, Parameter<T>& p) { n += p.size(); });
  return n;
}

template <class T, class M>
void zero_grad(M& module) {
  for_each_parameter<T>(module, [](const std::string&, Parameter<T>& p) { p.zero_grad(); });
}

template <class T>
void initialize_parameter(Parameter<T>& p, Rng& rng) {
  auto fill = [&](auto&& draw) {
    for (Index i = 0; i < p.value.size(); ++i) p.value.data()[i] = static_cast<T>(draw());
  };
  switch (p.init.kind) {
    case Init::Kind::Zeros: p.value.setZero(); break;
    case Init::Kind::Ones: p.value.setOnes(); break;
    case Init::Kind::Constant: p.value.setConstant(static_cast<T>(p.init.a)); break;
    case Init::Kind::Normal: fill([&] { return rng.normal(0.0, p.init.a); }); break;
    case Init::Kind::Uniform: fill([&] { return rng.uniform(p.init.a, p.init.b); }); break;
    case Init::Kind::XavierUniform: {
      const double bound = p.init.a * std::sqrt(6.0 / static_cast<double>(p.init.fan_in + p.init.fan_out));
      fill([&] { return rng.uniform(-bound, bound); });
      break;
    }
    case Init::Kind::XavierNormal: {
      const double stddev = p.init.a * std::sqrt(2.0 / static_cast<double>(p.init.fan_in + p.init.fan_out));
      fill([&] { return rng.normal(0.0, stddev); });
      break;
    }
  }
}

// Deterministic: parameters are visited in declaration order and each draws from one stream.
template <class T, class M>
void initialize(M& module, Rng& rng) {
  for_each_parameter<T>(module, [&](const std::string&, Parameter<T>& p) { initialize_parameter(p, rng); });
}
template <class T, class M>
void initialize(M& module, std::uint64_t seed) {
  Rng rng(seed);
  initialize<T>(module, rng);
}

// Copies values between two module trees of the same structure (e.g. a float model into a double one for
// gradient checking, or the EMA teacher from the student). Names and shapes must match one to one.
template <class Dst, class Src, class TD, class TS>
void copy_parameters_impl(Dst& dst, Src& src) {
  auto d = named_parameters<TD>(dst);
  auto s = named_parameters<TS>(src);
  if (d.size() != s.size())
    throw ShapeError("copy_parameters: destination has " + std::to_string(d.size()) + " parameters, source " +
                     std::to_string(s.size()));
  for (size_t i = 0; i < d.size(); ++i) {
    if (d[i].first != s[i].first || d[i].second->value.rows() != s[i].second->value.rows() ||
        d[i].second->value.cols() != s[i].second->value.cols())
      throw ShapeError("copy_parameters: parameter " + std::to_string(i) + " is '" + d[i].first + "' " +
                       shape_of(d[i].second->value) + " in the destination but '" + s[i].first + "' " +
                       shape_of(s[i].second->value) + " in the source");
    d[i].second->value = s[i].second->value.template cast<TD>();
  }
}
template <class TD, class TS, class Dst, class Src>
void copy_parameters(Dst& dst, Src& src) {
  copy_parameters_impl<Dst, Src, TD, TS>(dst, src);
}

}  // namespace fcm
