// Token-latent coupling networks C(z_q, z_c) -> z_gt (§3.3, eq. 4; appendix D.3).
//
// Appendix D.3 asks of C only that it be "sufficiently information-preserving" with respect to both branches
// and names "residual MLP/Transformer blocks" as the means. ResidualMlpCoupling (the default) therefore starts
// from the lossless fusion, concatenation, and adds pre-norm residual MLP blocks whose output layers are
// zero-initialised, so at initialisation C is exactly concat(z_q, z_c) and training can only move it away
// from there as far as the reconstruction loss asks:
//   x_0 = [z_q | z_c]                                       [N, dq + dc] = [N, out]
//   x_k = x_{k-1} + W2_k GELU(W1_k LayerNorm_k(x_{k-1}) + b1_k) + b2_k     (W2_k = b2_k = 0 at init)
//   z = x_blocks
// ConcatCoupling is the parameter-free z = [z_q | z_c]. docs/repr.md.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/mlp.hpp"
#include "fcm/nn/norm.hpp"

#include <string>
#include <vector>

namespace fcm::inline FCM_ABI {

// What every coupling's backward returns.
template <class T>
struct CouplingGrads {
  Matrix<T> dz_q;  // [N, dq]
  Matrix<T> dz_c;  // [N, dc]
};

namespace detail {
template <class T>
Matrix<T> concat_columns(const std::string& who, const Matrix<T>& a, Index da, const Matrix<T>& b, Index db) {
  require_shape(who + " z_q", a.rows(), a.cols(), -1, da);
  require_shape(who + " z_c", b.rows(), b.cols(), a.rows(), db);
  Matrix<T> x(a.rows(), da + db);
  x.leftCols(da) = a;
  x.rightCols(db) = b;
  return x;
}
template <class T>
CouplingGrads<T> split_columns(const Matrix<T>& dz, Index da, Index db) {
  return {dz.leftCols(da), dz.rightCols(db)};
}
}  // namespace detail

struct ConcatCouplingConfig {
  Index token_dim = 64;
  Index latent_dim = 192;
};

template <class T>
class ConcatCoupling {
 public:
  using Scalar = T;
  using Config = ConcatCouplingConfig;
  struct Context {};

  ConcatCoupling() = default;
  explicit ConcatCoupling(const Config& cfg) : cfg_(cfg) {
    if (cfg.token_dim < 0 || cfg.latent_dim < 0 || cfg.token_dim + cfg.latent_dim <= 0)
      throw ShapeError("ConcatCoupling: token_dim and latent_dim must be >= 0 with a positive sum, got " +
                       std::to_string(cfg.token_dim) + " and " + std::to_string(cfg.latent_dim));
  }

  // z_q [N, dq], z_c [N, dc] -> [N, dq + dc]
  Matrix<T> forward(const Matrix<T>& z_q, const Matrix<T>& z_c, Context* = nullptr) const {
    return detail::concat_columns<T>("ConcatCoupling.forward", z_q, cfg_.token_dim, z_c, cfg_.latent_dim);
  }
  CouplingGrads<T> backward(const Context&, const Matrix<T>& dz) {
    require_shape("ConcatCoupling.backward dz", dz.rows(), dz.cols(), -1, out_dim());
    return detail::split_columns<T>(dz, cfg_.token_dim, cfg_.latent_dim);
  }

  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}

  const Config& config() const { return cfg_; }
  Index token_dim() const { return cfg_.token_dim; }
  Index latent_dim() const { return cfg_.latent_dim; }
  Index out_dim() const { return cfg_.token_dim + cfg_.latent_dim; }

 private:
  Config cfg_;
};

struct ResidualMlpCouplingConfig {
  Index token_dim = 64;
  Index latent_dim = 192;  // out = token_dim + latent_dim: the residual stream is the concatenation itself
  Index hidden = 512;      // 2x the 256 width
  Index blocks = 2;
  GeluForm activation = GeluForm::Tanh;
  bool zero_init_output = true;  // false only for tests that want a non-trivial C from initialize()
};

