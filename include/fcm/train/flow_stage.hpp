// Stage 3 (paper §3.5 "Text-to-Motion Training with Flow Matching", appendix E.3): the flow head learns a
// text-conditioned velocity field towards the frozen representation's latents.
//
//   z1      = (E(x) through the representation, evaluation mode - latent_mean) / latent_std   [B*n, z_dim]
//   text    = WordTextEncoder(caption)                                                     [B*L, text_dim]
//   pair    = FlowMatching::training_pair(z1, text): z_t = t z1 + (1 - t) z0, u = z1 - z0, t ~ policy,
//             each sample's text zeroed with probability p_uncond (the unconditional branch of CFG)
//   loss    = masked MSE(v_theta(z_t, t, text), u); gradients into the flow transformer and, through the
//             memory and the pooled condition, into the text encoder (not for zeroed samples)
//
// latent_mean / latent_std: per-dimension statistics of z over the training clips, computed once when
// stage 3 starts and stored in the head (non-trainable), so that the flow works on unit-scale targets
// whatever the representation's scale (MLD scales its latents for the same reason).
//
// Checkpoint directory (stage3/): model.safetensors (the head: "text.*", "flow.*", latent statistics),
// optimizer.safetensors, vocabulary.json (the text encoder's words: needed to rebuild it before loading),
// log.csv. Resume is bit-exact like stages 1-2: step s uses its own seeded Rng and batch.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/flow/blocks.hpp"
#include "fcm/flow/flow_matching.hpp"
#include "fcm/flow/solver.hpp"
#include "fcm/flow/transformer.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/optim/adamw.hpp"
#include "fcm/optim/clip.hpp"
#include "fcm/optim/schedule.hpp"
#include "fcm/train/autoencoder.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/flow_head.hpp"
#include "fcm/train/trainer.hpp"

#include <chrono>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <iomanip>
#include <limits>
#include <ostream>
#include <sstream>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::train {

// Every caption variant of every clip of a source: the text the vocabulary is built from.
template <class Source>
std::vector<std::string> all_captions(const Source& source, std::uint64_t variants) {
  std::vector<std::string> out;
  for (size_t i = 0; i < source.size(); ++i)
    for (std::uint64_t v = 0; v < variants; ++v) out.push_back(source.caption(i, v).text);
  return out;
}

// The frozen representation as stage 3 sees it: normalised features [B*T, 263] + frames -> z [B*n, z_dim]
// (evaluation mode). Type-erased so that stage 3 is compiled once per flow block, not once per
// representation too.
template <class T>
using LatentEncoder = std::function<Matrix<T>(const Matrix<T>&, const Padding&)>;

template <class R>
LatentEncoder<typename R::Scalar> frozen_encoder(const Autoencoder<R>& model) {
  return [&model](const Matrix<typename R::Scalar>& x, const Padding& frames) { return model.encode(x, frames); };
}

// Per-dimension mean and std of the representation's latents (evaluation mode) over every valid latent
// frame of one pass over the batcher's epoch-0 plan. The std is floored so a dead dimension cannot divide by 0.
template <class T, class Source>
std::pair<RowVector<double>, RowVector<double>> latent_statistics(const LatentEncoder<T>& encode, Index D,
                                                                  const data::Batcher<Source>& batcher) {
  RowVector<double> sum = RowVector<double>::Zero(D), sq = RowVector<double>::Zero(D);
  double n = 0;
  const auto plan = batcher.plan(0);
  for (size_t k = 0; k < plan.size(); ++k) {
    const data::Batch b = batcher.make(plan[k], 0, k);
    const Padding lat = vae_latent_padding(b.padding);
    const Matrix<double> z = encode(b.motion.template cast<T>(), b.padding).template cast<double>();
    require_shape("latent_statistics latents", z.rows(), z.cols(), lat.rows(), D);
    for (Index r = 0; r < z.rows(); ++r)
      if (lat.valid(r)) {
        sum += z.row(r);
        sq += z.row(r).array().square().matrix();
        n += 1;
      }
  }
  if (n == 0) throw ConfigError("latent_statistics: the data gives no latent frame");
  const RowVector<double> mean = sum / n;
  RowVector<double> sd = (sq / n - mean.array().square().matrix()).cwiseMax(0.0).cwiseSqrt();
  sd = sd.cwiseMax(1e-4);
  return {mean, sd};
}

struct FlowStepRecord {
  std::int64_t step = 0;
  double loss = 0;
  double heldout = std::numeric_limits<double>::quiet_NaN();  // NaN: not evaluated at this step
  double lr = 0, grad_norm = 0, frames_per_s = 0;
};

inline const char* flow_csv_header() { return "step,loss,heldout_loss,lr,grad_norm,frames_per_s"; }

inline std::string flow_csv_row(const FlowStepRecord& r) {
  std::ostringstream o;
  o << std::setprecision(9) << r.step << ',' << r.loss << ',';
  if (!std::isnan(r.heldout)) o << r.heldout;
  o << ',' << r.lr << ',' << r.grad_norm << ',' << r.frames_per_s;
  return o.str();
}

