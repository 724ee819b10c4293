// Multi-head scaled dot-product attention: self, cross, and cross against cached keys/values, with optional
// per-head QK RMSNorm (SD3 style).
//
// Heads sit side by side in the columns: q, k, v are [rows, dim] and head h is columns h*hd .. h*hd + hd-1
// (hd = dim / heads). That is PyTorch's view(B, T, heads, hd), so weights and fixtures need no permutation.
//
// Masking. Only the valid block of each sample takes part: queries t < qpad.length(b) against keys
// t < kpad.length(b). So a padded key has exactly zero probability and its content cannot leak into any
// output, and a padded query row outputs exactly 0 (the out_proj bias is not added to it) and neither
// receives nor propagates gradient. A sample with zero valid keys has nothing to attend to: all its rows
// output exactly 0 (as if every query were padded) instead of PyTorch's NaN from a softmax over -inf.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/gemm.hpp"
#include "fcm/core/parallel.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/nn/norm.hpp"

#include <cmath>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

struct AttentionConfig {
  Index dim = 0;
  Index heads = 1;
  Index kv_dim = 0;           // width of the memory in cross attention; 0 = dim
  bool qk_norm = false;       // RMSNorm over head_dim on q and k, one weight shared by all heads
  double qk_norm_eps = 1e-6;
  bool bias = true;           // on all four projections
  bool zero_init_output = false;  // out_proj starts at zero, so a residual branch starts as the identity
};

template <class T>
class MultiHeadAttention {
 public:
  // Keys and values of a fixed memory, projected once (the text memory is constant over the ODE solver's
  // steps). Only valid for the weights it was computed with: rebuild it after any parameter update.
  struct KvCache {
    Matrix<T> k;   // [B*Tk, dim] after k_proj and k_norm, heads side by side
    Matrix<T> v;   // [B*Tk, dim] after v_proj
    Padding kpad;  // which memory rows are real
  };

  struct InputGrads {
    Matrix<T> dx;       // [B*Tq, dim]; after forward_self it holds the query and the key/value paths
    Matrix<T> dmemory;  // [B*Tk, kv_dim]; empty after forward_self and forward_cached
  };

  enum class Kind { Cross, Self, Cached };

  struct Context {
    Kind kind = Kind::Cross;
    Padding qpad, kpad;
    typename Linear<T>::Context x;       // input of q_proj, and of k_proj/v_proj in self attention
    typename Linear<T>::Context memory;  // input of k_proj/v_proj in cross attention (empty otherwise)
    typename RmsNorm<T>::Context q_norm, k_norm;  // on [rows*heads, hd]; k_norm empty when cached
    Matrix<T> q, k, v;               // [rows, dim] what the scores were computed from (after the norms)
    std::vector<Matrix<T>> probs;    // index b*heads + h: [Lq_b, Lk_b] softmax probabilities
    typename Linear<T>::Context out; // input of out_proj: the heads' outputs side by side
  };

  MultiHeadAttention() = default;
  explicit MultiHeadAttention(const AttentionConfig& cfg)
      : cfg_(validated(cfg)),
        hd_(cfg_.dim / cfg_.heads),
        q_proj_(LinearConfig{cfg_.dim, cfg_.dim, cfg_.bias}),
        k_proj_(LinearConfig{cfg_.kv_dim, cfg_.dim, cfg_.bias}),
        v_proj_(LinearConfig{cfg_.kv_dim, cfg_.dim, cfg_.bias}),
        out_proj_(LinearConfig{cfg_.dim, cfg_.dim, cfg_.bias, cfg_.zero_init_output}),
        q_norm_(RmsNormConfig{hd_, cfg_.qk_norm_eps}),
        k_norm_(RmsNormConfig{hd_, cfg_.qk_norm_eps}) {}

  // x [B*Tq, dim], memory [B*Tk, kv_dim] -> [B*Tq, dim]
  Matrix<T> forward(const Matrix<T>& x, const Padding& qpad, const Matrix<T>& memory, const Padding& kpad,
                    Context* ctx = nullptr) const {
    check_queries("forward", x, qpad);
    check_memory("forward", memory, kpad, qpad);
    if (ctx) {
      ctx->kind = Kind::Cross;
      ctx->qpad = qpad;
      ctx->kpad = kpad;
    }
    Matrix<T> q = project_q(x, ctx);
    Matrix<T> k = project_k(memory, ctx ? &ctx->memory : nullptr, ctx ? &ctx->k_norm : nullptr);
    Matrix<T> v = v_proj_.forward(memory);
    return finish(std::move(q), std::move(k), std::move(v), qpad, kpad, ctx);
  }

