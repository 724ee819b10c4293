// What the flowcomotion commands share, declared once: the usage error main turns into exit status 2, the
// output checks, the motion readers and writers, the options several commands take, and the run directory's
// files. Definitions are in common.cpp, except load_model and set_precision (load_model.cpp, the one file that
// instantiates every model type) and load_reconstructor (reconstruct.cpp).
// Each command is one .cpp that registers itself with add_<command>(app); main.cpp lists them.
//
// The types below that are only named (AnyModel, Normalizer, run::TrainConfig, ClipReconstruction) are declared,
// not included, so that a command pays to compile only the library headers it uses itself.
#pragma once

#include <CLI/CLI.hpp>

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"

#include <cstdint>
#include <filesystem>
#include <fstream>
#include <functional>
#include <memory>
#include <optional>
#include <set>
#include <stdexcept>
#include <string>
#include <vector>

#ifndef FCM_DEFAULT_MODEL_DIR
#define FCM_DEFAULT_MODEL_DIR "models/flowcomotion-small"
#endif

// Declared inside the ABI namespace, where the library defines them (include/fcm/core/abi.hpp).
namespace fcm::inline FCM_ABI {
class AnyModel;
namespace motion {
class Normalizer;
struct Bvh;
struct JointMap;
}  // namespace motion
namespace run { struct TrainConfig; }
namespace eval { struct ClipReconstruction; }
}  // namespace fcm::inline FCM_ABI