template <class Block, class Source>
class FlowTrainer {
 public:
  using Head = FlowHead<Block>;
  using T = typename Head::T;

  // encode: the frozen stage 1/2 representation (frozen_encoder(autoencoder)); train / heldout batchers over
  // the representation's normaliser (heldout may be nullptr). All must outlive the trainer. The head's latent
  // statistics must be set already (latent_statistics, or a loaded checkpoint).
  FlowTrainer(const TrainConfig& cfg, LatentEncoder<T> encode, Head& head, const data::Batcher<Source>& train,
              const data::Batcher<Source>* heldout = nullptr)
      : cfg_(cfg),
        encode_(std::move(encode)),
        head_(head),
        train_(train),
        heldout_(heldout),
        fm_(flow_matching_config(cfg.flow)),
        schedule_(WarmupCosineConfig{cfg.flow.optim.lr, cfg.flow.optim.min_lr, cfg.flow.optim.warmup_steps,
                                     cfg.flow.optim.steps}),
        adamw_(AdamWConfig{cfg.flow.optim.lr, cfg.flow.optim.beta1, cfg.flow.optim.beta2, cfg.flow.optim.eps,
                           cfg.flow.optim.weight_decay}) {
    validate(cfg_);
    if (head.latent_dim() != cfg.model.z_dim())
      throw ShapeError("FlowTrainer: the head's latent_dim " + std::to_string(head.latent_dim()) +
                       " differs from the representation's z_dim " + std::to_string(cfg.model.z_dim()));
  }

  std::int64_t step() const { return step_; }
  const AdamW<T>& optimizer() const { return adamw_; }

  void set_log(std::ostream* csv) {
    csv_ = csv;
    if (csv_ && csv_->tellp() == std::streampos(0)) *csv_ << flow_csv_header() << '\n';
  }
  void set_progress(std::ostream* progress) { progress_ = progress; }

  // The flow targets of a batch: normalised latents and their padding.
  std::pair<Matrix<T>, Padding> targets(const data::Batch& b) const {
    const Padding lat = vae_latent_padding(b.padding);
    return {head_.normalize_latent(encode_(b.motion.template cast<T>(), b.padding), lat), lat};
  }

  FlowStepRecord train_step() {
    const auto t0 = std::chrono::steady_clock::now();
    const std::int64_t s = step_;
    const auto [epoch, k, indices] = plan_.locate(s);
    const data::Batch batch = train_.make(indices, epoch, k);
    Rng rng(data::seed_of(cfg_.seed, 0x666c6f77ULL, static_cast<std::uint64_t>(s)));
    const auto [z1, lat] = targets(batch);

    zero_grad<T>(head_);
    typename text::WordTextEncoder<T>::Context tctx;
    const text::TextFeatures<T> txt = head_.text_encoder().forward(batch.captions, &rng, &tctx);
    const TrainingPair<T> pair = fm_.training_pair(z1, lat, txt.features, txt.pad, rng);
    typename Head::Network::Context nctx;
    const Matrix<T> v = head_.network().forward(pair.input, lat, pair.t, pair.text, txt.pad, &rng, &nctx);
    const Loss<T> l = fm_.loss(v, pair, lat);
    auto g = head_.network().backward(nctx, l.grad);
    for (Index b = 0; b < txt.pad.batch; ++b)  // a zeroed (unconditional) sample's text was a constant
      if (pair.dropped[static_cast<size_t>(b)]) g.dtext.middleRows(b * txt.pad.time, txt.pad.time).setZero();
    head_.text_encoder().backward(tctx, g.dtext);

    FlowStepRecord rec;
    rec.loss = static_cast<double>(l.value);
    rec.grad_norm = cfg_.flow.optim.clip > 0 ? clip_grad_norm<T>(head_, cfg_.flow.optim.clip) : grad_norm<T>(head_);
    rec.lr = schedule_(s);
    adamw_.set_lr(rec.lr);
    adamw_.step(head_);
    step_ = s + 1;
    rec.step = step_;
    const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    rec.frames_per_s = secs > 0 ? static_cast<double>(batch.padding.valid_rows()) / secs : 0.0;
    if (heldout_ && cfg_.flow.eval_every > 0 && (step_ % cfg_.flow.eval_every == 0 || step_ == cfg_.flow.optim.steps))
      rec.heldout = heldout_loss();
    report(rec);
    return rec;
  }

