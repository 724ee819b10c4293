// flowcomotion evaluate --model DIR --data DIR [--split {test|train|val}] [--stage {1|2}] [--max-clips N]
//                       [--json FILE]
//
// Reconstructs every clip of the Bandai split with the run's model (fcm/eval/reconstruction.hpp) and prints
// MPJPE, root trajectory error, per-block feature error and codebook usage/perplexity as JSON. DIR may also
// be a HumanML3D-format root (new_joint_vecs/ and train.txt): the entries of its <split>.txt, read with
// fcm::data::HumanML3DDataset (40 <= length < 200 frames; the filtered count is printed), are evaluated.
#include "common.hpp"

#include "fcm/data/bandai.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/data/prepare.hpp"
#include "fcm/eval/reconstruction.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/trainer.hpp"

#include <iostream>

namespace fcm_cli {
namespace {

namespace motion = fcm::motion;
namespace tr = fcm::train;

struct EvaluateArgs {
  std::string model, data, json;
  std::string split = "test";
  int stage = 0;
  Index max_clips = 0;
};

// clip(i) = the raw features [T, 263] of clip i of n.
fcm::eval::ReconstructionMetrics evaluate_clips(const tr::TrainConfig& cfg, const fs::path& model_file, const fs::path& dir,
                                                size_t n, const std::function<Matrix<double>(size_t)>& clip) {
  const Reconstructor reconstruct = load_reconstructor(cfg, model_file);
  const motion::Normalizer plain = motion::Normalizer::load(dir / "Mean.npy", dir / "Std.npy");
  const motion::Normalizer norm = plain.with_feature_bias(cfg.data.feat_bias);
  const Index K = cfg.representation == fcm::run::name_of<fcm::LatentOnlyRepr<float>>() ? 0 : cfg.model.codebook_size;
  fcm::eval::ReconstructionEvaluator ev(plain.stddev(), K);
  for (size_t i = 0; i < n; ++i) {
    const Matrix<double> f = clip(i);
    if (f.rows() < fcm::kVaeMinFrames) continue;
    ev.add(f, reconstruct(norm, f));
    if ((i + 1) % 50 == 0) std::cerr << "flowcomotion: evaluated " << (i + 1) << "/" << n << " clips" << std::endl;
  }
  return ev.finish();
}

void run_evaluate(const EvaluateArgs& a) {
  const fs::path dir = a.model;
  const fs::path model_file = run_model_file(dir, "--model", a.stage);
  if (!a.json.empty()) check_output(a.json, {".json"}, "metrics must be written to a .json file");
  if (!fs::is_directory(a.data)) throw UsageError("--data " + a.data + ": not a directory");
  const tr::TrainConfig cfg = tr::load_config(dir / "config.json");
  fcm::eval::ReconstructionMetrics m;
  if (fcm::data::is_humanml3d_root(a.data)) {
    fcm::data::HumanML3DConfig hc;
    hc.lazy = true;
    fcm::data::check_humanml3d_split_widths(a.data, a.split, hc);
    const fcm::data::HumanML3DDataset ds(a.data, a.split, hc);
    const size_t listed = fcm::data::read_split_file(fs::path(a.data) / (a.split + ".txt")).size();
    std::cerr << "flowcomotion: " << a.split << ".txt: " << ds.size() << " entries from " << ds.file_count() << " of " << listed
              << " listed files; filtered " << (listed - ds.file_count()) << " (length outside [" << hc.min_length << ", "
              << hc.max_length << ") frames)" << std::endl;
    size_t n = ds.size();
    if (a.max_clips > 0) n = std::min(n, static_cast<size_t>(a.max_clips));
    if (n == 0) throw fcm::FormatError("--data " + a.data + ": no " + a.split + " entries found");
    m = evaluate_clips(cfg, model_file, dir, n, [&](size_t i) { return Matrix<double>(ds.motion(i).cast<double>()); });
  } else {
    if (a.split == "val") throw UsageError("--split val: a Bandai-Namco root has only train and test takes");
    std::vector<fcm::data::BandaiClip> clips = fcm::data::bandai_subset(
        fcm::data::list_bandai_corpus(a.data), a.split == "test" ? fcm::data::Split::test : fcm::data::Split::train);
    if (a.max_clips > 0 && static_cast<Index>(clips.size()) > a.max_clips) clips.resize(static_cast<size_t>(a.max_clips));
    if (clips.empty()) throw fcm::FormatError("--data " + a.data + ": no " + a.split + " clips found");
    m = evaluate_clips(cfg, model_file, dir, clips.size(),
                       [&](size_t i) { return Matrix<double>(tr::bandai_clip_features(clips[i].path).cast<double>()); });
  }
  nlohmann::json blocks = nlohmann::json::object();
  for (size_t k = 0; k < motion::kFeatureBlocks.size(); ++k) blocks[motion::kFeatureBlocks[k].name] = m.block_rmse[k];
  const nlohmann::json j = {{"model", model_file.string()}, {"representation", cfg.representation},
                            {"split", a.split}, {"clips", m.clips}, {"frames", m.frames},
                            {"mpjpe_mm", m.mpjpe_mm}, {"global_mpjpe_mm", m.global_mpjpe_mm},
                            {"root_error_mm", m.root_error_mm}, {"block_rmse_std", blocks},
                            {"codebook_size", m.codebook_size}, {"codebook_usage", m.codebook_usage},
                            {"perplexity", m.perplexity}, {"reconstruct_frames_per_s", m.frames_per_s}};
  std::cout << j.dump(2) << std::endl;
  if (!a.json.empty()) fcm::write_file_atomically(a.json, j.dump(2) + "\n");
}

}  // namespace

void add_evaluate(CLI::App& app) {
  auto a = std::make_shared<EvaluateArgs>();
  CLI::App* cmd = app.add_subcommand(
      "evaluate", "reconstruct every clip of a Bandai-Namco split with a trained model; print the metrics as JSON");
  add_model_option(*cmd, a->model);
  add_data_option(*cmd, a->data);
  cmd->get_option("--data")->description("data root: a Bandai-Namco root or a HumanML3D-format folder (new_joint_vecs/, <split>.txt)");
  cmd->add_option("--split", a->split, "which clips: the held-out takes (test) or the training ones (val: a HumanML3D root's val.txt)")
      ->check(CLI::IsMember({"test", "train", "val"}));
  cmd->add_option("--stage", a->stage, "evaluate stage1/ or stage2/ (default: stage 2 if present)")
      ->check(CLI::IsMember({1, 2}));
  cmd->add_option("--max-clips", a->max_clips, "evaluate only the first N clips of the split")
      ->check(CLI::PositiveNumber);
  cmd->add_option("--json", a->json, "also write the metrics to this .json file");
  cmd->callback([a] { run_evaluate(*a); });
}

}  // namespace fcm_cli
