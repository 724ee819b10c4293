// flowcomotion: the command-line tool. Converts motions between BVH, SMPL-22 joint positions and HumanML3D's
// 263-d features, and writes a self-contained HTML viewer for one.
//
//   flowcomotion convert --to {joints|features|bvh} [--skeleton {bandai|cmu|smpl22}] [--target-skeleton J.npy]
//                        [--fps F] IN OUT
//   flowcomotion view IN [--skeleton ...] [--fps F] [--caption TEXT] -o OUT.html
//   flowcomotion train --stage {1|2|3} --config FILE --data DIR --out DIR [--resume]
//   flowcomotion reconstruct --model DIR [--skeleton ...] IN OUT.npy
//   flowcomotion evaluate --model DIR --data DIR [--split {test|train}] [--stage {1|2}] [--max-clips N]
//                         [--json FILE]
//
// train: representation stage 1 (encoder + representation + decoder) or 2 (decoder fine-tuning, stage 1's
// model from OUT/stage1) on the training split of a Bandai-Namco data root DIR (dataset-1/, dataset-2/);
// features are cached in OUT/cache. OUT gets config.json, Mean.npy / Std.npy (statistics of the stage 1
// training features), stageN/{model,optimizer}.safetensors and stageN/log.csv; progress goes to stderr.
// --resume continues stage N bit-exactly from its checkpoint. Stage 3 trains the text encoder and the flow
// head (config "flow") on OUT's frozen stage 2 model (stage 1 if there is none) into OUT/stage3, logging the
// held-out flow loss of the test takes. reconstruct: encodes and decodes IN (a .bvh
// with --skeleton, joints or features .npy) with OUT's stage 2 model (stage 1 if there is none) and writes
// the recovered joints (T', 22, 3), T' = the number of feature frames (one fewer than joint frames).
// evaluate: reconstructs every clip of the Bandai split with the model (fcm/eval/reconstruction.hpp) and
// prints MPJPE, root trajectory error, per-block feature error and codebook usage/perplexity as JSON.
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

#include <set>

#if defined(__GLIBC__)
#include <malloc.h>
#endif

#include "fcm/data/bandai.hpp"
#include "fcm/data/cache.hpp"
#include "fcm/eval/reconstruction.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/motion/bvh_export.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/skeleton.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/flow_stage.hpp"
#include "fcm/train/trainer.hpp"
#include "fcm/viz/html_viewer.hpp"

#include "cli_generate.hpp"

