// Retargeting: SMPL-22 joint positions [T, 66] (metres, Y up; generated or imported) -> the rotations and
// root motion of any BVH skeleton, used as a template (its hierarchy, offsets, channels and rate).
//
// The rig map says which target joint stands for which SMPL joint (RigMap: one target joint per SMPL joint,
// or none). It comes from a preset of a rig we have real files of (rig_map_preset: "bandai", "cmu",
// "smpl22"), from the joints' names and the hierarchy (auto_rig_map, below), or from a JSON file
// (fcm/motion/rig_map_json.hpp). check_rig_map refuses a map that lacks a required joint (pelvis, both
// hips, knees and ankles, one spine joint) or whose mapped joints do not nest as the SMPL tree does (a left
// knee under the right hip), naming the joints.
//
// auto_rig_map finds only the ends of the chains by name and the rest from the hierarchy, so that the many
// ways rigs name their spines and arms (Mixamo's Spine/Spine1/Spine2 and LeftShoulder = clavicle, Unreal's
// spine_01..05 and clavicle_l, CMU's LeftShoulder = clavicle in one naming and upper arm in the other) need
// no table. Names are compared normalised: lower case, without a namespace ("mixamorig:"), a known rig
// prefix ("Bip01", "DEF-", "CC_Base_") and every character that is not a letter or digit; a side is a
// "left"/"l"/"right"/"r" at the start or end. Found by name: the pelvis ("hips", "pelvis"; else the root),
// the head ("head"), each ankle ("foot", "ankle") and wrist ("hand", "wrist"), the shallowest when several
// match ("left_ankle" over SMPL's "left_foot"). The rest by structure, where "the bone parent" of a joint is
// its nearest ancestor it does not coincide with (CMU's LHipJoint, LowerBack, Neck, LeftShoulder sit at
// their parents: zero offsets):
//   knee = the ankle's bone parent, hip = the knee's; toe = the ankle's first child that does not coincide
//   with it; elbow = the wrist's bone parent, upper arm = the elbow's, collar = the upper arm's bone parent
//   when it lies below the chest and away from it;
//   chest = the lowest common ancestor of the two wrists (where the arms branch; the head's parent for a rig
//   without arms); the spine joints S = the path pelvis -> chest (chest included, coinciding joints
//   dropped): spine1 = S.front(), spine3 = S.back(), spine2 = the middle one when |S| >= 3;
//   neck = the first joint between the chest and the head that does not coincide with the chest.
//
// Solving (per frame, target joints parent before child), direction by direction: a mapped joint j with
// mapped descendants D (the first mapped joints below it, through unmapped ones) turns so that the rest
// vector to each d in D points along the source's bone from SMPL(j) to SMPL(d):
//   |D| = 1: G_j = between(G_parent R0_j v_d, o_d) G_parent R0_j (the shortest arc from where the parent
//            carries it, so the twist is inherited, stable and continuous);
//   |D| >= 2: G_j = the rotation that best maps the unit rest vectors onto the unit source bones (Kabsch),
//            which also fixes the twist (pelvis: the hips and the spine; chest: the neck and the arms);
//   otherwise (unmapped joints, mapped ends such as the head and hands): G_j = G_parent R0_j.
// R0 is the reference pose: the template's local rotations at RetargetOptions::reference_frame (its first
// frame by default), or the BVH's zero rotations (reference_frame = -1). Unmapped joints keep it (fingers as
// the template holds them). Why not the zero rotations always: they are a T-pose in some rigs but not in
// others (Bandai's has every bone along its parent's X axis, the thighs pointing up the spine), and a
// shortest arc of nearly 180 degrees has no stable axis: the thigh's twist would flip from frame to frame.
// From a standing reference every arc is short. Only directions are copied, so the joint positions do not
// depend on the reference nor on the rest pose (T-pose, A-pose) nor on the units; only the twists of the
// chain bones do. Every mapped bone of the target points exactly where the source's does whatever its
// length, and a same-rig round trip is exact for every mapped joint.
//
// Root motion. The pelvis joint is placed at s * A * p_pelvis(t) + c * up + d(t), where A turns our axes into
// the target's (RetargetOptions::axes), s = the target's leg length / the source's (hip -> knee -> ankle, both
// sides averaged; target units per metre, so the units follow), the constant c stands the feet on the floor
// (the lowest mapped ankle or toe over the clip is at s times the source's lowest, above source_ground, above
// target_ground), and d(t), along the ground, keeps planted feet planted (RetargetOptions::plant_feet: in the
// source's contact frames the target's foot steps as the source's, scaled; d = 0 on the source's own rig). It is written into the root's position channels, or the pelvis's own
// when the root above it is an unmapped helper (Bandai's joint_Root), through the fixed rest transforms of
// the joints between.
//
// Channels. A joint's rotation channels get the Euler angles of its local rotation in their own order, each
// angle unwrapped against the previous frame and the two Euler solutions chosen by the smaller change, so a
// turn past 180 degrees stays continuous. Position channels other than the root motion keep the template's
// values (its first frame; the OFFSET when it has none). A mapped joint with fewer than three rotation
// channels cannot take a general rotation: it is treated as unmapped and listed in RetargetResult::fixed.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/motion/bvh_export.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/skeleton.hpp"

#include <Eigen/Core>
#include <Eigen/Geometry>

#include <algorithm>
#include <array>
#include <cctype>
#include <cmath>
#include <initializer_list>
#include <limits>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

// The target joint (index into Bvh::joints) standing for each SMPL joint, or -1.
struct RigMap {
  std::array<int, kNumJoints> joint{};
  std::string how;  // where it came from, for messages and reports ("preset bandai", "auto", a file)
  RigMap() { joint.fill(-1); }
};

// The SMPL joints a rig must have for a body to be retargeted onto it.
inline constexpr std::array<int, 7> kRequiredRigJoints = {0, 1, 2, 4, 5, 7, 8};  // pelvis, hips, knees, ankles