template <class T>
class ResidualMlpCoupling {
 public:
  using Scalar = T;
  using Config = ResidualMlpCouplingConfig;

  struct Block {
    LayerNorm<T> norm;
    Mlp<T> mlp;
  };
  struct BlockContext {
    typename LayerNorm<T>::Context norm;
    typename Mlp<T>::Context mlp;
  };
  struct Context {
    std::vector<BlockContext> blocks;
  };

  ResidualMlpCoupling() = default;
  explicit ResidualMlpCoupling(const Config& cfg) : cfg_(cfg) {
    if (cfg.token_dim < 0 || cfg.latent_dim < 0 || cfg.token_dim + cfg.latent_dim <= 0 || cfg.hidden <= 0 ||
        cfg.blocks < 0)
      throw ShapeError("ResidualMlpCoupling: need token_dim, latent_dim >= 0 with a positive sum, hidden > 0 and "
                       "blocks >= 0, got token_dim=" + std::to_string(cfg.token_dim) +
                       " latent_dim=" + std::to_string(cfg.latent_dim) + " hidden=" + std::to_string(cfg.hidden) +
                       " blocks=" + std::to_string(cfg.blocks));
    for (Index k = 0; k < cfg.blocks; ++k)
      blocks_.push_back(Block{LayerNorm<T>(LayerNormConfig{out_dim()}),
                              Mlp<T>(MlpConfig{out_dim(), cfg.hidden, out_dim(), cfg.activation, cfg.zero_init_output})});
  }

  // z_q [N, dq], z_c [N, dc] -> z [N, dq + dc]
  Matrix<T> forward(const Matrix<T>& z_q, const Matrix<T>& z_c, Context* ctx = nullptr) const {
    Matrix<T> x = detail::concat_columns<T>("ResidualMlpCoupling.forward", z_q, cfg_.token_dim, z_c, cfg_.latent_dim);
    if (ctx) ctx->blocks.assign(blocks_.size(), BlockContext{});
    for (size_t k = 0; k < blocks_.size(); ++k) {
      BlockContext* c = ctx ? &ctx->blocks[k] : nullptr;
      x += blocks_[k].mlp.forward(blocks_[k].norm.forward(x, c ? &c->norm : nullptr), c ? &c->mlp : nullptr);
    }
    return x;
  }

  CouplingGrads<T> backward(const Context& ctx, const Matrix<T>& dz) {
    require_shape("ResidualMlpCoupling.backward dz", dz.rows(), dz.cols(), -1, out_dim());
    if (ctx.blocks.size() != blocks_.size())
      throw ShapeError("ResidualMlpCoupling.backward: the context holds " + std::to_string(ctx.blocks.size()) +
                       " blocks, the network has " + std::to_string(blocks_.size()) +
                       " (was forward called with this context?)");
    Matrix<T> dx = dz;
    for (size_t k = blocks_.size(); k-- > 0;)
      dx += blocks_[k].norm.backward(ctx.blocks[k].norm, blocks_[k].mlp.backward(ctx.blocks[k].mlp, dx));
    return detail::split_columns<T>(dx, cfg_.token_dim, cfg_.latent_dim);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    for (size_t k = 0; k < blocks_.size(); ++k) {
      const std::string p = prefix + "blocks." + std::to_string(k) + ".";
      blocks_[k].norm.visit_parameters(f, p + "norm.");
      blocks_[k].mlp.visit_parameters(f, p + "mlp.");
    }
  }

  const Config& config() const { return cfg_; }
  Index token_dim() const { return cfg_.token_dim; }
  Index latent_dim() const { return cfg_.latent_dim; }
  Index out_dim() const { return cfg_.token_dim + cfg_.latent_dim; }
  std::vector<Block>& blocks() { return blocks_; }

 private:
  Config cfg_;
  std::vector<Block> blocks_;
};

}  // namespace fcm
