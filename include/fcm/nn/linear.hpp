// Linear: y = x W^T + b, PyTorch's weight layout [out, in].
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/cpu.hpp"
#include "fcm/core/gemm.hpp"
#include "fcm/core/matmul.hpp"
#include "fcm/core/packed_gemm.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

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
    using detail::Layout;
    matmul<T>(x.data(), cfg_.in, Layout::as_is, x.rows(), cfg_.in, weight_.value.data(), cfg_.in, Layout::transposed,
              cfg_.out, cfg_.bias ? bias_.value.data() : nullptr, y.data(), cfg_.out, false);
    if (ctx) ctx->x = x;
    return y;
  }

  // The same, keeping a temporary input as the saved context instead of copying it (a training forward saves
  // every layer's input: at the flow head's batch 64 the copies were a tenth of the step).
  Matrix<T> forward(Matrix<T>&& x, Context* ctx = nullptr) const {
    Matrix<T> y = forward(static_cast<const Matrix<T>&>(x), nullptr);
    if (ctx) ctx->x = std::move(x);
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

  // The weight in the layout of `kernel` (core/packed_gemm.hpp; by default the fastest fp32 kernel this CPU
  // has, core/cpu.hpp): empty (kernel eigen) for double, out not a multiple of 32, or no kernel.
  PackedWeight<T> pack(GemmKernel kernel = gemm_kernel()) const {
    return pack_weight<T>(weight_.value.data(), cfg_.out, cfg_.in, kernel);
  }

  // forward_columns through the packed weight when it fits (a packed kernel, c0 and nc multiples of 32),
  // else through Eigen. Sums in a different order than Eigen: equal to ~1e-6 relative, not bit for bit (the
  // bf16 kernel: to bf16's rounding of x and W, ~4e-3 relative per term).
  void forward_columns(const Matrix<T>& x, const PackedWeight<T>& packed, Matrix<T>& y, Index c0, Index nc) const {
    if constexpr (std::is_same_v<T, float>) {
      if (!packed.empty() && packed.in == x.cols() && packed.out == y.cols() && c0 % detail::kPanelWidth == 0 &&
          nc % detail::kPanelWidth == 0) {
        detail::packed_gemm(x.data(), x.cols(), x.rows(), packed, cfg_.bias ? bias_.value.data() : nullptr, y.data(),
                            y.cols(), c0, nc);
        return;
      }
    }
    forward_columns(x, y, c0, nc);
  }

  // dy [N, out] -> dx [N, in]; dW += dy^T x, db += sum_rows dy
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("Linear.backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), cfg_.out);
    using detail::Layout;
    const Index n = dy.rows();
    // dW [out, in] += dy^T [out, n] x [n, in]; dx [n, in] = dy [n, out] W [out, in]
    matmul<T>(dy.data(), cfg_.out, Layout::transposed, cfg_.out, n, ctx.x.data(), cfg_.in, Layout::as_is, cfg_.in,
              nullptr, weight_.grad.data(), cfg_.in, true);
    if (cfg_.bias) bias_.grad.row(0) += dy.colwise().sum();
    Matrix<T> dx(n, cfg_.in);
    matmul<T>(dy.data(), cfg_.out, Layout::as_is, n, cfg_.out, weight_.value.data(), cfg_.in, Layout::as_is, cfg_.in,
              nullptr, dx.data(), cfg_.in, false);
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
