// Foot clean-up of generated motion (issue 14, docs/control.md "Feet that stay planted").
//
// Where generated walking slides (measured in docs/control.md): the HumanML3D representation round trip adds
// no sliding and the autoencoder's reconstruction little; the flow head's motions slide, and their swing feet
// shuffle low over the floor (toe peaks 0-9 cm where real steps clear 9-14 cm). The decoder's own foot-contact
// channels (features 259-262) say well when a foot is meant to be planted, so the clean-up follows them:
//   1. floor: the whole motion is moved vertically so that its planted toes stand on the floor (the median
//      height of the toes whose channel says planted), `align_floor_shift`;
//   2. locking: a toe planted over frames [a, b] is held at one point (its mean position over the interval, on
//      the floor; the ground-plane correction capped at `max_correction`, so that a foot the model drags along
//      with its channel on is not twisted); it fades in before a and out after b over `blend_frames` with a
//      raised cosine (between two plantings closer than 2 blend_frames it goes from one correction to the next);
//   3. swing clearance: a step (a swing between two plantings whose toe travels more than `min_step`) whose toe
//      never rises `swing_clearance` above the floor is lifted by the least half-sine that makes it reach it;
//   4. legs: the ankle and the toe move together by the correction (the foot keeps its shape) and the knee is
//      solved by two-bone IK from the hip, bone lengths and bending plane of the frame kept; a target beyond
//      the leg's reach is taken as near as the straight leg allows;
//   5. optional (smooth_sigma > 0, off by default): every joint smoothed over time by a Gaussian of that many
//      frames (bone lengths then change slightly), grown in from kept frames like the corrections.
// Joints other than the legs' knee, ankle and toe are never moved (but by the floor shift and step 5); a frame with no
// correction is left bit for bit. Kept rows (a continuation's prefix, an in-between's keyframes: the user's
// frames) are returned as given, a planting that runs across them is held where they have the toe, and the
// corrections grow in from them over blend_frames.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/skeleton.hpp"

#include <Eigen/Core>

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <numbers>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

struct FootCleanupOptions {
  bool enabled = true;             // Model: clean the joints of every generated motion
  double contact_threshold = 0.5;  // a toe's contact channel above this: planted (the channels are 0 / 1 in data)
  double contact_height = 0.08;    // m above the floor: a toe higher than this is never planted
  Index blend_frames = 6;          // frames over which a lock fades in and out (and in from kept frames)
  double swing_clearance = 0.09;   // m; 0: no lift (real Bandai steps: 9.2-13.8 cm, docs/control.md)
  double min_step = 0.10;          // m of ground-plane toe travel that make a swing a step
  double max_correction = 0.5;     // m: the most a lock moves a toe in the ground plane (a safety limit)
  bool align_floor = true;         // step 1
  std::array<bool, 2> legs = {true, true};  // lock the left, the right leg (a part edit of one leg: only it)
  double smooth_sigma = 0;         // step 5, optional: a Gaussian over time of this many frames on every joint; 0 = off
};

// The contact channels of HumanML3D features [T, 263] (or [T, 4] already): columns 259-262, left ankle, left
// toe, right ankle, right toe.
inline Matrix<double> contact_channels(const Matrix<double>& features) {
  if (features.cols() == 4) return features;
  if (features.cols() != kFeatureDim)
    throw ShapeError("contact_channels: expected features [T, 263] or contacts [T, 4], got " + shape_of(features));
  return features.rightCols(4);
}

