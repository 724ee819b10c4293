// The two conditional transformer blocks of the flow head (paper Figure 3; equations in docs/flow.md).
//
//   OrbitBlock: time and text enter separately. The combined condition c modulates every sub-block through
//     adaLN-Zero (9 chunks from c: shift/scale/gate for self-attention, cross-attention and MLP); the text
//     token memory enters through cross-attention; both attentions use QK RMSNorm.
//       h = x + g_sa * Drop(SelfAttn(mod(LN(x),  shift_sa,  scale_sa)))
//       h = h + g_ca * Drop(CrossAttn(mod(LN(h), shift_ca,  scale_ca), memory))
//       y = h + g_mlp * Drop(Mlp(mod(LN(h),      shift_mlp, scale_mlp)))
//   NovaBlock: one unified conditioned update. Plain pre-LN self-attention and MLP; the cross-attention's
//     LayerNorm is modulated by c (shift/scale) and its update is scaled by a learnable per-channel gate.
//       h = x + Drop(SelfAttn(LN_1(x)))
//       h = h + gate * Drop(CrossAttn(mod(LN(h), shift, scale), memory))
//       y = h + Drop(Mlp(LN_3(h)))
//
// Shapes: x [B*n, dim], c [B, dim] (one row per sample, broadcast over its n rows), memory [B*L, dim].
// Padding: attention mixes only valid rows (latent queries against valid text keys), everything else is
// row-wise, and padded output rows are set to exactly 0; so padded rows of x or memory never reach a valid
// output, and padded rows receive no gradient. Dropout is active only when an Rng is passed.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parallel.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/attention.hpp"
#include "fcm/nn/dropout.hpp"
#include "fcm/nn/mlp.hpp"
#include "fcm/nn/modulation.hpp"
#include "fcm/nn/norm.hpp"

#include <algorithm>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

// Both configs have the same fields so FlowTransformer can fill either; only the qk_norm default differs.
struct OrbitBlockConfig {
  Index dim = 512;
  Index heads = 8;
  Index mlp_hidden = 0;  // 0 = 4 * dim
  double dropout = 0.1;
  bool qk_norm = true;   // the Orbit block's stability device (paper E.4)
  double norm_eps = 1e-6;
};

struct NovaBlockConfig {
  Index dim = 512;
  Index heads = 8;
  Index mlp_hidden = 0;  // 0 = 4 * dim
  double dropout = 0.1;
  bool qk_norm = false;  // the paper gives QK normalisation to the Orbit block only
  double norm_eps = 1e-6;
};

namespace detail {

template <class Config>
Config validated_flow_block(const char* block, Config cfg) {
  const std::string who = std::string(block) + "Config";
  if (cfg.dim <= 0) throw ShapeError(who + ".dim must be positive, got " + std::to_string(cfg.dim));
  if (cfg.heads <= 0) throw ShapeError(who + ".heads must be positive, got " + std::to_string(cfg.heads));
  if (cfg.dim % cfg.heads != 0)
    throw ShapeError(who + ".heads: dim " + std::to_string(cfg.dim) + " is not a multiple of heads " +
                     std::to_string(cfg.heads));
  if (cfg.mlp_hidden < 0)
    throw ShapeError(who + ".mlp_hidden must be >= 0 (0 = 4*dim), got " + std::to_string(cfg.mlp_hidden));
  if (!(cfg.dropout >= 0.0 && cfg.dropout < 1.0))
    throw ShapeError(who + ".dropout must be in [0, 1), got " + std::to_string(cfg.dropout));
  if (!(cfg.norm_eps > 0.0)) throw ShapeError(who + ".norm_eps must be positive, got " + std::to_string(cfg.norm_eps));
  if (cfg.mlp_hidden == 0) cfg.mlp_hidden = 4 * cfg.dim;
  return cfg;
}

// x [B*n, dim] with pad, c [B, dim]
inline void check_flow_block_inputs(const std::string& what, Index rows, Index cols, const Padding& pad, Index c_rows,
                                    Index c_cols, Index dim) {
  require_shape(what + " x", rows, cols, -1, dim);
  pad.check_rows(what + " x", rows);
  require_shape(what + " c (one row per sample)", c_rows, c_cols, pad.batch, dim);
}

template <class T>
Matrix<T> maybe_dropout(const Dropout<T>& drop, Matrix<T> x, Rng* rng, typename Dropout<T>::Context* ctx) {
  if (rng && drop.p() > 0.0) return drop.forward(x, *rng, ctx);
  if (ctx) ctx->mask.resize(0, 0);  // backward is then the identity
  return x;
}

}  // namespace detail