#include <algorithm>
#include <cmath>
#include <exception>
#include <filesystem>
#include <fstream>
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
        throw fcm::ShapeError(what + " has a non-finite value at row " + std::to_string(r) + ", column " +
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
    } catch (const fcm::Error& e) {
      throw fcm::FormatError(a.in + ": cannot compute features: " + e.what());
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
// ---- train / reconstruct ---------------------------------------------------------------------------------
// A run directory OUT holds config.json (the full configuration, written by stage 1), Mean.npy / Std.npy (the
// per-dimension statistics of stage 1's training features; the feature bias is applied on load),
// cache/ (FeatureCache entries), and stage1/, stage2/ with model.safetensors, optimizer.safetensors, log.csv.

constexpr const char* kFeatureCodeVersion = "bandai-features-1";

// The run directory's model: stage 2 if it exists, else stage 1 (or the stage asked for).
fs::path run_model_file(const fs::path& dir, const std::string& option, int stage = 0) {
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

struct TrainArgs {
  int stage = 1;
  std::string config, data, out;
  bool resume = false;
};

fcm::motion::Normalizer run_normalizer(const fs::path& out, double feat_bias) {
  return fcm::motion::Normalizer::load(out / "Mean.npy", out / "Std.npy").with_feature_bias(feat_bias);
}

// Mean and std of every feature dimension over all frames of the dataset (how HumanML3D's Mean.npy / Std.npy
// are made), the std floored so a constant dimension does not divide by 0.
void write_statistics(const fs::path& out, const fcm::data::BandaiDataset& ds) {
  const Index D = motion::kFeatureDim;
  Eigen::RowVectorXd sum = Eigen::RowVectorXd::Zero(D), sq = Eigen::RowVectorXd::Zero(D);
  double n = 0;
  for (size_t i = 0; i < ds.size(); ++i) {
    const Matrix<double> m = ds.motion(i).cast<double>();
    sum += m.colwise().sum();
    sq += m.array().square().matrix().colwise().sum();
    n += static_cast<double>(m.rows());
  }
  const Eigen::RowVectorXd mean = sum / n;
  Eigen::RowVectorXd var = sq / n - mean.array().square().matrix();
  Matrix<float> mf(1, D), sf(1, D);
  for (Index d = 0; d < D; ++d) {
    mf(0, d) = static_cast<float>(mean(d));
    sf(0, d) = static_cast<float>(std::max(std::sqrt(std::max(var(d), 0.0)), 1e-3));
  }
  fcm::save_npy((out / "Mean.npy").string(), mf, {D});
  fcm::save_npy((out / "Std.npy").string(), sf, {D});
}

template <class R>
void train_with(const fcm::train::TrainConfig& cfg, const TrainArgs& a, const fcm::data::BandaiDataset& ds) {
  namespace tr = fcm::train;
  const fs::path out = a.out, stage_dir = out / ("stage" + std::to_string(a.stage));
  if (a.stage == 1 && !a.resume) write_statistics(out, ds);
  const motion::Normalizer norm = run_normalizer(out, cfg.data.feat_bias);
  fcm::data::BatchConfig bc;
  bc.batch_size = cfg.data.batch_size;
  bc.bucket_width = cfg.data.bucket_width;
  bc.crop.max_length = cfg.data.max_length;
  bc.seed = fcm::data::seed_of(cfg.seed, static_cast<std::uint64_t>(a.stage));
  const fcm::data::Batcher<fcm::data::BandaiDataset> batcher(ds, bc, &norm);
  const fcm::KinematicLoss<float> loss(a.stage == 1 ? cfg.loss.stage1 : cfg.loss.stage2, norm);
  tr::Autoencoder<R> model(cfg.model);
  fcm::initialize<float>(model, cfg.seed);
  if (a.stage == 2 && !a.resume) fcm::load_module<float>(out / "stage1" / "model.safetensors", model);
  tr::Trainer<R, fcm::data::BandaiDataset> trainer(cfg, a.stage, model, batcher, loss);
  if (a.resume) trainer.load(stage_dir);
  fs::create_directories(stage_dir);
  std::ofstream csv(stage_dir / "log.csv", a.resume ? std::ios::app : std::ios::trunc);
  if (!csv) throw fcm::IoError((stage_dir / "log.csv").string() + ": cannot open for writing");
  csv.seekp(0, std::ios::end);
  trainer.set_log(&csv);
  trainer.set_progress(&std::cerr);
  trainer.run(cfg.optim.steps, stage_dir);
}

// Every training step frees and re-allocates tens of MB of saved forward state. glibc hands such blocks back
// to the OS and pages them in again on the next step, which made training forwards 2-3x slower
// (bench/bench_repr.cpp, docs/benchmarks.md). The tool keeps freed memory in the process instead.
void keep_freed_memory() {
#if defined(__GLIBC__)
  mallopt(M_MMAP_THRESHOLD, 32 << 20);  // glibc's maximum on 64-bit: larger blocks still use mmap
  mallopt(M_TRIM_THRESHOLD, 1 << 30);
#endif
}

// Stage 3: the learned text encoder and the flow head on the frozen stage 2 (or stage 1) model of OUT,
// trained on the training split, with the held-out flow loss of the test split in the log.
template <class Block>
void train_flow_with(const fcm::train::TrainConfig& cfg, const TrainArgs& a,
                     const fcm::train::LatentEncoder<float>& encode, const fcm::data::BandaiDataset& train_ds,
                     const fcm::data::BandaiDataset& test_ds, const motion::Normalizer& norm) {
  namespace tr = fcm::train;
  const fs::path stage_dir = fs::path(a.out) / "stage3";
  fcm::data::BatchConfig bc;
  bc.batch_size = cfg.flow.batch_size;
  bc.bucket_width = cfg.data.bucket_width;
  bc.crop.max_length = cfg.flow.max_length;
  bc.seed = fcm::data::seed_of(cfg.seed, 3);
  const fcm::data::Batcher<fcm::data::BandaiDataset> batcher(train_ds, bc, &norm);
  fcm::data::BatchConfig hc = bc;
  hc.seed = fcm::data::seed_of(cfg.seed, 0x74657374ULL);
  const fcm::data::Batcher<fcm::data::BandaiDataset> heldout(test_ds, hc, &norm);
  const fcm::text::Vocabulary vocab = a.resume ? fcm::text::Vocabulary::load(stage_dir / "vocabulary.json")
                                               : tr::build_vocabulary(tr::all_captions(train_ds, 16), cfg.flow);
  tr::FlowHead<Block> head(vocab, cfg.flow, cfg.model.z_dim());
  fcm::initialize<float>(head, fcm::data::seed_of(cfg.seed, 3));
  if (!a.resume) {
    std::cerr << "flowcomotion: latent statistics over the training clips" << std::endl;
    const auto [mean, sd] = tr::latent_statistics<float>(encode, cfg.model.z_dim(), batcher);
    head.set_latent_statistics(mean, sd);
  }
  tr::FlowTrainer<Block, fcm::data::BandaiDataset> trainer(cfg, encode, head, batcher, &heldout);
  if (a.resume) trainer.load(stage_dir);
  fs::create_directories(stage_dir);
  if (!a.resume) fcm::write_file_atomically(stage_dir / "config.json", tr::to_json(cfg).dump(2) + "\n");
  std::ofstream csv(stage_dir / "log.csv", a.resume ? std::ios::app : std::ios::trunc);
  if (!csv) throw fcm::IoError((stage_dir / "log.csv").string() + ": cannot open for writing");
  csv.seekp(0, std::ios::end);
  trainer.set_log(&csv);
  trainer.set_progress(&std::cerr);
  trainer.run(cfg.flow.optim.steps, stage_dir);
}

template <class R>
void train_stage3_with(const fcm::train::TrainConfig& cfg, const TrainArgs& a, const fcm::data::BandaiDataset& train_ds,
                       const fcm::data::BandaiDataset& test_ds) {
  namespace tr = fcm::train;
  const fs::path out = a.out;
  const motion::Normalizer norm = run_normalizer(out, cfg.data.feat_bias);
  tr::Autoencoder<R> rep(cfg.model);
  fcm::load_module<float>(run_model_file(out, "--out"), rep);
  const tr::LatentEncoder<float> encode = tr::frozen_encoder(rep);
  if (cfg.flow.block == tr::FlowBlockKind::Orbit)
    train_flow_with<fcm::OrbitBlock<float>>(cfg, a, encode, train_ds, test_ds, norm);
  else
    train_flow_with<fcm::NovaBlock<float>>(cfg, a, encode, train_ds, test_ds, norm);
}

void run_train(const TrainArgs& a) {
  namespace tr = fcm::train;
  keep_freed_memory();
  const tr::TrainConfig cfg = tr::load_config(a.config);
  const fs::path out = a.out, stage_dir = out / ("stage" + std::to_string(a.stage));
  if (!fs::is_directory(a.data)) throw UsageError("--data " + a.data + ": not a directory");
  if (a.resume && !fs::exists(stage_dir / "model.safetensors"))
    throw UsageError("--resume: no checkpoint in " + stage_dir.string());
  if (!a.resume && fs::exists(stage_dir / "model.safetensors"))
    throw UsageError(stage_dir.string() + " already holds a checkpoint (pass --resume to continue it)");
  if (a.stage >= 2 && !fs::exists(out / "stage1" / "model.safetensors"))
    throw UsageError("--stage " + std::to_string(a.stage) + " needs stage 1's model in " + (out / "stage1").string() +
                     " (run --stage 1 first)");
  if (a.stage >= 2 || a.resume) {
    // The run's model must be the one the earlier stage trained: compare with the recorded configuration.
    const tr::TrainConfig recorded = tr::load_config(out / "config.json");
    if (tr::to_json(recorded)["model"] != tr::to_json(cfg)["model"] ||
        recorded.representation != cfg.representation)
      throw UsageError("--config " + a.config + ": the model differs from the one recorded in " +
                       (out / "config.json").string());
  }
  if (a.stage == 3 && a.resume) {
    // The flow head being resumed must be the one stage 3 started (its architecture; steps may change).
    const auto head_of = [](const tr::TrainConfig& c) {
      nlohmann::json f = tr::to_json(c)["flow"];
      for (const char* k : {"optim", "eval_every", "eval_batches", "sample_steps", "solver", "cfg_scale"}) f.erase(k);
      return f;
    };
    if (head_of(tr::load_config(stage_dir / "config.json")) != head_of(cfg))
      throw UsageError("--config " + a.config + ": the flow head differs from the one recorded in " +
                       (stage_dir / "config.json").string());
  }
  std::vector<fcm::data::BandaiClip> clips =
      fcm::data::bandai_subset(fcm::data::list_bandai_corpus(a.data), fcm::data::Split::train);
  if (cfg.data.max_clips > 0 && static_cast<Index>(clips.size()) > cfg.data.max_clips)
    clips.resize(static_cast<size_t>(cfg.data.max_clips));
  if (clips.empty()) throw fcm::FormatError("--data " + a.data + ": no training clips found");
  fs::create_directories(out);
  if (a.stage == 1 && !a.resume) fcm::write_file_atomically(out / "config.json", tr::to_json(cfg).dump(2) + "\n");
  fcm::data::FeatureCache cache({out / "cache", "bandai", "fps=20;target=frame0", kFeatureCodeVersion},
                                [](const fs::path& p) { return tr::bandai_clip_features(p); });
  std::cerr << "flowcomotion: loading " << clips.size() << " clips" << std::endl;
  const fcm::data::BandaiDataset ds(clips, cache.as_processor(), fcm::data::BandaiDatasetConfig{0, 16, 4});
  if (a.stage == 3) {
    std::vector<fcm::data::BandaiClip> test =
        fcm::data::bandai_subset(fcm::data::list_bandai_corpus(a.data), fcm::data::Split::test);
    if (cfg.data.max_clips > 0 && static_cast<Index>(test.size()) > cfg.data.max_clips)
      test.resize(static_cast<size_t>(cfg.data.max_clips));
    if (test.empty()) throw fcm::FormatError("--data " + a.data + ": no held-out clips found");
    std::cerr << "flowcomotion: loading " << test.size() << " held-out clips" << std::endl;
    const fcm::data::BandaiDataset test_ds(test, cache.as_processor(), fcm::data::BandaiDatasetConfig{0, 16, 4});
    switch (cfg.representation) {
      case tr::RepresentationKind::Hybrid: train_stage3_with<fcm::HybridRepr<float>>(cfg, a, ds, test_ds); break;
      case tr::RepresentationKind::Latent: train_stage3_with<fcm::LatentOnlyRepr<float>>(cfg, a, ds, test_ds); break;
      case tr::RepresentationKind::Token: train_stage3_with<fcm::TokenOnlyRepr<float>>(cfg, a, ds, test_ds); break;
    }
    return;
  }
  switch (cfg.representation) {
    case tr::RepresentationKind::Hybrid: train_with<fcm::HybridRepr<float>>(cfg, a, ds); break;
    case tr::RepresentationKind::Latent: train_with<fcm::LatentOnlyRepr<float>>(cfg, a, ds); break;
    case tr::RepresentationKind::Token: train_with<fcm::TokenOnlyRepr<float>>(cfg, a, ds); break;
  }
}

struct ReconstructArgs {
  std::string model, in, out;
  std::optional<std::string> skeleton;
};

template <class R>
Matrix<double> reconstruct_with(const fcm::train::TrainConfig& cfg, const fs::path& model_file,
                                const motion::Normalizer& norm, const Matrix<double>& features) {
  fcm::train::Autoencoder<R> model(cfg.model);
  fcm::load_module<float>(model_file, model);
  try {
    return fcm::eval::reconstruct_clip(model, norm, features, cfg.data.max_length).features;
  } catch (const fcm::ShapeError& e) {
    throw fcm::FormatError(std::string("the input cannot be reconstructed: ") + e.what());
  }
}

// ---- evaluate --------------------------------------------------------------------------------------------
struct EvaluateArgs {
  std::string model, data, json;
  std::string split = "test";
  int stage = 0;
  Index max_clips = 0;
};

template <class R>
fcm::eval::ReconstructionMetrics evaluate_with(const fcm::train::TrainConfig& cfg, const fs::path& model_file,
                                               const fs::path& dir, const std::vector<fcm::data::BandaiClip>& clips) {
  fcm::train::Autoencoder<R> model(cfg.model);
  fcm::load_module<float>(model_file, model);
  const motion::Normalizer plain = motion::Normalizer::load(dir / "Mean.npy", dir / "Std.npy");
  const motion::Normalizer norm = plain.with_feature_bias(cfg.data.feat_bias);
  const Index K = cfg.representation == fcm::train::RepresentationKind::Latent ? 0 : cfg.model.codebook_size;
  fcm::eval::ReconstructionEvaluator ev(plain.stddev(), K);
  for (size_t i = 0; i < clips.size(); ++i) {
    const Matrix<double> f = fcm::train::bandai_clip_features(clips[i].path).cast<double>();
    if (f.rows() < fcm::kVaeMinFrames) continue;
    ev.add(f, fcm::eval::reconstruct_clip(model, norm, f, cfg.data.max_length));
    if ((i + 1) % 50 == 0) std::cerr << "flowcomotion: evaluated " << (i + 1) << "/" << clips.size() << " clips" << std::endl;
  }
  return ev.finish();
}

void run_evaluate(const EvaluateArgs& a) {
  namespace tr = fcm::train;
  const fs::path dir = a.model;
  const fs::path model_file = run_model_file(dir, "--model", a.stage);
  if (!a.json.empty()) check_output(a.json, ".json", "metrics");
  if (!fs::is_directory(a.data)) throw UsageError("--data " + a.data + ": not a directory");
  const tr::TrainConfig cfg = tr::load_config(dir / "config.json");
  std::vector<fcm::data::BandaiClip> clips = fcm::data::bandai_subset(
      fcm::data::list_bandai_corpus(a.data), a.split == "test" ? fcm::data::Split::test : fcm::data::Split::train);
  if (a.max_clips > 0 && static_cast<Index>(clips.size()) > a.max_clips) clips.resize(static_cast<size_t>(a.max_clips));
  if (clips.empty()) throw fcm::FormatError("--data " + a.data + ": no " + a.split + " clips found");
  fcm::eval::ReconstructionMetrics m;
  switch (cfg.representation) {
    case tr::RepresentationKind::Hybrid: m = evaluate_with<fcm::HybridRepr<float>>(cfg, model_file, dir, clips); break;
    case tr::RepresentationKind::Latent: m = evaluate_with<fcm::LatentOnlyRepr<float>>(cfg, model_file, dir, clips); break;
    case tr::RepresentationKind::Token: m = evaluate_with<fcm::TokenOnlyRepr<float>>(cfg, model_file, dir, clips); break;
  }
  nlohmann::json blocks = nlohmann::json::object();
  for (size_t k = 0; k < motion::kFeatureBlocks.size(); ++k) blocks[motion::kFeatureBlocks[k].name] = m.block_rmse[k];
  const nlohmann::json j = {{"model", model_file.string()}, {"representation", tr::to_string(cfg.representation)},
                            {"split", a.split}, {"clips", m.clips}, {"frames", m.frames},
                            {"mpjpe_mm", m.mpjpe_mm}, {"global_mpjpe_mm", m.global_mpjpe_mm},
                            {"root_error_mm", m.root_error_mm}, {"block_rmse_std", blocks},
                            {"codebook_size", m.codebook_size}, {"codebook_usage", m.codebook_usage},
                            {"perplexity", m.perplexity}, {"reconstruct_frames_per_s", m.frames_per_s}};
  std::cout << j.dump(2) << std::endl;
  if (!a.json.empty()) fcm::write_file_atomically(a.json, j.dump(2) + "\n");
}

void run_reconstruct(const ReconstructArgs& a) {
  namespace tr = fcm::train;
  check_output(a.out, ".npy", "joints");
  const fs::path dir = a.model;
  const fs::path model_file = run_model_file(dir, "--model");
  const tr::TrainConfig cfg = tr::load_config(dir / "config.json");
  const motion::Normalizer norm = run_normalizer(dir, cfg.data.feat_bias);
  const Motion m = read_motion(a.in, a.skeleton, std::nullopt);
  Matrix<double> features;
  if (m.is_features) {
    features = m.values;
  } else {
    if (m.values.rows() < 2) throw fcm::FormatError(a.in + ": needs at least 2 frames of joints");
    Matrix<double> target(motion::kNumJoints, 3);
    for (int j = 0; j < motion::kNumJoints; ++j) target.row(j) = m.values.row(0).segment(3 * j, 3);
    try {
      features = motion::process_motion(m.values, target).features;
    } catch (const fcm::Error& e) {
      throw fcm::FormatError(a.in + ": cannot compute features: " + e.what());
    }
  }
  Matrix<double> rec;
  switch (cfg.representation) {
    case tr::RepresentationKind::Hybrid: rec = reconstruct_with<fcm::HybridRepr<float>>(cfg, model_file, norm, features); break;
    case tr::RepresentationKind::Latent: rec = reconstruct_with<fcm::LatentOnlyRepr<float>>(cfg, model_file, norm, features); break;
    case tr::RepresentationKind::Token: rec = reconstruct_with<fcm::TokenOnlyRepr<float>>(cfg, model_file, norm, features); break;
  }
  write_joints_npy(a.out, motion::recover_from_ric(rec));
}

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
  CLI::App app{"flowcomotion: convert motions between BVH, SMPL-22 joints and HumanML3D features, view them, train the "
               "motion representation and reconstruct motions with it",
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

  TrainArgs train_args;
  CLI::App* train = app.add_subcommand("train", "train stage 1, 2 (representation) or 3 (flow head) on a Bandai-Namco data root");
  train->add_option("--stage", train_args.stage,
                    "1: encoder, representation and decoder; 2: decoder fine-tuning; 3: text encoder and flow head "
                    "on the frozen representation")
      ->required()
      ->check(CLI::IsMember({1, 2, 3}));
  train->add_option("--config", train_args.config, "JSON training configuration (see configs/tiny.json)")->required();
  train->add_option("--data", train_args.data, "data root holding dataset-1/ and dataset-2/")->required();
  train->add_option("--out", train_args.out, "run directory (config, statistics, cache, checkpoints, logs)")->required();
  train->add_flag("--resume", train_args.resume, "continue the stage from its checkpoint in OUT");

  ReconstructArgs rec_args;
  std::string rec_skeleton;
  CLI::App* reconstruct = app.add_subcommand("reconstruct", "encode and decode IN with a trained model; write joints");
  reconstruct->add_option("--model", rec_args.model, "run directory written by flowcomotion train")->required();
  CLI::Option* rec_skel_opt = reconstruct->add_option("--skeleton", rec_skeleton, "skeleton preset of a .bvh input")
                                  ->check(CLI::IsMember(skeletons));
  reconstruct->add_option("IN", rec_args.in, "input: .bvh, or .npy of shape (T, 22, 3) or (T, 263)")->required();
  reconstruct->add_option("OUT", rec_args.out, "output joints .npy of shape (T, 22, 3)")->required();

  EvaluateArgs eval_args;
  CLI::App* evaluate = app.add_subcommand(
      "evaluate", "reconstruct every clip of a Bandai-Namco split with a trained model; print the metrics as JSON");
  evaluate->add_option("--model", eval_args.model, "run directory written by flowcomotion train")->required();
  evaluate->add_option("--data", eval_args.data, "data root holding dataset-1/ and dataset-2/")->required();
  evaluate->add_option("--split", eval_args.split, "which clips: the held-out takes (test) or the training ones")
      ->check(CLI::IsMember({"test", "train"}));
  evaluate->add_option("--stage", eval_args.stage, "evaluate stage1/ or stage2/ (default: stage 2 if present)")
      ->check(CLI::IsMember({1, 2}));
  evaluate->add_option("--max-clips", eval_args.max_clips, "evaluate only the first N clips of the split")
      ->check(CLI::PositiveNumber);
  evaluate->add_option("--json", eval_args.json, "also write the metrics to this .json file");

  fcm_cli::GenerateArgs gen_args;
  CLI::App* generate = app.add_subcommand("generate", "generate motions from text with a trained model; write .bvh, .npy or .html");
  fcm_cli::add_generate_options(*generate, gen_args);
  fcm_cli::CheckPromptsArgs prompt_args;
  CLI::App* check_prompts = app.add_subcommand(
      "check-prompts", "score a trained model on kinematic prompt checks (turn side, waving hand, walking direction)");
  fcm_cli::add_check_prompts_options(*check_prompts, prompt_args);

  // CLI11 would call an unknown command "A subcommand is required"; name it instead.
  const std::set<std::string> commands = {"convert", "view", "train", "reconstruct", "evaluate",
                                          "generate", "check-prompts"};
  if (argc > 1 && argv[1][0] != '-' && !commands.count(argv[1]))
    return fail("unknown command '" + std::string(argv[1]) +
                    "' (expected convert, view, train, reconstruct, evaluate, generate or check-prompts; see "
                    "flowcomotion --help)",
                2);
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
                             : train->parsed() ? "flowcomotion train --help"
                             : reconstruct->parsed() ? "flowcomotion reconstruct --help"
                             : evaluate->parsed() ? "flowcomotion evaluate --help"
                             : generate->parsed() ? "flowcomotion generate --help"
                             : check_prompts->parsed() ? "flowcomotion check-prompts --help"
                                                : "flowcomotion --help";
    return fail(std::string(e.what()) + " (see " + help + ")", 2);
  }

  try {
    if (convert->parsed()) {
      if (*conv_skel_opt) conv.skeleton = conv_skeleton;
      if (*conv_target_opt) conv.target_skeleton = conv_target;
      if (*conv_fps_opt) conv.fps = conv_fps;
      run_convert(conv);
    } else if (train->parsed()) {
      run_train(train_args);
    } else if (reconstruct->parsed()) {
      if (*rec_skel_opt) rec_args.skeleton = rec_skeleton;
      run_reconstruct(rec_args);
    } else if (evaluate->parsed()) {
      run_evaluate(eval_args);
    } else if (generate->parsed()) {
      fcm_cli::run_generate(gen_args);
    } else if (check_prompts->parsed()) {
      fcm_cli::run_check_prompts(prompt_args);
    } else {
      if (*view_skel_opt) view.skeleton = view_skeleton;
      if (*view_fps_opt) view.fps = view_fps;
      run_view(view);
    }
  } catch (const fcm_cli::UsageError& e) {
    return fail(e.what(), 2);
  } catch (const UsageError& e) {
    return fail(e.what(), 2);
  } catch (const std::bad_alloc&) {
    return fail("out of memory", 1);
  } catch (const std::exception& e) {
    return fail(e.what(), 1);
  }
  return 0;
}