namespace fcm_cli {

namespace fs = std::filesystem;
using fcm::Index;
using fcm::Matrix;

// How the tool was called is wrong (exit 2), as opposed to bad data or I/O (exit 1).
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// A failure already reported by another process (rank 0 of a data-parallel run): exit status 1, no message.
struct SilentFailure : std::runtime_error {
  SilentFailure() : std::runtime_error("") {}
};

// The commands, in the order of `flowcomotion --help`. Each adds its subcommand, options and a callback
// that runs it once parsing has succeeded.
void add_convert(CLI::App& app);
void add_view(CLI::App& app);
void add_retarget(CLI::App& app);  // retarget.cpp
void add_train(CLI::App& app);
void add_reconstruct(CLI::App& app);
void add_evaluate(CLI::App& app);
void add_generate(CLI::App& app);
void add_check_prompts(CLI::App& app);

// ---- options ---------------------------------------------------------------------------------------------
// An option that is absent leaves the std::optional empty (no sentinel value).
template <class T>
CLI::Option* add_optional(CLI::App& app, const std::string& name, std::optional<T>& target, const std::string& help) {
  return app.add_option_function<T>(name, [&target](const T& v) { target = v; }, help);
}
void add_input_option(CLI::App& app, std::string& in);                              // IN: .bvh or .npy
void add_skeleton_option(CLI::App& app, std::optional<std::string>& skeleton);      // --skeleton {bandai|cmu|smpl22}
void add_fps_option(CLI::App& app, std::optional<double>& fps);                     // --fps F > 0
void add_data_option(CLI::App& app, std::string& data);                             // --data: a Bandai-Namco root
// --model: required when dir is empty, otherwise optional with dir as its documented default.
void add_model_option(CLI::App& app, std::string& dir);
void add_sampler_options(CLI::App& app, int& steps, std::string& solver);  // --steps, --solver
// --precision fp32|bf16 (fcm::Model::set_precision; apply it with set_precision below).
void add_precision_option(CLI::App& app, std::string& precision);
// The precision named by --precision on the model; what the CPU or FCM_ISA cannot run is a UsageError.
void set_precision(fcm::AnyModel& model, const std::string& precision);

// ---- outputs ---------------------------------------------------------------------------------------------
std::string lower_extension(const std::string& path);

// OUT must have one of `extensions` (else UsageError "OUT: <rule>") and lie in an existing directory; checked
// before any work so a long run does not end in a predictable failure. (Every write is atomic regardless.)
void check_output(const std::string& out, const std::set<std::string>& extensions, const std::string& rule);

// Runs an atomic write, naming OUT first in its error (the library's message names the temporary file).
template <class F>
void writing(const std::string& out, F&& write) {
  try {
    write();
  } catch (const fcm::IoError& e) {
    throw fcm::IoError(out + ": cannot write: " + e.what());
  }
}

void write_text(const std::string& out, const std::string& text);  // atomically, as writing() names OUT

// A training command's CSV log: truncated for a new run; for a resumed one (at the checkpoint's `step`), the
// rows past that step (written by a killed run after its last checkpoint) are dropped, then appended to.
std::ofstream open_training_log(const fs::path& file, bool resume, std::int64_t step);

void require_finite(const Matrix<double>& m, const std::string& what);  // ShapeError naming the first bad entry

// The output formats, 20 fps: joints [T, 66] as a (T, 22, 3) float32 .npy, features as (T, 263) float32, the
// SMPL-22 BVH (fcm/motion/bvh_export.hpp) and the self-contained HTML viewer.
void save_joints_npy(const fs::path& file, const Matrix<double>& joints);
void save_features_npy(const fs::path& file, const Matrix<double>& features);
std::string bvh_text(const Matrix<double>& joints);
std::string gltf_text(const std::string& out, const Matrix<double>& joints);  // .gltf or .glb (by OUT) of bvh_text's skeleton
std::string viewer_html(const Matrix<double>& joints, const std::string& caption, const std::string& title);

// The same, checked finite and written atomically to OUT with errors naming OUT.
void write_joints_npy(const std::string& out, const Matrix<double>& joints);
void write_features_npy(const std::string& out, const Matrix<double>& features);
void write_bvh(const std::string& out, const Matrix<double>& joints);

std::string fixed(double v, int digits);  // v with exactly `digits` decimals

// ---- inputs ----------------------------------------------------------------------------------------------
// A motion in memory: SMPL-22 joints [T, 66] at 20 fps, or HumanML3D features [T, 263].
struct Motion {
  bool is_features = false;
  Matrix<double> values;
};

// IN.bvh through the named skeleton preset (required), or IN.npy of shape (T, 22, 3) or (T, 263); --fps is
// the input's frame rate (common.cpp spells out the rules).
Motion read_motion(const std::string& path, const std::optional<std::string>& skeleton, std::optional<double> fps);
// The importer's map of --skeleton NAME for `bvh` (read from `path`): a preset, or "auto" for any rig.
fcm::motion::JointMap skeleton_joint_map(const fcm::motion::Bvh& bvh, const std::string& skeleton, const std::string& path);
Matrix<double> to_joints(const Motion& m);
Matrix<double> read_target_skeleton(const std::string& path);  // a (22, 3) pose for --target-skeleton
Matrix<double> first_frame_pose(const Matrix<double>& joints);  // frame 0 of joints [T, 66] as (22, 3)
// HumanML3D features of joints [T >= 2, 66] with target's bone lengths; FormatError naming `in` otherwise.
Matrix<double> joints_to_features(const std::string& in, const Matrix<double>& joints, const Matrix<double>& target);

// ---- run directories -------------------------------------------------------------------------------------
// A run directory written by `flowcomotion train` holds config.json (the full configuration, written by
// stage 1), Mean.npy / Std.npy (the per-dimension statistics of stage 1's training features; the feature bias
// is applied on load), cache/ (FeatureCache entries), stage1/ and stage2/ with model.safetensors,
// optimizer.safetensors and log.csv, and stage3/ with the flow head.

// The run's representation model: stage 2 if it exists, else stage 1 (or the stage asked for); `option`
// names the command-line option in errors.
fs::path run_model_file(const fs::path& dir, const std::string& option, int stage = 0);
fcm::motion::Normalizer run_normalizer(const fs::path& dir, double feat_bias);

// Loads the representation model of model_file once; the function reconstructs raw features [T, 263].
using Reconstructor =
    std::function<fcm::eval::ClipReconstruction(const fcm::motion::Normalizer& norm, const Matrix<double>& features)>;
Reconstructor load_reconstructor(const fcm::run::TrainConfig& cfg, const fs::path& model_file);

// The text-to-motion model of a run directory (fcm::AnyModel) with the solver asked for ("": the run's own).
fcm::AnyModel load_model(const std::string& dir, const std::string& solver);

}  // namespace fcm_cli
