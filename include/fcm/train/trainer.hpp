// The training loop of representation stages 1 and 2: batches from a data::Batcher, Autoencoder::
// forward_backward, global-norm clip, warmup-cosine AdamW, the EMA codebook step, a CSV log, progress with
// ETA, and checkpoints that resume bit-exactly.
//
// Determinism: optimiser step s uses batch (epoch, k) = divmod(s, batches per epoch) of the Batcher's seeded
// plan (rebuilt alone from its own stream) and a fresh Rng seeded by seed_of(seed, stage, s) for dropout,
// reparameterisation and dead-code resets. So the whole run is a function of (config, data, step) and a
// resumed run needs only the parameters, the AdamW state and the step: no RNG stream has to be saved.
// (fcm::Rng's Box-Muller spare is private, so its full state could not be serialised anyway.)
//
// Checkpoint directory layout (each file written atomically; the step is recorded in both and checked to
// agree on load, so a crash between the two writes is detected rather than resumed from a mixed state):
//   model.safetensors      every parameter (incl. the codebook's EMA state), F32; metadata step, stage
//   optimizer.safetensors  "adamw.<param>.exp_avg" / ".exp_avg_sq" [rows, cols]; metadata step, stage,
//                          adamw.steps and "adamw.<param>.step" per parameter (the student projection head's
//                          parameters are "distill.student_head.*")
//   distill.safetensors    stage 1 with distillation only: the Distiller (teacher encoder and mu head, both
//                          projection heads, the centre); metadata step, stage. Not needed for inference.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/optim/adamw.hpp"
#include "fcm/optim/clip.hpp"
#include "fcm/optim/schedule.hpp"
#include "fcm/train/autoencoder.hpp"

#include <chrono>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <memory>
#include <ostream>
#include <sstream>
#include <string>
#include <tuple>
#include <vector>

