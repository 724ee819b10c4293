// The two conditional transformer blocks of the flow head (paper Figure 3; equations in docs/flow.md).
//
// Both are three residual branches (self-attention, cross-attention to the text memory, MLP), each reading a
// LayerNorm of the residual stream; FlowBlockBase holds what they share, and each block only where c enters:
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
#include "fcm/core/cpu.hpp"
#include "fcm/core/parallel.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/core/vector_kernels.hpp"
#include "fcm/nn/attention.hpp"
#include "fcm/nn/dropout.hpp"
#include "fcm/nn/mlp.hpp"
#include "fcm/nn/modulation.hpp"
#include "fcm/nn/norm.hpp"

#include <algorithm>
#include <cmath>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

// Both blocks' configs have the same fields, so FlowTransformer can fill either; only the qk_norm default differs.
template <bool QkNormByDefault>
struct FlowBlockConfig {
  Index dim = 512;
  Index heads = 8;
  Index mlp_hidden = 0;  // 0 = 4 * dim
  double dropout = 0.1;
  bool qk_norm = QkNormByDefault;
  double norm_eps = 1e-6;
};
using OrbitBlockConfig = FlowBlockConfig<true>;   // QK-norm: the Orbit block's stability device (paper E.4)
using NovaBlockConfig = FlowBlockConfig<false>;   // the paper gives QK normalisation to the Orbit block only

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

template <class T>
Matrix<T> maybe_dropout(const Dropout<T>& drop, Matrix<T> x, Rng* rng, typename Dropout<T>::Context* ctx) {
  if (rng && drop.p() > 0.0) return drop.forward(x, *rng, ctx);
  if (ctx) ctx->mask.resize(0, 0);  // backward is then the identity
  return x;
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
  // The kernel family the attention heads and the GELU run with too (core/vector_kernels.hpp; eigen: Eigen's).
  GemmKernel kernel = GemmKernel::eigen;
};

// One block evaluation on the sampling path and what all its branches read: the residual stream h, rows m0..
// of the adaLN outputs `mod` (sample b of h uses row m0 + b), the text K/V (h's samples are samples
// kv_sample0.. of kv's batch: a thread's share of the batch), the workspace, the threads and the packed weights.
// A branch is input() into ws.a, then one sub-layer into ws.u, whose epilogue(c0, nc) adds the columns
// [c0, c0+nc) of ws.u into h on the thread that computed them, so the add needs no second pass over memory.
template <class T>
struct FlowBlockPass {
  using Attention = MultiHeadAttention<T>;

  Matrix<T>& h;
  const Padding& pad;
  const Matrix<T>& mod;
  Index m0;
  const typename Attention::KvCache& kv;
  Index kv_sample0;
  FlowBlockWorkspace<T>& ws;
  const ForkJoin& par;
  const FlowBlockPacked<T>& pk;

  // ws.a = LN(h), or mod(LN(h), shift, scale) with shift/scale = the adaLN chunks shift_chunk/scale_chunk.
  void input(const LayerNorm<T>& norm) const {
    detail::norm_modulate_rows<T>(par, norm, h, ws.a, pad.time, nullptr, 0, 0, 0);
  }
  void input(const LayerNorm<T>& norm, Index shift_chunk, Index scale_chunk) const {
    detail::norm_modulate_rows(par, norm, h, ws.a, pad.time, &mod, m0, shift_chunk * h.cols(), scale_chunk * h.cols());
  }

  // ws.u = SelfAttn(ws.a), then epilogue per column run.
  template <class Epilogue>
  void self_attention(const Attention& attn, Epilogue&& epilogue) const {
    detail::split_columns(par, ws.a.cols(), [&](Index c0, Index nc, int) {
      attn.q_proj().forward_columns(ws.a, pk.sa_q, ws.q, c0, nc);
      attn.k_proj().forward_columns(ws.a, pk.sa_k, ws.k, c0, nc);
      attn.v_proj().forward_columns(ws.a, pk.sa_v, ws.v, c0, nc);
    });
    attend(attn, ws.k, ws.v, pad, &ws.k, 0);
    project_out(attn, pk.sa_out, pad, 0, epilogue);
  }