namespace retarget_detail {

inline bool is_smpl_ancestor(int a, int d) {  // a is a proper ancestor of d in kParents
  for (int p = kParents[static_cast<size_t>(d)]; p >= 0; p = kParents[static_cast<size_t>(p)])
    if (p == a) return true;
  return false;
}

// The translation of joint j in its parent's frame in the template's rest pose: the OFFSET, with position
// channels (not the root's) replaced by frame `frame`'s values (the first; none when it has no frames), as
// the file animates the bone.
inline Eigen::Vector3d rest_translation(const Bvh& bvh, int j, Index frame = 0) {
  const BvhJoint& b = bvh.joints[static_cast<size_t>(j)];
  if (b.parent < 0 || frame < 0 || frame >= bvh.frames()) return b.offset;
  return local_transform(bvh, j, frame).second;  // position channels replace the OFFSET's components
}

// World positions of the rest pose (identity rotations, rest translations), in BVH units: for what does not
// depend on rotations (which joints coincide).
inline std::vector<Eigen::Vector3d> rest_positions(const Bvh& bvh) {
  std::vector<Eigen::Vector3d> p(bvh.joints.size());
  for (size_t j = 0; j < bvh.joints.size(); ++j) {
    const int par = bvh.joints[j].parent;
    p[j] = (par < 0 ? Eigen::Vector3d::Zero() : p[static_cast<size_t>(par)]) + rest_translation(bvh, static_cast<int>(j));
  }
  return p;
}

// The size of the rest pose: the largest distance of a joint from the root (for relative tolerances).
inline double rest_extent(const std::vector<Eigen::Vector3d>& p) {
  double e = 0;
  for (const auto& x : p) e = std::max(e, (x - p[0]).norm());
  return e;
}

inline bool coincides(const Bvh&, const std::vector<Eigen::Vector3d>& rest, int a, int b, double tol) {
  return (rest[static_cast<size_t>(a)] - rest[static_cast<size_t>(b)]).norm() <= tol;
}

// The nearest proper ancestor of j that does not coincide with j (-1 if none).
inline int bone_parent(const Bvh& bvh, const std::vector<Eigen::Vector3d>& rest, int j, double tol) {
  for (int p = bvh.joints[static_cast<size_t>(j)].parent; p >= 0; p = bvh.joints[static_cast<size_t>(p)].parent)
    if (!coincides(bvh, rest, p, j, tol)) return p;
  return -1;
}

inline bool is_ancestor(const Bvh& bvh, int a, int d) {  // a is a proper ancestor of d
  for (int p = bvh.joints[static_cast<size_t>(d)].parent; p >= 0; p = bvh.joints[static_cast<size_t>(p)].parent)
    if (p == a) return true;
  return false;
}

inline int depth(const Bvh& bvh, int j) {
  int d = 0;
  for (int p = bvh.joints[static_cast<size_t>(j)].parent; p >= 0; p = bvh.joints[static_cast<size_t>(p)].parent) ++d;
  return d;
}

// Joints from `from` (exclusive) down to `to` (inclusive); empty unless from is an ancestor of to.
inline std::vector<int> path_down(const Bvh& bvh, int from, int to) {
  std::vector<int> up;
  for (int x = to; x >= 0 && x != from; x = bvh.joints[static_cast<size_t>(x)].parent) up.push_back(x);
  if (from >= 0 && !is_ancestor(bvh, from, to)) return {};
  return {up.rbegin(), up.rend()};
}

inline int common_ancestor(const Bvh& bvh, int a, int b) {
  for (int x = a; x >= 0; x = bvh.joints[static_cast<size_t>(x)].parent)
    if (x == b || is_ancestor(bvh, x, b)) return x;
  return -1;
}

inline bool has_prefix(std::string_view s, std::string_view p) { return s.substr(0, p.size()) == p; }

// Lower case, letters and digits only, without a namespace or a known rig prefix.
inline std::string normalise_name(std::string_view name) {
  const size_t colon = name.rfind(':');
  if (colon != std::string_view::npos) name.remove_prefix(colon + 1);
  std::string s;
  for (char c : name)
    if (std::isalnum(static_cast<unsigned char>(c))) s += static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  for (std::string_view p : {"mixamorig", "bip001", "bip01", "ccbase", "def"}) {
    if (has_prefix(s, p) && s.size() > p.size()) {
      s.erase(0, p.size());
      while (!s.empty() && std::isdigit(static_cast<unsigned char>(s[0])) && p == "mixamorig") s.erase(0, 1);
      break;
    }
  }
  return s;
}

// Side of a normalised name against a base: +1 left, -1 right, 0 no match.
inline int sided_match(const std::string& n, std::string_view base) {
  for (auto [tok, side] : {std::pair<std::string_view, int>{"left", 1}, {"right", -1}, {"l", 1}, {"r", -1}}) {
    if (n.size() == tok.size() + base.size()) {
      if (has_prefix(n, tok) && std::string_view(n).substr(tok.size()) == base) return side;
      if (has_prefix(n, base) && std::string_view(n).substr(base.size()) == tok) return side;
    }
  }
  return 0;
}

// The shallowest joint whose name matches one of `bases` on `side` (0: unsided, exact), or -1.
inline int find_by_name(const Bvh& bvh, std::initializer_list<std::string_view> bases, int side) {
  int best = -1;
  for (size_t j = 0; j < bvh.joints.size(); ++j) {
    const std::string n = normalise_name(bvh.joints[j].name);
    bool hit = false;
    for (std::string_view b : bases) hit = hit || (side == 0 ? n == b : sided_match(n, b) == side);
    if (hit && (best < 0 || depth(bvh, static_cast<int>(j)) < depth(bvh, best))) best = static_cast<int>(j);
  }
  return best;
}

// The first child of j that does not coincide with it, or -1.
inline int first_apart_child(const Bvh& bvh, const std::vector<Eigen::Vector3d>& rest, int j, double tol) {
  for (int c : bvh.children(j))
    if (!coincides(bvh, rest, c, j, tol)) return c;
  return -1;
}

}  // namespace retarget_detail

