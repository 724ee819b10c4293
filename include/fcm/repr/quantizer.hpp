// Token branch: multi-scale residual quantisation with ONE shared codebook (paper §3.2 eq. 1-2, appendix E.2;
// MoMask++'s HR quantiser, docs/repr.md "Token branch").
//
// Per sample b of valid length n (padded rows are never read), with residual r = z_e and f = 0, for each
// scale s in order:
//     m      = max(1, n / s)                       (integer division)
//     r_down = Area(n -> m) r                      [m, D]   (F.interpolate mode='area')
//     k_i    = argmin_k ||r_down_i - e_k||^2       (ties -> lowest index; Gumbel-sampled if asked, below)
//     up     = Linear(m -> n) e_k                  [n, D]   (F.interpolate mode='linear', align_corners=False)
//     r -= up;  f += up;  f_s = f                  (f_s: the cumulative reconstruction after scale s)
// z_q = z_e + sg(f - z_e) on valid rows (straight-through), 0 on padded rows.
// commit = (1/S) sum_s masked_mse(z_e, sg(f_s))    (MoMask++'s form of eq. 2; docs/repr.md says why)
//
// The codebook is not learnt by gradient: it is an EMA of the vectors assigned to each code (MoMask's
// QuantizeEMAReset), updated by the separate non-const update_codebook(ctx, rng). It, and the EMA sums and
// counts, are Parameters with trainable = false so that optimisers and gradient clipping skip them while
// visit_parameters still names them for checkpoints (and the model EMA copies them verbatim).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/resample.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

// When dead codes (EMA count < dead_threshold) are replaced by random batch vectors.
enum class DeadCodeReset {
  Always,           // MoMask: every update
  IfEnoughVectors,  // MoMask++: only when the batch has more than reset_min_vectors_per_code * K vectors
  Never,
};

struct MultiScaleRvqConfig {
  Index codebook_size = 1024;                // appendix E.2
  Index code_dim = 64;                       // appendix E.2
  std::vector<Index> scales = {8, 4, 2, 1};  // HumanML3D, appendix E.2; coarse to fine, each >= 1
  double ema_decay = 0.99;                   // MoMask mu
  double dead_threshold = 1.0;               // MoMask: a code is alive while its EMA count >= 1
  DeadCodeReset reset = DeadCodeReset::IfEnoughVectors;
  double reset_min_vectors_per_code = 5.0;   // MoMask++'s "more than 5 * nb_code vectors"
  double eps = 1e-12;                        // floor of the EMA count in code_sum / code_count
  double sample_temperature = 0.0;           // > 0 with an Rng: Gumbel sampling (MoMask++ trains with 0.5)
};

// Codes of one scale, laid out like a padded batch: sample b owns ids[b*time .. b*time + lengths[b]), where
// lengths[b] = max(1, n_b / s) for n_b > 0 (0 for an empty sample); padded slots hold -1.
struct ScaleCodes {
  Index scale = 1;
  Padding padding;
  std::vector<Index> ids;
};

template <class T>
struct QuantizerOutput {
  Matrix<T> z_q;                  // [B*T, D] straight-through; padded rows 0
  T commit_loss = T(0);
  std::vector<ScaleCodes> codes;  // one per scale, in config order
  double batch_usage = 0.0;       // fraction of the K codes chosen at least once in this batch (all scales)
  double perplexity = 0.0;        // exp(-sum_k p_k log p_k), p = this batch's code frequencies (0 log 0 = 0)
  Index vectors = 0;              // number of quantised r_down rows, all scales
};

struct CodebookUpdateStats {
  bool initialized_now = false;  // this call filled the codebook from the batch (no EMA step)
  Index reset_codes = 0;         // dead codes replaced by batch vectors
  double ema_usage = 0.0;        // fraction of codes with EMA count >= dead_threshold, after the update
};

template <class T>
class MultiScaleRvq {
 public:
  struct Context {
    Padding pad;
    Matrix<T> dcommit;     // [B*T, D] d commit_loss / d z_e (valid rows only)
    Matrix<T> vectors;     // [M, D] every scale's valid r_down rows, scale-major then sample-major
    std::vector<Index> ids;  // [M] their codes
  };

