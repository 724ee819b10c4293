// Training the T2M evaluator (eval/t2m_evaluator.hpp) on a HumanML3D-format dataset with the original's
// contrastive objective (text-to-motion's TextMotionMatchTrainer and ContrastiveLoss):
//
//   d_pos(b) = |t_b - m_b + eps|, d_neg(b) = |t_b - m_{(b + shift) mod B} + eps|   (F.pairwise_distance, eps 1e-6)
//   loss = mean_b d_pos(b)^2 + mean_b max(margin - d_neg(b), 0)^2,  margin = negative_margin = 10
//
// on batches of 32 captions with crops drawn as Text2MotionDatasetV2 draws them (fcm::data::Batcher: lengths
// cut to multiples of 4, "single"/"double", zero-padded to 196), Adam at 1e-4 and the gradient norm clipped
// at 0.5. Where this differs from the original, on purpose (docs/evaluator.md):
//   * the movement encoder is trained with the rest, from scratch, instead of first in a separate movement
//     autoencoder (train_decomp_v3.py) and then frozen: one objective, one run;
//   * the word vectors are learned (no GloVe package in Debian), over the training captions' words;
//   * shift is drawn from [1, B-1], so a negative pair is never the positive one (the original's
//     randint(0, B-1) sometimes pushes a matched pair apart);
//   * the clip is one global norm over everything trained (the original clips each encoder separately).
//
// The loop is fcm::train::TrainLoop: resumable checkpoints (optimizer.safetensors, model.safetensors) that
// continue bit-exactly, a CSV log and progress lines.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/eval/metrics.hpp"
#include "fcm/eval/t2m_evaluator.hpp"
#include "fcm/run/config.hpp"
#include "fcm/train/trainer.hpp"

#include <nlohmann/json.hpp>

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <map>
#include <ostream>
#include <set>
#include <sstream>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::train {

struct EvaluatorTrainConfig {
  std::uint64_t seed = 0;
  eval::T2MEvaluatorConfig model;
  run::OptimConfig optim = [] {
    run::OptimConfig o;
    o.lr = 1e-4;  // the original's Adam
    o.min_lr = 1e-4;
    o.weight_decay = 0.0;
    o.beta1 = 0.9;
    o.beta2 = 0.999;
    o.warmup_steps = 0;
    o.steps = 2000;
    o.clip = 0.5;
    return o;
  }();
  run::LogConfig log;
  Index batch_size = 32;
  double margin = 10.0;      // negative_margin
  Index min_word_count = 1;  // a training word seen fewer times maps to 'unk'
  Index max_clips = 0;       // > 0: the first max_clips training entries (smoke runs)
  Index eval_every = 0;      // > 0: held-out R-precision / distances every this many steps
};

// The JSON sections, for run::detail::read_section (unknown keys are errors naming them).
inline auto json_keys(const EvaluatorTrainConfig&) {
  using K = EvaluatorTrainConfig;
  using run::detail::Key;
  return std::tuple{Key{"seed", &K::seed},   Key{"model", &K::model},           Key{"optim", &K::optim},
                    Key{"log", &K::log},     Key{"batch_size", &K::batch_size}, Key{"margin", &K::margin},
                    Key{"min_word_count", &K::min_word_count}, Key{"max_clips", &K::max_clips},
                    Key{"eval_every", &K::eval_every}};
}

}  // namespace fcm::inline FCM_ABI::train

namespace fcm::inline FCM_ABI::eval {
inline auto json_keys(const T2MEvaluatorConfig&) {
  using K = T2MEvaluatorConfig;
  using run::detail::Key;
  return std::tuple{Key{"dim_pose", &K::dim_pose},         Key{"movement_hidden", &K::movement_hidden},
                    Key{"movement_latent", &K::movement_latent}, Key{"motion_hidden", &K::motion_hidden},
                    Key{"text_hidden", &K::text_hidden},   Key{"coemb", &K::coemb},
                    Key{"word_dim", &K::word_dim},         Key{"pos_dim", &K::pos_dim},
                    Key{"unit_length", &K::unit_length},   Key{"max_text_len", &K::max_text_len},
                    Key{"max_motion_length", &K::max_motion_length}, Key{"dropout", &K::dropout},
                    Key{"leaky_slope", &K::leaky_slope},   Key{"source", &K::source}};
}
}  // namespace fcm::inline FCM_ABI::eval

