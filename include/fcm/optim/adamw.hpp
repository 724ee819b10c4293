// AdamW (Loshchilov & Hutter), exactly torch.optim.AdamW's update (amsgrad=False, maximize=False).
//
// Hyperparameters live outside (AdamWConfig, the learning rate settable per step by a schedule), state
// lives inside: per parameter, keyed by its hierarchical name, torch's {step, exp_avg, exp_avg_sq}. The
// state is exposed for reading and writing so a checkpoint can save it and a resumed run continues
// bit-identically. The optimiser walks any module tree through the parameter visitor and skips frozen
// parameters (trainable == false): they are neither updated nor given state, as torch skips a parameter
// whose .grad is None. The step count is per parameter, as in torch, so a parameter unfrozen later starts
// its bias correction afresh.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parallel.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <cstdint>
#include <map>
#include <string>
#include <unordered_set>

namespace fcm::inline FCM_ABI {

struct AdamWConfig {
  double lr = 1e-3;
  double beta1 = 0.9;
  double beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 0.01;
};

// torch's per-parameter state: step count, first and second moment (same shape as the parameter).
template <class T>
struct AdamWState {
  std::int64_t step = 0;
  Matrix<T> exp_avg;
  Matrix<T> exp_avg_sq;
};

template <class T>
class AdamW {
 public:
  using State = AdamWState<T>;

  explicit AdamW(const AdamWConfig& cfg = {}) { set_config(cfg); }

  // One update of every trainable parameter from its current gradient. Per parameter, with t its step:
  //   p <- p (1 - lr wd);  m <- b1 m + (1 - b1) g;  v <- b2 v + (1 - b2) g^2;
  //   p <- p - (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)
  // in torch's order of operations (scalars in double, as Python computes them, rounded to T once).
  template <class M>
  void step(M& module) {
    std::unordered_set<std::string> seen;
    for_each_parameter<T>(module, [&](const std::string& name, Parameter<T>& p) {
      if (!p.trainable) return;
      if (!seen.insert(name).second)
        throw ShapeError("AdamW.step: two parameters are named '" + name +
                         "'; state is keyed by name, so names must be unique");
      if (p.grad.rows() != p.value.rows() || p.grad.cols() != p.value.cols())
        throw ShapeError("AdamW.step: parameter '" + name + "' has value " + shape_of(p.value) + " but gradient " +
                         shape_of(p.grad));
      auto [it, fresh] = state_.try_emplace(name);
      State& s = it->second;
      if (fresh) {
        s.exp_avg = Matrix<T>::Zero(p.value.rows(), p.value.cols());
        s.exp_avg_sq = Matrix<T>::Zero(p.value.rows(), p.value.cols());
      } else if (s.exp_avg.rows() != p.value.rows() || s.exp_avg.cols() != p.value.cols() ||
                 s.exp_avg_sq.rows() != p.value.rows() || s.exp_avg_sq.cols() != p.value.cols()) {
        throw ShapeError("AdamW.step: state of '" + name + "' has moments " + shape_of(s.exp_avg) + " / " +
                         shape_of(s.exp_avg_sq) + " but the parameter is " + shape_of(p.value));
      }
      update(p, s);
    });
    ++steps_;
  }

  // The learning rate of the next step (a schedule sets it before each step).
  void set_lr(double lr) {
    if (!(lr >= 0.0)) throw ShapeError("AdamW: lr must be >= 0, got " + std::to_string(lr));
    cfg_.lr = lr;
  }
  double lr() const { return cfg_.lr; }

  const AdamWConfig& config() const { return cfg_; }
  void set_config(const AdamWConfig& cfg) {
    if (!(cfg.lr >= 0.0)) throw ShapeError("AdamW: lr must be >= 0, got " + std::to_string(cfg.lr));
    if (!(cfg.beta1 >= 0.0 && cfg.beta1 < 1.0) || !(cfg.beta2 >= 0.0 && cfg.beta2 < 1.0))
      throw ShapeError("AdamW: betas must be in [0, 1), got " + std::to_string(cfg.beta1) + ", " +
                       std::to_string(cfg.beta2));
    if (!(cfg.eps >= 0.0)) throw ShapeError("AdamW: eps must be >= 0, got " + std::to_string(cfg.eps));
    if (!(cfg.weight_decay >= 0.0))
      throw ShapeError("AdamW: weight_decay must be >= 0, got " + std::to_string(cfg.weight_decay));
    cfg_ = cfg;
  }

  // Number of step() calls (what a schedule is driven by); per-parameter counts are in state().
  std::int64_t steps() const { return steps_; }
  void set_steps(std::int64_t n) { steps_ = n; }

  // Per-parameter state by hierarchical name, for checkpoints: save all of it (and steps()) to resume.
  const std::map<std::string, State>& state() const { return state_; }
  std::map<std::string, State>& state() { return state_; }

  void reset() {
    state_.clear();
    steps_ = 0;
  }

 private:
  void update(Parameter<T>& p, State& s) const {
    ++s.step;
    const double t = static_cast<double>(s.step);
    const double bias_correction1 = 1.0 - std::pow(cfg_.beta1, t);
    const double bias_correction2 = 1.0 - std::pow(cfg_.beta2, t);
    const T neg_step_size = static_cast<T>(-(cfg_.lr / bias_correction1));
    const T bias_correction2_sqrt = static_cast<T>(std::sqrt(bias_correction2));
    const T decay = static_cast<T>(1.0 - cfg_.lr * cfg_.weight_decay);
    const T b1 = static_cast<T>(cfg_.beta1), one_minus_b1 = static_cast<T>(1.0 - cfg_.beta1);
    const T b2 = static_cast<T>(cfg_.beta2), one_minus_b2 = static_cast<T>(1.0 - cfg_.beta2);
    const T eps = static_cast<T>(cfg_.eps);
    // Element ranges of a large parameter go to the compute threads (core/parallel.hpp): the update is
    // elementwise, so the result is the same at any split.
    using Segment = Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>>;
    const auto range = [&](Index b, Index e) {
      const Index n = e - b;
      const auto g = Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>>(p.grad.data() + b, n);
      Segment m(s.exp_avg.data() + b, n), v(s.exp_avg_sq.data() + b, n), value(p.value.data() + b, n);
      m = m * b1 + g * one_minus_b1;
      v = v * b2 + (g * one_minus_b2) * g;
      // torch: p.mul_(decay) first, then addcdiv_(m, denom, value=-step_size) = p + (value * m) / denom.
      value = value * decay + (neg_step_size * m) / (v.sqrt() / bias_correction2_sqrt + eps);
    };
    const Index size = p.value.size();
    if (size >= kParallelSize && compute_threads() > 1)
      ForkJoin(compute_threads()).split(size, [&](Index b, Index e, int) { range(b, e); });
    else
      range(0, size);
  }
  static constexpr Index kParallelSize = Index(1) << 16;  // smaller parameters: a fork-join costs more

  AdamWConfig cfg_;
  std::map<std::string, State> state_;
  std::int64_t steps_ = 0;
};

}  // namespace fcm
