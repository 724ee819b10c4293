// The flow-matching velocity network v_theta(z_t, t, text) (paper §3.4, appendix E.4; docs/flow.md).
//
//   h0     = Linear_{latent -> d}(z) + pos[0..n)                                 [B*n, d]
//   temb   = Linear_{4d -> d}(SiLU(Linear_{d -> 4d}(sinusoid(t))))                [B, d]
//   memory = LN(Linear_{text_dim -> d}(text)), padded rows 0                      [B*L, d]
//   pooled = alpha * Linear(SiLU(Linear(MaskedMeanPool(memory)))), alpha = 0.02   [B, d]
//   c      = temb + pooled                                                        [B, d]
//   h      = Block_depth(... Block_1(h0, c, memory) ...)
//   v      = Linear_{d -> latent}(modulate(LN(h), shift, scale)), [shift, scale] = Linear(SiLU(c)),
//            the last Linear and the modulation zero-initialised; padded rows exactly 0.
//
// Inference: prepare() builds the text side once (memory, pooled summary, and each block's cross-attention
// K/V); velocity() then costs only the latent side per solver step and equals forward() in evaluation mode.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/cpu.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/flow/blocks.hpp"
#include "fcm/flow/concepts.hpp"
#include "fcm/nn/activation.hpp"
#include "fcm/nn/embedding.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/nn/modulation.hpp"
#include "fcm/nn/norm.hpp"
#include "fcm/nn/pooling.hpp"

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

struct FlowTransformerConfig {
  Index latent_dim = 256;  // width of the motion latent z
  Index d_model = 512;
  Index depth = 15;        // number of blocks
  Index heads = 8;
  Index mlp_ratio = 4;     // block MLP hidden = mlp_ratio * d_model; the time MLP is d -> 4d -> d regardless
  double dropout = 0.1;
  Index text_dim = 512;    // width of the text features (512: the learned encoder; 768 for T5-base)
  Index max_len = 1024;    // longest latent sequence (learned positions)
  double time_max_period = 10000.0;
  double time_scale = 1000.0;     // sinusoid of time_scale * t, t in [0, 1] (docs/flow.md: why 1000)
  double text_gate_init = 0.02;   // alpha, the learnable scale of the pooled text summary
  double norm_eps = 1e-6;         // every LayerNorm of the head
};

// Throws ShapeError naming the offending field.
inline const FlowTransformerConfig& validate(const FlowTransformerConfig& c) {
  auto positive = [](const char* field, Index v) {
    if (v <= 0) throw ShapeError(std::string("FlowTransformerConfig.") + field + " must be positive, got " + std::to_string(v));
  };
  positive("latent_dim", c.latent_dim);
  positive("d_model", c.d_model);
  positive("depth", c.depth);
  positive("heads", c.heads);
  positive("mlp_ratio", c.mlp_ratio);
  positive("text_dim", c.text_dim);
  positive("max_len", c.max_len);
  if (c.d_model % c.heads != 0)
    throw ShapeError("FlowTransformerConfig.heads: d_model " + std::to_string(c.d_model) + " is not a multiple of heads " +
                     std::to_string(c.heads));
  if (!(c.dropout >= 0.0 && c.dropout < 1.0))
    throw ShapeError("FlowTransformerConfig.dropout must be in [0, 1), got " + std::to_string(c.dropout));
  if (!(c.time_max_period > 1.0))
    throw ShapeError("FlowTransformerConfig.time_max_period must be > 1, got " + std::to_string(c.time_max_period));
  if (!(c.time_scale > 0.0))
    throw ShapeError("FlowTransformerConfig.time_scale must be positive, got " + std::to_string(c.time_scale));
  if (!std::isfinite(c.text_gate_init))
    throw ShapeError("FlowTransformerConfig.text_gate_init must be finite, got " + std::to_string(c.text_gate_init));
  if (!(c.norm_eps > 0.0))
    throw ShapeError("FlowTransformerConfig.norm_eps must be positive, got " + std::to_string(c.norm_eps));
  return c;
}

// The text side of one batch, prepared once and reused by every solver step.
// Every latent-side Linear weight of the network in the GEMM kernel's layout (nn/linear.hpp PackedWeight).
template <class T>
struct FlowPackedWeights {
  std::vector<FlowBlockPacked<T>> blocks;
  PackedWeight<T> input, final;
  GemmKernel kernel = GemmKernel::eigen;  // the kernel they were packed for (core/cpu.hpp)
};