  // x [B*T, dim] (requires kv_dim == dim) -> [B*T, dim]; memory = x with the same padding.
  Matrix<T> forward_self(const Matrix<T>& x, const Padding& pad, Context* ctx = nullptr) const {
    check_queries("forward_self", x, pad);
    if (cfg_.kv_dim != cfg_.dim)
      throw ShapeError("MultiHeadAttention.forward_self: needs kv_dim == dim, this layer has kv_dim " +
                       std::to_string(cfg_.kv_dim) + " and dim " + std::to_string(cfg_.dim));
    if (ctx) {
      ctx->kind = Kind::Self;
      ctx->qpad = pad;
      ctx->kpad = pad;
      ctx->memory = {};
    }
    Matrix<T> q = project_q(x, ctx);  // saves x once; k_proj and v_proj reuse it in backward
    Matrix<T> k = project_k(x, nullptr, ctx ? &ctx->k_norm : nullptr);
    Matrix<T> v = v_proj_.forward(x);
    return finish(std::move(q), std::move(k), std::move(v), pad, pad, ctx);
  }

  // memory [B*Tk, kv_dim] -> its keys and values under the current weights.
  KvCache precompute_kv(const Matrix<T>& memory, const Padding& kpad) const {
    check_memory("precompute_kv", memory, kpad, kpad);
    KvCache c;
    c.k = project_k(memory, nullptr, nullptr);
    c.v = v_proj_.forward(memory);
    c.kpad = kpad;
    return c;
  }

  // Same result as forward(x, qpad, memory, cache.kpad) for the memory the cache was built from, without
  // projecting the memory again. Its backward treats the memory and k_proj/v_proj/k_norm as frozen: it
  // returns dx and accumulates only into q_proj, q_norm and out_proj.
  Matrix<T> forward_cached(const Matrix<T>& x, const Padding& qpad, const KvCache& cache,
                           Context* ctx = nullptr) const {
    check_queries("forward_cached", x, qpad);
    if (cache.kpad.batch != qpad.batch)
      throw ShapeError("MultiHeadAttention.forward_cached: cache holds " + std::to_string(cache.kpad.batch) +
                       " samples, queries " + std::to_string(qpad.batch));
    require_shape("MultiHeadAttention.forward_cached cache.k", cache.k.rows(), cache.k.cols(), cache.kpad.rows(),
                  cfg_.dim);
    require_shape("MultiHeadAttention.forward_cached cache.v", cache.v.rows(), cache.v.cols(), cache.kpad.rows(),
                  cfg_.dim);
    if (ctx) {
      ctx->kind = Kind::Cached;
      ctx->qpad = qpad;
      ctx->kpad = cache.kpad;
      ctx->memory = {};
      ctx->k_norm = {};
    }
    Matrix<T> q = project_q(x, ctx);
    Matrix<T> o = attend(q, cache.k, cache.v, qpad, cache.kpad, ctx ? &ctx->probs : nullptr);
    if (ctx) {
      ctx->q = std::move(q);
      ctx->k = cache.k;  // copied so the context does not depend on the cache's lifetime
      ctx->v = cache.v;
    }
    return project_out(o, qpad, cache.kpad, ctx);
  }

