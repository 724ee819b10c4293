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
// Parameter names: "encoder.*", "repr.*", "decoder.*" (the codebook's EMA state is under repr.quantizer.*
// and non-trainable, so a checkpoint of the module holds it and AdamW skips it).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/repr/kinematic_loss.hpp"
#include "fcm/repr/representation.hpp"
#include "fcm/repr/vae.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/distiller.hpp"

#include <string>
#include <type_traits>

namespace fcm::inline FCM_ABI::train {

template <class R>
typename R::Config representation_config(const ModelConfig& m) {
  using C = typename R::Config;
  C c;
  if constexpr (requires { C::make(m.d_model, m.token_dim, m.latent_dim); }) {
    c = C::make(m.d_model, m.token_dim, m.latent_dim);  // Hybrid: token_dim + latent_dim
  } else {
    c = C::make(m.d_model, m.z_dim());  // one branch carries the whole width (Table 3)
  }
  if constexpr (requires { c.quantizer.codebook_size; c.quantizer.scales; }) {
    c.quantizer.codebook_size = m.codebook_size;
    c.quantizer.scales = m.scales;
  }
  return c;
}

inline MotionEncoderConfig encoder_config(const ModelConfig& m) {
  MotionEncoderConfig e;
  e.d_model = m.d_model;
  e.layers = m.layers;
  e.heads = m.heads;
  e.mlp_hidden = m.mlp_hidden;
  e.dropout = m.dropout;
  e.max_latent_len = m.max_latent_len;
  return e;
}

inline MotionDecoderConfig decoder_config(const ModelConfig& m) {
  MotionDecoderConfig d;
  d.latent = m.z_dim();
  d.d_model = m.d_model;
  d.layers = m.layers;
  d.heads = m.heads;
  d.mlp_hidden = m.mlp_hidden;
  d.dropout = m.dropout;
  d.max_latent_len = m.max_latent_len;
  return d;
}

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
class Autoencoder {
 public:
  using T = typename R::Scalar;
  using Repr = R;

  struct Context {
    typename MotionEncoder<T>::Context encoder;
    typename R::Context repr;
    typename MotionDecoder<T>::Context decoder;
    bool has_repr = false;  // false in stage 2: nothing for update_codebook
  };

  explicit Autoencoder(const ModelConfig& m)
      : cfg_(m), encoder_(encoder_config(m)), repr_(representation_config<R>(m)), decoder_(decoder_config(m)) {}

  const ModelConfig& config() const { return cfg_; }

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

  // x [B*T, 263] normalised features -> z [B*n, z_dim] (evaluation mode when rng is nullptr).
  Matrix<T> encode(const Matrix<T>& x, const Padding& frames, Rng* rng = nullptr) const {
    return encode_output(x, frames, rng).z;
  }
  // The same with everything the representation reports (token ids per scale, mu / logvar, losses).
  typename R::Output encode_output(const Matrix<T>& x, const Padding& frames, Rng* rng = nullptr) const {
    const Matrix<T> h = encoder_.forward(x, frames, rng, nullptr);
    return repr_.forward(h, encoder_.latent_padding(frames), rng, nullptr);
  }
  Matrix<T> decode(const Matrix<T>& z, const Padding& frames, Rng* rng = nullptr) const {
    return decoder_.forward(z, frames, rng, nullptr);
  }
  Matrix<T> reconstruct(const Matrix<T>& x, const Padding& frames) const { return decode(encode(x, frames), frames); }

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

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    encoder_.visit_parameters(f, prefix + "encoder.");
    repr_.visit_parameters(f, prefix + "repr.");
    decoder_.visit_parameters(f, prefix + "decoder.");
  }

  MotionEncoder<T>& encoder() { return encoder_; }
  R& representation() { return repr_; }
  MotionDecoder<T>& decoder() { return decoder_; }

 private:
  ModelConfig cfg_;
  int stage_ = 1;
  MotionEncoder<T> encoder_;
  R repr_;
  MotionDecoder<T> decoder_;
};

}  // namespace fcm::train
