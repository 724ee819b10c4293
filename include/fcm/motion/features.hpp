// The HumanML3D 263-d motion representation, both directions, and its Mean/Std normalisation.
//
// joints_to_features is HumanML3D's process_file (motion_representation.ipynb @ 9176e8f) and
// recover_from_ric its recover_from_ric, written from shared/golden/humanml3d/README.md, whose step letters
// (A-H) the code below follows. Every HumanML3D quirk is reproduced on purpose, because the published
// statistics, evaluators and checkpoints were made with it:
//   * the IK facing uses (left hip - right hip) + (right shoulder - left shoulder) (README F.1);
//   * r_rot[0] is the identity whatever the facing of frame 0 (F.4), so row 0 of dim 0 is a jump;
//   * dim 0 is HALF the yaw change per frame (asin of the y component of r_rot[t+1] r_rot[t]^-1), and
//     recovery uses it as the half-angle of the yaw quaternion;
//   * the root velocity (dims 1:3) is in the facing frame of t+1, the joint velocities (193:259) of t;
//   * the collars' first bone is relative to the root rotation, not to spine3 (F.5, issue #119).
// Everything is computed in double, whatever the scalar of the caller (the original ran in float32; the
// golden data agrees with this double port to 1.8e-5, README "Tolerances").
//
// Layouts: joints are [T, 66] (row = frame, joint-major x, y, z); a skeleton pose is [22, 3]; quaternion
// tracks are [T, 22*4] (w, x, y, z per joint); 6D tracks [T, 22*6].
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/motion/quaternion.hpp"
#include "fcm/motion/skeleton.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <filesystem>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

// ---------------------------------------------------------------------------------------------------------
// The 263 dims (J = 22). Every row t describes frame t of a clip of T frames; the last frame has no row.
// ---------------------------------------------------------------------------------------------------------
struct FeatureBlock {
  const char* name;
  Index offset;
  Index size;
};

inline constexpr Index kRootYawVelOffset = 0;    // 1: asin(rvel.y) = half the per-frame yaw change (rad)
inline constexpr Index kRootYawVelSize = 1;
inline constexpr Index kRootVelOffset = 1;       // 2: root velocity x, z in the facing frame of t+1 (m/frame)
inline constexpr Index kRootVelSize = 2;
inline constexpr Index kRootHeightOffset = 3;    // 1: root y (m above the clip's lowest joint)
inline constexpr Index kRootHeightSize = 1;
inline constexpr Index kRicOffset = 4;           // 63: joints 1..21, root-relative xz, absolute y, facing +Z
inline constexpr Index kRicSize = 3 * (kNumJoints - 1);
inline constexpr Index kRot6dOffset = 67;        // 126: 6D local rotations of joints 1..21
inline constexpr Index kRot6dSize = 6 * (kNumJoints - 1);
inline constexpr Index kLocalVelOffset = 193;    // 66: velocities of joints 0..21 in the facing frame of t
inline constexpr Index kLocalVelSize = 3 * kNumJoints;
inline constexpr Index kContactsOffset = 259;    // 4: contacts of joints 7, 10, 8, 11 (0 or 1)
inline constexpr Index kContactsSize = 4;
inline constexpr Index kFeatureDim = 263;
inline constexpr Index kJointsDim = 3 * kNumJoints;  // 66 columns of a joints matrix

inline constexpr std::array<FeatureBlock, 7> kFeatureBlocks = {{
    {"root_yaw_velocity", kRootYawVelOffset, kRootYawVelSize},
    {"root_velocity_xz", kRootVelOffset, kRootVelSize},
    {"root_height", kRootHeightOffset, kRootHeightSize},
    {"ric_positions", kRicOffset, kRicSize},
    {"rot_6d", kRot6dOffset, kRot6dSize},
    {"local_velocity", kLocalVelOffset, kLocalVelSize},
    {"foot_contacts", kContactsOffset, kContactsSize},
}};
static_assert(kContactsOffset + kContactsSize == kFeatureDim);
static_assert(kRootHeightOffset + 1 == kRicOffset && kRicOffset + kRicSize == kRot6dOffset &&
              kRot6dOffset + kRot6dSize == kLocalVelOffset && kLocalVelOffset + kLocalVelSize == kContactsOffset);

