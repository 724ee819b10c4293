#include "rig.hpp"

#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/gltf_export.hpp"
#include "fcm/motion/rig_map_json.hpp"
#include "fcm/viz/html_viewer.hpp"

#include <charconv>
#include <cmath>
#include <sstream>

namespace fcm_cli {

namespace motion = fcm::motion;

void add_rig_options(CLI::App& cmd, RigArgs& a, bool target_required) {
  CLI::Option* t = add_optional(cmd, "--target", a.target,
                                "RIG.bvh: put the motion on this skeleton (its hierarchy, offsets, channels and rate)");
  if (target_required) t->required();
  CLI::Option* m = add_optional(cmd, "--map", a.map,
                                "JSON rig map {\"base\": \"auto\", \"joints\": {\"<rig joint>\": \"<SMPL joint>\"}} for a rig "
                                "whose names are not recognised (docs/retarget.md)");
  add_optional(cmd, "--preset", a.preset, "rig map preset: auto (default: from names and hierarchy), bandai, cmu, smpl22")
      ->check(CLI::IsMember({"auto", "bandai", "cmu", "smpl22"}))
      ->excludes(m);
  add_optional(cmd, "--units", a.units, "the rig's length unit: m, cm, mm, in or metres per unit (default: from its leg length)");
  cmd.add_option("--up", a.up, "the rig's up axis: y (BVH's usual, default) or z (+Z up, -Y forward)")
      ->check(CLI::IsMember({"y", "z"}));
  cmd.add_flag("--keep-channel-orders", a.keep_channel_orders,
               "keep the rig's rotation channel orders even where the pelvis's would pass through gimbal lock when turning");
}

double parse_units(const std::string& u) {
  if (u == "m") return 1.0;
  if (u == "cm") return 0.01;
  if (u == "mm") return 0.001;
  if (u == "in") return 0.0254;
  double v = 0;
  const auto [end, ec] = std::from_chars(u.data(), u.data() + u.size(), v);
  if (ec != std::errc() || end != u.data() + u.size() || !(v > 0) || !std::isfinite(v))
    throw UsageError("--units " + u + ": expected m, cm, mm, in or a positive number of metres per unit");
  return v;
}

Eigen::Matrix3d rig_axes(const std::string& up) {
  Eigen::Matrix3d a = Eigen::Matrix3d::Identity();
  if (up == "z") a << 1, 0, 0, 0, 0, -1, 0, 1, 0;  // +Z up, -Y forward
  return a;
}

Matrix<double> positions_in_metres(const motion::Bvh& animated, double unit, const Eigen::Matrix3d& to_ours) {
  const Matrix<double> fk = motion::forward_kinematics(animated);
  Matrix<double> joints(fk.rows(), fk.cols());
  for (Index f = 0; f < fk.rows(); ++f)
    for (Index j = 0; j < fk.cols() / 3; ++j)
      joints.block<1, 3>(f, 3 * j) = (unit * (to_ours * fk.block<1, 3>(f, 3 * j).transpose())).transpose();
  return joints;
}

Rig load_rig(const RigArgs& a) {
  if (!a.target) throw UsageError("--map, --preset, --units, --up and --keep-channel-orders apply with --target RIG.bvh only");
  Rig rig;
  rig.path = *a.target;
  if (lower_extension(rig.path) != ".bvh") throw UsageError("--target " + rig.path + ": expected a .bvh file (the rig)");
  if (!fs::exists(rig.path)) throw fcm::IoError("--target " + rig.path + ": no such file");
  rig.bvh = motion::read_bvh(rig.path);
  if (a.map) {
    rig.map = motion::read_rig_map(*a.map, rig.bvh, rig.path);
  } else if (a.preset && *a.preset != "auto") {
    try {
      rig.map = motion::rig_map_preset(rig.bvh, *a.preset, rig.path);
    } catch (const fcm::FormatError& e) {
      throw fcm::FormatError("--preset " + *a.preset + ": " + e.what());
    }
  } else {
    rig.map = motion::auto_rig_map(rig.bvh);
  }
  try {
    motion::check_rig_map(rig.bvh, rig.map, rig.path);
  } catch (const fcm::ConfigError& e) {
    // A bad map is bad input (exit 1), not bad usage: it names the rig and the joint.
    throw fcm::FormatError(e.what());
  }
  rig.options.axes = rig_axes(a.up);
  rig.options.keep_channel_orders = a.keep_channel_orders;
  rig.unit = a.units ? parse_units(*a.units) : motion::guess_metres_per_unit(rig.bvh, rig.map);
  return rig;
}

motion::RetargetResult retarget_onto(const Rig& rig, const Matrix<double>& joints, double source_fps, double out_fps) {
  motion::RetargetOptions opt = rig.options;
  opt.source_fps = source_fps;
  opt.fps = out_fps;
  return motion::retarget(joints, rig.bvh, rig.map, opt, rig.path);
}

std::string describe_retarget(const Rig& rig, const motion::RetargetResult& r) {
  std::ostringstream s;
  s << "onto " << rig.path << " (map " << rig.map.how << ": " << motion::describe_rig_map(rig.bvh, rig.map) << "); "
    << r.bvh.frames() << " frames at " << fixed(r.fps, 3) << " fps, scale " << fixed(r.scale, 4) << " rig units per metre, "
    << fixed(rig.unit, 6) << " m per unit; " << r.unmapped.size() << " joint(s) unmapped";
  if (!r.fixed.empty()) s << ", " << r.fixed.size() << " kept at rest (fewer than 3 rotation channels)";
  if (!r.reordered.empty()) s << "; rotation order " << r.reordered;
  return s.str();
}

std::string animated_output(const std::string& out, const motion::Bvh& animated, double unit, const Eigen::Matrix3d& to_ours,
                            const std::string& caption) {
  const std::string ext = lower_extension(out);
  if (ext == ".bvh") return motion::format_bvh(animated, motion::BvhWriteOptions{6});
  if (ext == ".gltf" || ext == ".glb") {
    motion::GltfOptions opt;
    opt.unit = unit;
    opt.axes = to_ours;
    return ext == ".glb" ? motion::format_glb(animated, opt) : motion::format_gltf(animated, opt);
  }
  if (ext != ".html") throw UsageError(out + ": expected a .bvh, .gltf, .glb or .html file");
  const Matrix<double> joints = positions_in_metres(animated, unit, to_ours);
  std::vector<int> parents;
  std::vector<std::string> names;
  for (const auto& j : animated.joints) {
    parents.push_back(j.parent);
    names.push_back(j.name);
  }
  fcm::viz::HtmlViewerOptions vo;
  vo.caption = caption;
  vo.title = "flowcomotion: " + caption;
  vo.fps = 1.0 / animated.frame_time;
  return fcm::viz::render_html_viewer(joints, parents, vo, names);
}

}  // namespace fcm_cli
