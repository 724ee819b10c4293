// Masked temporal mean pooling, paper appendix eq. (27):  phi(F, M) = sum_t M_t F_t / (sum_t M_t + eps).
// Used by the distillation heads (one vector per view) and the condition builder (a global text summary).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <string>

namespace fcm::inline FCM_ABI {

struct MaskedMeanPoolConfig {
  double eps = 1e-6;  // the paper's epsilon; keeps an all-padding sample at 0 instead of NaN
};

template <class T>
class MaskedMeanPool {
 public:
  struct Context {
    Padding pad;
    Index cols = 0;
  };

  MaskedMeanPool() = default;
  explicit MaskedMeanPool(const MaskedMeanPoolConfig& cfg) : cfg_(cfg) {}

  // x [B*T, D] with pad -> [B, D]; padded rows do not contribute whatever they hold.
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, Context* ctx = nullptr) const {
    pad.check_rows("MaskedMeanPool.forward input", x.rows());
    Matrix<T> y = Matrix<T>::Zero(pad.batch, x.cols());
    for (Index b = 0; b < pad.batch; ++b) {
      const Index len = pad.length(b);
      if (len > 0) y.row(b) = x.middleRows(b * pad.time, len).colwise().sum() / weight(len);
    }
    if (ctx) *ctx = Context{pad, x.cols()};
    return y;
  }

  // dy [B, D] -> dx [B*T, D]: each valid row of sample b gets dy_b / (len_b + eps); padded rows get 0.
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    require_shape("MaskedMeanPool.backward gradient", dy.rows(), dy.cols(), ctx.pad.batch, ctx.cols);
    Matrix<T> dx = Matrix<T>::Zero(ctx.pad.rows(), ctx.cols);
    for (Index b = 0; b < ctx.pad.batch; ++b) {
      const Index len = ctx.pad.length(b);
      if (len > 0) dx.middleRows(b * ctx.pad.time, len).rowwise() = dy.row(b) / weight(len);
    }
    return dx;
  }

  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}

 private:
  T weight(Index len) const { return static_cast<T>(static_cast<double>(len) + cfg_.eps); }
  MaskedMeanPoolConfig cfg_;
};

}  // namespace fcm
