// Conv1d over the time axis of a [B*T, C] batch, PyTorch's nn.Conv1d (zero padding on both sides).
//
// Computed as im2col + one GEMM over the whole batch. The im2col buffer is channel-major (column c*k + j
// holds input channel c at tap j), which is the order of PyTorch's [out, in, k] weight as stored here
// ([out, in*k]). So every GEMM uses weight_.value / weight_.grad in place: no permuted weight copy and no
// weight-gradient temporary, each out*in*k scalars per call (4 MB at the encoder's 512 x 512 x 4, whose fresh
// allocation, page faults and copying cost several times the GEMMs themselves).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/matmul.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <string>
#include <type_traits>
#include <vector>

namespace fcm::inline FCM_ABI {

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

    // The buffer holds cols [B*T_out, in*k] for the weight gradient, then is overwritten with dcols (same
    // shape), so the backward allocates one im2col-sized buffer, not two.
    using detail::Layout;
    Matrix<T> buf = im2col(ctx.x, ctx.batch, ctx.time, tout);
    const Index rows = buf.rows(), ink = buf.cols();
    // dW [out, in*k] += dy^T [out, B*T_out] cols [B*T_out, in*k]
    matmul<T>(dy.data(), cfg_.out, Layout::transposed, cfg_.out, rows, buf.data(), ink, Layout::as_is, ink, nullptr,
              weight_.grad.data(), ink, true);
    if (cfg_.bias) bias_.grad.row(0) += dy.colwise().sum();
    // dcols [B*T_out, in*k] = dy [B*T_out, out] W [out, in*k]
    matmul<T>(dy.data(), cfg_.out, Layout::as_is, rows, cfg_.out, weight_.value.data(), ink, Layout::as_is, ink, nullptr,
              buf.data(), ink, false);
    Matrix<T> dx = col2im(buf, ctx.batch, ctx.time, tout);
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
    // [B*T_out, in*k] x [in*k, out] + b, through core/matmul.hpp's packed tiles
    matmul<T>(cols.data(), cols.cols(), detail::Layout::as_is, cols.rows(), cols.cols(), weight_.value.data(),
              cols.cols(), detail::Layout::transposed, cfg_.out, cfg_.bias ? bias_.value.data() : nullptr, y.data(),
              cfg_.out, false);
    return y;
  }

  // Input row of output row o's tap j, or -1 when the tap falls in the zero padding.
  Index source_row(Index o, Index j, Index time) const {
    const Index src = o * cfg_.stride - cfg_.padding + j * cfg_.dilation;
    return src >= 0 && src < time ? src : -1;
  }

  // [B*T, in] -> cols [B*T_out, in*k], column c*k + j = input channel c at tap j (zero in the padding).
  Matrix<T> im2col(const Matrix<T>& x, Index batch, Index time, Index tout) const {
    const Index in = cfg_.in, k = cfg_.kernel;
    Matrix<T> cols(batch * tout, in * k);
    const RowVector<T> zeros = RowVector<T>::Zero(in);  // what a tap in the zero padding reads
    std::vector<const T*> taps(static_cast<size_t>(k));
    with_kernel([&](auto kernel) {
      for (Index b = 0; b < batch; ++b)
        for (Index o = 0; o < tout; ++o) {
          for (Index j = 0; j < k; ++j) {
            const Index src = source_row(o, j, time);
            taps[static_cast<size_t>(j)] = src >= 0 ? x.row(b * time + src).data() : zeros.data();
          }
          interleave_taps<decltype(kernel)::value>(cols.row(b * tout + o).data(), taps.data(), in, k);
        }
    });
    return cols;
  }

  // The adjoint of im2col: dcols [B*T_out, in*k] -> dx [B*T, in], each tap added back to its input row.
  Matrix<T> col2im(const Matrix<T>& dcols, Index batch, Index time, Index tout) const {
    const Index in = cfg_.in, k = cfg_.kernel;
    Matrix<T> dx = Matrix<T>::Zero(batch * time, in);
    RowVector<T> discard(in);  // where a tap in the zero padding adds to
    std::vector<T*> taps(static_cast<size_t>(k));
    with_kernel([&](auto kernel) {
      for (Index b = 0; b < batch; ++b)
        for (Index o = 0; o < tout; ++o) {
          for (Index j = 0; j < k; ++j) {
            const Index src = source_row(o, j, time);
            taps[static_cast<size_t>(j)] = src >= 0 ? dx.row(b * time + src).data() : discard.data();
          }
          add_deinterleaved_taps<decltype(kernel)::value>(dcols.row(b * tout + o).data(), taps.data(), in, k);
        }
    });
    return dx;
  }

  // Calls f(std::integral_constant<Index, K>) with K = the kernel size when it is one of the common ones,
  // else K = 0 (meaning "use the runtime k"). With k known at compile time the compiler vectorises the
  // channel/tap interleave below; measured ~5x faster than strided Eigen column copies at k = 3 and 4, which
  // is ~15% of a 64-channel forward or backward.
  template <class F>
  void with_kernel(F&& f) const {
    switch (cfg_.kernel) {
      case 1: return f(std::integral_constant<Index, 1>{});
      case 2: return f(std::integral_constant<Index, 2>{});
      case 3: return f(std::integral_constant<Index, 3>{});
      case 4: return f(std::integral_constant<Index, 4>{});
      default: return f(std::integral_constant<Index, 0>{});
    }
  }

  // One im2col row (channel-major, [in, k] row-major) from its k input rows: row[c*k + j] = taps[j][c].
  template <Index K>
  static void interleave_taps(T* row, const T* const* taps, Index in, Index k) {
    const Index kk = K > 0 ? K : k;
    for (Index c = 0; c < in; ++c)
      for (Index j = 0; j < kk; ++j) row[c * kk + j] = taps[j][c];
  }

  // The adjoint: taps[j][c] += row[c*k + j]. The taps of one output row are distinct input rows, except
  // that padding taps may share the discard row, which is never read.
  template <Index K>
  static void add_deinterleaved_taps(const T* row, T* const* taps, Index in, Index k) {
    const Index kk = K > 0 ? K : k;
    for (Index c = 0; c < in; ++c)
      for (Index j = 0; j < kk; ++j) taps[j][c] += row[c * kk + j];
  }

  Conv1dConfig cfg_;
  Parameter<T> weight_;
  Parameter<T> bias_;
};

}  // namespace fcm
