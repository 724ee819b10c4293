// flowcomotion train --stage {1|2|3} --config FILE --data DIR --out DIR [--resume] [--stop-at STEP]
//
// Representation stage 1 (encoder + representation + decoder) or 2 (decoder fine-tuning, stage 1's model
// from OUT/stage1) on the training split of a Bandai-Namco data root DIR (dataset-1/, dataset-2/); features
// are cached in OUT/cache. OUT gets config.json, Mean.npy / Std.npy (statistics of the stage 1 training
// features), stageN/{model,optimizer}.safetensors and stageN/log.csv, and SHA256SUMS beside them; progress goes
// to stderr. --resume continues stage N bit-exactly from its checkpoint: killed anywhere, even while writing
// one (fcm/io/checksums.hpp), the run resumed ends with the parameters of an uninterrupted one. A NaN or inf
// stops it before the update, naming the step and the tensor; --stop-at STEP ends a session early. Stage 3
// trains the text encoder and the flow head (config "flow") on OUT's frozen stage 2 model (stage 1 if there
// is none) into OUT/stage3, logging the held-out flow loss of the test takes.
//
// DIR may instead be a HumanML3D-format root (new_joint_vecs/, texts/, train.txt, ...; recognised by
// new_joint_vecs/ or train.txt; e.g. written by `flowcomotion prepare-dataset`): its train split is read with
// fcm::data::HumanML3DDataset (entries of 40 <= length < 200 frames; the number of filtered files is printed),
// its Mean.npy / Std.npy are copied into OUT (computed from the training entries when the root has none), and
// stage 3 reads the captions of its texts/ files and logs the held-out loss of val.txt (test.txt when val.txt
// is absent or empty). The Bandai path is unchanged.
#include "common.hpp"

#if defined(__GLIBC__)
#include <malloc.h>
#endif

#include "fcm/core/matmul.hpp"
#include "fcm/data/bandai.hpp"
#include "fcm/data/cache.hpp"
#include "fcm/data/clip_features.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/data/prepare.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/checksums.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/run/components.hpp"
#include "fcm/run/config.hpp"
#include "fcm/run/directory.hpp"
#include "fcm/train/flow_stage.hpp"
#include "fcm/train/trainer.hpp"
#ifdef FCM_WITH_MPI
#include "fcm/train/mpi.hpp"
#endif

#include <algorithm>
#include <cmath>
#include <fstream>
#include <type_traits>
#include <iostream>
#include <memory>
#include <optional>