namespace foot_detail {

struct Leg {
  int hip, knee, ankle, toe, channel;  // joint indices; the toe's column among the 4 contact channels
};
inline constexpr std::array<Leg, 2> kLegs = {Leg{1, 4, kFootLeft[0], kFootLeft[1], 1}, Leg{2, 5, kFootRight[0], kFootRight[1], 3}};

using Point3 = Eigen::Vector3d;
inline Point3 joint(const Matrix<double>& j, Index t, int k) { return j.block(t, 3 * k, 1, 3).transpose(); }
inline void set_joint(Matrix<double>& j, Index t, int k, const Point3& p) { j.block(t, 3 * k, 1, 3) = p.transpose(); }

inline double raised_cosine(double x) { return 0.5 - 0.5 * std::cos(std::numbers::pi * std::clamp(x, 0.0, 1.0)); }

struct Interval {
  Index first, last;
};

inline std::vector<Interval> runs(const std::vector<bool>& on) {
  std::vector<Interval> out;
  for (Index t = 0, T = static_cast<Index>(on.size()); t < T;) {
    if (!on[static_cast<size_t>(t)]) {
      ++t;
      continue;
    }
    const Index a = t;
    while (t < T && on[static_cast<size_t>(t)]) ++t;
    out.push_back({a, t - 1});
  }
  return out;
}

inline void check(const char* who, const Matrix<double>& joints, const Matrix<double>& contacts, const FootCleanupOptions& opt,
                  Index first_free) {
  if (joints.cols() != 3 * kNumJoints)
    throw ShapeError(std::string(who) + ": joints must be [T, 66], got " + shape_of(joints));
  if (contacts.cols() != 4 || contacts.rows() != joints.rows())
    throw ShapeError(std::string(who) + ": contacts must be [T, 4] for joints of " + std::to_string(joints.rows()) +
                     " frames, got " + shape_of(contacts));
  if (!std::isfinite(opt.contact_threshold) || !(opt.contact_height > 0) || opt.blend_frames < 0 ||
      !(opt.swing_clearance >= 0) || !(opt.min_step >= 0) || !(opt.max_correction >= 0) || !(opt.smooth_sigma >= 0) ||
      !std::isfinite(opt.smooth_sigma) ||
      !std::isfinite(opt.max_correction) || !std::isfinite(opt.contact_height) ||
      !std::isfinite(opt.swing_clearance) || !std::isfinite(opt.min_step))
    throw ConfigError(std::string(who) + ": options must be finite, contact_height > 0, blend_frames, swing_clearance, "
                                         "min_step, max_correction and smooth_sigma >= 0");
  if (first_free < 0 || first_free > joints.rows())
    throw ConfigError(std::string(who) + ": first_free " + std::to_string(first_free) + " outside [0, " +
                      std::to_string(joints.rows()) + "]");
}

inline std::vector<bool> planted(const Matrix<double>& joints, const Matrix<double>& contacts, const Leg& leg, double floor,
                                 const FootCleanupOptions& opt) {
  std::vector<bool> on(static_cast<size_t>(joints.rows()));
  for (Index t = 0; t < joints.rows(); ++t)
    on[static_cast<size_t>(t)] =
        contacts(t, leg.channel) > opt.contact_threshold && joints(t, 3 * leg.toe + 1) - floor < opt.contact_height;
  // A channel that drops for a frame or two inside a contact is one planting (no step is that short: swings
  // of real walking last 8 frames or more); two plantings would pull the foot two ways within two frames.
  const std::vector<Interval> parts = runs(on);
  for (size_t k = 0; k + 1 < parts.size(); ++k)
    if (parts[k + 1].first - parts[k].last - 1 <= 2)
      for (Index t = parts[k].last + 1; t < parts[k + 1].first; ++t) on[static_cast<size_t>(t)] = true;
  return on;
}

// Hip H fixed, knee K and ankle A of the frame: the knee and ankle that put the ankle at `target` (or as near
// as the leg reaches), thigh and shin lengths kept, the knee bent the way it points now.
inline std::pair<Point3, Point3> two_bone_ik(const Point3& H, const Point3& K, const Point3& A, const Point3& target, const Point3& forward) {
  const double thigh = (K - H).norm(), shin = (A - K).norm();
  const Point3 v = target - H;
  const double d = v.norm();
  if (!(d > 1e-9) || !(thigh > 1e-9) || !(shin > 1e-9)) return {K, A};
  const Point3 u = v / d;
  const double reach = std::clamp(d, std::abs(thigh - shin) + 1e-9, thigh + shin - 1e-9);
  // The way the knee points now, off the line from hip to ankle (forwards for a straight leg), kept.
  const Point3 line = (A - H).normalized();
  Point3 bend = (K - H) - (K - H).dot(line) * line;
  if (bend.norm() < 1e-3 * thigh) bend = forward;
  Point3 n = bend - bend.dot(u) * u;
  if (n.norm() < 1e-12) return {K, A};
  n.normalize();
  const double along = (thigh * thigh + reach * reach - shin * shin) / (2 * reach);
  const double across = std::sqrt(std::max(0.0, thigh * thigh - along * along));
  return {H + along * u + across * n, H + reach * u};
}

}  // namespace foot_detail