// Every intermediate of the procedure, in double, named after the golden debug_*.npy arrays.
struct MotionFeatures {
  Matrix<double> features;                       // [T-1, 263]
  Matrix<double> contacts;                       // [T-1, 4]   (= features' last 4 dims)
  double scale = 1.0;                            // step A: target leg length / source leg length
  double floor_height = 0.0;                     // step B: the subtracted minimum y
  Matrix<double> uniform_src_offsets;            // [22, 3]    A.1 offsets of the input's frame 0
  Matrix<double> uniform_quat_params;            // [T, 88]    IK of the input, unsmoothed (what A's IK sees)
  Matrix<double> uniform_positions;              // [T, 66]    U, after A
  Matrix<double> floor_centred_positions;        // [T, 66]    after B and C
  Vec3<double> forward_init = Vec3<double>::Zero();  //        D: facing of frame 0
  Quat<double> root_quat_init;                   //            D: q_init
  Matrix<double> global_positions;               // [T, 66]    G
  Matrix<double> forward_raw;                    // [T, 3]     F.2 f (quirky hip sign), before smoothing
  Matrix<double> forward_smoothed_unnormalised;  // [T, 3]     F.3 Gaussian output
  Matrix<double> quat_params;                    // [T, 88]    F.5, [:, 0:4] = r_rot
  Matrix<double> r_rot;                          // [T, 4]     row 0 the identity
  Matrix<double> cont6d_params;                  // [T, 132]   F.6, every joint incl. the root
  Matrix<double> ric_positions;                  // [T, 66]    G (all T frames)
};

namespace repr_detail {

inline Vec3<double> joint(const Matrix<double>& m, Index t, int j) {
  return Vec3<double>(m(t, 3 * j), m(t, 3 * j + 1), m(t, 3 * j + 2));
}
inline void set_joint(Matrix<double>& m, Index t, int j, const Vec3<double>& v) {
  m(t, 3 * j) = v.x();
  m(t, 3 * j + 1) = v.y();
  m(t, 3 * j + 2) = v.z();
}
inline Vec3<double> raw_offset(int j) {
  const auto& r = kRawOffsets[static_cast<size_t>(j)];
  return Vec3<double>(r[0], r[1], r[2]);
}
inline void set_quat(Matrix<double>& m, Index t, int j, const Quat<double>& q) {
  m(t, 4 * j) = q.w;
  m(t, 4 * j + 1) = q.x;
  m(t, 4 * j + 2) = q.y;
  m(t, 4 * j + 3) = q.z;
}
inline Quat<double> get_quat(const Matrix<double>& m, Index t, int j) {
  return Quat<double>(m(t, 4 * j), m(t, 4 * j + 1), m(t, 4 * j + 2), m(t, 4 * j + 3));
}

inline void require_finite(const std::string& what, const Matrix<double>& m) {
  for (Index r = 0; r < m.rows(); ++r)
    for (Index c = 0; c < m.cols(); ++c)
      if (!std::isfinite(m(r, c)))
        throw ShapeError(what + ": value at [" + std::to_string(r) + ", " + std::to_string(c) +
                                    "] is not finite");
}

inline void check_joints(const std::string& who, const Matrix<double>& joints, Index min_frames) {
  if (joints.cols() != kJointsDim || joints.rows() < min_frames)
    throw ShapeError(who + ": joints must be [T, 66] (22 joints x, y, z per frame) with T >= " +
                     std::to_string(min_frames) + ", got " + shape_of(joints));
}

inline void check_pose(const std::string& who, const Matrix<double>& pose) {
  if (pose.rows() != kNumJoints || pose.cols() != 3)
    throw ShapeError(who + ": a skeleton pose must be [22, 3], got " + shape_of(pose));
}

}  // namespace repr_detail

// A.1: off[0] = 0, off[i] = |p[i] - p[parent(i)]| * raw[i] for a pose [22, 3] -> [22, 3].
inline Matrix<double> skeleton_offsets(const Matrix<double>& pose) {
  repr_detail::check_pose("skeleton_offsets", pose);
  Matrix<double> off = Matrix<double>::Zero(kNumJoints, 3);
  for (int j = 1; j < kNumJoints; ++j) {
    const double len = (pose.row(j) - pose.row(kParents[static_cast<size_t>(j)])).norm();
    off.row(j) = len * repr_detail::raw_offset(j).transpose();
  }
  return off;
}