  // ws.u = CrossAttn(ws.a) against the cached text K/V, then epilogue per column run.
  template <class Epilogue>
  void cross_attention(const Attention& attn, Epilogue&& epilogue) const {
    detail::split_columns(par, ws.a.cols(), [&](Index c0, Index nc, int) {
      attn.q_proj().forward_columns(ws.a, pk.ca_q, ws.q, c0, nc);
    });
    attend(attn, kv.k, kv.v, kv.kpad, nullptr, kv_sample0);
    project_out(attn, pk.ca_out, kv.kpad, kv_sample0, epilogue);
  }

  // ws.u = Mlp(ws.a), GELU applied by the thread that computed each hidden column run; then epilogue.
  template <class Epilogue>
  void mlp(const Mlp<T>& mlp, Epilogue&& epilogue) const {
    detail::split_columns(par, ws.hidden.cols(), [&](Index c0, Index nc, int) {
      mlp.fc1().forward_columns(ws.a, pk.fc1, ws.hidden, c0, nc);
      if constexpr (std::is_same_v<T, float>) {
        if (mlp.activation().form() == GeluForm::Tanh &&
            detail::gelu_tanh_rows(pk.kernel, ws.hidden.data() + c0, ws.hidden.rows(), nc, ws.hidden.cols()))
          return;
      }
      mlp.activation().forward_inplace(ws.hidden.middleCols(c0, nc));
    });
    detail::split_columns(par, ws.u.cols(), [&](Index c0, Index nc, int) {
      mlp.fc2().forward_columns(ws.hidden, pk.fc2, ws.u, c0, nc);
      epilogue(c0, nc);
    });
  }

  // The epilogues: h += u; h += gate * u with one learned gate row [1, d]; h += g_b * u with g_b the adaLN
  // chunk gate_chunk of sample b.
  auto add() const { return [this](Index c0, Index nc) { h.middleCols(c0, nc) += ws.u.middleCols(c0, nc); }; }
  auto add_gated(const Matrix<T>& gate) const {
    return [this, &gate](Index c0, Index nc) {
      h.middleCols(c0, nc).array() += ws.u.middleCols(c0, nc).array().rowwise() * gate.row(0).segment(c0, nc).array();
    };
  }
  auto add_gated_by_chunk(Index gate_chunk) const {
    return [this, gate_col = gate_chunk * h.cols()](Index c0, Index nc) {
      const Index time = pad.time;
      for (Index b = 0; b * time < h.rows(); ++b)
        h.block(b * time, c0, time, nc).array() +=
            ws.u.block(b * time, c0, time, nc).array().rowwise() * mod.row(m0 + b).segment(gate_col + c0, nc).array();
    };
  }

  // ws.o = the heads' attention outputs for queries ws.q (QK-normed here) against keys k / values v; rows
  // without output (padded queries, samples without keys) exactly 0. k_to_norm: the k that still needs its
  // QK-norm, head by head as it is used (self-attention), else nullptr. Query sample b uses key sample ks0 + b.
  void attend(const Attention& attn, const Matrix<T>& k, const Matrix<T>& v, const Padding& kpad, Matrix<T>* k_to_norm,
              Index ks0) const {
    const Index heads = attn.config().heads, hd = attn.head_dim();
    par.split(pad.batch * heads, [&](Index t0, Index t1, int thread) {
      auto& s = ws.scores[static_cast<size_t>(thread)];
      auto& red = ws.red[static_cast<size_t>(thread)];
      for (Index task = t0; task < t1; ++task) {
        const Index b = task / heads, hh = task % heads, kb = ks0 + b;
        const Index lq = pad.length(b), lk = kpad.length(kb);
        const Index live = lk == 0 ? 0 : lq;
        if (live > 0) {
          attn.q_head_norm(ws.q, b * pad.time, lq, hh);
          if (k_to_norm) attn.k_head_norm(*k_to_norm, kb * kpad.time, lk, hh);
          bool done = false;
          if constexpr (std::is_same_v<T, float>)
            done = detail::attend_head_kernel(pk.kernel, ws.q.data(), ws.q.cols(), b * pad.time, lq, k.data(), k.cols(),
                                              v.data(), v.cols(), kb * kpad.time, lk, hh * hd, hd,
                                              1.0f / std::sqrt(static_cast<float>(hd)), ws.o.data(), ws.o.cols());
          if (!done) attn.attend_head(ws.q, k, v, b * pad.time, lq, kb * kpad.time, lk, hh, ws.o, s, red);
        }
        if (live < pad.time) ws.o.block(b * pad.time + live, hh * hd, pad.time - live, hd).setZero();
      }
    });
  }