// Step 1's vertical shift: the median height above `floor` of the toes whose channel says planted (and that
// are below contact_height), 0 if none is. Subtract it from every y to stand the motion on the floor.
inline double align_floor_shift(const Matrix<double>& joints, const Matrix<double>& contacts, double floor,
                                const FootCleanupOptions& opt = {}) {
  foot_detail::check("align_floor_shift", joints, contacts, opt, 0);
  std::vector<double> heights;
  for (const foot_detail::Leg& leg : foot_detail::kLegs) {
    const std::vector<bool> on = foot_detail::planted(joints, contacts, leg, floor, opt);
    for (Index t = 0; t < joints.rows(); ++t)
      if (on[static_cast<size_t>(t)]) heights.push_back(joints(t, 3 * leg.toe + 1) - floor);
  }
  if (heights.empty()) return 0.0;
  const auto mid = heights.begin() + static_cast<std::ptrdiff_t>(heights.size() / 2);
  std::nth_element(heights.begin(), mid, heights.end());
  return *mid;
}

// Steps 2-4 on joints [T, 66] standing on `floor`, contacts [T, 4] (contact_channels): the cleaned joints.
// Rows with keep[t] are returned as given (a continuation's prefix, an in-between's keyframes); a planting
// that includes kept rows holds each of its other frames where the nearest kept frame of the planting has the
// toe, and the corrections fade to nothing at every kept row.
inline Matrix<double> lock_feet(const Matrix<double>& joints, const Matrix<double>& contacts, double floor,
                                const FootCleanupOptions& opt, const std::vector<bool>& keep) {
  using namespace foot_detail;
  check("lock_feet", joints, contacts, opt, 0);
  const Index T = joints.rows();
  if (static_cast<Index>(keep.size()) != T)
    throw ShapeError("lock_feet: keep has " + std::to_string(keep.size()) + " rows for joints of " + std::to_string(T) + " frames");
  const auto kept = [&](Index t) { return static_cast<bool>(keep[static_cast<size_t>(t)]); };
  // Frames to the nearest kept frame (0 on one): corrections grow in from kept frames over blend_frames.
  std::vector<Index> dist(static_cast<size_t>(T));
  {
    Index since = std::numeric_limits<Index>::max() / 2;
    for (Index t = 0; t < T; ++t) dist[static_cast<size_t>(t)] = since = kept(t) ? 0 : since + 1;
    since = std::numeric_limits<Index>::max() / 2;
    for (Index t = T - 1; t >= 0; --t) {
      since = kept(t) ? 0 : since + 1;
      dist[static_cast<size_t>(t)] = std::min(dist[static_cast<size_t>(t)], since);
    }
  }
  const double B = static_cast<double>(opt.blend_frames);
  const auto grow_in = [&](Index t) {
    return dist[static_cast<size_t>(t)] >= opt.blend_frames ? 1.0 : raised_cosine(static_cast<double>(dist[static_cast<size_t>(t)]) / B);
  };
  Matrix<double> out = joints;
  for (size_t side = 0; side < kLegs.size(); ++side) {
    if (!opt.legs[side]) continue;
    const Leg& leg = kLegs[side];
    const std::vector<bool> on = planted(joints, contacts, leg, floor, opt);
    Matrix<double> shift = Matrix<double>::Zero(T, 3);  // the toe's (and ankle's) correction per frame
    for (const Interval& iv : runs(on)) {
      std::vector<Index> anchors;  // the kept frames of this planting
      for (Index t = iv.first; t <= iv.last; ++t)
        if (kept(t)) anchors.push_back(t);
      // Held at the planting's mean position, on the floor: the largest correction is half the slide. (Held
      // where the toe lands, the correction grows to the whole slide: the evaluator's FID went from 1.0 to 4.5,
      // docs/control.md.)
      Point3 mean = Point3::Zero();
      for (Index t = iv.first; t <= iv.last; ++t) mean += joint(joints, t, leg.toe);
      mean /= static_cast<double>(iv.last - iv.first + 1);
      mean.y() = floor;
      for (Index t = iv.first; t <= iv.last; ++t) {
        if (kept(t)) continue;
        Point3 at = mean;
        if (!anchors.empty()) {
          const auto nearest = std::min_element(anchors.begin(), anchors.end(), [t](Index x, Index y) {
            return std::abs(x - t) < std::abs(y - t);
          });
          at = joint(joints, *nearest, leg.toe);
        }
        Point3 d = at - joint(joints, t, leg.toe);
        // A "planting" that slides far (the model's channel on while the foot moves on) is held only so far:
        // the correction is capped, continuously, instead of twisting the leg.
        const double along = std::hypot(d.x(), d.z());
        if (along > opt.max_correction) {
          d.x() *= opt.max_correction / along;
          d.z() *= opt.max_correction / along;
        }
        shift.row(t) = d.transpose();
      }
    }
    // Anchors: runs of planted or kept frames, where the correction is set; between them it fades.
    std::vector<bool> fixed(static_cast<size_t>(T));
    for (Index t = 0; t < T; ++t) fixed[static_cast<size_t>(t)] = on[static_cast<size_t>(t)] || kept(t);
    const std::vector<Interval> locks = runs(fixed);
    const auto has_planting = [&](const Interval& iv) {
      for (Index t = iv.first; t <= iv.last; ++t)
        if (on[static_cast<size_t>(t)]) return true;
      return false;
    };
    for (size_t k = 0; k < locks.size(); ++k) {
      const Interval& cur = locks[k];
      const bool has_next = k + 1 < locks.size();
      const Index gap_first = cur.last + 1, gap_last = has_next ? locks[k + 1].first - 1 : T - 1;
      const Index gap = gap_last - gap_first + 1;
      if (gap <= 0) continue;
      const Eigen::RowVector3d before = shift.row(cur.last);
      const Eigen::RowVector3d after = has_next ? Eigen::RowVector3d(shift.row(locks[k + 1].first)) : Eigen::RowVector3d::Zero();
      for (Index t = gap_first; t <= gap_last; ++t) {
        const double since = static_cast<double>(t - cur.last), until = static_cast<double>(gap_last + 1 - t);
        if (has_next && gap + 1 <= 2 * opt.blend_frames) {
          // two locks close together: from one correction to the next
          const double w = raised_cosine(since / static_cast<double>(gap + 1));
          shift.row(t) = (1 - w) * before + w * after;
        } else {
          Eigen::RowVector3d s = Eigen::RowVector3d::Zero();
          if (since < B) s += (1 - raised_cosine(since / B)) * before;
          if (has_next && until < B) s += (1 - raised_cosine(until / B)) * after;
          shift.row(t) = s;
        }
      }
    }
    if (!locks.empty() && locks.front().first > 0)  // the frames before the first lock fade into it
      for (Index t = std::max<Index>(0, locks.front().first - opt.blend_frames); t < locks.front().first; ++t)
        shift.row(t) = (1 - raised_cosine(static_cast<double>(locks.front().first - t) / B)) * shift.row(locks.front().first);
    // Swing clearance: lift low steps between two plantings.
    if (opt.swing_clearance > 0)
      for (size_t k = 0; k + 1 < locks.size(); ++k) {
        const Index b = locks[k].last, a = locks[k + 1].first;
        if (a - b < 2 || !has_planting(locks[k]) || !has_planting(locks[k + 1])) continue;
        const Point3 from = joint(joints, b, leg.toe) + shift.row(b).transpose(), to = joint(joints, a, leg.toe) + shift.row(a).transpose();
        if (std::hypot(to.x() - from.x(), to.z() - from.z()) <= opt.min_step) continue;
        // The least lift lambda * sin(...) that brings the highest frame to the clearance.
        const auto profile = [&](Index t) { return std::sin(std::numbers::pi * static_cast<double>(t - b) / static_cast<double>(a - b)); };
        double lift = std::numeric_limits<double>::infinity();
        for (Index t = b + 1; t < a; ++t)
          lift = std::min(lift, (opt.swing_clearance - (joints(t, 3 * leg.toe + 1) + shift(t, 1) - floor)) / profile(t));
        if (!(lift > 0)) continue;
        for (Index t = b + 1; t < a; ++t) shift(t, 1) += lift * profile(t);
      }
    // Away from kept frames the corrections grow in over blend_frames: the motion leaves the user's frames
    // smoothly even where a planting starts right after them.
    if (opt.blend_frames > 0)
      for (Index t = 0; t < T; ++t)
        if (dist[static_cast<size_t>(t)] < opt.blend_frames) shift.row(t) *= grow_in(t);
    for (Index t = 0; t < T; ++t) {
      if (kept(t) || shift.row(t).isZero(0.0)) continue;
      const Point3 H = joint(joints, t, leg.hip), K = joint(joints, t, leg.knee), A = joint(joints, t, leg.ankle);
      const Point3 lateral = joint(joints, t, kLegs[0].hip) - joint(joints, t, kLegs[1].hip);
      const Point3 forward = lateral.cross(Point3::UnitY());
      const auto [knee, ankle] = two_bone_ik(H, K, A, A + shift.row(t).transpose(), forward);
      set_joint(out, t, leg.knee, knee);
      set_joint(out, t, leg.ankle, ankle);
      set_joint(out, t, leg.toe, ankle + (joint(joints, t, leg.toe) - A));
    }
  }
  // Step 5: smoothing, grown in from kept frames like the corrections; kept frames stay as given.
  if (opt.smooth_sigma > 0) {
    const Matrix<double> smooth = gaussian_filter_nearest(out, opt.smooth_sigma);
    for (Index t = 0; t < T; ++t) {
      if (kept(t)) continue;
      const double w = opt.blend_frames > 0 ? grow_in(t) : 1.0;
      out.row(t) = (1 - w) * out.row(t) + w * smooth.row(t);
    }
  }
  return out;
}

