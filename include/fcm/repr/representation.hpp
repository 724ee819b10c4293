// The motion representation z_gt from the encoder's latent frames h (§3.2-3.3, Table 3), composed at
// compile time from a Quantizer, a LatentBranch and a Coupling (concepts.hpp; docs/repr.md):
//
//   Hybrid<Q, G, C>   z = C(Q(Linear_{d_model -> 64} h), G(h))      64 + 192 = 256   (the paper's model)
//   LatentOnly<G>     z = G(h)                                      256              (Table 3 "Latent")
//   TokenOnly<Q>      z = Q(Linear_{d_model -> 256} h)              256              (Table 3 "Token")
//
// Every representation: forward(h [B*n, d_model], Padding, Rng*, Context*) const -> RepresentationOutput
// {z [B*n, 256], commit, kl (both unweighted), the quantiser's and the latent branch's own outputs};
// backward(ctx, dz, LossWeights{commit, kl}) -> dh, differentiating sum(z * dz) + commit_w commit + kl_w kl;
// update_codebook(ctx, rng) (the quantiser's EMA step; nothing for LatentOnly). Padded rows of z are exactly 0
// and padded rows of dh are 0. The Rng, when given, is handed to the quantiser first, then the latent branch.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/repr/concepts.hpp"
#include "fcm/repr/coupling.hpp"
#include "fcm/repr/gaussian.hpp"
#include "fcm/repr/quantizer.hpp"

#include <string>
#include <string_view>
#include <type_traits>
#include <utility>

// One sentence per clause of a slot's contract, asserted in each representation's class body (the ensmallen
// way: the first error says what to fix). Macros because a static_assert message must be one string literal
// and each sentence starts with the representation's name (WHO); all are #undef'd at the end of this file.
#define FCM_REPR_CHECK_TYPES(WHO, SLOT, X)                                                                         \
  static_assert(::fcm::detail::ComponentTypes<X>,                                                                  \
                WHO ": the " SLOT " slot needs a nested default-constructible Context, a config struct (a nested " \
                    "Config or a config() accessor) and a constructor from const Config&; see docs/repr.md")
#define FCM_REPR_CHECK_PARAMETERS(WHO, SLOT, X, T)                                                                 \
  static_assert(::fcm::HasParameters<X, T>, WHO ": the " SLOT " slot needs template <class F> void "               \
                                                "visit_parameters(F&& f, const std::string& prefix) over "          \
                                                "Parameter<T>; see docs/conventions.md")

#define FCM_REPR_CHECK_QUANTIZER(WHO, Q, T)                                                                        \
  FCM_REPR_CHECK_TYPES(WHO, "Quantizer", Q);                                                                       \
  static_assert(::fcm::detail::QuantizerForward<Q, T>,                                                             \
                WHO ": the Quantizer slot needs forward(z_e, padding, rng, ctx) const taking (const Matrix<T>&, "  \
                    "const Padding&, Rng*, Context*) and returning a struct with Matrix<T> z_q and T commit_loss; " \
                    "see docs/repr.md");                                                                           \
  static_assert(::fcm::detail::QuantizerBackward<Q, T>,                                                            \
                WHO ": the Quantizer slot needs backward(ctx, dz_q, commit_weight) taking (const Context&, "       \
                    "const Matrix<T>&, double) and returning dz_e as Matrix<T>; see docs/repr.md");                \
  static_assert(::fcm::detail::QuantizerUpdate<Q>,                                                                 \
                WHO ": the Quantizer slot needs update_codebook(ctx, rng) taking (const Context&, Rng&); "         \
                    "see docs/repr.md");                                                                           \
  FCM_REPR_CHECK_PARAMETERS(WHO, "Quantizer", Q, T)