template <class T>
struct FlowCondition {
  Padding text_pad;
  Matrix<T> memory;  // [B*L, d] token memory, padded rows 0
  Matrix<T> pooled;  // [B, d] gated pooled text transform (added to the time embedding)
  std::vector<typename MultiHeadAttention<T>::KvCache> kv;  // per block: cross-attention K/V of the memory
  // Optional, filled by FlowTransformer::prepare_times for the solver's stage times (the sampler knows them
  // in advance): every adaLN output at those times, computed as one batched product per layer instead of a
  // [B, d] x [d, chunks*d] product per step, which streams the whole adaLN weight for 2 rows.
  std::vector<T> step_times;          // [K]
  std::vector<Matrix<T>> step_mod;    // per block, then the final layer: [K*B, chunks*d], row k*B + b
  // Also from prepare_times: the latent-side weights in the GEMM kernel's layout (empty with Eigen's product).
  // A copy of the weights (~13 MB per block at the paper's size), valid only for the weights it was built
  // from; shared with the network's pinned copy when it has one (FlowTransformer::pin_weights).
  std::shared_ptr<const FlowPackedWeights<T>> packed;
};

// ---------------------------------------------------------------------------------------------------------
// Time embedding: sinusoid(time_scale * t) [B, d] -> Linear(d, 4d) -> SiLU -> Linear(4d, d).
// t gets no gradient (it is sampled, not learned).
template <class T>
class FlowTimeEmbedding {
 public:
  struct Context {
    typename Linear<T>::Context fc1, fc2;
    typename Silu<T>::Context act;
  };

  FlowTimeEmbedding() = default;
  explicit FlowTimeEmbedding(const FlowTransformerConfig& cfg)
      : features_(TimestepFeaturesConfig{cfg.d_model, cfg.time_max_period, cfg.time_scale}),
        fc1_(LinearConfig{cfg.d_model, 4 * cfg.d_model}),
        fc2_(LinearConfig{4 * cfg.d_model, cfg.d_model}) {}

  // t [B, 1] -> [B, d]
  Matrix<T> forward(const Matrix<T>& t, Context* ctx = nullptr) const {
    return fc2_.forward(act_.forward(fc1_.forward(features_.forward(t), ctx ? &ctx->fc1 : nullptr), ctx ? &ctx->act : nullptr),
                        ctx ? &ctx->fc2 : nullptr);
  }
  // Inference into reused buffers: features [B, d] and hidden [B, 4d] are scratch, out [B, d].
  void forward_into(const Matrix<T>& t, Matrix<T>& features, Matrix<T>& hidden, Matrix<T>& out) const {
    features_.forward_into(t, features);
    fc1_.forward_into(features, hidden);
    act_.forward_into(hidden, hidden);
    fc2_.forward_into(hidden, out);
  }
  void backward(const Context& ctx, const Matrix<T>& dy) {
    fc1_.backward(ctx.fc1, act_.backward(ctx.act, fc2_.backward(ctx.fc2, dy)));
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    fc1_.visit_parameters(f, prefix + "fc1.");
    fc2_.visit_parameters(f, prefix + "fc2.");
  }

 private:
  TimestepFeatures<T> features_;
  Linear<T> fc1_;
  Silu<T> act_;
  Linear<T> fc2_;
};

// ---------------------------------------------------------------------------------------------------------
// Condition builder, text side: token memory and the gated global summary.
//   memory = LN(Linear(text)), padded rows 0;  pooled = alpha * fc2(SiLU(fc1(MaskedMeanPool(memory))))
template <class T>
class FlowTextConditioner {
 public:
  struct Context {
    Padding pad;
    typename Linear<T>::Context proj, fc1, fc2;
    typename LayerNorm<T>::Context norm;
    typename MaskedMeanPool<T>::Context pool;
    typename Silu<T>::Context act;
    Matrix<T> summary;  // [B, d] before the gate
  };
  struct Output {
    Matrix<T> memory;  // [B*L, d]
    Matrix<T> pooled;  // [B, d]
  };