namespace fcm::inline FCM_ABI::train {

struct StepRecord {
  std::int64_t step = 0;  // 1-based: the number of optimiser steps taken after this one
  StepLosses losses;
  double lr = 0, grad_norm = 0, frames_per_s = 0;
};

inline const char* csv_header() {
  return "step,loss,rec,fk,vel,acc,jerk,global,commit,kl,dis,dis_weight,usage,perplexity,lr,grad_norm,frames_per_s";
}

inline std::string csv_row(const StepRecord& r) {
  std::ostringstream o;
  o << std::setprecision(9) << r.step << ',' << r.losses.total << ',' << r.losses.rec << ',' << r.losses.fk << ','
    << r.losses.vel << ',' << r.losses.acc << ',' << r.losses.jerk << ',' << r.losses.global << ','
    << r.losses.commit << ',' << r.losses.kl << ',' << r.losses.dis << ',' << r.losses.dis_weight << ','
    << r.losses.usage << ',' << r.losses.perplexity << ',' << r.lr
    << ',' << r.grad_norm << ',' << r.frames_per_s;
  return o.str();
}

// A Bandai-Namco BVH -> HumanML3D features [T - 1, 263] (not normalised): the bandai import preset at 20 fps,
// HumanML3D's processing with the clip's own first pose as the uniform skeleton (as `flowcomotion convert
// --to features` does by default; the corpus has no shared reference skeleton file).
inline Matrix<float> bandai_clip_features(const std::filesystem::path& bvh) {
  const motion::ImportedMotion m = motion::read_bvh_smpl22(bvh, motion::bandai_joint_map());
  if (m.joints.rows() < 2) throw FormatError(bvh.string() + ": needs at least 2 frames for features");
  Matrix<double> target(motion::kNumJoints, 3);
  for (int j = 0; j < motion::kNumJoints; ++j) target.row(j) = m.joints.row(0).segment(3 * j, 3);
  return motion::joints_to_features(m.joints, target).cast<float>();
}

namespace detail {

inline std::int64_t meta_int(const std::map<std::string, std::string>& m, const std::string& key,
                             const std::filesystem::path& file) {
  const auto it = m.find(key);
  if (it == m.end()) throw FormatError("checkpoint '" + file.string() + "': metadata '" + key + "' is missing");
  try {
    size_t used = 0;
    const long long v = std::stoll(it->second, &used);
    if (used != it->second.size()) throw ConfigError("trailing");
    return v;
  } catch (const std::exception&) {
    throw FormatError("checkpoint '" + file.string() + "': metadata '" + key + "' = '" + it->second +
                      "' is not an integer");
  }
}

// optimizer.safetensors: "adamw.<param>.exp_avg" / ".exp_avg_sq", metadata = meta + adamw.steps and the
// per-parameter step counts. Exact dtype (F64 for double) so that a resume is bit-exact.
template <class T>
void save_adamw(const std::filesystem::path& file, const AdamW<T>& adamw, std::map<std::string, std::string> meta) {
  std::map<std::string, Matrix<T>> tensors;
  meta["adamw.steps"] = std::to_string(adamw.steps());
  for (const auto& [name, st] : adamw.state()) {
    tensors["adamw." + name + ".exp_avg"] = st.exp_avg;
    tensors["adamw." + name + ".exp_avg_sq"] = st.exp_avg_sq;
    meta["adamw." + name + ".step"] = std::to_string(st.step);
  }
  save_tensors<T>(file, tensors, meta, std::is_same_v<T, double> ? DType::F64 : DType::F32);
}

template <class T>
struct LoadedAdamW {
  std::map<std::string, AdamWState<T>> state;
  std::int64_t steps = 0;  // adamw.steps
  std::int64_t step = 0;   // the trainer's step recorded with it
};

// Reads what save_adamw wrote, checking that it was written by `stage`.
template <class T>
LoadedAdamW<T> load_adamw(const std::filesystem::path& file, int stage) {
  TensorMap<T> opt = load_tensors<T>(file);
  LoadedAdamW<T> out;
  out.step = meta_int(opt.metadata, "step", file);
  if (meta_int(opt.metadata, "stage", file) != stage)
    throw FormatError("checkpoint '" + file.string() + "': written by stage " + opt.metadata.at("stage") +
                      ", resuming stage " + std::to_string(stage));
  for (auto& [name, m] : opt.tensors) {
    const auto strip = [&](const std::string& suffix) -> std::string {
      if (name.rfind("adamw.", 0) == 0 && name.size() > 6 + suffix.size() &&
          name.compare(name.size() - suffix.size(), suffix.size(), suffix) == 0)
        return name.substr(6, name.size() - 6 - suffix.size());
      return {};
    };
    if (std::string p = strip(".exp_avg_sq"); !p.empty()) out.state[p].exp_avg_sq = m;
    else if (std::string q = strip(".exp_avg"); !q.empty()) out.state[q].exp_avg = m;
    else throw FormatError("checkpoint '" + file.string() + "': unexpected tensor '" + name + "'");
  }
  for (auto& [name, st] : out.state) st.step = meta_int(opt.metadata, "adamw." + name + ".step", file);
  out.steps = meta_int(opt.metadata, "adamw.steps", file);
  return out;
}

// Step s -> (epoch, batch index) = divmod(s, batches per epoch) of a Batcher's seeded plan, keeping the
// current epoch's plan; shared by the trainers of all stages so resume sees the same batches.
template <class Source>
class EpochPlan {
 public:
  EpochPlan(const data::Batcher<Source>& batcher, std::string who) : batcher_(batcher), who_(std::move(who)) {}

  // The batch of step s: (epoch, k, the indices of batch k of that epoch's plan).
  std::tuple<std::uint64_t, size_t, const std::vector<size_t>&> locate(std::int64_t s) {
    if (per_epoch_ == 0) {
      plan_ = batcher_.plan(0);
      plan_epoch_ = 0;
      per_epoch_ = plan_.size();
      if (per_epoch_ == 0) throw ConfigError(who_ + ": the data gives no batch (too few clips for drop_last?)");
    }
    const auto epoch = static_cast<std::uint64_t>(s) / per_epoch_;
    const size_t k = static_cast<size_t>(static_cast<std::uint64_t>(s) % per_epoch_);
    if (epoch != plan_epoch_) {
      plan_ = batcher_.plan(epoch);
      plan_epoch_ = epoch;
      if (plan_.size() != per_epoch_) throw std::logic_error(who_ + ": the number of batches changed between epochs");
    }
    return {epoch, k, plan_[k]};
  }

 private:
  const data::Batcher<Source>& batcher_;
  std::string who_;
  std::vector<std::vector<size_t>> plan_;
  std::uint64_t plan_epoch_ = 0;
  size_t per_epoch_ = 0;
};

}  // namespace detail

// The parameters one optimiser step updates: the autoencoder's, and the distiller's under "distill." (its
// teacher is frozen, so only the student head trains).
template <class Model, class D>
struct TrainedModules {
  Model& model;
  D* distill;
  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    model.visit_parameters(f, prefix);
    if (distill) distill->visit_parameters(f, prefix + "distill.");
  }
};