  // ws.u = out_proj(ws.o) with the silent rows zeroed, column run by column run, then epilogue on the same run.
  template <class Epilogue>
  void project_out(const Attention& attn, const PackedWeight<T>& w_out, const Padding& kpad, Index ks0,
                   Epilogue&& epilogue) const {
    detail::split_columns(par, ws.u.cols(), [&](Index c0, Index nc, int) {
      attn.out_proj().forward_columns(ws.o, w_out, ws.u, c0, nc);
      for (Index b = 0; b < pad.batch; ++b) {
        const Index from = kpad.length(ks0 + b) == 0 ? 0 : pad.length(b);
        if (from < pad.time) ws.u.block(b * pad.time + from, c0, pad.time - from, nc).setZero();
      }
      epilogue(c0, nc);
    });
  }
};

// What a training forward keeps for backward in both blocks; each block's Context adds its own parts.
template <class T>
struct FlowBlockContext {
  Padding pad;
  typename AdaLnModulation<T>::Context adaln;
  typename MultiHeadAttention<T>::Context self_attn, cross_attn;
  typename Mlp<T>::Context mlp;
};

// The layers and the interface both blocks share (CRTP). Block supplies kName, its own layers, and
//   branches(h, pad, c, rng, ctx, cross)   h <- the block's branches of h (training / evaluation), where
//                                          cross(q, attention_ctx) is the cross-attention to the text
//   backward_branches(ctx, grads)          grads.dx: from the output's gradient to the input's; fills dc, dmemory
//   infer_branches(const FlowBlockPass&)   the same branches on the sampling path
//   visit_parameters(f, prefix)            (the order and names of checkpoints)
// adaln_ has Block's number of chunks (columns [i*d, +d) of its output are chunk i).
template <class Block, class T, class Cfg, class Ctx>
class FlowBlockBase {
 public:
  using Scalar = T;
  using Config = Cfg;
  using Context = Ctx;
  using Attention = MultiHeadAttention<T>;
  using KvCache = typename Attention::KvCache;

  struct InputGrads {
    Matrix<T> dx;       // [B*n, dim]
    Matrix<T> dc;       // [B, dim]
    Matrix<T> dmemory;  // [B*L, dim]
  };

