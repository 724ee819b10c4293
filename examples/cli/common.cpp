// The shared pieces of the flowcomotion commands (common.hpp).
//
// Motion inputs, told apart by extension and then by shape:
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
#include "common.hpp"

#include "fcm/flow/solver.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/motion/bvh_export.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/gltf_export.hpp"
#include "fcm/motion/retarget.hpp"
#include "fcm/motion/skeleton.hpp"
#include "fcm/viz/html_viewer.hpp"

#include <charconv>
#include <cmath>
#include <fstream>
#include <iomanip>
#include <sstream>

namespace fcm_cli {

namespace motion = fcm::motion;

namespace {

constexpr double kRate = motion::kFps;  // 20: the rate of every joints/features array the tool writes

// NumPy's spelling of a shape, which is what users see when they print the array: (5, 7), (5,), ().
std::string numpy_shape(const std::vector<Index>& s) {
  std::string out = "(";
  for (size_t i = 0; i < s.size(); ++i) out += (i ? ", " : "") + std::to_string(s[i]);
  return out + (s.size() == 1 ? ",)" : ")");
}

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

}  // namespace

motion::JointMap skeleton_joint_map(const motion::Bvh& bvh, const std::string& skeleton, const std::string& path) {
  if (skeleton != "auto") return motion::joint_map_preset(skeleton);
  // Any rig: the joints found from its names and hierarchy, its units from its leg length (docs/retarget.md).
  const motion::RigMap rig = motion::auto_rig_map(bvh);
  try {
    motion::check_rig_map(bvh, rig, path);
  } catch (const fcm::ConfigError& e) {
    throw fcm::FormatError(std::string("--skeleton auto: ") + e.what());
  }
  return motion::import_map_from_rig(bvh, rig, motion::guess_metres_per_unit(bvh, rig), path);
}

namespace {

// BVH import through the skeleton presets of fcm/motion/bvh_map.hpp (FK, joint map, units, resampling), or
// any rig with --skeleton auto.
Motion read_bvh_motion(const std::string& path, const std::string& skeleton, std::optional<double> fps) {
  motion::Bvh bvh = motion::read_bvh(path);
  const motion::JointMap map = skeleton_joint_map(bvh, skeleton, path);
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

}  // namespace

// ---- options ---------------------------------------------------------------------------------------------

void add_input_option(CLI::App& app, std::string& in) {
  app.add_option("IN", in, "input: .bvh, or .npy of shape (T, 22, 3) or (T, 263)")->required();
}

void add_skeleton_option(CLI::App& app, std::optional<std::string>& skeleton) {
  add_optional(app, "--skeleton", skeleton,
               "skeleton of a .bvh input: a preset (bandai, cmu, smpl22) or auto (any rig: joints from its names and "
               "hierarchy, units from its legs; docs/retarget.md)")
      ->check(CLI::IsMember({"bandai", "cmu", "smpl22", "auto"}));
}

void add_fps_option(CLI::App& app, std::optional<double>& fps) {
  // CLI::PositiveNumber lets "nan" and "inf" through.
  const CLI::Validator positive_fps(
      [](std::string& s) -> std::string {
        double v = 0;
        if (!CLI::detail::lexical_cast(s, v) || !std::isfinite(v) || v <= 0)
          return "a frame rate must be a finite number > 0, got '" + s + "'";
        return {};
      },
      "FPS>0");
  add_optional(app, "--fps", fps,
               "input frame rate F > 0: .npy joints are resampled from F to 20 fps (linear, frame k = source "
               "k*F/20); for .bvh, replaces the Frame Time; not for features")
      ->check(positive_fps);
}

void add_data_option(CLI::App& app, std::string& data) {
  app.add_option("--data", data, "data root holding dataset-1/ and dataset-2/")->required();
}

void add_model_option(CLI::App& app, std::string& dir) {
  const std::string help = "run directory written by flowcomotion train";
  if (dir.empty())
    app.add_option("--model", dir, help)->required();
  else
    app.add_option("--model", dir, help + " (default " + dir + ")");
}

void add_sampler_options(CLI::App& app, int& steps, std::string& solver) {
  app.add_option("--steps", steps, "solver steps (default: the run's flow.sample_steps)")->check(CLI::PositiveNumber);
  app.add_option("--solver", solver, "ODE solver (default: the run's flow.solver)")
      ->check(CLI::IsMember(std::vector<std::string>(fcm::kSolverNames.begin(), fcm::kSolverNames.end())));
}

void add_precision_option(CLI::App& app, std::string& precision) {
  app.add_option("--precision", precision,
                 "fp32 (default) or bf16: the flow head's weight products in bfloat16 (AVX-512 BF16 CPUs; about 1.7x "
                 "faster at the paper's size, slightly different motion)")
      ->check(CLI::IsMember({"fp32", "bf16"}));
}

// ---- outputs ---------------------------------------------------------------------------------------------

std::string lower_extension(const std::string& path) {
  std::string e = fs::path(path).extension().string();
  for (char& c : e) c = static_cast<char>(c >= 'A' && c <= 'Z' ? c - 'A' + 'a' : c);
  return e;
}

void check_output(const std::string& out, const std::set<std::string>& extensions, const std::string& rule) {
  if (!extensions.count(lower_extension(out))) throw UsageError(out + ": " + rule);
  const fs::path p(out);
  const fs::path dir = p.has_parent_path() ? p.parent_path() : fs::path(".");
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) throw fcm::IoError(out + ": directory '" + dir.string() + "' does not exist");
  if (fs::is_directory(p, ec)) throw fcm::IoError(out + ": is a directory");
}

void write_text(const std::string& out, const std::string& text) {
  writing(out, [&] { fcm::write_file_atomically(out, text); });
}

void require_finite(const Matrix<double>& m, const std::string& what) {
  for (Index r = 0; r < m.rows(); ++r)
    for (Index c = 0; c < m.cols(); ++c)
      if (!std::isfinite(m(r, c)))
        throw fcm::ShapeError(what + " has a non-finite value at row " + std::to_string(r) + ", column " +
                              std::to_string(c));
}

void save_joints_npy(const fs::path& file, const Matrix<double>& joints) {
  const Matrix<float> f = joints.cast<float>();
  fcm::save_npy(file, f, {f.rows(), motion::kNumJoints, 3});
}

void save_features_npy(const fs::path& file, const Matrix<double>& features) {
  const Matrix<float> f = features.cast<float>();
  fcm::save_npy(file, f, {f.rows(), motion::kFeatureDim});
}

// Median bone lengths and rotations solved from the positions: joints whose bone lengths vary (resampled or
// generated motion) come back from the file off by their bones' deviation from the median (millimetres for
// Bandai clips).
std::string bvh_text(const Matrix<double>& joints) {
  motion::ExportOptions opt;
  opt.fps = kRate;
  return motion::format_smpl22_bvh(joints, opt);
}

std::string gltf_text(const std::string& out, const Matrix<double>& joints) {
  motion::ExportOptions opt;
  opt.fps = kRate;
  const motion::Bvh bvh = motion::smpl22_to_bvh(joints, opt);
  return lower_extension(out) == ".glb" ? motion::format_glb(bvh) : motion::format_gltf(bvh);
}

std::string viewer_html(const Matrix<double>& joints, const std::string& caption, const std::string& title) {
  const std::vector<int> parents(motion::kParents.begin(), motion::kParents.end());
  const std::vector<std::string> names(motion::kJointNames.begin(), motion::kJointNames.end());
  fcm::viz::HtmlViewerOptions opt;
  opt.caption = caption;
  opt.title = title;
  opt.fps = kRate;
  return fcm::viz::render_html_viewer(joints, parents, opt, names);
}

void write_joints_npy(const std::string& out, const Matrix<double>& joints) {
  require_finite(joints, "the joints to write");
  writing(out, [&] { save_joints_npy(out, joints); });
}

void write_features_npy(const std::string& out, const Matrix<double>& features) {
  require_finite(features, "the features to write");
  writing(out, [&] { save_features_npy(out, features); });
}

void write_bvh(const std::string& out, const Matrix<double>& joints) {
  require_finite(joints, "the joints to write");
  write_text(out, bvh_text(joints));
}

std::string fixed(double v, int digits) {
  std::ostringstream o;
  o << std::fixed << std::setprecision(digits) << v;
  return o.str();
}

// ---- inputs ----------------------------------------------------------------------------------------------

Motion read_motion(const std::string& path, const std::optional<std::string>& skeleton, std::optional<double> fps) {
  const std::string ext = lower_extension(path);
  if (ext != ".bvh" && ext != ".npy")
    throw UsageError(path + ": unknown input type '" + ext + "' (expected a .bvh or .npy file)");
  if (!fs::exists(path)) throw fcm::IoError(path + ": no such file");
  if (ext == ".bvh") {
    if (!skeleton) throw UsageError(path + ": a .bvh input needs --skeleton {bandai|cmu|smpl22|auto}");
    return read_bvh_motion(path, *skeleton, fps);
  }
  if (skeleton) throw UsageError("--skeleton applies only to .bvh input, not to " + path);
  return read_npy_motion(path, fps);
}

Matrix<double> to_joints(const Motion& m) {
  return m.is_features ? motion::recover_from_ric(m.values) : m.values;
}

Matrix<double> read_target_skeleton(const std::string& path) {
  if (lower_extension(path) != ".npy") throw UsageError("--target-skeleton " + path + ": expected a .npy file");
  fcm::NpyMatrix<double> a = fcm::load_npy_matrix<double>(path);
  if (a.shape != std::vector<Index>{motion::kNumJoints, 3})
    throw fcm::FormatError(path + ": expected a target skeleton of shape (22, 3), got " + numpy_shape(a.shape));
  return std::move(a.matrix);
}

Matrix<double> first_frame_pose(const Matrix<double>& joints) {
  Matrix<double> pose(motion::kNumJoints, 3);
  for (int j = 0; j < motion::kNumJoints; ++j) pose.row(j) = joints.row(0).segment(3 * j, 3);
  return pose;
}

Matrix<double> joints_to_features(const std::string& in, const Matrix<double>& joints, const Matrix<double>& target) {
  try {
    return motion::process_motion(joints, target).features;
  } catch (const fcm::Error& e) {
    throw fcm::FormatError(in + ": cannot compute features: " + e.what());
  }
}

// ---- run directories -------------------------------------------------------------------------------------

fs::path run_model_file(const fs::path& dir, const std::string& option, int stage) {
  if (!fs::is_directory(dir)) throw UsageError(option + " " + dir.string() + ": not a directory");
  if (stage != 0) {
    const fs::path f = dir / ("stage" + std::to_string(stage)) / "model.safetensors";
    if (!fs::exists(f)) throw fcm::IoError(option + " " + dir.string() + ": no " + f.string());
    return f;
  }
  fs::path f = dir / "stage2" / "model.safetensors";
  if (!fs::exists(f)) f = dir / "stage1" / "model.safetensors";
  if (!fs::exists(f)) throw fcm::IoError(option + " " + dir.string() + ": no stage2/ or stage1/model.safetensors");
  return f;
}

motion::Normalizer run_normalizer(const fs::path& dir, double feat_bias) {
  return motion::Normalizer::load(dir / "Mean.npy", dir / "Std.npy").with_feature_bias(feat_bias);
}

// Resuming at `step`: the log's rows after it (steps the killed run took past its last checkpoint, and a row
// cut short by the kill) are dropped, so the resumed run's rows follow on without duplicates.
namespace {

void trim_training_log(const fs::path& file, std::int64_t step) {
  std::error_code ec;
  if (!fs::is_regular_file(file, ec)) return;
  const std::string text = fcm::read_file_bytes(file);
  std::string kept;
  size_t b = 0;
  bool header = true;
  while (b < text.size()) {
    const size_t e = text.find('\n', b);
    if (e == std::string::npos) break;  // an unterminated last row was being written when the run died
    const std::string line = text.substr(b, e - b + 1);
    b = e + 1;
    if (header) {
      kept += line;
      header = false;
      continue;
    }
    long long row_step = -1;
    const auto r = std::from_chars(line.data(), line.data() + line.size(), row_step);
    if (r.ec != std::errc() || *r.ptr != ',' || row_step > step) break;
    kept += line;
  }
  if (kept.size() != text.size()) fcm::write_file_atomically(file, kept);
}

}  // namespace

std::ofstream open_training_log(const fs::path& file, bool resume, std::int64_t step) {
  if (resume) trim_training_log(file, step);
  std::ofstream csv(file, resume ? std::ios::app : std::ios::trunc);
  if (!csv) throw fcm::IoError(file.string() + ": cannot open for writing");
  csv.seekp(0, std::ios::end);
  return csv;
}

}  // namespace fcm_cli
