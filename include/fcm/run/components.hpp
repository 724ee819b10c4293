// What a run directory records by name: the types a run was trained with (representation, flow block,
// generator) and the closed choices of its configuration (beta schedule, prediction, diffusion sampler).
//
// Component types are an open set. component_name<X>::value is the name config.json and the checkpoints record
// for type X; the library specialises it for its own types below, and a user's type takes the same path:
//
//   template <> struct fcm::run::component_name<MyRepr> { static constexpr std::string_view value = "my_repr"; };
//
// fcm::Model<R, Block, G>::load compares the recorded names with those of R, Block and G, so a run trained
// with one composition never loads as another. A program that picks the types at run time from a name (the
// CLI, AnyModel) can only pick among types it was compiled with: the Builtin* lists below, visited by name.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/flow/blocks.hpp"
#include "fcm/flow/diffusion.hpp"
#include "fcm/flow/flow_matching.hpp"
#include "fcm/repr/representation.hpp"
#include "fcm/text/word_encoder.hpp"

#include <array>
#include <concepts>
#include <optional>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>

namespace fcm::inline FCM_ABI::run {

// ---- component names: open ---------------------------------------------------------------------------------
template <class X>
struct component_name {};

template <class X>
concept NamedComponent = requires {
  { component_name<X>::value } -> std::convertible_to<std::string_view>;
};

// The name a run records for X; a type without one stops the build with this sentence.
template <class X>
constexpr std::string_view name_of() {
  static_assert(NamedComponent<X>,
                "fcm::run::component_name<X> has no `value` for this type: specialise it with the name a run "
                "directory records for it, e.g. `template <> struct fcm::run::component_name<MyRepr> { static "
                "constexpr std::string_view value = \"my_repr\"; };` (examples/custom_component.cpp)");
  if constexpr (NamedComponent<X>) return component_name<X>::value;
  else return {};
}

template <class T>
struct component_name<HybridRepr<T>> {
  static constexpr std::string_view value = "hybrid";
};
template <class T>
struct component_name<ConcatHybridRepr<T>> {
  static constexpr std::string_view value = "concat";
};
template <class T>
struct component_name<LatentOnlyRepr<T>> {
  static constexpr std::string_view value = "latent";
};
template <class T>
struct component_name<TokenOnlyRepr<T>> {
  static constexpr std::string_view value = "token";
};
template <class T>
struct component_name<OrbitBlock<T>> {
  static constexpr std::string_view value = "orbit";
};
template <class T>
struct component_name<NovaBlock<T>> {
  static constexpr std::string_view value = "nova";
};
// A generator's name is its training objective: every flow-matching solver samples the same trained head.
template <class S>
struct component_name<FlowMatching<S>> {
  static constexpr std::string_view value = "flow_matching";
};
template <class T>
struct component_name<Diffusion<T>> {
  static constexpr std::string_view value = "diffusion";
};

// The paper's learned word-level text encoder (text/word_encoder.hpp).
template <class T>
struct component_name<text::WordTextEncoder<T>> {
  static constexpr std::string_view value = "word";
};

// ---- the types a program compiled in, visited by name ----------------------------------------------------
template <class... X>
struct TypeList {
  static constexpr std::size_t size = sizeof...(X);
};

template <class T>
using BuiltinRepresentations = TypeList<HybridRepr<T>, LatentOnlyRepr<T>, TokenOnlyRepr<T>, ConcatHybridRepr<T>>;
template <class T>
using BuiltinBlocks = TypeList<OrbitBlock<T>, NovaBlock<T>>;
inline constexpr std::array<std::string_view, 2> kObjectiveNames = {"flow_matching", "diffusion"};

// "hybrid, latent, token or concat", for messages.
template <class... X>
std::string names_text(TypeList<X...>) {
  const std::array<std::string_view, sizeof...(X)> names = {name_of<X>()...};
  return choices_text(names);
}

template <class... X>
constexpr bool contains_name(TypeList<X...>, std::string_view name) {
  return ((name_of<X>() == name) || ...);
}

namespace detail {
template <class F, class X, class... Xs>
decltype(auto) visit_named(std::string_view name, F& f, TypeList<X, Xs...>) {
  // The caller has checked that some type of the list has the name, so the last one is it.
  if constexpr (sizeof...(Xs) == 0)
    return f(std::type_identity<X>{});
  else if (name == name_of<X>())
    return f(std::type_identity<X>{});
  else
    return visit_named(name, f, TypeList<Xs...>{});
}
}  // namespace detail

// Calls f(std::type_identity<X>{}) for the X of `List` named `name`; ConfigError naming `what`, the value and
// every name of the list otherwise.
template <class List, class F>
decltype(auto) visit_named(std::string_view name, const std::string& what, F&& f) {
  if (!contains_name(List{}, name))
    throw ConfigError(what + " '" + std::string(name) + "' is not a type this program was built with (expected " +
                      names_text(List{}) + "; a type of your own loads through fcm::Model<R, Block, G> in your "
                      "program, with fcm::run::component_name specialised for it)");
  return detail::visit_named(name, f, List{});
}

// The representation named `name` (config.json's "representation") over scalar T.
template <class T, class F>
decltype(auto) visit_representation(std::string_view name, F&& f) {
  return visit_named<BuiltinRepresentations<T>>(name, "representation", f);
}
// The flow block named `name` (stage3/config.json's "flow.block") over scalar T.
template <class T, class F>
decltype(auto) visit_block(std::string_view name, F&& f) {
  return visit_named<BuiltinBlocks<T>>(name, "flow.block", f);
}

// ---- closed choices of the configuration, by name ------------------------------------------------------------
inline constexpr std::array<std::pair<BetaSchedule, std::string_view>, 2> kBetaScheduleNames = {
    {{BetaSchedule::Linear, "linear"}, {BetaSchedule::Cosine, "cosine"}}};
inline constexpr std::array<std::pair<Prediction, std::string_view>, 2> kPredictionNames = {
    {{Prediction::Epsilon, "epsilon"}, {Prediction::Velocity, "v"}}};
inline constexpr std::array<std::pair<DiffusionSampler, std::string_view>, 2> kDiffusionSamplerNames = {
    {{DiffusionSampler::Ddpm, "ddpm"}, {DiffusionSampler::Ddim, "ddim"}}};

constexpr const auto& kind_names(BetaSchedule) { return kBetaScheduleNames; }
constexpr const auto& kind_names(Prediction) { return kPredictionNames; }
constexpr const auto& kind_names(DiffusionSampler) { return kDiffusionSamplerNames; }

template <class Kind>
concept NamedKind = requires(Kind k) { kind_names(k); };

template <NamedKind Kind>
std::string to_string(Kind k) {
  for (const auto& [kind, name] : kind_names(k))
    if (kind == k) return std::string(name);
  throw ConfigError("fcm::run::to_string: kind " + std::to_string(static_cast<int>(k)) + " has no name");
}

// "linear or cosine", for messages.
template <NamedKind Kind>
std::string kind_names_text() {
  return choices_text(kind_names(Kind{}), [](const auto& entry) { return entry.second; });
}

template <NamedKind Kind>
std::optional<Kind> kind_from_name(std::string_view name) {
  for (const auto& [kind, n] : kind_names(Kind{}))
    if (n == name) return kind;
  return std::nullopt;
}

}  // namespace fcm::run