namespace fcm::inline FCM_ABI::train {

inline EvaluatorTrainConfig parse_evaluator_config(const nlohmann::json& j, const std::string& where) {
  EvaluatorTrainConfig c;
  try {
    run::detail::read_section(j, "", c);
  } catch (const ConfigError& e) {
    throw ConfigError(where + ": " + e.what());
  }
  c.model.validate(where + ": model");
  auto need = [&](bool ok, const std::string& what) {
    if (!ok) throw ConfigError(where + ": " + what);
  };
  need(c.batch_size >= 2, "batch_size must be >= 2 (negatives come from the batch)");
  need(c.margin > 0, "margin must be > 0");
  need(c.optim.steps >= 1, "optim.steps must be >= 1");
  need(c.optim.lr > 0, "optim.lr must be > 0");
  need(c.min_word_count >= 1, "min_word_count must be >= 1");
  need(c.log.every >= 1, "log.every must be >= 1");
  return c;
}

inline EvaluatorTrainConfig load_evaluator_config(const std::filesystem::path& file) {
  const std::string where = "evaluator training config '" + file.string() + "'";
  std::ifstream in(file, std::ios::binary);
  if (!in) throw IoError(where + ": cannot open");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const nlohmann::json::exception& e) {
    throw ConfigError(where + ": not valid JSON (" + e.what() + ")");
  }
  return parse_evaluator_config(j, where);
}

inline nlohmann::json to_json(const EvaluatorTrainConfig& c) { return run::detail::to_json_value(c); }

// The words of a dataset's captions with at least min_count uses, sorted, after unk, sos and eos.
inline eval::EvaluatorVocabulary evaluator_vocabulary(const data::HumanML3DDataset& ds, Index min_count) {
  std::map<std::string, Index> counts;
  for (const data::MotionEntry& e : ds.entries())
    for (const data::Caption& c : e.captions)
      for (const data::Token& t : c.tokens) ++counts[t.word];
  std::vector<std::string> words = {"unk", "sos", "eos"};
  for (const auto& [w, n] : counts)
    if (n >= min_count && w != "unk" && w != "sos" && w != "eos") words.push_back(w);
  return eval::EvaluatorVocabulary(std::move(words), "evaluator vocabulary");
}

// The contrastive loss of one batch and its gradients by both embeddings.
template <class T>
struct ContrastiveResult {
  double loss = 0, pos = 0, neg = 0;   // loss = pos + neg
  double pos_dist = 0, neg_dist = 0;   // mean distances, for the log
  Matrix<T> d_text, d_motion;          // [B, D]
};

template <class T>
ContrastiveResult<T> contrastive_loss(const Matrix<T>& text, const Matrix<T>& motion, Index shift, double margin) {
  const Index B = text.rows(), D = text.cols();
  require_shape("contrastive_loss motion", motion.rows(), motion.cols(), B, D);
  if (shift < 1 || shift >= B) throw ConfigError("contrastive_loss: shift must be in [1, B-1]");
  constexpr double kEps = 1e-6;  // F.pairwise_distance adds it to the difference
  ContrastiveResult<T> r;
  r.d_text = Matrix<T>::Zero(B, D);
  r.d_motion = Matrix<T>::Zero(B, D);
  const double inv_b = 1.0 / static_cast<double>(B);
  for (Index b = 0; b < B; ++b) {
    const RowVector<double> dp = (text.row(b) - motion.row(b)).template cast<double>().array() + kEps;
    const double dpos = dp.norm();
    r.pos += dpos * dpos * inv_b;
    r.pos_dist += dpos * inv_b;
    const RowVector<double> gp = 2.0 * inv_b * dp;
    r.d_text.row(b) += gp.cast<T>();
    r.d_motion.row(b) -= gp.cast<T>();

    const Index n = (b + shift) % B;
    const RowVector<double> dn = (text.row(b) - motion.row(n)).template cast<double>().array() + kEps;
    const double dneg = dn.norm();
    const double c = std::max(margin - dneg, 0.0);
    r.neg += c * c * inv_b;
    r.neg_dist += dneg * inv_b;
    if (c > 0 && dneg > 0) {
      const RowVector<double> gn = (-2.0 * c * inv_b / dneg) * dn;
      r.d_text.row(b) += gn.cast<T>();
      r.d_motion.row(n) -= gn.cast<T>();
    }
  }
  r.loss = r.pos + r.neg;
  return r;
}