  FlowTextConditioner() = default;
  explicit FlowTextConditioner(const FlowTransformerConfig& cfg)
      : text_dim_(cfg.text_dim),
        proj_(LinearConfig{cfg.text_dim, cfg.d_model}),
        norm_(LayerNormConfig{cfg.d_model, true, cfg.norm_eps}),
        fc1_(LinearConfig{cfg.d_model, cfg.d_model}),
        fc2_(LinearConfig{cfg.d_model, cfg.d_model}),
        gate_("gate", {1}, Init::constant(cfg.text_gate_init)) {}

  // text [B*L, text_dim] with text_pad -> {memory [B*L, d], pooled [B, d]}
  Output forward(const Matrix<T>& text, const Padding& text_pad, Context* ctx = nullptr) const {
    require_shape("FlowTransformer text", text.rows(), text.cols(), -1, text_dim_);
    text_pad.check_rows("FlowTransformer text (text padding)", text.rows());
    Output o;
    o.memory = norm_.forward(proj_.forward(text, ctx ? &ctx->proj : nullptr), ctx ? &ctx->norm : nullptr);
    zero_padding(o.memory, text_pad);
    Matrix<T> summary = fc2_.forward(
        act_.forward(fc1_.forward(pool_.forward(o.memory, text_pad, ctx ? &ctx->pool : nullptr), ctx ? &ctx->fc1 : nullptr),
                     ctx ? &ctx->act : nullptr),
        ctx ? &ctx->fc2 : nullptr);
    o.pooled = gate_.value(0, 0) * summary;
    if (ctx) {
      ctx->pad = text_pad;
      ctx->summary = std::move(summary);
    }
    return o;
  }

  // dmemory [B*L, d], dpooled [B, d] -> dtext [B*L, text_dim]
  Matrix<T> backward(const Context& ctx, Matrix<T> dmemory, const Matrix<T>& dpooled) {
    require_shape("FlowTextConditioner.backward dmemory", dmemory.rows(), dmemory.cols(), ctx.pad.rows(), -1);
    gate_.grad(0, 0) += (dpooled.array() * ctx.summary.array()).sum();
    const Matrix<T> dsummary = gate_.value(0, 0) * dpooled;
    dmemory += pool_.backward(ctx.pool, fc1_.backward(ctx.fc1, act_.backward(ctx.act, fc2_.backward(ctx.fc2, dsummary))));
    zero_padding(dmemory, ctx.pad);  // padded memory rows are constant 0
    return proj_.backward(ctx.proj, norm_.backward(ctx.norm, dmemory));
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    proj_.visit_parameters(f, prefix + "proj.");
    norm_.visit_parameters(f, prefix + "norm.");
    fc1_.visit_parameters(f, prefix + "summary.fc1.");
    fc2_.visit_parameters(f, prefix + "summary.fc2.");
    f(prefix + gate_.name, gate_);
  }

  Parameter<T>& gate() { return gate_; }

 private:
  Index text_dim_ = 0;
  Linear<T> proj_;
  LayerNorm<T> norm_;
  MaskedMeanPool<T> pool_;
  Linear<T> fc1_;
  Silu<T> act_;
  Linear<T> fc2_;
  Parameter<T> gate_;  // [1] scalar alpha
};

// ---------------------------------------------------------------------------------------------------------

template <class Block>
class FlowTransformer {
  static_assert(check_flow_block<Block>());

 public:
  using Scalar = typename Block::Scalar;
  using T = Scalar;

  struct Context {
    Padding pad, text_pad;
    typename Linear<T>::Context input;
    typename LearnedPositionalEmbedding<T>::Context pos;
    typename FlowTimeEmbedding<T>::Context time;
    typename FlowTextConditioner<T>::Context text;
    std::vector<typename Block::Context> blocks;
    typename AdaLnModulation<T>::Context final_adaln;
    typename LayerNorm<T>::Context final_norm;
    ModulateContext<T> final_mod;
    typename Linear<T>::Context final_proj;
  };
  struct InputGrads {
    Matrix<T> dz;     // [B*n, latent_dim], padded rows 0
    Matrix<T> dtext;  // [B*L, text_dim], padded rows 0
  };

