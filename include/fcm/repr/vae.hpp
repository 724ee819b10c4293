// The motion VAE's encoder and decoder (paper §3.1; docs/repr.md "VAE" has the exact architecture).
//
//   MotionEncoder: x [B*T, 263] -> Linear -> 2 x (Conv1d k4 s2 p1 -> GELU) -> + learned pos -> SkipTransformer
//                  -> h [B*n, d], n = floor(floor(T/2)/2) latent frames (per sample likewise).
//   MotionDecoder: z [B*n, latent] -> Linear -> + learned pos -> SkipTransformer
//                  -> 2 x (linear resample to the encoder's length at that stage -> Conv1d k3 p1 -> GELU)
//                  -> Linear -> [B*T, 263], T and each sample's length taken from the target Padding.
//
// The stochastic heads (mu/logvar, quantiser) are not here: the Representation applies them to h.
// Every stage keeps padded rows at exactly 0 and lets no padded row influence a valid one, so a sample's
// output in a padded batch equals its output alone.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/activation.hpp"
#include "fcm/nn/conv1d.hpp"
#include "fcm/nn/embedding.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/nn/norm.hpp"
#include "fcm/nn/resample.hpp"
#include "fcm/nn/transformer.hpp"

#include <string>
#include <vector>

namespace fcm::inline FCM_ABI {

// ---------------------------------------------------------------------------------------------------------
// SkipTransformer: MLD's SkipTransformerEncoder (U-Net-like long skips) with pre-LN layers.
// layers = 2k+1: k input blocks, 1 middle block, k output blocks (MLD). layers = 2k: the same without the
// middle block (the paper's 6 layers = 3 + 3), so the first output block fuses [x, x].
// Output block i is preceded by x = Linear(2d -> d)(cat[x, output of input block k-1-i]); a final LayerNorm.

struct SkipTransformerConfig {
  Index dim = 256;
  Index heads = 4;
  Index mlp_hidden = 1024;
  Index layers = 6;
  double dropout = 0.1;
  bool qk_norm = false;
  GeluForm activation = GeluForm::Tanh;
};

template <class T>
class SkipTransformer {
 public:
  struct Context {
    Padding pad;
    std::vector<typename TransformerLayer<T>::Context> in, out;
    typename TransformerLayer<T>::Context mid;
    std::vector<typename Linear<T>::Context> fuse;
    typename LayerNorm<T>::Context norm;
  };

  SkipTransformer() = default;
  explicit SkipTransformer(const SkipTransformerConfig& cfg) : cfg_(validated(cfg)), norm_(LayerNormConfig{cfg_.dim}) {
    const TransformerLayerConfig lc{cfg_.dim, cfg_.heads, cfg_.mlp_hidden, cfg_.dropout, cfg_.qk_norm, cfg_.activation};
    const Index k = cfg_.layers / 2;
    for (Index i = 0; i < k; ++i) {
      in_.emplace_back(lc);
      out_.emplace_back(lc);
      fuse_.emplace_back(LinearConfig{2 * cfg_.dim, cfg_.dim});
    }
    if (has_middle()) mid_ = TransformerLayer<T>(lc);
  }

