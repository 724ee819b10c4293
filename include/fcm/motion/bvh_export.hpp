// Joint positions [T, 66] (the 22 SMPL joints, metres, Y up) -> a BVH skeleton with rotations solved from
// the positions, so that motion generated as joint positions opens in any animation tool.
//
// Skeleton. Joints are named as kJointNames and written depth-first (pelvis, left leg, right leg, spine ->
// neck -> head, left arm, right arm); smpl22_joint_map() reads them back. Bone lengths are the median over
// frames of |p_j - p_parent| (or frame 0's). The rest offset of a joint is its length along HumanML3D's raw
// direction (kRawOffsets), except for the children of a joint with several children (the pelvis: hips and
// spine1; spine3: neck and collars). A single rotation per frame has to carry those siblings, so their
// rest offsets must keep the motion's own relative geometry: per frame the siblings' offsets are rotated
// onto the raw-direction layout (best-fit rotation), and the rest offsets are the per-component median of
// those aligned offsets (or frame 0's), rescaled to the bone lengths. For a rigid body (a BVH-sourced
// clip at its own rate, a synthetic rig) the rest pose therefore fits every frame exactly. Leaves get a
// cosmetic End Site half their bone length beyond them along their raw direction.
//
// Rotations, per frame, joints in parent-before-child order, from the positions P and the positions P^
// reconstructed so far (P^_root = P_root; P^_j = P^_parent + G_parent o_j):
//   * a joint with several children (pelvis; spine3): G_j = the rotation that best maps the rest offsets
//     of its children onto P_c - P^_j (Kabsch / Wahba: the pelvis frame from the hips and spine, the spine3
//     frame from the collars and the neck), which also fixes their twist;
//   * a joint with one child c: G_j = between(G_parent o_c, P_c - P^_j) * G_parent, the shortest arc from
//     where the parent carries the rest bone to the observed bone: the twist is inherited from the parent,
//     so it is stable and continuous;
//   * a leaf: G_j = G_parent (identity local rotation).
// Local rotations R_j = G_parent^T G_j are written as Euler angles in the channel order (root "YXZ": yaw
// first, so a turn is one angle and the middle pitch angle stays far from +-90 deg for an upright body;
// other joints "ZXY", Bandai's order), each angle unwrapped against the previous frame and the two Euler
// solutions (a, b, c) / (a + 180, 180 - b, c + 180) chosen by the smaller change, so a character turning
// past 180 degrees keeps a continuous yaw curve. Solving against P^ (not P) keeps errors from piling up
// along a chain: each joint lands on the observed bone direction from where its parent actually is.
//
// Accuracy. The BVH reproduces every joint exactly (to the written precision) when the input's bone
// lengths are constant and the sibling geometry at the pelvis and spine3 is rigid. Otherwise the error is
// the deviation of each bone from its rest length (e.g. Bandai clips resampled 30 -> 20 fps: interpolated
// frames are up to 3.4 mm short; recovered network output varies more). `bone_translations = true` adds
// Xposition/Yposition/Zposition channels to every joint carrying its per-frame local translation (a joint's
// position channels replace its OFFSET, as in Bandai's own files and Blender's importer), which reproduces
// any input exactly at the cost of a less conventional file.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/motion/skeleton.hpp"

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <Eigen/SVD>

#include <algorithm>
#include <array>
#include <cmath>
#include <filesystem>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

enum class RestLengths { median, first_frame };

struct ExportOptions {
  double fps = kFps;
  RestLengths rest = RestLengths::median;
  bool bone_translations = false;  // position channels on every joint: exact for non-rigid input
  std::string root_order = "YXZ";  // rotation channel order of the root (any permutation of XYZ)
  std::string joint_order = "ZXY";  // ... of every other joint
  int decimals = 6;                 // written digits after the point (metres, degrees); -1: shortest exact
};

