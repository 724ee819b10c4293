// Part editing (issue 14, docs/control.md "Editing part of a motion"): which joints an edit regenerates, and
// how the regenerated joints are put onto the user's motion.
//
// The pelvis (the root and its path) is never edited: the edited joints are regenerated relative to it. Each
// edited joint keeps the length of its bone in the user's motion and takes the bone's direction from the
// generated motion, turned into the user's facing at that frame (so a model motion of other proportions,
// facing elsewhere, fits the user's skeleton); a joint that is not edited but hangs from an edited one keeps
// its own bone as the user has it; every other joint, and every frame outside the edit, is the user's, bit
// for bit. At the ends of the edit the bone directions turn from the user's to the generated ones over
// `blend_frames` (a raised cosine), inside the edit, so the first and last edited frames are close to the user's.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/facing.hpp"
#include "fcm/motion/skeleton.hpp"

#include <Eigen/Core>

#include <algorithm>
#include <array>
#include <cctype>
#include <charconv>
#include <cmath>
#include <numbers>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

using JointMask = std::array<bool, kNumJoints>;

namespace edit_detail {

struct NamedSet {
  const char* name;
  std::array<int, 13> joints;  // -1 pads
};
// The named sets (SMPL-22 indices, skeleton.hpp): the pelvis is in none of them.
inline constexpr std::array<NamedSet, 8> kJointSets = {{
    {"upper", {3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21}},
    {"lower", {1, 2, 4, 5, 7, 8, 10, 11, -1, -1, -1, -1, -1}},
    {"arms", {13, 14, 16, 17, 18, 19, 20, 21, -1, -1, -1, -1, -1}},
    {"left_arm", {13, 16, 18, 20, -1, -1, -1, -1, -1, -1, -1, -1, -1}},
    {"right_arm", {14, 17, 19, 21, -1, -1, -1, -1, -1, -1, -1, -1, -1}},
    {"left_leg", {1, 4, 7, 10, -1, -1, -1, -1, -1, -1, -1, -1, -1}},
    {"right_leg", {2, 5, 8, 11, -1, -1, -1, -1, -1, -1, -1, -1, -1}},
    {"head", {12, 15, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1}},
}};

inline std::string trimmed(std::string_view s) {
  while (!s.empty() && std::isspace(static_cast<unsigned char>(s.front()))) s.remove_prefix(1);
  while (!s.empty() && std::isspace(static_cast<unsigned char>(s.back()))) s.remove_suffix(1);
  return std::string(s);
}

}  // namespace edit_detail

// "upper", "lower", "arms", "left_arm", "right_arm", "left_leg", "right_leg", "head", SMPL-22 joint names
// ("left_elbow") or indices (1-21), comma-separated, in any mix: the joints an edit regenerates. The pelvis
// (0) cannot be edited; an unknown word is an error that lists the accepted ones.
inline JointMask parse_joint_set(std::string_view spec) {
  JointMask mask{};
  std::string names;
  for (const auto& s : edit_detail::kJointSets) names += std::string(names.empty() ? "" : ", ") + s.name;
  for (int j = 1; j < kNumJoints; ++j) names += std::string(", ") + kJointNames[static_cast<size_t>(j)];
  size_t start = 0;
  bool any = false;
  while (start <= spec.size()) {
    const size_t comma = std::min(spec.find(',', start), spec.size());
    const std::string word = edit_detail::trimmed(spec.substr(start, comma - start));
    start = comma + 1;
    if (word.empty()) continue;
    any = true;
    bool known = false;
    for (const auto& s : edit_detail::kJointSets)
      if (word == s.name) {
        for (int j : s.joints)
          if (j >= 0) mask[static_cast<size_t>(j)] = true;
        known = true;
      }
    for (int j = 0; j < kNumJoints; ++j)
      if (word == kJointNames[static_cast<size_t>(j)]) {
        if (j == 0) throw ConfigError("joint set '" + std::string(spec) + "': the pelvis cannot be edited (the motion's root)");
        mask[static_cast<size_t>(j)] = known = true;
      }
    int index = -1;
    const auto [end, ec] = std::from_chars(word.data(), word.data() + word.size(), index);
    if (!known && ec == std::errc() && end == word.data() + word.size()) {
      if (index < 1 || index >= kNumJoints)
        throw ConfigError("joint set '" + std::string(spec) + "': joint index " + word + " outside 1-21 (0, the pelvis, cannot be edited)");
      mask[static_cast<size_t>(index)] = known = true;
    }
    if (!known) throw ConfigError("joint set '" + std::string(spec) + "': unknown joint or set '" + word + "' (expected " + names + ")");
  }
  if (!any) throw ConfigError("joint set '" + std::string(spec) + "' names no joint (expected e.g. upper, lower or left_arm)");
  return mask;
}

