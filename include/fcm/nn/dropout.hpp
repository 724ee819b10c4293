// Inverted dropout: in training, zero each element with probability p and scale the rest by 1/(1-p);
// in evaluation, the identity. The mask comes from the caller's Rng, so a run is reproducible from its seed,
// and is saved in the context for backward.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"

#include <string>

namespace fcm::inline FCM_ABI {

template <class T>
class Dropout {
 public:
  struct Context {
    Matrix<T> mask;  // [N, D] of 0 or 1/(1-p); empty when the call was the identity
  };

  explicit Dropout(double p = 0.0) : p_(p) {
    if (!(p >= 0.0 && p < 1.0)) throw ShapeError("Dropout: p must be in [0, 1), got " + std::to_string(p));
  }

  void train(bool on = true) { training_ = on; }
  void eval() { training_ = false; }
  bool training() const { return training_; }
  double p() const { return p_; }

  Matrix<T> forward(const Matrix<T>& x, Rng& rng, Context* ctx = nullptr) const {
    if (!training_ || p_ == 0.0) {
      if (ctx) ctx->mask.resize(0, 0);
      return x;
    }
    Matrix<T> mask(x.rows(), x.cols());
    const T keep = T(1.0 / (1.0 - p_));
    if (rng.sample_streams() == 0) {
      for (Index i = 0; i < mask.size(); ++i) mask.data()[i] = rng.uniform() < p_ ? T(0) : keep;
    } else {  // per-sample keys: row t of sample b is the same whatever the padding (Rng::for_each_keyed)
      rng.for_each_keyed(x.rows(), x.cols(), [&](Index r, Index c, std::uint64_t key, std::uint64_t i) {
        mask(r, c) = keyed_uniform(key, i) < p_ ? T(0) : keep;
      });
    }
    Matrix<T> y = (x.array() * mask.array()).matrix();
    if (ctx) ctx->mask = std::move(mask);
    return y;
  }

  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    if (ctx.mask.size() == 0) return dy;
    require_shape("Dropout.backward gradient", dy.rows(), dy.cols(), ctx.mask.rows(), ctx.mask.cols());
    return (dy.array() * ctx.mask.array()).matrix();
  }

  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}

 private:
  double p_;
  bool training_ = true;
};

}  // namespace fcm