struct EvaluatorStepRecord {
  std::int64_t step = 0;
  double loss = 0, pos = 0, neg = 0, pos_dist = 0, neg_dist = 0;
  double heldout_top1 = -1, heldout_top3 = -1, heldout_mm_dist = -1;  // -1: not evaluated at this step
  double lr = 0, grad_norm = 0, frames_per_s = 0;
};

// The terms the loop checks for NaN / inf (TrainLoop, train/trainer.hpp).
inline std::vector<std::pair<const char*, double>> loss_terms(const EvaluatorStepRecord& r) {
  return {{"pos", r.pos}, {"neg", r.neg}, {"contrastive", r.loss}};
}

inline std::string csv_row(const EvaluatorStepRecord& r) {
  std::ostringstream o;
  o << std::setprecision(9) << r.step << ',' << r.loss << ',' << r.pos << ',' << r.neg << ',' << r.pos_dist << ','
    << r.neg_dist << ',' << r.heldout_top1 << ',' << r.heldout_top3 << ',' << r.heldout_mm_dist << ',' << r.lr << ','
    << r.grad_norm << ',' << r.frames_per_s;
  return o.str();
}

// Converts the evaluator config to the run config TrainLoop reads (optim, log and seed are what it uses).
inline TrainConfig evaluator_loop_config(const EvaluatorTrainConfig& c) {
  TrainConfig t;
  t.seed = c.seed;
  t.optim = c.optim;
  t.log = c.log;
  t.data.batch_size = c.batch_size;
  return t;
}

inline constexpr int kEvaluatorStage = 4;  // recorded in checkpoints; stages 1-3 are the model's

template <class T>
class EvaluatorTrainer : public TrainLoop<EvaluatorTrainer<T>, T, data::HumanML3DDataset, EvaluatorStepRecord> {
  using Loop = TrainLoop<EvaluatorTrainer, T, data::HumanML3DDataset, EvaluatorStepRecord>;
  friend Loop;

 public:
  // The evaluator, batcher (normalising with the evaluator's statistics) and held-out batcher (may be null)
  // must outlive the trainer.
  EvaluatorTrainer(const EvaluatorTrainConfig& cfg, eval::T2MEvaluator<T>& evaluator,
                   const data::Batcher<data::HumanML3DDataset>& batcher,
                   const data::Batcher<data::HumanML3DDataset>* heldout = nullptr)
      : Loop(loop_config_(cfg), cfg.optim, kEvaluatorStage, batcher, "EvaluatorTrainer"),
        ecfg_(cfg),
        ev_(evaluator),
        heldout_(heldout) {
    if (batcher.config().batch_size < 2) throw ConfigError("EvaluatorTrainer: batch_size must be >= 2");
    ev_.set_training(true);
  }