  explicit FlowTransformer(const FlowTransformerConfig& cfg)
      : cfg_(validate(cfg)),
        input_(LinearConfig{cfg_.latent_dim, cfg_.d_model}),
        pos_(LearnedPositionalEmbeddingConfig{cfg_.max_len, cfg_.d_model}),
        time_(cfg_),
        text_(cfg_),
        final_adaln_(AdaLnModulationConfig{cfg_.d_model, cfg_.d_model, 2}),
        final_norm_(LayerNormConfig{cfg_.d_model, false, cfg_.norm_eps}),
        final_proj_(LinearConfig{cfg_.d_model, cfg_.latent_dim, true, true}) {
    typename Block::Config bc;  // keeps the block's own qk_norm default
    bc.dim = cfg_.d_model;
    bc.heads = cfg_.heads;
    bc.mlp_hidden = cfg_.mlp_ratio * cfg_.d_model;
    bc.dropout = cfg_.dropout;
    bc.norm_eps = cfg_.norm_eps;
    blocks_.reserve(static_cast<size_t>(cfg_.depth));
    for (Index i = 0; i < cfg_.depth; ++i) blocks_.emplace_back(bc);
  }

  // text [B*L, text_dim] -> the condition of every solver step (each block's K/V projected here, once).
  FlowCondition<T> prepare(const Matrix<T>& text, const Padding& text_pad) const {
    FlowCondition<T> c;
    auto o = text_.forward(text, text_pad);
    c.text_pad = text_pad;
    c.memory = std::move(o.memory);
    c.pooled = std::move(o.pooled);
    c.kv.reserve(blocks_.size());
    for (const Block& b : blocks_) c.kv.push_back(b.precompute_kv(c.memory, text_pad));
    return c;
  }

  // Readies cond for a sampling loop over the given times (any order, duplicates allowed): the adaLN outputs
  // at those times, so that velocity() at one of them (every sample at the same t) only looks them up
  // (other times still work), and packed weights for the GEMM kernel. Rebuild after any parameter update.
  // The memo holds (blocks' adaLN widths + the final layer's) x batch values per distinct time, ~0.56 MB per
  // time for the paper's Orbit with guidance: it is built only while it stays under step_memo_limit()
  // (a 40-step RK4 run needs ~45 MB; 1000 DDPM steps would need 560 MB). Beyond it velocity() computes the
  // adaLN outputs each step, still without allocating.
  void prepare_times(FlowCondition<T>& cond, std::span<const T> times) const {
    cond.packed = pinned_.weights ? pinned_.weights : pack_weights();
    std::vector<T> k(times.begin(), times.end());
    std::sort(k.begin(), k.end());
    k.erase(std::unique(k.begin(), k.end()), k.end());
    const Index batch = cond.pooled.rows(), n = static_cast<Index>(k.size());
    cond.step_times.clear();
    cond.step_mod.clear();
    Index width = final_adaln_.out_width();
    for (const Block& b : blocks_) width += b.modulation_width();
    const double memo_bytes = double(n) * double(batch) * double(width) * double(sizeof(T));
    if (n == 0 || memo_bytes > double(step_memo_limit_)) return;
    Matrix<T> t(n * batch, 1);
    for (Index i = 0; i < n; ++i) t.middleRows(i * batch, batch).setConstant(k[static_cast<size_t>(i)]);
    Matrix<T> c = time_.forward(t);
    for (Index i = 0; i < n; ++i) c.middleRows(i * batch, batch) += cond.pooled;
    Matrix<T> silu_c;
    adaln_outputs(c, silu_c, cond.step_mod);
    cond.step_times = std::move(k);
  }

  // The buffers of one velocity evaluation; reusing one across calls (one per calling thread) keeps the
  // sampler's loop free of allocations of its own.
  struct Workspace {
    FlowBlockWorkspace<T> block;
    Matrix<T> h;                  // [B*n, d] the residual stream
    std::vector<Matrix<T>> mod;   // per block, then the final layer: [B, chunks*d] (times not prepared)
    Matrix<T> time_features, time_hidden, c, silu_c;  // [B, d], [B, 4d], [B, d], [B, d] (times not prepared)
    struct Group {                // one thread's samples when the batch is split by samples
      FlowBlockWorkspace<T> block;
      Matrix<T> z, h, out;
      Padding pad;  // its samples' padding: lengths keep their capacity across calls
    };
    std::vector<Group> groups;
  };