// Buffers of one block evaluation on the sampling path (OrbitBlock::infer, NovaBlock::infer), reused by every
// block and every solver step so that an evaluation allocates nothing of its own. R = B*n rows.
template <class T>
struct FlowBlockWorkspace {
  Matrix<T> a;        // [R, d] a branch's input: (modulated) LayerNorm of the residual stream
  Matrix<T> q, k, v;  // [R, d] projections (k, v only for self-attention)
  Matrix<T> o;        // [R, d] the heads' outputs side by side
  Matrix<T> u;        // [R, d] a branch's output before its gate
  Matrix<T> hidden;   // [R, mlp_hidden]
  std::vector<Matrix<T>> scores;                         // per thread: one (sample, head) score block
  std::vector<Eigen::Matrix<T, Eigen::Dynamic, 1>> red;  // per thread: softmax row reductions

  void reserve(Index rows, Index dim, Index mlp_hidden, int threads) {
    for (Matrix<T>* m : {&a, &q, &k, &v, &o, &u}) m->resize(rows, dim);
    hidden.resize(rows, mlp_hidden);
    scores.resize(static_cast<size_t>(threads));
    red.resize(static_cast<size_t>(threads));
  }
};

// Packed copies of a block's latent-side Linear weights for the GEMM kernel (nn/linear.hpp PackedWeight),
// built once per sampling run by FlowTransformer::prepare_times; all empty = Eigen products.
template <class T>
struct FlowBlockPacked {
  PackedWeight<T> sa_q, sa_k, sa_v, sa_out, ca_q, ca_out, fc1, fc2;
};

