// Where a motion faces and stands: the facing yaw of a frame and the floor of a clip, for joints [T, 66]
// (SMPL-22, metres, Y up). Shared by the prompt checks (eval/prompts.hpp) and the stitching of generated
// motion onto given motion (motion/stitch.hpp).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/skeleton.hpp"

#include <algorithm>
#include <cmath>

namespace fcm::inline FCM_ABI::motion {

// The facing yaw of frame t of joints [T, 66] (radians, 0 = facing +Z, +pi/2 = facing +X; a left turn
// increases it): HumanML3D's facing, across = (right hip - left hip) + (right shoulder - left shoulder) in
// the ground plane, forward = up x across = (across.z, 0, -across.x), yaw = atan2(forward.x, forward.z).
inline double facing_yaw(const Matrix<double>& joints, Index t) {
  const auto x = [&](int j) { return joints(t, 3 * j); };
  const auto z = [&](int j) { return joints(t, 3 * j + 2); };
  const auto [rh, lh, rs, ls] = kFaceJoints;
  const double ax = (x(rh) - x(lh)) + (x(rs) - x(ls));
  const double az = (z(rh) - z(lh)) + (z(rs) - z(ls));
  return std::atan2(az, -ax);
}

// The lowest joint height over every frame of joints [T, 66]: the floor the clip stands on.
inline double floor_height(const Matrix<double>& joints) {
  double floor = joints(0, 1);
  for (Index t = 0; t < joints.rows(); ++t)
    for (int j = 0; j < kNumJoints; ++j) floor = std::min(floor, joints(t, 3 * j + 1));
  return floor;
}

}  // namespace fcm::inline FCM_ABI::motion
