// Global gradient-norm clipping over a module tree: torch.nn.utils.clip_grad_norm_ with norm_type 2.
//
// Frozen parameters (trainable == false) are left out of the norm and keep their gradient, as torch leaves
// out a parameter whose .grad is None. The norm is accumulated in double whatever T is.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <optional>
#include <string>

namespace fcm::inline FCM_ABI {

// L2 norm of all trainable gradients taken together, as if concatenated into one vector.
template <class T, class M>
double grad_norm(M& module) {
  double sum_sq = 0.0;
  for_each_parameter<T>(module, [&](const std::string&, Parameter<T>& p) {
    if (p.trainable) sum_sq += p.grad.template cast<double>().squaredNorm();
  });
  return std::sqrt(sum_sq);
}

// Returns the total norm before clipping. With coef = max_norm / (norm + 1e-6), the gradients are scaled by
// coef when coef < 1 (so also when norm is within 1e-6 below max_norm, as in torch) and left bit-identical
// otherwise. A non-finite norm is returned as is and, as in torch, poisons the gradients (NaN): check the
// returned value to skip such a step.
// clip_grad_norm_given: the same with norm = grad_norm<T>(module) already computed (by a caller that checks it).
template <class T, class M>
double clip_grad_norm_given(M& module, double max_norm, double norm) {
  if (!(max_norm >= 0.0)) throw ShapeError("clip_grad_norm: max_norm must be >= 0, got " + std::to_string(max_norm));
  const double coef = max_norm / (norm + 1e-6);
  if (!(coef >= 1.0)) {
    const T c = static_cast<T>(coef);
    for_each_parameter<T>(module, [&](const std::string&, Parameter<T>& p) {
      if (p.trainable) p.grad *= c;
    });
  }
  return norm;
}

template <class T, class M>
double clip_grad_norm(M& module, double max_norm) {
  return clip_grad_norm_given<T>(module, max_norm, grad_norm<T>(module));
}

// The first trainable parameter (in named order) whose gradient holds a NaN or an infinity: its name, the flat
// index and the value; std::nullopt when every gradient is finite.
struct NonfiniteGradient {
  std::string name;
  Index index = 0;
  double value = 0;
};
template <class T, class M>
std::optional<NonfiniteGradient> first_nonfinite_gradient(M& module) {
  std::optional<NonfiniteGradient> found;
  for_each_parameter<T>(module, [&](const std::string& name, Parameter<T>& p) {
    if (found || !p.trainable) return;
    const T* g = p.grad.data();
    for (Index i = 0; i < p.grad.size(); ++i)
      if (!std::isfinite(g[i])) {
        found = NonfiniteGradient{name, i, static_cast<double>(g[i])};
        return;
      }
  });
  return found;
}

}  // namespace fcm