  // How velocity() splits an evaluation between threads. Samples: each thread runs its own samples through
  // the whole network (one join per evaluation; the guided batch of 2 on 2 threads). Columns: every product
  // is split by output columns and attention by (sample, head), joining after each (~11 joins per block).
  // Auto: Samples when the batch divides evenly between the threads, else Columns.
  enum class Split { Auto, Samples, Columns };

  // Threads velocity() uses (a runtime setting, not part of the model): 1 by default. With OpenMP they are
  // an OpenMP team, else a persistent pool (core/parallel.hpp).
  void set_threads(int threads, Split split = Split::Auto) {
    threads_ = ForkJoin(threads).threads();
    split_ = split;
  }
  int threads() const { return threads_; }
  Split split() const { return split_; }

  // Inference only: a promise that the parameters stay as they are until unpin_weights(). prepare_times()
  // then shares one packed copy of the weights (made here) instead of packing its own for every sample: at
  // the paper's size that copy is ~200 MB and costs 0.3-1 s to make, against ~2 s for the whole sample.
  // Never pin while training: an optimizer writes the parameters in place, which the pinned copy would not
  // see (fcm::Model pins at load and unpins when its head is handed out for writing).
  void pin_weights() { pinned_.weights = pack_weights(); }
  void unpin_weights() { pinned_.weights.reset(); }
  bool weights_pinned() const { return pinned_.weights != nullptr; }

  // The arithmetic of the latent-side weight products on the sampling path (a runtime setting, like the
  // threads): fp32 (the default; the fastest fp32 kernel of this CPU) or bf16 (weights and activations
  // rounded to bfloat16, sums in float: AVX-512 BF16 only, else a ConfigError here). The training path and
  // forward() always compute in T. A pinned copy is re-packed.
  void set_precision(Precision p) {
    if (p != Precision::fp32 && !std::is_same_v<T, float>)
      throw ConfigError("FlowTransformer::set_precision: bf16 sampling needs a float network");
    set_sampling_kernel(gemm_kernel(p));  // gemm_kernel refuses what this CPU (or FCM_ISA) cannot run
  }
  Precision precision() const {
    return sampling_kernel() == GemmKernel::avx512_bf16 ? Precision::bf16 : Precision::fp32;
  }
  // The kernel itself (core/cpu.hpp), for benchmarks and tests that compare kernels in one process: any
  // kernel this CPU runs, whatever FCM_ISA says (else a ConfigError). Eigen for a double network.
  void set_sampling_kernel(GemmKernel k) {
    if (!kernel_supported(k))
      throw ConfigError(std::string("FlowTransformer::set_sampling_kernel: this CPU cannot run the ") + kernel_name(k) +
                        " kernel");
    kernel_ = k;
    if (pinned_.weights) pin_weights();
  }
  GemmKernel sampling_kernel() const {
    if constexpr (!std::is_same_v<T, float>) return GemmKernel::eigen;
    return kernel_ ? *kernel_ : gemm_kernel(Precision::fp32);
  }

  // The most memory prepare_times() may spend on precomputed adaLN outputs (a runtime setting; see there).
  void set_step_memo_limit(std::size_t bytes) { step_memo_limit_ = bytes; }
  std::size_t step_memo_limit() const { return step_memo_limit_; }

  // z [B*n, latent_dim] with pad, t [B, 1], a prepared condition -> out [B*n, latent_dim], padded rows 0.
  void velocity(const Matrix<T>& z, const Padding& pad, const Matrix<T>& t, const FlowCondition<T>& cond,
                Matrix<T>& out) const {
    Workspace ws;
    velocity(z, pad, t, cond, out, ws);
  }

