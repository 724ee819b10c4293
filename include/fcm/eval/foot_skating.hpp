// Foot skating: how often a foot that should be planted slides (issue 14's measure, docs/control.md).
//
// A step from frame t - 1 to t skates when a foot joint (SMPL-22's toes, 10 and 11) is less than `height`
// above the ground at frame t and moved more than `speed` in the ground plane between the two frames; the
// ratio is the fraction of steps in which either foot skates. Defaults: 5 cm and 2.5 cm per frame at 20 fps
// (0.5 m/s). The ground is the clip's lowest joint over every frame (HumanML3D's floor) unless given.
// Real Bandai-Namco clips through the feature pipeline (tests/model_test.cpp): walking 0.32-0.41, standing
// (bow, bye) 0.00.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/facing.hpp"

#include <array>
#include <cmath>
#include <optional>
#include <string>

namespace fcm::inline FCM_ABI::eval {

struct FootSkatingOptions {
  double height = 0.05;          // m above the ground: below it a foot counts as on the ground
  double speed = 0.025;          // m per frame in the ground plane: above it a grounded foot slides
  std::optional<double> ground;  // m; unset: the clip's lowest joint over every frame
};

inline constexpr std::array<int, 2> kSkatingFeet = {10, 11};  // SMPL-22 left and right toes

// joints [T, 66] (T >= 2; metres, Y up, 20 fps) -> the fraction of its T - 1 steps in which a foot skates.
inline double foot_skating_ratio(const Matrix<double>& joints, const FootSkatingOptions& opt = {}) {
  if (joints.cols() != 66 || joints.rows() < 2)
    throw ShapeError("foot_skating_ratio: joints must be [T >= 2, 66], got " + shape_of(joints));
  if (!(opt.height > 0) || !(opt.speed > 0))
    throw ConfigError("foot_skating_ratio: height and speed must be > 0, got " + std::to_string(opt.height) + " and " +
                      std::to_string(opt.speed));
  const double ground = opt.ground ? *opt.ground : motion::floor_height(joints);
  Index skating = 0;
  for (Index t = 1; t < joints.rows(); ++t) {
    bool slides = false;
    for (int f : kSkatingFeet) {
      const double dx = joints(t, 3 * f) - joints(t - 1, 3 * f), dz = joints(t, 3 * f + 2) - joints(t - 1, 3 * f + 2);
      if (joints(t, 3 * f + 1) - ground < opt.height && std::hypot(dx, dz) > opt.speed) slides = true;
    }
    skating += slides ? 1 : 0;
  }
  return static_cast<double>(skating) / static_cast<double>(joints.rows() - 1);
}

}  // namespace fcm::inline FCM_ABI::eval