  // x [B*T, dim] -> [B*T, dim], padded rows 0.
  Matrix<T> forward(const Matrix<T>& x_in, const Padding& pad, Rng* rng = nullptr, Context* ctx = nullptr) const {
    require_shape("SkipTransformer.forward x", x_in.rows(), x_in.cols(), -1, cfg_.dim);
    pad.check_rows("SkipTransformer.forward x", x_in.rows());
    const size_t k = in_.size();
    if (ctx) {
      ctx->pad = pad;
      ctx->in.assign(k, {});
      ctx->out.assign(k, {});
      ctx->fuse.assign(k, {});
    }
    std::vector<Matrix<T>> skips;
    skips.reserve(k);
    Matrix<T> x = x_in;
    for (size_t i = 0; i < k; ++i) {
      x = in_[i].forward(x, pad, rng, ctx ? &ctx->in[i] : nullptr);
      skips.push_back(x);
    }
    if (has_middle()) x = mid_.forward(x, pad, rng, ctx ? &ctx->mid : nullptr);
    Matrix<T> cat(x.rows(), 2 * cfg_.dim);
    for (size_t i = 0; i < k; ++i) {
      cat << x, skips[k - 1 - i];
      x = fuse_[i].forward(cat, ctx ? &ctx->fuse[i] : nullptr);
      x = out_[i].forward(x, pad, rng, ctx ? &ctx->out[i] : nullptr);
    }
    x = norm_.forward(x, ctx ? &ctx->norm : nullptr);
    zero_padding(x, pad);
    return x;
  }

  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy_in) {
    require_shape("SkipTransformer.backward gradient", dy_in.rows(), dy_in.cols(), ctx.pad.rows(), cfg_.dim);
    const size_t k = in_.size();
    Matrix<T> dy = dy_in;
    zero_padding(dy, ctx.pad);
    Matrix<T> dx = norm_.backward(ctx.norm, dy);
    std::vector<Matrix<T>> dskips(k);
    for (size_t i = k; i-- > 0;) {
      const Matrix<T> dcat = fuse_[i].backward(ctx.fuse[i], out_[i].backward(ctx.out[i], dx));
      dx = dcat.leftCols(cfg_.dim);
      dskips[k - 1 - i] = dcat.rightCols(cfg_.dim);
    }
    if (has_middle()) dx = mid_.backward(ctx.mid, dx);
    for (size_t i = k; i-- > 0;) {
      dx += dskips[i];
      dx = in_[i].backward(ctx.in[i], dx);
    }
    return dx;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    for (size_t i = 0; i < in_.size(); ++i) in_[i].visit_parameters(f, prefix + "input_blocks." + std::to_string(i) + ".");
    if (has_middle()) mid_.visit_parameters(f, prefix + "middle_block.");
    for (size_t i = 0; i < out_.size(); ++i) out_[i].visit_parameters(f, prefix + "output_blocks." + std::to_string(i) + ".");
    for (size_t i = 0; i < fuse_.size(); ++i) fuse_[i].visit_parameters(f, prefix + "linear_blocks." + std::to_string(i) + ".");
    norm_.visit_parameters(f, prefix + "norm.");
  }

  const SkipTransformerConfig& config() const { return cfg_; }
  bool has_middle() const { return cfg_.layers % 2 == 1; }

 private:
  static SkipTransformerConfig validated(SkipTransformerConfig cfg) {
    if (cfg.layers <= 0) throw ShapeError("SkipTransformer: layers must be positive, got " + std::to_string(cfg.layers));
    return cfg;  // the rest is checked by TransformerLayer
  }

  SkipTransformerConfig cfg_;
  std::vector<TransformerLayer<T>> in_, out_;
  TransformerLayer<T> mid_;
  std::vector<Linear<T>> fuse_;
  LayerNorm<T> norm_;
};

// ---------------------------------------------------------------------------------------------------------
// Lengths through the x4 temporal compression: each stage is Conv1d(k4, s2, p1), output length floor(L/2)
// (0 for L = 1). stage 0 = frames, 1 = after the first conv, 2 = latent frames.

inline constexpr Index kVaeDownsample = 4;
inline constexpr Index kVaeMinFrames = 4;  // shortest sample with at least one latent frame

inline Padding vae_halved_padding(const Padding& pad) {
  std::vector<Index> lengths(pad.lengths.size());
  for (size_t b = 0; b < lengths.size(); ++b) lengths[b] = pad.lengths[b] / 2;
  Padding out(pad.time / 2, std::move(lengths));
  for (Index l : pad.whole) out.whole.push_back(l / 2);  // a shard's whole batch, through the same map
  return out;
}

// The latent frames' Padding of a motion batch: time floor(floor(T/2)/2), length likewise per sample.
inline Padding vae_latent_padding(const Padding& frames) { return vae_halved_padding(vae_halved_padding(frames)); }