  explicit MultiScaleRvq(const MultiScaleRvqConfig& cfg = {}) : cfg_(cfg) {
    if (cfg_.codebook_size <= 0 || cfg_.code_dim <= 0)
      throw ShapeError("MultiScaleRvq: codebook_size and code_dim must be positive, got " +
                       std::to_string(cfg_.codebook_size) + " and " + std::to_string(cfg_.code_dim));
    if (cfg_.scales.empty()) throw ShapeError("MultiScaleRvq: scales must not be empty");
    for (Index s : cfg_.scales)
      if (s < 1) throw ShapeError("MultiScaleRvq: every scale must be >= 1, got " + std::to_string(s));
    if (!(cfg_.ema_decay >= 0.0 && cfg_.ema_decay < 1.0))
      throw ShapeError("MultiScaleRvq: ema_decay must be in [0, 1), got " + std::to_string(cfg_.ema_decay));
    const Index k = cfg_.codebook_size, d = cfg_.code_dim;
    codebook_ = Parameter<T>("codebook", {k, d}, Init::zeros());
    code_sum_ = Parameter<T>("code_sum", {k, d}, Init::zeros());
    code_count_ = Parameter<T>("code_count", {k}, Init::zeros());
    for (Parameter<T>* p : {&codebook_, &code_sum_, &code_count_}) p->trainable = false;
  }

  // z_e [B*T, D] -> z_q [B*T, D]. rng is used only when sample_temperature > 0 (training-time sampling).
  QuantizerOutput<T> forward(const Matrix<T>& z_e, const Padding& pad, Rng* rng = nullptr,
                             Context* ctx = nullptr) const {
    pad.check_rows("MultiScaleRvq.forward z_e", z_e.rows());
    require_shape("MultiScaleRvq.forward z_e", z_e.rows(), z_e.cols(), -1, cfg_.code_dim);
    const Index rows = z_e.rows(), d = cfg_.code_dim;
    const Index valid = pad.valid_rows();
    const Index n_scales = static_cast<Index>(cfg_.scales.size());
    const Matrix<T>& cb = codebook_.value;
    const RowVector<T> cb_sq = cb.rowwise().squaredNorm().transpose();

    QuantizerOutput<T> out;
    Matrix<T> r = Matrix<T>::Zero(rows, d);
    for (Index b = 0; b < pad.batch; ++b)
      r.middleRows(b * pad.time, pad.length(b)) = z_e.middleRows(b * pad.time, pad.length(b));
    Matrix<T> f = Matrix<T>::Zero(rows, d);
    Matrix<T> commit_dir = Matrix<T>::Zero(rows, d);  // sum_s (z_e - f_s), valid rows
    double commit = 0.0;
    std::vector<Matrix<T>> scale_vectors;
    std::vector<std::vector<Index>> scale_ids;
    std::vector<Index> usage(static_cast<size_t>(cfg_.codebook_size), 0);
    WeightCache weights;

    for (Index s : cfg_.scales) {
      ScaleCodes sc = make_codes_layout(s, pad);
      // Stack every sample's r_down so that the distances are one GEMM per scale.
      Matrix<T> rd(sc.padding.valid_rows(), d);
      std::vector<Index> owner;  // the sample of each row of rd, for its random stream
      for (Index b = 0, o = 0; b < pad.batch; ++b) {
        const Index n = pad.length(b), m = sc.padding.length(b);
        if (n == 0) continue;
        rd.middleRows(o, m).noalias() = weights.get(ResampleMode::Area, n, m) * r.middleRows(b * pad.time, n);
        owner.insert(owner.end(), static_cast<size_t>(m), b);
        o += m;
      }
      const std::vector<Index> ids = nearest(rd, cb, cb_sq, rng, owner);
      for (Index b = 0, o = 0; b < pad.batch; ++b) {
        const Index n = pad.length(b), m = sc.padding.length(b);
        if (n == 0) continue;
        Matrix<T> q(m, d);
        for (Index i = 0; i < m; ++i) {
          const Index k = ids[static_cast<size_t>(o + i)];
          q.row(i) = cb.row(k);
          sc.ids[static_cast<size_t>(b * sc.padding.time + i)] = k;
          ++usage[static_cast<size_t>(k)];
        }
        const Matrix<T> up = weights.get(ResampleMode::Linear, m, n) * q;
        r.middleRows(b * pad.time, n) -= up;
        f.middleRows(b * pad.time, n) += up;
        o += m;
      }
      // Commitment against the cumulative reconstruction f_s, padded rows contributing nothing.
      for (Index b = 0; b < pad.batch; ++b) {
        const Index n = pad.length(b);
        auto diff = z_e.middleRows(b * pad.time, n) - f.middleRows(b * pad.time, n);
        commit += static_cast<double>(diff.squaredNorm());
        commit_dir.middleRows(b * pad.time, n) += diff;
      }
      if (ctx) {
        scale_vectors.push_back(std::move(rd));
        scale_ids.push_back(ids);
      }
      out.codes.push_back(std::move(sc));
    }

    // The whole batch's valid rows when pad is a shard of it (Padding::counted_rows).
    const double denom = static_cast<double>(pad.counted_rows()) * static_cast<double>(d) * static_cast<double>(n_scales);
    out.commit_loss = valid > 0 ? static_cast<T>(commit / denom) : T(0);
    out.z_q = f;  // = z_e + (f - z_e) in value; padded rows of f are 0
    fill_usage_stats(out, usage);

    if (ctx) {
      ctx->pad = pad;
      ctx->dcommit = valid > 0 ? Matrix<T>(commit_dir * static_cast<T>(2.0 / denom)) : Matrix<T>::Zero(rows, d);
      ctx->vectors.resize(out.vectors, d);
      ctx->ids.clear();
      Index o = 0;
      for (size_t i = 0; i < scale_vectors.size(); ++i) {
        ctx->vectors.middleRows(o, scale_vectors[i].rows()) = scale_vectors[i];
        o += scale_vectors[i].rows();
        ctx->ids.insert(ctx->ids.end(), scale_ids[i].begin(), scale_ids[i].end());
      }
    }
    return out;
  }

