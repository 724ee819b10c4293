// Conv1d over the time axis of a [B*T, C] batch, PyTorch's nn.Conv1d (zero padding on both sides).
//
// Computed as im2col + one GEMM over the whole batch. The im2col buffer is tap-major (column j*in + c holds
// input channel c at tap j) so that each tap of each output row is one contiguous copy of an input row; the
// weight, stored in PyTorch's [out, in, k] order, is permuted to that order per call (out*in*k scalars, small
// next to the GEMM).
#pragma once

#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <string>
#include <vector>

namespace fcm {

struct Conv1dConfig {
  Index in = 0;
  Index out = 0;
  Index kernel = 1;
  Index stride = 1;
  Index dilation = 1;
  Index padding = 0;  // zeros, both sides
  bool bias = true;
};

template <class T>
class Conv1d {
 public:
  struct Context {
    Matrix<T> x;  // [B*T, in], padded rows zeroed; im2col is recomputed from it (k times smaller than cols)
    Index batch = 0;
    Index time = 0;
    std::vector<Index> lengths;  // per-sample valid input rows; empty when no Padding was given
  };

  Conv1d() = default;
  explicit Conv1d(const Conv1dConfig& cfg)
      : cfg_(cfg),
        weight_("weight", {cfg.out, cfg.in, cfg.kernel},
                Init::xavier_uniform(cfg.in * cfg.kernel, cfg.out * cfg.kernel)),
        bias_("bias", {cfg.bias ? cfg.out : 0}, Init::zeros()) {
    if (cfg.in <= 0 || cfg.out <= 0 || cfg.kernel <= 0)
      throw ShapeError("Conv1d: in, out and kernel must be positive, got in=" + std::to_string(cfg.in) +
                       " out=" + std::to_string(cfg.out) + " kernel=" + std::to_string(cfg.kernel));
    if (cfg.stride <= 0 || cfg.dilation <= 0 || cfg.padding < 0)
      throw ShapeError("Conv1d: stride and dilation must be positive and padding non-negative, got stride=" +
                       std::to_string(cfg.stride) + " dilation=" + std::to_string(cfg.dilation) +
                       " padding=" + std::to_string(cfg.padding));
  }

  // floor((T + 2p - d(k-1) - 1) / s) + 1; throws when that is < 1.
  Index output_length(Index time) const {
    const Index n = numerator(time);
    if (time <= 0 || n < 0)
      throw ShapeError("Conv1d: input length " + std::to_string(time) + " is too short for kernel " +
                       std::to_string(cfg_.kernel) + ", dilation " + std::to_string(cfg_.dilation) + ", padding " +
                       std::to_string(cfg_.padding) + " (output length would be < 1)");
    return n / cfg_.stride + 1;
  }

  // The valid output rows of each sample of a padded batch: output_length(length), or 0 when too short.
  Padding output_padding(const Padding& pad) const {
    std::vector<Index> lengths(static_cast<size_t>(pad.batch));
    for (Index b = 0; b < pad.batch; ++b) {
      const Index n = numerator(pad.length(b));
      lengths[static_cast<size_t>(b)] = pad.length(b) > 0 && n >= 0 ? n / cfg_.stride + 1 : 0;
    }
    return Padding(output_length(pad.time), std::move(lengths));
  }

  // x [B*T, in] -> y [B*T_out, out], T_out = output_length(T)
  Matrix<T> forward(const Matrix<T>& x, Index batch, Index time, Context* ctx = nullptr) const {
    check_input(x, batch, time);
    Matrix<T> y = apply(x, batch, time);
    if (ctx) *ctx = Context{x, batch, time, {}};
    return y;
  }

  // A padded batch: padded input rows are read as zeros (whatever they hold), so each sample's valid outputs
  // equal the convolution of that sample alone; output rows past output_padding(pad) are zero.
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, Context* ctx = nullptr) const {
    check_input(x, pad.batch, pad.time);
    Matrix<T> xm = x;
    zero_padding(xm, pad);
    const Padding opad = output_padding(pad);
    Matrix<T> y = apply(xm, pad.batch, pad.time);
    zero_padding(y, opad);
    if (ctx) *ctx = Context{std::move(xm), pad.batch, pad.time, pad.lengths};
    return y;
  }

