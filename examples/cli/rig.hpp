// Motion on the user's own rig, for the commands that write it (retarget, generate --target, view --rig):
// the --target / --map / --preset / --units / --up / --keep-channel-orders options, the rig they describe,
// and the writers of a motion on a rig (.bvh, .gltf, .glb, .html).
#pragma once

#include "common.hpp"

#include "fcm/motion/bvh.hpp"
#include "fcm/motion/retarget.hpp"

#include <optional>
#include <string>

namespace fcm_cli {

struct RigArgs {
  std::optional<std::string> target;  // RIG.bvh
  std::optional<std::string> map;     // a JSON rig map (fcm/motion/rig_map_json.hpp)
  std::optional<std::string> preset;  // bandai, cmu, smpl22, auto (default)
  std::optional<std::string> units;   // m, cm, mm, in, or metres per unit
  std::string up = "y";               // the rig's up axis: y or z
  bool keep_channel_orders = false;
};

// Adds --target (required or not), --map, --preset, --units, --up, --keep-channel-orders.
void add_rig_options(CLI::App& cmd, RigArgs& a, bool target_required);

struct Rig {
  std::string path;
  fcm::motion::Bvh bvh;
  fcm::motion::RigMap map;
  double unit = 1;  // metres per rig unit (for glTF and the viewer)
  fcm::motion::RetargetOptions options;
};

// The rig of --target with its map, checked (errors name the file and the joint).
Rig load_rig(const RigArgs& a);

double parse_units(const std::string& units);      // --units: m, cm, mm, in or metres per unit (UsageError)
Eigen::Matrix3d rig_axes(const std::string& up);   // --up y|z: our axes (Y up) -> the rig's

// Forward kinematics of `animated` in metres and our axes ([T, 3J]), for the viewer.
Matrix<double> positions_in_metres(const fcm::motion::Bvh& animated, double unit, const Eigen::Matrix3d& to_ours);

// joints [T, 66] at source_fps onto the rig, at out_fps (<= 0: the rig's own rate).
fcm::motion::RetargetResult retarget_onto(const Rig& rig, const Matrix<double>& joints, double source_fps, double out_fps);

// One line for stderr: the map, the scale, the rate and what was left unmapped or rewritten.
std::string describe_retarget(const Rig& rig, const fcm::motion::RetargetResult& r);

// The bytes of an animated skeleton in the format of OUT's extension: .bvh, .gltf, .glb or .html (the viewer,
// FK in metres). `unit` = metres per BVH unit; `to_ours` turns the BVH's axes into ours (Y up).
std::string animated_output(const std::string& out, const fcm::motion::Bvh& animated, double unit,
                            const Eigen::Matrix3d& to_ours, const std::string& caption);

}  // namespace fcm_cli
