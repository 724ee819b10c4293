// flowcomotion: the command-line tool. Converts motions between BVH, SMPL-22 joint positions and HumanML3D's
// 263-d features, and writes a self-contained HTML viewer for one.
//
//   flowcomotion convert --to {joints|features|bvh} [--skeleton {bandai|cmu|smpl22}] [--target-skeleton J.npy]
//                        [--fps F] IN OUT
//   flowcomotion view IN [--skeleton ...] [--fps F] [--caption TEXT] -o OUT.html
//
// Inputs, told apart by extension and then by shape:
//   IN.bvh                 motion capture, imported through the named skeleton preset (required) into SMPL-22
//                          joints in metres at 20 fps
//   IN.npy (T, 22, 3)      SMPL-22 joints in metres, Y up, at 20 fps (or at --fps F, resampled to 20)
//   IN.npy (T, 263)        HumanML3D features (not normalised), 20 fps by definition
// Any float or integer .npy dtype is read; NaN or inf anywhere is an error.
//
// --fps F is the frame rate of the INPUT, in frames per second (> 0):
//   * .npy joints: the array is at F fps and is resampled to 20 fps by linear interpolation of positions:
//     output frame k is source position k * F / 20, and there are floor((T - 1) * 20 / F) + 1 output frames
//     (every output time lies within the clip). F = 20 changes nothing. For F = 30 this is the rule of
//     shared/golden/humanml3d/bvh_to_smpl22.py (source frame 1.5 k).
//   * .bvh: F replaces the file's Frame Time (1 / F seconds per frame); the import then resamples to 20 fps
//     by the same rule. Without --fps the rate is 1 / Frame Time, snapped to the nearest integer when within
//     the preset's tolerance (Bandai's 0.0333333 s is 30 fps). --fps 20 keeps every BVH frame as it is.
//   * features: not accepted (features are defined at 20 fps).
// Outputs:
//   --to joints     (T, 22, 3) float32 .npy
//   --to features   (T - 1, 263) float32 .npy: HumanML3D's process_file with --target-skeleton's (22, 3) pose
//                   for the uniform-skeleton step (default: frame 0 of the input itself, after import and
//                   resampling). Features input is copied unchanged (no --target-skeleton then: features
//                   already carry their skeleton).
//   --to bvh        .bvh through the SMPL-22 exporter (fcm/motion/bvh_export.hpp): joints named as SMPL,
//                   metres, 20 fps, bone lengths the median over frames, rotations solved from the positions;
//                   read it back with --skeleton smpl22. A motion whose bone lengths vary over time
//                   (resampled or generated) comes back with every bone at its median length.
//   view            one HTML file with no external references; features are converted to joints first.
//
// Exit status: 0 success; 1 bad input data or a file that cannot be read or written; 2 bad usage (unknown
// option or value, missing argument, an option that does not apply to the input). Every failure prints
// exactly one line, "flowcomotion: error: ...", on stderr. Every output is written atomically (a temporary
// file in OUT's directory renamed over OUT), so a failure never leaves OUT behind, nor a partial or
// temporary file, and an existing OUT keeps its old contents.
#include <CLI/CLI.hpp>

#include "fcm/io/npy.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/motion/bvh_export.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/skeleton.hpp"
#include "fcm/viz/html_viewer.hpp"

#include <algorithm>
#include <cmath>
#include <exception>
#include <filesystem>
#include <iostream>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#ifndef FCM_TOOL_VERSION
#define FCM_TOOL_VERSION "0.1.0"
#endif

