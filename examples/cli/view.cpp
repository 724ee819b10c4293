// flowcomotion view IN [--skeleton ...] [--fps F] [--caption TEXT] -o OUT.html
//
// One HTML file with no external references (fcm/viz/html_viewer.hpp); features are converted to joints
// first. Inputs and --fps as for convert (common.cpp).
#include "common.hpp"

namespace fcm_cli {
namespace {

struct ViewArgs {
  std::string in, out, caption;
  std::optional<std::string> skeleton;
  std::optional<double> fps;
};

void run_view(const ViewArgs& a) {
  check_output(a.out, {".html"}, "the viewer must be written to a .html file");
  const Matrix<double> joints = to_joints(read_motion(a.in, a.skeleton, a.fps));
  require_finite(joints, "the joints to view");
  const std::string title = "flowcomotion: " + (a.caption.empty() ? fs::path(a.in).filename().string() : a.caption);
  write_text(a.out, viewer_html(joints, a.caption, title));
}

}  // namespace

void add_view(CLI::App& app) {
  auto a = std::make_shared<ViewArgs>();
  CLI::App* cmd = app.add_subcommand("view", "write a self-contained HTML viewer of IN (no network needed)");
  add_input_option(*cmd, a->in);
  add_skeleton_option(*cmd, a->skeleton);
  add_fps_option(*cmd, a->fps);
  cmd->add_option("--caption", a->caption, "text shown above the figure");
  cmd->add_option("-o,--output", a->out, "output .html file")->required();
  cmd->callback([a] { run_view(*a); });
}

}  // namespace fcm_cli
