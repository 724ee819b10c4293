// flowcomotion convert --to {joints|features|bvh|gltf} [--skeleton {bandai|cmu|smpl22}] [--target-skeleton J.npy]
//                      [--fps F] IN OUT
//
// Converts a motion (common.cpp: inputs and --fps) to
//   --to joints     (T, 22, 3) float32 .npy
//   --to features   (T - 1, 263) float32 .npy: HumanML3D's process_file with --target-skeleton's (22, 3) pose
//                   for the uniform-skeleton step (default: frame 0 of the input itself, after import and
//                   resampling). Features input is copied unchanged (no --target-skeleton then: features
//                   already carry their skeleton).
//   --to gltf       .gltf or .glb of that BVH (fcm/motion/gltf_export.hpp: skeleton, skin, bone mesh, animation)
//   --to bvh        .bvh through the SMPL-22 exporter (fcm/motion/bvh_export.hpp): joints named as SMPL,
//                   metres, 20 fps, bone lengths the median over frames, rotations solved from the positions;
//                   read it back with --skeleton smpl22. A motion whose bone lengths vary over time
//                   (resampled or generated) comes back with every bone at its median length.
#include "common.hpp"

namespace fcm_cli {
namespace {

struct ConvertArgs {
  std::string to, in, out;
  std::optional<std::string> skeleton, target_skeleton;
  std::optional<double> fps;
};

void run_convert(const ConvertArgs& a) {
  if (a.to == "gltf") {
    check_output(a.out, {".gltf", ".glb"}, "gltf must be written to a .gltf or .glb file");
  } else {
    const std::string ext = a.to == "bvh" ? ".bvh" : ".npy";
    check_output(a.out, {ext}, a.to + " must be written to a " + ext + " file");
  }
  if (a.target_skeleton && a.to != "features")
    throw UsageError("--target-skeleton applies only to --to features");
  const Motion m = read_motion(a.in, a.skeleton, a.fps);
  if (a.to == "joints") {
    write_joints_npy(a.out, to_joints(m));
  } else if (a.to == "features") {
    if (m.is_features) {
      if (a.target_skeleton)
        throw UsageError("--target-skeleton does not apply to features input " + a.in +
                         " (features already carry their skeleton)");
      write_features_npy(a.out, m.values);
      return;
    }
    if (m.values.rows() < 2)
      throw fcm::FormatError(a.in + ": features need at least 2 frames of joints, got " +
                             std::to_string(m.values.rows()));
    const Matrix<double> target =
        a.target_skeleton ? read_target_skeleton(*a.target_skeleton) : first_frame_pose(m.values);
    write_features_npy(a.out, joints_to_features(a.in, m.values, target));
  } else if (a.to == "gltf") {
    const Matrix<double> joints = to_joints(m);
    require_finite(joints, "the joints to write");
    write_text(a.out, gltf_text(a.out, joints));
  } else {
    write_bvh(a.out, to_joints(m));
  }
}

}  // namespace

void add_convert(CLI::App& app) {
  auto a = std::make_shared<ConvertArgs>();
  CLI::App* cmd = app.add_subcommand("convert", "convert IN to joints, features or BVH, written to OUT");
  cmd->add_option("--to", a->to, "output kind: joints -> (T, 22, 3) float32 .npy; features -> (T-1, 263) "
                                 "float32 .npy; bvh -> .bvh; gltf -> .gltf / .glb")
      ->required()
      ->check(CLI::IsMember({"joints", "features", "bvh", "gltf"}));
  add_skeleton_option(*cmd, a->skeleton);
  add_optional(*cmd, "--target-skeleton", a->target_skeleton,
               "(22, 3) .npy pose whose bone lengths the features impose (default: frame 0 of IN)");
  add_fps_option(*cmd, a->fps);
  add_input_option(*cmd, a->in);
  cmd->add_option("OUT", a->out, "output file (.npy, or .bvh for --to bvh)")->required();
  cmd->callback([a] { run_convert(*a); });
}

}  // namespace fcm_cli
