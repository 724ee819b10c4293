// Losses. Each returns its value together with the gradient of that value with respect to its
// differentiable input(s), so a training step reads
//     auto l = mse_loss(pred, target);  model.backward(ctx, l.grad);
// Values are scalars of the module's type T; gradients have the shape of the input they belong to.
//
// Reductions, stated once:
//   * mse_loss / smooth_l1_loss: mean over all N x D elements (PyTorch's reduction="mean").
//   * masked_*: a [B*T, D] batch with a Padding; mean over the valid rows x D elements only. Padded rows
//     contribute nothing to the value and get exactly zero gradient.
//   * gaussian_kl: selectable (KlReduction), over all rows or only the valid ones.
//   * dino_loss: sum over the K classes, mean over the N rows.
// A mean over nothing (no elements, or a Padding without valid rows) throws rather than returning NaN.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"

#include <cmath>
#include <string>

namespace fcm::inline FCM_ABI {

template <class T>
struct Loss {
  T value = T(0);
  Matrix<T> grad;  // d value / d (the differentiable input), its shape
};

// For a loss of two differentiable inputs: grad1 and grad2 follow the order of the function's arguments.
template <class T>
struct Loss2 {
  T value = T(0);
  Matrix<T> grad1;
  Matrix<T> grad2;
};

namespace detail {

template <class T>
void check_same_shape(const std::string& who, const char* a, const Matrix<T>& x, const char* b,
                      const Matrix<T>& y) {
  if (x.rows() != y.rows() || x.cols() != y.cols())
    throw ShapeError(who + ": " + b + " must have the shape of " + a + " " + shape_of(x) + ", got " + shape_of(y));
  if (x.size() == 0) throw ShapeError(who + ": " + a + " is empty, so its mean is undefined");
}

// The number of elements a masked mean divides by: valid rows x D (of the whole batch when pad is a shard).
inline double masked_count(const std::string& who, const Padding& pad, Index rows, Index cols) {
  pad.check_rows(who, rows);
  const Index valid = pad.counted_rows();
  if (valid == 0 || cols == 0) throw ShapeError(who + ": the padding has no valid element, so the mean is undefined");
  return static_cast<double>(valid) * static_cast<double>(cols);
}

// Squared error with the residual d = pred - target given: value sum(d^2) / n, gradient 2 d / n.
// Rows of d that are zero (masked) therefore contribute nothing and get zero gradient.
template <class T>
Loss<T> squared_error(Matrix<T> d, double n) {
  Loss<T> out;
  out.value = static_cast<T>(static_cast<double>(d.squaredNorm()) / n);
  d *= static_cast<T>(2.0 / n);
  out.grad = std::move(d);
  return out;
}

// PyTorch's smooth L1 on the residual: |d| < beta ? 0.5 d^2 / beta : |d| - 0.5 beta, and beta == 0 is the
// L1 loss. The derivative follows torch's backward kernel, d <= -beta ? -1 : d >= beta ? 1 : d / beta,
// which for beta == 0 gives -1 at d == 0 (a subgradient; torch does the same).
template <class T>
Loss<T> smooth_l1(Matrix<T> d, double beta, double n, const Padding* pad) {
  const T b = static_cast<T>(beta);
  const T half_b = static_cast<T>(0.5 * beta);
  const T inv_n = static_cast<T>(1.0 / n);
  double sum = 0.0;
  for (Index r = 0; r < d.rows(); ++r) {
    if (pad && !pad->valid(r)) {
      d.row(r).setZero();
      continue;
    }
    T* x = d.data() + r * d.cols();
    for (Index c = 0; c < d.cols(); ++c) {
      const T a = std::abs(x[c]);
      sum += static_cast<double>(a < b ? T(0.5) * a * a / b : a - half_b);
      x[c] = (x[c] <= -b ? T(-1) : x[c] >= b ? T(1) : x[c] / b) * inv_n;
    }
  }
  return {static_cast<T>(sum / n), std::move(d)};
}

inline void check_beta(const std::string& who, double beta) {
  if (!(beta >= 0.0)) throw ShapeError(who + ": beta must be >= 0, got " + std::to_string(beta));
}

}  // namespace detail

// mean((pred - target)^2) over all elements; gradient w.r.t. pred (w.r.t. target it is the negative).
template <class T>
Loss<T> mse_loss(const Matrix<T>& pred, const Matrix<T>& target) {
  detail::check_same_shape<T>("mse_loss", "pred", pred, "target", target);
  return detail::squared_error<T>(pred - target, static_cast<double>(pred.size()));
}

// F.smooth_l1_loss(pred, target, beta=beta): mean over all elements; gradient w.r.t. pred.
template <class T>
Loss<T> smooth_l1_loss(const Matrix<T>& pred, const Matrix<T>& target, double beta = 1.0) {
  detail::check_same_shape<T>("smooth_l1_loss", "pred", pred, "target", target);
  detail::check_beta("smooth_l1_loss", beta);
  return detail::smooth_l1<T>(pred - target, beta, static_cast<double>(pred.size()), nullptr);
}

// pred, target [B*T, D]: mean of (pred - target)^2 over the valid rows x D; padded rows get zero gradient.
template <class T>
Loss<T> masked_mse_loss(const Matrix<T>& pred, const Matrix<T>& target, const Padding& pad) {
  detail::check_same_shape<T>("masked_mse_loss", "pred", pred, "target", target);
  const double n = detail::masked_count("masked_mse_loss pred", pad, pred.rows(), pred.cols());
  Matrix<T> d = pred - target;
  zero_padding(d, pad);
  return detail::squared_error<T>(std::move(d), n);
}

// pred, target [B*T, D]: smooth L1 averaged over the valid rows x D; padded rows get zero gradient.
template <class T>
Loss<T> masked_smooth_l1_loss(const Matrix<T>& pred, const Matrix<T>& target, const Padding& pad,
                              double beta = 1.0) {
  detail::check_same_shape<T>("masked_smooth_l1_loss", "pred", pred, "target", target);
  detail::check_beta("masked_smooth_l1_loss", beta);
  const double n = detail::masked_count("masked_smooth_l1_loss pred", pad, pred.rows(), pred.cols());
  return detail::smooth_l1<T>(pred - target, beta, n, &pad);
}

// x [B*T, D] (typically D = 1: a per-row quantity such as a per-position loss): the mean over the valid
// rows x D. The gradient is 1 / (valid rows x D) on valid rows and 0 on padded ones.
template <class T>
Loss<T> masked_mean(const Matrix<T>& x, const Padding& pad) {
  const double n = detail::masked_count("masked_mean x", pad, x.rows(), x.cols());
  Loss<T> out;
  out.grad = Matrix<T>::Constant(x.rows(), x.cols(), static_cast<T>(1.0 / n));
  zero_padding(out.grad, pad);
  double sum = 0.0;
  for (Index b = 0; b < pad.batch; ++b)
    sum += static_cast<double>(x.middleRows(b * pad.time, pad.length(b)).sum());
  out.value = static_cast<T>(sum / n);
  return out;
}

// How gaussian_kl reduces the per-element KL.
enum class KlReduction {
  Mean,     // mean over all (valid) elements, rows x D: torch.mean(kl)
  SumDims,  // sum over D, then mean over (valid) rows: the usual VAE form torch.mean(torch.sum(kl, -1))
};

// KL(N(mu, exp(logvar)) || N(0, I)) per element: 0.5 (mu^2 + exp(logvar) - 1 - logvar), reduced as asked.
// mu, logvar [N, D]. grad1 = d/d mu = mu / n, grad2 = d/d logvar = 0.5 (exp(logvar) - 1) / n, n being the
// reduction's divisor (N x D for Mean, N for SumDims).
template <class T>
Loss2<T> gaussian_kl(const Matrix<T>& mu, const Matrix<T>& logvar, KlReduction reduction = KlReduction::Mean) {
  detail::check_same_shape<T>("gaussian_kl", "mu", mu, "logvar", logvar);
  const double n = static_cast<double>(reduction == KlReduction::Mean ? mu.size() : mu.rows());
  const Matrix<T> var = logvar.array().exp().matrix();
  Loss2<T> out;
  out.value = static_cast<T>(
      0.5 * static_cast<double>((mu.array().square() + var.array() - T(1) - logvar.array()).sum()) / n);
  out.grad1 = mu * static_cast<T>(1.0 / n);
  out.grad2 = ((var.array() - T(1)) * static_cast<T>(0.5 / n)).matrix();
  return out;
}

// The same over a padded [B*T, D] batch: only valid rows count (in the value and in the divisor), and
// padded rows get zero gradient.
template <class T>
Loss2<T> gaussian_kl(const Matrix<T>& mu, const Matrix<T>& logvar, const Padding& pad,
                     KlReduction reduction = KlReduction::Mean) {
  detail::check_same_shape<T>("gaussian_kl", "mu", mu, "logvar", logvar);
  double n = detail::masked_count("gaussian_kl mu", pad, mu.rows(), mu.cols());
  if (reduction == KlReduction::SumDims) n /= static_cast<double>(mu.cols());
  Matrix<T> m = mu, lv = logvar;
  zero_padding(m, pad);  // mu = logvar = 0 is exactly zero KL with zero gradient
  zero_padding(lv, pad);
  const Matrix<T> var = lv.array().exp().matrix();
  Loss2<T> out;
  out.value =
      static_cast<T>(0.5 * static_cast<double>((m.array().square() + var.array() - T(1) - lv.array()).sum()) / n);
  out.grad1 = m * static_cast<T>(1.0 / n);
  out.grad2 = ((var.array() - T(1)) * static_cast<T>(0.5 / n)).matrix();
  return out;
}

// DINO's self-distillation cross-entropy (Caron et al. 2021), for one teacher view against one student view.
struct DinoLossConfig {
  double teacher_temp = 0.04;
  double student_temp = 0.07;
  double center_momentum = 0.9;  // used by update_dino_center
};

namespace detail {
template <class T>
using ColumnVector = Eigen::Matrix<T, Eigen::Dynamic, 1>;

// Row-wise log_softmax of z [N, K]: z - max - log(sum exp(z - max)). Shifting by the row maximum keeps
// exp() from overflowing for any logits, and forming log q before multiplying by p avoids the cancellation
// of two large sums that the identity -sum p log q = lse - sum p z would suffer.
template <class T>
Matrix<T> log_softmax_rows(Matrix<T> z) {
  const ColumnVector<T> mx = z.rowwise().maxCoeff();
  z.colwise() -= mx;
  const ColumnVector<T> lse = z.array().exp().rowwise().sum().log().matrix();
  z.colwise() -= lse;
  return z;
}
}  // namespace detail

// teacher t, student s [N, K] logits; centre c [1, K]. The teacher is a stop-gradient target:
//   p_t = softmax((t - c) / tau_t),  log q_s = log_softmax(s / tau_s),
//   value = mean_n sum_k -p_t log q_s,  grad (w.r.t. s) = (q_s - p_t) / (tau_s N)   (rows of p_t sum to 1).
// DINO's multi-crop loss is the average of this over the (teacher view, other student view) pairs.
// counted > 0 divides by that many rows instead of N: the whole batch's, when these rows are one shard of it.
template <class T>
Loss<T> dino_loss(const Matrix<T>& teacher, const Matrix<T>& student, const Matrix<T>& center,
                  const DinoLossConfig& cfg = {}, Index counted = 0) {
  detail::check_same_shape<T>("dino_loss", "teacher", teacher, "student", student);
  require_shape("dino_loss center", center.rows(), center.cols(), 1, teacher.cols());
  if (!(cfg.teacher_temp > 0.0) || !(cfg.student_temp > 0.0))
    throw ShapeError("dino_loss: temperatures must be positive, got teacher " + std::to_string(cfg.teacher_temp) +
                     " student " + std::to_string(cfg.student_temp));
  const Index n = counted > 0 ? counted : teacher.rows();
  const Matrix<T> pt =
      detail::log_softmax_rows<T>((teacher.rowwise() - center.row(0)) * static_cast<T>(1.0 / cfg.teacher_temp))
          .array()
          .exp()
          .matrix();
  const Matrix<T> logq = detail::log_softmax_rows<T>(student * static_cast<T>(1.0 / cfg.student_temp));
  Loss<T> out;
  out.value = static_cast<T>(-static_cast<double>((pt.array() * logq.array()).sum()) / static_cast<double>(n));
  out.grad = ((logq.array().exp() - pt.array()) * static_cast<T>(1.0 / (cfg.student_temp * static_cast<double>(n))))
                 .matrix();
  return out;
}

// DINO's centre update: c <- m c + (1 - m) mean_n t, with t [N, K] the teacher logits of the batch.
template <class T>
void update_dino_center(Matrix<T>& center, const Matrix<T>& teacher, double momentum = 0.9) {
  require_shape("update_dino_center center", center.rows(), center.cols(), 1, teacher.cols());
  if (teacher.rows() == 0) throw ShapeError("update_dino_center: teacher has no rows");
  if (!(momentum >= 0.0 && momentum <= 1.0))
    throw ShapeError("update_dino_center: momentum must be in [0, 1], got " + std::to_string(momentum));
  const RowVector<T> batch_center = teacher.colwise().sum() / static_cast<T>(teacher.rows());
  center.row(0) = center.row(0) * static_cast<T>(momentum) + batch_center * static_cast<T>(1.0 - momentum);
}

}  // namespace fcm
