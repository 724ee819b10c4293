// Kinematic prompt checks: does a generated motion do what its prompt says, judged from the joints alone
// (no learned evaluator, so the checks cannot share a model's blind spots). Three attributes:
//
//   turn       the dominant change of the body's facing direction (yaw about +Y): "left" | "right" | "none"
//   hand       which wrist travels more relative to the body: "left" | "right" | "both"
//   direction  displacement of the root along the facing direction: "forward" | "backward" | "none"
//
// Frame (HumanML3D, motion/skeleton.hpp): Y up; a character facing +Z has its left joints at +X. Joints
// recovered from features (motion::recover_from_ric) face +Z at frame 0. The facing direction of frame t is
// HumanML3D's: across = (right hip - left hip) + (right shoulder - left shoulder) in the ground plane,
// forward = up x across = (across.z, 0, -across.x), yaw = atan2(forward.x, forward.z) (0 facing +Z). A LEFT
// turn moves the facing direction from +Z towards +X (the character's left at frame 0), which is a
// positive rotation about +Y: yaw increases. So a yaw change > 0 is a left turn, < 0 a right turn.
// Validated on real Bandai-Namco clips (dataset-2 walk-turn-left / -right, wave-*-hand(s), raise-up-*;
// dataset-1 walk / walk-back) in tests/model_test.cpp.
//
// Joints are SMPL-22 [T, 66] (x, y, z per joint, metres, 20 fps); 20 = left wrist, 21 = right wrist.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/facing.hpp"
#include "fcm/motion/skeleton.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <map>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::eval {

inline constexpr int kLeftWrist = 20;
inline constexpr int kRightWrist = 21;

// Decision thresholds, set from the real clips named above (docs/generate.md has the measured ranges): Bandai
// turns reach > 85 deg and straight walks and runs stay within 34 deg; walks forward or back travel > 1.1 m
// and standing clips < 0.1 m; a one-hand wave or raise moves the other wrist at most 0.35 times as far, a
// two-hand one at least 0.59 times.
struct KinematicThresholds {
  double min_turn_rad = 0.7854;   // 45 deg: |dominant yaw change| below this is "none"
  double both_hands_ratio = 0.5;  // min / max wrist travel >= this is "both"
  double min_travel_m = 0.3;      // |forward displacement| below this is "none"
};

namespace prompt_detail {

inline void check_joints(const std::string& who, const Matrix<double>& joints) {
  if (joints.cols() != 3 * motion::kNumJoints || joints.rows() < 2)
    throw ShapeError(who + ": joints must be [T >= 2, 66] (SMPL-22), got " + shape_of(joints));
}

inline double x(const Matrix<double>& j, Index t, int joint) { return j(t, 3 * joint); }
inline double z(const Matrix<double>& j, Index t, int joint) { return j(t, 3 * joint + 2); }

inline double wrap(double a) {
  constexpr double pi = 3.14159265358979323846;
  while (a > pi) a -= 2 * pi;
  while (a <= -pi) a += 2 * pi;
  return a;
}

}  // namespace prompt_detail

// The facing yaw of frame t (radians, 0 = facing +Z, +pi/2 = facing +X): motion/facing.hpp.
using motion::facing_yaw;

// The facing yaw of every frame relative to frame 0 (radians, > 0 = turned left), unwrapped frame by frame
// so that a turn of more than half a circle keeps its sign. [T]
inline std::vector<double> relative_yaw(const Matrix<double>& joints) {
  prompt_detail::check_joints("relative_yaw", joints);
  std::vector<double> out(static_cast<size_t>(joints.rows()), 0.0);
  double prev = facing_yaw(joints, 0);
  for (Index t = 1; t < joints.rows(); ++t) {
    const double y = facing_yaw(joints, t);
    out[static_cast<size_t>(t)] = out[static_cast<size_t>(t - 1)] + prompt_detail::wrap(y - prev);
    prev = y;
  }
  return out;
}

// Net yaw change from frame 0 to the last frame (radians; > 0 = turned left).
inline double root_yaw_change(const Matrix<double>& joints) { return relative_yaw(joints).back(); }

// The turn that dominates the clip: the relative yaw of largest magnitude, with its sign (radians; > 0 =
// left). The turn check uses it rather than the net change because a clip may turn and then turn back:
// Bandai's walk-turn-right_normal_004 turns right by 108 deg, then turns around to its left at the end,
// a net +78 deg.
inline double dominant_yaw_change(const Matrix<double>& joints) {
  double best = 0;
  for (double y : relative_yaw(joints))
    if (std::abs(y) > std::abs(best)) best = y;
  return best;
}

// Root (pelvis) displacement along the facing direction, summed over frames (metres; > 0 = forward). Each
// step (ground plane) is projected on the facing direction of the frame it starts from, so a walk that
// turns still counts as forward all along.
inline double root_forward_travel(const Matrix<double>& joints) {
  prompt_detail::check_joints("root_forward_travel", joints);
  double total = 0;
  for (Index t = 0; t + 1 < joints.rows(); ++t) {
    const double yaw = facing_yaw(joints, t);
    const double dx = prompt_detail::x(joints, t + 1, 0) - prompt_detail::x(joints, t, 0);
    const double dz = prompt_detail::z(joints, t + 1, 0) - prompt_detail::z(joints, t, 0);
    total += dx * std::sin(yaw) + dz * std::cos(yaw);
  }
  return total;
}