namespace fcm_cli {
namespace {

namespace motion = fcm::motion;
namespace tr = fcm::train;
using fcm::data::BandaiDataset;

constexpr const char* kFeatureCodeVersion = "bandai-features-1";

struct TrainArgs {
  int stage = 1;
  std::string config, data, out;
  bool resume = false;
  std::int64_t stop_at = -1;  // --stop-at: the last step of this invocation (-1: the config's optim.steps)
  int threads = 1;            // --threads: fcm::set_compute_threads (0: every hardware thread)
  tr::DataParallelConfig parallel;  // --micro-batches, --reduction, --bucket-mb
  std::string reduction = "ordered";
  double bucket_mb = 4;
  tr::Communicator* comm = nullptr;  // set under mpirun (docs/distributed.md); nullptr: one process
  int rank = 0;
  bool leader() const { return rank == 0; }  // rank 0 writes the run directory and the logs
};

// Every rank does f (reading the config or the data, where a failure is usually the same on every rank);
// then they agree: if any failed, rank 0 reports (its own error, or the failed rank's) and the others stop
// silently, so the job prints one message. Returns f's result.
template <class F>
auto on_all(const TrainArgs& a, const std::string& doing, F&& f) -> decltype(f()) {
  if (!a.comm) return f();
  std::optional<decltype(f())> result;
  std::string error;
  std::exception_ptr failure;
  try {
    result.emplace(f());
  } catch (const std::exception& e) {
    error = e.what();
    failure = std::current_exception();
  }
  tr::agree(*a.comm, error, failure, doing);
  return std::move(*result);
}

// Rank 0 does f (checks, the files of the run directory); then every rank learns whether it failed, so the
// others stop with it instead of reading what was not written.
template <class F>
void on_leader(const TrainArgs& a, const std::string& doing, F&& f) {
  on_all(a, doing, [&] {
    if (a.leader()) f();
    return true;
  });
}

// The trainer's place in the group, its log (rank 0's only) and progress lines.
template <class Trainer>
std::unique_ptr<std::ofstream> attach(Trainer& trainer, const TrainArgs& a, const fs::path& stage_dir) {
  trainer.set_data_parallel(a.comm, a.parallel);
  if (!a.leader()) return nullptr;
  auto csv = std::make_unique<std::ofstream>(open_training_log(stage_dir / "log.csv", a.resume, trainer.step()));
  trainer.set_log(csv.get());
  trainer.set_progress(&std::cerr);
  if (a.comm || a.parallel.micro_batches > 1)
    std::cerr << "flowcomotion: data-parallel, " << (a.comm ? a.comm->describe() : std::string("one process")) << " x "
              << a.parallel.micro_batches << " micro-batch(es) = " << trainer.shards() << " shards per batch, "
              << a.reduction << " reduction" << std::endl;
  return csv;
}

// The step this invocation stops after: --stop-at (checkpointed there, to continue with --resume), else the end.
std::int64_t stop_step(const TrainArgs& a, std::int64_t steps) { return a.stop_at < 0 ? steps : std::min(a.stop_at, steps); }

// A HumanML3D root's split (at most max_clips entries, in the dataset's order) as a Batcher source, with the
// caption(i, v) that stage 3's vocabulary reads. The dataset must outlive it.
class HumanML3DSource {
 public:
  HumanML3DSource(const fcm::data::HumanML3DDataset& ds, Index max_clips) : ds_(ds) {
    const size_t n = max_clips > 0 ? std::min(ds.size(), static_cast<size_t>(max_clips)) : ds.size();
    for (size_t i = 0; i < n; ++i) index_.push_back(i);
  }
  size_t size() const { return index_.size(); }
  Index dim() const { return ds_.dim(); }
  Index length(size_t i) const { return ds_.length(index_.at(i)); }
  Matrix<float> motion(size_t i) const { return ds_.motion(index_.at(i)); }
  const std::string& id(size_t i) const { return ds_.id(index_.at(i)); }
  const fcm::data::Caption& pick_caption(size_t i, fcm::Rng& rng) const { return ds_.pick_caption(index_.at(i), rng); }
  // Every caption of every entry, in order (stage 3's vocabulary).
  std::vector<std::string> all_captions() const {
    std::vector<std::string> out;
    for (size_t i : index_)
      for (const auto& c : ds_.entry(i).captions) out.push_back(c.text);
    return out;
  }