  // Held-out R-precision (batches of 32), MM-Dist: the first `batches` batches of the held-out plan.
  eval::RPrecision heldout_metrics(size_t batches = 8) {
    if (!heldout_) throw ConfigError("EvaluatorTrainer: no held-out data");
    const bool was = ev_.training();
    ev_.set_training(false);
    const auto plan = heldout_->plan(0);
    Matrix<double> text, motion;
    Index rows = 0;
    for (size_t k = 0; k < plan.size() && k < batches; ++k) {
      const data::Batch b = heldout_->make(plan[k], 0, k);
      Rng unused(0);
      const Matrix<double> te = ev_.encode_text(ev_.text_batch(b.tokens)).template cast<double>();
      const Matrix<double> me = ev_.encode_motion(motion_input(b), unused).template cast<double>();
      text.conservativeResize(rows + te.rows(), te.cols());
      motion.conservativeResize(rows + me.rows(), me.cols());
      text.middleRows(rows, te.rows()) = te;
      motion.middleRows(rows, me.rows()) = me;
      rows += te.rows();
    }
    ev_.set_training(was);
    return eval::r_precision(text, motion, std::min<Index>(32, rows), 3);
  }

 private:
  static TrainConfig loop_config_(const EvaluatorTrainConfig& c) { return evaluator_loop_config(c); }

  eval::T2MEvaluator<T>& trained() { return ev_; }
  eval::T2MEvaluator<T>& saved() { return ev_; }
  std::uint64_t step_seed(std::int64_t s) const {
    return data::seed_of(ecfg_.seed, 0x6576616cULL, static_cast<std::uint64_t>(s));
  }

  // The batch's motion, already normalised by the batcher, without the contacts.
  eval::EvaluatorMotionBatch<T> motion_input(const data::Batch& b) const {
    eval::EvaluatorMotionBatch<T> mb;
    const Index F = ev_.config().motion_features();
    mb.batch = b.padding.batch;
    mb.time = b.padding.time;
    mb.lengths = b.padding.lengths;
    mb.x = b.motion.leftCols(F).template cast<T>();
    return mb;
  }

  EvaluatorStepRecord forward_backward(const data::Batch& batch, Rng& rng, std::int64_t) {
    const Index B = batch.padding.batch;
    typename eval::T2MEvaluator<T>::TextContext tc;
    typename eval::T2MEvaluator<T>::MotionContext mc;
    const Matrix<T> te = ev_.encode_text(ev_.text_batch(batch.tokens), &tc);
    const Matrix<T> me = ev_.encode_motion(motion_input(batch), rng, &mc);
    const Index shift = 1 + static_cast<Index>(rng.below(static_cast<std::uint64_t>(B - 1)));
    const ContrastiveResult<T> r = contrastive_loss(te, me, shift, ecfg_.margin);
    ev_.backward_text(tc, r.d_text);
    ev_.backward_motion(mc, r.d_motion);
    EvaluatorStepRecord rec;
    rec.loss = r.loss;
    rec.pos = r.pos;
    rec.neg = r.neg;
    rec.pos_dist = r.pos_dist;
    rec.neg_dist = r.neg_dist;
    return rec;
  }

  bool evaluate(EvaluatorStepRecord& rec) {
    if (!heldout_ || ecfg_.eval_every <= 0 || rec.step % ecfg_.eval_every != 0) return false;
    const eval::RPrecision m = heldout_metrics();
    rec.heldout_top1 = m.top[0];
    rec.heldout_top3 = m.top[2];
    rec.heldout_mm_dist = m.mm_dist;
    return true;
  }

  static const char* csv_header() {
    return "step,loss,pos,neg,pos_dist,neg_dist,heldout_top1,heldout_top3,heldout_mm_dist,lr,grad_norm,frames_per_s";
  }
  static void describe(std::ostream& os, const EvaluatorStepRecord& r) {
    os << "loss " << r.loss << " (pos " << r.pos << ", neg " << r.neg << "; distance matched " << r.pos_dist
       << ", shifted " << r.neg_dist << ")";
    if (r.heldout_top1 >= 0)
      os << "  held-out R@1 " << r.heldout_top1 << " R@3 " << r.heldout_top3 << " MM-Dist " << r.heldout_mm_dist;
  }

  EvaluatorTrainConfig ecfg_;
  eval::T2MEvaluator<T>& ev_;
  const data::Batcher<data::HumanML3DDataset>* heldout_;
};

}  // namespace fcm::inline FCM_ABI::train