namespace detail {

template <class T>
FlowBlockPacked<T> pack_block(const MultiHeadAttention<T>& sa, const MultiHeadAttention<T>& ca, const Mlp<T>& mlp) {
  return {sa.q_proj().pack(), sa.k_proj().pack(), sa.v_proj().pack(), sa.out_proj().pack(),
          ca.q_proj().pack(),  ca.out_proj().pack(), mlp.fc1().pack(),  mlp.fc2().pack()};
}

// f(c0, nc, thread) over [0, cols) in runs of 32 columns (the packed kernel's panel), one run per thread.
template <class F>
void split_columns(const ForkJoin& par, Index cols, F&& f) {
  constexpr Index kUnit = kPanelWidth;
  par.split((cols + kUnit - 1) / kUnit, [&](Index b, Index e, int thread) {
    const Index c0 = b * kUnit, c1 = std::min(e * kUnit, cols);
    f(c0, c1 - c0, thread);
  });
}

// a = mod(LN(h), shift, scale) row by row, shift/scale = columns [shift_col, +d) / [scale_col, +d) of rows
// m0 + b of `mod` (sample b); without `mod`, a = LN(h). Same arithmetic as modulate(norm.forward(h), ...).
template <class T>
void norm_modulate_rows(const ForkJoin& par, const LayerNorm<T>& norm, const Matrix<T>& h, Matrix<T>& a, Index time,
                        const Matrix<T>* mod, Index m0, Index shift_col, Index scale_col) {
  const Index d = h.cols();
  par.split(h.rows(), [&](Index r0, Index r1, int) {
    norm.forward_rows(h, a, r0, r1 - r0);
    if (!mod) return;
    for (Index r = r0; r < r1; ++r) {
      const Index b = m0 + r / time;
      a.row(r) = ((a.row(r).array() * (mod->row(b).segment(scale_col, d).array() + T(1))) +
                  mod->row(b).segment(shift_col, d).array())
                     .matrix();
    }
  });
}

// ws.o = the heads' attention outputs for queries ws.q (QK-normed here) against keys k / values v; rows
// without output (padded queries, samples without keys) exactly 0. k_to_norm: the k that still needs its
// QK-norm, head by head as it is used (self-attention), else nullptr. Query sample b uses key sample ks0 + b
// (a thread running samples ks0.. of the batch against the whole batch's cached K/V).
template <class T>
void attend_heads(const ForkJoin& par, const MultiHeadAttention<T>& attn, FlowBlockWorkspace<T>& ws,
                  const Padding& qpad, const Matrix<T>& k, const Matrix<T>& v, const Padding& kpad,
                  Matrix<T>* k_to_norm, Index ks0 = 0) {
  const Index heads = attn.config().heads, hd = attn.head_dim();
  par.split(qpad.batch * heads, [&](Index t0, Index t1, int thread) {
    auto& s = ws.scores[static_cast<size_t>(thread)];
    auto& red = ws.red[static_cast<size_t>(thread)];
    for (Index task = t0; task < t1; ++task) {
      const Index b = task / heads, h = task % heads, kb = ks0 + b;
      const Index lq = qpad.length(b), lk = kpad.length(kb);
      const Index live = lk == 0 ? 0 : lq;
      if (live > 0) {
        attn.q_head_norm(ws.q, b * qpad.time, lq, h);
        if (k_to_norm) attn.k_head_norm(*k_to_norm, kb * kpad.time, lk, h);
        attn.attend_head(ws.q, k, v, b * qpad.time, lq, kb * kpad.time, lk, h, ws.o, s, red);
      }
      if (live < qpad.time) ws.o.block(b * qpad.time + live, h * hd, qpad.time - live, hd).setZero();
    }
  });
}

// ws.u = out_proj(ws.o) with the silent rows zeroed, column run by column run; then epilogue(c0, nc) on the
// same columns by the same thread (the gated residual add), so the two need no second pass over memory.
template <class T, class Epilogue>
void project_out_into(const ForkJoin& par, const MultiHeadAttention<T>& attn, const PackedWeight<T>& w_out,
                      FlowBlockWorkspace<T>& ws, const Padding& qpad, const Padding& kpad, Epilogue&& epilogue,
                      Index ks0 = 0) {
  split_columns(par, ws.u.cols(), [&](Index c0, Index nc, int) {
    attn.out_proj().forward_columns(ws.o, w_out, ws.u, c0, nc);
    for (Index b = 0; b < qpad.batch; ++b) {
      const Index from = kpad.length(ks0 + b) == 0 ? 0 : qpad.length(b);
      if (from < qpad.time) ws.u.block(b * qpad.time + from, c0, qpad.time - from, nc).setZero();
    }
    epilogue(c0, nc);
  });
}

// u = SelfAttn(ws.a) then epilogue per column run.
template <class T, class Epilogue>
void self_attention_infer(const ForkJoin& par, const MultiHeadAttention<T>& attn, const FlowBlockPacked<T>& pk,
                          FlowBlockWorkspace<T>& ws, const Padding& pad, Epilogue&& epilogue) {
  split_columns(par, ws.a.cols(), [&](Index c0, Index nc, int) {
    attn.q_proj().forward_columns(ws.a, pk.sa_q, ws.q, c0, nc);
    attn.k_proj().forward_columns(ws.a, pk.sa_k, ws.k, c0, nc);
    attn.v_proj().forward_columns(ws.a, pk.sa_v, ws.v, c0, nc);
  });
  attend_heads(par, attn, ws, pad, ws.k, ws.v, pad, &ws.k);
  project_out_into(par, attn, pk.sa_out, ws, pad, pad, std::forward<Epilogue>(epilogue));
}

// u = CrossAttn(ws.a) against the cached text K/V, then epilogue per column run.
template <class T, class Epilogue>
void cross_attention_infer(const ForkJoin& par, const MultiHeadAttention<T>& attn, const FlowBlockPacked<T>& pk,
                           FlowBlockWorkspace<T>& ws, const Padding& pad,
                           const typename MultiHeadAttention<T>::KvCache& kv, Index ks0, Epilogue&& epilogue) {
  split_columns(par, ws.a.cols(), [&](Index c0, Index nc, int) {
    attn.q_proj().forward_columns(ws.a, pk.ca_q, ws.q, c0, nc);
  });
  attend_heads<T>(par, attn, ws, pad, kv.k, kv.v, kv.kpad, nullptr, ks0);
  project_out_into(par, attn, pk.ca_out, ws, pad, kv.kpad, std::forward<Epilogue>(epilogue), ks0);
}

// u = Mlp(ws.a), GELU applied by the thread that computed each hidden column run; then epilogue.
template <class T, class Epilogue>
void mlp_infer(const ForkJoin& par, const Mlp<T>& mlp, const FlowBlockPacked<T>& pk, FlowBlockWorkspace<T>& ws,
               Epilogue&& epilogue) {
  split_columns(par, ws.hidden.cols(), [&](Index c0, Index nc, int) {
    mlp.fc1().forward_columns(ws.a, pk.fc1, ws.hidden, c0, nc);
    mlp.activation().forward_inplace(ws.hidden.middleCols(c0, nc));
  });
  split_columns(par, ws.u.cols(), [&](Index c0, Index nc, int) {
    mlp.fc2().forward_columns(ws.hidden, pk.fc2, ws.u, c0, nc);
    epilogue(c0, nc);
  });
}

// h[:, c0 .. c0+nc) += g_b * u (g = columns [gate_col + c0, +nc) of row m0 + b of mod), sample by sample.
template <class T>
void add_gated(Matrix<T>& h, const Matrix<T>& u, Index time, const Matrix<T>& mod, Index m0, Index gate_col, Index c0,
               Index nc) {
  for (Index b = 0; b * time < h.rows(); ++b)
    h.block(b * time, c0, time, nc).array() +=
        u.block(b * time, c0, time, nc).array().rowwise() * mod.row(m0 + b).segment(gate_col + c0, nc).array();
}

}  // namespace detail