namespace detail {

inline std::array<int, 3> parse_euler_order(const std::string& order, const char* what) {
  std::array<int, 3> a{};
  bool ok = order.size() == 3;
  for (size_t k = 0; ok && k < 3; ++k) {
    const char c = order[k];
    a[k] = c == 'X' || c == 'x' ? 0 : c == 'Y' || c == 'y' ? 1 : c == 'Z' || c == 'z' ? 2 : -1;
    ok = a[k] >= 0;
  }
  ok = ok && a[0] != a[1] && a[1] != a[2] && a[0] != a[2];
  if (!ok) throw ConfigError(std::string("ExportOptions::") + what + ": expected a permutation of \"XYZ\", got \"" + order + "\"");
  return a;
}

// The rotation R minimising sum |R a_i - b_i|^2 (Kabsch; proper rotation).
inline Eigen::Matrix3d best_rotation(const std::vector<Eigen::Vector3d>& a, const std::vector<Eigen::Vector3d>& b) {
  Eigen::Matrix3d h = Eigen::Matrix3d::Zero();
  for (size_t i = 0; i < a.size(); ++i) h += a[i] * b[i].transpose();
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(h, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Eigen::Matrix3d u = svd.matrixU(), v = svd.matrixV();
  Eigen::Matrix3d d = Eigen::Matrix3d::Identity();
  if ((v * u.transpose()).determinant() < 0) d(2, 2) = -1;
  return v * d * u.transpose();
}

// The shortest-arc rotation taking direction a to direction b (identity when either is ~0; a half turn
// about an axis perpendicular to a when they are opposite).
inline Eigen::Matrix3d between_matrix(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  const double na = a.norm(), nb = b.norm();
  if (na < 1e-12 || nb < 1e-12) return Eigen::Matrix3d::Identity();
  const Eigen::Vector3d x = a / na, y = b / nb;
  Eigen::Vector3d axis = x.cross(y);
  const double s = axis.norm(), c = x.dot(y);
  if (s < 1e-12) {
    if (c > 0) return Eigen::Matrix3d::Identity();
    Eigen::Vector3d e = Eigen::Vector3d::Zero();
    int k = 0;
    x.cwiseAbs().minCoeff(&k);
    e[k] = 1;
    axis = x.cross(e).normalized();
    return 2.0 * axis * axis.transpose() - Eigen::Matrix3d::Identity();
  }
  axis /= s;
  Eigen::Matrix3d k;
  k << 0, -axis.z(), axis.y(), axis.z(), 0, -axis.x(), -axis.y(), axis.x(), 0;
  // Rodrigues with sin = s, cos = c.
  return Eigen::Matrix3d::Identity() + s * k + (1.0 - c) * k * k;
}

inline double median_of(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

inline constexpr double kPi = 3.14159265358979323846;

inline double unwrap_near(double x, double ref) { return x + 2.0 * kPi * std::round((ref - x) / (2.0 * kPi)); }

// Depth-first order of the SMPL tree with children in index order, the BVH's joint order.
inline std::array<int, kNumJoints> smpl22_depth_first() {
  std::array<int, kNumJoints> out{};
  int n = 0;
  auto visit = [&](auto& self, int j) -> void {
    out[static_cast<size_t>(n++)] = j;
    for (int c = 0; c < kNumJoints; ++c)
      if (kParents[static_cast<size_t>(c)] == j) self(self, c);
  };
  visit(visit, 0);
  return out;
}

inline Eigen::Vector3d joint_at(const Matrix<double>& m, Index t, int j) { return m.block<1, 3>(t, 3 * j).transpose(); }
inline Eigen::Vector3d raw_offset(int j) {
  const auto& r = kRawOffsets[static_cast<size_t>(j)];
  return {r[0], r[1], r[2]};
}

}  // namespace detail

// Euler angles (radians) of R = R_o0(a) R_o1(b) R_o2(c) (intrinsic, in `order`, 0 = X, 1 = Y, 2 = Z).
// With `previous`, the solution closest to it (of the two, each angle unwrapped by multiples of 2 pi);
// at gimbal lock (|cos b| < 1e-9) c keeps previous's value (0 without one).
inline Eigen::Vector3d euler_from_matrix(const Eigen::Matrix3d& r, const std::array<int, 3>& order,
                                         const Eigen::Vector3d* previous = nullptr) {
  using detail::kPi;
  const int i = order[0], j = order[1], k = order[2];
  const double s = ((j - i + 3) % 3 == 1) ? 1.0 : -1.0;  // even permutation of XYZ
  const double sb = std::clamp(s * r(i, k), -1.0, 1.0);
  const double b = std::asin(sb);
  double a, c;
  if (std::sqrt(std::max(0.0, 1.0 - sb * sb)) < 1e-9) {
    c = previous ? (*previous)[2] : 0.0;
    // M = R R_k(c)^T = R_i(a) R_j(b), and column j of R_i(a) R_j(b) is R_i(a) e_j = cos a e_j + s sin a e_k.
    const Eigen::Matrix3d m = r * detail::axis_rotation_rad(k, c).transpose();
    a = std::atan2(s * m(k, j), m(j, j));
  } else {
    a = std::atan2(-s * r(j, k), r(k, k));
    c = std::atan2(-s * r(i, j), r(i, i));
  }
  Eigen::Vector3d e1(a, b, c);
  if (!previous) return e1;
  Eigen::Vector3d e2(a + kPi, kPi - b, c + kPi);
  for (int q = 0; q < 3; ++q) {
    e1[q] = detail::unwrap_near(e1[q], (*previous)[q]);
    e2[q] = detail::unwrap_near(e2[q], (*previous)[q]);
  }
  return (e1 - *previous).cwiseAbs().sum() <= (e2 - *previous).cwiseAbs().sum() ? e1 : e2;
}

// The rest offsets [22, 3] the exporter uses (see the header comment); row 0 is zero.
inline Matrix<double> smpl22_rest_offsets(const Matrix<double>& joints, RestLengths rest = RestLengths::median) {
  using detail::joint_at;
  if (joints.cols() != 3 * kNumJoints || joints.rows() < 1)
    throw ShapeError("smpl22_rest_offsets: joints must be [T, 66] (22 joints x, y, z per frame) with T >= 1, got " + shape_of(joints));
  const Index nt = rest == RestLengths::median ? joints.rows() : 1;
  std::array<double, kNumJoints> len{};
  for (int j = 1; j < kNumJoints; ++j) {
    std::vector<double> l(static_cast<size_t>(nt));
    for (Index t = 0; t < nt; ++t)
      l[static_cast<size_t>(t)] = (joint_at(joints, t, j) - joint_at(joints, t, kParents[static_cast<size_t>(j)])).norm();
    len[static_cast<size_t>(j)] = detail::median_of(std::move(l));
  }
  Matrix<double> off = Matrix<double>::Zero(kNumJoints, 3);
  for (int j = 1; j < kNumJoints; ++j) off.row(j) = (len[static_cast<size_t>(j)] * detail::raw_offset(j)).transpose();
  for (int p = 0; p < kNumJoints; ++p) {
    std::vector<int> kids;
    for (int c = 0; c < kNumJoints; ++c)
      if (kParents[static_cast<size_t>(c)] == p) kids.push_back(c);
    if (kids.size() < 2) continue;
    std::vector<Eigen::Vector3d> q;
    for (int c : kids) q.push_back(off.row(c).transpose());
    std::vector<std::vector<double>> comp(kids.size() * 3);
    for (Index t = 0; t < nt; ++t) {
      std::vector<Eigen::Vector3d> d;
      for (int c : kids) d.push_back(joint_at(joints, t, c) - joint_at(joints, t, p));
      const Eigen::Matrix3d r = detail::best_rotation(d, q);
      for (size_t k = 0; k < kids.size(); ++k) {
        const Eigen::Vector3d a = r * d[k];
        for (int x = 0; x < 3; ++x) comp[3 * k + static_cast<size_t>(x)].push_back(a[x]);
      }
    }
    for (size_t k = 0; k < kids.size(); ++k) {
      Eigen::Vector3d v;
      for (int x = 0; x < 3; ++x) v[x] = detail::median_of(comp[3 * k + static_cast<size_t>(x)]);
      const double n = v.norm();
      const double want = len[static_cast<size_t>(kids[k])];
      off.row(kids[k]) = (n > 1e-12 ? (want / n) * v : Eigen::Vector3d(want * detail::raw_offset(kids[k]))).transpose();
    }
  }
  return off;
}

// Joints [T, 66] (metres, Y up, opt.fps) -> a BVH (joints depth-first, named as kJointNames).
inline Bvh smpl22_to_bvh(const Matrix<double>& joints, const ExportOptions& opt = {}) {
  using detail::joint_at;
  const std::string who = "smpl22_to_bvh";
  if (joints.cols() != 3 * kNumJoints || joints.rows() < 1)
    throw ShapeError(who + ": joints must be [T, 66] (22 joints x, y, z per frame) with T >= 1, got " + shape_of(joints));
  const std::ptrdiff_t bad = fcm::detail::first_nonfinite(joints.data(), joints.size());
  if (bad >= 0)
    throw ShapeError(who + ": non-finite joint coordinate at frame " + std::to_string(bad / joints.cols()) +
                                ", joint " + std::to_string((bad % joints.cols()) / 3));
  if (!(opt.fps > 0) || !std::isfinite(opt.fps))
    throw ConfigError(who + ": ExportOptions::fps must be positive, got " + std::to_string(opt.fps));
  const auto root_order = detail::parse_euler_order(opt.root_order, "root_order");
  const auto joint_order = detail::parse_euler_order(opt.joint_order, "joint_order");

  const Matrix<double> off = smpl22_rest_offsets(joints, opt.rest);
  std::array<std::vector<int>, kNumJoints> kids;
  for (int c = 1; c < kNumJoints; ++c) kids[static_cast<size_t>(kParents[static_cast<size_t>(c)])].push_back(c);

  // Skeleton, depth-first.
  const auto dfs = detail::smpl22_depth_first();
  std::array<int, kNumJoints> bvh_index{};
  for (int k = 0; k < kNumJoints; ++k) bvh_index[static_cast<size_t>(dfs[static_cast<size_t>(k)])] = k;
  Bvh bvh;
  bvh.frame_time = 1.0 / opt.fps;
  for (int k = 0; k < kNumJoints; ++k) {
    const int j = dfs[static_cast<size_t>(k)];
    BvhJoint b;
    b.name = kJointNames[static_cast<size_t>(j)];
    b.parent = j == 0 ? -1 : bvh_index[static_cast<size_t>(kParents[static_cast<size_t>(j)])];
    b.offset = off.row(j).transpose();
    const auto& order = j == 0 ? root_order : joint_order;
    if (j == 0 || opt.bone_translations)
      for (int a = 0; a < 3; ++a) b.channels.push_back(position_channel(a));
    for (int a : order) b.channels.push_back(rotation_channel(a));
    if (kids[static_cast<size_t>(j)].empty()) b.end_site = 0.5 * b.offset.norm() * detail::raw_offset(j);
    bvh.joints.push_back(std::move(b));
  }
  bvh.assign_channel_columns();
  bvh.motion.resize(joints.rows(), bvh.channel_count());

  std::array<Eigen::Matrix3d, kNumJoints> g;
  std::array<Eigen::Vector3d, kNumJoints> ph;
  std::array<Eigen::Vector3d, kNumJoints> prev{};
  std::vector<Eigen::Vector3d> from, to;
  for (Index t = 0; t < joints.rows(); ++t) {
    for (int j = 0; j < kNumJoints; ++j) {  // parents precede children in SMPL order
      const int p = kParents[static_cast<size_t>(j)];
      const BvhJoint& b = bvh.joints[static_cast<size_t>(bvh_index[static_cast<size_t>(j)])];
      Index col = b.first_channel;
      const Eigen::Matrix3d gp = p < 0 ? Eigen::Matrix3d::Identity() : g[static_cast<size_t>(p)];
      if (p < 0 || opt.bone_translations) {
        const Eigen::Vector3d local = p < 0 ? joint_at(joints, t, j)
                                            : Eigen::Vector3d(gp.transpose() * (joint_at(joints, t, j) - ph[static_cast<size_t>(p)]));
        ph[static_cast<size_t>(j)] = joint_at(joints, t, j);
        for (int a = 0; a < 3; ++a) bvh.motion(t, col++) = local[a];
      } else {
        ph[static_cast<size_t>(j)] = ph[static_cast<size_t>(p)] + gp * off.row(j).transpose();
      }
      const auto& ch = kids[static_cast<size_t>(j)];
      Eigen::Matrix3d gj;
      if (ch.empty()) {
        gj = gp;
      } else if (ch.size() == 1) {
        const int c = ch[0];
        gj = detail::between_matrix(gp * off.row(c).transpose(), joint_at(joints, t, c) - ph[static_cast<size_t>(j)]) * gp;
      } else {
        from.clear();
        to.clear();
        for (int c : ch) {
          from.push_back(off.row(c).transpose());
          to.push_back(joint_at(joints, t, c) - ph[static_cast<size_t>(j)]);
        }
        gj = detail::best_rotation(from, to);
      }
      g[static_cast<size_t>(j)] = gj;
      const Eigen::Matrix3d local = gp.transpose() * gj;
      const auto& order = j == 0 ? root_order : joint_order;
      const Eigen::Vector3d e = euler_from_matrix(local, order, t > 0 ? &prev[static_cast<size_t>(j)] : nullptr);
      prev[static_cast<size_t>(j)] = e;
      for (int a = 0; a < 3; ++a) bvh.motion(t, col++) = e[a] / detail::kDegToRad;
    }
  }
  return bvh;
}

inline std::string format_smpl22_bvh(const Matrix<double>& joints, const ExportOptions& opt = {}) {
  return format_bvh(smpl22_to_bvh(joints, opt), BvhWriteOptions{opt.decimals});
}

// Writes atomically: nothing is written when the input is rejected or the write fails.
inline void write_smpl22_bvh(const std::filesystem::path& path, const Matrix<double>& joints, const ExportOptions& opt = {}) {
  write_file_atomically(path, format_smpl22_bvh(joints, opt));
}

}  // namespace fcm::motion