// A.2: thigh + shin, as HumanML3D measures it (max |component| of two axis-aligned offsets).
inline double leg_length(const Matrix<double>& offsets) {
  return offsets.row(kLegJoint1).cwiseAbs().maxCoeff() + offsets.row(kLegJoint2).cwiseAbs().maxCoeff();
}

// A.3 in closed form: HumanML3D's IK followed by FK with the target offsets keeps every bone direction, so
// the root is scaled by the leg-length ratio and each bone re-laid with the target length along its own
// direction. joints [T, 66], target_offsets [22, 3] -> [T, 66].
inline Matrix<double> uniform_skeleton(const Matrix<double>& joints, const Matrix<double>& target_offsets,
                                       double* scale_out = nullptr) {
  repr_detail::check_joints("uniform_skeleton", joints, 1);
  if (target_offsets.rows() != kNumJoints || target_offsets.cols() != 3)
    throw ShapeError("uniform_skeleton: target offsets must be [22, 3], got " + shape_of(target_offsets));
  Matrix<double> pose0(kNumJoints, 3);
  for (int j = 0; j < kNumJoints; ++j) pose0.row(j) = repr_detail::joint(joints, 0, j).transpose();
  const double scale = leg_length(target_offsets) / leg_length(skeleton_offsets(pose0));
  if (scale_out) *scale_out = scale;
  std::array<double, kNumJoints> len{};
  for (int j = 0; j < kNumJoints; ++j) len[static_cast<size_t>(j)] = target_offsets.row(j).norm();
  Matrix<double> u(joints.rows(), kJointsDim);
  for (Index t = 0; t < joints.rows(); ++t) {
    repr_detail::set_joint(u, t, 0, scale * repr_detail::joint(joints, t, 0));
    for (const KinematicChain& ch : kKinematicChains)
      for (int k = 1; k < ch.size; ++k) {
        const int a = ch[k - 1], b = ch[k];
        const Vec3<double> dir = (repr_detail::joint(joints, t, b) - repr_detail::joint(joints, t, a)).normalized();
        repr_detail::set_joint(u, t, b, repr_detail::joint(u, t, a) + len[static_cast<size_t>(b)] * dir);
      }
  }
  return u;
}

// scipy.ndimage.gaussian_filter1d(x, sigma, axis=0, mode='nearest', truncate) on every column of x [T, C]:
// normalised weights exp(-k^2 / (2 sigma^2)) for |k| <= int(truncate * sigma + 0.5), edges replicated (also
// when T is shorter than the kernel).
inline Matrix<double> gaussian_filter_nearest(const Matrix<double>& x, double sigma, double truncate = 4.0) {
  if (!(sigma > 0)) throw ConfigError("gaussian_filter_nearest: sigma must be > 0");
  const Index radius = static_cast<Index>(truncate * sigma + 0.5);
  std::vector<double> w(static_cast<size_t>(2 * radius + 1));
  double sum = 0;
  for (Index k = -radius; k <= radius; ++k) sum += w[static_cast<size_t>(k + radius)] = std::exp(-0.5 * double(k * k) / (sigma * sigma));
  for (double& v : w) v /= sum;
  const Index n = x.rows();
  Matrix<double> y = Matrix<double>::Zero(n, x.cols());
  for (Index t = 0; t < n; ++t)
    for (Index k = -radius; k <= radius; ++k)
      y.row(t) += w[static_cast<size_t>(k + radius)] * x.row(std::clamp<Index>(t + k, 0, n - 1));
  return y;
}

struct IkStages {
  Matrix<double> forward_raw;                    // [T, 3]
  Matrix<double> forward_smoothed_unnormalised;  // [T, 3] (= forward_raw without smoothing)
};