// ---------------------------------------------------------------------------------------------------------

template <class T>
class OrbitBlock {
 public:
  using Scalar = T;
  using Config = OrbitBlockConfig;
  using Attention = MultiHeadAttention<T>;
  using KvCache = typename Attention::KvCache;

  // One adaLN-modulated, gated residual branch.
  struct BranchContext {
    typename LayerNorm<T>::Context norm;
    ModulateContext<T> mod;
    typename Dropout<T>::Context drop;
    GateContext<T> gate;
  };
  struct Context {
    Padding pad;
    typename AdaLnModulation<T>::Context adaln;
    BranchContext sa, ca, ff;
    typename Attention::Context self_attn, cross_attn;
    typename Mlp<T>::Context mlp;
  };
  struct InputGrads {
    Matrix<T> dx;       // [B*n, dim]
    Matrix<T> dc;       // [B, dim]
    Matrix<T> dmemory;  // [B*L, dim]
  };

  OrbitBlock() = default;
  explicit OrbitBlock(const OrbitBlockConfig& cfg)
      : cfg_(detail::validated_flow_block("OrbitBlock", cfg)),
        adaln_(AdaLnModulationConfig{cfg_.dim, cfg_.dim, 9}),
        norm_(LayerNormConfig{cfg_.dim, false, cfg_.norm_eps}),
        self_attn_(AttentionConfig{cfg_.dim, cfg_.heads, 0, cfg_.qk_norm}),
        cross_attn_(AttentionConfig{cfg_.dim, cfg_.heads, 0, cfg_.qk_norm}),
        mlp_(MlpConfig{cfg_.dim, cfg_.mlp_hidden, cfg_.dim}),
        drop_(cfg_.dropout) {}