// Maps SMPL joint `smpl` to target joint `target`, which then stands for no other SMPL joint.
inline void assign_rig_joint(RigMap& m, int smpl, int target) {
  for (int& x : m.joint)
    if (x == target) x = -1;
  m.joint[static_cast<size_t>(smpl)] = target;
}

// The joint names of the rig map, for messages ("left_knee = LowerLeg_L").
inline std::string describe_rig_map(const Bvh& bvh, const RigMap& m) {
  std::string s;
  for (int j = 0; j < kNumJoints; ++j) {
    const int t = m.joint[static_cast<size_t>(j)];
    if (t < 0) continue;
    if (!s.empty()) s += ", ";
    s += std::string(kJointNames[static_cast<size_t>(j)]) + " = " + bvh.joints[static_cast<size_t>(t)].name;
  }
  return s;
}

// Refuses a map that cannot carry a body: ConfigError naming `source` and the joint.
inline void check_rig_map(const Bvh& bvh, const RigMap& m, const std::string& source = "<rig>") {
  const std::string who = "rig '" + source + "' (map: " + m.how + ")";
  const int n = static_cast<int>(bvh.joints.size());
  for (int j = 0; j < kNumJoints; ++j) {
    const int t = m.joint[static_cast<size_t>(j)];
    if (t < -1 || t >= n)
      throw ConfigError(who + ": " + kJointNames[static_cast<size_t>(j)] + " maps to joint index " + std::to_string(t) +
                        ", outside the rig's " + std::to_string(n) + " joints");
  }
  for (int r : kRequiredRigJoints)
    if (m.joint[static_cast<size_t>(r)] < 0)
      throw ConfigError(who + ": no joint for the required " + std::string(kJointNames[static_cast<size_t>(r)]) +
                        " (give it in a JSON map: {\"joints\": {\"<rig joint>\": \"" + kJointNames[static_cast<size_t>(r)] + "\"}})");
  if (m.joint[3] < 0 && m.joint[6] < 0 && m.joint[9] < 0)
    throw ConfigError(who + ": no spine joint (spine1, spine2 or spine3) is mapped; the spine is required");
  for (int a = 0; a < kNumJoints; ++a)
    for (int b = a + 1; b < kNumJoints; ++b)
      if (m.joint[static_cast<size_t>(a)] >= 0 && m.joint[static_cast<size_t>(a)] == m.joint[static_cast<size_t>(b)])
        throw ConfigError(who + ": joint '" + bvh.joints[static_cast<size_t>(m.joint[static_cast<size_t>(a)])].name +
                          "' stands for both " + kJointNames[static_cast<size_t>(a)] + " and " + kJointNames[static_cast<size_t>(b)]);
  // Nesting: the nearest mapped ancestor of a mapped joint must stand for an SMPL ancestor of it.
  std::vector<int> smpl_of(static_cast<size_t>(n), -1);
  for (int j = 0; j < kNumJoints; ++j)
    if (m.joint[static_cast<size_t>(j)] >= 0) smpl_of[static_cast<size_t>(m.joint[static_cast<size_t>(j)])] = j;
  for (int t = 0; t < n; ++t) {
    const int s = smpl_of[static_cast<size_t>(t)];
    if (s < 0) continue;
    int p = bvh.joints[static_cast<size_t>(t)].parent;
    while (p >= 0 && smpl_of[static_cast<size_t>(p)] < 0) p = bvh.joints[static_cast<size_t>(p)].parent;
    if (p < 0) {
      if (s != 0)
        throw ConfigError(who + ": '" + bvh.joints[static_cast<size_t>(t)].name + "' (" + kJointNames[static_cast<size_t>(s)] +
                          ") is not below the joint mapped to the pelvis");
      continue;
    }
    const int ps = smpl_of[static_cast<size_t>(p)];
    if (!retarget_detail::is_smpl_ancestor(ps, s))
      throw ConfigError(who + ": '" + bvh.joints[static_cast<size_t>(t)].name + "' (" + kJointNames[static_cast<size_t>(s)] +
                        ") hangs below '" + bvh.joints[static_cast<size_t>(p)].name + "' (" + kJointNames[static_cast<size_t>(ps)] +
                        "), which is not above " + kJointNames[static_cast<size_t>(s)] + " in the SMPL skeleton");
  }
}

// The map of a rig we have real files of: "bandai", "cmu" (either naming) or "smpl22": the one-to-one joints
// of the importer's presets (fcm/motion/bvh_map.hpp); the joints it makes as midpoints (Bandai's spine2,
// CMU's spine2 and collars) stay unmapped. FormatError when the rig lacks the preset's joints.
inline RigMap rig_map_preset(const Bvh& bvh, std::string_view preset, const std::string& source = "<rig>") {
  const JointMap jm = joint_map_preset(preset);
  const ResolvedJointMap r = resolve_joint_map(jm, bvh, source);
  RigMap m;
  m.how = "preset " + std::string(preset) + " (" + r.naming + ")";
  for (int j = 0; j < kNumJoints; ++j) {
    const auto& terms = r.terms[static_cast<size_t>(j)];
    if (terms.size() == 1) m.joint[static_cast<size_t>(j)] = terms[0].first;
  }
  return m;
}