template <class R, class Source>
class Trainer {
 public:
  using T = typename R::Scalar;
  using Model = Autoencoder<R>;

  // The model is owned by the caller (stage 2 loads stage 1's weights into it first); the batcher (and its
  // source and normaliser) and the loss must outlive the trainer.
  Trainer(const TrainConfig& cfg, int stage, Model& model, const data::Batcher<Source>& batcher,
          const KinematicLoss<T>& loss)
      : cfg_(cfg),
        stage_(stage),
        model_(model),
        batcher_(batcher),
        loss_(loss),
        schedule_(WarmupCosineConfig{cfg.optim.lr, cfg.optim.min_lr, cfg.optim.warmup_steps, cfg.optim.steps}),
        adamw_(AdamWConfig{cfg.optim.lr, cfg.optim.beta1, cfg.optim.beta2, cfg.optim.eps, cfg.optim.weight_decay}) {
    validate(cfg_);
    model_.set_stage(stage);
    if constexpr (HasLatentBranch<R>) {
      if (stage == 1 && cfg_.loss.distill > 0) {
        auto& mu_head = model_.representation().latent().mu_head();
        distill_ = std::make_unique<Distiller<T>>(model_.encoder().config(), mu_head.config().out, cfg_.distill,
                                                  cfg_.loss.distill, cfg_.optim.steps);
        initialize<T>(*distill_, data::seed_of(cfg_.seed, 0x64697374ULL));
        distill_->start_teacher_from(model_.encoder(), mu_head);
      }
    }
  }

  // The stage-1 distillation state (nullptr: none for this representation, stage or config).
  Distiller<T>* distiller() { return distill_.get(); }

  std::int64_t step() const { return step_; }
  const AdamW<T>& optimizer() const { return adamw_; }

  // Optional outputs: a CSV log (header written when the stream is at position 0) and progress lines.
  void set_log(std::ostream* csv) {
    csv_ = csv;
    if (csv_ && csv_->tellp() == std::streampos(0)) *csv_ << csv_header() << '\n';
  }
  void set_progress(std::ostream* progress) { progress_ = progress; }

  // One optimiser step.
  StepRecord train_step() {
    const auto t0 = std::chrono::steady_clock::now();
    const std::int64_t s = step_;
    const auto [epoch, k, indices] = plan_.locate(s);
    const data::Batch batch = batcher_.make(indices, epoch, k);
    Rng rng(data::seed_of(cfg_.seed, 0x73746570ULL, static_cast<std::uint64_t>(stage_), static_cast<std::uint64_t>(s)));
    const Matrix<T> x = batch.motion.template cast<T>();

    TrainedModules<Model, Distiller<T>> trained{model_, distill_.get()};
    zero_grad<T>(trained);
    typename Model::Context ctx;
    StepRecord rec;
    rec.losses = model_.forward_backward(x, batch.padding, loss_, cfg_.loss, &rng, ctx, distill_.get(), s);
    rec.grad_norm = cfg_.optim.clip > 0 ? clip_grad_norm<T>(trained, cfg_.optim.clip) : grad_norm<T>(trained);
    rec.lr = schedule_(s);
    adamw_.set_lr(rec.lr);
    adamw_.step(trained);
    model_.update_codebook(ctx, rng);
    if constexpr (HasLatentBranch<R>) {
      if (distill_) distill_->update_teacher(model_.encoder(), model_.representation().latent().mu_head(), s);
    }
    step_ = s + 1;
    rec.step = step_;
    const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    rec.frames_per_s = secs > 0 ? static_cast<double>(rec.losses.frames) / secs : 0.0;
    report(rec, secs);
    return rec;
  }

  // Steps until step() == until (at most cfg.optim.steps when until < 0), checkpointing into dir every
  // log.checkpoint_every steps and at the end (dir empty: no checkpoints).
  void run(std::int64_t until = -1, const std::filesystem::path& dir = {}) {
    if (until < 0) until = cfg_.optim.steps;
    run_start_ = std::chrono::steady_clock::now();
    run_first_ = step_;
    while (step_ < until) {
      train_step();
      if (!dir.empty() && cfg_.log.checkpoint_every > 0 && step_ % cfg_.log.checkpoint_every == 0) save(dir);
    }
    if (!dir.empty()) save(dir);
  }

