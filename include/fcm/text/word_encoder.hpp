// The default text encoder: words learned jointly with the flow head (no pretrained weights can be had
// offline; DESIGN §3 "Text encoders" (a)).
//
//   captions -> Vocabulary ids [B*L] (<bos> w1 ..., L = longest caption of the batch)
//            -> Embedding + learned positional embedding -> Dropout
//            -> `layers` pre-LN TransformerLayer with key padding -> LayerNorm
//            -> features [B*L, dim], padded rows exactly 0, + Padding
//
// Padding. Padded rows are zeroed after the input stage and after the final norm, and attention only mixes
// valid rows, so a caption's features do not depend on the other captions of its batch, and padded rows
// neither receive nor pass gradient (the <pad> embedding row never trains).
//
// Training only (forward with an Rng): dropout on the input embeddings and on both residual branches of every
// layer, and word dropout: each word id is replaced by <unk> with probability unk_dropout, so the <unk>
// embedding learns "some word" and a user's unseen word at inference is not an untrained random vector.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/dropout.hpp"
#include "fcm/nn/embedding.hpp"
#include "fcm/nn/norm.hpp"
#include "fcm/nn/transformer.hpp"
#include "fcm/text/concepts.hpp"
#include "fcm/text/vocabulary.hpp"

#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::text {

// Small defaults for a CPU: the flow head's text_dim must equal dim (the paper's T5-base gives 768).
struct WordTextEncoderConfig {
  Index dim = 256;
  Index layers = 2;
  Index heads = 4;
  Index mlp_hidden = 0;       // 0 = 4 * dim
  Index max_len = 64;         // positions of the positional embedding; >= the vocabulary's max_tokens
  double dropout = 0.1;       // embeddings and residual branches, training only
  double unk_dropout = 0.05;  // probability of a word id becoming <unk>, training only
  bool qk_norm = false;
  GeluForm activation = GeluForm::Tanh;
  double embedding_std = 0.02;  // N(0, std) for the word and position tables (BERT's choice)
};

template <class T>
class WordTextEncoder {
 public:
  using Scalar = T;
  using Config = WordTextEncoderConfig;

  struct Context {
    Padding pad;
    typename Embedding<T>::Context embed;
    typename LearnedPositionalEmbedding<T>::Context pos;
    typename Dropout<T>::Context drop;
    std::vector<typename TransformerLayer<T>::Context> layers;
    typename LayerNorm<T>::Context norm;
  };

  WordTextEncoder() = default;
  explicit WordTextEncoder(Vocabulary vocab, const WordTextEncoderConfig& cfg = {})
      : cfg_(validated(cfg, vocab)),
        vocab_(std::move(vocab)),
        embed_(EmbeddingConfig{vocab_.size(), cfg_.dim}),
        pos_(LearnedPositionalEmbeddingConfig{cfg_.max_len, cfg_.dim}),
        drop_(cfg_.dropout),
        norm_(LayerNormConfig{cfg_.dim}) {
    embed_.weight().init = Init::normal(cfg_.embedding_std);
    pos_.weight().init = Init::normal(cfg_.embedding_std);
    const TransformerLayerConfig lc{cfg_.dim, cfg_.heads, cfg_.mlp_hidden, cfg_.dropout, cfg_.qk_norm, cfg_.activation};
    for (Index i = 0; i < cfg_.layers; ++i) layers_.emplace_back(lc);
  }

  // tokens.ids [B*L] -> features [B*L, dim]. rng != nullptr is training (dropout, word dropout).
  TextFeatures<T> forward(const TokenBatch& tokens, Rng* rng = nullptr, Context* ctx = nullptr) const {
    check_tokens(tokens);
    const Padding& pad = tokens.pad;
    const bool training = rng != nullptr;
    std::vector<Index> ids = tokens.ids;
    if (training && cfg_.unk_dropout > 0.0)
      for (Index r = 0; r < pad.rows(); ++r)
        if (pad.valid(r) && ids[static_cast<size_t>(r)] >= Vocabulary::first_word_id && rng->sample(r / pad.time).uniform() < cfg_.unk_dropout)
          ids[static_cast<size_t>(r)] = Vocabulary::unk_id;

    if (ctx) {
      ctx->pad = pad;
      ctx->layers.assign(layers_.size(), {});
    }
    Matrix<T> x = embed_.forward(ids, ctx ? &ctx->embed : nullptr);
    x = pos_.forward(x, pad.batch, pad.time, ctx ? &ctx->pos : nullptr);
    if (training && cfg_.dropout > 0.0) {
      x = drop_.forward(x, *rng, ctx ? &ctx->drop : nullptr);
    } else if (ctx) {
      ctx->drop.mask.resize(0, 0);  // backward is then the identity
    }
    zero_padding(x, pad);
    for (size_t i = 0; i < layers_.size(); ++i) x = layers_[i].forward(x, pad, rng, ctx ? &ctx->layers[i] : nullptr);
    TextFeatures<T> out{norm_.forward(x, ctx ? &ctx->norm : nullptr), pad};
    zero_padding(out.features, pad);
    return out;
  }