namespace {

namespace fs = std::filesystem;
using fcm::Index;
using fcm::Matrix;
namespace motion = fcm::motion;

// How the tool was called is wrong (exit 2), as opposed to bad data or I/O (exit 1).
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

constexpr double kRate = motion::kFps;  // 20: the rate of every joints/features array the tool writes

std::string lower_extension(const std::string& path) {
  std::string e = fs::path(path).extension().string();
  for (char& c : e) c = static_cast<char>(c >= 'A' && c <= 'Z' ? c - 'A' + 'a' : c);
  return e;
}

// NumPy's spelling of a shape, which is what users see when they print the array: (5, 7), (5,), ().
std::string numpy_shape(const std::vector<Index>& s) {
  std::string out = "(";
  for (size_t i = 0; i < s.size(); ++i) out += (i ? ", " : "") + std::to_string(s[i]);
  return out + (s.size() == 1 ? ",)" : ")");
}

void require_finite(const Matrix<double>& m, const std::string& what) {
  for (Index r = 0; r < m.rows(); ++r)
    for (Index c = 0; c < m.cols(); ++c)
      if (!std::isfinite(m(r, c)))
        throw std::invalid_argument(what + " has a non-finite value at row " + std::to_string(r) + ", column " +
                                    std::to_string(c));
}

// A motion in memory: SMPL-22 joints [T, 66] at 20 fps, or features [T, 263].
struct Motion {
  bool is_features = false;
  Matrix<double> values;
};

Motion read_npy_motion(const std::string& path, std::optional<double> fps) {
  fcm::NpyMatrix<double> a = fcm::load_npy_matrix<double>(path);  // rejects NaN / inf, naming the index
  const std::vector<Index>& s = a.shape;
  Motion m;
  if (s.size() == 2 && s[1] == motion::kFeatureDim) {
    m.is_features = true;
  } else if (s.size() == 3 && s[1] == motion::kNumJoints && s[2] == 3) {
    m.is_features = false;
  } else {
    throw fcm::FormatError(path + ": expected shape (T, 263) or (T, 22, 3), got " + numpy_shape(s));
  }
  if (s[0] < 1) throw fcm::FormatError(path + ": shape " + numpy_shape(s) + " has no frames (expected T >= 1)");
  m.values = std::move(a.matrix);
  if (!m.is_features) m.values.resize(s[0], motion::kJointsDim);  // [T*22, 3] -> [T, 66], same row-major order
  if (fps) {
    if (m.is_features)
      throw UsageError("--fps does not apply to features input " + path + " (features are 20 fps by definition)");
    m.values = motion::resample_linear(m.values, *fps, kRate);  // the BVH import's rule
  }
  return m;
}

// BVH import through the skeleton presets of fcm/motion/bvh_map.hpp (FK, joint map, units, resampling).
Motion read_bvh_motion(const std::string& path, const std::string& skeleton, std::optional<double> fps) {
  const motion::JointMap map = motion::joint_map_preset(skeleton);
  motion::Bvh bvh = motion::read_bvh(path);
  if (fps) bvh.frame_time = 1.0 / *fps;
  motion::ImportOptions opt;
  opt.target_fps = kRate;
  motion::ImportedMotion imported;
  try {
    imported = motion::import_smpl22(bvh, map, opt, path);
  } catch (const fcm::FormatError& e) {  // the preset's joints are not in this file
    throw fcm::FormatError("--skeleton " + skeleton + ": " + e.what());
  }
  if (imported.joints.rows() < 1) throw fcm::FormatError(path + ": the BVH has no frames (expected Frames: >= 1)");
  require_finite(imported.joints, path + ": the imported joints");
  return Motion{false, std::move(imported.joints)};
}

Motion read_motion(const std::string& path, const std::optional<std::string>& skeleton, std::optional<double> fps) {
  const std::string ext = lower_extension(path);
  if (ext != ".bvh" && ext != ".npy")
    throw UsageError(path + ": unknown input type '" + ext + "' (expected a .bvh or .npy file)");
  if (!fs::exists(path)) throw fcm::IoError(path + ": no such file");
  if (ext == ".bvh") {
    if (!skeleton) throw UsageError(path + ": a .bvh input needs --skeleton {bandai|cmu|smpl22}");
    return read_bvh_motion(path, *skeleton, fps);
  }
  if (skeleton) throw UsageError("--skeleton applies only to .bvh input, not to " + path);
  return read_npy_motion(path, fps);
}

Matrix<double> to_joints(const Motion& m) {
  return m.is_features ? motion::recover_from_ric(m.values) : m.values;
}

// A (22, 3) pose for --target-skeleton.
Matrix<double> read_target_skeleton(const std::string& path) {
  if (lower_extension(path) != ".npy") throw UsageError("--target-skeleton " + path + ": expected a .npy file");
  fcm::NpyMatrix<double> a = fcm::load_npy_matrix<double>(path);
  if (a.shape != std::vector<Index>{motion::kNumJoints, 3})
    throw fcm::FormatError(path + ": expected a target skeleton of shape (22, 3), got " + numpy_shape(a.shape));
  return std::move(a.matrix);
}

// OUT must name a file with the given extension in an existing directory; checked before any work so a long
// conversion does not end in a predictable failure. (The write itself is atomic whatever happens.)
void check_output(const std::string& out, const std::string& ext, const std::string& what) {
  if (lower_extension(out) != ext) throw UsageError(out + ": " + what + " must be written to a " + ext + " file");
  const fs::path p(out);
  const fs::path dir = p.has_parent_path() ? p.parent_path() : fs::path(".");
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) throw fcm::IoError(out + ": directory '" + dir.string() + "' does not exist");
  if (fs::is_directory(p, ec)) throw fcm::IoError(out + ": is a directory");
}