// The same with rows [0, first_free) kept (a continuation: the prefix).
inline Matrix<double> lock_feet(const Matrix<double>& joints, const Matrix<double>& contacts, double floor,
                                const FootCleanupOptions& opt = {}, Index first_free = 0) {
  foot_detail::check("lock_feet", joints, contacts, opt, first_free);
  std::vector<bool> keep(static_cast<size_t>(joints.rows()), false);
  std::fill(keep.begin(), keep.begin() + static_cast<std::ptrdiff_t>(first_free), true);
  return lock_feet(joints, contacts, floor, opt, keep);
}

// Step 1 in place, if opt.align_floor: every joint moved down by align_floor_shift.
inline void align_floor(Matrix<double>& joints, const Matrix<double>& contacts, double floor, const FootCleanupOptions& opt = {}) {
  if (!opt.align_floor) return;
  const double dy = align_floor_shift(joints, contacts, floor, opt);
  for (int k = 0; k < kNumJoints; ++k) joints.col(3 * k + 1).array() -= dy;
}

// Steps 1-4 (as the options say) on a generated motion standing on `floor` (the model's: 0).
inline Matrix<double> clean_feet(const Matrix<double>& joints, const Matrix<double>& contacts, double floor = 0.0,
                                 const FootCleanupOptions& opt = {}) {
  Matrix<double> j = joints;
  align_floor(j, contacts, floor, opt);
  return lock_feet(j, contacts, floor, opt);
}

}  // namespace fcm::inline FCM_ABI::motion