// original [T, 66] (the user's motion) with frames [first, last] of the joints in `edited` taken from
// generated [T, 66] (same timing, any place and facing), as the header says. Returns [T, 66].
inline Matrix<double> transfer_joints(const Matrix<double>& original, const Matrix<double>& generated, Index first, Index last,
                                      const JointMask& edited, Index blend_frames = 8) {
  const Index T = original.rows();
  if (original.cols() != 3 * kNumJoints || generated.cols() != 3 * kNumJoints || generated.rows() != T)
    throw ShapeError("transfer_joints: original and generated must be joints [T, 66] of the same T, got " + shape_of(original) +
                     " and " + shape_of(generated));
  if (first < 0 || last < first || last >= T)
    throw ConfigError("transfer_joints: the edit [" + std::to_string(first) + ", " + std::to_string(last) +
                      "] is not inside the motion's frames [0, " + std::to_string(T - 1) + "]");
  if (edited[0]) throw ConfigError("transfer_joints: the pelvis (joint 0) cannot be edited");
  if (blend_frames < 0) throw ConfigError("transfer_joints: blend_frames must be >= 0, got " + std::to_string(blend_frames));
  using V = Eigen::Vector3d;
  const auto at = [](const Matrix<double>& m, Index t, int j) { return V(m(t, 3 * j), m(t, 3 * j + 1), m(t, 3 * j + 2)); };
  const auto ramp = [&](Index n) {  // n frames from an end of the edit: 0 at the end itself
    if (blend_frames == 0) return 1.0;
    const double x = std::min(1.0, static_cast<double>(n + 1) / static_cast<double>(blend_frames + 1));
    return 0.5 - 0.5 * std::cos(std::numbers::pi * x);
  };
  Matrix<double> out = original;
  for (Index t = first; t <= last; ++t) {
    const double w = std::min(ramp(t - first), ramp(last - t));
    const double yaw = facing_yaw(original, t) - facing_yaw(generated, t);
    const double c = std::cos(yaw), s = std::sin(yaw);
    std::array<bool, kNumJoints> moved{};
    for (int j = 1; j < kNumJoints; ++j) {
      const int p = kParents[static_cast<size_t>(j)];
      const V own = at(original, t, j) - at(original, t, p);
      if (edited[static_cast<size_t>(j)]) {
        const double length = own.norm();
        const V g = at(generated, t, j) - at(generated, t, p);
        V dir(c * g.x() + s * g.z(), g.y(), -s * g.x() + c * g.z());  // turned as continue_after turns
        if (dir.norm() > 1e-12 && length > 1e-12) {
          dir = (1 - w) * own / length + w * dir.normalized();
          if (dir.norm() < 1e-12) dir = own / length;
          out.block(t, 3 * j, 1, 3) = (at(out, t, p) + length * dir.normalized()).transpose();
        } else {
          out.block(t, 3 * j, 1, 3) = (at(out, t, p) + own).transpose();
        }
        moved[static_cast<size_t>(j)] = true;
      } else if (moved[static_cast<size_t>(p)]) {
        out.block(t, 3 * j, 1, 3) = (at(out, t, p) + own).transpose();
        moved[static_cast<size_t>(j)] = true;
      }
    }
  }
  return out;
}

}  // namespace fcm::inline FCM_ABI::motion