#define FCM_REPR_CHECK_LATENT(WHO, G, T)                                                                           \
  FCM_REPR_CHECK_TYPES(WHO, "LatentBranch", G);                                                                    \
  static_assert(::fcm::detail::LatentBranchForward<G, T>,                                                          \
                WHO ": the LatentBranch slot needs forward(h, padding, rng, ctx) const taking (const Matrix<T>&, " \
                    "const Padding&, Rng*, Context*) and returning a struct with Matrix<T> z_c, mu, logvar and "   \
                    "T kl; see docs/repr.md");                                                                     \
  static_assert(::fcm::detail::LatentBranchBackward<G, T>,                                                         \
                WHO ": the LatentBranch slot needs backward(ctx, dz_c, kl_weight) taking (const Context&, "        \
                    "const Matrix<T>&, double) and returning dh as Matrix<T>; see docs/repr.md");                  \
  FCM_REPR_CHECK_PARAMETERS(WHO, "LatentBranch", G, T)

#define FCM_REPR_CHECK_COUPLING(WHO, C, T)                                                                         \
  FCM_REPR_CHECK_TYPES(WHO, "Coupling", C);                                                                        \
  static_assert(::fcm::detail::CouplingForward<C, T>,                                                              \
                WHO ": the Coupling slot needs forward(z_q, z_c, ctx) const taking (const Matrix<T>&, const "      \
                    "Matrix<T>&, Context*) and returning z as Matrix<T>; see docs/repr.md");                       \
  static_assert(::fcm::detail::CouplingBackward<C, T>,                                                             \
                WHO ": the Coupling slot needs backward(ctx, dz) taking (const Context&, const Matrix<T>&) and "   \
                    "returning a struct with Matrix<T> dz_q and dz_c; see docs/repr.md");                          \
  FCM_REPR_CHECK_PARAMETERS(WHO, "Coupling", C, T)

#define FCM_REPR_CHECK_SCALAR(WHO, X, T)                                                                           \
  static_assert(std::is_same_v<typename ::fcm::detail::scalar_or<X, T>::type, T>,                                  \
                WHO ": every component must use the same scalar type T (all float or all double)")

