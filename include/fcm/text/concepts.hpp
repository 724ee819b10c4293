// The TextEncoder slot (DESIGN §3 "Text encoders"): what the flow head's condition builder needs from a text
// encoder, as C++20 concepts, and the features every encoder returns.
//
//   TextEncoder<E>           inference: encode(captions) -> TextFeatures{features [B*L, dim], pad}, dim()
//   TrainableTextEncoder<E>  also forward(captions, rng, ctx) / backward(ctx, dfeatures) / visit_parameters,
//                            so a trainer drives a learned encoder and a frozen one with the same code
//                            (a frozen one's backward does nothing and it visits no parameters).
//
// A concept failure alone prints a substitution trace; check_text_encoder<E>() and
// check_trainable_text_encoder<E>() instead stop the build with one sentence naming the first missing member.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"

#include <concepts>
#include <string>
#include <type_traits>
#include <vector>

namespace fcm::inline FCM_ABI::text {

// Token features of a batch of captions: sample b owns rows b*L .. b*L + pad.length(b) - 1 of `features`
// (L = pad.time), every sample has at least one valid token, and padded rows are exactly 0.
template <class T>
struct TextFeatures {
  Matrix<T> features;  // [B*L, dim]
  Padding pad;
};

namespace detail {

template <class E>
concept HasTextScalar = requires { typename E::Scalar; } &&
                        (std::same_as<typename E::Scalar, float> || std::same_as<typename E::Scalar, double>);

template <class E>
concept HasTextEncode = requires(const E& e, const std::vector<std::string>& captions) {
  { e.encode(captions) } -> std::same_as<TextFeatures<typename E::Scalar>>;
};

template <class E>
concept HasTextDim = requires(const E& e) {
  { e.dim() } -> std::convertible_to<Index>;
};

template <class E>
concept HasTextContext = requires { typename E::Context; } && std::default_initializable<typename E::Context>;

template <class E>
concept HasTextForward = requires(const E& e, const std::vector<std::string>& captions, Rng* rng,
                                  typename E::Context* ctx) {
  { e.forward(captions, rng, ctx) } -> std::same_as<TextFeatures<typename E::Scalar>>;
};

template <class E>
concept HasTextBackward = requires(E& e, const typename E::Context& ctx, const Matrix<typename E::Scalar>& d) {
  e.backward(ctx, d);
};

}  // namespace detail

template <class E>
concept TextEncoder = detail::HasTextScalar<E> && detail::HasTextEncode<E> && detail::HasTextDim<E>;

template <class E>
concept TrainableTextEncoder = TextEncoder<E> && detail::HasTextContext<E> && detail::HasTextForward<E> &&
                               detail::HasTextBackward<E> && HasParameters<E, typename E::Scalar>;

// static_assert(check_text_encoder<E>()) where a component takes a text encoder: each clause is tested in
// turn and only the first one that fails prints its sentence. Always true, so that the caller's
// static_assert adds no error of its own; use the concepts to test a type.
template <class E>
constexpr bool check_text_encoder() {
  if constexpr (!detail::HasTextScalar<E>) {
    static_assert(detail::HasTextScalar<E>,
                  "fcm::TextEncoder: the encoder must declare `using Scalar = float;` (or double), the scalar of "
                  "its features");
    return true;  // the sentence above is the only error
  } else if constexpr (!detail::HasTextEncode<E>) {
    static_assert(detail::HasTextEncode<E>,
                  "fcm::TextEncoder: the encoder must provide `TextFeatures<Scalar> encode(const "
                  "std::vector<std::string>& captions) const` returning token features [B*L, dim] and their Padding");
    return true;  // the sentence above is the only error
  } else if constexpr (!detail::HasTextDim<E>) {
    static_assert(detail::HasTextDim<E>,
                  "fcm::TextEncoder: the encoder must provide `Index dim() const`, the width of its features (the "
                  "flow head's text_dim)");
    return true;  // the sentence above is the only error
  } else {
    return true;
  }
}

template <class E>
constexpr bool check_trainable_text_encoder() {
  if constexpr (!TextEncoder<E>) {
    return check_text_encoder<E>();
  } else if constexpr (!detail::HasTextContext<E>) {
    static_assert(detail::HasTextContext<E>,
                  "fcm::TrainableTextEncoder: the encoder must declare a default-constructible `struct Context` "
                  "holding what its backward needs");
    return true;  // the sentence above is the only error
  } else if constexpr (!detail::HasTextForward<E>) {
    static_assert(detail::HasTextForward<E>,
                  "fcm::TrainableTextEncoder: the encoder must provide `TextFeatures<Scalar> forward(const "
                  "std::vector<std::string>& captions, Rng* rng, Context* ctx) const`");
    return true;  // the sentence above is the only error
  } else if constexpr (!detail::HasTextBackward<E>) {
    static_assert(detail::HasTextBackward<E>,
                  "fcm::TrainableTextEncoder: the encoder must provide `backward(const Context& ctx, const "
                  "Matrix<Scalar>& dfeatures)` adding to its parameter gradients");
    return true;  // the sentence above is the only error
  } else if constexpr (!HasParameters<E, typename E::Scalar>) {
    static_assert(HasParameters<E, typename E::Scalar>,
                  "fcm::TrainableTextEncoder: the encoder must provide `template <class F> void visit_parameters(F&& "
                  "f, const std::string& prefix)` (an empty one when it has no parameters)");
    return true;  // the sentence above is the only error
  } else {
    return true;
  }
}

}  // namespace fcm::text
