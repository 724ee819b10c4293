// Linear: y = x W^T + b, PyTorch's weight layout [out, in].
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/gemm.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace fcm::inline FCM_ABI {

// A Linear weight re-laid for the float AVX-512 kernel below: panel p holds W[32p .. 32p+32)^T as [in][32]
// (k-major, 32 output columns contiguous). Empty where the kernel is not compiled in (double, or no
// AVX-512), or out is not a multiple of 32: forward_columns then uses Eigen. A copy of the weights, so only
// valid until they change (like MultiHeadAttention::KvCache).
template <class T>
struct PackedWeight {
  std::vector<T> panels;
  Index in = 0, out = 0;
  bool empty() const { return panels.empty(); }
};

namespace detail {

constexpr Index kPanelWidth = 32;

#if defined(__AVX512F__)
// y[r, 0..32) = (accumulate ? y : init) + sum_k x[r*ldx + k] p[k*32 + 0..32), r < R. init = bias or nullptr.
// R x 2 registers of accumulators, one broadcast of x and two loads of p per k: for R = 14, 28 of the 32
// zmm registers; Eigen's general kernel reached ~120 GFLOP/s at the flow head's shapes, this ~190.
template <int R>
inline void gemm_tile(const float* x, Index ldx, const float* p, Index kc, float* y, Index ldy, const float* init,
                      bool accumulate) {
  __m512 acc[R][2];
  for (int r = 0; r < R; ++r) {
    if (accumulate) {
      acc[r][0] = _mm512_loadu_ps(y + r * ldy);
      acc[r][1] = _mm512_loadu_ps(y + r * ldy + 16);
    } else if (init) {
      acc[r][0] = _mm512_loadu_ps(init);
      acc[r][1] = _mm512_loadu_ps(init + 16);
    } else {
      acc[r][0] = acc[r][1] = _mm512_setzero_ps();
    }
  }
  for (Index k = 0; k < kc; ++k) {
    const __m512 b0 = _mm512_loadu_ps(p + k * 32), b1 = _mm512_loadu_ps(p + k * 32 + 16);
#pragma GCC unroll 14
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(x[r * ldx + k]);
      acc[r][0] = _mm512_fmadd_ps(a, b0, acc[r][0]);
      acc[r][1] = _mm512_fmadd_ps(a, b1, acc[r][1]);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(y + r * ldy, acc[r][0]);
    _mm512_storeu_ps(y + r * ldy + 16, acc[r][1]);
  }
}

// Columns [c0, c0 + nc) (multiples of 32) of y [m, out] (row stride ldy) = x [m, k] (row stride ldx) W^T + b.
inline void packed_gemm(const float* x, Index ldx, Index m, Index k, const PackedWeight<float>& w, const float* bias,
                        float* y, Index ldy, Index c0, Index nc) {
  // Rows of x 4 KiB apart share L1 sets; 14 of them thrash the 12-way L1, so such x is copied per k-block
  // into a buffer of row stride kc. k-blocks of 256 keep the panel slice and the x rows in L1/L2 for k > 512.
  const Index kc_max = k <= 512 ? k : 256;
  const bool copy_x = (ldx % 1024) == 0;
  thread_local std::vector<float> xbuf;
  if (copy_x) xbuf.resize(static_cast<size_t>(m * kc_max));
  for (Index k0 = 0; k0 < k; k0 += kc_max) {
    const Index kc = std::min(kc_max, k - k0);
    const float* xs = x + k0;
    Index lds = ldx;
    if (copy_x) {
      for (Index i = 0; i < m; ++i) std::copy(x + i * ldx + k0, x + i * ldx + k0 + kc, xbuf.data() + i * kc);
      xs = xbuf.data();
      lds = kc;
    }
    for (Index c = c0; c < c0 + nc; c += kPanelWidth) {
      const float* panel = w.panels.data() + (c / kPanelWidth) * k * kPanelWidth + k0 * kPanelWidth;
      const float* init = bias ? bias + c : nullptr;
      const bool acc = k0 > 0;
      Index i = 0;
      for (; i + 14 <= m; i += 14) gemm_tile<14>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
      for (; i + 7 <= m; i += 7) gemm_tile<7>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
      for (; i + 2 <= m; i += 2) gemm_tile<2>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
      for (; i < m; ++i) gemm_tile<1>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
    }
  }
}
#endif

}  // namespace detail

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

  // Inference into a reused buffer: columns [c0, c0 + nc) of y [N, out] (already that shape) get
  // x W[c0 .. c0+nc)^T + b[c0 .. c0+nc). Callers split the columns between threads (core/parallel.hpp).
  // Allocation-free after the first call of a size (core/gemm.hpp), unlike Eigen's operator*.
  void forward_columns(const Matrix<T>& x, Matrix<T>& y, Index c0, Index nc) const {
    auto yc = y.middleCols(c0, nc);
    if (cfg_.bias)
      yc.rowwise() = bias_.value.row(0).segment(c0, nc);
    else
      yc.setZero();
    // W [out, in] row-major: its rows c0.. read as the column-major [in, nc] matrix W^T, stride in.
    detail::gemm_accumulate<Eigen::RowMajor, Eigen::ColMajor>(x.rows(), nc, cfg_.in, x.data(), x.cols(),
                                                             weight_.value.data() + c0 * cfg_.in, cfg_.in,
                                                             y.data() + c0, y.cols(), T(1));
  }

  // x [N, in] -> y [N, out] into a reused buffer (resized only when its shape differs), allocation-free.
  void forward_into(const Matrix<T>& x, Matrix<T>& y) const {
    require_shape("Linear.forward input", x.rows(), x.cols(), -1, cfg_.in);
    y.resize(x.rows(), cfg_.out);
    forward_columns(x, y, 0, cfg_.out);
  }

  // The weight in the kernel's layout (empty where there is no kernel; see PackedWeight).
  PackedWeight<T> pack() const {
    PackedWeight<T> p;
#if defined(__AVX512F__)
    if constexpr (std::is_same_v<T, float>) {
      if (cfg_.out % detail::kPanelWidth != 0) return p;
      const Index w = detail::kPanelWidth, in = cfg_.in;
      p.in = in;
      p.out = cfg_.out;
      p.panels.resize(static_cast<size_t>(cfg_.out * in));
      for (Index panel = 0; panel < cfg_.out / w; ++panel)
        for (Index j = 0; j < w; ++j) {
          const T* row = weight_.value.row(panel * w + j).data();
          T* dst = p.panels.data() + panel * in * w + j;
          for (Index k = 0; k < in; ++k) dst[k * w] = row[k];
        }
    }
#endif
    return p;
  }

  // forward_columns through the packed weight when it fits (float, AVX-512, c0 and nc multiples of 32), else
  // through Eigen. Sums in a different order than Eigen: equal to ~1e-6 relative, not bit for bit.
  void forward_columns(const Matrix<T>& x, const PackedWeight<T>& packed, Matrix<T>& y, Index c0, Index nc) const {
#if defined(__AVX512F__)
    if constexpr (std::is_same_v<T, float>) {
      if (!packed.empty() && packed.in == x.cols() && packed.out == y.cols() && c0 % detail::kPanelWidth == 0 &&
          nc % detail::kPanelWidth == 0) {
        detail::packed_gemm(x.data(), x.cols(), x.rows(), x.cols(), packed, cfg_.bias ? bias_.value.data() : nullptr,
                            y.data(), y.cols(), c0, nc);
        return;
      }
    }
#endif
    (void)packed;
    forward_columns(x, y, c0, nc);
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
