// The one training loop (TrainLoop) and stages 1-2 on it (Trainer; stage 3 is train/flow_stage.hpp). The
// loop: each step's batch and Rng, zeroed gradients, the global-norm clip, warmup-cosine AdamW, a CSV log,
// progress lines with ETA, and checkpoints that resume bit-exactly. Trainer: Autoencoder::forward_backward,
// then the EMA codebook step and, with distillation, the teacher's EMA step.
//
// Determinism: optimiser step s uses batch (epoch, k) = divmod(s, batches per epoch) of the Batcher's seeded
// plan (rebuilt alone from its own stream) and a fresh Rng seeded from the config's seed, the stage and s. So
// the whole run is a function of (config, data, step) and a resumed run needs only the parameters, the AdamW
// state and the step: no RNG stream is saved. (fcm::Rng's Box-Muller spare is private, so it could not be.)
//
// Checkpoint directory: each checkpoint is written whole into checkpoint.next/ and committed by replacing
// SHA256SUMS (fcm/io/checksums.hpp), so a process killed anywhere leaves this checkpoint or the previous one,
// never a mix; load() completes or drops an interrupted commit and verifies every file against SHA256SUMS.
// The step is also recorded in every safetensors file and checked to agree on load. The files:
//   optimizer.safetensors  "adamw.<param>.exp_avg" / ".exp_avg_sq" [rows, cols]; metadata = the model's,
//                          adamw.steps and "adamw.<param>.step" (the student head's are "distill.student_head.*")
//   the stage's own files  Trainer, stage 1 with distillation only: distill.safetensors, the Distiller (teacher
//                          encoder and mu head, both projection heads, the centre; not needed for inference)
//   model.safetensors      the stage's module in its exact dtype (Trainer: every parameter, incl. the codebook's
//                          EMA state); metadata step, stage, format "fcm-train-1" and the stage's own keys
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/data/clip_features.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/io/checksums.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/optim/adamw.hpp"
#include "fcm/optim/clip.hpp"
#include "fcm/optim/schedule.hpp"
#include "fcm/train/autoencoder.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/data_parallel.hpp"

#include <chrono>
#include <cstdint>
#include <exception>
#include <filesystem>
#include <iomanip>
#include <map>
#include <memory>
#include <ostream>
#include <sstream>
#include <string>
#include <string_view>
#include <tuple>
#include <type_traits>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::train {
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

// The check that makes an interrupted save visible: `file` of checkpoint `dir` must be at the optimiser's step.
inline void require_same_step(const std::filesystem::path& dir, const std::string& file, std::int64_t step,
                              std::int64_t optimizer_step) {
  if (step != optimizer_step)
    throw FormatError("checkpoint '" + dir.string() + "': " + file + " is at step " + std::to_string(step) +
                      " but optimizer.safetensors at step " + std::to_string(optimizer_step) +
                      " (an interrupted save?)");
}

// Exact dtype (F64 for double) so that a resume is bit-exact.
template <class T>
constexpr DType exact_dtype() { return std::is_same_v<T, double> ? DType::F64 : DType::F32; }