 private:
  const fcm::data::HumanML3DDataset& ds_;
  std::vector<size_t> index_;
};

// The split of a HumanML3D root, printing how many listed files the length filter (or a caption-less
// segment cut) left out.
fcm::data::HumanML3DDataset load_humanml3d_split(const fs::path& root, const std::string& split, bool say = true) {
  fcm::data::HumanML3DConfig hc;
  hc.lazy = true;  // the real HumanML3D is several GB of features: read each sample when it is drawn
  fcm::data::check_humanml3d_split_widths(root, split, hc);
  fcm::data::HumanML3DDataset ds(root, split, hc);
  const size_t listed = fcm::data::read_split_file(root / (split + ".txt")).size();
  if (say)
    std::cerr << "flowcomotion: " << split << ".txt: " << ds.size() << " entries from " << ds.file_count() << " of " << listed
            << " listed files; filtered " << (listed - ds.file_count()) << " (length outside [" << hc.min_length << ", "
            << hc.max_length << ") frames)" << std::endl;
  return ds;
}

// Mean and std of every feature dimension over all frames of the dataset (how HumanML3D's Mean.npy / Std.npy
// are made; fcm::data::FeatureStatistics), the std floored so a constant dimension does not divide by 0.
template <class DS>
void write_statistics(const fs::path& out, const DS& ds) {
  const Index D = motion::kFeatureDim;
  fcm::data::FeatureStatistics stats(D);
  for (size_t i = 0; i < ds.size(); ++i) stats.add(ds.motion(i));
  const fcm::RowVector<double> mean = stats.mean(), sd = stats.stddev();
  Matrix<float> mf(1, D), sf(1, D);
  for (Index d = 0; d < D; ++d) {
    mf(0, d) = static_cast<float>(mean(d));
    sf(0, d) = static_cast<float>(std::max(sd(d), 1e-3));
  }
  fcm::save_npy((out / "Mean.npy").string(), mf, {D});
  fcm::save_npy((out / "Std.npy").string(), sf, {D});
}

// The run's statistics for a HumanML3D root: the root's own Mean.npy / Std.npy, else those of the entries.
template <class DS>
void write_humanml3d_statistics(const fs::path& out, const fs::path& root, const DS& ds) {
  if (fs::is_regular_file(root / "Mean.npy") && fs::is_regular_file(root / "Std.npy")) {
    motion::Normalizer::load(root / "Mean.npy", root / "Std.npy");  // checked before it is copied
    for (const char* f : {"Mean.npy", "Std.npy"}) fcm::write_file_atomically(out / f, fcm::read_file_bytes(root / f));
  } else {
    std::cerr << "flowcomotion: " << root.string() << " has no Mean.npy / Std.npy: computing them from the training entries" << std::endl;
    write_statistics(out, ds);
  }
}

// Stages 1 and 2.
template <class R, class DS>
void train_with(const tr::TrainConfig& cfg, const TrainArgs& a, const DS& ds) {
  const fs::path out = a.out, stage_dir = out / ("stage" + std::to_string(a.stage));
  if (a.stage == 1 && !a.resume)
    on_leader(a, "writing the run's statistics", [&] {
      if constexpr (std::is_same_v<DS, BandaiDataset>) write_statistics(out, ds);
      else write_humanml3d_statistics(out, a.data, ds);
      fcm::write_checksums(out, {fcm::run::kConfigFile, fcm::run::kMeanFile, fcm::run::kStdFile});
    });
  const motion::Normalizer norm = run_normalizer(out, cfg.data.feat_bias);
  fcm::data::BatchConfig bc;
  bc.batch_size = cfg.data.batch_size;
  bc.bucket_width = cfg.data.bucket_width;
  bc.crop.max_length = cfg.data.max_length;
  bc.seed = fcm::data::seed_of(cfg.seed, static_cast<std::uint64_t>(a.stage));
  const fcm::data::Batcher<DS> batcher(ds, bc, &norm);
  const fcm::KinematicLoss<float> loss(a.stage == 1 ? cfg.loss.stage1 : cfg.loss.stage2, norm);
  tr::Autoencoder<R> model(cfg.model);
  fcm::initialize<float>(model, cfg.seed);
  if (a.stage == 2 && !a.resume) fcm::load_module<float>(out / "stage1" / "model.safetensors", model);
  tr::Trainer<R, DS> trainer(cfg, a.stage, model, batcher, loss);
  if (a.resume) trainer.load(stage_dir);
  fs::create_directories(stage_dir);
  const auto csv = attach(trainer, a, stage_dir);
  trainer.run(stop_step(a, cfg.optim.steps), stage_dir);
}

// Every training step frees and re-allocates tens of MB of saved forward state. glibc hands such blocks back
// to the OS and pages them in again on the next step, which made training forwards 2-3x slower
// (bench/bench_repr.cpp, docs/benchmarks.md). The tool keeps freed memory in the process instead.
void keep_freed_memory() {
#if defined(__GLIBC__)
  mallopt(M_MMAP_THRESHOLD, 32 << 20);  // glibc's maximum on 64-bit: larger blocks still use mmap
  mallopt(M_TRIM_THRESHOLD, -1);        // never trim: a paper-size step frees GBs at once (bench/bench_train.cpp)
#endif
}

// Stage 3: the learned text encoder and the flow head on the frozen stage 2 (or stage 1) model of OUT,
// trained on the training split, with the held-out flow loss of the test split in the log.
template <class Block, class G, class DS>
void train_flow_with(const tr::TrainConfig& cfg, const TrainArgs& a, const tr::LatentEncoder<float>& encode,
                     const DS& train_ds, const DS& test_ds, const motion::Normalizer& norm) {
  const fs::path stage_dir = fs::path(a.out) / "stage3";
  fcm::data::BatchConfig bc;
  bc.batch_size = cfg.flow.batch_size;
  bc.bucket_width = cfg.data.bucket_width;
  bc.crop.max_length = cfg.flow.max_length;
  bc.seed = fcm::data::seed_of(cfg.seed, 3);
  const fcm::data::Batcher<DS> batcher(train_ds, bc, &norm);
  fcm::data::BatchConfig hc = bc;
  hc.seed = fcm::data::seed_of(cfg.seed, 0x74657374ULL);
  const fcm::data::Batcher<DS> heldout(test_ds, hc, &norm);
  // The captions the vocabulary is built from: 16 generated variants per Bandai clip, every caption of a
  // HumanML3D entry (the text the batches feed the text encoder, Batch::captions, either way).
  const auto captions = [&] {
    if constexpr (std::is_same_v<DS, BandaiDataset>) return tr::all_captions(train_ds, 16);
    else return train_ds.all_captions();
  };
  const fcm::text::Vocabulary vocab = a.resume ? fcm::text::Vocabulary::load(stage_dir / "vocabulary.json")
                                               : tr::build_vocabulary(captions(), cfg.flow);
  tr::FlowHead<Block> head(vocab, cfg.flow, cfg.model.z_dim());
  fcm::initialize<float>(head, fcm::data::seed_of(cfg.seed, 3));
  if (!a.resume) {
    if (a.leader()) std::cerr << "flowcomotion: latent statistics over the training clips" << std::endl;
    const auto [mean, sd] = tr::latent_statistics<float>(encode, cfg.model.z_dim(), batcher);
    head.set_latent_statistics(mean, sd);
  }
  tr::FlowTrainer<Block, DS, G> trainer(cfg, encode, head, batcher, &heldout);
  trainer.keep_in_checkpoint(fcm::run::kConfigFile);
  if (a.resume) trainer.load(stage_dir);
  fs::create_directories(stage_dir);
  on_leader(a, "writing the stage's config.json", [&] {
    if (!a.resume) fcm::write_file_atomically(stage_dir / "config.json", tr::to_json(cfg).dump(2) + "\n");
  });
  const auto csv = attach(trainer, a, stage_dir);
  trainer.run(stop_step(a, cfg.flow.optim.steps), stage_dir);
}

template <class R, class DS>
void train_stage3_with(const tr::TrainConfig& cfg, const TrainArgs& a, const DS& train_ds, const DS& test_ds) {
  const fs::path out = a.out;
  const motion::Normalizer norm = run_normalizer(out, cfg.data.feat_bias);
  tr::Autoencoder<R> rep(cfg.model);
  fcm::load_module<float>(run_model_file(out, "--out"), rep);
  const tr::LatentEncoder<float> encode = tr::frozen_encoder(rep);
  fcm::run::visit_block<float>(cfg.flow.block, [&]<class Block>(std::type_identity<Block>) {
    if (cfg.flow.objective == fcm::run::name_of<fcm::Diffusion<float>>())
      train_flow_with<Block, fcm::Diffusion<float>, DS>(cfg, a, encode, train_ds, test_ds, norm);
    else
      train_flow_with<Block, fcm::FlowMatching<fcm::Euler<float>>, DS>(cfg, a, encode, train_ds, test_ds, norm);
  });
}

// The run's earlier stages must have trained the model (and, resuming stage 3, the flow head) this
// configuration describes; and a stage is only resumed, never overwritten.
void check_run_directory(const tr::TrainConfig& cfg, const TrainArgs& a) {
  const fs::path out = a.out, stage_dir = out / ("stage" + std::to_string(a.stage));
  fcm::recover_staged_files(stage_dir);  // a checkpoint whose save was killed: completed or dropped here
  if (a.resume && !fs::exists(stage_dir / "model.safetensors"))
    throw UsageError("--resume: no checkpoint in " + stage_dir.string());
  if (!a.resume && fs::exists(stage_dir / "model.safetensors"))
    throw UsageError(stage_dir.string() + " already holds a checkpoint (pass --resume to continue it)");
  if (a.stage >= 2 && !fs::exists(out / "stage1" / "model.safetensors"))
    throw UsageError("--stage " + std::to_string(a.stage) + " needs stage 1's model in " + (out / "stage1").string() +
                     " (run --stage 1 first)");
  if (a.stage >= 2 || a.resume) {
    const tr::TrainConfig recorded = tr::load_config(out / "config.json");
    if (tr::to_json(recorded)["model"] != tr::to_json(cfg)["model"] || recorded.representation != cfg.representation)
      throw UsageError("--config " + a.config + ": the model differs from the one recorded in " +
                       (out / "config.json").string());
  }
  if (a.stage == 3 && a.resume) {
    // The flow head's architecture; the optimisation and sampling settings may change.
    const auto head_of = [](const tr::TrainConfig& c) {
      nlohmann::json f = tr::to_json(c)["flow"];
      for (const char* k : {"optim", "eval_every", "eval_batches", "sample_steps", "solver", "cfg_scale"}) f.erase(k);
      for (const char* k : {"sampler", "eta"}) f["diffusion"].erase(k);
      return f;
    };
    if (head_of(tr::load_config(stage_dir / "config.json")) != head_of(cfg))
      throw UsageError("--config " + a.config + ": the flow head differs from the one recorded in " +
                       (stage_dir / "config.json").string());
  }
}

// The split's clips, at most cfg.data.max_clips of them; FormatError naming `what` if there are none.
std::vector<fcm::data::BandaiClip> split_clips(const tr::TrainConfig& cfg, const TrainArgs& a,
                                               fcm::data::Split split, const std::string& what) {
  std::vector<fcm::data::BandaiClip> clips = fcm::data::bandai_subset(fcm::data::list_bandai_corpus(a.data), split);
  if (cfg.data.max_clips > 0 && static_cast<Index>(clips.size()) > cfg.data.max_clips)
    clips.resize(static_cast<size_t>(cfg.data.max_clips));
  if (clips.empty()) throw fcm::FormatError("--data " + a.data + ": no " + what + " clips found");
  return clips;
}

// Training on a HumanML3D-format root (module comment).
void run_train_humanml3d(const tr::TrainConfig& cfg, const TrainArgs& a) {
  const fs::path out = a.out, root = a.data;
  const fcm::data::HumanML3DDataset train_set = on_all(a, "reading the training split", [&] { return load_humanml3d_split(root, "train", a.leader()); });
  const HumanML3DSource ds(train_set, cfg.data.max_clips);
  if (ds.size() == 0) throw fcm::FormatError("--data " + a.data + ": no training entries in " + (root / "train.txt").string());
  std::optional<fcm::data::HumanML3DDataset> held_set;
  std::optional<HumanML3DSource> test_ds;
  if (a.stage == 3) {
    const bool has_val = fs::is_regular_file(root / "val.txt") && !fcm::data::read_split_file(root / "val.txt").empty();
    held_set.emplace(on_all(a, "reading the held-out split", [&] { return load_humanml3d_split(root, has_val ? "val" : "test", a.leader()); }));
    test_ds.emplace(*held_set, cfg.data.max_clips);
    if (test_ds->size() == 0) throw fcm::FormatError("--data " + a.data + ": no held-out entries in " + (has_val ? "val.txt" : "test.txt"));
  }
  on_leader(a, "writing the run's config.json", [&] {
    fs::create_directories(out);
    if (a.stage == 1 && !a.resume) fcm::write_file_atomically(out / "config.json", tr::to_json(cfg).dump(2) + "\n");
  });
  if (a.leader()) std::cerr << "flowcomotion: training on " << ds.size() << " HumanML3D entries" << std::endl;
  fcm::run::visit_representation<float>(cfg.representation, [&]<class R>(std::type_identity<R>) {
    if (a.stage == 3)
      train_stage3_with<R, HumanML3DSource>(cfg, a, ds, *test_ds);
    else
      train_with<R, HumanML3DSource>(cfg, a, ds);
  });
}

// The names the config gives must be types this program was built with, checked before any data is read.
void check_components(const tr::TrainConfig& cfg, const TrainArgs& a) {
  try {
    fcm::run::visit_representation<float>(cfg.representation, [](auto) {});
    fcm::run::visit_block<float>(cfg.flow.block, [](auto) {});
  } catch (const fcm::ConfigError& e) {
    throw UsageError("--config " + a.config + ": " + e.what());
  }
  if (std::find(fcm::run::kObjectiveNames.begin(), fcm::run::kObjectiveNames.end(), cfg.flow.objective) ==
      fcm::run::kObjectiveNames.end())
    throw UsageError("--config " + a.config + ": flow.objective '" + cfg.flow.objective + "' is not one this program was built with (expected " +
                     fcm::choices_text(fcm::run::kObjectiveNames) + ")");
}

void run_train_in_group(const TrainArgs& a) {
  keep_freed_memory();
  fcm::set_compute_threads(a.threads);
  const tr::TrainConfig cfg = on_all(a, "reading the config", [&] {
    tr::TrainConfig c = tr::load_config(a.config);
    check_components(c, a);
    if (!fs::is_directory(a.data)) throw UsageError("--data " + a.data + ": not a directory");
    return c;
  });
  if (a.comm) {  // every rank must train the same thing: a config that differs on one machine stops the job here
    const std::string mine = tr::to_json(cfg).dump() + "\nstage " + std::to_string(a.stage) + (a.resume ? " resume" : "") +
                             " micro-batches " + std::to_string(a.parallel.micro_batches) + " reduction " + a.reduction;
    const std::vector<char> bytes(mine.begin(), mine.end());
    const auto all = tr::allgather_bytes(*a.comm, bytes);
    for (size_t r = 1; r < all.size(); ++r)
      if (all[r] != all[0]) {
        const std::string m = "rank " + std::to_string(r) + " was started with another configuration than rank 0 "
                              "(the --config contents, --stage, --resume, --micro-batches or --reduction differ)";
        if (a.leader()) throw UsageError(m);
        throw tr::RankError(m);
      }
  }
  const fs::path out = a.out;
  on_leader(a, "checking the run directory", [&] { check_run_directory(cfg, a); });
  if (fcm::data::is_humanml3d_root(a.data)) return run_train_humanml3d(cfg, a);
  const std::vector<fcm::data::BandaiClip> clips =
      on_all(a, "listing the clips", [&] { return split_clips(cfg, a, fcm::data::Split::train, "training"); });
  on_leader(a, "writing the run's config.json", [&] {
    fs::create_directories(out);
    if (a.stage == 1 && !a.resume) fcm::write_file_atomically(out / "config.json", tr::to_json(cfg).dump(2) + "\n");
  });
  // Ranks share the cache: its entries are written atomically under per-process names (fcm/data/cache.hpp).
  fcm::data::FeatureCache cache({out / "cache", "bandai", "fps=20;target=frame0", kFeatureCodeVersion},
                                [](const fs::path& p) { return tr::bandai_clip_features(p); });
  const fcm::data::BandaiDatasetConfig dataset_config{0, 16, 4};
  if (a.leader()) std::cerr << "flowcomotion: loading " << clips.size() << " clips" << std::endl;
  const BandaiDataset ds = on_all(a, "loading the training clips", [&] { return BandaiDataset(clips, cache.as_processor(), dataset_config); });
  std::optional<BandaiDataset> test_ds;
  if (a.stage == 3) {
    const std::vector<fcm::data::BandaiClip> test = split_clips(cfg, a, fcm::data::Split::test, "held-out");
    if (a.leader()) std::cerr << "flowcomotion: loading " << test.size() << " held-out clips" << std::endl;
    test_ds.emplace(on_all(a, "loading the held-out clips", [&] { return BandaiDataset(test, cache.as_processor(), dataset_config); }));
  }
  fcm::run::visit_representation<float>(cfg.representation, [&]<class R>(std::type_identity<R>) {
    if (a.stage == 3)
      train_stage3_with<R, BandaiDataset>(cfg, a, ds, *test_ds);
    else
      train_with<R, BandaiDataset>(cfg, a, ds);
  });
}

// Under mpirun (built with the fcm::mpi component): one rank of a data-parallel run. A RankError on a rank
// other than 0 is the group stopping for a failure rank 0 reports: that rank exits with status 1 silently.
void run_train(TrainArgs a) {
  if (a.reduction != "ordered" && a.reduction != "allreduce")
    throw UsageError("--reduction " + a.reduction + ": expected ordered or allreduce");
  a.parallel.reduction = a.reduction == "ordered" ? tr::GradientReduction::Ordered : tr::GradientReduction::Allreduce;
  if (!(a.bucket_mb > 0)) throw UsageError("--bucket-mb must be positive");
  a.parallel.bucket_bytes = static_cast<std::size_t>(a.bucket_mb * 1048576.0);
#ifdef FCM_WITH_MPI
  if (tr::launched_by_mpi()) {
    tr::MpiSession session(nullptr, nullptr);
    tr::MpiCommunicator comm;
    a.comm = &comm;
    a.rank = comm.rank();
    try {
      run_train_in_group(a);
    } catch (const fcm::train::RankError&) {
      if (a.rank == 0) throw;
      throw SilentFailure();
    }
    return;
  }
#else
  if (const char* n = std::getenv("OMPI_COMM_WORLD_SIZE"); n && std::string(n) != "1")
    throw UsageError("started by mpirun with " + std::string(n) + " ranks, but this flowcomotion was built without "
                     "MPI: install libopenmpi-dev and reconfigure (cmake finds MPI and builds the fcm::mpi component)");
#endif
  run_train_in_group(a);
}

}  // namespace

void add_train(CLI::App& app) {
  auto a = std::make_shared<TrainArgs>();
  CLI::App* cmd =
      app.add_subcommand("train", "train stage 1, 2 (representation) or 3 (flow head) on a Bandai-Namco or HumanML3D-format data root");
  cmd->add_option("--stage", a->stage,
                  "1: encoder, representation and decoder; 2: decoder fine-tuning; 3: text encoder and flow head "
                  "on the frozen representation")
      ->required()
      ->check(CLI::IsMember({1, 2, 3}));
  cmd->add_option("--config", a->config, "JSON training configuration (see configs/tiny.json)")->required();
  add_data_option(*cmd, a->data);
  cmd->get_option("--data")->description("data root: a Bandai-Namco root (dataset-1/, dataset-2/) or a HumanML3D-format folder (new_joint_vecs/, train.txt)");
  cmd->add_option("--out", a->out, "run directory (config, statistics, cache, checkpoints, logs)")->required();
  cmd->add_flag("--resume", a->resume, "continue the stage from its checkpoint in OUT");
  cmd->add_option("--stop-at", a->stop_at,
                  "stop after this step with a checkpoint (the schedule stays the config's); continue later with --resume")
      ->check(CLI::PositiveNumber);
  cmd->add_option("--threads", a->threads,
                  "threads of the matrix products (default 1; 0: every hardware thread); the result is the same "
                  "bit for bit at any count")
      ->check(CLI::Range(0, 1024));
  cmd->add_option("--micro-batches", a->parallel.micro_batches,
                  "shards each batch is computed in, per rank (gradient accumulation: the same steps with less memory); "
                  "under mpirun, ranks x micro-batches shards")
      ->check(CLI::Range(1, 4096));
  cmd->add_option("--reduction", a->reduction,
                  "ordered (default): shards' gradients added in batch order, the same bit for bit for any ranks x "
                  "micro-batches of one product; allreduce: MPI_Allreduce, less traffic")
      ->check(CLI::IsMember({"ordered", "allreduce"}));
  cmd->add_option("--bucket-mb", a->bucket_mb, "size of the gradient buckets exchanged between ranks, in MiB (default 4)")
      ->check(CLI::PositiveNumber);
  cmd->callback([a] { run_train(*a); });
}

}  // namespace fcm_cli
