// adaLN (DiT): per-sample shift, scale and gate vectors computed from the conditioning, broadcast over time.
//
//   modulate(x, shift, scale, T) = x * (1 + scale_b) + shift_b     x [B*T, D], shift/scale [B, D]
//   gate(y, g, T)                = g_b * y                          y [B*T, D], g [B, D]
//   AdaLnModulation(c)           = Linear(SiLU(c)) -> [B, chunks*D], zero-initialised (adaLN-Zero)
//
// modulate and gate treat every row alike, padded or not: the caller keeps padding zero where it matters
// (e.g. zero_padding on the block output), and a padded row's upstream gradient must be 0 for the shift,
// scale and gate gradients to ignore it (every fcm layer already returns 0 there).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/activation.hpp"
#include "fcm/nn/linear.hpp"

#include <string>

namespace fcm::inline FCM_ABI {

namespace detail {
// x [B*T, D] against a per-sample [B, D]; returns B.
template <class T>
Index check_adaln_per_sample(const std::string& what, const Matrix<T>& x, const Matrix<T>& per_sample,
                             const std::string& arg, Index time) {
  if (time <= 0) throw ShapeError(what + ": time must be positive, got " + std::to_string(time));
  if (x.rows() % time != 0)
    throw ShapeError(what + ": input has " + std::to_string(x.rows()) + " rows, not a multiple of time " +
                     std::to_string(time));
  require_shape(what + " " + arg + " (one row per sample of the " + shape_of(x) + " input, time " +
                    std::to_string(time) + ")",
                per_sample.rows(), per_sample.cols(), x.rows() / time, x.cols());
  return per_sample.rows();
}
}  // namespace detail

template <class T>
struct ModulateContext {
  Matrix<T> x;      // [B*T, D]: dscale needs it
  Matrix<T> scale;  // [B, D]: dx needs it
  Index time = 0;
};

template <class T>
struct ModulateGrads {
  Matrix<T> dx;      // [B*T, D]
  Matrix<T> dshift;  // [B, D]
  Matrix<T> dscale;  // [B, D]
};

// x [B*T, D], shift [B, D], scale [B, D] -> [B*T, D]
template <class T>
Matrix<T> modulate(const Matrix<T>& x, const Matrix<T>& shift, const Matrix<T>& scale, Index time,
                   ModulateContext<T>* ctx = nullptr) {
  const Index batch = detail::check_adaln_per_sample("modulate", x, shift, "shift", time);
  detail::check_adaln_per_sample("modulate", x, scale, "scale", time);
  Matrix<T> y(x.rows(), x.cols());
  for (Index b = 0; b < batch; ++b)
    y.middleRows(b * time, time) =
        ((x.middleRows(b * time, time).array().rowwise() * (scale.row(b).array() + T(1))).rowwise() +
         shift.row(b).array())
            .matrix();
  if (ctx) {
    ctx->x = x;
    ctx->scale = scale;
    ctx->time = time;
  }
  return y;
}

// dy [B*T, D] -> dx = dy * (1 + scale_b), dshift_b = sum_t dy, dscale_b = sum_t dy * x
template <class T>
ModulateGrads<T> modulate_backward(const ModulateContext<T>& ctx, const Matrix<T>& dy) {
  require_shape("modulate_backward gradient", dy.rows(), dy.cols(), ctx.x.rows(), ctx.x.cols());
  const Index batch = ctx.scale.rows(), time = ctx.time;
  ModulateGrads<T> g;
  g.dx.resize(dy.rows(), dy.cols());
  g.dshift.resize(batch, dy.cols());
  g.dscale.resize(batch, dy.cols());
  for (Index b = 0; b < batch; ++b) {
    const auto d = dy.middleRows(b * time, time);
    g.dx.middleRows(b * time, time) = (d.array().rowwise() * (ctx.scale.row(b).array() + T(1))).matrix();
    g.dshift.row(b) = d.colwise().sum();
    g.dscale.row(b) = (d.array() * ctx.x.middleRows(b * time, time).array()).colwise().sum().matrix();
  }
  return g;
}

template <class T>
struct GateContext {
  Matrix<T> y;  // [B*T, D]: dg needs it
  Matrix<T> g;  // [B, D]: dy needs it
  Index time = 0;
};

template <class T>
struct GateGrads {
  Matrix<T> dy;  // [B*T, D]
  Matrix<T> dg;  // [B, D]
};

// y [B*T, D], g [B, D] -> g_b * y
template <class T>
Matrix<T> gate(const Matrix<T>& y, const Matrix<T>& g, Index time, GateContext<T>* ctx = nullptr) {
  const Index batch = detail::check_adaln_per_sample("gate", y, g, "g", time);
  Matrix<T> out(y.rows(), y.cols());
  for (Index b = 0; b < batch; ++b)
    out.middleRows(b * time, time) = (y.middleRows(b * time, time).array().rowwise() * g.row(b).array()).matrix();
  if (ctx) {
    ctx->y = y;
    ctx->g = g;
    ctx->time = time;
  }
  return out;
}

// dout [B*T, D] -> dy = dout * g_b, dg_b = sum_t dout * y
template <class T>
GateGrads<T> gate_backward(const GateContext<T>& ctx, const Matrix<T>& dout) {
  require_shape("gate_backward gradient", dout.rows(), dout.cols(), ctx.y.rows(), ctx.y.cols());
  const Index batch = ctx.g.rows(), time = ctx.time;
  GateGrads<T> r;
  r.dy.resize(dout.rows(), dout.cols());
  r.dg.resize(batch, dout.cols());
  for (Index b = 0; b < batch; ++b) {
    const auto d = dout.middleRows(b * time, time);
    r.dy.middleRows(b * time, time) = (d.array().rowwise() * ctx.g.row(b).array()).matrix();
    r.dg.row(b) = (d.array() * ctx.y.middleRows(b * time, time).array()).colwise().sum().matrix();
  }
  return r;
}

struct AdaLnModulationConfig {
  Index cond_dim = 0;  // width of the conditioning vector c
  Index dim = 0;       // width of each chunk (the block's model width)
  Index chunks = 0;    // e.g. 6 for a DiT block (shift, scale, gate for attention and MLP), 2 for a final layer
};

// c [B, cond_dim] -> Linear(SiLU(c)) [B, chunks*dim]; chunk i is columns i*dim .. (i+1)*dim - 1, as
// torch.chunk(chunks, dim=1). The linear layer starts at zero so every modulated block starts as the
// identity (adaLN-Zero). Parameters: "linear.weight" [chunks*dim, cond_dim], "linear.bias" [chunks*dim]
// (DiT's nn.Sequential(SiLU, Linear) calls them "1.weight", "1.bias").
template <class T>
class AdaLnModulation {
 public:
  struct Context {
    typename Silu<T>::Context act;
    typename Linear<T>::Context linear;
  };