  // x [B*n, dim], c [B, dim], memory [B*L, dim] -> [B*n, dim], padded rows 0.
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, const Matrix<T>& memory,
                    const Padding& text_pad, Rng* rng = nullptr, Context* ctx = nullptr) const {
    detail::check_flow_block_inputs("OrbitBlock.forward", x.rows(), x.cols(), pad, c.rows(), c.cols(), cfg_.dim);
    return run(x, pad, c, rng, ctx, [&](const Matrix<T>& q, typename Attention::Context* actx) {
      return cross_attn_.forward(q, pad, memory, text_pad, actx);
    });
  }

  // The text memory's cross-attention keys and values, once per text batch.
  KvCache precompute_kv(const Matrix<T>& memory, const Padding& text_pad) const {
    return cross_attn_.precompute_kv(memory, text_pad);
  }

  // Inference: equals forward(x, pad, c, memory, kv.kpad) without dropout, using the cached K/V.
  Matrix<T> forward_cached(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, const KvCache& kv) const {
    detail::check_flow_block_inputs("OrbitBlock.forward_cached", x.rows(), x.cols(), pad, c.rows(), c.cols(), cfg_.dim);
    return run(x, pad, c, nullptr, nullptr, [&](const Matrix<T>& q, typename Attention::Context*) {
      return cross_attn_.forward_cached(q, pad, kv);
    });
  }

  // c [B, dim] -> the adaLN output [B, 9*dim] that infer() takes (rows of any batch of conditions).
  Matrix<T> modulation(const Matrix<T>& c) const { return adaln_.forward(c); }
  void modulation_into(const Matrix<T>& silu_c, Matrix<T>& out) const { adaln_.forward_activated_into(silu_c, out); }
  Index modulation_width() const { return adaln_.out_width(); }

  // Packed copies of the latent-side weights for infer() (valid until the weights change).
  FlowBlockPacked<T> pack_weights() const { return detail::pack_block(self_attn_, cross_attn_, mlp_); }

  // The sampling path: h [B*n, dim] <- forward_cached(h, pad, c, kv), where rows m0 .. m0+B-1 of `mod` are
  // modulation(c). Writes only into h and ws; the work of each step is split between par's threads.
  // packed: pack_weights() of the current weights, or nullptr for Eigen's products. kv_sample0: h's samples
  // are samples kv_sample0.. of kv's batch (a thread's share of the batch).
  void infer(Matrix<T>& h, const Padding& pad, const Matrix<T>& mod, Index m0, const KvCache& kv,
             FlowBlockWorkspace<T>& ws, const ForkJoin& par, const FlowBlockPacked<T>* packed = nullptr,
             Index kv_sample0 = 0) const {
    static const FlowBlockPacked<T> none{};
    const FlowBlockPacked<T>& pk = packed ? *packed : none;
    const Index d = cfg_.dim, time = pad.time;
    auto gated = [&](Index i) {
      return [&, i](Index c0, Index nc) { detail::add_gated(h, ws.u, time, mod, m0, (3 * i + 2) * d, c0, nc); };
    };
    detail::norm_modulate_rows(par, norm_, h, ws.a, time, &mod, m0, 0, d);
    detail::self_attention_infer(par, self_attn_, pk, ws, pad, gated(0));
    detail::norm_modulate_rows(par, norm_, h, ws.a, time, &mod, m0, 3 * d, 4 * d);
    detail::cross_attention_infer(par, cross_attn_, pk, ws, pad, kv, kv_sample0, gated(1));
    detail::norm_modulate_rows(par, norm_, h, ws.a, time, &mod, m0, 6 * d, 7 * d);
    detail::mlp_infer(par, mlp_, pk, ws, gated(2));
    zero_padding(h, pad);
  }

  // dy [B*n, dim] -> {dx, dc, dmemory}; accumulates the parameter gradients.
  InputGrads backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("OrbitBlock.backward gradient", dy.rows(), dy.cols(), ctx.pad.rows(), cfg_.dim);
    InputGrads r;
    Matrix<T> dh = dy;
    zero_padding(dh, ctx.pad);  // padded outputs are constant 0
    Matrix<T> dmod;             // [B, 9*dim]
    branch_backward(dh, dmod, 2, ctx.ff, [&](const Matrix<T>& g) { return mlp_.backward(ctx.mlp, g); });
    branch_backward(dh, dmod, 1, ctx.ca, [&](const Matrix<T>& g) {
      auto a = cross_attn_.backward(ctx.cross_attn, g);
      r.dmemory = std::move(a.dmemory);
      return std::move(a.dx);
    });
    branch_backward(dh, dmod, 0, ctx.sa, [&](const Matrix<T>& g) { return self_attn_.backward(ctx.self_attn, g).dx; });
    r.dc = adaln_.backward(ctx.adaln, dmod);
    r.dx = std::move(dh);
    return r;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    adaln_.visit_parameters(f, prefix + "adaln.");
    self_attn_.visit_parameters(f, prefix + "self_attn.");
    cross_attn_.visit_parameters(f, prefix + "cross_attn.");
    mlp_.visit_parameters(f, prefix + "mlp.");
  }

  const OrbitBlockConfig& config() const { return cfg_; }  // mlp_hidden resolved (never 0)
  AdaLnModulation<T>& adaln() { return adaln_; }
  Attention& self_attn() { return self_attn_; }
  Attention& cross_attn() { return cross_attn_; }
  Mlp<T>& mlp() { return mlp_; }

 private:
  // Chunk 3*i + {0, 1, 2} = shift, scale, gate of branch i (0 self-attention, 1 cross-attention, 2 MLP).
  template <class Cross>
  Matrix<T> run(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, Rng* rng, Context* ctx,
                Cross&& cross) const {
    if (ctx) ctx->pad = pad;
    const Matrix<T> mod = adaln_.forward(c, ctx ? &ctx->adaln : nullptr);
    Matrix<T> h = x;
    add_branch(h, pad.time, mod, 0, rng, ctx ? &ctx->sa : nullptr,
               [&](const Matrix<T>& a) { return self_attn_.forward_self(a, pad, ctx ? &ctx->self_attn : nullptr); });
    add_branch(h, pad.time, mod, 1, rng, ctx ? &ctx->ca : nullptr,
               [&](const Matrix<T>& a) { return cross(a, ctx ? &ctx->cross_attn : nullptr); });
    add_branch(h, pad.time, mod, 2, rng, ctx ? &ctx->ff : nullptr,
               [&](const Matrix<T>& a) { return mlp_.forward(a, ctx ? &ctx->mlp : nullptr); });
    zero_padding(h, pad);
    return h;
  }

  // h += gate_i * Drop(f(modulate(LN(h), shift_i, scale_i)))
  template <class F>
  void add_branch(Matrix<T>& h, Index time, const Matrix<T>& mod, Index i, Rng* rng, BranchContext* bc, F&& f) const {
    const Matrix<T> a = modulate(norm_.forward(h, bc ? &bc->norm : nullptr), adaln_.chunk(mod, 3 * i),
                                 adaln_.chunk(mod, 3 * i + 1), time, bc ? &bc->mod : nullptr);
    const Matrix<T> u = detail::maybe_dropout(drop_, f(a), rng, bc ? &bc->drop : nullptr);
    h += fcm::gate(u, adaln_.chunk(mod, 3 * i + 2), time, bc ? &bc->gate : nullptr);
  }

  // dh: gradient of the branch's output (the residual stream after it); adds the path through the branch.
  template <class F>
  void branch_backward(Matrix<T>& dh, Matrix<T>& dmod, Index i, const BranchContext& bc, F&& f_backward) {
    const GateGrads<T> g = gate_backward(bc.gate, dh);
    adaln_.add_chunk_grad(dmod, 3 * i + 2, g.dg);
    const Matrix<T> da = f_backward(drop_.backward(bc.drop, g.dy));
    const ModulateGrads<T> m = modulate_backward(bc.mod, da);
    adaln_.add_chunk_grad(dmod, 3 * i, m.dshift);
    adaln_.add_chunk_grad(dmod, 3 * i + 1, m.dscale);
    dh += norm_.backward(bc.norm, m.dx);
  }

  OrbitBlockConfig cfg_;
  AdaLnModulation<T> adaln_;
  LayerNorm<T> norm_;  // without affine parameters (adaLN supplies them), so one instance serves all branches
  Attention self_attn_, cross_attn_;
  Mlp<T> mlp_;
  Dropout<T> drop_;
};

