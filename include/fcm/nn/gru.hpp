// GRU and bidirectional GRU over padded batches: torch.nn.GRU's equations, parameter layout and names, with
// each sample run over its own valid rows only (torch with pack_padded_sequence).
//
// For one direction, at each step with input row x_t and previous state h (gate order r, z, n as torch):
//   r  = sigmoid(W_ir x_t + b_ir + W_hr h + b_hr)
//   z  = sigmoid(W_iz x_t + b_iz + W_hz h + b_hz)
//   n  = tanh(W_in x_t + b_in + r * (W_hn h + b_hn))
//   h' = (1 - z) * n + z * h
// weight_ih [3H, I] and weight_hh [3H, H] stack the r, z, n blocks as rows, bias_ih and bias_hh are [3H].
//
// Computation. The input projection x W_ih^T + b_ih of every row of the batch is one GEMM; the recurrent part
// is one [n_active, H] x [H, 3H] GEMM per step over the samples still running. To make those a contiguous
// block, the state is kept with the samples sorted by length, longest first (what pack_padded_sequence does):
// at step s the running samples are the first n_active rows. Backward (through time) mirrors it: a per-step
// GEMM for the state gradient, and one GEMM each for dx, dW_ih and dW_hh over the whole batch at the end.
//
// Padding. Sample b runs over rows 0 .. lengths[b]-1 of its block, forward from row 0 or (reverse) from its
// last valid row back to row 0; padded input rows are never read, padded output rows are exactly 0 and their
// upstream gradient is ignored, padded rows of dx are 0. The final state of a sample is its state after its
// last step (for reverse: after row 0); a sample of length 0 runs no step and its final state is h0.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

struct GruConfig {
  Index input = 0;
  Index hidden = 0;
  bool bias = true;       // bias_ih and bias_hh (torch's bias=)
  bool learn_h0 = false;  // a learned initial state h0 [1, H] broadcast over the batch (the T2M evaluator's); else 0
  bool reverse = false;   // run each sample from its last valid row back to row 0 (the backward direction)
};

// What a GRU returns: every hidden state and the final state of each sample.
template <class T>
struct GruOutput {
  Matrix<T> y;     // [B*T, H] (BiGru: [B*T, 2H]); padded rows 0
  Matrix<T> last;  // [B, H]   (BiGru: [B, 2H])
};

template <class T>
class Gru {
 public:
  struct Context {
    Padding pad;
    Matrix<T> x;       // [B*T, I], padded rows zeroed: dW_ih needs it
    Matrix<T> y;       // [B*T, H]: the states; y at the previous step is h_{t-1} for dz and dW_hh
    Matrix<T> gates;   // [B*T, 3H]: r, z, n at each valid row
    Matrix<T> hn;      // [B*T, H]: W_hn h_{t-1} + b_hn at each valid row (what r multiplies), for dr
    RowVector<T> h0;   // [1, H]: the initial state this forward used (a copy: the parameter may change)
  };

  Gru() = default;
  explicit Gru(const GruConfig& cfg)
      : cfg_(checked(cfg)),
        weight_ih_("weight_ih" + suffix(cfg), {3 * cfg.hidden, cfg.input}, torch_init(cfg)),
        weight_hh_("weight_hh" + suffix(cfg), {3 * cfg.hidden, cfg.hidden}, torch_init(cfg)),
        bias_ih_("bias_ih" + suffix(cfg), {cfg.bias ? 3 * cfg.hidden : 0}, torch_init(cfg)),
        bias_hh_("bias_hh" + suffix(cfg), {cfg.bias ? 3 * cfg.hidden : 0}, torch_init(cfg)),
        h0_("h0" + suffix(cfg), {1, cfg.learn_h0 ? cfg.hidden : 0}, Init::normal(1.0)) {}