// Runs an atomic write, naming OUT first in its error (the library's message names the temporary file).
template <class F>
void writing(const std::string& out, F&& write) {
  try {
    write();
  } catch (const fcm::IoError& e) {
    throw fcm::IoError(out + ": cannot write: " + e.what());
  }
}

// An SMPL-22 joints matrix [T, 66] as a (T, 22, 3) float32 array.
void write_joints_npy(const std::string& out, const Matrix<double>& joints) {
  require_finite(joints, "the joints to write");
  const Matrix<float> f = joints.cast<float>();
  writing(out, [&] { fcm::save_npy(out, f, {f.rows(), motion::kNumJoints, 3}); });
}

void write_features_npy(const std::string& out, const Matrix<double>& features) {
  require_finite(features, "the features to write");
  const Matrix<float> f = features.cast<float>();
  writing(out, [&] { fcm::save_npy(out, f, {f.rows(), motion::kFeatureDim}); });
}

// BVH export through fcm/motion/bvh_export.hpp: the SMPL-22 skeleton with median bone lengths, rotations
// solved from the positions, 20 fps. Joints whose bone lengths vary (resampled or generated motion) come
// back from the file off by their bones' deviation from the median (millimetres for Bandai clips).
void write_bvh(const std::string& out, const Matrix<double>& joints) {
  require_finite(joints, "the joints to write");
  motion::ExportOptions opt;
  opt.fps = kRate;
  const std::string text = motion::format_smpl22_bvh(joints, opt);
  writing(out, [&] { fcm::write_file_atomically(out, text); });
}

struct ConvertArgs {
  std::string to, in, out;
  std::optional<std::string> skeleton, target_skeleton;
  std::optional<double> fps;
};

void run_convert(const ConvertArgs& a) {
  const std::string ext = a.to == "bvh" ? ".bvh" : ".npy";
  check_output(a.out, ext, a.to);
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
    Matrix<double> target;
    if (a.target_skeleton) {
      target = read_target_skeleton(*a.target_skeleton);
    } else {
      target.resize(motion::kNumJoints, 3);
      for (int j = 0; j < motion::kNumJoints; ++j) target.row(j) = m.values.row(0).segment(3 * j, 3);
    }
    Matrix<double> features;
    try {
      features = motion::process_motion(m.values, target).features;
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(a.in + ": cannot compute features: " + e.what());
    }
    write_features_npy(a.out, features);
  } else {
    write_bvh(a.out, to_joints(m));
  }
}

struct ViewArgs {
  std::string in, out, caption;
  std::optional<std::string> skeleton;
  std::optional<double> fps;
};

void run_view(const ViewArgs& a) {
  check_output(a.out, ".html", "the viewer");
  const Motion m = read_motion(a.in, a.skeleton, a.fps);
  const Matrix<double> joints = to_joints(m);
  require_finite(joints, "the joints to view");
  const std::vector<int> parents(motion::kParents.begin(), motion::kParents.end());
  const std::vector<std::string> names(motion::kJointNames.begin(), motion::kJointNames.end());
  fcm::viz::HtmlViewerOptions opt;
  opt.caption = a.caption;
  opt.title = "flowcomotion: " + (a.caption.empty() ? fs::path(a.in).filename().string() : a.caption);
  opt.fps = kRate;
  const std::string html = fcm::viz::render_html_viewer(joints, parents, opt, names);
  writing(a.out, [&] { fcm::write_file_atomically(a.out, html); });
}

// One line, whatever the message holds.
std::string one_line(std::string s) {
  for (char& c : s)
    if (c == '\n' || c == '\r') c = ' ';
  while (!s.empty() && s.back() == ' ') s.pop_back();
  return s;
}

