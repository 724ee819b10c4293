// Stage 3 (paper §3.5 "Text-to-Motion Training with Flow Matching", appendix E.3): the flow head learns a
// text-conditioned velocity field towards the frozen representation's latents.
//
//   z1      = (E(x) through the representation, evaluation mode - latent_mean) / latent_std   [B*n, z_dim]
//   text    = WordTextEncoder(caption)                                                     [B*L, text_dim]
//   pair    = G::training_pair(z1, text), G the generator (flow.objective):
//             FlowMatching: z_t = t z1 + (1 - t) z0, u = z1 - z0, t ~ policy;
//             Diffusion (Table 4): x_k = sqrt(abar_k) z1 + sqrt(1 - abar_k) eps, target eps or v, k ~ U{0..K-1};
//             each sample's text zeroed with probability p_uncond (the unconditional branch of CFG)
//   loss    = G::loss: masked MSE(net(input, t, text), target); gradients into the flow transformer and,
//             through the memory and the pooled condition, into the text encoder (not for zeroed samples)
//
// latent_mean / latent_std: per-dimension statistics of z over the training clips, computed once when
// stage 3 starts and stored in the head (non-trainable), so that the flow works on unit-scale targets
// whatever the representation's scale (MLD scales its latents for the same reason).
//
// The loop is stages 1-2's TrainLoop (train/trainer.hpp). Checkpoint directory (stage3/): model.safetensors
// (the head: "text.*", "flow.*", latent statistics; metadata also block and objective, the component names
// of the block and of G, which fcm::Model checks), optimizer.safetensors,
// vocabulary.json (the text encoder's words: needed to rebuild it before loading), log.csv.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/flow/blocks.hpp"
#include "fcm/flow/concepts.hpp"
#include "fcm/flow/diffusion.hpp"
#include "fcm/flow/flow_matching.hpp"
#include "fcm/flow/solver.hpp"
#include "fcm/flow/transformer.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/run/components.hpp"
#include "fcm/train/autoencoder.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/flow_head.hpp"
#include "fcm/train/trainer.hpp"

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <iomanip>
#include <limits>
#include <ostream>
#include <sstream>
#include <string>
#include <type_traits>
#include <utility>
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

// The loss the loop checks for NaN / inf (TrainLoop, train/trainer.hpp).
inline std::vector<std::pair<const char*, double>> loss_terms(const FlowStepRecord& r) { return {{"flow", r.loss}}; }

// The record's fields that are sums over a batch's shards (data-parallel training, train/trainer.hpp).
inline std::vector<double*> summed_terms(FlowStepRecord& r) { return {&r.loss}; }

inline const char* flow_csv_header() { return "step,loss,heldout_loss,lr,grad_norm,frames_per_s"; }

inline std::string csv_row(const FlowStepRecord& r) {
  std::ostringstream o;
  o << std::setprecision(9) << r.step << ',' << r.loss << ',';
  if (!std::isnan(r.heldout)) o << r.heldout;
  o << ',' << r.lr << ',' << r.grad_norm << ',' << r.frames_per_s;
  return o.str();
}

// G: the generator the head is trained for (FlowMatching<Euler<T>> = the paper's; any solver trains the
// same head, so the solver is only the sampler's choice), built from cfg.flow by run::generator_factory.
// Text: the head's text encoder (run::FlowHead's; its files in stage3/ by run::text_encoder_files).
template <class Block, class Source, class G = FlowMatching<Euler<typename FlowHead<Block>::T>>,
          class Text = text::WordTextEncoder<typename FlowHead<Block>::T>>