  void save(const std::filesystem::path& dir) {
    std::filesystem::create_directories(dir);
    std::map<std::string, std::string> meta{{"step", std::to_string(step_)}, {"stage", std::to_string(stage_)},
                                            {"format", "fcm-train-1"}};
    detail::save_adamw<T>(dir / "optimizer.safetensors", adamw_, meta);
    ModuleSaveOptions mo;
    mo.dtype = std::is_same_v<T, double> ? DType::F64 : DType::F32;  // exact: resume is bit-exact
    mo.metadata = meta;
    if (distill_) save_module<T>(dir / "distill.safetensors", *distill_, mo);
    save_module<T>(dir / "model.safetensors", model_, mo);
  }

  // Restores parameters, AdamW state and the step from dir (written by save() of the same stage).
  void load(const std::filesystem::path& dir) {
    const std::filesystem::path mp = dir / "model.safetensors", op = dir / "optimizer.safetensors";
    detail::LoadedAdamW<T> opt = detail::load_adamw<T>(op, stage_);
    const std::int64_t ostep = opt.step;
    // Parameters last: load_module is all-or-nothing, so on error the model is unchanged.
    if (distill_) {
      const std::filesystem::path dp = dir / "distill.safetensors";
      if (!std::filesystem::exists(dp))
        throw FormatError("checkpoint '" + dir.string() + "': distill.safetensors is missing (the config distills; "
                          "was the checkpoint written with loss.distill = 0?)");
      // Into a scratch copy first, so that a failure below leaves this trainer as it was.
      Distiller<T> scratch = *distill_;
      const std::int64_t dstep = detail::meta_int(load_module<T>(dp, scratch), "step", dp);
      if (dstep != ostep)
        throw FormatError("checkpoint '" + dir.string() + "': distill.safetensors is at step " + std::to_string(dstep) +
                          " but optimizer.safetensors at step " + std::to_string(ostep) + " (an interrupted save?)");
      *distill_ = std::move(scratch);
    }
    const auto mmeta = load_module<T>(mp, model_);
    const std::int64_t mstep = detail::meta_int(mmeta, "step", mp);
    if (mstep != ostep)
      throw FormatError("checkpoint '" + dir.string() + "': model.safetensors is at step " + std::to_string(mstep) +
                        " but optimizer.safetensors at step " + std::to_string(ostep) + " (an interrupted save?)");
    adamw_.state() = std::move(opt.state);
    adamw_.set_steps(opt.steps);
    step_ = mstep;
  }

 private:

  void report(const StepRecord& r, double) {
    const bool due = r.step % cfg_.log.every == 0 || r.step == cfg_.optim.steps;
    if (!due) return;
    if (csv_) *csv_ << csv_row(r) << std::endl;
    if (progress_) {
      const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - run_start_).count();
      const double done = static_cast<double>(r.step - run_first_);
      const double eta = done > 0 ? el / done * static_cast<double>(cfg_.optim.steps - r.step) : 0.0;
      *progress_ << "stage " << stage_ << " step " << r.step << "/" << cfg_.optim.steps << "  loss "
                 << std::setprecision(4) << r.losses.total << " (rec " << r.losses.rec << ", fk " << r.losses.fk
                 << (r.losses.dis_weight > 0 ? ", dis " + std::to_string(r.losses.dis) : std::string())
                 << ")  lr " << r.lr << "  " << std::setprecision(0) << std::fixed << r.frames_per_s
                 << " frames/s  ETA " << eta << " s" << std::defaultfloat << std::endl;
    }
  }

  TrainConfig cfg_;
  int stage_;
  Model& model_;
  const data::Batcher<Source>& batcher_;
  const KinematicLoss<T>& loss_;
  WarmupCosineSchedule schedule_;
  AdamW<T> adamw_;
  std::unique_ptr<Distiller<T>> distill_;
  std::int64_t step_ = 0;
  detail::EpochPlan<Source> plan_{batcher_, "Trainer"};
  std::ostream* csv_ = nullptr;
  std::ostream* progress_ = nullptr;
  std::chrono::steady_clock::time_point run_start_ = std::chrono::steady_clock::now();
  std::int64_t run_first_ = 0;
};

}  // namespace fcm::train
