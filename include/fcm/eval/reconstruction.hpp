// Reconstruction quality of a trained representation (issue 4's experiment, the paper's Table 3 rows as
// motion-space errors): windowed encode-decode of whole clips and the metrics over a set of them.
//
//   reconstruct_clip   features [T, 263] (raw) -> reconstructed features [T, 263] (raw) and the token ids,
//                      in windows of at most `window` frames, evaluation mode (no dropout, z_c = mu)
//   ReconstructionMetrics over clips (every frame of every clip weighs the same):
//     mpjpe_mm          mean per-joint position error after subtracting each frame's root joint (mm)
//     global_mpjpe_mm   the same in the world frame recovered from the features (root drift included)
//     root_error_mm     mean distance between the recovered root trajectories (mm)
//     block_rmse        per HumanML3D feature block (motion::kFeatureBlocks), RMSE of the features divided
//                       by the dataset std (no feature bias): one scale across blocks of different units
//     codebook usage / perplexity   over every code chosen for the clips, all scales (token branch only)
//     frames_per_s      reconstruction throughput (wall clock of encode + decode)
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/repr/vae.hpp"

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <map>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::eval {

struct ClipReconstruction {
  Matrix<double> features;  // [T, 263], raw units
  std::vector<Index> codes;  // every token id chosen for the clip (all windows, all scales); empty without tokens
  double seconds = 0;        // encode + decode wall time
};

// model: an Autoencoder (encode_output / decode); norm: the normaliser the model was trained with (feature
// bias included). Windows of `window` frames are one batch; a last window shorter than the encoder's minimum
// is taken from the clip's end so that it still has enough frames, and only its new rows are kept.
template <class Model>
ClipReconstruction reconstruct_clip(const Model& model, const motion::Normalizer& norm, const Matrix<double>& features,
                                    Index window) {
  using T = typename Model::Repr::Scalar;
  const Index n = features.rows(), minf = kVaeMinFrames;
  if (n < minf) throw ShapeError("reconstruct_clip: the clip has " + std::to_string(n) + " feature frames, needs at least " + std::to_string(minf));
  if (window < minf) throw ShapeError("reconstruct_clip: window must be >= " + std::to_string(minf) + ", got " + std::to_string(window));
  require_shape("reconstruct_clip features", features.rows(), features.cols(), -1, motion::kFeatureDim);
  std::vector<Index> starts, lengths;
  for (Index s = 0; s < n; s += window) {
    const Index len = std::min(window, n - s);
    starts.push_back(len < minf ? n - minf : s);
    lengths.push_back(len < minf ? minf : len);
  }
  const Index B = static_cast<Index>(starts.size()), P = *std::max_element(lengths.begin(), lengths.end());
  Matrix<T> x = Matrix<T>::Zero(B * P, motion::kFeatureDim);
  for (Index b = 0; b < B; ++b) {
    auto rows = x.middleRows(b * P, lengths[static_cast<size_t>(b)]);
    rows = features.middleRows(starts[static_cast<size_t>(b)], lengths[static_cast<size_t>(b)]).template cast<T>();
    norm.normalize(rows);
  }
  const Padding pad(P, lengths);
  ClipReconstruction out;
  const auto t0 = std::chrono::steady_clock::now();
  const auto enc = model.encode_output(x, pad);
  const Matrix<T> y = model.decode(enc.z, pad);
  out.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if constexpr (requires { enc.quantizer.codes; })
    for (const auto& scale : enc.quantizer.codes)  // the valid block of each window only (padded slots are -1)
      for (Index b = 0; b < scale.padding.batch; ++b)
        for (Index t = 0; t < scale.padding.length(b); ++t)
          out.codes.push_back(scale.ids[static_cast<size_t>(b * scale.padding.time + t)]);
  out.features.resize(n, motion::kFeatureDim);
  for (Index b = 0; b < B; ++b) {
    const Index len = lengths[static_cast<size_t>(b)];
    Matrix<double> rows = y.middleRows(b * P, len).template cast<double>();
    norm.denormalize(rows);
    const Index from = b * window;  // this window's first new frame
    const Index keep = std::min(n - from, len);
    out.features.middleRows(from, keep) = rows.bottomRows(keep);
  }
  return out;
}

struct ReconstructionMetrics {
  Index clips = 0, frames = 0;
  double mpjpe_mm = 0, global_mpjpe_mm = 0, root_error_mm = 0;
  std::array<double, motion::kFeatureBlocks.size()> block_rmse{};  // in dataset standard deviations
  double codebook_usage = 0, perplexity = 0;  // 0 without a token branch
  Index codebook_size = 0;
  double frames_per_s = 0;
};

// Accumulates clip by clip; finish() gives the means.
class ReconstructionEvaluator {
 public:
  // stddev [1, 263]: the dataset statistics without the feature bias; codebook_size 0 without tokens.
  ReconstructionEvaluator(RowVector<double> stddev, Index codebook_size)
      : std_(std::move(stddev)), counts_(static_cast<size_t>(std::max<Index>(codebook_size, 0)), 0) {
    require_shape("ReconstructionEvaluator stddev", std_.rows(), std_.cols(), 1, motion::kFeatureDim);
    if (!(std_.array() > 0).all()) throw ShapeError("ReconstructionEvaluator: every stddev must be > 0");
  }

  void add(const Matrix<double>& truth, const ClipReconstruction& rec) {
    require_shape("ReconstructionEvaluator truth", truth.rows(), truth.cols(), -1, motion::kFeatureDim);
    require_shape("ReconstructionEvaluator reconstruction", rec.features.rows(), rec.features.cols(), truth.rows(),
                  motion::kFeatureDim);
    const Matrix<double> jt = motion::recover_from_ric(truth), jr = motion::recover_from_ric(rec.features);
    const Index n = truth.rows(), J = motion::kNumJoints;
    for (Index t = 0; t < n; ++t) {
      const Eigen::RowVector3d rt = jt.block(t, 0, 1, 3), rr = jr.block(t, 0, 1, 3);
      root_ += (rt - rr).norm();
      for (Index j = 0; j < J; ++j) {
        const Eigen::RowVector3d a = jt.block(t, 3 * j, 1, 3), b = jr.block(t, 3 * j, 1, 3);
        global_ += (a - b).norm();
        local_ += ((a - rt) - (b - rr)).norm();
      }
    }
    const Matrix<double> z = ((truth - rec.features).array().rowwise() / std_.array()).matrix();
    for (size_t k = 0; k < motion::kFeatureBlocks.size(); ++k) {
      const auto& blk = motion::kFeatureBlocks[k];
      block_sq_[k] += z.middleCols(blk.offset, blk.size).squaredNorm() / static_cast<double>(blk.size);
    }
    for (Index id : rec.codes) {
      if (id < 0 || id >= static_cast<Index>(counts_.size()))
        throw ShapeError("ReconstructionEvaluator: code id " + std::to_string(id) + " outside the codebook of " +
                         std::to_string(counts_.size()));
      ++counts_[static_cast<size_t>(id)];
    }
    seconds_ += rec.seconds;
    frames_ += n;
    ++clips_;
  }

  ReconstructionMetrics finish() const {
    ReconstructionMetrics m;
    m.clips = clips_;
    m.frames = frames_;
    if (frames_ == 0) return m;
    const double fj = static_cast<double>(frames_ * motion::kNumJoints), f = static_cast<double>(frames_);
    m.mpjpe_mm = 1000.0 * local_ / fj;
    m.global_mpjpe_mm = 1000.0 * global_ / fj;
    m.root_error_mm = 1000.0 * root_ / f;
    for (size_t k = 0; k < block_sq_.size(); ++k) m.block_rmse[k] = std::sqrt(block_sq_[k] / f);
    m.codebook_size = static_cast<Index>(counts_.size());
    double total = 0;
    Index used = 0;
    for (auto c : counts_) total += static_cast<double>(c), used += c > 0 ? 1 : 0;
    if (total > 0) {
      double h = 0;
      for (auto c : counts_)
        if (c > 0) h -= (static_cast<double>(c) / total) * std::log(static_cast<double>(c) / total);
      m.perplexity = std::exp(h);
      m.codebook_usage = static_cast<double>(used) / static_cast<double>(counts_.size());
    }
    m.frames_per_s = seconds_ > 0 ? f / seconds_ : 0;
    return m;
  }

 private:
  RowVector<double> std_;
  std::vector<long long> counts_;
  std::array<double, motion::kFeatureBlocks.size()> block_sq_{};
  double local_ = 0, global_ = 0, root_ = 0, seconds_ = 0;
  Index frames_ = 0, clips_ = 0;
};

}  // namespace fcm::eval