class FlowTrainer
    : public TrainLoop<FlowTrainer<Block, Source, G, Text>, typename FlowHead<Block>::T, Source, FlowStepRecord> {
  using Loop = TrainLoop<FlowTrainer, typename FlowHead<Block>::T, Source, FlowStepRecord>;
  friend Loop;
  using Loop::cfg_;

 public:
  using Head = FlowHead<Block, Text>;
  using T = typename Head::T;
  using Generator = G;
  static_assert(check_trainable_generator<G>());
  static_assert(run::check_generator_from_run<G>());
  static_assert(std::is_same_v<typename G::Scalar, T>, "fcm::train::FlowTrainer: the generator's Scalar must be the head's");

  // encode: the frozen stage 1/2 representation (frozen_encoder(autoencoder)); train / heldout batchers over
  // the representation's normaliser (heldout may be nullptr). All must outlive the trainer. The head's latent
  // statistics must be set already (latent_statistics, or a loaded checkpoint).
  FlowTrainer(const TrainConfig& cfg, LatentEncoder<T> encode, Head& head, const data::Batcher<Source>& train,
              const data::Batcher<Source>* heldout = nullptr)
      : Loop(cfg, cfg.flow.optim, 3, train, "FlowTrainer"),
        encode_(std::move(encode)),
        head_(head),
        heldout_(heldout),
        gen_(run::generator_factory<G>::make(cfg.flow)) {
    if (cfg.flow.objective != run::name_of<G>())
      throw ConfigError("FlowTrainer: the config's flow.objective is '" + cfg.flow.objective + "', this trainer's generator is '" +
                        std::string(run::name_of<G>()) + "'");
    if (cfg.flow.block != run::name_of<Block>())
      throw ConfigError("FlowTrainer: the config's flow.block is '" + cfg.flow.block + "', this trainer's block is '" +
                        std::string(run::name_of<Block>()) + "'");
    if (head.latent_dim() != cfg.model.z_dim())
      throw ShapeError("FlowTrainer: the head's latent_dim " + std::to_string(head.latent_dim()) +
                       " differs from the representation's z_dim " + std::to_string(cfg.model.z_dim()));
  }

  // The flow targets of a batch: normalised latents and their padding.
  std::pair<Matrix<T>, Padding> targets(const data::Batch& b) const {
    const Padding lat = vae_latent_padding(b.padding);
    return {head_.normalize_latent(encode_(b.motion.template cast<T>(), b.padding), lat), lat};
  }

  // The conditional flow loss (no condition dropout, no dropout) on the first eval_batches batches of the
  // held-out plan, with the same noise and times at every evaluation, so successive values compare.
  double heldout_loss() const {
    if (!heldout_) throw std::logic_error("FlowTrainer::heldout_loss: no held-out batcher");
    FlowStageConfig f = cfg_.flow;
    f.p_uncond = 0.0;
    const G gen = run::generator_factory<G>::make(f);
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
      const TrainingPair<T> pair = gen.training_pair(z1, lat, txt.features, txt.pad, rng);
      const Matrix<T> v = head_.network().forward(pair.input, lat, pair.t, pair.text, txt.pad, nullptr, nullptr);
      const Index r = lat.valid_rows();
      total += static_cast<double>(gen.loss(v, pair, lat).value) * static_cast<double>(r);
      rows += r;
    }
    return total / static_cast<double>(rows);
  }

 private:
  Head& trained() { return head_; }
  Head& saved() { return head_; }
  std::uint64_t step_seed(std::int64_t s) const {
    return data::seed_of(cfg_.seed, 0x666c6f77ULL, static_cast<std::uint64_t>(s));
  }

  FlowStepRecord forward_backward(const data::Batch& batch, Rng& rng, std::int64_t) {
    const auto [z1, lat] = targets(batch);
    typename Text::Context tctx;
    const text::TextFeatures<T> txt = head_.text_encoder().forward(batch.captions, &rng, &tctx);
    const TrainingPair<T> pair = gen_.training_pair(z1, lat, txt.features, txt.pad, rng);
    typename Head::Network::Context nctx;
    const Matrix<T> v = head_.network().forward(pair.input, lat, pair.t, pair.text, txt.pad, &rng, &nctx);
    const Loss<T> l = gen_.loss(v, pair, lat);
    auto g = head_.network().backward(nctx, l.grad);
    for (Index b = 0; b < txt.pad.batch; ++b)  // a zeroed (unconditional) sample's text was a constant
      if (pair.dropped[static_cast<size_t>(b)]) g.dtext.middleRows(b * txt.pad.time, txt.pad.time).setZero();
    head_.text_encoder().backward(tctx, g.dtext);
    FlowStepRecord rec;
    rec.loss = static_cast<double>(l.value);
    return rec;
  }

  // The held-out loss every eval_every steps and at the last; a record that has it is always reported.
  bool evaluate(FlowStepRecord& rec) const {
    const auto& f = cfg_.flow;
    if (heldout_ && f.eval_every > 0 && (rec.step % f.eval_every == 0 || rec.step == f.optim.steps))
      rec.heldout = heldout_loss();
    return !std::isnan(rec.heldout);
  }

  static const char* csv_header() { return flow_csv_header(); }
  static void describe(std::ostream& os, const FlowStepRecord& r) {
    os << "flow loss " << r.loss;
    if (!std::isnan(r.heldout)) os << "  held-out " << r.heldout;
  }

  void add_metadata(std::map<std::string, std::string>& meta) const {
    meta["block"] = std::string(run::name_of<Block>());
    meta["objective"] = std::string(run::name_of<G>());
    meta["text_encoder"] = std::string(run::name_of<Text>());
  }
  // The text encoder's own files (the word encoder's vocabulary never changes, so it needs no step check).
  void save_own_files(const std::filesystem::path& dir, const ModuleSaveOptions&) {
    run::text_encoder_files<Text>::save(head_.text_encoder(), dir);
  }

  LatentEncoder<T> encode_;
  Head& head_;
  const data::Batcher<Source>* heldout_;
  G gen_;
};

}  // namespace fcm::train
