// Linear: y = x W^T + b, PyTorch's weight layout [out, in].
#pragma once

#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <string>

namespace fcm {

struct LinearConfig {
  Index in = 0;
  Index out = 0;
  bool bias = true;
  bool zero_init = false;  // weight and bias start at zero (adaLN-Zero, final layers)
};

template <class T>
class Linear {
 public:
  struct Context {
    Matrix<T> x;  // [N, in]: dW needs it
  };

  Linear() = default;
  explicit Linear(const LinearConfig& cfg)
      : cfg_(cfg),
        weight_("weight", {cfg.out, cfg.in}, cfg.zero_init ? Init::zeros() : Init::xavier_uniform(cfg.in, cfg.out)),
        bias_("bias", {cfg.bias ? cfg.out : 0}, Init::zeros()) {
    if (cfg.in <= 0 || cfg.out <= 0)
      throw ShapeError("Linear: in and out must be positive, got in=" + std::to_string(cfg.in) +
                       " out=" + std::to_string(cfg.out));
  }
  Linear(Index in, Index out, bool bias = true) : Linear(LinearConfig{in, out, bias}) {}

  // x [N, in] -> y [N, out]
  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    require_shape("Linear.forward input", x.rows(), x.cols(), -1, cfg_.in);
    Matrix<T> y(x.rows(), cfg_.out);
    y.noalias() = x * weight_.value.transpose();
    if (cfg_.bias) y.rowwise() += bias_.value.row(0);
    if (ctx) ctx->x = x;
    return y;
  }

  // dy [N, out] -> dx [N, in]; dW += dy^T x, db += sum_rows dy
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("Linear.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), cfg_.out);
    weight_.grad.noalias() += dy.transpose() * ctx.x;
    if (cfg_.bias) bias_.grad.row(0) += dy.colwise().sum();
    Matrix<T> dx(dy.rows(), cfg_.in);
    dx.noalias() = dy * weight_.value;
    return dx;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + weight_.name, weight_);
    if (cfg_.bias) f(prefix + bias_.name, bias_);
  }

  const LinearConfig& config() const { return cfg_; }
  Parameter<T>& weight() { return weight_; }
  Parameter<T>& bias() { return bias_; }
  const Parameter<T>& weight() const { return weight_; }
  const Parameter<T>& bias() const { return bias_; }

 private:
  LinearConfig cfg_;
  Parameter<T> weight_;
  Parameter<T> bias_;
};

}  // namespace fcm
