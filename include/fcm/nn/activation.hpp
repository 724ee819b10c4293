// Element-wise activations. Each saves its input for backward.
#pragma once

#include "fcm/core/tensor.hpp"

#include <cmath>
#include <string>

namespace fcm {

enum class GeluForm { Erf, Tanh };  // PyTorch's approximate='none' and approximate='tanh'

template <class T>
class Gelu {
 public:
  struct Context {
    Matrix<T> x;
  };
  explicit Gelu(GeluForm form = GeluForm::Tanh) : form_(form) {}

  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    if (ctx) ctx->x = x;
    return x.unaryExpr([this](T v) { return value(v); });
  }
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    require_shape("Gelu.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), ctx.x.cols());
    return ctx.x.binaryExpr(dy, [this](T v, T g) { return g * derivative(v); });
  }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
  GeluForm form() const { return form_; }

 private:
  static constexpr double kSqrt2OverPi = 0.7978845608028654;
  static constexpr double kInvSqrt2 = 0.7071067811865476;
  static constexpr double kInvSqrt2Pi = 0.3989422804014327;

  T value(T x) const {
    if (form_ == GeluForm::Erf) return T(0.5) * x * (T(1) + std::erf(x * T(kInvSqrt2)));
    const T u = T(kSqrt2OverPi) * (x + T(0.044715) * x * x * x);
    return T(0.5) * x * (T(1) + std::tanh(u));
  }
  T derivative(T x) const {
    if (form_ == GeluForm::Erf)
      return T(0.5) * (T(1) + std::erf(x * T(kInvSqrt2))) + x * T(kInvSqrt2Pi) * std::exp(T(-0.5) * x * x);
    const T u = T(kSqrt2OverPi) * (x + T(0.044715) * x * x * x);
    const T th = std::tanh(u);
    const T du = T(kSqrt2OverPi) * (T(1) + T(3 * 0.044715) * x * x);
    return T(0.5) * (T(1) + th) + T(0.5) * x * (T(1) - th * th) * du;
  }
  GeluForm form_;
};

struct SiluConfig {};

// SiLU(x) = x * sigmoid(x)
template <class T>
class Silu {
 public:
  struct Context {
    Matrix<T> x;
  };
  Silu() = default;
  explicit Silu(SiluConfig) {}
  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    if (ctx) ctx->x = x;
    return x.unaryExpr([](T v) { return v / (T(1) + std::exp(-v)); });
  }
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    require_shape("Silu.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), ctx.x.cols());
    return ctx.x.binaryExpr(dy, [](T v, T g) {
      const T s = T(1) / (T(1) + std::exp(-v));
      return g * s * (T(1) + v * (T(1) - s));
    });
  }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};

}  // namespace fcm