  TextFeatures<T> forward(const std::vector<std::string>& captions, Rng* rng = nullptr, Context* ctx = nullptr) const {
    return forward(vocab_.batch(captions), rng, ctx);
  }

  // Inference: no dropout, nothing saved.
  TextFeatures<T> encode(const std::vector<std::string>& captions) const { return forward(vocab_.batch(captions)); }

  // dfeatures [B*L, dim]; adds to every parameter gradient (the ids have none). Rows that are padding are
  // ignored.
  void backward(const Context& ctx, const Matrix<T>& dfeatures) {
    require_shape("WordTextEncoder.backward dfeatures", dfeatures.rows(), dfeatures.cols(), ctx.pad.rows(), cfg_.dim);
    Matrix<T> d = dfeatures;
    zero_padding(d, ctx.pad);
    d = norm_.backward(ctx.norm, d);
    for (size_t i = layers_.size(); i-- > 0;) d = layers_[i].backward(ctx.layers[i], d);
    zero_padding(d, ctx.pad);
    d = pos_.backward(ctx.pos, drop_.backward(ctx.drop, d));
    embed_.backward(ctx.embed, d);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    embed_.visit_parameters(f, prefix + "embed.");
    pos_.visit_parameters(f, prefix + "pos.");
    for (size_t i = 0; i < layers_.size(); ++i) layers_[i].visit_parameters(f, prefix + "layers." + std::to_string(i) + ".");
    norm_.visit_parameters(f, prefix + "norm.");
  }

  Index dim() const { return cfg_.dim; }
  const WordTextEncoderConfig& config() const { return cfg_; }  // mlp_hidden resolved (never 0)
  const Vocabulary& vocabulary() const { return vocab_; }
  // Optional member of the text-encoder slot: Model reports the unknown words and refuses a prompt without a known one.
  WordCoverage coverage(std::string_view caption) const { return vocab_.coverage(caption); }
  Embedding<T>& embedding() { return embed_; }
  LearnedPositionalEmbedding<T>& positions() { return pos_; }
  TransformerLayer<T>& layer(Index i) { return layers_.at(static_cast<size_t>(i)); }
  LayerNorm<T>& norm() { return norm_; }

 private:
  static WordTextEncoderConfig validated(WordTextEncoderConfig cfg, const Vocabulary& vocab) {
    if (cfg.dim <= 0 || cfg.heads <= 0 || cfg.dim % cfg.heads != 0)
      throw ShapeError("WordTextEncoder: dim must be a positive multiple of heads, got dim=" + std::to_string(cfg.dim) +
                       " heads=" + std::to_string(cfg.heads));
    if (cfg.layers < 0) throw ShapeError("WordTextEncoder: layers must be >= 0, got " + std::to_string(cfg.layers));
    if (cfg.mlp_hidden < 0)
      throw ShapeError("WordTextEncoder: mlp_hidden must be >= 0 (0 = 4*dim), got " + std::to_string(cfg.mlp_hidden));
    if (cfg.mlp_hidden == 0) cfg.mlp_hidden = 4 * cfg.dim;
    if (cfg.max_len < vocab.max_tokens())
      throw ShapeError("WordTextEncoder: max_len " + std::to_string(cfg.max_len) +
                       " is shorter than the vocabulary's max_tokens " + std::to_string(vocab.max_tokens()));
    if (!(cfg.unk_dropout >= 0.0 && cfg.unk_dropout < 1.0))
      throw ShapeError("WordTextEncoder: unk_dropout must be in [0, 1), got " + std::to_string(cfg.unk_dropout));
    if (!(cfg.embedding_std > 0.0))
      throw ShapeError("WordTextEncoder: embedding_std must be positive, got " + std::to_string(cfg.embedding_std));
    return cfg;  // dropout is validated by Dropout itself
  }

  void check_tokens(const TokenBatch& tokens) const {
    const Padding& pad = tokens.pad;
    if (pad.batch <= 0) throw ShapeError("WordTextEncoder.forward: the batch has no captions");
    if (static_cast<Index>(tokens.ids.size()) != pad.rows())
      throw ShapeError("WordTextEncoder.forward: tokens.ids has " + std::to_string(tokens.ids.size()) +
                       " ids, a batch of " + std::to_string(pad.batch) + " x " + std::to_string(pad.time) + " needs " +
                       std::to_string(pad.rows()));
    if (pad.time > cfg_.max_len)
      throw ShapeError("WordTextEncoder.forward: " + std::to_string(pad.time) + " positions exceed max_len " +
                       std::to_string(cfg_.max_len));
    for (Index b = 0; b < pad.batch; ++b)
      if (pad.length(b) < 1)
        throw ShapeError("WordTextEncoder.forward: caption " + std::to_string(b) + " has no token (each needs at least one)");
  }

  WordTextEncoderConfig cfg_;
  Vocabulary vocab_;
  Embedding<T> embed_;
  LearnedPositionalEmbedding<T> pos_;
  Dropout<T> drop_;
  std::vector<TransformerLayer<T>> layers_;
  LayerNorm<T> norm_;
};

}  // namespace fcm::text