  // dy [B*Tq, dim] -> input gradients; accumulates the parameter gradients (see forward_cached for which).
  InputGrads backward(const Context& ctx, const Matrix<T>& dy) {
    const Index nq = ctx.qpad.rows();
    require_shape("MultiHeadAttention.backward gradient", dy.rows(), dy.cols(), nq, cfg_.dim);
    Matrix<T> g = dy;
    zero_silent_rows(g, ctx.qpad, ctx.kpad);  // those rows are constant 0: their dy must not reach out_proj.bias
    const Matrix<T> dattn = out_proj_.backward(ctx.out, g);

    const bool need_kv = ctx.kind != Kind::Cached;
    Matrix<T> dq = Matrix<T>::Zero(nq, cfg_.dim);
    Matrix<T> dk, dv;
    if (need_kv) {
      dk = Matrix<T>::Zero(ctx.kpad.rows(), cfg_.dim);
      dv = Matrix<T>::Zero(ctx.kpad.rows(), cfg_.dim);
    }
    attend_backward(ctx, dattn, dq, need_kv ? &dk : nullptr, need_kv ? &dv : nullptr);

    if (cfg_.qk_norm) dq = reshaped(q_norm_.backward(ctx.q_norm, reshaped(dq, nq * cfg_.heads, hd_)), nq, cfg_.dim);
    InputGrads r;
    r.dx = q_proj_.backward(ctx.x, dq);
    if (!need_kv) return r;

    const Index nk = ctx.kpad.rows();
    if (cfg_.qk_norm) dk = reshaped(k_norm_.backward(ctx.k_norm, reshaped(dk, nk * cfg_.heads, hd_)), nk, cfg_.dim);
    const auto& kv_in = ctx.kind == Kind::Self ? ctx.x : ctx.memory;
    Matrix<T> dm = k_proj_.backward(kv_in, dk);
    dm += v_proj_.backward(kv_in, dv);
    if (ctx.kind == Kind::Self)
      r.dx += dm;
    else
      r.dmemory = std::move(dm);
    return r;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    q_proj_.visit_parameters(f, prefix + "q_proj.");
    k_proj_.visit_parameters(f, prefix + "k_proj.");
    v_proj_.visit_parameters(f, prefix + "v_proj.");
    out_proj_.visit_parameters(f, prefix + "out_proj.");
    if (cfg_.qk_norm) {
      q_norm_.visit_parameters(f, prefix + "q_norm.");
      k_norm_.visit_parameters(f, prefix + "k_norm.");
    }
  }

  const AttentionConfig& config() const { return cfg_; }  // kv_dim resolved (never 0)
  Index head_dim() const { return hd_; }
  Linear<T>& q_proj() { return q_proj_; }
  Linear<T>& k_proj() { return k_proj_; }
  Linear<T>& v_proj() { return v_proj_; }
  Linear<T>& out_proj() { return out_proj_; }
  RmsNorm<T>& q_norm() { return q_norm_; }
  RmsNorm<T>& k_norm() { return k_norm_; }
  const Linear<T>& q_proj() const { return q_proj_; }
  const Linear<T>& k_proj() const { return k_proj_; }
  const Linear<T>& v_proj() const { return v_proj_; }
  const Linear<T>& out_proj() const { return out_proj_; }

  // Inference pieces for callers that reuse buffers and split the work between threads (the flow head's
  // sampler): together they equal forward_self / forward_cached.
  //   head_norm(q, rows, h): QK RMSNorm of head h on rows [r0, r0 + n) of q (no-op without qk_norm);
  //   attend_head(...): one (sample, head h) of attend(): queries rows [q0, q0 + lq) of q, keys/values rows
  //     [k0, k0 + lk) of k, v; writes o's rows [q0, q0 + lq) of head h (the caller zeroes the rest of the
  //     sample, and all of it when lk == 0); `scores` and `red` are scratch that only grows, and the
  //     products allocate nothing after the first call of a size (core/gemm.hpp): the sampler calls this
  //     for every (sample, head) of every step.
  void q_head_norm(Matrix<T>& q, Index r0, Index n, Index h) const {
    if (cfg_.qk_norm) q_norm_.forward_inplace(q.block(r0, h * hd_, n, hd_));
  }
  void k_head_norm(Matrix<T>& k, Index r0, Index n, Index h) const {
    if (cfg_.qk_norm) k_norm_.forward_inplace(k.block(r0, h * hd_, n, hd_));
  }
  void attend_head(const Matrix<T>& q, const Matrix<T>& k, const Matrix<T>& v, Index q0, Index lq, Index k0,
                   Index lk, Index h, Matrix<T>& o, Matrix<T>& scores, Eigen::Matrix<T, Eigen::Dynamic, 1>& red) const {
    if (lq == 0 || lk == 0) return;
    if (scores.size() < lq * lk) scores.resize(lq, lk);
    if (red.size() < lq) red.resize(lq);
    Eigen::Map<Matrix<T>> s(scores.data(), lq, lk);
    auto r = red.head(lq);
    s.setZero();
    detail::gemm_accumulate<Eigen::RowMajor, Eigen::ColMajor>(lq, lk, hd_, q.data() + q0 * q.cols() + h * hd_, q.cols(),
                                                             k.data() + k0 * k.cols() + h * hd_, k.cols(), s.data(),
                                                             lk, T(1) / std::sqrt(T(hd_)));
    r = s.rowwise().maxCoeff();  // the softmax over keys, row by row; r evaluated first: s is overwritten
    s = (s.array().colwise() - r.array()).exp().matrix();
    r = s.rowwise().sum();
    s.array().colwise() /= r.array();
    o.block(q0, h * hd_, lq, hd_).setZero();
    detail::gemm_accumulate<Eigen::RowMajor, Eigen::RowMajor>(lq, hd_, lk, s.data(), lk,
                                                             v.data() + k0 * v.cols() + h * hd_, v.cols(),
                                                             o.data() + q0 * o.cols() + h * hd_, o.cols(), T(1));
  }
  // Rows of y that must be exactly 0 after out_proj (see the masking note at the top).
  static void zero_silent(Matrix<T>& y, const Padding& qpad, const Padding& kpad) { zero_silent_rows(y, qpad, kpad); }

