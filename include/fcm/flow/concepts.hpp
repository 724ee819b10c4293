// The contracts of stage 3's slots, as C++20 concepts: the flow block that FlowTransformer stacks and the
// generator that trains and samples the head (flow matching, diffusion or a user's). The solver's is in
// solver.hpp, the text encoder's in text/concepts.hpp, the representation's in repr/concepts.hpp.
//
//   FlowBlock<B>          Scalar, Config {dim, heads, mlp_hidden, dropout, norm_eps}, Context, B(Config);
//                         forward / backward (training); precompute_kv, modulation_into, pack_weights, infer
//                         (the sampling path); visit_parameters. Deriving from FlowBlockBase (blocks.hpp),
//                         as OrbitBlock and NovaBlock do, provides everything but the branches.
//   Generator<G>          Scalar; sample_from(network, text, text_pad, pad, z, rng, on_step) -> [B*n, D];
//                         evaluations() (network calls per sample, for the cost tables)
//   TrainableGenerator<G> also training_pair(z1, pad, text, text_pad, rng) -> TrainingPair and
//                         loss(prediction, pair, pad) -> Loss
//
// check_flow_block<B>() and check_generator<G>() stop the build with one sentence naming the first missing
// member, where a concept failure alone would print a substitution trace.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parallel.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/flow/blocks.hpp"
#include "fcm/flow/flow_matching.hpp"
#include "fcm/nn/attention.hpp"
#include "fcm/nn/loss.hpp"
#include "fcm/repr/concepts.hpp"

#include <concepts>
#include <type_traits>