// HumanML3D's Skeleton.inverse_kinematics_np (README F.1-F.5) on joints [T, 66] -> quaternions [T, 88]:
// [:, 0] is the root rotation r_rot = between(facing, +Z) with row 0 forced to the identity, and joint c_k
// of a chain stores R^-1 * between(raw[c_k], bone c_{k-1} -> c_k), R the accumulated rotation of the chain
// (starting at r_rot for every chain).
inline Matrix<double> inverse_kinematics(const Matrix<double>& joints, bool smooth_forward,
                                         IkStages* stages = nullptr) {
  repr_detail::check_joints("inverse_kinematics", joints, 1);
  const Index n = joints.rows();
  // The original unpacks face_joint_indx = (2, 1, 17, 16) as (l_hip, r_hip, sdr_r, sdr_l): its "right hip
  // minus left hip" is joint 1 - joint 2. Kept on purpose (README F.1).
  const int l_hip = kFaceJoints[0], r_hip = kFaceJoints[1], sdr_r = kFaceJoints[2], sdr_l = kFaceJoints[3];
  const Vec3<double> up(0, 1, 0), zp(0, 0, 1);
  Matrix<double> f(n, 3);
  for (Index t = 0; t < n; ++t) {
    const Vec3<double> across = ((repr_detail::joint(joints, t, r_hip) - repr_detail::joint(joints, t, l_hip)) +
                                 (repr_detail::joint(joints, t, sdr_r) - repr_detail::joint(joints, t, sdr_l)))
                                    .normalized();
    f.row(t) = up.cross(across).transpose();
  }
  Matrix<double> fs = smooth_forward ? gaussian_filter_nearest(f, 20.0) : f;
  if (stages) {
    stages->forward_raw = f;
    stages->forward_smoothed_unnormalised = fs;
  }
  Matrix<double> q(n, 4 * kNumJoints);
  for (Index t = 0; t < n; ++t) {
    const Quat<double> root = t == 0 ? Quat<double>::identity() : between<double>(fs.row(t).transpose().normalized(), zp);
    repr_detail::set_quat(q, t, 0, root);
    for (const KinematicChain& ch : kKinematicChains) {
      Quat<double> r = root;
      for (int k = 1; k < ch.size; ++k) {
        const Vec3<double> bone = (repr_detail::joint(joints, t, ch[k]) - repr_detail::joint(joints, t, ch[k - 1])).normalized();
        const Quat<double> g = between<double>(repr_detail::raw_offset(ch[k]), bone);
        const Quat<double> local = conjugate(r) * g;
        repr_detail::set_quat(q, t, ch[k], local);
        r = r * local;
      }
    }
  }
  return q;
}