  // dz_q [B*T, D] -> dz_e = mask * dz_q + commit_weight * d commit / d z_e. No parameter gradient: the
  // codebook is behind stop-gradients in both z_q and the commitment loss.
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dz_q, double commit_weight) const {
    require_shape("MultiScaleRvq.backward dz_q", dz_q.rows(), dz_q.cols(), ctx.pad.rows(), cfg_.code_dim);
    Matrix<T> dz_e = dz_q;
    zero_padding(dz_e, ctx.pad);
    dz_e += static_cast<T>(commit_weight) * ctx.dcommit;
    return dz_e;
  }

  // Codes (one ScaleCodes per scale, as forward returns) -> z_q [B*T, D] = sum_s Linear(m -> n) e_codes.
  Matrix<T> dequantize(const std::vector<ScaleCodes>& codes, const Padding& pad) const {
    if (codes.size() != cfg_.scales.size())
      throw ShapeError("MultiScaleRvq.dequantize: expected codes for " + std::to_string(cfg_.scales.size()) +
                       " scales, got " + std::to_string(codes.size()));
    const Index d = cfg_.code_dim;
    Matrix<T> f = Matrix<T>::Zero(pad.rows(), d);
    WeightCache weights;
    for (size_t si = 0; si < codes.size(); ++si) {
      const ScaleCodes& sc = codes[si];
      const ScaleCodes want = make_codes_layout(cfg_.scales[si], pad);
      if (sc.scale != want.scale || sc.padding.batch != pad.batch || sc.padding.time != want.padding.time ||
          sc.padding.lengths != want.padding.lengths ||
          static_cast<Index>(sc.ids.size()) != want.padding.rows())
        throw ShapeError("MultiScaleRvq.dequantize: codes of scale " + std::to_string(cfg_.scales[si]) +
                         " do not match the padding (want " + std::to_string(pad.batch) + " x " +
                         std::to_string(want.padding.time) + " slots with lengths max(1, n / s))");
      for (Index b = 0; b < pad.batch; ++b) {
        const Index n = pad.length(b), m = want.padding.length(b);
        if (n == 0) continue;
        Matrix<T> q(m, d);
        for (Index i = 0; i < m; ++i) {
          const Index k = sc.ids[static_cast<size_t>(b * want.padding.time + i)];
          if (k < 0 || k >= cfg_.codebook_size)
            throw ShapeError("MultiScaleRvq.dequantize: code " + std::to_string(k) + " at scale " +
                             std::to_string(sc.scale) + " sample " + std::to_string(b) + " outside [0, " +
                             std::to_string(cfg_.codebook_size) + ")");
          q.row(i) = codebook_.value.row(k);
        }
        f.middleRows(b * pad.time, n) += weights.get(ResampleMode::Linear, m, n) * q;
      }
    }
    return f;
  }

  // One EMA step from a training forward's context (MoMask's QuantizeEMAReset on the concatenation of all
  // scales). If the codebook was never initialised (all EMA counts 0), it is filled from the batch instead
  // and no EMA step is taken: the context's codes were chosen against the empty codebook.
  CodebookUpdateStats update_codebook(const Context& ctx, Rng& rng) {
    require_shape("MultiScaleRvq.update_codebook context vectors", ctx.vectors.rows(), ctx.vectors.cols(),
                  static_cast<Index>(ctx.ids.size()), cfg_.code_dim);
    CodebookUpdateStats st;
    const Index kn = cfg_.codebook_size, m = ctx.vectors.rows();
    if (m == 0) {
      st.ema_usage = ema_usage();
      return st;
    }
    if (!initialized()) {
      const Matrix<T> init = tiled_batch(ctx.vectors, rng);
      codebook_.value = init.topRows(kn);
      code_sum_.value = codebook_.value;
      code_count_.value.setOnes();
      st.initialized_now = true;
      st.ema_usage = ema_usage();
      return st;
    }
    Matrix<T> sum_new = Matrix<T>::Zero(kn, cfg_.code_dim);
    RowVector<T> count_new = RowVector<T>::Zero(kn);
    for (Index i = 0; i < m; ++i) {
      const Index k = ctx.ids[static_cast<size_t>(i)];
      if (k < 0 || k >= kn)
        throw ShapeError("MultiScaleRvq.update_codebook: context code " + std::to_string(k) + " outside [0, " +
                         std::to_string(kn) + ")");
      sum_new.row(k) += ctx.vectors.row(i);
      count_new(k) += T(1);
    }
    const T mu = static_cast<T>(cfg_.ema_decay), one_minus = static_cast<T>(1.0 - cfg_.ema_decay);
    code_sum_.value = mu * code_sum_.value + one_minus * sum_new;
    code_count_.value = mu * code_count_.value + one_minus * count_new;

    const bool reset = cfg_.reset == DeadCodeReset::Always ||
                       (cfg_.reset == DeadCodeReset::IfEnoughVectors &&
                        static_cast<double>(m) > cfg_.reset_min_vectors_per_code * static_cast<double>(kn));
    const Matrix<T> rand = reset ? tiled_batch(ctx.vectors, rng) : Matrix<T>();
    for (Index k = 0; k < kn; ++k) {
      const T c = code_count_.value(0, k);
      if (reset && static_cast<double>(c) < cfg_.dead_threshold) {
        codebook_.value.row(k) = rand.row(static_cast<Index>(rng.below(static_cast<std::uint64_t>(rand.rows()))));
        ++st.reset_codes;
      } else {
        codebook_.value.row(k) = code_sum_.value.row(k) / std::max(c, static_cast<T>(cfg_.eps));
      }
    }
    st.ema_usage = ema_usage();
    return st;
  }

  // The context of a whole batch from its shards' (data-parallel training, fcm/train/data_parallel.hpp), in
  // batch order: vectors and ids in the order one forward over the whole batch lists them (scale-major,
  // then sample-major), so that update_codebook adds the same rows in the same order and a restart draws
  // the same rows. Only what update_codebook reads is filled (pad, vectors, ids).
  Context merge_contexts(const std::vector<Context>& shards) const {
    Context out;
    std::vector<Index> lengths;
    Index time = 0, rows = 0;
    for (const Context& c : shards) {
      lengths.insert(lengths.end(), c.pad.lengths.begin(), c.pad.lengths.end());
      time = std::max(time, c.pad.time);
      rows += c.vectors.rows();
    }
    out.pad = Padding(time, std::move(lengths));
    out.vectors.resize(rows, cfg_.code_dim);
    out.ids.reserve(static_cast<size_t>(rows));
    std::vector<Index> at(shards.size(), 0);  // each shard's next row
    Index o = 0;
    for (Index s : cfg_.scales)
      for (size_t i = 0; i < shards.size(); ++i) {
        const Context& c = shards[i];
        const Index m = make_codes_layout(s, c.pad).padding.valid_rows();
        if (at[i] + m > c.vectors.rows() || c.vectors.rows() != static_cast<Index>(c.ids.size()))
          throw ShapeError("MultiScaleRvq.merge_contexts: shard " + std::to_string(i) + " holds " +
                           std::to_string(c.vectors.rows()) + " vectors, fewer than its padding's scales need");
        out.vectors.middleRows(o, m) = c.vectors.middleRows(at[i], m);
        out.ids.insert(out.ids.end(), c.ids.begin() + at[i], c.ids.begin() + at[i] + m);
        at[i] += m;
        o += m;
      }
    return out;
  }

  // The batch statistics (batch_usage, perplexity, vectors) of the codes `ids` (a merged context's).
  QuantizerOutput<T> usage_of(const std::vector<Index>& ids) const {
    std::vector<Index> usage(static_cast<size_t>(cfg_.codebook_size), 0);
    for (Index k : ids)
      if (k >= 0 && k < cfg_.codebook_size) ++usage[static_cast<size_t>(k)];
    QuantizerOutput<T> out;
    fill_usage_stats(out, usage);
    return out;
  }

  // Sets the codebook and marks it initialised (EMA sums = codebook, counts = 1, as MoMask's first batch).
  void set_codebook(const Matrix<T>& codebook) {
    require_shape("MultiScaleRvq.set_codebook codebook", codebook.rows(), codebook.cols(), cfg_.codebook_size,
                  cfg_.code_dim);
    codebook_.value = codebook;
    code_sum_.value = codebook;
    code_count_.value.setOnes();
  }

  // Initialised once any EMA count is positive (counts decay geometrically but never reach 0).
  bool initialized() const { return (code_count_.value.array() > T(0)).any(); }

  double ema_usage() const {
    Index alive = 0;
    for (Index k = 0; k < cfg_.codebook_size; ++k)
      if (static_cast<double>(code_count_.value(0, k)) >= cfg_.dead_threshold) ++alive;
    return static_cast<double>(alive) / static_cast<double>(cfg_.codebook_size);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + codebook_.name, codebook_);
    f(prefix + code_sum_.name, code_sum_);
    f(prefix + code_count_.name, code_count_);
  }

  const MultiScaleRvqConfig& config() const { return cfg_; }
  const Matrix<T>& codebook() const { return codebook_.value; }      // [K, D]
  const Matrix<T>& code_sum() const { return code_sum_.value; }      // [K, D]
  const Matrix<T>& code_count() const { return code_count_.value; }  // [1, K]
  Parameter<T>& codebook_parameter() { return codebook_; }
  Parameter<T>& code_sum_parameter() { return code_sum_; }
  Parameter<T>& code_count_parameter() { return code_count_; }

 private:
  ScaleCodes make_codes_layout(Index s, const Padding& pad) const {
    std::vector<Index> lengths(static_cast<size_t>(pad.batch));
    for (Index b = 0; b < pad.batch; ++b) lengths[static_cast<size_t>(b)] = pad.length(b) > 0 ? std::max<Index>(1, pad.length(b) / s) : 0;
    const Index time = pad.time > 0 ? std::max<Index>(1, pad.time / s) : 0;
    ScaleCodes sc;
    sc.scale = s;
    sc.padding = Padding(time, std::move(lengths));
    sc.ids.assign(static_cast<size_t>(sc.padding.rows()), -1);
    return sc;
  }

  // Resampling maps depend only on (mode, n, m); a batch has few distinct lengths, so each call keeps a
  // small cache (local to the call: forward is const and re-entrant).
  class WeightCache {
   public:
    const Matrix<T>& get(ResampleMode mode, Index t_in, Index t_out) {
      auto key = std::make_tuple(mode == ResampleMode::Area ? 0 : 1, t_in, t_out);
      auto it = cache_.find(key);
      if (it == cache_.end())
        it = cache_.emplace(key, resample_weights(mode, t_in, t_out).template cast<T>()).first;
      return it->second;
    }

   private:
    std::map<std::tuple<int, Index, Index>, Matrix<T>> cache_;
  };

  // Row-wise argmin of ||x||^2 - 2 x e_k + ||e_k||^2 (the ||x||^2 term is dropped: constant per row), strict
  // '<' so that ties go to the lowest index. With a temperature and an Rng: argmax(-dist / temp + Gumbel).
  // owner[i]: the sample of row i (its stream, Rng::sample).
  std::vector<Index> nearest(const Matrix<T>& x, const Matrix<T>& cb, const RowVector<T>& cb_sq, Rng* rng,
                             const std::vector<Index>& owner) const {
    std::vector<Index> ids(static_cast<size_t>(x.rows()), 0);
    if (x.rows() == 0) return ids;
    Matrix<T> dist(x.rows(), cb.rows());
    dist.noalias() = x * cb.transpose();
    dist = (dist * T(-2)).rowwise() + cb_sq;
    const bool sample = rng != nullptr && cfg_.sample_temperature > 0.0;
    for (Index i = 0; i < x.rows(); ++i) {
      double best = std::numeric_limits<double>::infinity();
      Index arg = 0;
      Rng* stream = sample ? &rng->sample(owner[static_cast<size_t>(i)]) : nullptr;
      for (Index k = 0; k < cb.rows(); ++k) {
        double v = static_cast<double>(dist(i, k));
        if (sample) {
          double u = stream->uniform();
          while (u <= 0.0) u = stream->uniform();
          v = v / cfg_.sample_temperature + std::log(-std::log(u));  // -(-v/temp + Gumbel)
        }
        if (v < best) {
          best = v;
          arg = k;
        }
      }
      ids[static_cast<size_t>(i)] = arg;
    }
    return ids;
  }

  void fill_usage_stats(QuantizerOutput<T>& out, const std::vector<Index>& usage) const {
    Index total = 0, used = 0;
    for (Index c : usage) {
      total += c;
      used += c > 0 ? 1 : 0;
    }
    out.vectors = total;
    out.batch_usage = static_cast<double>(used) / static_cast<double>(cfg_.codebook_size);
    double h = 0.0;
    for (Index c : usage)
      if (c > 0) {
        const double p = static_cast<double>(c) / static_cast<double>(total);
        h -= p * std::log(p);
      }
    out.perplexity = total > 0 ? std::exp(h) : 0.0;
  }

  // MoMask's _tile: the batch vectors, repeated with N(0, (0.01/sqrt(D))^2) noise when there are fewer than
  // K of them, so that every code gets a distinct start.
  Matrix<T> tiled_batch(const Matrix<T>& x, Rng& rng) const {
    const Index kn = cfg_.codebook_size;
    if (x.rows() >= kn) return x;
    const Index repeats = (kn + x.rows() - 1) / x.rows();
    const double stddev = 0.01 / std::sqrt(static_cast<double>(cfg_.code_dim));
    Matrix<T> out(repeats * x.rows(), x.cols());
    for (Index r = 0; r < repeats; ++r) out.middleRows(r * x.rows(), x.rows()) = x;
    for (Index i = 0; i < out.size(); ++i) out.data()[i] += static_cast<T>(rng.normal(0.0, stddev));
    return out;
  }

  MultiScaleRvqConfig cfg_;
  Parameter<T> codebook_;
  Parameter<T> code_sum_;
  Parameter<T> code_count_;
};

}  // namespace fcm