namespace fcm::inline FCM_ABI {

// What a representation without one of the branches reports in its place.
struct NoQuantizer {};
struct NoLatentBranch {};

template <class T, class QuantizerStats, class LatentStats>
struct RepresentationOutput {
  Matrix<T> z;              // [B*n, out_dim]; padded rows 0
  T commit = T(0);          // the quantiser's commitment loss, unweighted (0 without a token branch)
  T kl = T(0);              // the latent branch's KL, unweighted (0 without a latent branch)
  QuantizerStats quantizer;  // the quantiser's own output: z_q, codes per scale, usage (or NoQuantizer)
  LatentStats latent;        // the latent branch's own output: z_c, mu, logvar (or NoLatentBranch)
};

namespace detail {
// Paper defaults written into a component's config when it has the conventional field; other configs are
// left as they are and the constructors' dimension checks catch a mismatch.
template <class QC>
QC quantizer_config(Index code_dim) {
  QC c{};
  if constexpr (requires { c.code_dim = code_dim; }) c.code_dim = code_dim;
  return c;
}
template <class GC>
GC latent_config(Index in, Index dim) {
  GC c{};
  if constexpr (requires { c.in = in; }) c.in = in;
  if constexpr (requires { c.dim = dim; }) c.dim = dim;
  return c;
}
template <class CC>
CC coupling_config(Index token_dim, Index latent_dim) {
  CC c{};
  if constexpr (requires { c.token_dim = token_dim; }) c.token_dim = token_dim;
  if constexpr (requires { c.latent_dim = latent_dim; }) c.latent_dim = latent_dim;
  return c;
}

// The dimensions a component reports, if it reports them (-1: it does not).
template <class Q>
Index quantizer_code_dim(const Q& q) {
  if constexpr (requires { { q.config().code_dim } -> std::convertible_to<Index>; }) return q.config().code_dim;
  else return -1;
}
template <class G>
Index latent_in_dim(const G& g) {
  if constexpr (requires { { g.in_dim() } -> std::convertible_to<Index>; }) return g.in_dim(); else return -1;
}
template <class G>
Index latent_out_dim(const G& g) {
  if constexpr (requires { { g.out_dim() } -> std::convertible_to<Index>; }) return g.out_dim(); else return -1;
}
template <class C>
Index coupling_dim(const C& c, int which) {
  if constexpr (requires { c.token_dim(); c.latent_dim(); c.out_dim(); })
    return which == 0 ? c.token_dim() : which == 1 ? c.latent_dim() : c.out_dim();
  else
    return -1;
}
inline void require_reported(const std::string& who, const std::string& what, Index got, Index want) {
  if (got >= 0 && got != want)
    throw ShapeError(who + ": " + what + " is " + std::to_string(got) + " but must be " + std::to_string(want));
}

// What a Quantizer's or a LatentBranch's forward(x, padding, rng, ctx) returns.
template <class X, class T>
using branch_output_t = std::remove_cvref_t<decltype(std::declval<const X&>().forward(
    std::declval<const Matrix<T>&>(), std::declval<const Padding&>(), std::declval<Rng*>(),
    std::declval<typename X::Context*>()))>;

// Every representation's forward around `branches(out)`, which fills out.z and the branch outputs: shape
// checks, z's padded rows set to exactly 0 (a coupling's biases would fill them), losses, padding for backward.
template <class Output, class T, class Context, class Branches>
Output forward_skeleton(std::string_view h_what, std::string_view z_what, const Matrix<T>& h, Index in_dim,
                        Index out_dim, const Padding& pad, Context* ctx, Branches&& branches) {
  require_shape(h_what, h.rows(), h.cols(), -1, in_dim);
  pad.check_rows(h_what, h.rows());
  Output out;
  branches(out);
  require_shape(z_what, out.z.rows(), out.z.cols(), h.rows(), out_dim);
  zero_padding(out.z, pad);
  if constexpr (!std::is_same_v<decltype(out.quantizer), NoQuantizer>)
    out.commit = static_cast<T>(out.quantizer.commit_loss);
  if constexpr (!std::is_same_v<decltype(out.latent), NoLatentBranch>) out.kl = static_cast<T>(out.latent.kl);
  if (ctx) ctx->pad = pad;
  return out;
}

// Every representation's backward starts from dz with its padded rows zeroed (those z rows were constants).
template <class T>
Matrix<T> padded_rows_zeroed(std::string_view what, const Matrix<T>& dz, const Padding& pad, Index out_dim) {
  require_shape(what, dz.rows(), dz.cols(), pad.rows(), out_dim);
  Matrix<T> g = dz;
  zero_padding(g, pad);
  return g;
}
}  // namespace detail

// ------------------------------------------------------------------------------------------------ Hybrid
template <class QC, class GC, class CC>
struct HybridConfig {
  Index d_model = 256;
  Index token_dim = 64;    // the token head's output = the quantiser's code_dim (appendix E.2)
  Index latent_dim = 192;  // the latent branch's output (appendix E.2)
  QC quantizer = detail::quantizer_config<QC>(64);
  GC latent = detail::latent_config<GC>(256, 192);
  CC coupling = detail::coupling_config<CC>(64, 192);
  Index out_dim = 256;     // what the coupling returns (64 + 192 for both couplings of coupling.hpp)

  // The paper's sizes for an encoder of width d_model, every sub-config consistent with them.
  static HybridConfig make(Index d_model_, Index token_dim_ = 64, Index latent_dim_ = 192) {
    HybridConfig c;
    c.d_model = d_model_;
    c.token_dim = token_dim_;
    c.latent_dim = latent_dim_;
    c.quantizer = detail::quantizer_config<QC>(token_dim_);
    c.latent = detail::latent_config<GC>(d_model_, latent_dim_);
    c.coupling = detail::coupling_config<CC>(token_dim_, latent_dim_);
    c.out_dim = token_dim_ + latent_dim_;
    return c;
  }
};

template <class Q, class G, class C>
class Hybrid {
  using T = typename detail::scalar_or<G, typename detail::scalar_or<Q, float>::type>::type;
  FCM_REPR_CHECK_QUANTIZER("fcm::Hybrid", Q, T);
  FCM_REPR_CHECK_LATENT("fcm::Hybrid", G, T);
  FCM_REPR_CHECK_COUPLING("fcm::Hybrid", C, T);
  FCM_REPR_CHECK_SCALAR("fcm::Hybrid", Q, T);
  FCM_REPR_CHECK_SCALAR("fcm::Hybrid", C, T);

