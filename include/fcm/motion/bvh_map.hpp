// BVH skeletons -> the 22 SMPL joints of HumanML3D (fcm/motion/skeleton.hpp): joint maps, presets for the
// rigs we read, unit and axis conversion, and resampling to 20 fps. The result is a [T, 66] joints matrix
// (row = frame, joint-major x, y, z), metres, Y up, +Z forward, +X the character's left.
//
// Import = FK (fcm/motion/bvh.hpp, float64, BVH units) -> each SMPL joint as a weighted sum of BVH joint
// positions -> x unit_scale, then x axes -> linear resampling in time. This is exactly the procedure of
// shared/golden/humanml3d/bvh_to_smpl22.py for the `bandai` preset, which reproduces its <clip>.joints.npy.
//
// Presets (joint_map_preset(name)):
//
// * "bandai" (Bandai-Namco-Research-Motiondataset 1 and 2; bvh_to_smpl22.py's BANDAI_FOR_SMPL): one to one
//   except spine2 = midpoint of Spine and Chest (Bandai has one spine joint fewer); joint_Root, the ground
//   projection, is unused. Centimetres -> metres (x 0.01), no axis change (Bandai is Y up, left = +X when
//   facing +Z).
//
// * "cmu" (the 31-joint CMU mocap BVH conversions in shared/data/cmu/bvh). Two namings of the same rig occur
//   and both resolve: "LeftUpLeg/LeftLeg/LeftFoot/LeftToeBase, Spine/Spine1, Neck1, LeftArm/LeftForeArm/
//   LeftHand" (cgspeed-style, 01_01, 02_01, 05_06) and "LeftHip/LeftKnee/LeftAnkle/LeftToe, Chest/Chest2,
//   Neck, LeftShoulder/LeftElbow/LeftWrist" (131_*). NB "LeftShoulder" is the clavicle in the first and the
//   upper arm in the second, so the namings are tried whole, never name by name. The closest joints:
//     pelvis = Hips                     (the CMU root, ~10 cm above the hip joints like SMPL's pelvis)
//     hips, knees, ankles, feet (toes) = UpLeg/Leg/Foot/ToeBase (Hip/Knee/Ankle/Toe)
//     spine1 = Spine (Chest)            (LowerBack coincides with Hips, offset 0)
//     spine2 = midpoint of Spine and Spine1 (Chest and Chest2), as for Bandai: a point on a rigid bone
//     spine3 = Spine1 (Chest2)          (where the clavicles branch, as SMPL's collars branch at spine3)
//     neck   = Neck1 (Neck)             (the CMU Neck/lowerneck coincides with Spine1, offset 0)
//     head   = Head
//     collars = midpoint of Spine1 and LeftArm (Chest2 and LeftShoulder): the CMU clavicle joints sit at
//               Spine1 itself (offset 0), which would give a zero-length SMPL collar bone, undefined for
//               HumanML3D's IK; the midpoint of the clavicle bone is where SMPL puts the collar
//     shoulders, elbows, wrists = Arm/ForeArm/Hand (Shoulder/Elbow/Wrist)
//   Units: the CMU skeletons come from ASF files declaring "length 0.45", i.e. lengths in units of
//   (1/0.45) inch, so 1 unit = 0.0254 / 0.45 m = 0.056444 m. Checked on the bone lengths: thigh, shin and
//   upper arm come out at 0.404, 0.423, 0.281 m (02_01) and 0.411, 0.391, 0.240 m (131_02), i.e. a stature
//   of 1.68 and 1.63 m by (thigh + shin) = 0.491 x stature; the lowest foot joint reaches y = 0.003-0.012 m
//   and the head joint (skull base) rises 1.35-1.43 m above the feet. Axes as ours: Y up, the left leg's
//   OFFSET is +X and the toes' +Z (cos(left joints, up x forward) = 0.98-0.99 on the walks).
//   Frame Time 0.008333 (1/120 to six decimals) is 120.0048 fps, outside bvh_to_smpl22.py's 1e-3 snap, so
//   this preset snaps rates within 0.01 fps of an integer; then 343 frames @120 -> 58 @20.
//
// * "smpl22": a BVH written by fcm/motion/bvh_export.hpp (joint names = kJointNames, metres, Y up).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/motion/skeleton.hpp"

#include <Eigen/Core>