// optimizer.safetensors: "adamw.<param>.exp_avg" / ".exp_avg_sq", metadata = meta + adamw.steps and the
// per-parameter step counts.
template <class T>
void save_adamw(const std::filesystem::path& file, const AdamW<T>& adamw, std::map<std::string, std::string> meta) {
  std::map<std::string, Matrix<T>> tensors;
  meta["adamw.steps"] = std::to_string(adamw.steps());
  for (const auto& [name, st] : adamw.state()) {
    tensors["adamw." + name + ".exp_avg"] = st.exp_avg;
    tensors["adamw." + name + ".exp_avg_sq"] = st.exp_avg_sq;
    meta["adamw." + name + ".step"] = std::to_string(st.step);
  }
  save_tensors<T>(file, tensors, meta, exact_dtype<T>());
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
    const auto strip = [&](std::string_view suffix) {  // "adamw.<param><suffix>" -> <param> (else empty)
      const bool ours = name.starts_with("adamw.") && name.ends_with(suffix) && name.size() > 6 + suffix.size();
      return ours ? name.substr(6, name.size() - 6 - suffix.size()) : std::string();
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
// current epoch's plan.
template <class Source>
class EpochPlan {
 public:
  EpochPlan(const data::Batcher<Source>& batcher, std::string who) : batcher_(batcher), who_(std::move(who)) {}
  const std::string& who() const { return who_; }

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

// The quantizer's context type inside a model context (an empty struct for a representation without one).
template <class C>
struct QuantizerContextOf {
  struct type {};
};
template <class C>
  requires requires(C& c) { c.repr.quantizer; }
struct QuantizerContextOf<C> {
  using type = std::remove_cvref_t<decltype(std::declval<C&>().repr.quantizer)>;
};

}  // namespace detail

// The loop; a stage S derives from TrainLoop<S, T, Source, Record>, befriends it and provides: trained() (the
// modules a step updates), saved() (the module of model.safetensors), step_seed(s), forward_backward(batch,
// rng, s) -> Record with the losses (accumulating trained()'s gradients), describe(os, record) (its part of a
// progress line), static csv_header() and csv_row(record) (found by argument-dependent lookup); it may hide
// the no-op hooks below. The loop fills the Record's step, lr, grad_norm and frames_per_s.
template <class S, class T, class Source, class Record>
class TrainLoop {
 public:
  std::int64_t step() const { return step_; }
  const AdamW<T>& optimizer() const { return adamw_; }

  // Optional outputs: a CSV log (header written when the stream is at position 0) and progress lines.
  void set_log(std::ostream* csv) {
    csv_ = csv;
    if (csv_ && csv_->tellp() == std::streampos(0)) *csv_ << S::csv_header() << '\n';
  }
  void set_progress(std::ostream* progress) { progress_ = progress; }

  // Data-parallel training (fcm/train/data_parallel.hpp): this loop is rank comm->rank() of comm (which must
  // outlive it; nullptr: one process), each step's batch split into comm->size() x dp.micro_batches shards.
  // Every rank must call train_step / run / save / load in the same order.
  void set_data_parallel(Communicator* comm, DataParallelConfig dp = {}) {
    if (dp.micro_batches < 1)
      throw ConfigError(who() + ": micro_batches must be >= 1, got " + std::to_string(dp.micro_batches));
    if (dp.bucket_bytes < sizeof(T))
      throw ConfigError(who() + ": bucket_bytes must hold one gradient value, got " + std::to_string(dp.bucket_bytes));
    if constexpr (!kShardable) {
      if ((comm && comm->size() > 1) || dp.micro_batches > 1)
        throw ConfigError(who() + ": this stage's loss does not split into shards (its record has no summed_terms: "
                          "a contrastive loss couples the samples of a batch), so it trains in one process only");
    }
    comm_ = comm;
    dp_ = dp;
  }
  // Whether the stage's losses add up over shards (its Record has summed_terms, found by argument-dependent
  // lookup): only then can it train data-parallel.
  static constexpr bool kShardable = requires(Record& r) { summed_terms(r); };
  int rank() const { return comm_ ? comm_->rank() : 0; }
  int ranks() const { return comm_ ? comm_->size() : 1; }
  size_t shards() const { return static_cast<size_t>(ranks()) * static_cast<size_t>(dp_.micro_batches); }
  const StepTimes& last_step_times() const { return times_; }

  // One optimiser step.
  Record train_step() {
    const auto t0 = std::chrono::steady_clock::now();
    const std::int64_t s = step_;
    const auto [epoch, k, indices] = plan_.locate(s);
    auto&& trained = self().trained();
    Record rec;
    Index frames = 0;
    times_ = {};
    if (shards() == 1) {
      const data::Batch batch = batcher_.make(indices, epoch, k);
      Rng streams = Rng::with_sample_streams(self().step_seed(s), 0, indices.size());
      zero_grad<T>(trained);
      rec = self().forward_backward(batch, streams, s);
      frames = batch.padding.valid_rows();
    } else if constexpr (kShardable) {
      rec = sharded_forward_backward(indices, epoch, k, s, frames);
    }
    // The step's own stream (the per-sample streams are the forward's): the same on every rank.
    Rng rng(self().step_seed(s));
    // A NaN or inf stops the run here, before the update: the parameters, the optimiser state and every
    // checkpoint on disk stay those of the last good step.
    for (const auto& [name, value] : loss_terms(rec))
      if (!std::isfinite(value))
        throw NumericalError(who() + " stage " + std::to_string(stage_) + " step " + std::to_string(s + 1) + ": the loss '" + name + "' is " +
                             fcm::detail::nonfinite_name(value) + "; stopped before the update (the last checkpoint is unchanged)");
    const double norm = grad_norm<T>(trained);
    if (!std::isfinite(norm)) {
      const auto bad = first_nonfinite_gradient<T>(trained);
      throw NumericalError(who() + " stage " + std::to_string(stage_) + " step " + std::to_string(s + 1) + ": the gradient of '" + (bad ? bad->name : "?") +
                           "' is " + fcm::detail::nonfinite_name(bad ? bad->value : norm) + " at flat index " +
                           std::to_string(bad ? bad->index : 0) + " (the losses are finite); stopped before the update "
                           "(the last checkpoint is unchanged)");
    }
    rec.grad_norm = optim_.clip > 0 ? clip_grad_norm_given<T>(trained, optim_.clip, norm) : norm;
    rec.lr = schedule_(s);
    adamw_.set_lr(rec.lr);
    adamw_.step(trained);
    self().after_update(rng, s);
    step_ = s + 1;
    rec.step = step_;
    const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    rec.frames_per_s = secs > 0 ? static_cast<double>(frames) / secs : 0.0;
    if (self().evaluate(rec) || rec.step % cfg_.log.every == 0 || rec.step == optim_.steps) report(rec);
    return rec;
  }

  // Steps until step() == until (the stage's optim.steps when until < 0), checkpointing into dir every
  // log.checkpoint_every steps and at the end (dir empty: no checkpoints).
  void run(std::int64_t until = -1, const std::filesystem::path& dir = {}) {
    if (until < 0) until = optim_.steps;
    run_start_ = std::chrono::steady_clock::now();
    run_first_ = step_;
    while (step_ < until) {
      train_step();
      if (!dir.empty() && cfg_.log.checkpoint_every > 0 && step_ % cfg_.log.checkpoint_every == 0) save(dir);
    }
    if (!dir.empty()) save(dir);
  }

  // Writes the checkpoint as one StagedFiles generation (fcm/io/checksums.hpp): killed at any moment, dir
  // holds this checkpoint or the previous one whole, with a SHA256SUMS that covers it. On a write error (a
  // full disk) the previous checkpoint stays as it was and the IoError says so.
  // Data-parallel: every rank checks first that all hold the same parameters (parameter_digest); rank 0
  // writes; a failure on rank 0 stops every rank.
  void save(const std::filesystem::path& dir) {
    if (ranks() == 1) return write_checkpoint(dir);
    Communicator& comm = *comm_;
    auto&& trained = self().trained();
    const std::uint64_t mine = parameter_digest<T>(trained);
    std::vector<std::uint64_t> all(static_cast<size_t>(comm.size()));
    comm.allgather(&mine, sizeof(mine), all.data());
    for (size_t r = 1; r < all.size(); ++r)
      if (all[r] != all[0]) {
        std::ostringstream m;
        m << who() << " stage " << stage_ << " step " << step_ << ": the ranks hold different parameters (digest of rank 0 "
          << std::hex << all[0] << ", of rank " << std::dec << r << " " << std::hex << all[r] << std::dec
          << "); the checkpoint was not written, " << dir.string() << " keeps the previous one";
        throw RankError(m.str());
      }
    std::string error;
    std::exception_ptr failure;
    if (comm.rank() == 0) {
      try {
        write_checkpoint(dir);
      } catch (const std::exception& e) {
        error = e.what();
        failure = std::current_exception();
      }
    }
    agree(comm, error, failure, "saving the checkpoint of step " + std::to_string(step_));
  }

 private:
  void write_checkpoint(const std::filesystem::path& dir) {
    ModuleSaveOptions mo;
    mo.dtype = detail::exact_dtype<T>();
    mo.metadata = {{"step", std::to_string(step_)}, {"stage", std::to_string(stage_)}, {"format", "fcm-train-1"}};
    self().add_metadata(mo.metadata);
    try {
      StagedFiles staged(dir);
      const std::filesystem::path& s = staged.staging();
      detail::save_adamw<T>(s / "optimizer.safetensors", adamw_, mo.metadata);
      self().save_own_files(s, mo);
      save_module<T>(s / "model.safetensors", self().saved(), mo);
      staged.commit(kept_);
    } catch (const IoError& e) {
      throw IoError(std::string(e.what()) + " (the checkpoint of step " + std::to_string(step_) +
                    " was not written; " + dir.string() + " keeps the previous one)");
    }
  }

 public:
  // Files of the checkpoint directory the caller writes once (stage 3's config.json) that every checkpoint's
  // SHA256SUMS covers unchanged.
  void keep_in_checkpoint(std::string name) { kept_.push_back(std::move(name)); }

  // Restores parameters, AdamW state and the step from dir (written by save() of the same stage), after
  // finishing or undoing a save that was interrupted and verifying the files against SHA256SUMS.
  // Parameters last: load_module is all-or-nothing, so on a refused checkpoint the model is unchanged.
  void load(const std::filesystem::path& dir) {
    recover_staged_files(dir);
    if (const auto sums = read_checksums(dir)) {
      std::vector<std::string> names;
      for (const auto& [name, hex] : *sums) names.push_back(name);
      verify_checksums(dir, names, "checkpoint '" + dir.string() + "'");
    }
    detail::LoadedAdamW<T> opt = detail::load_adamw<T>(dir / "optimizer.safetensors", stage_);
    self().load_own_files(dir, opt.step);
    const std::filesystem::path mp = dir / "model.safetensors";
    const std::int64_t mstep = detail::meta_int(load_module<T>(mp, self().saved()), "step", mp);
    detail::require_same_step(dir, "model.safetensors", mstep, opt.step);
    adamw_.state() = std::move(opt.state);
    adamw_.set_steps(opt.steps);
    step_ = mstep;
  }

 protected:
  // optim: the stage's section of cfg (cfg.optim or cfg.flow.optim); batcher must outlive the loop.
  TrainLoop(const TrainConfig& cfg, const OptimConfig& optim, int stage, const data::Batcher<Source>& batcher,
            std::string who)
      : cfg_(cfg),
        optim_(optim),
        stage_(stage),
        batcher_(batcher),
        schedule_(WarmupCosineConfig{optim.lr, optim.min_lr, optim.warmup_steps, optim.steps}),
        adamw_(AdamWConfig{optim.lr, optim.beta1, optim.beta2, optim.eps, optim.weight_decay}),
        plan_(batcher, std::move(who)) {
    validate(cfg_);
  }

  // Hooks: after the optimiser step (timed); after the step (untimed; true: it added a value, so report).
  void after_update(Rng&, std::int64_t) {}
  bool evaluate(Record&) { return false; }
  void add_metadata(std::map<std::string, std::string>&) const {}
  void save_own_files(const std::filesystem::path&, const ModuleSaveOptions&) {}
  void load_own_files(const std::filesystem::path&, std::int64_t) {}
  // Data-parallel: what the step after the update needs of this shard's forward (written after each shard),
  // and all shards' of the step, in batch order (they may also set the record's whole-batch statistics).
  void write_shard_state(ByteWriter&) {}
  void merge_shard_states(const std::vector<std::vector<char>>&, Record&) {}

  TrainConfig cfg_;
  OptimConfig optim_;
  int stage_;

 private:
  S& self() { return static_cast<S&>(*this); }

  // The trainable parameters, in visit order.
  std::vector<Parameter<T>*> trainable_parameters() {
    std::vector<Parameter<T>*> out;
    auto&& trained = self().trained();
    for_each_parameter<T>(trained, [&](const std::string&, Parameter<T>& p) {
      if (p.trainable) out.push_back(&p);
    });
    return out;
  }

  // This rank's shards of step s (module comment of data_parallel.hpp): forward-backward of each, then one
  // exchange of statuses, records and shard states, then the gradients bucket by bucket. On return the
  // trainable gradients and the record are the whole batch's, identical on every rank.
  Record sharded_forward_backward(const std::vector<size_t>& indices, std::uint64_t epoch, size_t k, std::int64_t s,
                                  Index& frames) {
    using clock = std::chrono::steady_clock;
    const auto t0 = clock::now();
    SingleProcess single;
    Communicator& comm = comm_ ? *comm_ : single;
    const size_t B = indices.size(), n_shards = shards(), M = static_cast<size_t>(dp_.micro_batches);
    const std::vector<Parameter<T>*> params = trainable_parameters();
    size_t n = 0;
    for (const Parameter<T>* p : params) n += static_cast<size_t>(p->grad.size());

    std::vector<std::vector<T>> grads(M);
    std::vector<Record> recs;
    ByteWriter mine;  // status, then per shard: valid frames, the record's summed terms, the shard's state
    std::string error;
    std::exception_ptr failure;
    std::vector<std::vector<char>> states;
    Index my_frames = 0;
    std::ptrdiff_t first_used = -1;  // this rank's first shard with samples
    try {
      const std::vector<Index> whole = batcher_.crop_lengths(indices, epoch, k);
      for (size_t i = 0; i < M; ++i) {
        const size_t g = static_cast<size_t>(comm.rank()) * M + i, a = B * g / n_shards, b = B * (g + 1) / n_shards;
        if (a == b) {  // a batch with fewer samples than shards (an epoch's last): this shard adds nothing
          grads[i].assign(n, T(0));
          recs.emplace_back();
          states.emplace_back();
          continue;
        }
        if (first_used < 0) first_used = static_cast<std::ptrdiff_t>(i);
        const std::vector<size_t> part(indices.begin() + static_cast<std::ptrdiff_t>(a),
                                       indices.begin() + static_cast<std::ptrdiff_t>(b));
        data::Batch batch = batcher_.make(part, epoch, k, a);
        batch.padding.whole = whole;
        Rng streams = Rng::with_sample_streams(self().step_seed(s), a, b - a);
        auto&& trained = self().trained();
        zero_grad<T>(trained);
        recs.push_back(self().forward_backward(batch, streams, s));
        my_frames += batch.padding.valid_rows();
        grads[i].resize(n);
        size_t o = 0;
        for (const Parameter<T>* p : params) {
          std::copy(p->grad.data(), p->grad.data() + p->grad.size(), grads[i].begin() + static_cast<std::ptrdiff_t>(o));
          o += static_cast<size_t>(p->grad.size());
        }
        ByteWriter st;
        self().write_shard_state(st);
        states.push_back(std::move(st.bytes()));
      }
    } catch (const std::exception& e) {
      error = e.what();
      if (error.empty()) error = "an exception without a message";
      failure = std::current_exception();
    }
    const auto t1 = clock::now();
    mine.put_string(error);
    if (error.empty())
      for (size_t i = 0; i < M; ++i) {
        std::vector<double> terms;
        for (double* v : summed_terms(recs[i])) terms.push_back(*v);
        mine.put_vector(terms);
        mine.put_vector(states[i]);
      }
    mine.put<std::int64_t>(my_frames);
    const auto all = allgather_bytes(comm, mine.bytes());
    std::vector<std::vector<double>> terms;
    std::vector<std::vector<char>> all_states;
    frames = 0;
    for (size_t r = 0; r < all.size(); ++r) {
      ByteReader rd(all[r]);
      const std::string e = rd.get_string();
      if (!e.empty())
        raise_rank_failure(comm, r, e, failure, "at step " + std::to_string(s + 1) + " of " + who() + " stage " + std::to_string(stage_));
      for (size_t i = 0; i < M; ++i) {
        terms.push_back(rd.template get_vector<double>());
        all_states.push_back(rd.template get_vector<char>());
      }
      frames += static_cast<Index>(rd.template get<std::int64_t>());
    }
    // The record: this rank's first non-empty shard's (for what is not a sum), the summed terms added in
    // shard order (an empty shard's are 0).
    Record rec = first_used >= 0 ? recs[static_cast<size_t>(first_used)] : Record{};
    const std::vector<double*> fields = summed_terms(rec);
    for (size_t f = 0; f < fields.size(); ++f) {
      double v = terms[0].at(f);
      for (size_t g = 1; g < terms.size(); ++g) v += terms[g].at(f);
      *fields[f] = v;
    }
    self().merge_shard_states(all_states, rec);
    const auto t2 = clock::now();

    // Gradients, bucket by bucket in parameter order.
    const std::vector<T> sum = reduce_shards(comm, grads, dp_);
    size_t o = 0;
    for (Parameter<T>* p : params) {
      std::copy(sum.begin() + static_cast<std::ptrdiff_t>(o), sum.begin() + static_cast<std::ptrdiff_t>(o + static_cast<size_t>(p->grad.size())),
                p->grad.data());
      o += static_cast<size_t>(p->grad.size());
    }
    const auto t3 = clock::now();
    times_.compute = std::chrono::duration<double>(t1 - t0).count();
    times_.other = std::chrono::duration<double>(t2 - t1).count();
    times_.reduce = std::chrono::duration<double>(t3 - t2).count();
    return rec;
  }

  void report(const Record& r) {
    if (rank() != 0) return;  // rank 0 logs for the group
    if (csv_) *csv_ << csv_row(r) << std::endl;
    if (!progress_) return;
    const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - run_start_).count();
    const double done = static_cast<double>(r.step - run_first_);
    const double eta = done > 0 ? el / done * static_cast<double>(optim_.steps - r.step) : 0.0;
    *progress_ << "stage " << stage_ << " step " << r.step << "/" << optim_.steps << "  " << std::setprecision(4);
    self().describe(*progress_, r);
    *progress_ << "  lr " << r.lr << "  " << std::setprecision(0) << std::fixed << r.frames_per_s
               << " frames/s  ETA " << eta << " s" << std::defaultfloat;
    if (shards() > 1)  // where a data-parallel step's time went (StepTimes; docs/distributed.md)
      *progress_ << std::setprecision(2) << std::fixed << "  [shards " << shards() << ": compute " << 1e3 * times_.compute
                 << " ms, wait + records " << 1e3 * times_.other << " ms, gradients " << 1e3 * times_.reduce << " ms]"
                 << std::defaultfloat;
    *progress_ << std::endl;
  }

  const std::string& who() const { return plan_.who(); }

  const data::Batcher<Source>& batcher_;
  WarmupCosineSchedule schedule_;
  AdamW<T> adamw_;
  std::int64_t step_ = 0;
  detail::EpochPlan<Source> plan_;
  std::ostream* csv_ = nullptr;
  std::ostream* progress_ = nullptr;
  std::chrono::steady_clock::time_point run_start_ = std::chrono::steady_clock::now();
  std::int64_t run_first_ = 0;
  std::vector<std::string> kept_;
  Communicator* comm_ = nullptr;
  DataParallelConfig dp_;
  StepTimes times_;
};


struct StepRecord {
  std::int64_t step = 0;  // 1-based: the number of optimiser steps taken after this one
  StepLosses losses;
  double lr = 0, grad_norm = 0, frames_per_s = 0;
};

// The terms the loop checks for NaN / inf after each forward-backward, components first so that the message
// names the one that failed (found by argument-dependent lookup, like csv_row).
inline std::vector<std::pair<const char*, double>> loss_terms(const StepRecord& r) {
  const StepLosses& l = r.losses;
  return {{"rec", l.rec}, {"fk", l.fk}, {"vel", l.vel}, {"acc", l.acc}, {"jerk", l.jerk}, {"global", l.global},
          {"commit", l.commit}, {"kl", l.kl}, {"dis", l.dis}, {"total", l.total}};
}

// The record's fields that are sums over a batch's shards (each shard's loss is its part of the whole
// batch's mean); data-parallel training adds them in shard order (found by argument-dependent lookup).
inline std::vector<double*> summed_terms(StepRecord& r) {
  StepLosses& l = r.losses;
  return {&l.rec, &l.fk, &l.vel, &l.acc, &l.jerk, &l.global, &l.commit, &l.kl, &l.dis, &l.total};
}

inline const char* csv_header() {
  return "step,loss,rec,fk,vel,acc,jerk,global,commit,kl,dis,dis_weight,usage,perplexity,lr,grad_norm,frames_per_s";
}

inline std::string csv_row(const StepRecord& r) {
  std::ostringstream o;
  o << std::setprecision(9) << r.step << ',' << r.losses.total << ',' << r.losses.rec << ',' << r.losses.fk << ','
    << r.losses.vel << ',' << r.losses.acc << ',' << r.losses.jerk << ',' << r.losses.global << ','
    << r.losses.commit << ',' << r.losses.kl << ',' << r.losses.dis << ',' << r.losses.dis_weight << ','
    << r.losses.usage << ',' << r.losses.perplexity << ',' << r.lr << ',' << r.grad_norm << ',' << r.frames_per_s;
  return o.str();
}

// A Bandai-Namco BVH -> HumanML3D features [T - 1, 263] (not normalised): data::bvh_clip_features with the
// bandai import preset (fcm/data/clip_features.hpp, shared with the dataset writer fcm/data/prepare.hpp).
inline Matrix<float> bandai_clip_features(const std::filesystem::path& bvh) {
  return data::bvh_clip_features(bvh, motion::bandai_joint_map());
}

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
class Trainer : public TrainLoop<Trainer<R, Source>, typename R::Scalar, Source, StepRecord> {
  using Loop = TrainLoop<Trainer, typename R::Scalar, Source, StepRecord>;
  friend Loop;
  using Loop::cfg_;

 public:
  using T = typename R::Scalar;
  using Model = Autoencoder<R>;

  // The model is owned by the caller (stage 2 loads stage 1's weights into it first); the batcher (and its
  // source and normaliser) and the loss must outlive the trainer.
  Trainer(const TrainConfig& cfg, int stage, Model& model, const data::Batcher<Source>& batcher,
          const KinematicLoss<T>& loss)
      : Loop(cfg, cfg.optim, stage, batcher, "Trainer"), model_(model), loss_(loss) {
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

 private:
  TrainedModules<Model, Distiller<T>> trained() { return {model_, distill_.get()}; }
  Model& saved() { return model_; }
  std::uint64_t step_seed(std::int64_t s) const {
    return data::seed_of(cfg_.seed, 0x73746570ULL, static_cast<std::uint64_t>(this->stage_),
                         static_cast<std::uint64_t>(s));
  }

  StepRecord forward_backward(const data::Batch& batch, Rng& rng, std::int64_t s) {
    const Matrix<T> x = batch.motion.template cast<T>();
    ctx_ = {};
    StepRecord rec;
    rec.losses = model_.forward_backward(x, batch.padding, loss_, cfg_.loss, &rng, ctx_, distill_.get(), s);
    return rec;
  }

  void after_update(Rng& rng, std::int64_t s) {
    model_.update_codebook(ctx_, rng);
    if constexpr (HasLatentBranch<R>) {
      if (distill_) {
        const std::vector<Matrix<T>>& teacher = merged_teacher_.empty() ? distill_->teacher_logits() : merged_teacher_;
        if (!teacher.empty()) distill_->update_center(teacher);
        merged_teacher_.clear();
        distill_->update_teacher(model_.encoder(), model_.representation().latent().mu_head(), s);
      }
    }
  }

  // Data-parallel (TrainLoop): a shard's codebook context and teacher logits, merged into the whole batch's.
  static constexpr bool kHasQuantizer = requires(typename Model::Context& c) { c.repr.quantizer; };

  void write_shard_state(ByteWriter& w) {
    w.put<std::uint8_t>(ctx_.has_repr ? 1 : 0);
    if constexpr (kHasQuantizer) {
      if (ctx_.has_repr) {
        const auto& q = ctx_.repr.quantizer;
        w.put_padding(q.pad);
        w.put_matrix(q.vectors);
        w.put_vector(q.ids);
      }
    }
    const std::vector<Matrix<T>> none;
    const std::vector<Matrix<T>>& teacher = distill_ ? distill_->teacher_logits() : none;
    w.put<std::uint64_t>(teacher.size());
    for (const Matrix<T>& t : teacher) w.put_matrix(t);
  }

  void merge_shard_states(const std::vector<std::vector<char>>& shards, StepRecord& rec) {
    using QContext = typename detail::QuantizerContextOf<typename Model::Context>::type;
    std::vector<QContext> contexts;
    std::vector<std::vector<Matrix<T>>> teachers;
    bool has_repr = false;
    for (const std::vector<char>& bytes : shards) {
      if (bytes.empty()) continue;  // a shard without samples
      ByteReader rd(bytes);
      has_repr = rd.get<std::uint8_t>() != 0;
      if constexpr (kHasQuantizer) {
        if (has_repr) {
          QContext q;
          q.pad = rd.get_padding();
          q.vectors = rd.template get_matrix<T>();
          q.ids = rd.template get_vector<Index>();
          contexts.push_back(std::move(q));
        }
      }
      std::vector<Matrix<T>> t(static_cast<size_t>(rd.get<std::uint64_t>()));
      for (Matrix<T>& m : t) m = rd.template get_matrix<T>();
      teachers.push_back(std::move(t));
    }
    ctx_.has_repr = has_repr;
    if constexpr (kHasQuantizer) {
      if (has_repr) {
        auto& quantizer = model_.representation().quantizer();
        static_assert(requires { quantizer.merge_contexts(contexts); quantizer.usage_of(contexts[0].ids); },
                      "fcm::train::Trainer: data-parallel training needs the Quantizer's merge_contexts(shard contexts) "
                      "and usage_of(ids), so that its codebook update sees the whole batch");
        ctx_.repr.quantizer = quantizer.merge_contexts(contexts);
        const auto usage = quantizer.usage_of(ctx_.repr.quantizer.ids);
        rec.losses.usage = usage.batch_usage;
        rec.losses.perplexity = usage.perplexity;
      }
    }
    merged_teacher_.clear();
    if (!teachers.empty() && !teachers[0].empty()) {
      for (size_t v = 0; v < teachers[0].size(); ++v) {
        Index rows = 0;
        for (const auto& t : teachers) rows += t.at(v).rows();
        Matrix<T> all(rows, teachers[0][v].cols());
        Index o = 0;
        for (const auto& t : teachers) {
          all.middleRows(o, t[v].rows()) = t[v];
          o += t[v].rows();
        }
        merged_teacher_.push_back(std::move(all));
      }
    }
  }

  static const char* csv_header() { return train::csv_header(); }
  static void describe(std::ostream& os, const StepRecord& r) {
    os << "loss " << r.losses.total << " (rec " << r.losses.rec << ", fk " << r.losses.fk
       << (r.losses.dis_weight > 0 ? ", dis " + std::to_string(r.losses.dis) : std::string()) << ")";
  }

  void save_own_files(const std::filesystem::path& dir, const ModuleSaveOptions& mo) {
    if (distill_) save_module<T>(dir / "distill.safetensors", *distill_, mo);
  }

  void load_own_files(const std::filesystem::path& dir, std::int64_t optimizer_step) {
    if (!distill_) return;
    const std::filesystem::path dp = dir / "distill.safetensors";
    if (!std::filesystem::exists(dp))
      throw FormatError("checkpoint '" + dir.string() + "': distill.safetensors is missing (the config distills; "
                        "was the checkpoint written with loss.distill = 0?)");
    // Into a scratch copy first, so that a failure below leaves this trainer as it was.
    Distiller<T> scratch = *distill_;
    detail::require_same_step(dir, "distill.safetensors", detail::meta_int(load_module<T>(dp, scratch), "step", dp),
                              optimizer_step);
    *distill_ = std::move(scratch);
  }

  Model& model_;
  const KinematicLoss<T>& loss_;
  std::unique_ptr<Distiller<T>> distill_;
  typename Model::Context ctx_;  // this step's, for the codebook update after the optimiser step
  std::vector<Matrix<T>> merged_teacher_;  // data-parallel: the whole batch's teacher logits
};

}  // namespace fcm::train
