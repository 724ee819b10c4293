// What the training path and the dataset writer share: a BVH clip -> SMPL-22 joints at 20 fps -> HumanML3D
// features (train.hpp's bandai_clip_features is this with the bandai joint map), and the per-dimension
// statistics of a set of feature matrices (Mean.npy / Std.npy).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/features.hpp"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <string>

namespace fcm::inline FCM_ABI::data {

// A BVH -> HumanML3D features [T - 1, 263] (not normalised): the joint map's import at 20 fps, HumanML3D's
// processing with the clip's own first pose as the uniform skeleton (as `flowcomotion convert --to features`
// does by default; the Bandai corpus has no shared reference skeleton file).
inline Matrix<float> bvh_clip_features(const std::filesystem::path& bvh, const motion::JointMap& map) {
  const motion::ImportedMotion m = motion::read_bvh_smpl22(bvh, map);
  if (m.joints.rows() < 2) throw FormatError(bvh.string() + ": needs at least 2 frames for features");
  Matrix<double> target(motion::kNumJoints, 3);
  for (int j = 0; j < motion::kNumJoints; ++j) target.row(j) = m.joints.row(0).segment(3 * j, 3);
  return motion::joints_to_features(m.joints, target).cast<float>();
}

// Mean and standard deviation of every dimension over all frames added (how HumanML3D's Mean.npy / Std.npy
// are made), accumulated in double clip by clip.
class FeatureStatistics {
 public:
  explicit FeatureStatistics(Index dim) : sum_(RowVector<double>::Zero(dim)), sq_(RowVector<double>::Zero(dim)) {}

  void add(const Matrix<float>& frames) {
    if (frames.cols() != sum_.cols())
      throw ShapeError("FeatureStatistics::add: " + std::to_string(frames.cols()) + " columns, expected " + std::to_string(sum_.cols()));
    const Matrix<double> m = frames.cast<double>();
    sum_ += m.colwise().sum();
    sq_ += m.array().square().matrix().colwise().sum();
    n_ += static_cast<double>(m.rows());
  }

  double frames() const { return n_; }
  Index dim() const { return sum_.cols(); }

  RowVector<double> mean() const {
    if (n_ <= 0) throw ConfigError("FeatureStatistics: no frames were added");
    return sum_ / n_;
  }
  // The population std (numpy's default), not floored.
  RowVector<double> stddev() const {
    const RowVector<double> m = mean();
    RowVector<double> var = sq_ / n_ - m.array().square().matrix();
    for (Index d = 0; d < var.cols(); ++d) var(d) = std::sqrt(std::max(var(d), 0.0));
    return var;
  }

 private:
  RowVector<double> sum_, sq_;
  double n_ = 0;
};

// HumanML3D's cal_mean_variance post-processing: each feature group's std (root yaw velocity, root xz
// velocity, root height, ric positions, 6D rotations, local velocities, foot contacts) replaced by the mean
// of that group's stds (divided by 1.0 there; the training-time feat_bias is applied on load by
// motion::Normalizer::with_feature_bias). Then floored at `floor`, so a constant group cannot divide by 0.
inline RowVector<double> humanml3d_group_std(RowVector<double> stddev, double floor = 1e-3) {
  if (stddev.cols() != motion::kFeatureDim)
    throw ShapeError("humanml3d_group_std: needs the " + std::to_string(motion::kFeatureDim) + "-d layout, got " + std::to_string(stddev.cols()));
  for (const motion::FeatureBlock& b : motion::kFeatureBlocks) {
    const double m = stddev.segment(b.offset, b.size).mean();
    stddev.segment(b.offset, b.size).setConstant(m);
  }
  for (Index d = 0; d < stddev.cols(); ++d) stddev(d) = std::max(stddev(d), floor);
  return stddev;
}

}  // namespace fcm::data