  // The same, with reused buffers: equals forward(z, pad, t, memory, text_pad) in evaluation mode.
  void velocity(const Matrix<T>& z, const Padding& pad, const Matrix<T>& t, const FlowCondition<T>& cond,
                Matrix<T>& out, Workspace& ws) const {
    check_latent("FlowTransformer.velocity", z, pad, t, cond.text_pad);
    if (cond.kv.size() != blocks_.size())
      throw ShapeError("FlowTransformer.velocity: the condition holds K/V for " + std::to_string(cond.kv.size()) +
                       " blocks, the network has " + std::to_string(blocks_.size()) + " (build it with prepare())");
    require_shape("FlowTransformer.velocity condition pooled", cond.pooled.rows(), cond.pooled.cols(), pad.batch,
                  cfg_.d_model);

    // The adaLN outputs: looked up when prepare_times covered t, else computed here (row m0 + b = sample b).
    const std::vector<Matrix<T>>* mods = &ws.mod;
    Index m0 = 0;
    const Index step = prepared_step(cond, t);
    if (step >= 0) {
      mods = &cond.step_mod;
      m0 = step * pad.batch;
    } else {  // the same arithmetic as forward(), into the workspace; SiLU(c) shared by every adaLN
      time_.forward_into(t, ws.time_features, ws.time_hidden, ws.c);
      ws.c += cond.pooled;
      adaln_outputs(ws.c, ws.silu_c, ws.mod);
    }

    out.resize(pad.rows(), cfg_.latent_dim);
    const bool by_samples = threads_ > 1 && pad.batch > 1 &&
                            (split_ == Split::Samples || (split_ == Split::Auto && pad.batch % threads_ == 0));
    if (!by_samples) {
      latent_pass(z, pad, 0, *mods, m0, cond, ws.block, ws.h, out, ForkJoin(threads_));
      return;
    }
    const int groups = static_cast<int>(std::min<Index>(threads_, pad.batch));
    ws.groups.resize(static_cast<size_t>(groups));
    ForkJoin(groups).split(pad.batch, [&](Index b0, Index b1, int g) {
      auto& grp = ws.groups[static_cast<size_t>(g)];
      Padding& sub = grp.pad;
      sub.time = pad.time;
      sub.batch = b1 - b0;
      sub.lengths.assign(pad.lengths.begin() + b0, pad.lengths.begin() + b1);
      grp.z = z.middleRows(b0 * pad.time, sub.rows());
      grp.out.resize(sub.rows(), cfg_.latent_dim);
      latent_pass(grp.z, sub, b0, *mods, m0 + b0, cond, grp.block, grp.h, grp.out, ForkJoin(1));
      out.middleRows(b0 * pad.time, sub.rows()) = grp.out;
    });
  }

  // Training (and evaluation when rng == nullptr): the whole network, text side included.
  Matrix<T> forward(const Matrix<T>& z, const Padding& pad, const Matrix<T>& t, const Matrix<T>& text,
                    const Padding& text_pad, Rng* rng = nullptr, Context* ctx = nullptr) const {
    check_latent("FlowTransformer.forward", z, pad, t, text_pad);
    if (ctx) {
      ctx->pad = pad;
      ctx->text_pad = text_pad;
      ctx->blocks.assign(blocks_.size(), {});
    }
    const auto cond = text_.forward(text, text_pad, ctx ? &ctx->text : nullptr);
    Matrix<T> c = time_.forward(t, ctx ? &ctx->time : nullptr);
    c += cond.pooled;
    Matrix<T> h = embed(z, pad, ctx);
    for (size_t i = 0; i < blocks_.size(); ++i)
      h = blocks_[i].forward(h, pad, c, cond.memory, text_pad, rng, ctx ? &ctx->blocks[i] : nullptr);
    return head(h, pad, c, ctx);
  }

  // dv [B*n, latent_dim] -> {dz, dtext}; ADDS to every parameter gradient.
  InputGrads backward(const Context& ctx, const Matrix<T>& dv) {
    require_shape("FlowTransformer.backward gradient", dv.rows(), dv.cols(), ctx.pad.rows(), cfg_.latent_dim);
    Matrix<T> g = dv;
    zero_padding(g, ctx.pad);  // padded outputs are constant 0
    g = final_proj_.backward(ctx.final_proj, g);
    const ModulateGrads<T> m = modulate_backward(ctx.final_mod, g);
    Matrix<T> dmod;
    final_adaln_.add_chunk_grad(dmod, 0, m.dshift);
    final_adaln_.add_chunk_grad(dmod, 1, m.dscale);
    Matrix<T> dc = final_adaln_.backward(ctx.final_adaln, dmod);
    Matrix<T> dh = final_norm_.backward(ctx.final_norm, m.dx);

    Matrix<T> dmemory = Matrix<T>::Zero(ctx.text_pad.rows(), cfg_.d_model);
    for (size_t i = blocks_.size(); i-- > 0;) {
      auto b = blocks_[i].backward(ctx.blocks[i], dh);
      dh = std::move(b.dx);
      dc += b.dc;
      dmemory += b.dmemory;
    }
    InputGrads r;
    zero_padding(dh, ctx.pad);
    r.dz = input_.backward(ctx.input, pos_.backward(ctx.pos, dh));
    time_.backward(ctx.time, dc);
    r.dtext = text_.backward(ctx.text, std::move(dmemory), dc);
    return r;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    input_.visit_parameters(f, prefix + "input_proj.");
    pos_.visit_parameters(f, prefix + "pos_embed.");
    time_.visit_parameters(f, prefix + "time_embed.");
    text_.visit_parameters(f, prefix + "text.");
    for (size_t i = 0; i < blocks_.size(); ++i) blocks_[i].visit_parameters(f, prefix + "blocks." + std::to_string(i) + ".");
    final_adaln_.visit_parameters(f, prefix + "final.adaln.");
    final_proj_.visit_parameters(f, prefix + "final.proj.");
  }