// ---------------------------------------------------------------------------------------------------------

template <class T>
class NovaBlock {
 public:
  using Scalar = T;
  using Config = NovaBlockConfig;
  using Attention = MultiHeadAttention<T>;
  using KvCache = typename Attention::KvCache;

  struct Context {
    Padding pad;
    typename LayerNorm<T>::Context norm1, norm2, norm3;
    typename Attention::Context self_attn, cross_attn;
    typename Mlp<T>::Context mlp;
    typename Dropout<T>::Context drop_sa, drop_ca, drop_ff;
    typename AdaLnModulation<T>::Context adaln;
    ModulateContext<T> mod;
    Matrix<T> update;  // [B*n, dim] the cross-attention update before the gate (dgate needs it)
  };
  struct InputGrads {
    Matrix<T> dx;       // [B*n, dim]
    Matrix<T> dc;       // [B, dim]
    Matrix<T> dmemory;  // [B*L, dim]
  };

  NovaBlock() = default;
  explicit NovaBlock(const NovaBlockConfig& cfg)
      : cfg_(detail::validated_flow_block("NovaBlock", cfg)),
        norm1_(LayerNormConfig{cfg_.dim, true, cfg_.norm_eps}),
        self_attn_(AttentionConfig{cfg_.dim, cfg_.heads, 0, cfg_.qk_norm}),
        adaln_(AdaLnModulationConfig{cfg_.dim, cfg_.dim, 2}),
        norm2_(LayerNormConfig{cfg_.dim, false, cfg_.norm_eps}),
        cross_attn_(AttentionConfig{cfg_.dim, cfg_.heads, 0, cfg_.qk_norm}),
        gate_("gate", {cfg_.dim}, Init::zeros()),
        norm3_(LayerNormConfig{cfg_.dim, true, cfg_.norm_eps}),
        mlp_(MlpConfig{cfg_.dim, cfg_.mlp_hidden, cfg_.dim}),
        drop_(cfg_.dropout) {}