  // dy [B*T_out, out] -> dx [B*T, in]; dW += dy^T cols, db += sum_rows dy
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy_in) {
    const Index tout = output_length(ctx.time);
    require_shape("Conv1d.backward gradient", dy_in.rows(), dy_in.cols(), ctx.batch * tout, cfg_.out);
    // With a Padding, y = M_out conv(M_in x), so dx = M_in conv^T(M_out dy) and the parameters see M_out dy.
    const bool padded = !ctx.lengths.empty();
    const Padding in_pad = padded ? Padding(ctx.time, ctx.lengths) : Padding();
    const Matrix<T>* dyp = &dy_in;
    Matrix<T> masked;
    if (padded) {
      masked = dy_in;
      zero_padding(masked, output_padding(in_pad));
      dyp = &masked;
    }
    const Matrix<T>& dy = *dyp;
    const Index in = cfg_.in, k = cfg_.kernel;

    const Matrix<T> cols = im2col(ctx.x, ctx.batch, ctx.time, tout);
    Matrix<T> dw(cfg_.out, k * in);
    dw.noalias() = dy.transpose() * cols;
    for (Index o = 0; o < cfg_.out; ++o)
      Eigen::Map<Matrix<T>>(weight_.grad.row(o).data(), in, k) +=
          Eigen::Map<const Matrix<T>>(dw.row(o).data(), k, in).transpose();
    if (cfg_.bias) bias_.grad.row(0) += dy.colwise().sum();

    Matrix<T> dcols(dy.rows(), k * in);
    dcols.noalias() = dy * tap_major_weight();
    Matrix<T> dx = Matrix<T>::Zero(ctx.batch * ctx.time, in);
    for (Index b = 0; b < ctx.batch; ++b)
      for (Index o = 0; o < tout; ++o)
        for (Index j = 0; j < k; ++j) {
          const Index src = o * cfg_.stride - cfg_.padding + j * cfg_.dilation;
          if (src >= 0 && src < ctx.time) dx.row(b * ctx.time + src) += dcols.row(b * tout + o).segment(j * in, in);
        }
    if (padded) zero_padding(dx, in_pad);
    return dx;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + weight_.name, weight_);
    if (cfg_.bias) f(prefix + bias_.name, bias_);
  }

  const Conv1dConfig& config() const { return cfg_; }
  Parameter<T>& weight() { return weight_; }
  Parameter<T>& bias() { return bias_; }
  const Parameter<T>& weight() const { return weight_; }
  const Parameter<T>& bias() const { return bias_; }

 private:
  Index numerator(Index time) const { return time + 2 * cfg_.padding - cfg_.dilation * (cfg_.kernel - 1) - 1; }

  void check_input(const Matrix<T>& x, Index batch, Index time) const {
    if (batch <= 0 || time <= 0)
      throw ShapeError("Conv1d.forward: batch and time must be positive, got batch=" + std::to_string(batch) +
                       " time=" + std::to_string(time));
    require_shape("Conv1d.forward input", x.rows(), x.cols(), batch * time, cfg_.in);
  }

  Matrix<T> apply(const Matrix<T>& x, Index batch, Index time) const {
    const Index tout = output_length(time);
    const Matrix<T> cols = im2col(x, batch, time, tout);
    Matrix<T> y(batch * tout, cfg_.out);
    y.noalias() = cols * tap_major_weight().transpose();
    if (cfg_.bias) y.rowwise() += bias_.value.row(0);
    return y;
  }

  // [B*T, in] -> [B*T_out, k*in]; taps that fall in the zero padding stay zero.
  Matrix<T> im2col(const Matrix<T>& x, Index batch, Index time, Index tout) const {
    const Index in = cfg_.in, k = cfg_.kernel;
    Matrix<T> cols = Matrix<T>::Zero(batch * tout, k * in);
    for (Index b = 0; b < batch; ++b)
      for (Index o = 0; o < tout; ++o)
        for (Index j = 0; j < k; ++j) {
          const Index src = o * cfg_.stride - cfg_.padding + j * cfg_.dilation;
          if (src >= 0 && src < time) cols.row(b * tout + o).segment(j * in, in) = x.row(b * time + src);
        }
    return cols;
  }

  // [out, in*k] (PyTorch order, column c*k + j) -> [out, k*in] (column j*in + c)
  Matrix<T> tap_major_weight() const {
    const Index in = cfg_.in, k = cfg_.kernel;
    Matrix<T> w(cfg_.out, k * in);
    for (Index o = 0; o < cfg_.out; ++o)
      Eigen::Map<Matrix<T>>(w.row(o).data(), k, in) =
          Eigen::Map<const Matrix<T>>(weight_.value.row(o).data(), in, k).transpose();
    return w;
  }

  Conv1dConfig cfg_;
  Parameter<T> weight_;
  Parameter<T> bias_;
};

}  // namespace fcm