#include <array>
#include <cmath>
#include <filesystem>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

// One SMPL joint as sum_k weight_k * position(joint_k) over BVH joints (weights summing to 1).
struct JointTerm {
  std::string joint;
  double weight = 1.0;
};
using JointSource = std::vector<JointTerm>;

// One naming of a rig: the source of each of the 22 joints, in kJointNames order.
struct JointNaming {
  std::string name;
  std::array<JointSource, kNumJoints> sources;
};

struct JointMap {
  std::string name;
  std::vector<JointNaming> namings;  // alternatives; the first whose joints all exist in the BVH is used
  double unit_scale = 1.0;           // BVH length unit -> metres
  Eigen::Matrix3d axes = Eigen::Matrix3d::Identity();  // BVH axes -> ours (Y up, +Z forward, +X left)
  double fps_snap_tolerance = 1e-3;  // a rate within this of an integer is that integer
};

// A JointMap bound to one BVH skeleton: joint indices and weights per SMPL joint.
struct ResolvedJointMap {
  std::string naming;
  std::array<std::vector<std::pair<int, double>>, kNumJoints> terms;
};

namespace detail {

inline JointSource one(const char* n) { return {JointTerm{n, 1.0}}; }
inline JointSource mid(const char* a, const char* b) { return {JointTerm{a, 0.5}, JointTerm{b, 0.5}}; }

// Sources in kJointNames order from 22 single names, then overrides.
inline JointNaming naming_from(std::string name, const std::array<const char*, kNumJoints>& names) {
  JointNaming n;
  n.name = std::move(name);
  for (int j = 0; j < kNumJoints; ++j) n.sources[static_cast<size_t>(j)] = one(names[static_cast<size_t>(j)]);
  return n;
}

}  // namespace detail

// bvh_to_smpl22.py's BANDAI_FOR_SMPL; x 0.01 (cm -> m).
inline JointMap bandai_joint_map() {
  JointNaming n = detail::naming_from(
      "bandai", {"Hips",     "UpperLeg_L", "UpperLeg_R", "Spine",      "LowerLeg_L", "LowerLeg_R", "",
                 "Foot_L",   "Foot_R",     "Chest",      "Toes_L",     "Toes_R",     "Neck",       "Shoulder_L",
                 "Shoulder_R", "Head",     "UpperArm_L", "UpperArm_R", "LowerArm_L", "LowerArm_R", "Hand_L",
                 "Hand_R"});
  n.sources[6] = detail::mid("Spine", "Chest");
  JointMap m;
  m.name = "bandai";
  m.namings.push_back(std::move(n));
  m.unit_scale = 0.01;
  m.fps_snap_tolerance = 1e-3;
  return m;
}

// The 31-joint CMU rig under its two namings (see the header comment); (1/0.45) inch -> m.
inline JointMap cmu_joint_map() {
  JointNaming a = detail::naming_from(
      "cmu (LeftUpLeg/Spine1/LeftArm naming)",
      {"Hips",        "LeftUpLeg",  "RightUpLeg",    "Spine",        "LeftLeg",      "RightLeg",     "",
       "LeftFoot",    "RightFoot",  "Spine1",        "LeftToeBase",  "RightToeBase", "Neck1",        "",
       "",            "Head",       "LeftArm",       "RightArm",     "LeftForeArm",  "RightForeArm", "LeftHand",
       "RightHand"});
  a.sources[6] = detail::mid("Spine", "Spine1");
  a.sources[13] = detail::mid("Spine1", "LeftArm");
  a.sources[14] = detail::mid("Spine1", "RightArm");
  JointNaming b = detail::naming_from(
      "cmu (LeftHip/Chest2/LeftShoulder naming)",
      {"Hips",        "LeftHip",    "RightHip",      "Chest",        "LeftKnee",     "RightKnee",    "",
       "LeftAnkle",   "RightAnkle", "Chest2",        "LeftToe",      "RightToe",     "Neck",         "",
       "",            "Head",       "LeftShoulder",  "RightShoulder", "LeftElbow",   "RightElbow",   "LeftWrist",
       "RightWrist"});
  b.sources[6] = detail::mid("Chest", "Chest2");
  b.sources[13] = detail::mid("Chest2", "LeftShoulder");
  b.sources[14] = detail::mid("Chest2", "RightShoulder");
  JointMap m;
  m.name = "cmu";
  m.namings.push_back(std::move(a));
  m.namings.push_back(std::move(b));
  m.unit_scale = 0.0254 / 0.45;
  m.fps_snap_tolerance = 0.01;
  return m;
}

