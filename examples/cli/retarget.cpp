// flowcomotion retarget --target RIG.bvh [--map FILE | --preset NAME] [--fps F] [--units U] [--up y|z]
//                       [--keep-channel-orders] [--skeleton S] [--in-fps F] [--quiet] IN OUT
//
// Puts a motion on another skeleton (fcm/motion/retarget.hpp, docs/retarget.md): IN is a .bvh (read through
// --skeleton's preset at its own rate, so nothing is lost to resampling), or a .npy of SMPL-22 joints
// (T, 22, 3) or features (T, 263) at 20 fps (--in-fps for joints at another rate). OUT by extension: .bvh
// (the rig's hierarchy, offsets and channels, animated), .gltf / .glb (glTF 2.0 with a skin and bone
// geometry, in metres: --units), .html (the viewer). --fps is the output's rate (default: the rig's own).
// One line on stderr says which joints were mapped and what else was done, unless --quiet.
#include "common.hpp"
#include "rig.hpp"

#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/recover.hpp"

#include <cmath>
#include <iostream>
#include <utility>

namespace fcm_cli {
namespace {

struct RetargetArgs {
  std::string in, out;
  std::optional<std::string> skeleton;
  std::optional<double> fps, in_fps;
  RigArgs rig;
  bool quiet = false;
};

void run_retarget(const RetargetArgs& a) {
  check_output(a.out, {".bvh", ".gltf", ".glb", ".html"}, "the retargeted motion must be written to a .bvh, .gltf, .glb or .html file");
  for (const auto& [name, v] : {std::pair<const char*, std::optional<double>>{"--fps", a.fps}, {"--in-fps", a.in_fps}})
    if (v && !(std::isfinite(*v) && *v > 0)) throw UsageError(std::string(name) + ": a frame rate must be a finite number > 0");
  const Rig rig = load_rig(a.rig);
  Matrix<double> joints;
  double source_fps = fcm::motion::kFps;
  if (lower_extension(a.in) == ".bvh") {
    if (!a.skeleton) throw UsageError(a.in + ": a .bvh input needs --skeleton {bandai|cmu|smpl22|auto}");
    if (a.in_fps) throw UsageError("--in-fps applies to .npy joints; a .bvh input has its Frame Time");
    if (!fs::exists(a.in)) throw fcm::IoError(a.in + ": no such file");
    fcm::motion::ImportOptions keep;
    keep.target_fps = 0;  // the clip's own rate
    fcm::motion::ImportedMotion m;
    try {
      const fcm::motion::Bvh source = fcm::motion::read_bvh(a.in);
      m = fcm::motion::import_smpl22(source, skeleton_joint_map(source, *a.skeleton, a.in), keep, a.in);
    } catch (const fcm::FormatError& e) {
      throw fcm::FormatError("--skeleton " + *a.skeleton + ": " + e.what());
    }
    joints = std::move(m.joints);
    source_fps = m.fps;
  } else {
    const Motion m = read_motion(a.in, a.skeleton, a.in_fps);
    joints = to_joints(m);
  }
  if (joints.rows() < 1) throw fcm::FormatError(a.in + ": the motion has no frames");
  require_finite(joints, "the motion of " + a.in);
  const fcm::motion::RetargetResult r = retarget_onto(rig, joints, source_fps, a.fps.value_or(0.0));
  const std::string caption = fs::path(a.in).filename().string() + " on " + fs::path(rig.path).filename().string();
  write_text(a.out, animated_output(a.out, r.bvh, rig.unit, rig.options.axes.transpose(), caption));
  if (!a.quiet) std::cerr << "flowcomotion: retargeted " << a.in << " " << describe_retarget(rig, r) << std::endl;
}

}  // namespace

void add_retarget(CLI::App& app) {
  auto a = std::make_shared<RetargetArgs>();
  CLI::App* cmd = app.add_subcommand("retarget", "put a motion on another skeleton (any BVH rig); write .bvh, .gltf, .glb or .html");
  add_input_option(*cmd, a->in);
  cmd->add_option("OUT", a->out, "output: .bvh (the rig animated), .gltf / .glb (glTF 2.0), .html (viewer)")->required();
  add_rig_options(*cmd, a->rig, true);
  add_skeleton_option(*cmd, a->skeleton);
  add_optional(*cmd, "--fps", a->fps, "the output's frame rate (default: the rig's own)");
  add_optional(*cmd, "--in-fps", a->in_fps, "frame rate of .npy joints IN (default 20)");
  cmd->add_flag("--quiet", a->quiet, "no summary line on stderr");
  cmd->callback([a] { run_retarget(*a); });
}

}  // namespace fcm_cli