int fail(const std::string& message, int code) {
  std::cerr << "flowcomotion: error: " << one_line(message) << std::endl;
  return code;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"flowcomotion: convert motions between BVH, SMPL-22 joints and HumanML3D features, and view them",
               "flowcomotion"};
  app.set_version_flag("--version", std::string("flowcomotion ") + FCM_TOOL_VERSION);
  app.require_subcommand(1);
  app.footer(
      "Inputs: IN.bvh (needs --skeleton), IN.npy of shape (T, 22, 3) (SMPL-22 joints, metres, Y up, 20 fps) or\n"
      "(T, 263) (HumanML3D features). Exit status: 0 ok, 1 bad data or I/O, 2 bad usage. Outputs are written\n"
      "atomically: on failure nothing is created and an existing OUT is left as it was.");

  const std::vector<std::string> skeletons = {"bandai", "cmu", "smpl22"};
  // CLI::PositiveNumber lets "nan" and "inf" through.
  const CLI::Validator positive_fps(
      [](std::string& s) -> std::string {
        double v = 0;
        if (!CLI::detail::lexical_cast(s, v) || !std::isfinite(v) || v <= 0)
          return "a frame rate must be a finite number > 0, got '" + s + "'";
        return {};
      },
      "FPS>0");
  const std::string fps_help =
      "input frame rate F > 0: .npy joints are resampled from F to 20 fps (linear, frame k = source k*F/20); "
      "for .bvh, replaces the Frame Time; not for features";

  ConvertArgs conv;
  std::string conv_skeleton, conv_target;
  double conv_fps = 0;
  CLI::App* convert = app.add_subcommand("convert", "convert IN to joints, features or BVH, written to OUT");
  convert->add_option("--to", conv.to, "output kind: joints -> (T, 22, 3) float32 .npy; features -> (T-1, 263) "
                                       "float32 .npy; bvh -> .bvh")
      ->required()
      ->check(CLI::IsMember({"joints", "features", "bvh"}));
  CLI::Option* conv_skel_opt = convert->add_option("--skeleton", conv_skeleton, "skeleton preset of a .bvh input")
                                   ->check(CLI::IsMember(skeletons));
  CLI::Option* conv_target_opt =
      convert->add_option("--target-skeleton", conv_target,
                          "(22, 3) .npy pose whose bone lengths the features impose (default: frame 0 of IN)");
  CLI::Option* conv_fps_opt = convert->add_option("--fps", conv_fps, fps_help)->check(positive_fps);
  convert->add_option("IN", conv.in, "input: .bvh, or .npy of shape (T, 22, 3) or (T, 263)")->required();
  convert->add_option("OUT", conv.out, "output file (.npy, or .bvh for --to bvh)")->required();

  ViewArgs view;
  std::string view_skeleton;
  double view_fps = 0;
  CLI::App* viewer = app.add_subcommand("view", "write a self-contained HTML viewer of IN (no network needed)");
  viewer->add_option("IN", view.in, "input: .bvh, or .npy of shape (T, 22, 3) or (T, 263)")->required();
  CLI::Option* view_skel_opt = viewer->add_option("--skeleton", view_skeleton, "skeleton preset of a .bvh input")
                                   ->check(CLI::IsMember(skeletons));
  CLI::Option* view_fps_opt = viewer->add_option("--fps", view_fps, fps_help)->check(positive_fps);
  viewer->add_option("--caption", view.caption, "text shown above the figure");
  viewer->add_option("-o,--output", view.out, "output .html file")->required();

  // CLI11 would call an unknown command "A subcommand is required"; name it instead.
  if (argc > 1 && argv[1][0] != '-' && std::string(argv[1]) != "convert" && std::string(argv[1]) != "view")
    return fail("unknown command '" + std::string(argv[1]) + "' (expected convert or view; see flowcomotion --help)", 2);
  try {
    app.parse(argc, argv);
  } catch (const CLI::CallForHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForAllHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForVersion& e) {
    return app.exit(e);
  } catch (const CLI::ParseError& e) {
    const std::string help = convert->parsed() ? "flowcomotion convert --help"
                             : viewer->parsed() ? "flowcomotion view --help"
                                                : "flowcomotion --help";
    return fail(std::string(e.what()) + " (see " + help + ")", 2);
  }

  try {
    if (convert->parsed()) {
      if (*conv_skel_opt) conv.skeleton = conv_skeleton;
      if (*conv_target_opt) conv.target_skeleton = conv_target;
      if (*conv_fps_opt) conv.fps = conv_fps;
      run_convert(conv);
    } else {
      if (*view_skel_opt) view.skeleton = view_skeleton;
      if (*view_fps_opt) view.fps = view_fps;
      run_view(view);
    }
  } catch (const UsageError& e) {
    return fail(e.what(), 2);
  } catch (const std::bad_alloc&) {
    return fail("out of memory", 1);
  } catch (const std::exception& e) {
    return fail(e.what(), 1);
  }
  return 0;
}
