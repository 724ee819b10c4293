// Lookup tables and position / time features: Embedding, LearnedPositionalEmbedding, TimestepFeatures.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI {

struct EmbeddingConfig {
  Index vocab = 0;
  Index dim = 0;
};

// y[n] = weight[ids[n]], PyTorch's nn.Embedding (weight [vocab, dim], N(0, 1) init).
template <class T>
class Embedding {
 public:
  struct Context {
    std::vector<Index> ids;  // [N]: which rows receive dy
  };

  Embedding() = default;
  explicit Embedding(const EmbeddingConfig& cfg) : cfg_(cfg), weight_("weight", {cfg.vocab, cfg.dim}, Init::normal(1.0)) {
    if (cfg.vocab <= 0 || cfg.dim <= 0)
      throw ShapeError("Embedding: vocab and dim must be positive, got vocab=" + std::to_string(cfg.vocab) +
                       " dim=" + std::to_string(cfg.dim));
  }
  Embedding(Index vocab, Index dim) : Embedding(EmbeddingConfig{vocab, dim}) {}

  // ids [N] in [0, vocab) -> y [N, dim]
  Matrix<T> forward(const std::vector<Index>& ids, Context* ctx = nullptr) const {
    for (size_t n = 0; n < ids.size(); ++n)
      if (ids[n] < 0 || ids[n] >= cfg_.vocab)
        throw ShapeError("Embedding.forward: id " + std::to_string(ids[n]) + " at position " + std::to_string(n) +
                         " is outside [0, vocab=" + std::to_string(cfg_.vocab) + ")");
    Matrix<T> y(static_cast<Index>(ids.size()), cfg_.dim);
    for (size_t n = 0; n < ids.size(); ++n) y.row(static_cast<Index>(n)) = weight_.value.row(ids[n]);
    if (ctx) ctx->ids = ids;
    return y;
  }

  // weight.grad[ids[n]] += dy[n] (a repeated id sums its rows); indices have no gradient, so nothing returns.
  void backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("Embedding.backward gradient", dy.rows(), dy.cols(), static_cast<Index>(ctx.ids.size()), cfg_.dim);
    for (size_t n = 0; n < ctx.ids.size(); ++n) weight_.grad.row(ctx.ids[n]) += dy.row(static_cast<Index>(n));
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + weight_.name, weight_);
  }

  const EmbeddingConfig& config() const { return cfg_; }
  Parameter<T>& weight() { return weight_; }
  const Parameter<T>& weight() const { return weight_; }

 private:
  EmbeddingConfig cfg_;
  Parameter<T> weight_;
};

struct LearnedPositionalEmbeddingConfig {
  Index max_len = 1024;  // the paper's longest token sequence
  Index dim = 0;
};

// y[b*T + t] = x[b*T + t] + weight[t]: one learned vector per position, shared by the batch.
template <class T>
class LearnedPositionalEmbedding {
 public:
  struct Context {
    Index batch = 0;
    Index time = 0;
  };

  LearnedPositionalEmbedding() = default;
  explicit LearnedPositionalEmbedding(const LearnedPositionalEmbeddingConfig& cfg)
      : cfg_(cfg), weight_("weight", {cfg.max_len, cfg.dim}, Init::normal(0.02)) {
    if (cfg.max_len <= 0 || cfg.dim <= 0)
      throw ShapeError("LearnedPositionalEmbedding: max_len and dim must be positive, got max_len=" +
                       std::to_string(cfg.max_len) + " dim=" + std::to_string(cfg.dim));
  }
  LearnedPositionalEmbedding(Index max_len, Index dim)
      : LearnedPositionalEmbedding(LearnedPositionalEmbeddingConfig{max_len, dim}) {}

  // x [B*T, dim] -> [B*T, dim]
  Matrix<T> forward(const Matrix<T>& x, Index batch, Index time, Context* ctx = nullptr) const {
    check(x, batch, time, "forward input");
    Matrix<T> y = x;
    for (Index b = 0; b < batch; ++b) y.middleRows(b * time, time) += weight_.value.topRows(time);
    if (ctx) *ctx = Context{batch, time};
    return y;
  }