  const FlowTransformerConfig& config() const { return cfg_; }
  std::vector<Block>& blocks() { return blocks_; }
  FlowTextConditioner<T>& text_conditioner() { return text_; }

 private:
  // c [R, d] (rows of combined conditions) -> mods: every block's adaLN output, then the final layer's, each
  // [R, chunks*d]; SiLU(c), shared by all of them, into silu_c. Reused buffers: no allocation once sized.
  void adaln_outputs(const Matrix<T>& c, Matrix<T>& silu_c, std::vector<Matrix<T>>& mods) const {
    act_.forward_into(c, silu_c);
    mods.resize(blocks_.size() + 1);
    for (size_t i = 0; i < blocks_.size(); ++i) blocks_[i].modulation_into(silu_c, mods[i]);
    final_adaln_.forward_activated_into(silu_c, mods.back());
  }

  std::shared_ptr<const FlowPackedWeights<T>> pack_weights() const {
    auto p = std::make_shared<FlowPackedWeights<T>>();
    p->kernel = sampling_kernel();
    p->blocks.resize(blocks_.size());
    ForkJoin(threads_).split(static_cast<Index>(blocks_.size()), [&](Index b0, Index b1, int) {
      for (Index i = b0; i < b1; ++i) p->blocks[static_cast<size_t>(i)] = blocks_[static_cast<size_t>(i)].pack_weights(p->kernel);
    });
    p->input = input_.pack(p->kernel);
    p->final = final_proj_.pack(p->kernel);
    return p;
  }

  // Messages are built only when a check fails: velocity() runs this every solver step.
  void check_latent(const char* who, const Matrix<T>& z, const Padding& pad, const Matrix<T>& t,
                    const Padding& text_pad) const {
    const std::string_view what(who);
    if (z.cols() != cfg_.latent_dim)
      require_shape(std::string(what) + " z", z.rows(), z.cols(), -1, cfg_.latent_dim);
    if (z.rows() != pad.rows()) pad.check_rows(std::string(what) + " z (latent padding)", z.rows());
    if (pad.time > cfg_.max_len)
      throw ShapeError(std::string(what) + ": " + std::to_string(pad.time) + " latent frames exceed max_len " +
                       std::to_string(cfg_.max_len));
    if (t.rows() != pad.batch || t.cols() != 1)
      require_shape(std::string(what) + " t (one time per sample)", t.rows(), t.cols(), pad.batch, 1);
    if (text_pad.batch != pad.batch)
      throw ShapeError(std::string(what) + ": text padding has " + std::to_string(text_pad.batch) +
                       " samples, latent padding " + std::to_string(pad.batch));
  }