// process_file(joints, feet_thre): joints [T, 66] (T >= 2; metres, Y up, 20 fps), target_skeleton [22, 3]
// (the pose whose bone lengths are imposed; HumanML3D uses frame 0 of clip 000021) -> every stage.
// Throws ShapeError when the result is not finite (a zero-length bone, or hips and shoulders
// that cancel, make HumanML3D's procedure undefined).
inline MotionFeatures process_motion(const Matrix<double>& joints, const Matrix<double>& target_skeleton,
                                     double feet_thre = kFeetThreshold) {
  repr_detail::check_joints("joints_to_features", joints, 2);
  repr_detail::check_pose("joints_to_features target_skeleton", target_skeleton);
  repr_detail::require_finite("joints_to_features joints", joints);
  repr_detail::require_finite("joints_to_features target_skeleton", target_skeleton);
  using repr_detail::joint;
  using repr_detail::set_joint;
  const Index n = joints.rows();
  MotionFeatures out;

  // A. uniform_skeleton
  {
    Matrix<double> pose0(kNumJoints, 3);
    for (int j = 0; j < kNumJoints; ++j) pose0.row(j) = joint(joints, 0, j).transpose();
    out.uniform_src_offsets = skeleton_offsets(pose0);
  }
  out.uniform_quat_params = inverse_kinematics(joints, false);
  out.uniform_positions = uniform_skeleton(joints, skeleton_offsets(target_skeleton), &out.scale);

  // B. floor, C. XZ centring on the frame-0 root
  Matrix<double> p = out.uniform_positions;
  double floor = p(0, 1);
  for (Index t = 0; t < n; ++t)
    for (int j = 0; j < kNumJoints; ++j) floor = std::min(floor, p(t, 3 * j + 1));
  out.floor_height = floor;
  const double cx = p(0, 0), cz = p(0, 2);
  for (Index t = 0; t < n; ++t)
    for (int j = 0; j < kNumJoints; ++j) {
      p(t, 3 * j) -= cx;
      p(t, 3 * j + 1) -= floor;
      p(t, 3 * j + 2) -= cz;
    }
  out.floor_centred_positions = p;

  // D. face +Z at frame 0 (hips read the right way round here, unlike the IK)
  const Vec3<double> up(0, 1, 0), zp(0, 0, 1);
  {
    const Vec3<double> across = ((joint(p, 0, kFaceJoints[0]) - joint(p, 0, kFaceJoints[1])) +
                                 (joint(p, 0, kFaceJoints[2]) - joint(p, 0, kFaceJoints[3])))
                                    .normalized();
    out.forward_init = up.cross(across).normalized();
    out.root_quat_init = between<double>(out.forward_init, zp);
  }
  Matrix<double>& g = out.global_positions;
  g.resize(n, kJointsDim);
  for (Index t = 0; t < n; ++t)
    for (int j = 0; j < kNumJoints; ++j) set_joint(g, t, j, rotate(out.root_quat_init, joint(p, t, j)));

  // E. foot contacts: squared displacement below the threshold, no height test
  const std::array<int, 4> feet = {kFootLeft[0], kFootLeft[1], kFootRight[0], kFootRight[1]};
  out.contacts.resize(n - 1, 4);
  for (Index t = 0; t + 1 < n; ++t)
    for (int k = 0; k < 4; ++k)
      out.contacts(t, k) = (joint(g, t + 1, feet[static_cast<size_t>(k)]) - joint(g, t, feet[static_cast<size_t>(k)])).squaredNorm() < feet_thre ? 1.0 : 0.0;

  // F. IK with the smoothed facing
  IkStages ik;
  out.quat_params = inverse_kinematics(g, true, &ik);
  out.forward_raw = std::move(ik.forward_raw);
  out.forward_smoothed_unnormalised = std::move(ik.forward_smoothed_unnormalised);
  out.r_rot = out.quat_params.leftCols(4);
  out.cont6d_params.resize(n, 6 * kNumJoints);
  for (Index t = 0; t < n; ++t)
    for (int j = 0; j < kNumJoints; ++j)
      out.cont6d_params.row(t).segment(6 * j, 6) = to_cont6d(repr_detail::get_quat(out.quat_params, t, j)).transpose();

  // G. rotation-invariant positions
  out.ric_positions.resize(n, kJointsDim);
  for (Index t = 0; t < n; ++t) {
    const Quat<double> r = repr_detail::get_quat(out.quat_params, t, 0);
    const Vec3<double> root_xz(g(t, 0), 0.0, g(t, 2));
    for (int j = 0; j < kNumJoints; ++j) set_joint(out.ric_positions, t, j, rotate(r, joint(g, t, j) - root_xz));
  }

  // H. assemble
  Matrix<double>& x = out.features;
  x.resize(n - 1, kFeatureDim);
  for (Index t = 0; t + 1 < n; ++t) {
    const Quat<double> r0 = repr_detail::get_quat(out.quat_params, t, 0), r1 = repr_detail::get_quat(out.quat_params, t + 1, 0);
    const Quat<double> rvel = r1 * conjugate(r0);
    // Clamped only against rounding past +-1 (the original would give NaN there); no effect otherwise.
    x(t, kRootYawVelOffset) = std::asin(std::clamp(rvel.y, -1.0, 1.0));
    const Vec3<double> vel = rotate(r1, joint(g, t + 1, 0) - joint(g, t, 0));
    x(t, kRootVelOffset) = vel.x();
    x(t, kRootVelOffset + 1) = vel.z();
    x(t, kRootHeightOffset) = out.ric_positions(t, 1);
    x.row(t).segment(kRicOffset, kRicSize) = out.ric_positions.row(t).segment(3, kRicSize);
    x.row(t).segment(kRot6dOffset, kRot6dSize) = out.cont6d_params.row(t).segment(6, kRot6dSize);
    for (int j = 0; j < kNumJoints; ++j)
      x.row(t).segment(kLocalVelOffset + 3 * j, 3) = rotate(r0, joint(g, t + 1, j) - joint(g, t, j)).transpose();
    x.row(t).segment(kContactsOffset, kContactsSize) = out.contacts.row(t);
  }
  for (Index t = 0; t < x.rows(); ++t)
    for (Index d = 0; d < x.cols(); ++d)
      if (!std::isfinite(x(t, d)))
        throw ShapeError("joints_to_features: feature [" + std::to_string(t) + ", " + std::to_string(d) +
                                    "] is not finite: a zero-length bone, a facing exactly along -Z, or hip and "
                                    "shoulder vectors that cancel make HumanML3D's procedure undefined");
  return out;
}

// joints [T, 66] (T >= 2), target_skeleton [22, 3] -> features [T-1, 263], not normalised.
template <class T>
Matrix<T> joints_to_features(const Matrix<T>& joints, const Matrix<T>& target_skeleton,
                             double feet_thre = kFeetThreshold) {
  return process_motion(joints.template cast<double>(), target_skeleton.template cast<double>(), feet_thre)
      .features.template cast<T>();
}