 public:
  using Scalar = T;
  using QuantizerType = Q;
  using LatentType = G;
  using CouplingType = C;
  using Config = HybridConfig<detail::config_t<Q>, detail::config_t<G>, detail::config_t<C>>;
  using QuantizerStats = detail::branch_output_t<Q, T>;
  using LatentStats = detail::branch_output_t<G, T>;
  using Output = RepresentationOutput<T, QuantizerStats, LatentStats>;

  struct Context {
    typename Linear<T>::Context token_head;
    typename Q::Context quantizer;
    typename G::Context latent;
    typename C::Context coupling;
    Padding pad;
  };

  explicit Hybrid(const Config& cfg = {})
      : cfg_(cfg),
        token_head_(LinearConfig{cfg.d_model, cfg.token_dim}),
        quantizer_(cfg.quantizer),
        latent_(cfg.latent),
        coupling_(cfg.coupling) {
    const std::string who = "Hybrid";
    detail::require_reported(who, "the quantizer's code_dim", detail::quantizer_code_dim(quantizer_), cfg.token_dim);
    detail::require_reported(who, "the latent branch's input width", detail::latent_in_dim(latent_), cfg.d_model);
    detail::require_reported(who, "the latent branch's output width", detail::latent_out_dim(latent_), cfg.latent_dim);
    detail::require_reported(who, "the coupling's token_dim", detail::coupling_dim(coupling_, 0), cfg.token_dim);
    detail::require_reported(who, "the coupling's latent_dim", detail::coupling_dim(coupling_, 1), cfg.latent_dim);
    detail::require_reported(who, "the coupling's out_dim", detail::coupling_dim(coupling_, 2), cfg.out_dim);
  }

  // h [B*n, d_model] -> z [B*n, out_dim]
  Output forward(const Matrix<T>& h, const Padding& pad, Rng* rng, Context* ctx = nullptr) const {
    return detail::forward_skeleton<Output>("Hybrid.forward h", "Hybrid.forward coupling output", h, cfg_.d_model,
                                            cfg_.out_dim, pad, ctx, [&](Output& out) {
      const Matrix<T> z_e = token_head_.forward(h, ctx ? &ctx->token_head : nullptr);
      out.quantizer = quantizer_.forward(z_e, pad, rng, ctx ? &ctx->quantizer : nullptr);
      out.latent = latent_.forward(h, pad, rng, ctx ? &ctx->latent : nullptr);
      out.z = coupling_.forward(out.quantizer.z_q, out.latent.z_c, ctx ? &ctx->coupling : nullptr);
    });
  }

  // dz [B*n, out_dim] -> dh [B*n, d_model]
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dz, const LossWeights& w = {}) {
    const Matrix<T> g = detail::padded_rows_zeroed("Hybrid.backward dz", dz, ctx.pad, cfg_.out_dim);
    auto grads = coupling_.backward(ctx.coupling, g);
    const Matrix<T> dz_e = quantizer_.backward(ctx.quantizer, grads.dz_q, w.commit);
    Matrix<T> dh = token_head_.backward(ctx.token_head, dz_e);
    dh += latent_.backward(ctx.latent, grads.dz_c, w.kl);
    return dh;
  }

  decltype(auto) update_codebook(const Context& ctx, Rng& rng) { return quantizer_.update_codebook(ctx.quantizer, rng); }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    token_head_.visit_parameters(f, prefix + "token_head.");
    quantizer_.visit_parameters(f, prefix + "quantizer.");
    latent_.visit_parameters(f, prefix + "latent.");
    coupling_.visit_parameters(f, prefix + "coupling.");
  }

  const Config& config() const { return cfg_; }
  Index in_dim() const { return cfg_.d_model; }
  Index out_dim() const { return cfg_.out_dim; }
  Linear<T>& token_head() { return token_head_; }
  Q& quantizer() { return quantizer_; }
  G& latent() { return latent_; }
  C& coupling() { return coupling_; }

 private:
  Config cfg_;
  Linear<T> token_head_;
  Q quantizer_;
  G latent_;
  C coupling_;
};

