// The representation autoencoder of stages 1 and 2 (§3.2-3.3, 3.5; appendix E.1): motion features ->
// MotionEncoder -> Representation R (Hybrid / LatentOnly / TokenOnly: Table 3's rows) -> MotionDecoder ->
// features, with the losses of each stage and one backward through all of it.
//
//   stage 1: L = KinematicLoss(stage1: rec + 0.5 FK) + commit_w commit + kl_w KL        everything trains
//                + lambda_dis(step) dis      with a Distiller (train/distiller.hpp; latent branch only)
//   stage 2: L = KinematicLoss(stage2: rec + 0.2 vel + 0.05 acc + 0.01 jerk + global + 0.1 FK)
//            encoder, representation (and so coupling) frozen: run in evaluation mode (no dropout, no
//            reparameterisation noise: rng nullptr), no gradient into them, no codebook update.
//
// The modules, encode / decode and the parameter names are run::Autoencoder's (fcm/run/autoencoder.hpp).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/repr/kinematic_loss.hpp"
#include "fcm/repr/representation.hpp"
#include "fcm/repr/vae.hpp"
#include "fcm/run/autoencoder.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/distiller.hpp"

#include <string>
#include <type_traits>

namespace fcm::inline FCM_ABI::train {

// Unweighted values of every loss term of one batch, and the codebook statistics.
struct StepLosses {
  double total = 0;  // the weighted objective that was differentiated
  double rec = 0, fk = 0, vel = 0, acc = 0, jerk = 0, global = 0;
  double commit = 0, kl = 0;
  double dis = 0, dis_weight = 0;  // the distillation loss (unweighted) and lambda_dis at this step
  double usage = 0, perplexity = 0;  // this batch's codebook usage / perplexity (0 without a token branch)
  Index frames = 0;                  // valid frames in the batch
};

template <class R>
class Autoencoder : public run::Autoencoder<R> {
  using Base = run::Autoencoder<R>;
  using Base::decoder_, Base::encoder_, Base::repr_;

 public:
  using T = typename Base::T;

  struct Context {
    typename MotionEncoder<T>::Context encoder;
    typename R::Context repr;
    typename MotionDecoder<T>::Context decoder;
    bool has_repr = false;  // false in stage 2: nothing for update_codebook
  };

  using Base::Base;

  // Stage 2: freeze encoder and representation (the coupling is inside it). Stage 1 leaves every flag as
  // the modules set it (the codebook's EMA state stays non-trainable).
  void set_stage(int stage) {
    if (stage != 1 && stage != 2) throw ConfigError("Autoencoder: stage must be 1 or 2, got " + std::to_string(stage));
    stage_ = stage;
    if (stage == 2) {
      for_each_parameter<T>(encoder_, [](const std::string&, Parameter<T>& p) { p.trainable = false; });
      for_each_parameter<T>(repr_, [](const std::string&, Parameter<T>& p) { p.trainable = false; });
    }
  }
  int stage() const { return stage_; }

  // One batch: forward, the stage's loss, backward through everything trainable (gradients ACCUMULATE).
  // distill (stage 1, a representation with a latent branch, training mode): adds lambda_dis(step) * dis and
  // accumulates the student projection head's gradients in *distill.
  StepLosses forward_backward(const Matrix<T>& x, const Padding& frames, const KinematicLoss<T>& kin,
                              const LossConfig& w, Rng* rng, Context& ctx, Distiller<T>* distill = nullptr,
                              std::int64_t step = 0) {
    StepLosses s;
    s.frames = frames.valid_rows();
    const Padding latent = encoder_.latent_padding(frames);
    const bool full = stage_ == 1;
    Matrix<T> h = encoder_.forward(x, frames, full ? rng : nullptr, full ? &ctx.encoder : nullptr);
    auto rep = repr_.forward(h, latent, full ? rng : nullptr, full ? &ctx.repr : nullptr);
    ctx.has_repr = full;
    const Matrix<T> y = decoder_.forward(rep.z, frames, rng, &ctx.decoder);
    const KinematicLossResult<T> k = kin(y, x, frames);
    s.rec = k.terms.rec;
    s.fk = k.terms.fk;
    s.vel = k.terms.vel;
    s.acc = k.terms.acc;
    s.jerk = k.terms.jerk;
    s.global = k.terms.global;
    s.commit = static_cast<double>(rep.commit);
    s.kl = static_cast<double>(rep.kl);
    if constexpr (requires { rep.quantizer.batch_usage; rep.quantizer.perplexity; }) {
      s.usage = rep.quantizer.batch_usage;
      s.perplexity = rep.quantizer.perplexity;
    }
    s.total = static_cast<double>(k.total);
    const Matrix<T> dz = decoder_.backward(ctx.decoder, k.grad);
    if (full) {
      s.total += w.commit * s.commit + w.kl * s.kl;
      Matrix<T> dh = repr_.backward(ctx.repr, dz, LossWeights{w.commit, w.kl});
      if constexpr (HasLatentBranch<R>) {
        if (distill && rng) {
          auto& mu_head = repr_.latent().mu_head();
          const DistillResult<T> d = distill->run(x, frames, rep.latent.mu, latent, encoder_, mu_head, *rng, step);
          s.dis = d.value;
          s.dis_weight = d.weight;
          s.total += d.weight * d.value;
          if (d.dmu.size() != 0) dh += mu_head.backward(ctx.repr.latent.head, d.dmu);
        }
      }
      encoder_.backward(ctx.encoder, dh);
    }
    return s;
  }

  // The EMA codebook step after the optimiser step (stage 1 only; no-op otherwise).
  void update_codebook(const Context& ctx, Rng& rng) {
    if (ctx.has_repr) repr_.update_codebook(ctx.repr, rng);
  }

 private:
  int stage_ = 1;
};

}  // namespace fcm::train