  // The conditional flow loss (no condition dropout, no dropout) on the first eval_batches batches of the
  // held-out plan, with the same noise and times at every evaluation, so successive values compare.
  double heldout_loss() const {
    if (!heldout_) throw std::logic_error("FlowTrainer::heldout_loss: no held-out batcher");
    FlowStageConfig f = cfg_.flow;
    f.p_uncond = 0.0;
    const FlowMatching<Euler<T>> fm(flow_matching_config(f));
    const auto plan = heldout_->plan(0);
    const size_t n = std::min(plan.size(), static_cast<size_t>(cfg_.flow.eval_batches));
    if (n == 0) throw ConfigError("FlowTrainer: the held-out data gives no batch");
    double total = 0;
    Index rows = 0;
    for (size_t k = 0; k < n; ++k) {
      const data::Batch b = heldout_->make(plan[k], 0, k);
      Rng rng(data::seed_of(cfg_.seed, 0x6576616cULL, k));
      const auto [z1, lat] = targets(b);
      const text::TextFeatures<T> txt = head_.text_encoder().forward(b.captions, nullptr, nullptr);
      const TrainingPair<T> pair = fm.training_pair(z1, lat, txt.features, txt.pad, rng);
      const Matrix<T> v = head_.network().forward(pair.input, lat, pair.t, pair.text, txt.pad, nullptr, nullptr);
      const Index r = lat.valid_rows();
      total += static_cast<double>(fm.loss(v, pair, lat).value) * static_cast<double>(r);
      rows += r;
    }
    return total / static_cast<double>(rows);
  }

  void run(std::int64_t until = -1, const std::filesystem::path& dir = {}) {
    if (until < 0) until = cfg_.flow.optim.steps;
    run_start_ = std::chrono::steady_clock::now();
    run_first_ = step_;
    while (step_ < until) {
      train_step();
      if (!dir.empty() && cfg_.log.checkpoint_every > 0 && step_ % cfg_.log.checkpoint_every == 0) save(dir);
    }
    if (!dir.empty()) save(dir);
  }

  // model.safetensors + optimizer.safetensors + vocabulary.json (the vocabulary first: it never changes).
  void save(const std::filesystem::path& dir) {
    std::filesystem::create_directories(dir);
    head_.text_encoder().vocabulary().save(dir / "vocabulary.json");
    const std::map<std::string, std::string> meta{{"step", std::to_string(step_)}, {"stage", "3"},
                                                  {"format", "fcm-train-1"},
                                                  {"block", to_string(cfg_.flow.block)},
                                                  {"objective", "flow_matching"}};
    detail::save_adamw<T>(dir / "optimizer.safetensors", adamw_, meta);
    ModuleSaveOptions mo;
    mo.dtype = std::is_same_v<T, double> ? DType::F64 : DType::F32;
    mo.metadata = meta;
    save_module<T>(dir / "model.safetensors", head_, mo);
  }

  void load(const std::filesystem::path& dir) {
    const std::filesystem::path mp = dir / "model.safetensors", op = dir / "optimizer.safetensors";
    detail::LoadedAdamW<T> opt = detail::load_adamw<T>(op, 3);
    const std::int64_t mstep = detail::meta_int(load_module<T>(mp, head_), "step", mp);
    if (mstep != opt.step)
      throw FormatError("checkpoint '" + dir.string() + "': model.safetensors is at step " + std::to_string(mstep) +
                        " but optimizer.safetensors at step " + std::to_string(opt.step) + " (an interrupted save?)");
    adamw_.state() = std::move(opt.state);
    adamw_.set_steps(opt.steps);
    step_ = mstep;
  }

 private:
  void report(const FlowStepRecord& r) {
    const bool due = r.step % cfg_.log.every == 0 || r.step == cfg_.flow.optim.steps || !std::isnan(r.heldout);
    if (!due) return;
    if (csv_) *csv_ << flow_csv_row(r) << std::endl;
    if (progress_) {
      const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - run_start_).count();
      const double done = static_cast<double>(r.step - run_first_);
      const double eta = done > 0 ? el / done * static_cast<double>(cfg_.flow.optim.steps - r.step) : 0.0;
      *progress_ << "stage 3 step " << r.step << "/" << cfg_.flow.optim.steps << "  flow loss " << std::setprecision(4)
                 << r.loss;
      if (!std::isnan(r.heldout)) *progress_ << "  held-out " << r.heldout;
      *progress_ << "  lr " << r.lr << "  " << std::setprecision(0) << std::fixed << r.frames_per_s
                 << " frames/s  ETA " << eta << " s" << std::defaultfloat << std::endl;
    }
  }

  TrainConfig cfg_;
  LatentEncoder<T> encode_;
  Head& head_;
  const data::Batcher<Source>& train_;
  const data::Batcher<Source>* heldout_;
  FlowMatching<Euler<T>> fm_;
  WarmupCosineSchedule schedule_;
  AdamW<T> adamw_;
  std::int64_t step_ = 0;
  detail::EpochPlan<Source> plan_{train_, "FlowTrainer"};
  std::ostream* csv_ = nullptr;
  std::ostream* progress_ = nullptr;
  std::chrono::steady_clock::time_point run_start_ = std::chrono::steady_clock::now();
  std::int64_t run_first_ = 0;
};

}  // namespace fcm::train
