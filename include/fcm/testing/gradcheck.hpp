// The one finite-difference gradient checker every layer, loss and differentiable transform passes through.
//
// It checks, in double precision, the contract of docs/conventions.md:
//   * backward's input gradients equal central differences of a random linear functional of the output;
//   * parameter gradients are *accumulated*: the buffers are pre-filled with random values before backward,
//     and backward must add exactly the analytic gradient to them;
//   * the forward context is self-contained: a second forward on other inputs between forward and
//     backward must not change the result (what teacher/student views and CFG need).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <cmath>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::testing {

struct GradCheckOptions {
  double eps = 1e-6;           // central-difference step
  double rtol = 1e-5;          // |analytic - numeric| <= atol + rtol * max(|analytic|, |numeric|)
  double atol = 1e-7;
  std::uint64_t seed = 1234;   // for the output functional and the pre-filled gradients
  bool check_interleaved = true;
  double interleave_perturbation = 0.5;  // how far the second forward's inputs are from the first
};

struct GradCheckReport {
  bool ok = true;
  Index checked = 0;
  double max_abs_error = 0.0;
  std::string worst;     // description of the worst element
  std::string message;   // every failure, one per line (the first few)
  explicit operator bool() const { return ok; }
};

inline std::ostream& operator<<(std::ostream& os, const GradCheckReport& r) {
  os << (r.ok ? "gradcheck OK" : "gradcheck FAILED") << ": " << r.checked << " values, max abs error "
     << r.max_abs_error << " at " << r.worst << "\n" << r.message;
  return os;
}

namespace detail {
inline void compare(GradCheckReport& rep, const GradCheckOptions& o, const std::string& where, double analytic,
                    double numeric) {
  ++rep.checked;
  const double err = std::abs(analytic - numeric);
  const double tol = o.atol + o.rtol * std::max(std::abs(analytic), std::abs(numeric));
  if (err > rep.max_abs_error) {
    rep.max_abs_error = err;
    rep.worst = where;
  }
  if (!(err <= tol)) {  // also catches NaN
    if (rep.ok || std::count(rep.message.begin(), rep.message.end(), '\n') < 12) {
      std::ostringstream s;
      s << "  " << where << ": analytic " << analytic << ", numeric " << numeric << ", error " << err << " > " << tol
        << "\n";
      rep.message += s.str();
    }
    rep.ok = false;
  }
}

inline Matrix<double> random_like(const Matrix<double>& m, Rng& rng) {
  Matrix<double> r(m.rows(), m.cols());
  for (Index i = 0; i < r.size(); ++i) r.data()[i] = rng.normal();
  return r;
}
}  // namespace detail

// General form.
//   forward(inputs)        -> std::pair<Matrix<double> output, Context>
//   backward(context, dy)  -> std::vector<Matrix<double>> input gradients (an empty matrix for an input that
//                             is not differentiable, e.g. indices or a stop-gradient teacher)
// `module` is any tree with visit_parameters (use NoParameters{} for a pure function).
template <class Module, class Forward, class Backward>
GradCheckReport check_gradients(Module& module, const std::vector<Matrix<double>>& inputs, Forward&& forward,
                                Backward&& backward, const GradCheckOptions& opt = {}) {
  GradCheckReport rep;
  Rng rng(opt.seed);
  auto params = named_parameters<double>(module);

  auto [out0, ctx] = forward(inputs);
  const Matrix<double> dy = detail::random_like(out0, rng);
  auto loss = [&](const std::vector<Matrix<double>>& in) { return (forward(in).first.array() * dy.array()).sum(); };

  // A second forward on other inputs before the first one's backward: must not disturb it.
  if (opt.check_interleaved) {
    std::vector<Matrix<double>> other = inputs;
    for (auto& m : other)
      for (Index i = 0; i < m.size(); ++i) m.data()[i] += opt.interleave_perturbation * rng.normal();
    auto unused = forward(other);
    (void)unused;
  }

  std::vector<Matrix<double>> prefill;
  for (auto& [name, p] : params) {
    prefill.push_back(detail::random_like(p->grad, rng));
    p->grad = prefill.back();
  }
  const std::vector<Matrix<double>> dx = backward(ctx, dy);
  if (dx.size() != inputs.size()) {
    rep.ok = false;
    rep.message = "backward returned " + std::to_string(dx.size()) + " input gradients for " +
                  std::to_string(inputs.size()) + " inputs\n";
    return rep;
  }

  std::vector<Matrix<double>> in = inputs;
  for (size_t k = 0; k < in.size(); ++k) {
    if (dx[k].size() == 0) continue;
    if (dx[k].rows() != in[k].rows() || dx[k].cols() != in[k].cols()) {
      rep.ok = false;
      rep.message += "  gradient of input " + std::to_string(k) + " has shape " + shape_of(dx[k]) + ", input " +
                     shape_of(in[k]) + "\n";
      continue;
    }
    for (Index i = 0; i < in[k].size(); ++i) {
      const double x0 = in[k].data()[i];
      in[k].data()[i] = x0 + opt.eps;
      const double lp = loss(in);
      in[k].data()[i] = x0 - opt.eps;
      const double lm = loss(in);
      in[k].data()[i] = x0;
      detail::compare(rep, opt, "input " + std::to_string(k) + " [" + std::to_string(i / in[k].cols()) + "," +
                                    std::to_string(i % in[k].cols()) + "]",
                      dx[k].data()[i], (lp - lm) / (2 * opt.eps));
    }
  }

  for (size_t j = 0; j < params.size(); ++j) {
    Parameter<double>& p = *params[j].second;
    const Matrix<double> analytic = p.grad - prefill[j];
    for (Index i = 0; i < p.value.size(); ++i) {
      const double w0 = p.value.data()[i];
      p.value.data()[i] = w0 + opt.eps;
      const double lp = loss(inputs);
      p.value.data()[i] = w0 - opt.eps;
      const double lm = loss(inputs);
      p.value.data()[i] = w0;
      detail::compare(rep, opt, params[j].first + " [" + std::to_string(i) + "]", analytic.data()[i],
                      (lp - lm) / (2 * opt.eps));
    }
  }
  return rep;
}

// A pure function has no parameters.
struct NoParameters {
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};

// Shorthand for a one-input layer with `Matrix forward(const Matrix& x, Context* ctx) const` and
// `Matrix backward(const Context& ctx, const Matrix& dy)`.
template <class Layer>
GradCheckReport check_layer(Layer& layer, const Matrix<double>& x, const GradCheckOptions& opt = {}) {
  using Ctx = typename Layer::Context;
  return check_gradients(
      layer, {x},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        Matrix<double> y = layer.forward(in[0], &c);
        return std::pair<Matrix<double>, Ctx>(std::move(y), std::move(c));
      },
      [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{layer.backward(c, dy)}; },
      opt);
}

// Random inputs for tests: N(0, scale^2), seeded.
inline Matrix<double> random_matrix(Index rows, Index cols, std::uint64_t seed, double scale = 1.0) {
  Rng rng(seed);
  Matrix<double> m(rows, cols);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = scale * rng.normal();
  return m;
}

}  // namespace fcm::testing