// The map found from the names of the chain ends and the hierarchy (see the header comment). Whatever it
// cannot find stays -1; check_rig_map then says which required joint is missing. `given` (target joint per
// SMPL joint, -1 = find it) fixes joints in advance: a given ankle or wrist is where its chain is followed
// from, so naming the ends of an unusual rig is enough.
inline RigMap auto_rig_map(const Bvh& bvh, std::array<int, kNumJoints> given = [] {
  std::array<int, kNumJoints> a{};
  a.fill(-1);
  return a;
}()) {
  namespace d = retarget_detail;
  RigMap m;
  m.how = "auto";
  if (bvh.joints.empty()) return m;
  const std::vector<Eigen::Vector3d> rest = d::rest_positions(bvh);
  const double tol = 1e-6 * std::max(d::rest_extent(rest), 1e-12);
  auto set = [&](int smpl, int t) {
    if (t >= 0) m.joint[static_cast<size_t>(smpl)] = t;
  };
  auto or_given = [&](int smpl, int found) { return given[static_cast<size_t>(smpl)] >= 0 ? given[static_cast<size_t>(smpl)] : found; };
  int pelvis = or_given(0, d::find_by_name(bvh, {"hips", "pelvis"}, 0));
  if (pelvis < 0) pelvis = 0;
  set(0, pelvis);
  auto below = [&](int t) { return t >= 0 && d::is_ancestor(bvh, pelvis, t) ? t : -1; };
  const int head = or_given(15, below(d::find_by_name(bvh, {"head"}, 0)));
  set(15, head);
  // Legs: ankle by name, knee and hip above it, toe below it.
  for (int side : {1, -1}) {
    const bool left = side > 0;
    const int ankle = or_given(left ? 7 : 8, below(d::find_by_name(bvh, {"foot", "ankle"}, side)));
    if (ankle < 0) continue;
    set(left ? 7 : 8, ankle);
    const int knee = or_given(left ? 4 : 5, below(d::bone_parent(bvh, rest, ankle, tol)));
    set(left ? 4 : 5, knee);
    if (knee >= 0 && knee != pelvis) set(left ? 1 : 2, or_given(left ? 1 : 2, below(d::bone_parent(bvh, rest, knee, tol))));
    if (m.joint[left ? 1 : 2] == pelvis) m.joint[left ? 1 : 2] = -1;
    int toe = d::find_by_name(bvh, {"toebase", "toe", "toes", "ball", "toe0"}, side);
    if (toe < 0 || !d::is_ancestor(bvh, ankle, toe)) toe = d::first_apart_child(bvh, rest, ankle, tol);
    set(left ? 10 : 11, toe);
  }
  // Arms: wrist by name, elbow and upper arm above it.
  std::array<int, 2> wrist{-1, -1}, upper{-1, -1};
  for (int side : {1, -1}) {
    const size_t k = side > 0 ? 0 : 1;
    wrist[k] = or_given(side > 0 ? 20 : 21, below(d::find_by_name(bvh, {"hand", "wrist"}, side)));
    if (wrist[k] < 0) continue;
    const int elbow = or_given(side > 0 ? 18 : 19, below(d::bone_parent(bvh, rest, wrist[k], tol)));
    if (elbow < 0) continue;
    upper[k] = or_given(side > 0 ? 16 : 17, below(d::bone_parent(bvh, rest, elbow, tol)));
    set(side > 0 ? 20 : 21, wrist[k]);
    set(side > 0 ? 18 : 19, elbow);
    set(side > 0 ? 16 : 17, upper[k]);
  }
  // The chest: where the arms branch (or the head's bone parent without arms).
  int chest = -1;
  if (wrist[0] >= 0 && wrist[1] >= 0) chest = d::common_ancestor(bvh, wrist[0], wrist[1]);
  else if (head >= 0) chest = d::bone_parent(bvh, rest, head, tol);
  if (chest >= 0 && chest != pelvis && d::is_ancestor(bvh, pelvis, chest)) {
    std::vector<int> spine;
    int prev = pelvis;
    for (int j : d::path_down(bvh, pelvis, chest))
      if (!d::coincides(bvh, rest, j, prev, tol)) {
        spine.push_back(j);
        prev = j;
      }
    if (!spine.empty()) {
      set(9, spine.back());
      if (spine.size() >= 2) set(3, spine.front());
      if (spine.size() >= 3) set(6, spine[spine.size() / 2 - (spine.size() % 2 == 0 ? 1 : 0)]);
      chest = spine.back();
    }
    // Collars: the upper arm's bone parent, below the chest and away from it.
    for (size_t k = 0; k < 2; ++k) {
      if (upper[k] < 0) continue;
      const int c = d::bone_parent(bvh, rest, upper[k], tol);
      if (c >= 0 && c != chest && d::is_ancestor(bvh, chest, c) && !d::coincides(bvh, rest, c, chest, tol)) set(k == 0 ? 13 : 14, c);
    }
    if (head >= 0 && d::is_ancestor(bvh, chest, head))
      for (int j : d::path_down(bvh, chest, head)) {
        if (j == head) break;
        if (!d::coincides(bvh, rest, j, chest, tol)) {
          set(12, j);
          break;
        }
      }
  }
  // On a rig without clavicles the upper arm's bone parent may be the chest itself: not an upper arm then.
  for (int k : {16, 17})
    if (m.joint[static_cast<size_t>(k)] >= 0 && m.joint[static_cast<size_t>(k)] == m.joint[9]) m.joint[static_cast<size_t>(k)] = -1;
  // What was given wins.
  for (int j = 0; j < kNumJoints; ++j)
    if (given[static_cast<size_t>(j)] >= 0) assign_rig_joint(m, j, given[static_cast<size_t>(j)]);
  return m;
}

// Metres per unit of a rig, guessed from its leg length (hip -> knee -> ankle, both sides averaged; a human's
// is about 0.8 m): the unit among metres, centimetres, millimetres, inches and the CMU files' (1/0.45) inch
// that makes it closest to 0.8 m (by ratio). Tells apart the units of every rig we have files of.
inline double guess_metres_per_unit(const Bvh& bvh, const RigMap& map) {
  const std::vector<Eigen::Vector3d> rest = retarget_detail::rest_positions(bvh);
  double leg = 0;
  for (auto [h, k, a] : {std::array<int, 3>{1, 4, 7}, std::array<int, 3>{2, 5, 8}}) {
    const int th = map.joint[static_cast<size_t>(h)], tk = map.joint[static_cast<size_t>(k)], ta = map.joint[static_cast<size_t>(a)];
    if (th < 0 || tk < 0 || ta < 0) throw ConfigError("guess_metres_per_unit: the rig map lacks a hip, knee or ankle");
    leg += 0.5 * ((rest[static_cast<size_t>(tk)] - rest[static_cast<size_t>(th)]).norm() +
                  (rest[static_cast<size_t>(ta)] - rest[static_cast<size_t>(tk)]).norm());
  }
  if (!(leg > 0)) throw ConfigError("guess_metres_per_unit: the rig's legs have zero length");
  double best = 1, err = std::numeric_limits<double>::infinity();
  for (double u : {1.0, 0.01, 0.001, 0.0254, 0.0254 / 0.45}) {
    const double e = std::abs(std::log(leg * u / 0.8));
    if (e < err) {
      err = e;
      best = u;
    }
  }
  return best;
}

