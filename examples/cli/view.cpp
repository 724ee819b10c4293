// flowcomotion view IN [IN ...] [--skeleton ...] [--fps F] [--rig [--units U] [--up y|z]] [--spacing M]
//                   [--caption TEXT] -o OUT.html
//
// One HTML file with no external references (fcm/viz/html_viewer.hpp); features are converted to joints
// first. Inputs and --fps as for convert (common.cpp). With --rig a .bvh input is drawn as its own skeleton
// (any rig, e.g. a retargeted one: its forward kinematics, in metres by --units or its leg length) instead of
// being read into SMPL-22 through --skeleton. Several inputs are drawn side by side, each --spacing metres
// (default 1) along +X from the one before, at the first one's frame rate, for as many frames as the
// shortest has.
#include "common.hpp"
#include "rig.hpp"

#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/skeleton.hpp"
#include "fcm/viz/html_viewer.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace fcm_cli {
namespace {

struct ViewArgs {
  std::vector<std::string> in;
  std::string out, caption;
  std::optional<std::string> skeleton, units;
  std::optional<double> fps;
  bool rig = false;
  std::string up = "y";
  double spacing = 1.0;
};

struct Figure {
  Matrix<double> joints;  // [T, 3J] metres, Y up
  double fps = 20;
  std::vector<int> parents;
  std::vector<std::string> names;
};

Figure read_figure(const ViewArgs& a, const std::string& in) {
  namespace motion = fcm::motion;
  Figure f;
  if (a.rig && lower_extension(in) == ".bvh") {
    if (!fs::exists(in)) throw fcm::IoError(in + ": no such file");
    motion::Bvh b = motion::read_bvh(in);
    if (b.frames() < 1) throw fcm::FormatError(in + ": the BVH has no frames (expected Frames: >= 1)");
    if (a.fps) b.frame_time = 1.0 / *a.fps;
    double unit = 1;
    if (a.units) {
      unit = parse_units(*a.units);
    } else {
      const motion::RigMap m = motion::auto_rig_map(b);
      try {
        motion::check_rig_map(b, m, in);
      } catch (const fcm::ConfigError& e) {
        throw UsageError(std::string(e.what()) + ": give --units to draw it anyway");
      }
      unit = motion::guess_metres_per_unit(b, m);
    }
    f.joints = positions_in_metres(b, unit, rig_axes(a.up).transpose());
    f.fps = motion::source_fps(b.frame_time, 0.01);
    for (const auto& j : b.joints) {
      f.parents.push_back(j.parent);
      f.names.push_back(j.name);
    }
  } else {
    f.joints = to_joints(read_motion(in, a.skeleton, a.fps));
    f.fps = motion::kFps;
    f.parents.assign(motion::kParents.begin(), motion::kParents.end());
    f.names.assign(motion::kJointNames.begin(), motion::kJointNames.end());
  }
  require_finite(f.joints, "the joints of " + in);
  return f;
}

void run_view(const ViewArgs& a) {
  check_output(a.out, {".html"}, "the viewer must be written to a .html file");
  if (!a.rig && (a.units || a.up != "y")) throw UsageError("--units and --up apply with --rig only");
  if (!(std::isfinite(a.spacing) && a.spacing >= 0)) throw UsageError("--spacing must be a finite number of metres >= 0");
  std::vector<Figure> figs;
  for (const std::string& in : a.in) figs.push_back(read_figure(a, in));
  // One clip of all the figures: at the first one's rate, as long as the shortest, side by side along +X.
  Index frames = std::numeric_limits<Index>::max();
  Index cols = 0;
  for (Figure& f : figs) {
    if (f.fps != figs[0].fps) f.joints = fcm::motion::resample_linear(f.joints, f.fps, figs[0].fps);
    frames = std::min(frames, f.joints.rows());
    cols += f.joints.cols();
  }
  Matrix<double> joints(frames, cols);
  std::vector<int> parents;
  std::vector<std::string> names;
  Index at = 0;
  for (size_t k = 0; k < figs.size(); ++k) {
    const Figure& f = figs[k];
    const int base = static_cast<int>(parents.size());
    for (size_t j = 0; j < f.parents.size(); ++j) {
      parents.push_back(f.parents[j] < 0 ? -1 : f.parents[j] + base);
      names.push_back(f.names[j]);
    }
    joints.middleCols(at, f.joints.cols()) = f.joints.topRows(frames);
    for (Index j = 0; j < f.joints.cols() / 3; ++j) joints.col(at + 3 * j).array() += a.spacing * static_cast<double>(k);
    at += f.joints.cols();
  }
  std::string shown;
  for (const std::string& in : a.in) shown += (shown.empty() ? "" : " | ") + fs::path(in).filename().string();
  fcm::viz::HtmlViewerOptions opt;
  opt.caption = a.caption;
  opt.title = "flowcomotion: " + (a.caption.empty() ? shown : a.caption);
  opt.fps = figs[0].fps;
  write_text(a.out, fcm::viz::render_html_viewer(joints, parents, opt, names));
}

}  // namespace

void add_view(CLI::App& app) {
  auto a = std::make_shared<ViewArgs>();
  CLI::App* cmd = app.add_subcommand("view", "write a self-contained HTML viewer of IN, or of several side by side (no network needed)");
  cmd->add_option("IN", a->in, "input(s): .bvh, or .npy of shape (T, 22, 3) or (T, 263); several are drawn side by side")->required();
  add_skeleton_option(*cmd, a->skeleton);
  add_fps_option(*cmd, a->fps);
  cmd->add_flag("--rig", a->rig, "draw a .bvh input as its own skeleton (any rig), not through --skeleton's SMPL-22 preset");
  add_optional(*cmd, "--units", a->units, "with --rig: the BVH's length unit (m, cm, mm, in or metres per unit; default: from its legs)");
  cmd->add_option("--up", a->up, "with --rig: the BVH's up axis, y (default) or z")->check(CLI::IsMember({"y", "z"}));
  cmd->add_option("--spacing", a->spacing, "metres between figures side by side (default 1)");
  cmd->add_option("--caption", a->caption, "text shown above the figure");
  cmd->add_option("-o,--output", a->out, "output .html file")->required();
  cmd->callback([a] { run_view(*a); });
}

}  // namespace fcm_cli
