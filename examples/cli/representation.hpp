// The one place the tool turns a run's RepresentationKind (config "representation") into a type.
#pragma once

#include "fcm/core/error.hpp"
#include "fcm/repr/representation.hpp"
#include "fcm/train/config.hpp"

#include <type_traits>

namespace fcm_cli {

// Returns f(std::type_identity<R>{}) with R the representation the kind names.
template <class F>
decltype(auto) with_representation(fcm::train::RepresentationKind kind, F&& f) {
  using Kind = fcm::train::RepresentationKind;
  switch (kind) {
    case Kind::Hybrid: return f(std::type_identity<fcm::HybridRepr<float>>{});
    case Kind::Latent: return f(std::type_identity<fcm::LatentOnlyRepr<float>>{});
    case Kind::Token: return f(std::type_identity<fcm::TokenOnlyRepr<float>>{});
  }
  throw fcm::ConfigError("unknown representation kind");  // load_config admits only the three above
}

}  // namespace fcm_cli