namespace detail {
inline void check_vae_frames(const std::string& what, const Padding& pad) {
  if (pad.batch <= 0) throw ShapeError(what + ": the batch is empty");
  if (pad.time < kVaeMinFrames)
    throw ShapeError(what + ": padded length T = " + std::to_string(pad.time) + ", needs at least " +
                     std::to_string(kVaeMinFrames) + " frames (temporal downsampling x4)");
  for (Index b = 0; b < pad.batch; ++b)
    if (pad.length(b) < kVaeMinFrames)
      throw ShapeError(what + ": sample " + std::to_string(b) + " has " + std::to_string(pad.length(b)) +
                       " frames, needs at least " + std::to_string(kVaeMinFrames) + " (one latent frame)");
}

// Per-sample linear interpolation (F.interpolate mode='linear', align_corners=False) of each sample's valid
// rows from its length in `from` to its length in `to`; rows past `to` are 0.
template <class T>
Matrix<T> resample_per_sample(const Matrix<T>& x, const Padding& from, const Padding& to) {
  Matrix<T> y = Matrix<T>::Zero(to.rows(), x.cols());
  for (Index b = 0; b < from.batch; ++b) {
    const Index li = from.length(b), lo = to.length(b);
    if (li == 0 || lo == 0) continue;
    const Matrix<T> w = resample_weights(ResampleMode::Linear, li, lo).template cast<T>();
    y.middleRows(b * to.time, lo).noalias() = w * x.middleRows(b * from.time, li);
  }
  return y;
}

// The adjoint: dy [to.rows(), D] -> dx [from.rows(), D].
template <class T>
Matrix<T> resample_per_sample_backward(const Matrix<T>& dy, const Padding& from, const Padding& to) {
  Matrix<T> dx = Matrix<T>::Zero(from.rows(), dy.cols());
  for (Index b = 0; b < from.batch; ++b) {
    const Index li = from.length(b), lo = to.length(b);
    if (li == 0 || lo == 0) continue;
    const Matrix<T> w = resample_weights(ResampleMode::Linear, li, lo).template cast<T>();
    dx.middleRows(b * from.time, li).noalias() = w.transpose() * dy.middleRows(b * to.time, lo);
  }
  return dx;
}
}  // namespace detail

// ---------------------------------------------------------------------------------------------------------

struct MotionEncoderConfig {
  Index in = 263;           // HumanML3D features
  Index d_model = 256;
  Index layers = 6;         // of the SkipTransformer: 3 input + 3 output blocks (odd counts add a middle block)
  Index heads = 4;
  Index mlp_hidden = 1024;
  double dropout = 0.1;
  Index max_latent_len = 256;  // learned positions, in latent frames (1024 motion frames)
  bool qk_norm = false;
  GeluForm activation = GeluForm::Tanh;
};

template <class T>
class MotionEncoder {
 public:
  struct Context {
    Padding frames, half, latent;  // stage 0, 1, 2 paddings; `frames` records each sample's T
    typename Linear<T>::Context input_proj;
    typename Conv1d<T>::Context down0, down1;
    typename Gelu<T>::Context act0, act1;
    typename LearnedPositionalEmbedding<T>::Context pos;
    typename SkipTransformer<T>::Context transformer;
  };

  MotionEncoder() = default;
  explicit MotionEncoder(const MotionEncoderConfig& cfg)
      : cfg_(cfg),
        input_proj_(LinearConfig{cfg.in, cfg.d_model}),
        down0_(Conv1dConfig{cfg.d_model, cfg.d_model, 4, 2, 1, 1}),
        down1_(Conv1dConfig{cfg.d_model, cfg.d_model, 4, 2, 1, 1}),
        act_(cfg.activation),
        pos_(LearnedPositionalEmbeddingConfig{cfg.max_latent_len, cfg.d_model}),
        transformer_(SkipTransformerConfig{cfg.d_model, cfg.heads, cfg.mlp_hidden, cfg.layers, cfg.dropout,
                                           cfg.qk_norm, cfg.activation}) {
    if (cfg.in <= 0) throw ShapeError("MotionEncoder: in must be positive, got " + std::to_string(cfg.in));
  }

  Padding latent_padding(const Padding& frames) const { return vae_latent_padding(frames); }

