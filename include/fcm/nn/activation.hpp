// Element-wise activations. Each saves its input for backward.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <string>
#include <utility>

namespace fcm::inline FCM_ABI {

enum class GeluForm { Erf, Tanh };  // PyTorch's approximate='none' and approximate='tanh'

template <class T>
class Gelu {
 public:
  struct Context {
    Matrix<T> x;
  };
  explicit Gelu(GeluForm form = GeluForm::Tanh) : form_(form) {}

  // The tanh form is written as whole-array expressions so Eigen vectorises tanh (a per-element lambda
  // calling std::tanh ran ~10x slower at [196, 2048]); std::erf has no vectorised form in Eigen's core.
  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    if (ctx) ctx->x = x;
    if (form_ == GeluForm::Erf) return x.unaryExpr([](T v) { return T(0.5) * v * (T(1) + std::erf(v * T(kInvSqrt2))); });
    const auto a = x.array();
    return (T(0.5) * a * (T(1) + (T(kSqrt2OverPi) * (a + T(0.044715) * a.cube())).tanh())).matrix();
  }
  // The same, keeping a temporary input as the saved context instead of copying it.
  Matrix<T> forward(Matrix<T>&& x, Context* ctx = nullptr) const {
    Matrix<T> y = forward(static_cast<const Matrix<T>&>(x), nullptr);
    if (ctx) ctx->x = std::move(x);
    return y;
  }
  // In place on any block (inference into a reused buffer); same arithmetic as forward.
  template <class Block>
  void forward_inplace(Block&& x) const {
    if (form_ == GeluForm::Erf) {
      x = x.unaryExpr([](T v) { return T(0.5) * v * (T(1) + std::erf(v * T(kInvSqrt2))); });
      return;
    }
    auto a = x.array();
    a = T(0.5) * a * (T(1) + (T(kSqrt2OverPi) * (a + T(0.044715) * a.cube())).tanh());
  }
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    require_shape("Gelu.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), ctx.x.cols());
    if (form_ == GeluForm::Erf) {
      return ctx.x.binaryExpr(dy, [](T v, T g) {
        return g * (T(0.5) * (T(1) + std::erf(v * T(kInvSqrt2))) + v * T(kInvSqrt2Pi) * std::exp(T(-0.5) * v * v));
      });
    }
    const auto a = ctx.x.array();
    const Eigen::Array<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> th =
        (T(kSqrt2OverPi) * (a + T(0.044715) * a.cube())).tanh();
    const auto du = T(kSqrt2OverPi) * (T(1) + T(3 * 0.044715) * a.square());
    return (dy.array() * (T(0.5) * (T(1) + th) + T(0.5) * a * (T(1) - th.square()) * du)).matrix();
  }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
  GeluForm form() const { return form_; }

 private:
  static constexpr double kSqrt2OverPi = 0.7978845608028654;
  static constexpr double kInvSqrt2 = 0.7071067811865476;
  static constexpr double kInvSqrt2Pi = 0.3989422804014327;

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
  // Whole-array expressions so Eigen vectorises exp.
  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    if (ctx) ctx->x = x;
    Matrix<T> y;
    forward_into(x, y);
    return y;
  }
  // Inference into a reused buffer (resized only when its shape differs); the same arithmetic as forward().
  void forward_into(const Matrix<T>& x, Matrix<T>& y) const { y = (x.array() / (T(1) + (-x.array()).exp())).matrix(); }
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    require_shape("Silu.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), ctx.x.cols());
    const Eigen::Array<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> s = T(1) / (T(1) + (-ctx.x.array()).exp());
    return (dy.array() * s * (T(1) + ctx.x.array() * (T(1) - s))).matrix();
  }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};

struct LeakyReluConfig {
  double negative_slope = 0.01;  // PyTorch's default; the T2M evaluator uses 0.2
};

// LeakyReLU(x) = x for x > 0, negative_slope * x otherwise (torch.nn.LeakyReLU; its gradient at 0 is the slope).
template <class T>
class LeakyRelu {
 public:
  struct Context {
    Matrix<T> x;
  };
  LeakyRelu() = default;
  explicit LeakyRelu(LeakyReluConfig cfg) : slope_(T(cfg.negative_slope)) {}
  explicit LeakyRelu(double negative_slope) : slope_(T(negative_slope)) {}
  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    if (ctx) ctx->x = x;
    return (x.array() > T(0)).select(x.array(), slope_ * x.array()).matrix();
  }
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    require_shape("LeakyRelu.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), ctx.x.cols());
    return (ctx.x.array() > T(0)).select(dy.array(), slope_ * dy.array()).matrix();
  }
  T negative_slope() const { return slope_; }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}

 private:
  T slope_ = T(0.01);
};

}  // namespace fcm