// features [N, 263] (one clip, not normalised) -> joints [N, 66] (README "recover_from_ric"): yaw q[t] from
// the cumulative half-angles of dim 0 (q[0] the identity), the root xz by integrating dims 1:3 rotated by
// q[t]^-1, y from dim 3, joints 1..21 from the ric block rotated by q[t]^-1 plus the root xz.
template <class T>
Matrix<T> recover_from_ric(const Matrix<T>& features) {
  if (features.cols() != kFeatureDim)
    throw ShapeError("recover_from_ric: features must be [N, 263], got " + shape_of(features));
  const Index n = features.rows();
  const Matrix<double> x = features.template cast<double>();
  Matrix<double> out(n, kJointsDim);
  double theta = 0;
  Vec3<double> root = Vec3<double>::Zero();
  for (Index t = 0; t < n; ++t) {
    if (t > 0) theta += x(t - 1, kRootYawVelOffset);
    const Quat<double> qinv = conjugate(Quat<double>(std::cos(theta), 0.0, std::sin(theta), 0.0));
    if (t > 0) root += rotate(qinv, Vec3<double>(x(t - 1, kRootVelOffset), 0.0, x(t - 1, kRootVelOffset + 1)));
    repr_detail::set_joint(out, t, 0, Vec3<double>(root.x(), x(t, kRootHeightOffset), root.z()));
    for (int j = 1; j < kNumJoints; ++j) {
      const Vec3<double> local = x.row(t).segment(kRicOffset + 3 * (j - 1), 3).transpose();
      repr_detail::set_joint(out, t, j, rotate(qinv, local) + Vec3<double>(root.x(), 0.0, root.z()));
    }
  }
  return out.template cast<T>();
}

// ---------------------------------------------------------------------------------------------------------
// Normalisation by HumanML3D's Mean.npy / Std.npy: x_norm = (x - mean) / std per dim. The one normaliser of
// the library: the representation owns it, the data pipelines (fcm::data::Batcher) use it.
//
// The statistics are kept in double and every map computes in double whatever the caller's scalar, so a
// float and a double caller see the same numbers up to the final rounding (Mean.npy / Std.npy are float32
// and so are exact in double).
// ---------------------------------------------------------------------------------------------------------
class Normalizer {
 public:
  // mean, stddev [1, D], D > 0; every mean finite, every stddev finite and > 0. `source` names the
  // statistics in messages.
  Normalizer(RowVector<double> mean, RowVector<double> stddev, const std::string& source = "Normalizer")
      : mean_(std::move(mean)), std_(std::move(stddev)) {
    if (mean_.cols() != std_.cols() || mean_.cols() == 0)
      throw ShapeError(source + ": mean has " + std::to_string(mean_.cols()) + " dims and std " +
                       std::to_string(std_.cols()) + " (expected the same, non-zero)");
    for (Index d = 0; d < std_.cols(); ++d) {
      if (!std::isfinite(mean_(d)))
        throw ShapeError(source + ": mean[" + std::to_string(d) + "] = " + std::to_string(mean_(d)) +
                                    "; every mean must be finite");
      if (!(std_(d) > 0.0) || !std::isfinite(std_(d)))
        throw ShapeError(source + ": std[" + std::to_string(d) + "] = " + std::to_string(std_(d)) +
                                    "; every std must be finite and > 0");
    }
  }

  // Mean.npy and Std.npy, each of shape (D,) or (1, D), float32 or float64, with D == dim (dim < 0 accepts
  // any D, the same in both files). Bad contents throw FormatError naming the file (and the index).
  static Normalizer load(const std::filesystem::path& mean_npy, const std::filesystem::path& std_npy,
                         Index dim = kFeatureDim) {
    const RowVector<double> m = read(mean_npy, dim), s = read(std_npy, dim);  // load_npy rejects NaN / inf
    if (m.cols() != s.cols())
      throw FormatError("statistics '" + mean_npy.string() + "', '" + std_npy.string() + "': the mean has " +
                        std::to_string(m.cols()) + " values and the std " + std::to_string(s.cols()) +
                        ", expected the same number");
    for (Index d = 0; d < s.cols(); ++d)
      if (!(s(d) > 0.0))
        throw FormatError("npy file '" + std_npy.string() + "': std[" + std::to_string(d) + "] = " +
                          std::to_string(s(d)) + ", every std must be > 0 (normalising would divide by it)");
    return Normalizer(m, s, "statistics '" + mean_npy.string() + "', '" + std_npy.string() + "'");
  }