  // x [B*T, in] with `frames` -> h [B*n, d_model] with latent_padding(frames); padded rows 0.
  Matrix<T> forward(const Matrix<T>& x, const Padding& frames, Rng* rng = nullptr, Context* ctx = nullptr) const {
    require_shape("MotionEncoder.forward x", x.rows(), x.cols(), -1, cfg_.in);
    frames.check_rows("MotionEncoder.forward x", x.rows());
    detail::check_vae_frames("MotionEncoder.forward", frames);
    const Padding half = down0_.output_padding(frames);
    const Padding latent = down1_.output_padding(half);
    if (latent.time > cfg_.max_latent_len)
      throw ShapeError("MotionEncoder.forward: " + std::to_string(latent.time) + " latent frames exceed max_latent_len " +
                       std::to_string(cfg_.max_latent_len));
    if (ctx) {
      ctx->frames = frames;
      ctx->half = half;
      ctx->latent = latent;
    }
    // Padded rows of x may hold anything: the padding-aware convolution reads them as zeros.
    Matrix<T> h = input_proj_.forward(x, ctx ? &ctx->input_proj : nullptr);
    h = act_.forward(down0_.forward(h, frames, ctx ? &ctx->down0 : nullptr), ctx ? &ctx->act0 : nullptr);
    h = act_.forward(down1_.forward(h, half, ctx ? &ctx->down1 : nullptr), ctx ? &ctx->act1 : nullptr);
    h = pos_.forward(h, latent.batch, latent.time, ctx ? &ctx->pos : nullptr);
    return transformer_.forward(h, latent, rng, ctx ? &ctx->transformer : nullptr);
  }

  // dh [B*n, d_model] -> dx [B*T, in] (0 on padded rows).
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dh) {
    require_shape("MotionEncoder.backward gradient", dh.rows(), dh.cols(), ctx.latent.rows(), cfg_.d_model);
    Matrix<T> g = pos_.backward(ctx.pos, transformer_.backward(ctx.transformer, dh));
    zero_padding(g, ctx.latent);  // the positions added to padded rows never reach a valid output
    g = down1_.backward(ctx.down1, act_.backward(ctx.act1, g));
    g = down0_.backward(ctx.down0, act_.backward(ctx.act0, g));
    return input_proj_.backward(ctx.input_proj, g);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    input_proj_.visit_parameters(f, prefix + "input_proj.");
    down0_.visit_parameters(f, prefix + "down.0.");
    down1_.visit_parameters(f, prefix + "down.1.");
    pos_.visit_parameters(f, prefix + "pos_emb.");
    transformer_.visit_parameters(f, prefix + "transformer.");
  }

  const MotionEncoderConfig& config() const { return cfg_; }

 private:
  MotionEncoderConfig cfg_;
  Linear<T> input_proj_;
  Conv1d<T> down0_, down1_;
  Gelu<T> act_;
  LearnedPositionalEmbedding<T> pos_;
  SkipTransformer<T> transformer_;
};

// ---------------------------------------------------------------------------------------------------------

struct MotionDecoderConfig {
  Index latent = 256;       // width of z
  Index d_model = 256;
  Index out = 263;          // HumanML3D features
  Index layers = 6;
  Index heads = 4;
  Index mlp_hidden = 1024;
  double dropout = 0.1;
  Index max_latent_len = 256;
  bool qk_norm = false;
  GeluForm activation = GeluForm::Tanh;
};

template <class T>
class MotionDecoder {
 public:
  struct Context {
    Padding frames, half, latent;
    typename Linear<T>::Context input_proj;
    typename LearnedPositionalEmbedding<T>::Context pos;
    typename SkipTransformer<T>::Context transformer;
    typename Conv1d<T>::Context up0, up1;
    typename Gelu<T>::Context act0, act1;
    typename Linear<T>::Context output_proj;
  };

  MotionDecoder() = default;
  explicit MotionDecoder(const MotionDecoderConfig& cfg)
      : cfg_(cfg),
        input_proj_(LinearConfig{cfg.latent, cfg.d_model}),
        pos_(LearnedPositionalEmbeddingConfig{cfg.max_latent_len, cfg.d_model}),
        transformer_(SkipTransformerConfig{cfg.d_model, cfg.heads, cfg.mlp_hidden, cfg.layers, cfg.dropout,
                                           cfg.qk_norm, cfg.activation}),
        up0_(Conv1dConfig{cfg.d_model, cfg.d_model, 3, 1, 1, 1}),
        up1_(Conv1dConfig{cfg.d_model, cfg.d_model, 3, 1, 1, 1}),
        act_(cfg.activation),
        output_proj_(LinearConfig{cfg.d_model, cfg.out}) {
    if (cfg.latent <= 0 || cfg.out <= 0)
      throw ShapeError("MotionDecoder: latent and out must be positive, got latent=" + std::to_string(cfg.latent) +
                       " out=" + std::to_string(cfg.out));
  }