// The importer's JointMap (fcm/motion/bvh_map.hpp) for a rig mapped by a RigMap, so that any rig's clips read
// into SMPL-22 (CLI: --skeleton auto): mapped joints one to one; a missing spine2, neck or collar is the
// midpoint of the joints either side of it (spine1-spine3, spine3-head, spine3-shoulder), as the presets
// make Bandai's spine2 and CMU's collars. FormatError naming `source` and the joint when a joint that has no
// such stand-in (a limb joint, the toes, the head) is missing.
inline JointMap import_map_from_rig(const Bvh& bvh, const RigMap& m, double metres_per_unit, const std::string& source = "<rig>") {
  if (!(metres_per_unit > 0)) throw ConfigError("import_map_from_rig: metres_per_unit must be positive");
  auto name = [&](int smpl) { return bvh.joints[static_cast<size_t>(m.joint[static_cast<size_t>(smpl)])].name; };
  auto has = [&](int smpl) { return m.joint[static_cast<size_t>(smpl)] >= 0; };
  JointNaming n;
  n.name = "auto (" + m.how + ")";
  const std::array<std::array<int, 3>, 5> stand_ins = {{{6, 3, 9}, {12, 9, 15}, {13, 9, 16}, {14, 9, 17}, {3, 0, 9}}};
  for (int j = 0; j < kNumJoints; ++j) {
    if (has(j)) {
      n.sources[static_cast<size_t>(j)] = {JointTerm{name(j), 1.0}};
      continue;
    }
    bool made = false;
    for (const auto& [joint, a, b] : stand_ins)
      if (joint == j && has(a) && has(b)) {
        n.sources[static_cast<size_t>(j)] = {JointTerm{name(a), 0.5}, JointTerm{name(b), 0.5}};
        made = true;
      }
    if (!made)
      throw FormatError("BVH '" + source + "': no joint found for " + kJointNames[static_cast<size_t>(j)] + " (map " + m.how +
                        "), which reading the clip as SMPL-22 needs: give a JSON map");
  }
  JointMap jm;
  jm.name = "auto";
  jm.namings.push_back(std::move(n));
  jm.unit_scale = metres_per_unit;
  jm.fps_snap_tolerance = 0.01;
  return jm;
}

struct RetargetOptions {
  double source_fps = kFps;                            // rate of the input joints
  double fps = 0;                                      // output rate; <= 0: the template's own
  bool scale_by_legs = true;                           // s = leg-length ratio; false: s = 1 / target_unit
  double target_unit = 0;                              // metres per target unit, for scale_by_legs = false
  Eigen::Matrix3d axes = Eigen::Matrix3d::Identity();  // our axes (Y up) -> the target's
  double source_ground = 0;                            // the input's floor height (metres)
  double target_ground = 0;                            // the target's floor height (its units, along up)
  int reference_frame = 0;  // the template's frame whose rotations are the reference pose; -1: zero rotations
  // The pelvis joint turns the body: with the up axis as the middle of its Euler order (Bandai's Hips ZXY with
  // X up, CMU's root ZYX) every heading of +-90 degrees is a gimbal lock, where two channels swing through 180
  // degrees within a frame (Bandai's own turning clips do). Unless kept, such an order is rewritten to the one
  // farthest from gimbal lock at every heading (the heading is then one channel, continuous through any
  // number of turns). Reported in RetargetResult::reordered.
  bool keep_channel_orders = false;
  // Planted feet stay planted: in the frames where a source toe is on the floor (within contact_height of its
  // lowest) and slow (below contact_speed, m/s), the pelvis moves along the ground so that the target's foot
  // slides no more than the source's (scaled). The legs' proportions differ between rigs, so the scaled
  // pelvis path alone lets planted feet drift (about twice the source's speed onto the CMU rigs). The path
  // then follows the target's own stride instead of exactly s times the source's.
  bool plant_feet = true;
  double contact_height = 0.05;  // metres, source
  double contact_speed = 0.25;   // metres per second, source
};

struct RetargetResult {
  Bvh bvh;                         // the template's skeleton, animated
  double scale = 0;                // s: target units per source metre
  double fps = 0;                  // the output rate
  std::vector<std::string> unmapped;  // target joints that kept their reference rotation
  std::vector<std::string> fixed;     // mapped joints without three rotation channels (kept at rest)
  std::string reordered;              // "Hips: ZXY -> YXZ" when the pelvis's rotation order was rewritten
};

namespace retarget_detail {

inline std::optional<std::array<int, 3>> rotation_order(const BvhJoint& b) {
  std::array<int, 3> o{};
  int n = 0;
  for (BvhChannel c : b.channels)
    if (is_rotation(c)) {
      if (n == 3) return std::nullopt;
      o[static_cast<size_t>(n++)] = channel_axis(c);
    }
  if (n != 3) return std::nullopt;
  return o;
}

inline double leg_length(const std::array<Eigen::Vector3d, kNumJoints>& p) {
  double l = 0;
  for (auto [h, k, a] : {std::array<int, 3>{1, 4, 7}, std::array<int, 3>{2, 5, 8}})
    l += (p[static_cast<size_t>(k)] - p[static_cast<size_t>(h)]).norm() + (p[static_cast<size_t>(a)] - p[static_cast<size_t>(k)]).norm();
  return 0.5 * l;
}

}  // namespace retarget_detail