  // T2M / MoMask training divide the std of the root (dims 0:4) and of the foot contacts (259:263) by
  // feat_bias (5 there) so that those dims weigh more. A copy, so the bias is applied exactly once (the
  // original divides in place once per constructed dataset); in double, where the original used float32.
  Normalizer with_feature_bias(double feat_bias) const {
    if (dim() != kFeatureDim)
      throw ShapeError("Normalizer::with_feature_bias: needs the " + std::to_string(kFeatureDim) + "-d layout, got " +
                       std::to_string(dim()) + " dims");
    if (!(feat_bias > 0.0) || !std::isfinite(feat_bias))
      throw ConfigError("Normalizer::with_feature_bias: feat_bias = " + std::to_string(feat_bias) +
                                  ", expected a finite value > 0");
    Normalizer n = *this;
    n.std_.segment(kRootYawVelOffset, kRicOffset - kRootYawVelOffset) /= feat_bias;
    n.std_.segment(kContactsOffset, kContactsSize) /= feat_bias;
    return n;
  }

  Index dim() const { return mean_.cols(); }
  const RowVector<double>& mean() const { return mean_; }
  const RowVector<double>& stddev() const { return std_; }

  // In place, on a matrix or a writable block [N, D]: x <- (x - mean) / std.
  template <class Derived>
  void normalize(Eigen::MatrixBase<Derived>& x) const {
    check("Normalizer::normalize: x", x);
    x.derived() = ((x.template cast<double>().rowwise() - mean_).array().rowwise() / std_.array())
                      .matrix()
                      .template cast<typename Derived::Scalar>();
  }
  // In place: x <- x * std + mean.
  template <class Derived>
  void denormalize(Eigen::MatrixBase<Derived>& x) const {
    check("Normalizer::denormalize: x", x);
    x.derived() = ((x.template cast<double>().array().rowwise() * std_.array()).matrix().rowwise() + mean_)
                      .template cast<typename Derived::Scalar>();
  }
  // Copying forms of the two above (the same numbers), for any expression [N, D].
  template <class Derived>
  Matrix<typename Derived::Scalar> normalized(const Eigen::MatrixBase<Derived>& x) const {
    Matrix<typename Derived::Scalar> y = x;
    normalize(y);
    return y;
  }
  template <class Derived>
  Matrix<typename Derived::Scalar> denormalized(const Eigen::MatrixBase<Derived>& x) const {
    Matrix<typename Derived::Scalar> y = x;
    denormalize(y);
    return y;
  }
  // Gradient through denormalize: dL/dx_norm = dL/dx * std (what an FK loss on predicted normalised
  // features needs). dy [N, D] -> [N, D].
  template <class Derived>
  Matrix<typename Derived::Scalar> denormalize_backward(const Eigen::MatrixBase<Derived>& dy) const {
    check("Normalizer::denormalize_backward: dy", dy);
    return (dy.template cast<double>().array().rowwise() * std_.array()).matrix().template cast<typename Derived::Scalar>();
  }

 private:
  template <class Derived>
  void check(const std::string& what, const Eigen::MatrixBase<Derived>& x) const {
    require_shape(what, x.rows(), x.cols(), -1, dim());
  }
  // One file: (D,) or (1, D), D > 0 and D == dim unless dim < 0.
  static RowVector<double> read(const std::filesystem::path& path, Index dim) {
    const NpyArray<double> a = load_npy<double>(path);
    const bool row = a.shape.size() == 1 || (a.shape.size() == 2 && a.shape[0] == 1);
    const Index n = row ? a.shape.back() : -1;
    if (!row || n < 1 || (dim >= 0 && n != dim)) {
      const std::string d = dim >= 0 ? std::to_string(dim) : std::string("D");
      throw FormatError("npy file '" + path.string() + "': shape " + fcm::detail::dims_string(a.shape) + ", expected [" +
                        d + "] or [1, " + d + "] (one value per feature dim" + (dim < 0 ? ", D > 0)" : ")"));
    }
    RowVector<double> v(n);
    std::copy(a.data.begin(), a.data.end(), v.data());
    return v;
  }
  RowVector<double> mean_, std_;
};

}  // namespace fcm::motion