// Our own exporter's skeleton: the SMPL names, metres.
inline JointMap smpl22_joint_map() {
  JointNaming n;
  n.name = "smpl22";
  for (int j = 0; j < kNumJoints; ++j) n.sources[static_cast<size_t>(j)] = detail::one(kJointNames[static_cast<size_t>(j)]);
  JointMap m;
  m.name = "smpl22";
  m.namings.push_back(std::move(n));
  m.unit_scale = 1.0;
  m.fps_snap_tolerance = 1e-3;
  return m;
}

// "bandai", "cmu" or "smpl22"; ConfigError otherwise.
inline JointMap joint_map_preset(std::string_view name) {
  if (name == "bandai") return bandai_joint_map();
  if (name == "cmu") return cmu_joint_map();
  if (name == "smpl22") return smpl22_joint_map();
  throw ConfigError("joint_map_preset: unknown preset '" + std::string(name) +
                              "' (expected 'bandai', 'cmu' or 'smpl22')");
}

// Binds the map to the skeleton: the first naming whose joints all exist. FormatError (naming `source`)
// listing what each naming lacks when none fits; ConfigError for a malformed map.
inline ResolvedJointMap resolve_joint_map(const JointMap& map, const Bvh& bvh, const std::string& source = "<bvh>") {
  if (map.namings.empty()) throw ConfigError("resolve_joint_map: joint map '" + map.name + "' has no naming");
  std::string why;
  for (const JointNaming& n : map.namings) {
    ResolvedJointMap r;
    r.naming = n.name;
    std::vector<std::string> missing;
    for (int j = 0; j < kNumJoints; ++j) {
      const JointSource& src = n.sources[static_cast<size_t>(j)];
      double wsum = 0;
      for (const JointTerm& t : src) wsum += t.weight;
      if (src.empty() || std::abs(wsum - 1.0) > 1e-12)
        throw ConfigError("resolve_joint_map: joint map '" + map.name + "', naming '" + n.name + "': the weights of " +
                                    kJointNames[static_cast<size_t>(j)] + " must sum to 1");
      for (const JointTerm& t : src) {
        const int idx = bvh.find(t.joint);
        if (idx < 0) {
          bool seen = false;
          for (const auto& m : missing) seen = seen || m == t.joint;
          if (!seen) missing.push_back(t.joint);
        } else {
          r.terms[static_cast<size_t>(j)].emplace_back(idx, t.weight);
        }
      }
    }
    if (missing.empty()) return r;
    why += "; naming '" + n.name + "' lacks";
    for (size_t k = 0; k < missing.size(); ++k) why += (k ? ", '" : " '") + missing[k] + "'";
  }
  throw FormatError("BVH '" + source + "': joint map '" + map.name + "' does not fit this skeleton" + why);
}

// round(1 / frame_time) when within `snap_tolerance` of an integer, else 1 / frame_time.
inline double source_fps(double frame_time, double snap_tolerance = 1e-3) {
  if (!(frame_time > 0) || !std::isfinite(frame_time))
    throw ConfigError("source_fps: frame_time must be a positive number of seconds, got " + std::to_string(frame_time));
  const double fps = 1.0 / frame_time;
  const double r = std::round(fps);
  return std::abs(fps - r) < snap_tolerance ? r : fps;
}

// Frames after resampling F frames from src_fps to dst_fps: floor((F - 1) * dst / src + 1e-9) + 1 (0 for F = 0).
inline Index resampled_frames(Index frames, double src_fps, double dst_fps) {
  if (frames <= 0) return 0;
  return static_cast<Index>(std::floor(static_cast<double>(frames - 1) * dst_fps / src_fps + 1e-9)) + 1;
}