// Path length of each wrist relative to the pelvis in the body's facing frame (metres): walking or turning
// moves both wrists with the body, so only what the arms do counts.
struct WristTravel {
  double left = 0, right = 0;
};

inline WristTravel wrist_travel(const Matrix<double>& joints) {
  prompt_detail::check_joints("wrist_travel", joints);
  const auto local = [&](Index t, int j) {
    const double yaw = facing_yaw(joints, t), c = std::cos(yaw), s = std::sin(yaw);
    const double dx = joints(t, 3 * j) - joints(t, 0), dy = joints(t, 3 * j + 1) - joints(t, 1),
                 dz = joints(t, 3 * j + 2) - joints(t, 2);
    // rotate by -yaw about Y: the body's forward goes to +Z
    return std::array<double, 3>{c * dx - s * dz, dy, s * dx + c * dz};
  };
  WristTravel w;
  for (Index t = 0; t + 1 < joints.rows(); ++t)
    for (int side = 0; side < 2; ++side) {
      const int j = side == 0 ? kLeftWrist : kRightWrist;
      const auto a = local(t, j), b = local(t + 1, j);
      const double d = std::sqrt((b[0] - a[0]) * (b[0] - a[0]) + (b[1] - a[1]) * (b[1] - a[1]) + (b[2] - a[2]) * (b[2] - a[2]));
      (side == 0 ? w.left : w.right) += d;
    }
  return w;
}

enum class PromptAttribute { Turn, Hand, Direction };

inline std::string to_string(PromptAttribute a) {
  return a == PromptAttribute::Turn ? "turn" : a == PromptAttribute::Hand ? "hand" : "direction";
}

inline PromptAttribute parse_prompt_attribute(const std::string& s) {
  if (s == "turn") return PromptAttribute::Turn;
  if (s == "hand") return PromptAttribute::Hand;
  if (s == "direction") return PromptAttribute::Direction;
  throw ConfigError("prompt attribute '" + s + "' (expected turn, hand or direction)");
}

// The classes each attribute can take.
inline std::vector<std::string> prompt_classes(PromptAttribute a) {
  switch (a) {
    case PromptAttribute::Turn: return {"left", "right", "none"};
    case PromptAttribute::Hand: return {"left", "right", "both"};
    default: return {"forward", "backward", "none"};
  }
}

struct Classification {
  std::string label;
  double value = 0;  // turn: yaw change (rad); hand: left / right travel ratio; direction: displacement (m)
};

inline Classification classify_turn(const Matrix<double>& joints, const KinematicThresholds& th = {}) {
  const double y = dominant_yaw_change(joints);
  return {y > th.min_turn_rad ? "left" : y < -th.min_turn_rad ? "right" : "none", y};
}

inline Classification classify_hand(const Matrix<double>& joints, const KinematicThresholds& th = {}) {
  const WristTravel w = wrist_travel(joints);
  const double hi = std::max(w.left, w.right), lo = std::min(w.left, w.right);
  const double ratio = w.right > 0 ? w.left / w.right : (w.left > 0 ? 1e9 : 1.0);
  if (hi <= 0 || lo >= th.both_hands_ratio * hi) return {"both", ratio};
  return {w.left > w.right ? "left" : "right", ratio};
}

inline Classification classify_direction(const Matrix<double>& joints, const KinematicThresholds& th = {}) {
  const double d = root_forward_travel(joints);
  return {d > th.min_travel_m ? "forward" : d < -th.min_travel_m ? "backward" : "none", d};
}

inline Classification classify(PromptAttribute a, const Matrix<double>& joints, const KinematicThresholds& th = {}) {
  switch (a) {
    case PromptAttribute::Turn: return classify_turn(joints, th);
    case PromptAttribute::Hand: return classify_hand(joints, th);
    default: return classify_direction(joints, th);
  }
}

// ---------------------------------------------------------------------------------------------------------
// Prompt suites and their evaluation over seeds.

struct PromptCase {
  std::string prompt;
  PromptAttribute attribute = PromptAttribute::Turn;
  std::string expected;  // one of prompt_classes(attribute)
  Index frames = 120;    // 6 s at 20 fps
};

using PromptSuite = std::vector<PromptCase>;

