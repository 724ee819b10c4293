// flowcomotion train-evaluator --config FILE --data ROOT --out DIR [--resume] [--steps N]
// flowcomotion evaluate-generation [--model RUN] --evaluator DIR --data ROOT [--split test|train|val|all]
//                                  [--replications N] [--seed S] [--json OUT] [--steps N] [--solver S]
//                                  [--cfg S] [--threads N] [--precision fp32|bf16] [--mm-captions N]
//                                  [--mm-repeats N] [--batch N]
//                                  [--max-entries N] [--quiet]
//
// train-evaluator: the T2M evaluator (fcm/eval/t2m_evaluator.hpp) trained on the train split of a
// HumanML3D-format ROOT (flowcomotion prepare-dataset makes one from BVH clips) with the original's
// contrastive objective (fcm/train/evaluator.hpp). DIR receives the evaluator (evaluator.json,
// evaluator.safetensors, vocabulary.txt, mean.npy, std.npy), the training config (train_config.json), the
// CSV log (log.csv) and a resumable checkpoint (checkpoint/); --resume continues it bit-exactly.
//
// evaluate-generation: the protocol of Guo et al. 2022 (docs/evaluator.md), each metric as the mean and 95%
// confidence interval over --replications (default 20). Per replication r, with its own seeds:
//   * a reference draw of the split (a random crop of every entry, cut to multiples of 4, and a random caption
//     of it), in batches of --batch 32 (the last partial batch dropped), whose motion embeddings are FID's
//     real statistics;
//   * a second draw: its real motions give the "Real" row (R-precision top 1-3 and MM-Dist of its captions
//     against them, FID against the reference draw, Diversity), and the model generates one motion for each
//     of its captions at its length, which gives the "generated" row the same way;
//   * MModality: --mm-captions entries (default 100), each generated --mm-repeats times (default 30), the mean
//     distance of 10 random pairs per caption;
//   * physical metrics of both rows on the joints: foot-skating ratio, floor penetration, jerk.
// ROOT may also be a Bandai-Namco root: it is first prepared (as prepare-dataset --preset bandai) into a
// cache folder in the system temp folder, one per root (its path is printed; delete it to rebuild it).
// Output: a summary on stdout, and with --json the file {"real": {...}, "generated": {...}, ...} with each
// metric {"mean", "ci95"}; deterministic for a fixed --seed and --threads.
#include "common.hpp"

#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/data/prepare.hpp"
#include "fcm/eval/metrics.hpp"
#include "fcm/eval/t2m_evaluator.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/checksums.hpp"
#include "fcm/io/sha256.hpp"
#include "fcm/model.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/recover.hpp"
#include "fcm/train/evaluator.hpp"

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <optional>
#include <string>
#include <vector>