// Joints [T, 66] (metres, Y up, opt.source_fps) onto the template `target` through `map`.
inline RetargetResult retarget(const Matrix<double>& joints, const Bvh& target, const RigMap& map,
                               const RetargetOptions& opt = {}, const std::string& source = "<rig>") {
  namespace d = retarget_detail;
  const std::string who = "retarget onto '" + source + "'";
  if (joints.cols() != 3 * kNumJoints || joints.rows() < 1)
    throw ShapeError(who + ": joints must be [T, 66] (22 joints x, y, z per frame) with T >= 1, got " + shape_of(joints));
  const std::ptrdiff_t bad = fcm::detail::first_nonfinite(joints.data(), joints.size());
  if (bad >= 0)
    throw ShapeError(who + ": non-finite joint coordinate at frame " + std::to_string(bad / joints.cols()) + ", joint " +
                     std::to_string((bad % joints.cols()) / 3));
  if (!(opt.source_fps > 0) || !std::isfinite(opt.source_fps))
    throw ConfigError(who + ": RetargetOptions::source_fps must be positive, got " + std::to_string(opt.source_fps));
  if (!std::isfinite(opt.fps)) throw ConfigError(who + ": RetargetOptions::fps must be finite");
  if (!opt.scale_by_legs && !(opt.target_unit > 0))
    throw ConfigError(who + ": RetargetOptions::target_unit (metres per unit) must be positive when scale_by_legs is off");
  if (!opt.axes.allFinite() || !(opt.axes * opt.axes.transpose()).isIdentity(1e-9) || opt.axes.determinant() < 0)
    throw ConfigError(who + ": RetargetOptions::axes must be a rotation matrix");
  target.validate(who);
  check_rig_map(target, map, source);

  const size_t nj = target.joints.size();
  RetargetResult res;
  res.fps = opt.fps > 0 ? opt.fps : source_fps(target.frame_time, 0.01);
  const Matrix<double> src = resample_linear(joints, opt.source_fps, res.fps);
  const Index nf = src.rows();

  std::vector<int> smpl_of(nj, -1);
  for (int j = 0; j < kNumJoints; ++j)
    if (map.joint[static_cast<size_t>(j)] >= 0) smpl_of[static_cast<size_t>(map.joint[static_cast<size_t>(j)])] = j;
  std::vector<std::optional<std::array<int, 3>>> order(nj);
  for (size_t t = 0; t < nj; ++t) {
    order[t] = d::rotation_order(target.joints[t]);
    if (smpl_of[t] < 0) res.unmapped.push_back(target.joints[t].name);
  }
  const int pelvis = map.joint[0];
  if (!order[static_cast<size_t>(pelvis)])
    throw ConfigError(who + ": the pelvis joint '" + target.joints[static_cast<size_t>(pelvis)].name +
                      "' needs three rotation channels to turn the body");

  // The reference pose (translations and rotations), and for each mapped joint its first mapped descendants
  // with the vectors to them in its own frame (through the reference rotations of the joints between).
  const Index ref = opt.reference_frame;
  if (ref < -1 || (ref >= 0 && target.frames() > 0 && ref >= target.frames()))
    throw ConfigError(who + ": RetargetOptions::reference_frame " + std::to_string(ref) + " is not a frame of the template (" +
                      std::to_string(target.frames()) + " frames; -1 for the zero rotations)");
  std::vector<Eigen::Vector3d> trans(nj);
  std::vector<Eigen::Matrix3d> r0(nj, Eigen::Matrix3d::Identity());
  for (size_t t = 0; t < nj; ++t) {
    trans[t] = d::rest_translation(target, static_cast<int>(t), ref);
    if (ref >= 0 && ref < target.frames()) r0[t] = local_transform(target, static_cast<int>(t), ref).first;
  }
  // A joint that cannot rotate in general (fewer than three rotation channels) keeps its reference rotation;
  // written back through its own channels that is exact only if the rotation is about them: the zero
  // rotation then, for such joints.
  for (size_t t = 0; t < nj; ++t)
    if (!order[t]) r0[t].setIdentity();
  struct Aim {
    int smpl;
    Eigen::Vector3d rest;  // in the joint's own frame (reference rotations between)
  };
  std::vector<std::vector<Aim>> aims(nj);
  for (size_t t = 0; t < nj; ++t) {
    if (smpl_of[t] < 0) continue;
    auto walk = [&](auto& self, int c, const Eigen::Vector3d& at, const Eigen::Matrix3d& frame) -> void {
      const Eigen::Vector3d here = at + frame * trans[static_cast<size_t>(c)];
      if (smpl_of[static_cast<size_t>(c)] >= 0) {
        if (here.norm() > 1e-12) aims[t].push_back({smpl_of[static_cast<size_t>(c)], here});
        return;
      }
      for (int g : target.children(c)) self(self, g, here, frame * r0[static_cast<size_t>(c)]);
    };
    for (int c : target.children(static_cast<int>(t))) walk(walk, c, Eigen::Vector3d::Zero(), Eigen::Matrix3d::Identity());
  }
  // The reference pose's world positions (root at its offset), for the leg lengths and the root carrier.
  std::vector<Eigen::Vector3d> ref_pos(nj);
  std::vector<Eigen::Matrix3d> ref_rot(nj);
  for (size_t t = 0; t < nj; ++t) {
    const int par = target.joints[t].parent;
    if (par < 0) {
      ref_pos[t] = target.joints[t].offset;
      ref_rot[t] = r0[t];
    } else {
      ref_pos[t] = ref_pos[static_cast<size_t>(par)] + ref_rot[static_cast<size_t>(par)] * trans[t];
      ref_rot[t] = ref_rot[static_cast<size_t>(par)] * r0[t];
    }
  }
  // Solved joints turn toward their descendants; a mapped joint that would but cannot (fewer than three
  // rotation channels) stays at rest and is reported.
  std::vector<bool> solved(nj, false);
  for (size_t t = 0; t < nj; ++t) {
    solved[t] = smpl_of[t] >= 0 && !aims[t].empty() && order[t].has_value();
    if (smpl_of[t] >= 0 && !aims[t].empty() && !order[t]) res.fixed.push_back(target.joints[t].name);
  }

  // The scale: leg lengths of the reference pose against the source's (median over frames).
  if (opt.scale_by_legs) {
    std::array<Eigen::Vector3d, kNumJoints> rp{};
    for (int j : {1, 2, 4, 5, 7, 8}) rp[static_cast<size_t>(j)] = ref_pos[static_cast<size_t>(map.joint[static_cast<size_t>(j)])];
    std::vector<double> ls(static_cast<size_t>(nf));
    for (Index f = 0; f < nf; ++f) {
      std::array<Eigen::Vector3d, kNumJoints> sp{};
      for (int j : {1, 2, 4, 5, 7, 8}) sp[static_cast<size_t>(j)] = src.block<1, 3>(f, 3 * j).transpose();
      ls[static_cast<size_t>(f)] = d::leg_length(sp);
    }
    const double lsrc = detail::median_of(std::move(ls)), ltgt = d::leg_length(rp);
    if (!(lsrc > 0) || !(ltgt > 0))
      throw ConfigError(who + ": zero leg length (" + (lsrc > 0 ? "target rest pose" : "source motion") + ")");
    res.scale = ltgt / lsrc;
  } else {
    res.scale = 1.0 / opt.target_unit;
  }
  const Eigen::Vector3d up = opt.axes * Eigen::Vector3d::UnitY();

  // Where the root motion goes: the root's position channels when the pelvis is the root or the root is an
  // unmapped helper without them being the pelvis's; else the pelvis's own.
  const BvhJoint& pj = target.joints[static_cast<size_t>(pelvis)];
  auto has_positions = [](const BvhJoint& b) {
    int n = 0;
    for (BvhChannel c : b.channels) n += is_rotation(c) ? 0 : 1;
    return n == 3;
  };
  int carrier = -1;
  if (pelvis == 0 && has_positions(pj)) carrier = 0;
  else if (pelvis != 0 && has_positions(pj)) carrier = pelvis;
  else if (pelvis != 0 && has_positions(target.joints[0])) carrier = 0;
  if (carrier < 0)
    throw ConfigError(who + ": neither the root '" + target.joints[0].name + "' nor the pelvis joint '" + pj.name +
                      "' has Xposition, Yposition and Zposition channels to carry the root motion");

  // The pelvis's rotation order (see keep_channel_orders): the order's middle angle over the reference pose
  // turned to every heading (15-degree steps); the template's order unless it comes within 30 degrees of
  // gimbal lock, else the order that stays farthest from it.
  res.bvh = target;
  if (!opt.keep_channel_orders) {
    const auto& po = *order[static_cast<size_t>(pelvis)];
    const int par = target.joints[static_cast<size_t>(pelvis)].parent;
    const Eigen::Vector3d u = (par < 0 ? Eigen::Matrix3d::Identity() : ref_rot[static_cast<size_t>(par)]).transpose() * up;
    auto worst_middle = [&](const std::array<int, 3>& o) {
      double w = 0;
      for (int k = 0; k < 24; ++k) {
        const Eigen::Matrix3d r = Eigen::AngleAxisd(k * detail::kPi / 12, u).toRotationMatrix() * r0[static_cast<size_t>(pelvis)];
        w = std::max(w, std::abs(euler_from_matrix(r, o)[1]));
      }
      return w;
    };
    if (worst_middle(po) > detail::kPi / 3) {
      std::array<int, 3> chosen = po;
      double best = worst_middle(po);
      int up_axis = 0;
      u.cwiseAbs().maxCoeff(&up_axis);
      for (const std::array<int, 3>& cand : {std::array<int, 3>{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}}) {
        // Of orders about as far from the lock, one with the heading first (as our own exporter's root YXZ).
        const double w = worst_middle(cand) + (cand[0] == up_axis ? 0.0 : 0.1);
        if (w < best - 1e-9) {
          best = w;
          chosen = cand;
        }
      }
      auto name = [](const std::array<int, 3>& o) {
        return std::string{static_cast<char>('X' + o[0]), static_cast<char>('X' + o[1]), static_cast<char>('X' + o[2])};
      };
      res.reordered = target.joints[static_cast<size_t>(pelvis)].name + ": " + name(po) + " -> " + name(chosen);
      int r = 0;
      for (BvhChannel& ch : res.bvh.joints[static_cast<size_t>(pelvis)].channels)
        if (is_rotation(ch)) ch = rotation_channel(chosen[static_cast<size_t>(r++)]);
      order[static_cast<size_t>(pelvis)] = chosen;
    }
  }

  // Per frame: world rotations and positions; twice, the second with the floor correction c.
  std::vector<Eigen::Matrix3d> g(nj);
  std::vector<Eigen::Vector3d> pos(nj);
  Matrix<double> rot_local(nf, 9 * static_cast<Index>(nj));
  Matrix<double> trans_local(nf, 3 * static_cast<Index>(nj));
  // The feet the planted-feet correction follows: the target's mapped toes, else its ankles.
  std::array<int, 2> foot{map.joint[10] >= 0 ? map.joint[10] : map.joint[7], map.joint[11] >= 0 ? map.joint[11] : map.joint[8]};
  std::vector<Eigen::Vector3d> shift(static_cast<size_t>(nf), Eigen::Vector3d::Zero());  // added to the pelvis
  Matrix<double> foot_at(nf, 6);  // the two feet's world positions per frame
  auto solve = [&](double c, double* lowest_foot) {
    double lowest = std::numeric_limits<double>::infinity();
    for (Index f = 0; f < nf; ++f) {
      auto sp = [&](int j) { return Eigen::Vector3d(src.block<1, 3>(f, 3 * j).transpose()); };
      const Eigen::Vector3d q = res.scale * (opt.axes * sp(0)) + c * up + shift[static_cast<size_t>(f)];
      for (size_t t = 0; t < nj; ++t) {
        const int par = target.joints[t].parent;
        const Eigen::Matrix3d gp = par < 0 ? Eigen::Matrix3d::Identity() : g[static_cast<size_t>(par)];
        const Eigen::Vector3d pp = par < 0 ? Eigen::Vector3d::Zero() : pos[static_cast<size_t>(par)];
        Eigen::Vector3d tl = trans[t];
        if (par < 0) tl = target.joints[t].offset;
        if (static_cast<int>(t) == carrier) {
          if (carrier == pelvis) {
            tl = gp.transpose() * (q - pp);
          } else {  // the root carries it: the pelvis sits at a fixed vector from it (reference rotations between)
            tl = q - (ref_pos[static_cast<size_t>(pelvis)] - ref_pos[0]);
          }
        }
        pos[t] = pp + gp * tl;
        Eigen::Matrix3d gj = gp * r0[t];
        if (solved[t]) {
          const int self = smpl_of[t];
          if (aims[t].size() == 1) {
            const Eigen::Vector3d o = opt.axes * (sp(aims[t][0].smpl) - sp(self));
            gj = detail::between_matrix(gj * aims[t][0].rest, o) * gj;
          } else {
            std::vector<Eigen::Vector3d> from, to;
            for (const Aim& a : aims[t]) {
              const Eigen::Vector3d o = opt.axes * (sp(a.smpl) - sp(self));
              if (o.norm() < 1e-12) continue;
              from.push_back(a.rest.normalized());
              to.push_back(o.normalized());
            }
            if (from.size() >= 2) gj = detail::best_rotation(from, to);
            else if (from.size() == 1) gj = detail::between_matrix(gj * from[0], to[0]) * gj;
          }
        }
        g[t] = gj;
        const Eigen::Matrix3d r = gp.transpose() * gj;
        for (int k = 0; k < 9; ++k) rot_local(f, 9 * static_cast<Index>(t) + k) = r(k % 3, k / 3);
        trans_local.block<1, 3>(f, 3 * static_cast<Index>(t)) = tl.transpose();
        if (smpl_of[t] == 7 || smpl_of[t] == 8 || smpl_of[t] == 10 || smpl_of[t] == 11) lowest = std::min(lowest, pos[t].dot(up));
        for (int k = 0; k < 2; ++k)
          if (static_cast<int>(t) == foot[static_cast<size_t>(k)]) foot_at.block<1, 3>(f, 3 * k) = pos[t].transpose();
      }
    }
    if (lowest_foot) *lowest_foot = lowest;
  };
  double achieved = 0;
  solve(0.0, &achieved);
  double src_lowest = std::numeric_limits<double>::infinity();
  for (Index f = 0; f < nf; ++f)
    for (int j : {7, 8, 10, 11})
      if (map.joint[static_cast<size_t>(j)] >= 0) src_lowest = std::min(src_lowest, src(f, 3 * j + 1));
  const double c = res.scale * (src_lowest - opt.source_ground) + opt.target_ground - achieved;
  solve(c, nullptr);
  if (opt.plant_feet && nf > 1) {
    // Where the source's toe is planted (low and slow), the target's foot should move only as the source's
    // does: the pelvis is shifted along the ground by what the planted foot (both: their mean) would slide
    // beyond that.
    double low = std::numeric_limits<double>::infinity();
    for (Index f = 0; f < nf; ++f)
      for (int j : {10, 11}) low = std::min(low, src(f, 3 * j + 1));
    const Eigen::Matrix3d flat = Eigen::Matrix3d::Identity() - up * up.transpose();
    Eigen::Vector3d total = Eigen::Vector3d::Zero();
    for (Index f = 1; f < nf; ++f) {
      Eigen::Vector3d slide = Eigen::Vector3d::Zero();
      int planted = 0;
      for (int k = 0; k < 2; ++k) {
        const int j = 10 + k;
        const double step = std::hypot(src(f, 3 * j) - src(f - 1, 3 * j), src(f, 3 * j + 2) - src(f - 1, 3 * j + 2));
        const bool contact = src(f, 3 * j + 1) < low + opt.contact_height && src(f - 1, 3 * j + 1) < low + opt.contact_height &&
                             step * res.fps < opt.contact_speed;
        if (!contact) continue;
        // The target foot's step beyond the source's own (scaled): a same-rig retarget corrects nothing.
        const int sj = map.joint[static_cast<size_t>(10 + k)] >= 0 ? 10 + k : 7 + k;
        const Eigen::Vector3d src_step = res.scale * (opt.axes * (src.block<1, 3>(f, 3 * sj) - src.block<1, 3>(f - 1, 3 * sj)).transpose());
        slide += flat * ((foot_at.block<1, 3>(f, 3 * k) - foot_at.block<1, 3>(f - 1, 3 * k)).transpose() - src_step);
        ++planted;
      }
      if (planted) total -= slide / planted;
      shift[static_cast<size_t>(f)] = total;
    }
    solve(c, nullptr);
  }

  // Channels.
  res.bvh.frame_time = 1.0 / res.fps;
  res.bvh.motion.resize(nf, target.channel_count());
  std::vector<Eigen::Vector3d> prev(nj);
  for (Index f = 0; f < nf; ++f) {
    for (size_t t = 0; t < nj; ++t) {
      const BvhJoint& b = res.bvh.joints[t];
      Eigen::Matrix3d r;
      for (int k = 0; k < 9; ++k) r(k % 3, k / 3) = rot_local(f, 9 * static_cast<Index>(t) + k);
      Eigen::Vector3d e = Eigen::Vector3d::Zero();
      if (order[t]) {
        e = euler_from_matrix(r, *order[t], f > 0 ? &prev[t] : nullptr);
        prev[t] = e;
      }
      int rk = 0;
      for (size_t k = 0; k < b.channels.size(); ++k) {
        const BvhChannel ch = b.channels[k];
        const Index col = b.first_channel + static_cast<Index>(k);
        if (is_rotation(ch)) {
          // Without three rotation channels the joint stays at its zero rotation (r = identity).
          res.bvh.motion(f, col) = order[t] ? e[rk++] / detail::kDegToRad : 0.0;
        } else {
          res.bvh.motion(f, col) = trans_local(f, 3 * static_cast<Index>(t) + channel_axis(ch));
        }
      }
    }
  }
  return res;
}

}  // namespace fcm::inline FCM_ABI::motion