// Phrasings of the Bandai-Namco captions (data/captions.hpp), so that a model trained on them is asked what
// it has seen; each attribute has every class but "none" (a prompt asking for no turn is not a test of one).
inline PromptSuite default_prompt_suite() {
  using A = PromptAttribute;
  return {
      {"a person walks forward, then turns left", A::Turn, "left", 120},
      {"someone walks and turns to the left", A::Turn, "left", 120},
      {"a person walks forward, then turns right", A::Turn, "right", 120},
      {"someone walks and turns to the right", A::Turn, "right", 120},
      {"a person waves their left hand", A::Hand, "left", 100},
      {"someone raises the left hand and waves", A::Hand, "left", 100},
      {"a person waves their right hand", A::Hand, "right", 100},
      {"someone raises the right hand and waves", A::Hand, "right", 100},
      {"a person waves both hands", A::Hand, "both", 100},
      {"someone raises both arms and waves", A::Hand, "both", 100},
      {"a person walks forward", A::Direction, "forward", 100},
      {"someone walks straight ahead", A::Direction, "forward", 100},
      {"a person walks backward", A::Direction, "backward", 100},
      {"someone steps backward", A::Direction, "backward", 100},
  };
}

inline void validate(const PromptSuite& suite) {
  if (suite.empty()) throw ConfigError("prompt suite: no cases");
  for (size_t i = 0; i < suite.size(); ++i) {
    const PromptCase& c = suite[i];
    const auto classes = prompt_classes(c.attribute);
    if (std::find(classes.begin(), classes.end(), c.expected) == classes.end())
      throw ConfigError("prompt suite case " + std::to_string(i) + " ('" + c.prompt + "'): expected class '" +
                                  c.expected + "' is not a class of attribute " + to_string(c.attribute));
    if (c.prompt.empty()) throw ConfigError("prompt suite case " + std::to_string(i) + ": empty prompt");
  }
}

struct PromptOutcome {
  size_t case_index = 0;
  std::uint64_t seed = 0;
  Classification predicted;
  bool correct = false;
};

struct AttributeAccuracy {
  PromptAttribute attribute = PromptAttribute::Turn;
  Index correct = 0, total = 0;
  double accuracy() const { return total > 0 ? static_cast<double>(correct) / static_cast<double>(total) : 0.0; }
};

struct PromptReport {
  std::vector<AttributeAccuracy> attributes;  // in the order of first appearance in the suite
  std::vector<PromptOutcome> outcomes;        // case by case, seed by seed
  Index correct() const {
    Index n = 0;
    for (const auto& a : attributes) n += a.correct;
    return n;
  }
  Index total() const { return static_cast<Index>(outcomes.size()); }
  double accuracy() const { return total() > 0 ? static_cast<double>(correct()) / static_cast<double>(total()) : 0.0; }
};

struct PromptEvalOptions {
  Index seeds = 4;              // samples per case, seeds first_seed .. first_seed + seeds - 1
  std::uint64_t first_seed = 0;
  KinematicThresholds thresholds;
};

// joints_of(const PromptCase&, std::vector<std::uint64_t> seeds) -> std::vector<Matrix<double>> joints [T, 66],
// one per seed (a model can generate them as one batch).
template <class JointsOf>
PromptReport evaluate_prompt_suite(JointsOf&& joints_of, const PromptSuite& suite, const PromptEvalOptions& opt = {}) {
  validate(suite);
  if (opt.seeds < 1) throw ConfigError("evaluate_prompt_suite: seeds must be >= 1, got " + std::to_string(opt.seeds));
  PromptReport rep;
  std::map<PromptAttribute, size_t> slot;
  std::vector<std::uint64_t> seeds;
  for (Index s = 0; s < opt.seeds; ++s) seeds.push_back(opt.first_seed + static_cast<std::uint64_t>(s));
  for (size_t i = 0; i < suite.size(); ++i) {
    const PromptCase& c = suite[i];
    if (!slot.count(c.attribute)) {
      slot[c.attribute] = rep.attributes.size();
      rep.attributes.push_back({c.attribute, 0, 0});
    }
    AttributeAccuracy& acc = rep.attributes[slot[c.attribute]];
    const std::vector<Matrix<double>> joints = joints_of(c, seeds);
    if (joints.size() != seeds.size())
      throw std::logic_error("evaluate_prompt_suite: the generator returned " + std::to_string(joints.size()) +
                             " motions for " + std::to_string(seeds.size()) + " seeds");
    for (size_t s = 0; s < seeds.size(); ++s) {
      PromptOutcome o{i, seeds[s], classify(c.attribute, joints[s], opt.thresholds), false};
      o.correct = o.predicted.label == c.expected;
      acc.correct += o.correct ? 1 : 0;
      acc.total += 1;
      rep.outcomes.push_back(std::move(o));
    }
  }
  return rep;
}

// A model with generate_batch(requests) (fcm::Model, fcm::AnyModel): all seeds of a case in one batch.
template <class M>
  requires requires(const M& m) { m.generate_batch(std::vector<typename M::Request>{}); }
PromptReport evaluate_prompts(const M& model, const PromptSuite& suite, const PromptEvalOptions& opt = {},
                              const typename M::Options& gen = {}) {
  return evaluate_prompt_suite(
      [&](const PromptCase& c, const std::vector<std::uint64_t>& seeds) {
        std::vector<typename M::Request> req;
        for (std::uint64_t s : seeds) req.push_back({c.prompt, c.frames, s});
        std::vector<Matrix<double>> out;
        for (auto& g : model.generate_batch(req, gen)) out.push_back(std::move(g.joints));
        return out;
      },
      suite, opt);
}

}  // namespace fcm::eval