  Padding latent_padding(const Padding& frames) const { return vae_latent_padding(frames); }

  // z [B*n, latent] with n = latent_padding(frames).time -> [B*T, out] with `frames`; padded rows 0.
  // Padded rows of z may hold anything.
  Matrix<T> forward(const Matrix<T>& z, const Padding& frames, Rng* rng = nullptr, Context* ctx = nullptr) const {
    detail::check_vae_frames("MotionDecoder.forward (target frames)", frames);
    const Padding half = vae_halved_padding(frames), latent = vae_halved_padding(half);
    require_shape("MotionDecoder.forward z (rows = batch x latent frames of the target)", z.rows(), z.cols(),
                  latent.rows(), cfg_.latent);
    if (latent.time > cfg_.max_latent_len)
      throw ShapeError("MotionDecoder.forward: " + std::to_string(latent.time) + " latent frames exceed max_latent_len " +
                       std::to_string(cfg_.max_latent_len));
    if (ctx) {
      ctx->frames = frames;
      ctx->half = half;
      ctx->latent = latent;
    }
    Matrix<T> h = input_proj_.forward(z, ctx ? &ctx->input_proj : nullptr);
    h = pos_.forward(h, latent.batch, latent.time, ctx ? &ctx->pos : nullptr);
    h = transformer_.forward(h, latent, rng, ctx ? &ctx->transformer : nullptr);
    h = detail::resample_per_sample(h, latent, half);
    h = act_.forward(up0_.forward(h, half, ctx ? &ctx->up0 : nullptr), ctx ? &ctx->act0 : nullptr);
    h = detail::resample_per_sample(h, half, frames);
    h = act_.forward(up1_.forward(h, frames, ctx ? &ctx->up1 : nullptr), ctx ? &ctx->act1 : nullptr);
    Matrix<T> y = output_proj_.forward(h, ctx ? &ctx->output_proj : nullptr);
    zero_padding(y, frames);
    return y;
  }

  // dy [B*T, out] -> dz [B*n, latent] (0 on padded rows).
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy_in) {
    require_shape("MotionDecoder.backward gradient", dy_in.rows(), dy_in.cols(), ctx.frames.rows(), cfg_.out);
    Matrix<T> g = dy_in;
    zero_padding(g, ctx.frames);
    g = up1_.backward(ctx.up1, act_.backward(ctx.act1, output_proj_.backward(ctx.output_proj, g)));
    g = detail::resample_per_sample_backward(g, ctx.half, ctx.frames);
    g = up0_.backward(ctx.up0, act_.backward(ctx.act0, g));
    g = detail::resample_per_sample_backward(g, ctx.latent, ctx.half);
    g = pos_.backward(ctx.pos, transformer_.backward(ctx.transformer, g));
    zero_padding(g, ctx.latent);
    return input_proj_.backward(ctx.input_proj, g);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    input_proj_.visit_parameters(f, prefix + "input_proj.");
    pos_.visit_parameters(f, prefix + "pos_emb.");
    transformer_.visit_parameters(f, prefix + "transformer.");
    up0_.visit_parameters(f, prefix + "up.0.");
    up1_.visit_parameters(f, prefix + "up.1.");
    output_proj_.visit_parameters(f, prefix + "output_proj.");
  }

  const MotionDecoderConfig& config() const { return cfg_; }

 private:
  MotionDecoderConfig cfg_;
  Linear<T> input_proj_;
  LearnedPositionalEmbedding<T> pos_;
  SkipTransformer<T> transformer_;
  Conv1d<T> up0_, up1_;
  Gelu<T> act_;
  Linear<T> output_proj_;
};

}  // namespace fcm
