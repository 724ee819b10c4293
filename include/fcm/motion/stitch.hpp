// Joining generated motion onto motion the user gave (docs/control.md): the given frames are kept bit for bit,
// the generated ones are moved onto them at the seam and blended in.
//
// Generated joints come out of recover_from_ric in the model's canonical frame (frame 0 at the origin, facing
// +Z, the floor at y = 0); the given ones are wherever the user's clip is. continue_after places the
// generated motion so that, at the last given frame, its root is where the given root is (x, z) and it faces
// the same way (a rotation about the vertical through the root), on the given clip's ground; what is still
// different at that frame (the pose the model reconstructed is close to the given one, not equal), in
// position r0 and in velocity r1 (the last given step against the generated one), is added to the k-th
// following frame as w(k) (r0 + k r1), w falling from 1 to 0 over `blend_frames` frames as a raised cosine:
// the first new frame continues the given position and velocity, and the blend adds no step of its own.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/facing.hpp"
#include "fcm/motion/skeleton.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>
#include <optional>
#include <string>

namespace fcm::inline FCM_ABI::motion {

// given [P, 66] (P >= 1) followed by generated frames [P, T) of generated [T, 66], whose frames [0, P) are the
// model's version of the given ones: rows [0, P) of the result are `given`, unchanged; rows [P, T) are the
// generated frames moved rigidly onto the given motion at frame P - 1, plus the remaining differences at that
// frame faded out over blend_frames frames (0: not faded, the rigid move only). given_ground: the height of
// the ground the given motion stands on (default: its lowest joint over every frame, HumanML3D's floor);
// generated is taken to stand on y = 0, as recover_from_ric places a model's motion.
inline Matrix<double> continue_after(const Matrix<double>& given, const Matrix<double>& generated, Index blend_frames = 8,
                                     std::optional<double> given_ground = std::nullopt) {
  const Index P = given.rows(), T = generated.rows();
  if (given.cols() != (3 * kNumJoints) || generated.cols() != (3 * kNumJoints))
    throw ShapeError("continue_after: joints must be [T, 66], got " + shape_of(given) + " and " + shape_of(generated));
  if (P < 1 || T < P)
    throw ShapeError("continue_after: needs 1 <= given frames <= generated frames, got " + std::to_string(P) + " and " +
                     std::to_string(T));
  if (blend_frames < 0) throw ConfigError("continue_after: blend_frames must be >= 0, got " + std::to_string(blend_frames));
  const Index s = P - 1;  // the seam: the last given frame
  const double yaw = facing_yaw(given, s) - facing_yaw(generated, s);
  const double c = std::cos(yaw), sn = std::sin(yaw);
  // The generated motion stands on y = 0 (the model's frame); the given one on given_ground.
  const double lift = given_ground ? *given_ground : floor_height(given);
  // rotate about +Y by yaw (z towards x), about the generated root at the seam, then onto the given root
  const double gx = generated(s, 0), gz = generated(s, 2), tx = given(s, 0), tz = given(s, 2);
  const auto place = [&](Index t, int j, double out[3]) {
    const double x = generated(t, 3 * j) - gx, z = generated(t, 3 * j + 2) - gz;
    out[0] = tx + c * x + sn * z;
    out[1] = generated(t, 3 * j + 1) + lift;
    out[2] = tz - sn * x + c * z;
  };
  Matrix<double> out(T, (3 * kNumJoints));
  out.topRows(P) = given;
  // What is left at the seam: the position, and the velocity into it (given's last step against the moved
  // generated one), so that the first new frame continues the given motion's velocity too.
  double residual[kNumJoints][3], residual_velocity[kNumJoints][3] = {};
  for (int j = 0; j < kNumJoints; ++j) {
    double p[3], q[3];
    place(s, j, p);
    for (int k = 0; k < 3; ++k) residual[j][k] = given(s, 3 * j + k) - p[k];
    if (s == 0) continue;
    place(s - 1, j, q);
    for (int k = 0; k < 3; ++k)
      residual_velocity[j][k] = (given(s, 3 * j + k) - given(s - 1, 3 * j + k)) - (p[k] - q[k]);
  }
  for (Index t = P; t < T; ++t) {
    const Index after = t - s;  // 1, 2, ...
    const double w = after >= blend_frames ? 0.0
                                           : 0.5 * (1.0 + std::cos(std::numbers::pi * static_cast<double>(after) /
                                                                   static_cast<double>(blend_frames)));
    for (int j = 0; j < kNumJoints; ++j) {
      double p[3];
      place(t, j, p);
      for (int k = 0; k < 3; ++k)
        out(t, 3 * j + k) = p[k] + w * (residual[j][k] + static_cast<double>(after) * residual_velocity[j][k]);
    }
  }
  return out;
}

}  // namespace fcm::inline FCM_ABI::motion