 private:
  static AttentionConfig validated(AttentionConfig cfg) {
    if (cfg.dim <= 0 || cfg.heads <= 0 || cfg.dim % cfg.heads != 0)
      throw ShapeError("MultiHeadAttention: dim must be a positive multiple of heads, got dim=" +
                       std::to_string(cfg.dim) + " heads=" + std::to_string(cfg.heads));
    if (cfg.kv_dim < 0) throw ShapeError("MultiHeadAttention: kv_dim must be >= 0 (0 = dim), got " + std::to_string(cfg.kv_dim));
    if (cfg.kv_dim == 0) cfg.kv_dim = cfg.dim;
    return cfg;
  }

  void check_queries(const char* fn, const Matrix<T>& x, const Padding& qpad) const {
    const std::string what = std::string("MultiHeadAttention.") + fn;
    require_shape(what + " x", x.rows(), x.cols(), -1, cfg_.dim);
    qpad.check_rows(what + " x (query padding)", x.rows());
  }
  void check_memory(const char* fn, const Matrix<T>& memory, const Padding& kpad, const Padding& qpad) const {
    const std::string what = std::string("MultiHeadAttention.") + fn;
    require_shape(what + " memory", memory.rows(), memory.cols(), -1, cfg_.kv_dim);
    kpad.check_rows(what + " memory (key padding)", memory.rows());
    if (kpad.batch != qpad.batch)
      throw ShapeError(what + ": key padding has " + std::to_string(kpad.batch) + " samples, query padding " +
                       std::to_string(qpad.batch));
  }

  // [rows, heads*hd] and [rows*heads, hd] share one row-major storage: one norm row per (row, head).
  static Matrix<T> reshaped(const Matrix<T>& m, Index rows, Index cols) {
    return Eigen::Map<const Matrix<T>>(m.data(), rows, cols);
  }

  Matrix<T> project_q(const Matrix<T>& x, Context* ctx) const {
    Matrix<T> q = q_proj_.forward(x, ctx ? &ctx->x : nullptr);
    if (!cfg_.qk_norm) return q;
    const Index n = q.rows();
    return reshaped(q_norm_.forward(reshaped(q, n * cfg_.heads, hd_), ctx ? &ctx->q_norm : nullptr), n, cfg_.dim);
  }
  Matrix<T> project_k(const Matrix<T>& m, typename Linear<T>::Context* lin,
                      typename RmsNorm<T>::Context* norm) const {
    Matrix<T> k = k_proj_.forward(m, lin);
    if (!cfg_.qk_norm) return k;
    const Index n = k.rows();
    return reshaped(k_norm_.forward(reshaped(k, n * cfg_.heads, hd_), norm), n, cfg_.dim);
  }

  Matrix<T> finish(Matrix<T> q, Matrix<T> k, Matrix<T> v, const Padding& qpad, const Padding& kpad,
                   Context* ctx) const {
    Matrix<T> o = attend(q, k, v, qpad, kpad, ctx ? &ctx->probs : nullptr);
    if (ctx) {
      ctx->q = std::move(q);
      ctx->k = std::move(k);
      ctx->v = std::move(v);
    }
    return project_out(o, qpad, kpad, ctx);
  }

  Matrix<T> project_out(const Matrix<T>& o, const Padding& qpad, const Padding& kpad, Context* ctx) const {
    Matrix<T> y = out_proj_.forward(o, ctx ? &ctx->out : nullptr);
    zero_silent_rows(y, qpad, kpad);
    return y;
  }

