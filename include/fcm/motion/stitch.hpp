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
#include <limits>
#include <numbers>
#include <optional>
#include <string>
#include <utility>
#include <vector>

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

// ---- in-betweening ------------------------------------------------------------------------------------

// A stretch of motion an in-between must pass through: joints [n >= 1, 66] (n = 1: a pose) at frames
// [frame, frame + n) of the result, in the user's world (metres, Y up).
struct KeySpan {
  Index frame = 0;
  Matrix<double> joints;
};

namespace stitch_detail {

inline double wrap_angle(double a) { return std::remainder(a, 2 * std::numbers::pi); }  // into [-pi, pi]

inline double fall(double x) {  // 1 at 0, 0 from 1 on: a raised cosine
  return x >= 1 ? 0.0 : 0.5 * (1.0 + std::cos(std::numbers::pi * std::max(0.0, x)));
}

}  // namespace stitch_detail

// The checks reach_keyframes makes, for a caller that wants them before generating anything: keys in order,
// not overlapping, inside [0, frames), each [n >= 1, 66] and finite. Errors name the key (by its index).
inline void check_keyframes(const std::vector<KeySpan>& keys, Index frames, const std::string& who) {
  if (keys.empty()) throw ConfigError(who + ": no keyframes");
  for (size_t k = 0; k < keys.size(); ++k) {
    const KeySpan& key = keys[k];
    const std::string name = who + ": keyframe " + std::to_string(k) + " (at frame " + std::to_string(key.frame) + ")";
    if (key.joints.cols() != 3 * kNumJoints || key.joints.rows() < 1)
      throw ShapeError(name + " must be joints [n >= 1, 66], got " + shape_of(key.joints));
    if (!key.joints.allFinite()) throw ConfigError(name + " has a non-finite joint coordinate");
    if (key.frame < 0 || key.frame + key.joints.rows() > frames)
      throw ConfigError(name + " with " + std::to_string(key.joints.rows()) + " frames does not fit in the motion's " +
                        std::to_string(frames) + " frames (it covers [" + std::to_string(key.frame) + ", " +
                        std::to_string(key.frame + key.joints.rows()) + "))");
    if (k > 0 && key.frame < keys[k - 1].frame + keys[k - 1].joints.rows())
      throw ConfigError(name + " overlaps keyframe " + std::to_string(k - 1) + " (which covers [" +
                        std::to_string(keys[k - 1].frame) + ", " + std::to_string(keys[k - 1].frame + keys[k - 1].joints.rows()) +
                        "); keyframes must be in time order, apart)");
  }
}

