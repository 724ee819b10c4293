// Resampling along time, for the scales of multi-scale residual quantisation: PyTorch's
// F.interpolate(mode='area') and F.interpolate(mode='linear', align_corners=False) on a [B*T_in, D] batch.
//
// Both are linear maps of each sample's [T_in, D] block, y_b = W x_b with W [T_out, T_in] built once per
// (mode, lengths); backward is dx_b = W^T dy_b.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <cmath>
#include <string>

namespace fcm::inline FCM_ABI {

enum class ResampleMode {
  Area,    // mean over window i = [floor(i*T_in/T_out), ceil((i+1)*T_in/T_out)): adaptive_avg_pool1d
  Linear,  // linear interpolation at (i + 0.5) * T_in/T_out - 0.5, clamped at 0 and at the last frame
};

inline const char* resample_mode_name(ResampleMode m) { return m == ResampleMode::Area ? "area" : "linear"; }

// W [t_out, t_in]; each row sums to 1. Either mode may go up or down in length, as in PyTorch.
inline Matrix<double> resample_weights(ResampleMode mode, Index t_in, Index t_out) {
  if (t_in <= 0 || t_out <= 0)
    throw ShapeError(std::string("resample_weights(") + resample_mode_name(mode) +
                     "): lengths must be positive, got t_in=" + std::to_string(t_in) +
                     " t_out=" + std::to_string(t_out));
  Matrix<double> w = Matrix<double>::Zero(t_out, t_in);
  if (mode == ResampleMode::Area) {
    for (Index i = 0; i < t_out; ++i) {
      const Index start = (i * t_in) / t_out;
      const Index end = ((i + 1) * t_in + t_out - 1) / t_out;
      w.row(i).segment(start, end - start).setConstant(1.0 / static_cast<double>(end - start));
    }
  } else {
    // PyTorch's area_pixel_compute_source_index and its index/lambda guard, in double.
    const double scale = static_cast<double>(t_in) / static_cast<double>(t_out);
    for (Index i = 0; i < t_out; ++i) {
      const double src = std::max(0.0, scale * (static_cast<double>(i) + 0.5) - 0.5);
      const Index i0 = std::min(static_cast<Index>(std::floor(src)), t_in - 1);
      const double l1 = std::clamp(src - static_cast<double>(i0), 0.0, 1.0);
      const Index i1 = i0 + (i0 < t_in - 1 ? 1 : 0);
      w(i, i0) += 1.0 - l1;
      w(i, i1) += l1;
    }
  }
  return w;
}

struct TimeResampleConfig {
  ResampleMode mode = ResampleMode::Area;
  Index in_length = 0;
  Index out_length = 0;
};

template <class T>
class TimeResample {
 public:
  struct Context {
    Index batch = 0;  // a linear map: nothing else is needed
  };

  TimeResample() = default;
  explicit TimeResample(const TimeResampleConfig& cfg)
      : cfg_(cfg), w_(resample_weights(cfg.mode, cfg.in_length, cfg.out_length).template cast<T>()) {}
  TimeResample(ResampleMode mode, Index in_length, Index out_length)
      : TimeResample(TimeResampleConfig{mode, in_length, out_length}) {}

  // x [B*T_in, D] -> [B*T_out, D]
  Matrix<T> forward(const Matrix<T>& x, Index batch, Context* ctx = nullptr) const {
    check(x, batch, cfg_.in_length, "forward input");
    Matrix<T> y(batch * cfg_.out_length, x.cols());
    for (Index b = 0; b < batch; ++b)
      y.middleRows(b * cfg_.out_length, cfg_.out_length).noalias() =
          w_ * x.middleRows(b * cfg_.in_length, cfg_.in_length);
    if (ctx) ctx->batch = batch;
    return y;
  }

  // dy [B*T_out, D] -> dx [B*T_in, D]
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    check(dy, ctx.batch, cfg_.out_length, "backward gradient");
    Matrix<T> dx(ctx.batch * cfg_.in_length, dy.cols());
    for (Index b = 0; b < ctx.batch; ++b)
      dx.middleRows(b * cfg_.in_length, cfg_.in_length).noalias() =
          w_.transpose() * dy.middleRows(b * cfg_.out_length, cfg_.out_length);
    return dx;
  }

  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}

  const TimeResampleConfig& config() const { return cfg_; }
  const Matrix<T>& weights() const { return w_; }  // [T_out, T_in]

 private:
  void check(const Matrix<T>& m, Index batch, Index length, const char* what) const {
    if (batch < 0) throw ShapeError("TimeResample: batch must be non-negative, got " + std::to_string(batch));
    require_shape(std::string("TimeResample(") + resample_mode_name(cfg_.mode) + ")." + what, m.rows(), m.cols(),
                  batch * length, -1);
  }

  TimeResampleConfig cfg_;
  Matrix<T> w_;
};

}  // namespace fcm