  // x [B*n, dim], c [B, dim], memory [B*L, dim] -> [B*n, dim], padded rows 0.
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, const Matrix<T>& memory,
                    const Padding& text_pad, Rng* rng = nullptr, Context* ctx = nullptr) const {
    check_inputs(".forward", x, pad, c);
    if (ctx) ctx->pad = pad;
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
    check_inputs(".forward_cached", x, pad, c);
    return run(x, pad, c, nullptr, nullptr, [&](const Matrix<T>& q, typename Attention::Context*) {
      return cross_attn_.forward_cached(q, pad, kv);
    });
  }

  // c [B, dim] -> the adaLN output [B, chunks*dim] that infer() takes (rows of any batch of conditions).
  Matrix<T> modulation(const Matrix<T>& c) const { return adaln_.forward(c); }
  void modulation_into(const Matrix<T>& silu_c, Matrix<T>& out) const { adaln_.forward_activated_into(silu_c, out); }
  Index modulation_width() const { return adaln_.out_width(); }

  // Packed copies of the latent-side weights for infer() (valid until the weights change).
  FlowBlockPacked<T> pack_weights(GemmKernel k = gemm_kernel()) const {
    const Attention &sa = self_attn_, &ca = cross_attn_;
    FlowBlockPacked<T> p{sa.q_proj().pack(k), sa.k_proj().pack(k), sa.v_proj().pack(k), sa.out_proj().pack(k),
                         ca.q_proj().pack(k), ca.out_proj().pack(k), mlp_.fc1().pack(k),  mlp_.fc2().pack(k)};
    p.kernel = std::is_same_v<T, float> ? k : GemmKernel::eigen;
    return p;
  }

  // The sampling path: h [B*n, dim] <- forward_cached(h, pad, c, kv), where rows m0 .. m0+B-1 of `mod` are
  // modulation(c). Writes only into h and ws; the work of each step is split between par's threads.
  // packed: pack_weights() of the current weights, or nullptr for Eigen's products. kv_sample0: h's samples
  // are samples kv_sample0.. of kv's batch (a thread's share of the batch).
  void infer(Matrix<T>& h, const Padding& pad, const Matrix<T>& mod, Index m0, const KvCache& kv,
             FlowBlockWorkspace<T>& ws, const ForkJoin& par, const FlowBlockPacked<T>* packed = nullptr,
             Index kv_sample0 = 0) const {
    static const FlowBlockPacked<T> none{};
    block().infer_branches(FlowBlockPass<T>{h, pad, mod, m0, kv, kv_sample0, ws, par, packed ? *packed : none});
    zero_padding(h, pad);
  }

  // dy [B*n, dim] -> {dx, dc, dmemory}; accumulates the parameter gradients.
  InputGrads backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape(std::string(Block::kName) + ".backward gradient", dy.rows(), dy.cols(), ctx.pad.rows(), cfg_.dim);
    InputGrads r;
    r.dx = dy;
    zero_padding(r.dx, ctx.pad);  // padded outputs are constant 0
    static_cast<Block&>(*this).backward_branches(ctx, r);
    return r;
  }

  const Config& config() const { return cfg_; }  // mlp_hidden resolved (never 0)
  AdaLnModulation<T>& adaln() { return adaln_; }
  Attention& self_attn() { return self_attn_; }
  Attention& cross_attn() { return cross_attn_; }
  Mlp<T>& mlp() { return mlp_; }

 protected:
  FlowBlockBase() = default;
  FlowBlockBase(const Config& cfg, Index adaln_chunks)
      : cfg_(detail::validated_flow_block(Block::kName, cfg)),
        adaln_(AdaLnModulationConfig{cfg_.dim, cfg_.dim, adaln_chunks}),
        self_attn_(AttentionConfig{cfg_.dim, cfg_.heads, 0, cfg_.qk_norm}),
        cross_attn_(AttentionConfig{cfg_.dim, cfg_.heads, 0, cfg_.qk_norm}),
        mlp_(MlpConfig{cfg_.dim, cfg_.mlp_hidden, cfg_.dim}),
        drop_(cfg_.dropout) {}

  Config cfg_;
  AdaLnModulation<T> adaln_;
  Attention self_attn_, cross_attn_;
  Mlp<T> mlp_;
  Dropout<T> drop_;

 private:
  const Block& block() const { return static_cast<const Block&>(*this); }

  // x [B*n, dim] with pad, c [B, dim]
  void check_inputs(const char* method, const Matrix<T>& x, const Padding& pad, const Matrix<T>& c) const {
    const std::string what = Block::kName + std::string(method);
    require_shape(what + " x", x.rows(), x.cols(), -1, cfg_.dim);
    pad.check_rows(what + " x", x.rows());
    require_shape(what + " c (one row per sample)", c.rows(), c.cols(), pad.batch, cfg_.dim);
  }

  template <class Cross>
  Matrix<T> run(const Matrix<T>& x, const Padding& pad, const Matrix<T>& c, Rng* rng, Context* ctx,
                Cross&& cross) const {
    Matrix<T> h = x;
    block().branches(h, pad, c, rng, ctx, cross);
    zero_padding(h, pad);
    return h;
  }
};

// ---------------------------------------------------------------------------------------------------------

template <class T>
struct OrbitBlockContext : FlowBlockContext<T> {
  // One adaLN-modulated, gated residual branch.
  struct Branch {
    typename LayerNorm<T>::Context norm;
    ModulateContext<T> mod;
    typename Dropout<T>::Context drop;
    GateContext<T> gate;
  };
  Branch sa, ca, ff;
};

// adaLN chunk 3*i + {0, 1, 2} = shift, scale, gate of branch i (0 self-attention, 1 cross-attention, 2 MLP).
template <class T>
class OrbitBlock : public FlowBlockBase<OrbitBlock<T>, T, OrbitBlockConfig, OrbitBlockContext<T>> {
  using Base = FlowBlockBase<OrbitBlock<T>, T, OrbitBlockConfig, OrbitBlockContext<T>>;
  friend Base;
  using Base::adaln_, Base::self_attn_, Base::cross_attn_, Base::mlp_, Base::drop_;

