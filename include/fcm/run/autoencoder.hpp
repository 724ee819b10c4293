// The representation autoencoder a run holds (§3.1-3.3): motion features -> MotionEncoder -> Representation R
// (Hybrid / LatentOnly / TokenOnly: Table 3's rows) -> MotionDecoder -> features, built from the run's "model"
// section. This is what generation and evaluation need (encode, decode, the parameters a checkpoint holds);
// train::Autoencoder (train/autoencoder.hpp) adds the stages' losses, backward and freezing.
//
// Parameter names: "encoder.*", "repr.*", "decoder.*" (the codebook's EMA state is under repr.quantizer.*
// and non-trainable, so a checkpoint of the module holds it and AdamW skips it).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/repr/vae.hpp"
#include "fcm/run/config.hpp"

#include <string>

namespace fcm::inline FCM_ABI::run {

template <class R>
typename R::Config representation_config(const ModelConfig& m) {
  using C = typename R::Config;
  C c;
  if constexpr (requires { C::make(m.d_model, m.token_dim, m.latent_dim); }) {
    c = C::make(m.d_model, m.token_dim, m.latent_dim);  // Hybrid: token_dim + latent_dim
  } else {
    c = C::make(m.d_model, m.z_dim());  // one branch carries the whole width (Table 3)
  }
  if constexpr (requires { c.quantizer.codebook_size; c.quantizer.scales; }) {
    c.quantizer.codebook_size = m.codebook_size;
    c.quantizer.scales = m.scales;
  }
  return c;
}

inline MotionEncoderConfig encoder_config(const ModelConfig& m) {
  MotionEncoderConfig e;
  e.d_model = m.d_model;
  e.layers = m.layers;
  e.heads = m.heads;
  e.mlp_hidden = m.mlp_hidden;
  e.dropout = m.dropout;
  e.max_latent_len = m.max_latent_len;
  return e;
}

inline MotionDecoderConfig decoder_config(const ModelConfig& m) {
  MotionDecoderConfig d;
  d.latent = m.z_dim();
  d.d_model = m.d_model;
  d.layers = m.layers;
  d.heads = m.heads;
  d.mlp_hidden = m.mlp_hidden;
  d.dropout = m.dropout;
  d.max_latent_len = m.max_latent_len;
  return d;
}

template <class R>
class Autoencoder {
 public:
  using T = typename R::Scalar;
  using Repr = R;

  explicit Autoencoder(const ModelConfig& m)
      : cfg_(m), encoder_(encoder_config(m)), repr_(representation_config<R>(m)), decoder_(decoder_config(m)) {}

  const ModelConfig& config() const { return cfg_; }

  // x [B*T, 263] normalised features -> z [B*n, z_dim] (evaluation mode when rng is nullptr).
  Matrix<T> encode(const Matrix<T>& x, const Padding& frames, Rng* rng = nullptr) const {
    return encode_output(x, frames, rng).z;
  }
  // The same with everything the representation reports (token ids per scale, mu / logvar, losses).
  typename R::Output encode_output(const Matrix<T>& x, const Padding& frames, Rng* rng = nullptr) const {
    const Matrix<T> h = encoder_.forward(x, frames, rng, nullptr);
    return repr_.forward(h, encoder_.latent_padding(frames), rng, nullptr);
  }
  Matrix<T> decode(const Matrix<T>& z, const Padding& frames, Rng* rng = nullptr) const {
    return decoder_.forward(z, frames, rng, nullptr);
  }
  Matrix<T> reconstruct(const Matrix<T>& x, const Padding& frames) const { return decode(encode(x, frames), frames); }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    encoder_.visit_parameters(f, prefix + "encoder.");
    repr_.visit_parameters(f, prefix + "repr.");
    decoder_.visit_parameters(f, prefix + "decoder.");
  }

  MotionEncoder<T>& encoder() { return encoder_; }
  R& representation() { return repr_; }
  MotionDecoder<T>& decoder() { return decoder_; }

 protected:
  ModelConfig cfg_;
  MotionEncoder<T> encoder_;
  R repr_;
  MotionDecoder<T> decoder_;
};

}  // namespace fcm::run