  AdaLnModulation() = default;
  explicit AdaLnModulation(const AdaLnModulationConfig& cfg) : cfg_(validated(cfg)),
        linear_(LinearConfig{cfg.cond_dim, cfg.chunks * cfg.dim, true, true}) {}

  // c [B, cond_dim] -> [B, chunks*dim]
  Matrix<T> forward(const Matrix<T>& c, Context* ctx = nullptr) const {
    require_shape("AdaLnModulation.forward c", c.rows(), c.cols(), -1, cfg_.cond_dim);
    return linear_.forward(act_.forward(c, ctx ? &ctx->act : nullptr), ctx ? &ctx->linear : nullptr);
  }

  Index out_width() const { return cfg_.chunks * cfg_.dim; }  // chunks * dim

  // Inference: silu_c = SiLU(c) [B, cond_dim], computed once by a caller with several modulations of the
  // same c, -> out [B, chunks*dim] (a reused buffer). Equals forward(c).
  void forward_activated_into(const Matrix<T>& silu_c, Matrix<T>& out) const {
    require_shape("AdaLnModulation.forward SiLU(c)", silu_c.rows(), silu_c.cols(), -1, cfg_.cond_dim);
    linear_.forward_into(silu_c, out);
  }

  // dout [B, chunks*dim] -> dc [B, cond_dim]
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dout) {
    return act_.backward(ctx.act, linear_.backward(ctx.linear, dout));
  }

  // out [B, chunks*dim] -> chunk i [B, dim]
  Matrix<T> chunk(const Matrix<T>& out, Index i) const {
    check_chunk("chunk", out, i);
    return out.middleCols(i * cfg_.dim, cfg_.dim);
  }

  // Adds the gradient of chunk i into dout [B, chunks*dim]; an empty dout is first made zeros of the right
  // shape, so a caller can start from `Matrix<T> dout;` and add the chunks it used.
  void add_chunk_grad(Matrix<T>& dout, Index i, const Matrix<T>& dchunk) const {
    if (dout.size() == 0) dout = Matrix<T>::Zero(dchunk.rows(), cfg_.chunks * cfg_.dim);
    check_chunk("add_chunk_grad", dout, i);
    require_shape("AdaLnModulation.add_chunk_grad dchunk", dchunk.rows(), dchunk.cols(), dout.rows(), cfg_.dim);
    dout.middleCols(i * cfg_.dim, cfg_.dim) += dchunk;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    linear_.visit_parameters(f, prefix + "linear.");
  }
  const AdaLnModulationConfig& config() const { return cfg_; }
  Linear<T>& linear() { return linear_; }

 private:
  static AdaLnModulationConfig validated(const AdaLnModulationConfig& cfg) {
    if (cfg.cond_dim <= 0 || cfg.dim <= 0 || cfg.chunks <= 0)
      throw ShapeError("AdaLnModulation: cond_dim, dim and chunks must be positive, got cond_dim=" +
                       std::to_string(cfg.cond_dim) + " dim=" + std::to_string(cfg.dim) +
                       " chunks=" + std::to_string(cfg.chunks));
    return cfg;
  }
  void check_chunk(const char* fn, const Matrix<T>& out, Index i) const {
    const std::string what = std::string("AdaLnModulation.") + fn;
    require_shape(what + " modulation matrix", out.rows(), out.cols(), -1, cfg_.chunks * cfg_.dim);
    if (i < 0 || i >= cfg_.chunks)
      throw ShapeError(what + ": chunk index " + std::to_string(i) + " outside [0, " + std::to_string(cfg_.chunks) +
                       ")");
  }

  AdaLnModulationConfig cfg_;
  Silu<T> act_;
  Linear<T> linear_;
};

}  // namespace fcm