 public:
  using typename Base::Context;
  static constexpr const char* kName = "OrbitBlock";

  OrbitBlock() = default;
  explicit OrbitBlock(const OrbitBlockConfig& cfg)
      : Base(cfg, 9), norm_(LayerNormConfig{this->cfg_.dim, false, this->cfg_.norm_eps}) {}

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    adaln_.visit_parameters(f, prefix + "adaln.");
    self_attn_.visit_parameters(f, prefix + "self_attn.");
    cross_attn_.visit_parameters(f, prefix + "cross_attn.");
    mlp_.visit_parameters(f, prefix + "mlp.");
  }

 private:
  template <class Cross>
  void branches(Matrix<T>& h, const Padding& pad, const Matrix<T>& c, Rng* rng, Context* ctx, Cross& cross) const {
    const Matrix<T> mod = adaln_.forward(c, ctx ? &ctx->adaln : nullptr);
    add_branch(h, pad.time, mod, 0, rng, ctx ? &ctx->sa : nullptr,
               [&](const Matrix<T>& a) { return self_attn_.forward_self(a, pad, ctx ? &ctx->self_attn : nullptr); });
    add_branch(h, pad.time, mod, 1, rng, ctx ? &ctx->ca : nullptr,
               [&](const Matrix<T>& a) { return cross(a, ctx ? &ctx->cross_attn : nullptr); });
    add_branch(h, pad.time, mod, 2, rng, ctx ? &ctx->ff : nullptr,
               [&](const Matrix<T>& a) { return mlp_.forward(a, ctx ? &ctx->mlp : nullptr); });
  }

  void infer_branches(const FlowBlockPass<T>& p) const {
    p.input(norm_, 0, 1);
    p.self_attention(self_attn_, p.add_gated_by_chunk(2));
    p.input(norm_, 3, 4);
    p.cross_attention(cross_attn_, p.add_gated_by_chunk(5));
    p.input(norm_, 6, 7);
    p.mlp(mlp_, p.add_gated_by_chunk(8));
  }

  void backward_branches(const Context& ctx, typename Base::InputGrads& r) {
    Matrix<T>& dh = r.dx;
    Matrix<T> dmod;  // [B, 9*dim]
    branch_backward(dh, dmod, 2, ctx.ff, [&](const Matrix<T>& g) { return mlp_.backward(ctx.mlp, g); });
    branch_backward(dh, dmod, 1, ctx.ca, [&](const Matrix<T>& g) {
      auto a = cross_attn_.backward(ctx.cross_attn, g);
      r.dmemory = std::move(a.dmemory);
      return std::move(a.dx);
    });
    branch_backward(dh, dmod, 0, ctx.sa, [&](const Matrix<T>& g) { return self_attn_.backward(ctx.self_attn, g).dx; });
    r.dc = adaln_.backward(ctx.adaln, dmod);
  }

  using Branch = typename Context::Branch;

  // h += gate_i * Drop(f(modulate(LN(h), shift_i, scale_i)))
  template <class F>
  void add_branch(Matrix<T>& h, Index time, const Matrix<T>& mod, Index i, Rng* rng, Branch* bc, F&& f) const {
    const Matrix<T> a = modulate(norm_.forward(h, bc ? &bc->norm : nullptr), adaln_.chunk(mod, 3 * i),
                                 adaln_.chunk(mod, 3 * i + 1), time, bc ? &bc->mod : nullptr);
    const Matrix<T> u = detail::maybe_dropout(drop_, f(a), rng, bc ? &bc->drop : nullptr);
    h += fcm::gate(u, adaln_.chunk(mod, 3 * i + 2), time, bc ? &bc->gate : nullptr);
  }

  // dh: gradient of the branch's output (the residual stream after it); adds the path through the branch.
  template <class F>
  void branch_backward(Matrix<T>& dh, Matrix<T>& dmod, Index i, const Branch& bc, F&& f_backward) {
    const GateGrads<T> g = gate_backward(bc.gate, dh);
    adaln_.add_chunk_grad(dmod, 3 * i + 2, g.dg);
    const Matrix<T> da = f_backward(drop_.backward(bc.drop, g.dy));
    const ModulateGrads<T> m = modulate_backward(bc.mod, da);
    adaln_.add_chunk_grad(dmod, 3 * i, m.dshift);
    adaln_.add_chunk_grad(dmod, 3 * i + 1, m.dscale);
    dh += norm_.backward(bc.norm, m.dx);
  }

  LayerNorm<T> norm_;  // without affine parameters (adaLN supplies them), so one instance serves all branches
};