// generated [T, 66] (the model's frame, standing on y = 0) moved so that it passes through every key: the
// result's rows of each key are the key's joints bit for bit. Between the keys (docs/control.md):
//   1. facing: the yaw from the generated facing to the key's, at each key's first and last frame, is
//      interpolated linearly in time between keys (held before the first and after the last); every frame is
//      turned by it about its own root, and the root's steps are turned with it (the path bends, no crab walk);
//   2. place: what the turned root path misses at the keys (x, z) is spread linearly between them; the height
//      is moved onto the keys' ground (default: their lowest joint);
//   3. pose: what still differs at a key's frame (every joint) fades out over blend_frames on either side with a
//      raised cosine; between two keys closer than 2 blend_frames it goes from one difference to the next.
inline Matrix<double> reach_keyframes(const Matrix<double>& generated, const std::vector<KeySpan>& keys,
                                      Index blend_frames = 8, std::optional<double> keys_ground = std::nullopt) {
  using namespace stitch_detail;
  const Index T = generated.rows();
  if (generated.cols() != 3 * kNumJoints || T < 1)
    throw ShapeError("reach_keyframes: generated must be joints [T >= 1, 66], got " + shape_of(generated));
  check_keyframes(keys, T, "reach_keyframes");
  if (blend_frames < 0) throw ConfigError("reach_keyframes: blend_frames must be >= 0, got " + std::to_string(blend_frames));
  double ground = 0;
  if (keys_ground) {
    ground = *keys_ground;
  } else {
    ground = std::numeric_limits<double>::infinity();
    for (const KeySpan& k : keys) ground = std::min(ground, floor_height(k.joints));
  }
  // Anchors: the first and last frame of every key, in time order.
  struct Anchor {
    Index t;
    const KeySpan* key;
    Index row;
    double yaw = 0;
  };
  std::vector<Anchor> anchors;
  for (const KeySpan& k : keys) {
    anchors.push_back({k.frame, &k, 0});
    if (k.joints.rows() > 1) anchors.push_back({k.frame + k.joints.rows() - 1, &k, k.joints.rows() - 1});
  }
  for (size_t i = 0; i < anchors.size(); ++i) {
    Anchor& a = anchors[i];
    const double turn = wrap_angle(facing_yaw(a.key->joints, a.row) - facing_yaw(generated, a.t));
    a.yaw = i == 0 ? turn : anchors[i - 1].yaw + wrap_angle(turn - anchors[i - 1].yaw);  // unwrapped
  }
  // Piecewise-linear in time between anchors, held outside them.
  const auto between = [&](Index t, const auto& value) {
    if (t <= anchors.front().t) return value(anchors.front());
    if (t >= anchors.back().t) return value(anchors.back());
    size_t i = 0;
    while (anchors[i + 1].t < t) ++i;
    const double s = static_cast<double>(t - anchors[i].t) / static_cast<double>(anchors[i + 1].t - anchors[i].t);
    return (1 - s) * value(anchors[i]) + s * value(anchors[i + 1]);
  };
  std::vector<double> yaw(static_cast<size_t>(T));
  for (Index t = 0; t < T; ++t) yaw[static_cast<size_t>(t)] = between(t, [](const Anchor& a) { return a.yaw; });
  const auto turn = [&](Index t, double x, double z) {  // as continue_after turns: z towards x
    const double c = std::cos(yaw[static_cast<size_t>(t)]), sn = std::sin(yaw[static_cast<size_t>(t)]);
    return std::pair{c * x + sn * z, -sn * x + c * z};
  };
  // 1. the root path with its steps turned, from the first anchor both ways
  Matrix<double> path(T, 2);
  const Index t0 = anchors.front().t;
  path.row(t0) << generated(t0, 0), generated(t0, 2);
  for (Index t = t0 + 1; t < T; ++t) {
    const auto [dx, dz] = turn(t, generated(t, 0) - generated(t - 1, 0), generated(t, 2) - generated(t - 1, 2));
    path.row(t) << path(t - 1, 0) + dx, path(t - 1, 1) + dz;
  }
  for (Index t = t0 - 1; t >= 0; --t) {
    const auto [dx, dz] = turn(t + 1, generated(t + 1, 0) - generated(t, 0), generated(t + 1, 2) - generated(t, 2));
    path.row(t) << path(t + 1, 0) - dx, path(t + 1, 1) - dz;
  }
  // 2. what the path misses at the anchors, spread between them
  Matrix<double> out(T, 3 * kNumJoints);
  for (Index t = 0; t < T; ++t) {
    const double mx = between(t, [&](const Anchor& a) { return a.key->joints(a.row, 0) - path(a.t, 0); });
    const double mz = between(t, [&](const Anchor& a) { return a.key->joints(a.row, 2) - path(a.t, 1); });
    for (int j = 0; j < kNumJoints; ++j) {
      const auto [x, z] = turn(t, generated(t, 3 * j) - generated(t, 0), generated(t, 3 * j + 2) - generated(t, 2));
      out(t, 3 * j) = path(t, 0) + mx + x;
      out(t, 3 * j + 1) = generated(t, 3 * j + 1) + ground;
      out(t, 3 * j + 2) = path(t, 1) + mz + z;
    }
  }
  // 3. the pose differences at the keys, faded out into the free frames on either side
  const Matrix<double> placed = out;
  const double B = static_cast<double>(blend_frames);
  for (size_t k = 0; k <= keys.size(); ++k) {
    // the free frames (lo, hi) between key k - 1 and key k; -1 / T when there is no key on that side
    const Index lo = k == 0 ? -1 : keys[k - 1].frame + keys[k - 1].joints.rows() - 1;
    const Index hi = k == keys.size() ? T : keys[k].frame;
    if (hi - lo < 2) continue;
    Eigen::RowVectorXd left = Eigen::RowVectorXd::Zero(3 * kNumJoints), right = left;
    if (lo >= 0) left = keys[k - 1].joints.bottomRows(1) - placed.row(lo);
    if (hi < T) right = keys[k].joints.topRows(1) - placed.row(hi);
    const bool close = lo >= 0 && hi < T && hi - lo <= 2 * blend_frames;
    for (Index t = lo + 1; t < hi; ++t) {
      if (close) {
        const double s = static_cast<double>(t - lo) / static_cast<double>(hi - lo);
        const double w = 0.5 - 0.5 * std::cos(std::numbers::pi * s);
        out.row(t) += (1 - w) * left + w * right;
      } else {
        if (lo >= 0 && B > 0) out.row(t) += fall(static_cast<double>(t - lo) / B) * left;
        if (hi < T && B > 0) out.row(t) += fall(static_cast<double>(hi - t) / B) * right;
      }
    }
  }
  for (const KeySpan& k : keys) out.middleRows(k.frame, k.joints.rows()) = k.joints;
  return out;
}

}  // namespace fcm::inline FCM_ABI::motion
