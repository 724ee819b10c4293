// Learning-rate schedule: linear warmup, then cosine decay. A pure function of the step, so a resumed
// run needs nothing but the step count.
//
// With W = warmup_steps, S = total_steps and s the number of optimiser steps already taken (the lr used
// by update number s + 1, i.e. torch's LambdaLR after s calls of scheduler.step()):
//   s <  W        : lr = base_lr * s / W                                   (lr(0) = 0 when W > 0)
//   W <= s < S    : lr = min_lr + (base_lr - min_lr) * 0.5 * (1 + cos(pi * (s - W) / (S - W)))
//                   (lr(W) = base_lr)
//   s >= S        : lr = min_lr                                            (the cosine's end value, held)
// W = 0 means no warmup (lr(0) = base_lr). Requires 0 <= W <= S, S > 0, base_lr >= 0, min_lr >= 0.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <cstdint>
#include <string>

namespace fcm::inline FCM_ABI {

struct WarmupCosineConfig {
  double base_lr = 1e-4;
  double min_lr = 0.0;
  std::int64_t warmup_steps = 0;
  std::int64_t total_steps = 1;
};

// The formula above, without validation (see WarmupCosineSchedule for the checked form).
inline double warmup_cosine_lr(const WarmupCosineConfig& c, std::int64_t step) {
  if (step < c.warmup_steps) return c.base_lr * static_cast<double>(step) / static_cast<double>(c.warmup_steps);
  if (step >= c.total_steps) return c.min_lr;
  const double progress =
      static_cast<double>(step - c.warmup_steps) / static_cast<double>(c.total_steps - c.warmup_steps);
  return c.min_lr + (c.base_lr - c.min_lr) * 0.5 * (1.0 + std::cos(3.141592653589793 * progress));
}

class WarmupCosineSchedule {
 public:
  explicit WarmupCosineSchedule(const WarmupCosineConfig& cfg) : cfg_(cfg) { validate(cfg_); }

  double lr(std::int64_t step) const {
    if (step < 0) throw ShapeError("WarmupCosineSchedule: step must be >= 0, got " + std::to_string(step));
    return warmup_cosine_lr(cfg_, step);
  }
  double operator()(std::int64_t step) const { return lr(step); }
  const WarmupCosineConfig& config() const { return cfg_; }

 private:
  static void validate(const WarmupCosineConfig& c) {
    if (!(c.base_lr >= 0.0) || !(c.min_lr >= 0.0))
      throw ShapeError("WarmupCosineSchedule: base_lr and min_lr must be >= 0, got " + std::to_string(c.base_lr) +
                       " and " + std::to_string(c.min_lr));
    if (c.total_steps <= 0 || c.warmup_steps < 0 || c.warmup_steps > c.total_steps)
      throw ShapeError("WarmupCosineSchedule: need 0 <= warmup_steps <= total_steps and total_steps > 0, got warmup " +
                       std::to_string(c.warmup_steps) + " total " + std::to_string(c.total_steps));
  }

  WarmupCosineConfig cfg_;
};

}  // namespace fcm