  // dx = dy; weight.grad[t] += sum_b dy[b*T + t]
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) {
    check(dy, ctx.batch, ctx.time, "backward gradient");
    for (Index b = 0; b < ctx.batch; ++b) weight_.grad.topRows(ctx.time) += dy.middleRows(b * ctx.time, ctx.time);
    return dy;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + weight_.name, weight_);
  }

  const LearnedPositionalEmbeddingConfig& config() const { return cfg_; }
  Parameter<T>& weight() { return weight_; }
  const Parameter<T>& weight() const { return weight_; }

 private:
  void check(const Matrix<T>& m, Index batch, Index time, const char* what) const {
    if (batch < 0 || time < 0)
      throw ShapeError("LearnedPositionalEmbedding: batch and time must be non-negative, got batch=" +
                       std::to_string(batch) + " time=" + std::to_string(time));
    if (time > cfg_.max_len)
      throw ShapeError("LearnedPositionalEmbedding: time " + std::to_string(time) + " exceeds max_len " +
                       std::to_string(cfg_.max_len));
    require_shape(std::string("LearnedPositionalEmbedding.") + what, m.rows(), m.cols(), batch * time, cfg_.dim);
  }

  LearnedPositionalEmbeddingConfig cfg_;
  Parameter<T> weight_;
};

struct TimestepFeaturesConfig {
  Index dim = 0;
  double max_period = 10000.0;
  // Flow-matching time lies in [0, 1]; DiT's frequencies were chosen for integer steps in [0, 1000), so
  // t is scaled by 1000 first to use the same frequency range.
  double time_scale = 1000.0;
};

// DiT's TimestepEmbedder.timestep_embedding of s*t: [cos(s t f_i), sin(s t f_i)], f_i = max_period^(-i/half),
// i < half = dim/2, cosines first, a zero column appended for odd dim. No parameters (the MLP after it has them).
template <class T>
class TimestepFeatures {
 public:
  struct Context {
    Matrix<T> t;  // [B, 1]
  };

  TimestepFeatures() = default;
  explicit TimestepFeatures(const TimestepFeaturesConfig& cfg) : cfg_(cfg) {
    if (cfg.dim <= 0) throw ShapeError("TimestepFeatures: dim must be positive, got " + std::to_string(cfg.dim));
    if (!(cfg.max_period > 0)) throw ShapeError("TimestepFeatures: max_period must be positive");
  }

  // t [B, 1] -> [B, dim]. The phases s*t*f reach ~1000 rad, where float rounding of the argument alone costs
  // ~1e-4; they are formed in double so float features are accurate to float rounding of the result.
  Matrix<T> forward(const Matrix<T>& t, Context* ctx = nullptr) const {
    Matrix<T> y;
    forward_into(t, y);
    if (ctx) ctx->t = t;
    return y;
  }
  // Into a reused buffer (resized only when its shape differs).
  void forward_into(const Matrix<T>& t, Matrix<T>& y) const {
    require_shape("TimestepFeatures.forward t", t.rows(), t.cols(), -1, 1);
    const Index half = cfg_.dim / 2;
    y.resize(t.rows(), cfg_.dim);
    y.setZero();
    for (Index i = 0; i < half; ++i) {
      const double f = frequency(i);
      for (Index b = 0; b < t.rows(); ++b) {
        const double a = cfg_.time_scale * static_cast<double>(t(b, 0)) * f;
        y(b, i) = static_cast<T>(std::cos(a));
        y(b, half + i) = static_cast<T>(std::sin(a));
      }
    }
  }

  // dt = s * sum_i f_i * (cos(a_i) * dy_sin_i - sin(a_i) * dy_cos_i), a_i = s t f_i
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    require_shape("TimestepFeatures.backward gradient", dy.rows(), dy.cols(), ctx.t.rows(), cfg_.dim);
    const Index half = cfg_.dim / 2;
    std::vector<double> freq(static_cast<size_t>(half));
    for (Index i = 0; i < half; ++i) freq[static_cast<size_t>(i)] = frequency(i);
    Matrix<T> dt(ctx.t.rows(), 1);
    for (Index b = 0; b < ctx.t.rows(); ++b) {
      double g = 0.0;
      for (Index i = 0; i < half; ++i) {
        const double f = freq[static_cast<size_t>(i)];
        const double a = cfg_.time_scale * static_cast<double>(ctx.t(b, 0)) * f;
        g += f * (std::cos(a) * static_cast<double>(dy(b, half + i)) - std::sin(a) * static_cast<double>(dy(b, i)));
      }
      dt(b, 0) = static_cast<T>(cfg_.time_scale * g);
    }
    return dt;
  }

  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}

  const TimestepFeaturesConfig& config() const { return cfg_; }

 private:
  double frequency(Index i) const {
    return std::exp(-std::log(cfg_.max_period) * static_cast<double>(i) / static_cast<double>(cfg_.dim / 2));
  }

  TimestepFeaturesConfig cfg_;
};

}  // namespace fcm