namespace fcm::inline FCM_ABI {

namespace detail {

template <class B>
concept BlockScalar = requires { typename B::Scalar; } &&
                      (std::same_as<typename B::Scalar, float> || std::same_as<typename B::Scalar, double>);

template <class B>
concept BlockTypes = requires(typename B::Config& c) {
  typename B::Context;
  c.dim = Index{};
  c.heads = Index{};
  c.mlp_hidden = Index{};
  c.dropout = double{};
  c.norm_eps = double{};
} && std::default_initializable<typename B::Config> && std::default_initializable<typename B::Context> &&
                     std::constructible_from<B, const typename B::Config&>;

template <class B, class T = typename B::Scalar>
concept BlockTraining = requires(const B& cb, B& b, const Matrix<T>& x, const Padding& pad, Rng* rng,
                                 typename B::Context* ctx, const typename B::Context& cctx) {
  { cb.forward(x, pad, x, x, pad, rng, ctx) } -> std::same_as<Matrix<T>>;
  { b.backward(cctx, x).dx } -> MatrixOf<T>;
  { b.backward(cctx, x).dc } -> MatrixOf<T>;
  { b.backward(cctx, x).dmemory } -> MatrixOf<T>;
};

template <class B, class T = typename B::Scalar>
concept BlockInference = requires(const B& b, const Matrix<T>& m, Matrix<T>& out, const Padding& pad,
                                  const typename MultiHeadAttention<T>::KvCache& kv, FlowBlockWorkspace<T>& ws,
                                  const ForkJoin& par, const FlowBlockPacked<T>* packed) {
  { b.precompute_kv(m, pad) } -> std::same_as<typename MultiHeadAttention<T>::KvCache>;
  b.modulation_into(m, out);
  { b.pack_weights() } -> std::same_as<FlowBlockPacked<T>>;
  b.infer(out, pad, m, Index{}, kv, ws, par, packed, Index{});
};

// ---- Generator
// Stands for the flow network when a generator's sample_from is checked; declared only, never called.
template <class T>
struct VelocityModelArchetype {
  struct Cond {};
  Cond prepare(const Matrix<T>& text, const Padding& text_pad) const;
  void velocity(const Matrix<T>& z, const Padding& pad, const Matrix<T>& t, const Cond& c, Matrix<T>& out) const;
};

template <class G>
concept GeneratorScalar = requires { typename G::Scalar; } &&
                          (std::same_as<typename G::Scalar, float> || std::same_as<typename G::Scalar, double>);

template <class G, class T = typename G::Scalar>
concept GeneratorSample = requires(G& g, const G& cg, const VelocityModelArchetype<T>& net, const Matrix<T>& text,
                                   const Padding& pad, Matrix<T> z, Rng* rng) {
  { g.sample_from(net, text, pad, pad, std::move(z), rng) } -> std::same_as<Matrix<T>>;
  { cg.evaluations() } -> std::convertible_to<int>;
};

template <class G, class T = typename G::Scalar>
concept GeneratorTraining = requires(const G& g, const Matrix<T>& z1, const Padding& pad, Rng& rng,
                                     const TrainingPair<T>& pair) {
  { g.training_pair(z1, pad, z1, pad, rng) } -> std::same_as<TrainingPair<T>>;
  { g.loss(z1, pair, pad) } -> std::same_as<Loss<T>>;
};

}  // namespace detail

template <class B>
concept FlowBlock = detail::BlockScalar<B> && detail::BlockTypes<B> && detail::BlockTraining<B> &&
                    detail::BlockInference<B> && HasParameters<B, typename B::Scalar>;

template <class G>
concept Generator = detail::GeneratorScalar<G> && detail::GeneratorSample<G>;

template <class G>
concept TrainableGenerator = Generator<G> && detail::GeneratorTraining<G>;

// static_assert(check_flow_block<B>()) where a flow block is taken; only the first failing clause prints.
template <class B>
constexpr bool check_flow_block() {
  if constexpr (!detail::BlockScalar<B>) {
    static_assert(detail::BlockScalar<B>, "fcm::FlowBlock: the block must declare `using Scalar = float;` (or double)");
  } else if constexpr (!detail::BlockTypes<B>) {
    static_assert(detail::BlockTypes<B>,
                  "fcm::FlowBlock: the block needs a default-constructible `Config` with dim, heads, mlp_hidden, "
                  "dropout and norm_eps, a default-constructible `Context`, and a constructor from `const Config&`");
  } else if constexpr (!detail::BlockTraining<B>) {
    static_assert(detail::BlockTraining<B>,
                  "fcm::FlowBlock: the block needs `Matrix<T> forward(x, pad, c, memory, text_pad, rng, ctx) const` "
                  "and `backward(ctx, dy)` returning {dx, dc, dmemory}");
  } else if constexpr (!detail::BlockInference<B>) {
    static_assert(detail::BlockInference<B>,
                  "fcm::FlowBlock: the block needs the sampling path precompute_kv, modulation_into, pack_weights and "
                  "infer (derive from fcm::FlowBlockBase, as OrbitBlock and NovaBlock do)");
  } else if constexpr (!HasParameters<B, typename B::Scalar>) {
    static_assert(HasParameters<B, typename B::Scalar>,
                  "fcm::FlowBlock: the block needs `template <class F> void visit_parameters(F&& f, const "
                  "std::string& prefix)`");
  }
  return true;
}

template <class G>
constexpr bool check_generator() {
  if constexpr (!detail::GeneratorScalar<G>) {
    static_assert(detail::GeneratorScalar<G>,
                  "fcm::Generator: the generator must declare `using Scalar = float;` (or double)");
  } else if constexpr (!detail::GeneratorSample<G>) {
    static_assert(detail::GeneratorSample<G>,
                  "fcm::Generator: the generator needs `template <class Net, class OnStep> Matrix<Scalar> "
                  "sample_from(const Net&, text, text_pad, pad, Matrix<Scalar> z, Rng*, OnStep&& = {})` and "
                  "`int evaluations() const`");
  }
  return true;
}

template <class G>
constexpr bool check_trainable_generator() {
  if constexpr (!Generator<G>) {
    return check_generator<G>();
  } else if constexpr (!detail::GeneratorTraining<G>) {
    static_assert(detail::GeneratorTraining<G>,
                  "fcm::TrainableGenerator: the generator needs `TrainingPair<Scalar> training_pair(z1, pad, text, "
                  "text_pad, Rng&) const` and `Loss<Scalar> loss(prediction, pair, pad) const`");
  }
  return true;
}

}  // namespace fcm