// ------------------------------------------------------------------------------------------------ LatentOnly
template <class GC>
struct LatentOnlyConfig {
  Index d_model = 256;
  Index latent_dim = 256;  // Table 3: "latent dimension = 256"
  GC latent = detail::latent_config<GC>(256, 256);

  static LatentOnlyConfig make(Index d_model_, Index latent_dim_ = 256) {
    LatentOnlyConfig c;
    c.d_model = d_model_;
    c.latent_dim = latent_dim_;
    c.latent = detail::latent_config<GC>(d_model_, latent_dim_);
    return c;
  }
};

template <class G>
class LatentOnly {
  using T = typename detail::scalar_or<G, float>::type;
  FCM_REPR_CHECK_LATENT("fcm::LatentOnly", G, T);

 public:
  using Scalar = T;
  using LatentType = G;
  using Config = LatentOnlyConfig<detail::config_t<G>>;
  using LatentStats = detail::branch_output_t<G, T>;
  using Output = RepresentationOutput<T, NoQuantizer, LatentStats>;

  struct Context {
    typename G::Context latent;
    Padding pad;
  };

  explicit LatentOnly(const Config& cfg = {}) : cfg_(cfg), latent_(cfg.latent) {
    detail::require_reported("LatentOnly", "the latent branch's input width", detail::latent_in_dim(latent_), cfg.d_model);
    detail::require_reported("LatentOnly", "the latent branch's output width", detail::latent_out_dim(latent_),
                             cfg.latent_dim);
  }

  Output forward(const Matrix<T>& h, const Padding& pad, Rng* rng, Context* ctx = nullptr) const {
    return detail::forward_skeleton<Output>("LatentOnly.forward h", "LatentOnly.forward latent output", h,
                                            cfg_.d_model, cfg_.latent_dim, pad, ctx, [&](Output& out) {
      out.latent = latent_.forward(h, pad, rng, ctx ? &ctx->latent : nullptr);
      out.z = out.latent.z_c;
    });
  }

  Matrix<T> backward(const Context& ctx, const Matrix<T>& dz, const LossWeights& w = {}) {
    return latent_.backward(
        ctx.latent, detail::padded_rows_zeroed("LatentOnly.backward dz", dz, ctx.pad, cfg_.latent_dim), w.kl);
  }

  // No codebook: nothing to update (kept so that all three rows of Table 3 train through the same loop).
  void update_codebook(const Context&, Rng&) {}

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    latent_.visit_parameters(f, prefix + "latent.");
  }

  const Config& config() const { return cfg_; }
  Index in_dim() const { return cfg_.d_model; }
  Index out_dim() const { return cfg_.latent_dim; }
  G& latent() { return latent_; }

 private:
  Config cfg_;
  G latent_;
};

// ------------------------------------------------------------------------------------------------ TokenOnly
template <class QC>
struct TokenOnlyConfig {
  Index d_model = 256;
  Index token_dim = 256;  // Table 3: "token dimension = 256"
  QC quantizer = detail::quantizer_config<QC>(256);

  static TokenOnlyConfig make(Index d_model_, Index token_dim_ = 256) {
    TokenOnlyConfig c;
    c.d_model = d_model_;
    c.token_dim = token_dim_;
    c.quantizer = detail::quantizer_config<QC>(token_dim_);
    return c;
  }
};

template <class Q>
class TokenOnly {
  using T = typename detail::scalar_or<Q, float>::type;
  FCM_REPR_CHECK_QUANTIZER("fcm::TokenOnly", Q, T);

 public:
  using Scalar = T;
  using QuantizerType = Q;
  using Config = TokenOnlyConfig<detail::config_t<Q>>;
  using QuantizerStats = detail::branch_output_t<Q, T>;
  using Output = RepresentationOutput<T, QuantizerStats, NoLatentBranch>;