// ---------------------------------------------------------------------------------------------------------

template <class T>
struct NovaBlockContext : FlowBlockContext<T> {
  typename LayerNorm<T>::Context norm1, norm2, norm3;
  typename Dropout<T>::Context drop_sa, drop_ca, drop_ff;
  ModulateContext<T> mod;
  Matrix<T> update;  // [B*n, dim] the cross-attention update before the gate (dgate needs it)
};

// adaLN chunks 0, 1 = shift, scale of the cross-attention's LayerNorm.
template <class T>
class NovaBlock : public FlowBlockBase<NovaBlock<T>, T, NovaBlockConfig, NovaBlockContext<T>> {
  using Base = FlowBlockBase<NovaBlock<T>, T, NovaBlockConfig, NovaBlockContext<T>>;
  friend Base;
  using Base::adaln_, Base::self_attn_, Base::cross_attn_, Base::mlp_, Base::drop_;

 public:
  using typename Base::Context;
  static constexpr const char* kName = "NovaBlock";

  NovaBlock() = default;
  explicit NovaBlock(const NovaBlockConfig& cfg)
      : Base(cfg, 2),
        norm1_(LayerNormConfig{this->cfg_.dim, true, this->cfg_.norm_eps}),
        norm2_(LayerNormConfig{this->cfg_.dim, false, this->cfg_.norm_eps}),
        norm3_(LayerNormConfig{this->cfg_.dim, true, this->cfg_.norm_eps}),
        gate_("gate", {this->cfg_.dim}, Init::zeros()) {}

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

  Parameter<T>& gate() { return gate_; }

 private:
  template <class Cross>
  void branches(Matrix<T>& h, const Padding& pad, const Matrix<T>& c, Rng* rng, Context* ctx, Cross& cross) const {
    h += detail::maybe_dropout(
        drop_, self_attn_.forward_self(norm1_.forward(h, ctx ? &ctx->norm1 : nullptr), pad, ctx ? &ctx->self_attn : nullptr),
        rng, ctx ? &ctx->drop_sa : nullptr);

    const Matrix<T> mod = adaln_.forward(c, ctx ? &ctx->adaln : nullptr);
    const Matrix<T> q = modulate(norm2_.forward(h, ctx ? &ctx->norm2 : nullptr), adaln_.chunk(mod, 0),
                                 adaln_.chunk(mod, 1), pad.time, ctx ? &ctx->mod : nullptr);
    Matrix<T> u = detail::maybe_dropout(drop_, cross(q, ctx ? &ctx->cross_attn : nullptr), rng,
                                        ctx ? &ctx->drop_ca : nullptr);
    h.array() += u.array().rowwise() * gate_.value.row(0).array();
    if (ctx) ctx->update = std::move(u);

    h += detail::maybe_dropout(drop_, mlp_.forward(norm3_.forward(h, ctx ? &ctx->norm3 : nullptr), ctx ? &ctx->mlp : nullptr),
                               rng, ctx ? &ctx->drop_ff : nullptr);
  }

  void infer_branches(const FlowBlockPass<T>& p) const {
    p.input(norm1_);
    p.self_attention(self_attn_, p.add());
    p.input(norm2_, 0, 1);
    p.cross_attention(cross_attn_, p.add_gated(gate_.value));
    p.input(norm3_);
    p.mlp(mlp_, p.add());
  }

  void backward_branches(const Context& ctx, typename Base::InputGrads& r) {
    Matrix<T>& dh = r.dx;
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
  }

  LayerNorm<T> norm1_, norm2_, norm3_;  // norm2_ without affine parameters: adaLN supplies them
  Parameter<T> gate_;  // [dim], zero: the block starts as an unconditioned pre-LN transformer layer
};

}  // namespace fcm