  // x [B*T, I] with pad (B samples padded to T) -> y [B*T, H], last [B, H]
  GruOutput<T> forward(const Matrix<T>& x, const Padding& pad, Context* ctx = nullptr) const {
    require_shape("Gru.forward input", x.rows(), x.cols(), pad.rows(), cfg_.input);
    const Index H = cfg_.hidden, B = pad.batch;
    const std::vector<Index> order = by_length(pad);
    const RowVector<T> h0 = initial_state();

    Matrix<T> gx(x.rows(), 3 * H);  // [B*T, 3H] = x W_ih^T + b_ih, every row at once
    gx.noalias() = x * weight_ih_.value.transpose();
    if (cfg_.bias) gx.rowwise() += bias_ih_.value.row(0);

    GruOutput<T> out{Matrix<T>::Zero(x.rows(), H), Matrix<T>(B, H)};
    Matrix<T> gates, hn;
    if (ctx) {
      gates = Matrix<T>::Zero(x.rows(), 3 * H);
      hn = Matrix<T>::Zero(x.rows(), H);
    }
    Matrix<T> h = h0.replicate(B, 1);  // [B, H], row i = sample order[i]
    Matrix<T> gh(B, 3 * H);
    Array r(H), z(H), n(H);
    for (Index s = 0, active = B; s < pad.time; ++s) {
      while (active > 0 && pad.length(order[static_cast<size_t>(active - 1)]) <= s) --active;
      if (active == 0) break;
      auto gha = gh.topRows(active);  // [active, 3H] = h W_hh^T + b_hh
      gha.noalias() = h.topRows(active) * weight_hh_.value.transpose();
      if (cfg_.bias) gha.rowwise() += bias_hh_.value.row(0);
      for (Index i = 0; i < active; ++i) {
        const Index row = row_of(pad, order[static_cast<size_t>(i)], s);
        const auto a = gx.row(row).array();
        const auto g = gh.row(i).array();
        r = T(1) / (T(1) + (-(a.segment(0, H) + g.segment(0, H))).exp());
        z = T(1) / (T(1) + (-(a.segment(H, H) + g.segment(H, H))).exp());
        n = (a.segment(2 * H, H) + r * g.segment(2 * H, H)).tanh();
        h.row(i).array() = (T(1) - z) * n + z * h.row(i).array();  // elementwise: no aliasing
        out.y.row(row) = h.row(i);
        if (ctx) {
          gates.row(row) << r.matrix(), z.matrix(), n.matrix();
          hn.row(row) = gh.row(i).segment(2 * H, H);
        }
      }
    }
    for (Index i = 0; i < B; ++i) out.last.row(order[static_cast<size_t>(i)]) = h.row(i);
    if (ctx) {
      Matrix<T> xm = x;  // padded rows zeroed: dW_ih = dgx^T x must not see a NaN there (0 * NaN)
      zero_padding(xm, pad);
      *ctx = Context{pad, std::move(xm), out.y, std::move(gates), std::move(hn), h0};
    }
    return out;
  }