  struct Context {
    typename Linear<T>::Context token_head;
    typename Q::Context quantizer;
    Padding pad;
  };

  explicit TokenOnly(const Config& cfg = {})
      : cfg_(cfg), token_head_(LinearConfig{cfg.d_model, cfg.token_dim}), quantizer_(cfg.quantizer) {
    detail::require_reported("TokenOnly", "the quantizer's code_dim", detail::quantizer_code_dim(quantizer_),
                             cfg.token_dim);
  }

  Output forward(const Matrix<T>& h, const Padding& pad, Rng* rng, Context* ctx = nullptr) const {
    return detail::forward_skeleton<Output>("TokenOnly.forward h", "TokenOnly.forward quantizer output", h,
                                            cfg_.d_model, cfg_.token_dim, pad, ctx, [&](Output& out) {
      const Matrix<T> z_e = token_head_.forward(h, ctx ? &ctx->token_head : nullptr);
      out.quantizer = quantizer_.forward(z_e, pad, rng, ctx ? &ctx->quantizer : nullptr);
      out.z = out.quantizer.z_q;
    });
  }

  Matrix<T> backward(const Context& ctx, const Matrix<T>& dz, const LossWeights& w = {}) {
    const Matrix<T> g = detail::padded_rows_zeroed("TokenOnly.backward dz", dz, ctx.pad, cfg_.token_dim);
    return token_head_.backward(ctx.token_head, quantizer_.backward(ctx.quantizer, g, w.commit));
  }

  decltype(auto) update_codebook(const Context& ctx, Rng& rng) { return quantizer_.update_codebook(ctx.quantizer, rng); }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    token_head_.visit_parameters(f, prefix + "token_head.");
    quantizer_.visit_parameters(f, prefix + "quantizer.");
  }

  const Config& config() const { return cfg_; }
  Index in_dim() const { return cfg_.d_model; }
  Index out_dim() const { return cfg_.token_dim; }
  Linear<T>& token_head() { return token_head_; }
  Q& quantizer() { return quantizer_; }

 private:
  Config cfg_;
  Linear<T> token_head_;
  Q quantizer_;
};

// ------------------------------------------------------------------------------------------------ Table 3
// The three representation rows of Table 3 ("Token" of the text, "Latent", "Hybrid") with the library's
// components. The codebook keeps MultiScaleRvqConfig's 1024 x scales {8,4,2,1}; Table 3's VQ-config rows
// (1024 or 512 codes) are a change of config.quantizer.codebook_size.
template <class T>
using HybridRepr = Hybrid<MultiScaleRvq<T>, GaussianBranch<T>, ResidualMlpCoupling<T>>;
template <class T>
using LatentOnlyRepr = LatentOnly<GaussianBranch<T>>;
template <class T>
using TokenOnlyRepr = TokenOnly<MultiScaleRvq<T>>;
// The coupling ablation (DESIGN §3 "alternative couplings ... are policies"): the same two branches joined
// by the parameter-free z = [z_q | z_c] instead of the residual MLP.
template <class T>
using ConcatHybridRepr = Hybrid<MultiScaleRvq<T>, GaussianBranch<T>, ConcatCoupling<T>>;

template <class T>
typename HybridRepr<T>::Config table3_hybrid_config(Index d_model = 256) {
  return HybridRepr<T>::Config::make(d_model, 64, 192);
}
template <class T>
typename LatentOnlyRepr<T>::Config table3_latent_only_config(Index d_model = 256) {
  return LatentOnlyRepr<T>::Config::make(d_model, 256);
}
template <class T>
typename TokenOnlyRepr<T>::Config table3_token_only_config(Index d_model = 256) {
  return TokenOnlyRepr<T>::Config::make(d_model, 256);
}

}  // namespace fcm

#undef FCM_REPR_CHECK_TYPES
#undef FCM_REPR_CHECK_PARAMETERS
#undef FCM_REPR_CHECK_QUANTIZER
#undef FCM_REPR_CHECK_LATENT
#undef FCM_REPR_CHECK_COUPLING
#undef FCM_REPR_CHECK_SCALAR