  // Rows that output the constant 0: padded queries, and every query of a sample without valid keys.
  static void zero_silent_rows(Matrix<T>& m, const Padding& qpad, const Padding& kpad) {
    for (Index b = 0; b < qpad.batch; ++b) {
      const Index from = kpad.length(b) == 0 ? 0 : qpad.length(b);
      if (from < qpad.time) m.middleRows(b * qpad.time + from, qpad.time - from).setZero();
    }
  }

  // softmax(q k^T / sqrt(hd)) v per (sample, head) over the valid block; the rest of the output stays 0.
  Matrix<T> attend(const Matrix<T>& q, const Matrix<T>& k, const Matrix<T>& v, const Padding& qpad,
                   const Padding& kpad, std::vector<Matrix<T>>* probs) const {
    const Index heads = cfg_.heads, tq = qpad.time, tk = kpad.time;
    Matrix<T> o = Matrix<T>::Zero(q.rows(), cfg_.dim);
    if (probs) probs->assign(static_cast<size_t>(qpad.batch * heads), Matrix<T>());
    // Samples split between the compute threads (core/parallel.hpp): each writes only its own rows of o and
    // its own probabilities, so the result does not depend on the split.
    ForkJoin(compute_threads()).split(qpad.batch, [&](Index b0, Index b1, int) {
      Matrix<T> s;
      Eigen::Matrix<T, Eigen::Dynamic, 1> red;  // per-row max, then per-row sum
      for (Index b = b0; b < b1; ++b) {
        const Index lq = qpad.length(b), lk = kpad.length(b);
        if (lq == 0 || lk == 0) continue;
        for (Index h = 0; h < heads; ++h) {
          // s is empty after a move, so what is kept is exactly [lq, lk]
          attend_head(q, k, v, b * tq, lq, b * tk, lk, h, o, s, red);
          if (probs) (*probs)[static_cast<size_t>(b * heads + h)] = std::move(s);
        }
      }
    });
    return o;
  }


  // With P the probabilities and dO the output gradient of one block:
  //   dV = P^T dO,  dP = dO V^T,  dS = P * (dP - rowsum(P * dP)),  dQ = dS K / sqrt(hd),  dK = dS^T Q / sqrt(hd)
  void attend_backward(const Context& ctx, const Matrix<T>& dattn, Matrix<T>& dq, Matrix<T>* dk,
                       Matrix<T>* dv) const {
    const Index heads = cfg_.heads, tq = ctx.qpad.time, tk = ctx.kpad.time;
    const T scale = T(1) / std::sqrt(T(hd_));
    // Samples split as in attend(): each writes only its own rows of dq, dk, dv.
    ForkJoin(compute_threads()).split(ctx.qpad.batch, [&](Index b0, Index b1, int) {
      Matrix<T> dp, ds;
      Eigen::Matrix<T, Eigen::Dynamic, 1> red;
      for (Index b = b0; b < b1; ++b) {
        const Index lq = ctx.qpad.length(b), lk = ctx.kpad.length(b);
        if (lq == 0 || lk == 0) continue;
        for (Index h = 0; h < heads; ++h) {
          const Matrix<T>& p = ctx.probs[static_cast<size_t>(b * heads + h)];
          const auto d_o = dattn.block(b * tq, h * hd_, lq, hd_);
          dp.resize(lq, lk);
          dp.noalias() = d_o * ctx.v.block(b * tk, h * hd_, lk, hd_).transpose();
          if (dv) dv->block(b * tk, h * hd_, lk, hd_).noalias() = p.transpose() * d_o;
          red = (p.array() * dp.array()).rowwise().sum();
          ds = (p.array() * (dp.array().colwise() - red.array())).matrix();
          dq.block(b * tq, h * hd_, lq, hd_).noalias() = (scale * ds) * ctx.k.block(b * tk, h * hd_, lk, hd_);
          if (dk)
            dk->block(b * tk, h * hd_, lk, hd_).noalias() =
                (scale * ds.transpose()) * ctx.q.block(b * tq, h * hd_, lq, hd_);
        }
      }
    });
  }

  AttentionConfig cfg_;
  Index hd_ = 0;
  Linear<T> q_proj_, k_proj_, v_proj_, out_proj_;
  RmsNorm<T> q_norm_, k_norm_;
};

}  // namespace fcm