  // dy [B*T, H] (gradient of y; its padded rows are ignored) and dlast [B, H] (of the final states); either may
  // be an empty matrix for "no gradient". Returns dx [B*T, I] (padded rows 0); adds to dW_ih, dW_hh, the
  // biases and, when learned, dh0 (summed over the batch).
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy, const Matrix<T>& dlast) {
    const Padding& pad = ctx.pad;
    const Index H = cfg_.hidden, B = pad.batch, N = pad.rows();
    if (dy.size() != 0) require_shape("Gru.backward gradient of y", dy.rows(), dy.cols(), N, H);
    if (dlast.size() != 0) require_shape("Gru.backward gradient of last", dlast.rows(), dlast.cols(), B, H);
    require_shape("Gru.backward context", ctx.x.rows(), ctx.x.cols(), N, cfg_.input);
    const std::vector<Index> order = by_length(pad);

    Matrix<T> dgx = Matrix<T>::Zero(N, 3 * H);  // gradient of x W_ih^T + b_ih
    Matrix<T> dgh = Matrix<T>::Zero(N, 3 * H);  // gradient of h_{t-1} W_hh^T + b_hh
    Matrix<T> hprev = Matrix<T>::Zero(N, H);    // h_{t-1} at each valid row, for dW_hh
    Matrix<T> dh = Matrix<T>::Zero(B, H);       // carried state gradient, row i = sample order[i]
    if (dlast.size() != 0)
      for (Index i = 0; i < B; ++i) dh.row(i) = dlast.row(order[static_cast<size_t>(i)]);
    Matrix<T> step(B, 3 * H);  // dgh of the running samples, sorted: the per-step GEMM's left side
    Matrix<T> dprev(B, H);
    Array dar(H), daz(H), dan(H);
    for (Index s = pad.time - 1; s >= 0; --s) {
      Index active = 0;
      while (active < B && pad.length(order[static_cast<size_t>(active)]) > s) ++active;
      if (active == 0) continue;
      for (Index i = 0; i < active; ++i) {
        const Index b = order[static_cast<size_t>(i)];
        const Index row = row_of(pad, b, s);
        if (dy.size() != 0) dh.row(i) += dy.row(row);
        if (s == 0)
          hprev.row(row) = ctx.h0;
        else
          hprev.row(row) = ctx.y.row(row_of(pad, b, s - 1));
        const auto g = ctx.gates.row(row).array();
        const auto r = g.segment(0, H), z = g.segment(H, H), n = g.segment(2 * H, H);
        const auto d = dh.row(i).array();
        dan = d * (T(1) - z) * (T(1) - n * n);                    // through n = tanh(a_n)
        daz = d * (hprev.row(row).array() - n) * z * (T(1) - z);  // through z = sigmoid(a_z)
        dar = dan * ctx.hn.row(row).array() * r * (T(1) - r);     // a_n holds r * hn
        dgx.row(row) << dar.matrix(), daz.matrix(), dan.matrix();
        step.row(i) << dar.matrix(), daz.matrix(), (dan * r).matrix();  // hn enters a_n as r * hn
        dgh.row(row) = step.row(i);
        dprev.row(i).array() = d * z;  // h' = ... + z h
      }
      dprev.topRows(active).noalias() += step.topRows(active) * weight_hh_.value;
      dh.topRows(active) = dprev.topRows(active);
    }
    // dh now holds dL/dh0 of every sample.
    weight_ih_.grad.noalias() += dgx.transpose() * ctx.x;
    weight_hh_.grad.noalias() += dgh.transpose() * hprev;
    if (cfg_.bias) {
      bias_ih_.grad.row(0) += dgx.colwise().sum();
      bias_hh_.grad.row(0) += dgh.colwise().sum();
    }
    if (cfg_.learn_h0) h0_.grad.row(0) += dh.colwise().sum();
    Matrix<T> dx(N, cfg_.input);
    dx.noalias() = dgx * weight_ih_.value;
    return dx;
  }

  // torch's names for this direction of layer 0: weight_ih_l0, ... (reverse: weight_ih_l0_reverse, ...), so a
  // torch.nn.GRU state_dict maps 1:1; the learned initial state is h0_l0 (h0_l0_reverse), not a torch name.
  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + weight_ih_.name, weight_ih_);
    f(prefix + weight_hh_.name, weight_hh_);
    if (cfg_.bias) {
      f(prefix + bias_ih_.name, bias_ih_);
      f(prefix + bias_hh_.name, bias_hh_);
    }
    if (cfg_.learn_h0) f(prefix + h0_.name, h0_);
  }

  const GruConfig& config() const { return cfg_; }
  Parameter<T>& weight_ih() { return weight_ih_; }
  Parameter<T>& weight_hh() { return weight_hh_; }
  Parameter<T>& bias_ih() { return bias_ih_; }
  Parameter<T>& bias_hh() { return bias_hh_; }
  Parameter<T>& h0() { return h0_; }  // [1, H]; [1, 0] when not learned

 private:
  // Before any Parameter is sized from it (a negative size would be a bad_alloc, not this message).
  static const GruConfig& checked(const GruConfig& cfg) {
    if (cfg.input <= 0 || cfg.hidden <= 0)
      throw ConfigError("Gru: input and hidden must be positive, got input=" + std::to_string(cfg.input) +
                        " hidden=" + std::to_string(cfg.hidden));
    return cfg;
  }
  static std::string suffix(const GruConfig& cfg) { return cfg.reverse ? "_l0_reverse" : "_l0"; }
  // torch.nn.GRU's reset_parameters: every weight and bias ~ U(-1/sqrt(H), 1/sqrt(H)).
  static Init torch_init(const GruConfig& cfg) {
    const double k = cfg.hidden > 0 ? 1.0 / std::sqrt(static_cast<double>(cfg.hidden)) : 0.0;
    return Init::uniform(-k, k);
  }

  RowVector<T> initial_state() const {
    if (cfg_.learn_h0) return h0_.value.row(0);
    return RowVector<T>::Zero(cfg_.hidden);
  }

  // Samples by length, longest first (ties by index): the running samples of every step are a prefix.
  static std::vector<Index> by_length(const Padding& pad) {
    std::vector<Index> order(static_cast<size_t>(pad.batch));
    std::iota(order.begin(), order.end(), Index(0));
    std::stable_sort(order.begin(), order.end(), [&](Index a, Index b) { return pad.length(a) > pad.length(b); });
    return order;
  }

  // The batch row sample b reads at its step s (s < length(b)).
  Index row_of(const Padding& pad, Index b, Index s) const {
    return b * pad.time + (cfg_.reverse ? pad.length(b) - 1 - s : s);
  }

  using Array = Eigen::Array<T, 1, Eigen::Dynamic>;

  GruConfig cfg_;
  Parameter<T> weight_ih_, weight_hh_, bias_ih_, bias_hh_, h0_;
};