namespace fcm_cli {
namespace {

namespace motion = fcm::motion;
namespace ev = fcm::eval;
namespace tr = fcm::train;
using fcm::data::HumanML3DDataset;
using fcm::data::Batcher;

// A HumanML3D-format root as the evaluator reads it: every caption-described entry of `split` whose length is
// in [40, 200) frames (the original's filter; the count of files it drops is printed).
HumanML3DDataset open_split(const fs::path& root, const std::string& split, bool quiet) {
  fcm::data::HumanML3DConfig hc;
  hc.lazy = true;
  fcm::data::check_humanml3d_split_widths(root, split, hc);
  HumanML3DDataset ds(root, split, hc);
  const size_t listed = fcm::data::read_split_file(root / (split + ".txt")).size();
  if (!quiet)
    std::cerr << "flowcomotion: " << (root / (split + ".txt")).string() << ": " << ds.size() << " entries from "
              << ds.file_count() << " of " << listed << " listed files; filtered " << (listed - ds.file_count())
              << " (length outside [" << hc.min_length << ", " << hc.max_length << ") frames)" << std::endl;
  if (ds.size() == 0) throw fcm::FormatError("--data " + root.string() + ": no " + split + " entries");
  return ds;
}

fcm::data::BatchConfig evaluator_batches(Index batch_size, std::uint64_t seed) {
  fcm::data::BatchConfig bc;
  bc.batch_size = batch_size;
  bc.drop_last = true;    // the original's DataLoader(drop_last=True)
  bc.pad_to_max = true;   // 196 frames, the padding the evaluator was trained with
  bc.crop.unit_length = 4;
  bc.crop.max_length = 196;
  bc.seed = seed;
  return bc;
}

// ---- train-evaluator --------------------------------------------------------------------------------------

struct TrainEvaluatorArgs {
  std::string config, data, out;
  bool resume = false;
  std::int64_t steps = -1;
};

void run_train_evaluator(const TrainEvaluatorArgs& a) {
  tr::EvaluatorTrainConfig cfg = tr::load_evaluator_config(a.config);
  if (a.steps > 0) cfg.optim.steps = a.steps;
  const fs::path root(a.data), out(a.out), ckpt = fs::path(a.out) / "checkpoint";
  if (!fcm::data::is_humanml3d_root(root))
    throw UsageError("--data " + a.data + ": not a HumanML3D-format root (new_joint_vecs/ and train.txt); "
                     "make one with flowcomotion prepare-dataset");
  fcm::recover_staged_files(ckpt);  // a checkpoint whose save was killed: completed or dropped here
  if (!a.resume && fs::exists(ckpt))
    throw UsageError("--out " + a.out + ": holds a checkpoint already; pass --resume to continue it");
  if (a.resume && !fs::exists(ckpt / "model.safetensors"))
    throw UsageError("--resume: no checkpoint in " + ckpt.string());

  HumanML3DDataset train = open_split(root, "train", false);
  // Held-out retrieval is reported from val.txt, or test.txt when val lists nothing; without either, none.
  std::string heldout_split;
  for (const char* s : {"val", "test"})
    if (heldout_split.empty() && fs::exists(root / (std::string(s) + ".txt")) &&
        !fcm::data::read_split_file(root / (std::string(s) + ".txt")).empty())
      heldout_split = s;
  std::optional<HumanML3DDataset> heldout;
  if (!heldout_split.empty()) heldout.emplace(open_split(root, heldout_split, false));
  if (!heldout || heldout->size() < 32)
    std::cerr << "flowcomotion: no held-out retrieval (needs a val.txt or test.txt with at least 32 entries)" << std::endl;

  const motion::Normalizer stats = motion::Normalizer::load(root / "Mean.npy", root / "Std.npy", cfg.model.dim_pose);
  ev::EvaluatorVocabulary vocab = tr::evaluator_vocabulary(train, cfg.min_word_count);
  cfg.model.source = "trained by flowcomotion train-evaluator on " + std::to_string(train.size()) + " entries of " +
                     root.filename().string() + "/train.txt";
  ev::T2MEvaluator<float> evaluator(cfg.model, vocab, stats.mean(), stats.stddev());
  fcm::initialize<float>(evaluator, fcm::data::seed_of(cfg.seed, 0x696e6974ULL));
  std::cerr << "flowcomotion: evaluator with " << fcm::parameter_count<float>(evaluator) << " parameters, vocabulary of "
            << vocab.size() << " words" << std::endl;

  const Batcher<HumanML3DDataset> batcher(train, evaluator_batches(cfg.batch_size, fcm::data::seed_of(cfg.seed, 1)), &stats);
  std::optional<Batcher<HumanML3DDataset>> heldout_batcher;
  if (heldout && static_cast<Index>(heldout->size()) >= 32)
    heldout_batcher.emplace(*heldout, evaluator_batches(32, fcm::data::seed_of(cfg.seed, 2)), &stats);
  tr::EvaluatorTrainer<float> trainer(cfg, evaluator, batcher, heldout_batcher ? &*heldout_batcher : nullptr);
  fs::create_directories(out);
  if (a.resume) trainer.load(ckpt);
  write_text((out / "train_config.json").string(), tr::to_json(cfg).dump(1) + "\n");
  std::ofstream csv = open_training_log(out / "log.csv", a.resume, trainer.step());
  trainer.set_log(&csv);
  trainer.set_progress(&std::cerr);
  trainer.run(cfg.optim.steps, ckpt);
  evaluator.set_training(false);
  evaluator.save(out);
  std::cout << "evaluator: " << out.string() << " (sha256 of evaluator.safetensors "
            << fcm::sha256_file(out / "evaluator.safetensors") << ")" << std::endl;
  if (heldout_batcher) {
    const ev::RPrecision m = trainer.heldout_metrics(1000);
    std::cout << heldout_split << ": R-precision top-1 " << m.top[0] << ", top-2 " << m.top[1] << ", top-3 " << m.top[2]
              << ", MM-Dist " << m.mm_dist << " over " << m.rows << " entries" << std::endl;
  }
}

// ---- evaluate-generation --------------------------------------------------------------------------------

struct EvaluateGenerationArgs {
  std::string model, evaluator, data, json, split = "test", solver, precision = "fp32";
  int replications = 20, steps = 0, threads = 1;
  std::uint64_t seed = 0;
  std::optional<double> cfg_scale;
  Index mm_captions = 100, mm_repeats = 30, batch = 32, max_entries = 0;
  bool quiet = false;
  bool raw_feet = false;             // the decoder's joints, without the foot clean-up
  double smooth = 0;                 // the clean-up's optional smoothing (frames)
  bool features_from_joints = false;  // learned metrics on features made from the (cleaned) joints
};

struct RowAccumulator {
  std::vector<ev::GenerationMetrics> metrics;
  std::vector<double> skating, penetration, penetration_ratio, jerk;
};

// Physical metrics averaged over the motions of one replication.
void add_physical(RowAccumulator& row, const std::vector<Matrix<double>>& joints) {
  double s = 0, p = 0, pr = 0, j = 0;
  for (const Matrix<double>& m : joints) {
    const ev::PhysicalMetrics pm = ev::physical_metrics(m);
    s += pm.skating_ratio;
    p += pm.penetration_m;
    pr += pm.penetration_ratio;
    j += pm.jerk;
  }
  const double n = static_cast<double>(joints.size());
  row.skating.push_back(s / n);
  row.penetration.push_back(p / n);
  row.penetration_ratio.push_back(pr / n);
  row.jerk.push_back(j / n);
}

nlohmann::json mean_ci_json(const std::vector<double>& v) {
  const ev::MeanCi m = ev::mean_ci95(v);
  return {{"mean", m.mean}, {"ci95", m.ci95}};
}

nlohmann::json row_json(const RowAccumulator& row) {
  std::vector<double> fid, top1, top2, top3, mm, div, mmod;
  for (const ev::GenerationMetrics& g : row.metrics) {
    fid.push_back(g.fid);
    top1.push_back(g.r_precision[0]);
    top2.push_back(g.r_precision[1]);
    top3.push_back(g.r_precision[2]);
    mm.push_back(g.mm_dist);
    div.push_back(g.diversity);
    if (g.mmodality) mmod.push_back(*g.mmodality);
  }
  nlohmann::json j = {{"fid", mean_ci_json(fid)},
                      {"r_precision_top1", mean_ci_json(top1)},
                      {"r_precision_top2", mean_ci_json(top2)},
                      {"r_precision_top3", mean_ci_json(top3)},
                      {"mm_dist", mean_ci_json(mm)},
                      {"diversity", mean_ci_json(div)},
                      {"foot_skating_ratio", mean_ci_json(row.skating)},
                      {"floor_penetration_m", mean_ci_json(row.penetration)},
                      {"floor_penetration_ratio", mean_ci_json(row.penetration_ratio)},
                      {"jerk_m_per_s3", mean_ci_json(row.jerk)}};
  j["mmodality"] = mmod.empty() ? nlohmann::json(nullptr) : mean_ci_json(mmod);
  return j;
}

Matrix<double> stack(const std::vector<Matrix<double>>& parts) {
  Index rows = 0;
  for (const auto& p : parts) rows += p.rows();
  Matrix<double> out(rows, parts.empty() ? 0 : parts.front().cols());
  Index r = 0;
  for (const auto& p : parts) {
    out.middleRows(r, p.rows()) = p;
    r += p.rows();
  }
  return out;
}

// The root the command reads: ROOT itself, or a Bandai root prepared into a cache folder.
fs::path humanml3d_root(const EvaluateGenerationArgs& a) {
  const fs::path root(a.data);
  if (fcm::data::is_humanml3d_root(root)) return root;
  if (!fs::is_directory(root / "dataset-2") && !fs::is_directory(root / "dataset-1"))
    throw UsageError("--data " + a.data + ": neither a HumanML3D-format root (new_joint_vecs/, train.txt) nor a "
                     "Bandai-Namco root (dataset-1/, dataset-2/)");
  // One cache per data root (by its absolute path), in the system temp folder; delete it to rebuild it.
  const std::string key = std::to_string(fcm::data::fnv1a(fs::absolute(root).lexically_normal().string()));
  const fs::path cache = fs::temp_directory_path() / ("fcm-humanml3d-" + std::to_string(::getuid()) + "-" + key);
  if (!fcm::data::is_humanml3d_root(cache)) {
    std::cerr << "flowcomotion: preparing " << root.string() << " as a HumanML3D-format folder in " << cache.string()
              << std::endl;
    fcm::data::write_humanml3d_folder(fcm::data::bandai_prepare_clips(root), cache);
  }
  return cache;
}

void run_evaluate_generation(const EvaluateGenerationArgs& a) {
  using clock = std::chrono::steady_clock;
  const auto t_start = clock::now();
  if (!a.json.empty()) check_output(a.json, {".json"}, "results must be written to a .json file");
  if (a.replications < 1) throw UsageError("--replications must be >= 1");
  if (a.mm_captions > 0 && a.mm_repeats <= ev::kMModalityTimes)
    throw UsageError("--mm-repeats must be > " + std::to_string(ev::kMModalityTimes) + " (MModality draws " +
                     std::to_string(ev::kMModalityTimes) + " distinct pairs per caption)");
  if (a.batch < 2) throw UsageError("--batch must be >= 2");
  if (!fs::is_directory(a.evaluator)) throw UsageError("--evaluator " + a.evaluator + ": not a directory");
  const ev::T2MEvaluator<float> evaluator = ev::T2MEvaluator<float>::load(a.evaluator);
  const std::string evaluator_sha = fcm::sha256_file(fs::path(a.evaluator) / "evaluator.safetensors");
  fcm::AnyModel model = load_model(a.model, a.solver);
  model.set_threads(a.threads);
  set_precision(model, a.precision);
  const fs::path root = humanml3d_root(a);

  HumanML3DDataset ds = open_split(root, a.split, a.quiet);
  const motion::Normalizer stats(evaluator.mean(), evaluator.stddev(), "evaluator statistics");
  const Index entries = a.max_entries > 0 ? std::min<Index>(a.max_entries, static_cast<Index>(ds.size())) : static_cast<Index>(ds.size());
  if (entries < a.batch)
    throw fcm::FormatError("--data: the " + a.split + " split has " + std::to_string(entries) +
                           " entries, fewer than one batch of " + std::to_string(a.batch));
  const Index whole = (entries / a.batch) * a.batch;
  ev::GenerationOptions gopt;
  gopt.batch_size = a.batch;
  if (whole <= gopt.diversity_times) {
    gopt.diversity_times = whole - 1;
    if (!a.quiet)
      std::cerr << "flowcomotion: Diversity over " << gopt.diversity_times << " pairs (the protocol's 300 needs more than "
                << "300 motions; this split gives " << whole << ")" << std::endl;
  }
  const Index mm_captions = std::min<Index>(a.mm_captions, entries);

  fcm::GenerateOptions gen_opt;
  gen_opt.steps = a.steps;
  gen_opt.cfg_scale = a.cfg_scale;
  gen_opt.feet.enabled = !a.raw_feet;
  gen_opt.feet.smooth_sigma = a.smooth;
  RowAccumulator real_row, gen_row;
  double generation_seconds = 0;
  Index generated = 0;
  const bool tty = !a.quiet && ::isatty(fileno(stderr));

  // Motions of the entries in `batches` (crops of the draw) -> embeddings [n, coemb] and joints.
  auto embed_motions = [&](const std::vector<Matrix<double>>& raw) {
    std::vector<Matrix<double>> parts;
    for (size_t i = 0; i < raw.size(); i += static_cast<size_t>(a.batch)) {
      const std::vector<Matrix<double>> chunk(raw.begin() + static_cast<std::ptrdiff_t>(i),
                                              raw.begin() + static_cast<std::ptrdiff_t>(std::min(raw.size(), i + static_cast<size_t>(a.batch))));
      parts.push_back(evaluator.encode_motion(chunk).cast<double>());
    }
    return stack(parts);
  };
  auto generate = [&](const std::vector<fcm::GenerateRequest>& req, const std::string& what) {
    std::vector<Matrix<double>> features, joints;
    const auto t0 = clock::now();
    for (size_t i = 0; i < req.size(); i += static_cast<size_t>(a.batch)) {
      const std::vector<fcm::GenerateRequest> chunk(req.begin() + static_cast<std::ptrdiff_t>(i),
                                                    req.begin() + static_cast<std::ptrdiff_t>(std::min(req.size(), i + static_cast<size_t>(a.batch))));
      for (fcm::Generated& g : model.generate_batch(chunk, gen_opt)) {
        require_finite(g.features, "generated features of '" + g.caption + "'");
        if (a.features_from_joints) {
          // As the real motions' features are made (the clip's own first frame as the skeleton, as
          // Model::continue_motion does): what the evaluator sees is then the joints the user gets.
          Matrix<double> pose0(motion::kNumJoints, 3);
          for (int k = 0; k < motion::kNumJoints; ++k) pose0.row(k) = g.joints.row(0).segment(3 * k, 3);
          g.features = motion::joints_to_features(g.joints, pose0);
        }
        features.push_back(std::move(g.features));
        joints.push_back(std::move(g.joints));
      }
      if (tty) std::cerr << "\r  " << what << ": " << features.size() << "/" << req.size() << " motions" << std::flush;
    }
    if (tty) std::cerr << std::endl;
    generation_seconds += std::chrono::duration<double>(clock::now() - t0).count();
    generated += static_cast<Index>(req.size());
    return std::pair{features, joints};
  };

  for (int r = 0; r < a.replications; ++r) {
    const std::uint64_t rs = fcm::data::seed_of(a.seed, 0x7265706cULL, static_cast<std::uint64_t>(r));
    if (!a.quiet) std::cerr << "flowcomotion: replication " << (r + 1) << "/" << a.replications << std::endl;
    // Two independent draws of the split (crops and captions), in shuffled whole batches.
    auto draw = [&](std::uint64_t salt) {
      const Batcher<HumanML3DDataset> b(ds, evaluator_batches(a.batch, fcm::data::seed_of(rs, salt)), &stats);
      std::vector<fcm::data::Batch> out;
      const auto plan = b.plan(0);
      Index n = 0;
      for (size_t k = 0; k < plan.size() && n + a.batch <= whole; ++k) {
        std::vector<size_t> idx = plan[k];
        out.push_back(b.make(idx, 0, k));
        n += a.batch;
      }
      return out;
    };
    auto real_of = [&](const std::vector<fcm::data::Batch>& batches, std::vector<std::vector<fcm::data::Token>>* tokens,
                       std::vector<fcm::GenerateRequest>* requests, std::vector<Matrix<double>>* joints) {
      std::vector<Matrix<double>> raw;
      Index i = 0;
      for (const fcm::data::Batch& b : batches)
        for (Index s = 0; s < b.padding.batch; ++s, ++i) {
          Matrix<double> f = b.motion.middleRows(s * b.padding.time, b.padding.length(s)).cast<double>();
          stats.denormalize(f);
          if (joints) joints->push_back(motion::recover_from_ric(f));
          raw.push_back(std::move(f));
          if (tokens) tokens->push_back(b.tokens[static_cast<size_t>(s)]);
          if (requests)
            requests->push_back({b.captions[static_cast<size_t>(s)], b.padding.length(s),
                                 fcm::data::seed_of(rs, 0x67656eULL, static_cast<std::uint64_t>(i))});
        }
      return raw;
    };
    const Matrix<double> reference = embed_motions(real_of(draw(1), nullptr, nullptr, nullptr));
    std::vector<std::vector<fcm::data::Token>> tokens;
    std::vector<fcm::GenerateRequest> requests;
    std::vector<Matrix<double>> real_joints;
    const Matrix<double> real = embed_motions(real_of(draw(2), &tokens, &requests, &real_joints));
    Matrix<double> text;
    {
      std::vector<Matrix<double>> parts;
      for (size_t i = 0; i < tokens.size(); i += static_cast<size_t>(a.batch)) {
        const std::vector<std::vector<fcm::data::Token>> chunk(
            tokens.begin() + static_cast<std::ptrdiff_t>(i),
            tokens.begin() + static_cast<std::ptrdiff_t>(std::min(tokens.size(), i + static_cast<size_t>(a.batch))));
        parts.push_back(evaluator.encode_text(chunk).cast<double>());
      }
      text = stack(parts);
    }
    fcm::Rng real_rng(fcm::data::seed_of(rs, 0x7265616cULL));
    real_row.metrics.push_back(ev::generation_metrics(reference, real, text, real_rng, gopt));
    add_physical(real_row, real_joints);

    auto [gen_features, gen_joints] = generate(requests, "generated");
    const Matrix<double> gen = embed_motions(gen_features);
    fcm::Rng gen_rng(fcm::data::seed_of(rs, 0x67656e72ULL));
    ev::GenerationMetrics gm = ev::generation_metrics(reference, gen, text, gen_rng, gopt);
    add_physical(gen_row, gen_joints);
    if (mm_captions > 0) {
      std::vector<fcm::GenerateRequest> mm_req;
      for (Index c = 0; c < mm_captions; ++c)
        for (Index k = 0; k < a.mm_repeats; ++k) {
          fcm::GenerateRequest q = requests[static_cast<size_t>(c)];
          q.seed = fcm::data::seed_of(rs, 0x6d6dULL, static_cast<std::uint64_t>(c), static_cast<std::uint64_t>(k));
          mm_req.push_back(q);
        }
      auto [mm_features, mm_joints] = generate(mm_req, "MModality");
      (void)mm_joints;
      const Matrix<double> mm = embed_motions(mm_features);
      gm.mmodality = ev::multimodality(mm, a.mm_repeats, gopt.mm_times, gen_rng);
    }
    gen_row.metrics.push_back(gm);
    if (!a.quiet)
      std::cerr << "  real: FID " << real_row.metrics.back().fid << ", R@1 " << real_row.metrics.back().r_precision[0]
                << "; generated: FID " << gm.fid << ", R@1 " << gm.r_precision[0]
                << (gm.mmodality ? ", MModality " + std::to_string(*gm.mmodality) : std::string()) << std::endl;
  }

  const double seconds = std::chrono::duration<double>(clock::now() - t_start).count();
  nlohmann::json j = {{"real", row_json(real_row)},
                      {"generated", row_json(gen_row)},
                      {"samples", {{"split", a.split},
                                   {"entries", entries},
                                   {"per_replication", whole},
                                   {"batch_size", a.batch},
                                   {"replications", a.replications},
                                   {"diversity_times", gopt.diversity_times},
                                   {"mm_captions", mm_captions},
                                   {"mm_repeats", a.mm_captions > 0 ? a.mm_repeats : 0},
                                   {"generated_motions", generated}}},
                      {"seconds_per_sample", generated > 0 ? generation_seconds / static_cast<double>(generated) : 0.0},
                      {"seconds_total", seconds},
                      {"evaluator", {{"dir", a.evaluator}, {"sha256", evaluator_sha}, {"source", evaluator.config().source}}},
                      {"model", a.model},
                      {"data", root.string()},
                      {"seed", a.seed},
                      {"threads", a.threads},
                      {"precision", a.precision},
                      {"kernel", fcm::kernel_name(model.kernel())},
                      {"steps", a.steps},
                      {"solver", a.solver},
                      {"cfg_scale", a.cfg_scale ? nlohmann::json(*a.cfg_scale) : nlohmann::json(nullptr)},
                      {"foot_cleanup", !a.raw_feet},
                      {"smooth_sigma", a.smooth},
                      {"features_from_joints", a.features_from_joints}};
  if (!a.json.empty()) write_text(a.json, j.dump(1) + "\n");
  auto line = [&](const char* name, const nlohmann::json& row) {
    std::printf("%-10s FID %.3f±%.3f  R@1 %.3f±%.3f  R@2 %.3f±%.3f  R@3 %.3f±%.3f  MM-Dist %.3f±%.3f  Diversity %.3f±%.3f",
                name, row["fid"]["mean"].get<double>(), row["fid"]["ci95"].get<double>(),
                row["r_precision_top1"]["mean"].get<double>(), row["r_precision_top1"]["ci95"].get<double>(),
                row["r_precision_top2"]["mean"].get<double>(), row["r_precision_top2"]["ci95"].get<double>(),
                row["r_precision_top3"]["mean"].get<double>(), row["r_precision_top3"]["ci95"].get<double>(),
                row["mm_dist"]["mean"].get<double>(), row["mm_dist"]["ci95"].get<double>(),
                row["diversity"]["mean"].get<double>(), row["diversity"]["ci95"].get<double>());
    if (!row["mmodality"].is_null())
      std::printf("  MModality %.3f±%.3f", row["mmodality"]["mean"].get<double>(), row["mmodality"]["ci95"].get<double>());
    std::printf("  skating %.3f  jerk %.1f\n", row["foot_skating_ratio"]["mean"].get<double>(),
                row["jerk_m_per_s3"]["mean"].get<double>());
  };
  line("real", j["real"]);
  line("generated", j["generated"]);
  std::fflush(stdout);
}

}  // namespace

void add_train_evaluator(CLI::App& app) {
  auto a = std::make_shared<TrainEvaluatorArgs>();
  CLI::App* cmd = app.add_subcommand("train-evaluator", "train the T2M text-motion evaluator on a HumanML3D-format root");
  cmd->add_option("--config", a->config, "evaluator training config (JSON; e.g. configs/evaluator-bandai.json)")->required();
  cmd->add_option("--data", a->data, "HumanML3D-format root (flowcomotion prepare-dataset makes one)")->required();
  cmd->add_option("--out", a->out, "output directory: the evaluator, its log and a resumable checkpoint")->required();
  cmd->add_flag("--resume", a->resume, "continue the checkpoint in --out");
  cmd->add_option("--steps", a->steps, "optimiser steps (default: the config's optim.steps)")->check(CLI::PositiveNumber);
  cmd->callback([a] { run_train_evaluator(*a); });
}

void add_evaluate_generation(CLI::App& app) {
  auto a = std::make_shared<EvaluateGenerationArgs>();
  a->model = FCM_DEFAULT_MODEL_DIR;
  CLI::App* cmd = app.add_subcommand("evaluate-generation",
                                     "FID, R-precision, MM-Dist, Diversity, MModality and physical metrics of a model's generations");
  add_model_option(*cmd, a->model);
  cmd->add_option("--evaluator", a->evaluator, "T2M evaluator directory (e.g. models/t2m-evaluator-bandai)")->required();
  cmd->add_option("--data", a->data, "HumanML3D-format root, or a Bandai-Namco root (prepared on the fly)")->required();
  cmd->add_option("--split", a->split, "split file to evaluate: test (default), train, val or all")
      ->check(CLI::IsMember({"test", "train", "val", "all"}));
  cmd->add_option("--replications", a->replications, "repeated evaluations for the confidence intervals (default 20)")
      ->check(CLI::PositiveNumber);
  cmd->add_option("--seed", a->seed, "seed of the crops, captions and generations (default 0)");
  cmd->add_option("--json", a->json, "write the results as JSON");
  add_sampler_options(*cmd, a->steps, a->solver);
  add_optional(*cmd, "--cfg", a->cfg_scale, "guidance scale (default: the run's flow.cfg_scale)");
  cmd->add_option("--threads", a->threads, "threads for sampling (default 1)")->check(CLI::PositiveNumber);
  add_precision_option(*cmd, a->precision);
  cmd->add_option("--mm-captions", a->mm_captions, "captions for MModality (default 100; 0 skips it)")->check(CLI::NonNegativeNumber);
  cmd->add_option("--mm-repeats", a->mm_repeats, "motions per MModality caption (default 30)")->check(CLI::PositiveNumber);
  cmd->add_option("--batch", a->batch, "R-precision batch (default 32, the protocol's)")->check(CLI::PositiveNumber);
  cmd->add_option("--max-entries", a->max_entries, "at most N entries per draw of the split (smoke runs)")
      ->check(CLI::NonNegativeNumber);
  cmd->add_flag("--raw-feet", a->raw_feet, "generated joints without the foot clean-up (docs/control.md)");
  cmd->add_option("--smooth", a->smooth, "the clean-up's optional smoothing: a Gaussian of SIGMA frames (default 0, off)")
      ->check(CLI::Range(0.0, 20.0));
  cmd->add_flag("--features-from-joints", a->features_from_joints,
                "FID, R-precision, ... on features made from the generated joints (after the clean-up unless "
                "--raw-feet) instead of the decoder's features");
  cmd->add_flag("--quiet", a->quiet, "no progress on stderr");
  cmd->callback([a] { run_evaluate_generation(*a); });
}

}  // namespace fcm_cli
