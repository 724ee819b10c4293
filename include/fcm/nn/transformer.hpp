// Pre-LN transformer encoder layer over a padded batch:
//     h = x + Dropout(SelfAttn(LN1(x)))
//     y = h + Dropout(MLP(LN2(h)))
// then padded rows of y are set to exactly 0.
//
// Padding. Attention only mixes the valid rows of each sample, the norms and the MLP are row-wise, and the
// padded output rows are re-zeroed, so the content of padded input rows never reaches a valid output and
// padded rows neither receive nor pass gradient (their dy is ignored, their dx is 0).
//
// Dropout (on both residual branches, as torch.nn.TransformerEncoderLayer's dropout1/dropout2) is active
// only when forward gets an Rng; nullptr is evaluation mode.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/activation.hpp"
#include "fcm/nn/attention.hpp"
#include "fcm/nn/dropout.hpp"
#include "fcm/nn/mlp.hpp"
#include "fcm/nn/norm.hpp"

#include <string>

namespace fcm::inline FCM_ABI {

struct TransformerLayerConfig {
  Index dim = 0;
  Index heads = 1;
  Index mlp_hidden = 0;  // 0 = 4 * dim
  double dropout = 0.0;
  bool qk_norm = false;
  GeluForm activation = GeluForm::Tanh;
};

template <class T>
class TransformerLayer {
 public:
  struct Context {
    Padding pad;
    typename LayerNorm<T>::Context norm1, norm2;
    typename MultiHeadAttention<T>::Context attn;
    typename Dropout<T>::Context drop1, drop2;
    typename Mlp<T>::Context mlp;
  };

  TransformerLayer() = default;
  explicit TransformerLayer(const TransformerLayerConfig& cfg)
      : cfg_(validated(cfg)),
        norm1_(LayerNormConfig{cfg_.dim}),
        attn_(AttentionConfig{cfg_.dim, cfg_.heads, 0, cfg_.qk_norm}),
        norm2_(LayerNormConfig{cfg_.dim}),
        mlp_(MlpConfig{cfg_.dim, cfg_.mlp_hidden, cfg_.dim, cfg_.activation}),
        drop_(cfg_.dropout) {}

  // x [B*T, dim] -> [B*T, dim], padded rows 0.
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, Rng* rng = nullptr, Context* ctx = nullptr) const {
    require_shape("TransformerLayer.forward x", x.rows(), x.cols(), -1, cfg_.dim);
    pad.check_rows("TransformerLayer.forward x", x.rows());
    if (ctx) ctx->pad = pad;
    Matrix<T> h = attn_.forward_self(norm1_.forward(x, ctx ? &ctx->norm1 : nullptr), pad, ctx ? &ctx->attn : nullptr);
    h = dropout(h, rng, ctx ? &ctx->drop1 : nullptr);
    h += x;
    Matrix<T> y = dropout(mlp_.forward(norm2_.forward(h, ctx ? &ctx->norm2 : nullptr), ctx ? &ctx->mlp : nullptr), rng,
                          ctx ? &ctx->drop2 : nullptr);
    y += h;
    zero_padding(y, pad);
    return y;
  }

  // dy [B*T, dim] -> dx [B*T, dim]; accumulates the parameter gradients.
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy_in) {
    require_shape("TransformerLayer.backward gradient", dy_in.rows(), dy_in.cols(), ctx.pad.rows(), cfg_.dim);
    Matrix<T> dh = dy_in;
    zero_padding(dh, ctx.pad);  // padded outputs are constant 0
    dh += norm2_.backward(ctx.norm2, mlp_.backward(ctx.mlp, drop_.backward(ctx.drop2, dh)));
    Matrix<T> dx = norm1_.backward(ctx.norm1, attn_.backward(ctx.attn, drop_.backward(ctx.drop1, dh)).dx);
    dx += dh;
    return dx;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    norm1_.visit_parameters(f, prefix + "norm1.");
    attn_.visit_parameters(f, prefix + "attn.");
    norm2_.visit_parameters(f, prefix + "norm2.");
    mlp_.visit_parameters(f, prefix + "mlp.");
  }

  const TransformerLayerConfig& config() const { return cfg_; }  // mlp_hidden resolved (never 0)
  MultiHeadAttention<T>& attn() { return attn_; }
  Mlp<T>& mlp() { return mlp_; }

 private:
  static TransformerLayerConfig validated(TransformerLayerConfig cfg) {
    if (cfg.dim <= 0 || cfg.heads <= 0 || cfg.dim % cfg.heads != 0)
      throw ShapeError("TransformerLayer: dim must be a positive multiple of heads, got dim=" +
                       std::to_string(cfg.dim) + " heads=" + std::to_string(cfg.heads));
    if (cfg.mlp_hidden < 0)
      throw ShapeError("TransformerLayer: mlp_hidden must be >= 0 (0 = 4*dim), got " + std::to_string(cfg.mlp_hidden));
    if (cfg.mlp_hidden == 0) cfg.mlp_hidden = 4 * cfg.dim;
    return cfg;  // dropout is validated by Dropout itself
  }

  Matrix<T> dropout(const Matrix<T>& x, Rng* rng, typename Dropout<T>::Context* ctx) const {
    if (rng && cfg_.dropout > 0.0) return drop_.forward(x, *rng, ctx);
    if (ctx) ctx->mask.resize(0, 0);  // backward is then the identity
    return x;
  }

  TransformerLayerConfig cfg_;
  LayerNorm<T> norm1_;
  MultiHeadAttention<T> attn_;
  LayerNorm<T> norm2_;
  Mlp<T> mlp_;
  Dropout<T> drop_;
};

}  // namespace fcm
