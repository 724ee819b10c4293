// Normalisation over the last dimension: LayerNorm (optionally affine) and RMSNorm.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <string>

namespace fcm::inline FCM_ABI {

struct LayerNormConfig {
  Index dim = 0;
  bool affine = true;
  double eps = 1e-5;  // PyTorch's default
};

// y = (x - mean) / sqrt(var + eps) * gamma + beta, biased variance, per row.
template <class T>
class LayerNorm {
 public:
  struct Context {
    Matrix<T> xhat;       // [N, D] normalised input
    Matrix<T> rstd;       // [N, 1] 1 / sqrt(var + eps)
  };

  LayerNorm() = default;
  explicit LayerNorm(const LayerNormConfig& cfg)
      : cfg_(cfg), weight_("weight", {cfg.dim}, Init::ones()), bias_("bias", {cfg.dim}, Init::zeros()) {
    if (cfg.dim <= 0) throw ShapeError("LayerNorm: dim must be positive");
  }
  explicit LayerNorm(Index dim, bool affine = true, double eps = 1e-5) : LayerNorm(LayerNormConfig{dim, affine, eps}) {}

  // x [N, D] -> y [N, D]
  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    require_shape("LayerNorm.forward input", x.rows(), x.cols(), -1, cfg_.dim);
    const Index n = x.rows(), d = x.cols();
    Matrix<T> xhat(n, d);
    Matrix<T> rstd(n, 1);
    for (Index i = 0; i < n; ++i) {
      const T mean = x.row(i).mean();
      const T var = (x.row(i).array() - mean).square().mean();
      rstd(i, 0) = T(1) / std::sqrt(var + T(cfg_.eps));
      xhat.row(i) = (x.row(i).array() - mean) * rstd(i, 0);
    }
    Matrix<T> y = xhat;
    if (cfg_.affine) {
      y.array().rowwise() *= weight_.value.row(0).array();
      y.rowwise() += bias_.value.row(0);
    }
    if (ctx) {
      ctx->xhat = std::move(xhat);
      ctx->rstd = std::move(rstd);
    }
    return y;
  }

  // Inference into a reused buffer: rows [r0, r0 + n) of y (already [N, D]) = forward(x) there, with the
  // same arithmetic row by row.
  void forward_rows(const Matrix<T>& x, Matrix<T>& y, Index r0, Index n) const {
    for (Index i = r0; i < r0 + n; ++i) {
      const T mean = x.row(i).mean();
      const T var = (x.row(i).array() - mean).square().mean();
      const T rstd = T(1) / std::sqrt(var + T(cfg_.eps));
      y.row(i) = (x.row(i).array() - mean) * rstd;
      if (cfg_.affine) {
        y.row(i).array() *= weight_.value.row(0).array();
        y.row(i) += bias_.value.row(0);
      }
    }
  }

  // dx = rstd * (g - mean(g) - xhat * mean(g * xhat)), g = dy * gamma
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("LayerNorm.backward gradient", dy.rows(), dy.cols(), ctx.xhat.rows(), cfg_.dim);
    Matrix<T> dx(dy.rows(), dy.cols());  // holds g = dy * gamma first, row by row (see RmsNorm::backward)
    for (Index i = 0; i < dy.rows(); ++i) {
      if (cfg_.affine) {
        weight_.grad.row(0).array() += dy.row(i).array() * ctx.xhat.row(i).array();
        bias_.grad.row(0) += dy.row(i);
        dx.row(i).array() = dy.row(i).array() * weight_.value.row(0).array();
      } else {
        dx.row(i) = dy.row(i);
      }
      const T mg = dx.row(i).mean();
      const T mgx = (dx.row(i).array() * ctx.xhat.row(i).array()).mean();
      dx.row(i).array() = ctx.rstd(i, 0) * (dx.row(i).array() - mg - ctx.xhat.row(i).array() * mgx);
    }
    return dx;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    if (!cfg_.affine) return;
    f(prefix + weight_.name, weight_);
    f(prefix + bias_.name, bias_);
  }
  const LayerNormConfig& config() const { return cfg_; }

 private:
  LayerNormConfig cfg_;
  Parameter<T> weight_;
  Parameter<T> bias_;
};

struct RmsNormConfig {
  Index dim = 0;
  double eps = 1e-6;  // SD3's QK-norm value
  bool affine = true;
};

// y = x / sqrt(mean(x^2) + eps) * w, per row.
template <class T>
class RmsNorm {
 public:
  struct Context {
    Matrix<T> x;     // [N, D]
    Matrix<T> rrms;  // [N, 1]
  };

  RmsNorm() = default;
  explicit RmsNorm(const RmsNormConfig& cfg) : cfg_(cfg), weight_("weight", {cfg.dim}, Init::ones()) {
    if (cfg.dim <= 0) throw ShapeError("RmsNorm: dim must be positive");
  }
  explicit RmsNorm(Index dim, double eps = 1e-6) : RmsNorm(RmsNormConfig{dim, eps}) {}

  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    require_shape("RmsNorm.forward input", x.rows(), x.cols(), -1, cfg_.dim);
    Matrix<T> rrms(x.rows(), 1);
    for (Index i = 0; i < x.rows(); ++i) rrms(i, 0) = T(1) / std::sqrt(x.row(i).squaredNorm() / T(x.cols()) + T(cfg_.eps));
    Matrix<T> y = (x.array().colwise() * rrms.col(0).array()).matrix();
    if (cfg_.affine) y.array().rowwise() *= weight_.value.row(0).array();
    if (ctx) {
      ctx->x = x;
      ctx->rrms = std::move(rrms);
    }
    return y;
  }

  // In place on an [n, dim] block (e.g. one head's columns of a [rows, heads*dim] matrix); same arithmetic
  // as forward.
  template <class Block>
  void forward_inplace(Block&& x) const {
    for (Index i = 0; i < x.rows(); ++i) {
      const T r = T(1) / std::sqrt(x.row(i).squaredNorm() / T(cfg_.dim) + T(cfg_.eps));
      x.row(i) *= r;
      if (cfg_.affine) x.row(i).array() *= weight_.value.row(0).array();
    }
  }

  // dx = r * g - x * r^3 * mean(g * x), g = dy * w
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("RmsNorm.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), cfg_.dim);
    // Row by row: a column-wise reduction over a row-major expression walks memory with a stride and was
    // ~15x slower than the forward.
    Matrix<T> dx(dy.rows(), dy.cols());
    for (Index i = 0; i < dy.rows(); ++i) {
      const T r = ctx.rrms(i, 0);
      if (cfg_.affine) {
        weight_.grad.row(0).array() += dy.row(i).array() * ctx.x.row(i).array() * r;
        dx.row(i).array() = dy.row(i).array() * weight_.value.row(0).array();
      } else {
        dx.row(i) = dy.row(i);
      }
      const T mgx = (dx.row(i).array() * ctx.x.row(i).array()).mean();
      dx.row(i).array() = r * dx.row(i).array() - ctx.x.row(i).array() * (r * r * r * mgx);
    }
    return dx;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    if (cfg_.affine) f(prefix + weight_.name, weight_);
  }
  const RmsNormConfig& config() const { return cfg_; }

 private:
  RmsNormConfig cfg_;
  Parameter<T> weight_;
};

}  // namespace fcm
