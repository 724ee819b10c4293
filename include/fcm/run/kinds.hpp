// The choices a run directory records by name: which representation (Table 3's rows) and which flow block
// stage 3 trained. Each name <-> kind <-> type mapping is written once, here; the config reader, the
// writer, the messages and every switch over a kind (fcm/model.hpp, the CLI) go through it.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/flow/blocks.hpp"
#include "fcm/repr/representation.hpp"

#include <array>
#include <optional>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>

namespace fcm::inline FCM_ABI::run {

enum class RepresentationKind { Hybrid, Latent, Token };
enum class FlowBlockKind { Orbit, Nova };

// Config-file names, in the order "(expected ...)" messages list them.
inline constexpr std::array<std::pair<RepresentationKind, std::string_view>, 3> kRepresentationNames = {
    {{RepresentationKind::Hybrid, "hybrid"}, {RepresentationKind::Latent, "latent"}, {RepresentationKind::Token, "token"}}};
inline constexpr std::array<std::pair<FlowBlockKind, std::string_view>, 2> kFlowBlockNames = {
    {{FlowBlockKind::Orbit, "orbit"}, {FlowBlockKind::Nova, "nova"}}};

constexpr const auto& kind_names(RepresentationKind) { return kRepresentationNames; }
constexpr const auto& kind_names(FlowBlockKind) { return kFlowBlockNames; }

template <class Kind>
concept NamedKind = requires(Kind k) { kind_names(k); };

template <NamedKind Kind>
std::string to_string(Kind k) {
  for (const auto& [kind, name] : kind_names(k))
    if (kind == k) return std::string(name);
  throw ConfigError("fcm::run::to_string: kind " + std::to_string(static_cast<int>(k)) + " has no name");
}

// "hybrid, latent or token", for messages.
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

// Calls f(std::type_identity<R>{}) with R the representation of `kind` over scalar T, and returns its result.
template <class T, class F>
constexpr decltype(auto) visit_representation(RepresentationKind kind, F&& f) {
  switch (kind) {
    case RepresentationKind::Hybrid: return f(std::type_identity<HybridRepr<T>>{});
    case RepresentationKind::Latent: return f(std::type_identity<LatentOnlyRepr<T>>{});
    case RepresentationKind::Token: break;
  }
  return f(std::type_identity<TokenOnlyRepr<T>>{});
}

// Calls f(std::type_identity<Block>{}) with Block the flow block of `kind` over scalar T.
template <class T, class F>
constexpr decltype(auto) visit_block(FlowBlockKind kind, F&& f) {
  if (kind == FlowBlockKind::Nova) return f(std::type_identity<NovaBlock<T>>{});
  return f(std::type_identity<OrbitBlock<T>>{});
}

// The kind whose visited type is R (nullopt: R is none of them), e.g. kind_of<RepresentationKind, R>().
template <NamedKind Kind, class R>
constexpr std::optional<Kind> kind_of() {
  for (const auto& [kind, name] : kind_names(Kind{})) {
    const auto is_r = [](auto t) { return std::is_same_v<typename decltype(t)::type, R>; };
    bool same = false;
    if constexpr (std::is_same_v<Kind, RepresentationKind>) same = visit_representation<typename R::Scalar>(kind, is_r);
    else same = visit_block<typename R::Scalar>(kind, is_r);
    if (same) return kind;
  }
  return std::nullopt;
}

}  // namespace fcm::run