  // x [B*n, dim], c [B, dim], memory [B*L, dim] -> [B*n, dim], padded rows 0.
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, const Matrix<T>& memory,
                    const Padding& text_pad, Rng* rng = nullptr, Context* ctx = nullptr) const {
    detail::check_flow_block_inputs("NovaBlock.forward", x.rows(), x.cols(), pad, c.rows(), c.cols(), cfg_.dim);
    return run(x, pad, c, rng, ctx, [&](const Matrix<T>& q, typename Attention::Context* actx) {
      return cross_attn_.forward(q, pad, memory, text_pad, actx);
    });
  }

  KvCache precompute_kv(const Matrix<T>& memory, const Padding& text_pad) const {
    return cross_attn_.precompute_kv(memory, text_pad);
  }

  // Inference: equals forward(x, pad, c, memory, kv.kpad) without dropout, using the cached K/V.
  Matrix<T> forward_cached(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, const KvCache& kv) const {
    detail::check_flow_block_inputs("NovaBlock.forward_cached", x.rows(), x.cols(), pad, c.rows(), c.cols(), cfg_.dim);
    return run(x, pad, c, nullptr, nullptr, [&](const Matrix<T>& q, typename Attention::Context*) {
      return cross_attn_.forward_cached(q, pad, kv);
    });
  }

  // c [B, dim] -> the adaLN output [B, 2*dim] that infer() takes (rows of any batch of conditions).
  Matrix<T> modulation(const Matrix<T>& c) const { return adaln_.forward(c); }
  void modulation_into(const Matrix<T>& silu_c, Matrix<T>& out) const { adaln_.forward_activated_into(silu_c, out); }
  Index modulation_width() const { return adaln_.out_width(); }

  // Packed copies of the latent-side weights for infer() (valid until the weights change).
  FlowBlockPacked<T> pack_weights() const { return detail::pack_block(self_attn_, cross_attn_, mlp_); }

  // The sampling path: h [B*n, dim] <- forward_cached(h, pad, c, kv), where rows m0 .. m0+B-1 of `mod` are
  // modulation(c). Writes only into h and ws; the work of each step is split between par's threads.
  void infer(Matrix<T>& h, const Padding& pad, const Matrix<T>& mod, Index m0, const KvCache& kv,
             FlowBlockWorkspace<T>& ws, const ForkJoin& par, const FlowBlockPacked<T>* packed = nullptr,
             Index kv_sample0 = 0) const {
    static const FlowBlockPacked<T> none{};
    const FlowBlockPacked<T>& pk = packed ? *packed : none;
    const Index d = cfg_.dim, time = pad.time;
    detail::norm_modulate_rows<T>(par, norm1_, h, ws.a, time, nullptr, 0, 0, 0);
    detail::self_attention_infer(par, self_attn_, pk, ws, pad, [&](Index c0, Index nc) {
      h.middleCols(c0, nc) += ws.u.middleCols(c0, nc);
    });
    detail::norm_modulate_rows(par, norm2_, h, ws.a, time, &mod, m0, 0, d);
    detail::cross_attention_infer(par, cross_attn_, pk, ws, pad, kv, kv_sample0, [&](Index c0, Index nc) {
      h.middleCols(c0, nc).array() +=
          ws.u.middleCols(c0, nc).array().rowwise() * gate_.value.row(0).segment(c0, nc).array();
    });
    detail::norm_modulate_rows<T>(par, norm3_, h, ws.a, time, nullptr, 0, 0, 0);
    detail::mlp_infer(par, mlp_, pk, ws, [&](Index c0, Index nc) { h.middleCols(c0, nc) += ws.u.middleCols(c0, nc); });
    zero_padding(h, pad);
  }

  // dy [B*n, dim] -> {dx, dc, dmemory}; accumulates the parameter gradients.
  InputGrads backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("NovaBlock.backward gradient", dy.rows(), dy.cols(), ctx.pad.rows(), cfg_.dim);
    InputGrads r;
    Matrix<T> dh = dy;
    zero_padding(dh, ctx.pad);
    dh += norm3_.backward(ctx.norm3, mlp_.backward(ctx.mlp, drop_.backward(ctx.drop_ff, dh)));

    gate_.grad.row(0) += (dh.array() * ctx.update.array()).colwise().sum().matrix();
    Matrix<T> du = (dh.array().rowwise() * gate_.value.row(0).array()).matrix();
    auto a = cross_attn_.backward(ctx.cross_attn, drop_.backward(ctx.drop_ca, du));
    r.dmemory = std::move(a.dmemory);
    const ModulateGrads<T> m = modulate_backward(ctx.mod, a.dx);
    Matrix<T> dmod;
    adaln_.add_chunk_grad(dmod, 0, m.dshift);
    adaln_.add_chunk_grad(dmod, 1, m.dscale);
    r.dc = adaln_.backward(ctx.adaln, dmod);
    dh += norm2_.backward(ctx.norm2, m.dx);

    dh += norm1_.backward(ctx.norm1, self_attn_.backward(ctx.self_attn, drop_.backward(ctx.drop_sa, dh)).dx);
    r.dx = std::move(dh);
    return r;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    norm1_.visit_parameters(f, prefix + "norm1.");
    self_attn_.visit_parameters(f, prefix + "self_attn.");
    adaln_.visit_parameters(f, prefix + "adaln.");
    cross_attn_.visit_parameters(f, prefix + "cross_attn.");
    f(prefix + gate_.name, gate_);
    norm3_.visit_parameters(f, prefix + "norm3.");
    mlp_.visit_parameters(f, prefix + "mlp.");
  }

  const NovaBlockConfig& config() const { return cfg_; }  // mlp_hidden resolved (never 0)
  AdaLnModulation<T>& adaln() { return adaln_; }
  Attention& self_attn() { return self_attn_; }
  Attention& cross_attn() { return cross_attn_; }
  Parameter<T>& gate() { return gate_; }
  Mlp<T>& mlp() { return mlp_; }

 private:
  template <class Cross>
  Matrix<T> run(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, Rng* rng, Context* ctx,
                Cross&& cross) const {
    const Index time = pad.time;
    if (ctx) ctx->pad = pad;
    Matrix<T> h = x;
    h += detail::maybe_dropout(
        drop_, self_attn_.forward_self(norm1_.forward(h, ctx ? &ctx->norm1 : nullptr), pad, ctx ? &ctx->self_attn : nullptr),
        rng, ctx ? &ctx->drop_sa : nullptr);

    const Matrix<T> mod = adaln_.forward(c, ctx ? &ctx->adaln : nullptr);
    const Matrix<T> q = modulate(norm2_.forward(h, ctx ? &ctx->norm2 : nullptr), adaln_.chunk(mod, 0),
                                 adaln_.chunk(mod, 1), time, ctx ? &ctx->mod : nullptr);
    Matrix<T> u = detail::maybe_dropout(drop_, cross(q, ctx ? &ctx->cross_attn : nullptr), rng,
                                        ctx ? &ctx->drop_ca : nullptr);
    h.array() += u.array().rowwise() * gate_.value.row(0).array();
    if (ctx) ctx->update = std::move(u);

    h += detail::maybe_dropout(drop_, mlp_.forward(norm3_.forward(h, ctx ? &ctx->norm3 : nullptr), ctx ? &ctx->mlp : nullptr),
                               rng, ctx ? &ctx->drop_ff : nullptr);
    zero_padding(h, pad);
    return h;
  }

  NovaBlockConfig cfg_;
  LayerNorm<T> norm1_;
  Attention self_attn_;
  AdaLnModulation<T> adaln_;
  LayerNorm<T> norm2_;
  Attention cross_attn_;
  Parameter<T> gate_;  // [dim], zero: the block starts as an unconditioned pre-LN transformer layer
  LayerNorm<T> norm3_;
  Mlp<T> mlp_;
  Dropout<T> drop_;
};

}  // namespace fcm