struct BiGruConfig {
  Index input = 0;
  Index hidden = 0;  // per direction: outputs are 2 * hidden wide
  bool bias = true;
  bool learn_h0 = false;  // one learned initial state per direction (the T2M evaluator's `hidden` [2, 1, H])
};

// torch.nn.GRU(bidirectional=True): a forward and a reverse Gru over the same input. Outputs side by side
// [forward | reverse] per row; final states [forward's last | reverse's last] (torch's h_n[0], h_n[1]), the
// evaluator's "concatenated last states".
template <class T>
class BiGru {
 public:
  struct Context {
    typename Gru<T>::Context fwd, bwd;
  };

  BiGru() = default;
  explicit BiGru(const BiGruConfig& cfg)
      : cfg_(cfg),
        fwd_(GruConfig{cfg.input, cfg.hidden, cfg.bias, cfg.learn_h0, false}),
        bwd_(GruConfig{cfg.input, cfg.hidden, cfg.bias, cfg.learn_h0, true}) {}

  // x [B*T, I] -> y [B*T, 2H], last [B, 2H]
  GruOutput<T> forward(const Matrix<T>& x, const Padding& pad, Context* ctx = nullptr) const {
    GruOutput<T> f = fwd_.forward(x, pad, ctx ? &ctx->fwd : nullptr);
    GruOutput<T> r = bwd_.forward(x, pad, ctx ? &ctx->bwd : nullptr);
    const Index H = cfg_.hidden;
    GruOutput<T> out{Matrix<T>(x.rows(), 2 * H), Matrix<T>(pad.batch, 2 * H)};
    out.y << f.y, r.y;
    out.last << f.last, r.last;
    return out;
  }

  // dy [B*T, 2H], dlast [B, 2H] (either empty for none) -> dx [B*T, I]; accumulates both directions' gradients.
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy, const Matrix<T>& dlast) {
    const Index H = cfg_.hidden;
    if (dy.size() != 0)
      require_shape("BiGru.backward gradient of y", dy.rows(), dy.cols(), ctx.fwd.pad.rows(), 2 * H);
    if (dlast.size() != 0)
      require_shape("BiGru.backward gradient of last", dlast.rows(), dlast.cols(), ctx.fwd.pad.batch, 2 * H);
    auto half = [&](const Matrix<T>& m, Index c) { return m.size() == 0 ? Matrix<T>() : Matrix<T>(m.middleCols(c, H)); };
    Matrix<T> dx = fwd_.backward(ctx.fwd, half(dy, 0), half(dlast, 0));
    dx += bwd_.backward(ctx.bwd, half(dy, H), half(dlast, H));
    return dx;
  }

  // torch's names: weight_ih_l0, weight_hh_l0, bias_ih_l0, bias_hh_l0, then the same with _reverse (the
  // order of torch's state_dict); the learned initial states h0_l0 and h0_l0_reverse after their direction's.
  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    fwd_.visit_parameters(f, prefix);
    bwd_.visit_parameters(f, prefix);
  }

  const BiGruConfig& config() const { return cfg_; }
  Gru<T>& forward_direction() { return fwd_; }
  Gru<T>& reverse_direction() { return bwd_; }

 private:
  BiGruConfig cfg_;
  Gru<T> fwd_, bwd_;
};

}  // namespace fcm