  // The latent side of samples [s0, s0 + pad.batch) of the condition's batch: z [pad.rows(), latent] ->
  // out, with mods rows m0 + b for local sample b. Every product and attention split between par's threads.
  void latent_pass(const Matrix<T>& z, const Padding& pad, Index s0, const std::vector<Matrix<T>>& mods, Index m0,
                   const FlowCondition<T>& cond, FlowBlockWorkspace<T>& bws, Matrix<T>& h, Matrix<T>& out,
                   const ForkJoin& par) const {
    const Index rows = pad.rows(), d = cfg_.d_model, time = pad.time;
    bws.reserve(rows, d, cfg_.mlp_ratio * d, par.threads());
    h.resize(rows, d);
    static const FlowPackedWeights<T> kNone;  // Eigen products throughout
    const FlowPackedWeights<T>& pw = cond.packed ? *cond.packed : kNone;
    const bool packed = pw.blocks.size() == blocks_.size();
    detail::split_columns(par, d, [&](Index c0, Index nc, int) {
      input_.forward_columns(z, pw.input, h, c0, nc);
      for (Index b = 0; b < pad.batch; ++b)
        h.block(b * time, c0, time, nc) += pos_.weight().value.block(0, c0, time, nc);
    });
    zero_padding(h, pad);
    for (size_t i = 0; i < blocks_.size(); ++i)
      blocks_[i].infer(h, pad, mods[i], m0, cond.kv[i], bws, par, packed ? &pw.blocks[i] : nullptr, s0);
    detail::norm_modulate_rows(par, final_norm_, h, bws.a, time, &mods.back(), m0, 0, d);
    detail::split_columns(par, cfg_.latent_dim, [&](Index c0, Index nc, int) {
      final_proj_.forward_columns(bws.a, pw.final, out, c0, nc);
    });
    zero_padding(out, pad);
  }

  // Index k of t in cond.step_times when every sample's time is step_times[k] and the memo fits, else -1.
  Index prepared_step(const FlowCondition<T>& cond, const Matrix<T>& t) const {
    if (cond.step_times.empty() || t.rows() == 0 || cond.step_mod.size() != blocks_.size() + 1) return -1;
    const T t0 = t(0, 0);
    for (Index b = 1; b < t.rows(); ++b)
      if (t(b, 0) != t0) return -1;
    const auto it = std::lower_bound(cond.step_times.begin(), cond.step_times.end(), t0);
    if (it == cond.step_times.end() || *it != t0) return -1;
    const Index k = static_cast<Index>(it - cond.step_times.begin());
    const Index want = static_cast<Index>(cond.step_times.size()) * t.rows();
    for (const Matrix<T>& m : cond.step_mod)
      if (m.rows() != want) return -1;  // prepared for another batch size
    return k;
  }

  // z -> Linear(z) + pos, padded rows 0
  Matrix<T> embed(const Matrix<T>& z, const Padding& pad, Context* ctx) const {
    Matrix<T> h = pos_.forward(input_.forward(z, ctx ? &ctx->input : nullptr), pad.batch, pad.time, ctx ? &ctx->pos : nullptr);
    zero_padding(h, pad);
    return h;
  }

  // h -> Linear(modulate(LN(h), shift(c), scale(c))), padded rows 0
  Matrix<T> head(const Matrix<T>& h, const Padding& pad, const Matrix<T>& c, Context* ctx) const {
    const Matrix<T> mod = final_adaln_.forward(c, ctx ? &ctx->final_adaln : nullptr);
    Matrix<T> y = final_proj_.forward(modulate(final_norm_.forward(h, ctx ? &ctx->final_norm : nullptr),
                                               final_adaln_.chunk(mod, 0), final_adaln_.chunk(mod, 1), pad.time,
                                               ctx ? &ctx->final_mod : nullptr),
                                      ctx ? &ctx->final_proj : nullptr);
    zero_padding(y, pad);
    return y;
  }

  FlowTransformerConfig cfg_;
  int threads_ = 1;
  Split split_ = Split::Auto;
  std::optional<GemmKernel> kernel_;  // unset: gemm_kernel(fp32), resolved when first packing
  std::size_t step_memo_limit_ = std::size_t(64) << 20;
  Silu<T> act_;  // the SiLU in front of every adaLN (inside AdaLnModulation in the training path)
  // See pin_weights(). A copy of the network is not pinned: its weights are its own to change.
  struct Pinned {
    std::shared_ptr<const FlowPackedWeights<T>> weights;
    Pinned() = default;
    Pinned(const Pinned&) {}
    Pinned(Pinned&&) noexcept = default;
    Pinned& operator=(const Pinned&) {
      weights.reset();
      return *this;
    }
    Pinned& operator=(Pinned&&) noexcept = default;
  } pinned_;
  Linear<T> input_;
  LearnedPositionalEmbedding<T> pos_;
  FlowTimeEmbedding<T> time_;
  FlowTextConditioner<T> text_;
  std::vector<Block> blocks_;
  AdaLnModulation<T> final_adaln_;
  LayerNorm<T> final_norm_;
  Linear<T> final_proj_;
};

}  // namespace fcm