// Linear interpolation in time of every column of x ([F, D]) from src_fps to dst_fps, bvh_to_smpl22.py's
// rule: output k samples s_k = k * (src / dst), i = floor(s_k + 1e-9) clamped to F - 1, w = s_k - i (0 when
// |w| < 1e-9), y_k = (1 - w) x_i + w x_min(i+1, F-1). Equal rates return x unchanged.
inline Matrix<double> resample_linear(const Matrix<double>& x, double src_fps, double dst_fps) {
  if (!(src_fps > 0) || !(dst_fps > 0) || !std::isfinite(src_fps) || !std::isfinite(dst_fps))
    throw ConfigError("resample_linear: rates must be positive, got src_fps " + std::to_string(src_fps) +
                                ", dst_fps " + std::to_string(dst_fps));
  const Index nf = x.rows();
  const Index n = resampled_frames(nf, src_fps, dst_fps);
  Matrix<double> y(n, x.cols());
  const double ratio = src_fps / dst_fps;
  for (Index k = 0; k < n; ++k) {
    const double s = static_cast<double>(k) * ratio;
    const Index i0 = std::min(static_cast<Index>(std::floor(s + 1e-9)), nf - 1);
    double w = s - static_cast<double>(i0);
    if (std::abs(w) < 1e-9) w = 0.0;
    const Index i1 = std::min(i0 + 1, nf - 1);
    y.row(k) = (1.0 - w) * x.row(i0) + w * x.row(i1);
  }
  return y;
}

struct ImportOptions {
  double target_fps = kFps;  // <= 0 keeps the source rate
  FkOptions fk{};            // end_sites is ignored
};

struct ImportedMotion {
  Matrix<double> joints;  // [T, 66], metres, Y up
  double fps = 0;         // rate of `joints`
  double source_fps = 0;  // the BVH's rate (snapped)
  Index source_frames = 0;
  std::string naming;     // which naming of the map matched
};

// The 22 SMPL joints of every BVH frame ([F, 66], metres), before any resampling.
inline Matrix<double> smpl22_positions(const Bvh& bvh, const ResolvedJointMap& r, const JointMap& map,
                                       const FkOptions& fk = {}) {
  FkOptions o = fk;
  o.end_sites = false;
  const Matrix<double> world = forward_kinematics(bvh, o);
  Matrix<double> out(world.rows(), 3 * kNumJoints);
  const bool identity_axes = map.axes.isIdentity(0.0);
  for (Index f = 0; f < world.rows(); ++f) {
    for (int j = 0; j < kNumJoints; ++j) {
      Eigen::Vector3d p = Eigen::Vector3d::Zero();
      const auto& terms = r.terms[static_cast<size_t>(j)];
      if (terms.size() == 1) {
        p = world.block<1, 3>(f, 3 * terms[0].first).transpose();
      } else {
        // Sum then scale, as np.mean: (a + b) / 2 for two halves.
        bool equal = true;
        for (const auto& t : terms) equal = equal && t.second == terms[0].second;
        if (equal) {
          for (const auto& t : terms) p += world.block<1, 3>(f, 3 * t.first).transpose();
          p /= static_cast<double>(terms.size());
        } else {
          for (const auto& t : terms) p += t.second * world.block<1, 3>(f, 3 * t.first).transpose();
        }
      }
      p *= map.unit_scale;
      if (!identity_axes) p = map.axes * p;
      out.block<1, 3>(f, 3 * j) = p.transpose();
    }
  }
  return out;
}

// BVH -> [T, 66] joints at opt.target_fps. `source` names the BVH in messages.
inline ImportedMotion import_smpl22(const Bvh& bvh, const JointMap& map, const ImportOptions& opt = {},
                                    const std::string& source = "<bvh>") {
  const ResolvedJointMap r = resolve_joint_map(map, bvh, source);
  ImportedMotion m;
  m.naming = r.naming;
  m.source_frames = bvh.frames();
  m.source_fps = source_fps(bvh.frame_time, map.fps_snap_tolerance);
  Matrix<double> src = smpl22_positions(bvh, r, map, opt.fk);
  if (opt.target_fps > 0 && opt.target_fps != m.source_fps) {
    m.joints = resample_linear(src, m.source_fps, opt.target_fps);
    m.fps = opt.target_fps;
  } else {
    m.joints = std::move(src);
    m.fps = m.source_fps;
  }
  return m;
}

inline ImportedMotion read_bvh_smpl22(const std::filesystem::path& path, const JointMap& map, const ImportOptions& opt = {}) {
  return import_smpl22(read_bvh(path), map, opt, path.string());
}

}  // namespace fcm::motion
