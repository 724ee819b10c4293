// The interface contract of the representation components, as C++20 concepts (docs/repr.md).
//
// Each concept is the conjunction of small named clauses; the composite templates (Hybrid, LatentOnly,
// TokenOnly in representation.hpp) static_assert each clause separately, so a component that breaks the
// contract stops the build with one sentence saying which member is missing or has the wrong form.
//
// T is the scalar (float or double); Matrix<T> rows are latent frames [B*n, D] with an fcm::Padding.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"

#include <concepts>
#include <type_traits>
#include <utility>

namespace fcm::inline FCM_ABI {

// Loss weights a representation's backward applies to its regularisers (appendix E.1: commit 0.01).
struct LossWeights {
  double commit = 0.01;
  double kl = 1e-4;  // "a small weight" (DESIGN §3); MLD's LAMBDA_KL (ml-anchors §6.1)
};

namespace detail {

// Exactly Matrix<T> / T (Eigen's converting constructors would make std::convertible_to accept a
// Matrix<float> where a Matrix<double> is due, and fail later inside Eigen).
template <class X, class T>
concept MatrixOf = std::same_as<std::remove_cvref_t<X>, Matrix<T>>;
template <class X, class T>
concept ScalarOf = std::same_as<std::remove_cvref_t<X>, T>;

// A component's config type: its nested `Config`, else what its `config()` accessor returns (the contract asks
// for a component-local config struct, not for the nested name).
template <class X>
struct config_of {};
template <class X>
  requires requires { typename X::Config; }
struct config_of<X> {
  using type = typename X::Config;
};
template <class X>
  requires(!requires { typename X::Config; } && requires(const X& x) { x.config(); })
struct config_of<X> {
  using type = std::remove_cvref_t<decltype(std::declval<const X&>().config())>;
};
template <class X>
using config_t = typename config_of<X>::type;

// Context default-constructible, a config type, and construction from it.
template <class X>
concept ComponentTypes = requires { typename X::Context; typename config_of<X>::type; } &&
                         std::default_initializable<typename X::Context> &&
                         std::constructible_from<X, const typename config_of<X>::type&>;

// ---- Quantizer: forward(z_e, padding, rng, ctx) const -> {z_q, commit_loss, ...};
//      backward(ctx, dz_q, commit_weight) -> dz_e; update_codebook(ctx, rng); visit_parameters.
template <class Q, class T>
concept QuantizerForward = requires(const Q& q, const Matrix<T>& z_e, const Padding& pad, Rng* rng,
                                    typename Q::Context* ctx) {
  { q.forward(z_e, pad, rng, ctx).z_q } -> MatrixOf<T>;
  { q.forward(z_e, pad, rng, ctx).commit_loss } -> ScalarOf<T>;
};
template <class Q, class T>
concept QuantizerBackward = requires(Q& q, const typename Q::Context& ctx, const Matrix<T>& dz_q, double w) {
  { q.backward(ctx, dz_q, w) } -> MatrixOf<T>;
};
template <class Q>
concept QuantizerUpdate = requires(Q& q, const typename Q::Context& ctx, Rng& rng) { q.update_codebook(ctx, rng); };

// ---- LatentBranch: forward(h, padding, rng, ctx) const -> {z_c, mu, logvar, kl};
//      backward(ctx, dz_c, kl_weight) -> dh; visit_parameters.
template <class G, class T>
concept LatentBranchForward = requires(const G& g, const Matrix<T>& h, const Padding& pad, Rng* rng,
                                       typename G::Context* ctx) {
  { g.forward(h, pad, rng, ctx).z_c } -> MatrixOf<T>;
  { g.forward(h, pad, rng, ctx).mu } -> MatrixOf<T>;
  { g.forward(h, pad, rng, ctx).logvar } -> MatrixOf<T>;
  { g.forward(h, pad, rng, ctx).kl } -> ScalarOf<T>;
};
template <class G, class T>
concept LatentBranchBackward = requires(G& g, const typename G::Context& ctx, const Matrix<T>& dz_c, double w) {
  { g.backward(ctx, dz_c, w) } -> MatrixOf<T>;
};

// ---- Coupling: forward(z_q, z_c, ctx) const -> z; backward(ctx, dz) -> {dz_q, dz_c}; visit_parameters.
template <class C, class T>
concept CouplingForward = requires(const C& c, const Matrix<T>& z_q, const Matrix<T>& z_c, typename C::Context* ctx) {
  { c.forward(z_q, z_c, ctx) } -> MatrixOf<T>;
};
template <class C, class T>
concept CouplingBackward = requires(C& c, const typename C::Context& ctx, const Matrix<T>& dz) {
  { c.backward(ctx, dz).dz_q } -> MatrixOf<T>;
  { c.backward(ctx, dz).dz_c } -> MatrixOf<T>;
};

// ---- Representation: forward(h, padding, rng, ctx) const -> {z, commit, kl, ...};
//      backward(ctx, dz, LossWeights) -> dh; update_codebook(ctx, rng); visit_parameters.
template <class R>
concept RepresentationTypes = requires { typename R::Config; typename R::Context; } &&
                              std::default_initializable<typename R::Context>;
template <class R, class T>
concept RepresentationForward = requires(const R& r, const Matrix<T>& h, const Padding& pad, Rng* rng,
                                         typename R::Context* ctx) {
  { r.forward(h, pad, rng, ctx).z } -> MatrixOf<T>;
  { r.forward(h, pad, rng, ctx).commit } -> ScalarOf<T>;
  { r.forward(h, pad, rng, ctx).kl } -> ScalarOf<T>;
  { r.out_dim() } -> std::convertible_to<Index>;
};
template <class R, class T>
concept RepresentationBackward = requires(R& r, const typename R::Context& ctx, const Matrix<T>& dz,
                                          const LossWeights& w, Rng& rng) {
  { r.backward(ctx, dz, w) } -> MatrixOf<T>;
  r.update_codebook(ctx, rng);
};

// The scalar of a component: its `Scalar` member if it has one, else the argument of a one-parameter class
// template (MultiScaleRvq<float> -> float).
template <class X>
struct scalar_of {};
template <class X>
  requires requires { typename X::Scalar; }
struct scalar_of<X> {
  using type = typename X::Scalar;
};
template <template <class> class X, class T>
  requires(!requires { typename X<T>::Scalar; })
struct scalar_of<X<T>> {
  using type = T;
};

// scalar_of<X>::type when X names one, else Fallback: lets a composite name its T before it has checked
// that its components are well formed (the checks then print their sentences, not a substitution error).
template <class X, class Fallback>
struct scalar_or {
  using type = Fallback;
};
template <class X, class Fallback>
  requires requires { typename scalar_of<X>::type; }
struct scalar_or<X, Fallback> {
  using type = typename scalar_of<X>::type;
};

}  // namespace detail

template <class Q, class T>
concept Quantizer = detail::ComponentTypes<Q> && detail::QuantizerForward<Q, T> && detail::QuantizerBackward<Q, T> &&
                    detail::QuantizerUpdate<Q> && HasParameters<Q, T>;

template <class G, class T>
concept LatentBranch = detail::ComponentTypes<G> && detail::LatentBranchForward<G, T> &&
                       detail::LatentBranchBackward<G, T> && HasParameters<G, T>;

template <class C, class T>
concept Coupling = detail::ComponentTypes<C> && detail::CouplingForward<C, T> && detail::CouplingBackward<C, T> &&
                   HasParameters<C, T>;

template <class R, class T>
concept Representation = detail::RepresentationTypes<R> && detail::RepresentationForward<R, T> &&
                         detail::RepresentationBackward<R, T> && HasParameters<R, T>;

}  // namespace fcm
