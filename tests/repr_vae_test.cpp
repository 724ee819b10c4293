// Gradient checks and behaviour of the pre-LN TransformerLayer, the skip-connected stack and the motion VAE's
// encoder and decoder (include/fcm/nn/transformer.hpp, include/fcm/repr/vae.hpp).
#include <fcm/core.hpp>
#include <fcm/nn/transformer.hpp>
#include <fcm/repr/vae.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::testing::check_gradients;
using fcm::testing::random_matrix;

namespace {

// Xavier weights plus non-trivial biases and norm scales, so a lost bias or an ignored norm weight shows.
template <class M>
void randomize(M& m, std::uint64_t seed) {
  fcm::initialize<double>(m, seed);
  fcm::Rng rng(seed + 100);
  for (auto& [name, p] : fcm::named_parameters<double>(m)) {
    const bool norm = name.find("norm") != std::string::npos;
    const bool bias = name.find("bias") != std::string::npos;
    const bool pos = name.find("pos_emb") != std::string::npos;
    if (bias || norm || pos)
      for (Index i = 0; i < p->value.size(); ++i)
        p->value.data()[i] = (norm && !bias ? 1.0 : 0.0) + 0.3 * rng.normal();
  }
}

// Any module with forward(x, pad, Rng*, Context*) and backward(ctx, dy) -> dx. `seed` != 0 turns dropout on,
// with the same mask in every forward (a fresh Rng of that seed), as finite differences need.
template <class M>
fcm::testing::GradCheckReport check_padded(M& m, const Matrix<double>& x, const Padding& pad, std::uint64_t seed = 0,
                                           const fcm::testing::GradCheckOptions& opt = {}) {
  using Ctx = typename M::Context;
  return check_gradients(
      m, {x},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        fcm::Rng rng(seed);
        Matrix<double> y = m.forward(in[0], pad, seed ? &rng : nullptr, &c);
        return std::pair<Matrix<double>, Ctx>(std::move(y), std::move(c));
      },
      [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{m.backward(c, dy)}; }, opt);
}

void fill_padding(Matrix<double>& x, const Padding& pad, double value) {
  for (Index b = 0; b < pad.batch; ++b)
    for (Index t = pad.length(b); t < pad.time; ++t) x.row(b * pad.time + t).setConstant(value + double(t));
}

bool padding_is_zero(const Matrix<double>& y, const Padding& pad) {
  for (Index b = 0; b < pad.batch; ++b)
    for (Index t = pad.length(b); t < pad.time; ++t)
      if (!y.row(b * pad.time + t).isZero(0.0)) return false;
  return true;
}

// The valid rows of sample b of a padded batch.
Matrix<double> sample_rows(const Matrix<double>& y, const Padding& pad, Index b) {
  return y.middleRows(b * pad.time, pad.length(b));
}

fcm::TransformerLayerConfig tiny_layer(bool qk_norm = false, double dropout = 0.0) {
  return {8, 2, 16, dropout, qk_norm};
}

fcm::MotionEncoderConfig tiny_encoder(Index layers = 3) {
  fcm::MotionEncoderConfig c;
  c.in = 5;
  c.d_model = 8;
  c.layers = layers;
  c.heads = 2;
  c.mlp_hidden = 16;
  c.dropout = 0.1;
  c.max_latent_len = 4;
  return c;
}

fcm::MotionDecoderConfig tiny_decoder(Index layers = 2) {
  fcm::MotionDecoderConfig c;
  c.latent = 6;
  c.d_model = 8;
  c.out = 5;
  c.layers = layers;
  c.heads = 2;
  c.mlp_hidden = 16;
  c.dropout = 0.1;
  c.max_latent_len = 4;
  return c;
}

}  // namespace

// ---------------------------------------------------------------------------------------------------------
// TransformerLayer

TEST_CASE("TransformerLayer passes the gradient check with padding", "[repr][vae][gradcheck]") {
  const Padding pad(5, {5, 3});
  const Matrix<double> x = random_matrix(10, 8, 1);
  SECTION("plain") {
    fcm::TransformerLayer<double> layer(tiny_layer());
    randomize(layer, 2);
    const auto rep = check_padded(layer, x, pad);
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("qk_norm") {
    fcm::TransformerLayer<double> layer(tiny_layer(true));
    randomize(layer, 3);
    const auto rep = check_padded(layer, x, pad);
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("dropout on (fixed mask)") {
    fcm::TransformerLayer<double> layer(tiny_layer(false, 0.3));
    randomize(layer, 4);
    const auto rep = check_padded(layer, x, pad, 77);
    INFO(rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("TransformerLayer: padded rows are zero and have no influence", "[repr][vae]") {
  fcm::TransformerLayer<double> layer(tiny_layer(true));
  randomize(layer, 5);
  const Padding pad(6, {6, 4});
  Matrix<double> x = random_matrix(12, 8, 6);
  fcm::TransformerLayer<double>::Context c1, c2;
  const Matrix<double> y1 = layer.forward(x, pad, nullptr, &c1);
  fill_padding(x, pad, 1e3);
  const Matrix<double> y2 = layer.forward(x, pad, nullptr, &c2);
  CHECK(padding_is_zero(y1, pad));
  CHECK(y1 == y2);  // exactly: padded rows are never read
  // Sample 1 alone, at its own length, gives the same rows.
  const Padding alone(4, {4});
  const Matrix<double> y_alone = layer.forward(x.middleRows(6, 4), alone);
  CHECK((y_alone - sample_rows(y1, pad, 1)).cwiseAbs().maxCoeff() < 1e-12);
  // Backward: dy on padded rows is ignored and padded rows get no gradient.
  Matrix<double> dy = random_matrix(12, 8, 7);
  fcm::zero_grad<double>(layer);
  const Matrix<double> dx1 = layer.backward(c1, dy);
  fill_padding(dy, pad, 5.0);
  const Matrix<double> dx2 = layer.backward(c1, dy);
  CHECK(dx1 == dx2);
  CHECK(padding_is_zero(dx1, pad));
}

TEST_CASE("TransformerLayer: dropout only with an Rng, reproducible from its seed", "[repr][vae]") {
  fcm::TransformerLayer<double> layer(tiny_layer(false, 0.5));
  randomize(layer, 8);
  const Padding pad = Padding::full(2, 4);
  const Matrix<double> x = random_matrix(8, 8, 9);
  CHECK(layer.forward(x, pad) == layer.forward(x, pad, nullptr));
  fcm::Rng r1(3), r2(3), r3(4);
  const Matrix<double> a = layer.forward(x, pad, &r1), b = layer.forward(x, pad, &r2), c = layer.forward(x, pad, &r3);
  CHECK(a == b);
  CHECK((a - layer.forward(x, pad)).cwiseAbs().maxCoeff() > 1e-3);
  CHECK((a - c).cwiseAbs().maxCoeff() > 1e-3);
}

TEST_CASE("TransformerLayer rejects bad arguments", "[repr][vae]") {
  CHECK_THROWS_AS(fcm::TransformerLayer<double>(fcm::TransformerLayerConfig{9, 2, 16}), fcm::ShapeError);
  CHECK_THROWS_AS(fcm::TransformerLayer<double>(fcm::TransformerLayerConfig{8, 2, 16, 1.0}), fcm::ShapeError);
  fcm::TransformerLayer<double> layer(tiny_layer());
  CHECK(layer.config().mlp_hidden == 16);
  CHECK(fcm::TransformerLayer<double>(fcm::TransformerLayerConfig{8, 2}).config().mlp_hidden == 32);
  CHECK_THROWS_AS(layer.forward(Matrix<double>::Zero(8, 7), Padding::full(2, 4)), fcm::ShapeError);
  CHECK_THROWS_AS(layer.forward(Matrix<double>::Zero(9, 8), Padding::full(2, 4)), fcm::ShapeError);
}

// ---------------------------------------------------------------------------------------------------------
// SkipTransformer

TEST_CASE("SkipTransformer passes the gradient check (odd: middle block, even: none)", "[repr][vae][gradcheck]") {
  const Padding pad(5, {5, 3});
  const Matrix<double> x = random_matrix(10, 8, 11);
  for (Index layers : {1, 2, 3}) {
    DYNAMIC_SECTION("layers " << layers) {
      fcm::SkipTransformer<double> st(fcm::SkipTransformerConfig{8, 2, 16, layers, 0.0});
      randomize(st, 12 + static_cast<std::uint64_t>(layers));
      CHECK(st.has_middle() == (layers % 2 == 1));
      const auto rep = check_padded(st, x, pad);
      INFO(rep);
      CHECK(rep.ok);
    }
  }
}

TEST_CASE("SkipTransformer has MLD's blocks and names", "[repr][vae]") {
  fcm::SkipTransformer<double> st5(fcm::SkipTransformerConfig{8, 2, 16, 5});
  std::vector<std::string> names;
  for (auto& [n, p] : fcm::named_parameters<double>(st5)) names.push_back(n);
  auto has = [&](const std::string& s) { return std::find(names.begin(), names.end(), s) != names.end(); };
  CHECK(has("input_blocks.1.attn.q_proj.weight"));
  CHECK_FALSE(has("input_blocks.2.attn.q_proj.weight"));
  CHECK(has("middle_block.mlp.fc2.bias"));
  CHECK(has("output_blocks.1.norm2.weight"));
  CHECK(has("linear_blocks.1.weight"));
  CHECK(has("norm.bias"));
  fcm::SkipTransformer<double> st6(fcm::SkipTransformerConfig{8, 2, 16, 6});
  names.clear();
  for (auto& [n, p] : fcm::named_parameters<double>(st6)) names.push_back(n);
  CHECK(has("input_blocks.2.norm1.weight"));
  CHECK(has("output_blocks.2.norm1.weight"));
  CHECK_FALSE(has("middle_block.norm1.weight"));
  CHECK_THROWS_AS(fcm::SkipTransformer<double>(fcm::SkipTransformerConfig{8, 2, 16, 0}), fcm::ShapeError);
}

// ---------------------------------------------------------------------------------------------------------
// Lengths

TEST_CASE("VAE lengths: floor(L/2) twice, also for T not divisible by 4", "[repr][vae]") {
  struct Case { Index t; std::vector<Index> l; Index n; std::vector<Index> ln; };
  for (const Case& c : {Case{8, {8, 5}, 2, {2, 1}}, Case{10, {10, 7}, 2, {2, 1}}, Case{11, {11, 4}, 2, {2, 1}},
                        Case{13, {13, 9}, 3, {3, 2}}, Case{196, {196, 41}, 49, {49, 10}}}) {
    const Padding lp = fcm::vae_latent_padding(Padding(c.t, c.l));
    CHECK(lp.time == c.n);
    CHECK(lp.lengths == c.ln);
  }
  // The encoder's convolutions give the same lengths as the formula the decoder uses.
  fcm::MotionEncoder<double> enc(tiny_encoder());
  randomize(enc, 20);
  for (Index t : {8, 9, 10, 11, 12}) {
    const Padding pad(t, {t, 4});
    const Padding lp = enc.latent_padding(pad);
    const Matrix<double> h = enc.forward(random_matrix(2 * t, 5, 21), pad);
    CHECK(h.rows() == 2 * lp.time);
    CHECK(h.cols() == 8);
    CHECK(padding_is_zero(h, lp));
  }
}

// ---------------------------------------------------------------------------------------------------------
// Encoder

TEST_CASE("MotionEncoder passes the gradient check", "[repr][vae][gradcheck]") {
  for (Index layers : {3, 2}) {
    DYNAMIC_SECTION("layers " << layers) {
      fcm::MotionEncoder<double> enc(tiny_encoder(layers));
      randomize(enc, 30);
      const Padding pad(11, {11, 8});
      const auto rep = check_padded(enc, random_matrix(22, 5, 31), pad);
      INFO(rep);
      CHECK(rep.ok);
    }
  }
  SECTION("dropout on (fixed mask)") {
    fcm::MotionEncoder<double> enc(tiny_encoder(1));
    randomize(enc, 32);
    const auto rep = check_padded(enc, random_matrix(18, 5, 33), Padding(9, {9, 6}), 5);
    INFO(rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("MotionEncoder: padded frames have no influence, each sample as if alone", "[repr][vae]") {
  fcm::MotionEncoder<double> enc(tiny_encoder());
  randomize(enc, 40);
  const Padding pad(12, {12, 9});
  const Padding lp = enc.latent_padding(pad);
  Matrix<double> x = random_matrix(24, 5, 41);
  fcm::MotionEncoder<double>::Context c;
  const Matrix<double> h1 = enc.forward(x, pad, nullptr, &c);
  fill_padding(x, pad, -1e3);
  const Matrix<double> h2 = enc.forward(x, pad);
  CHECK(h1 == h2);
  CHECK(padding_is_zero(h1, lp));
  for (Index b = 0; b < 2; ++b) {
    const Padding alone = Padding::full(1, pad.length(b));
    const Matrix<double> hb = enc.forward(x.middleRows(b * 12, pad.length(b)), alone);
    REQUIRE(hb.rows() == lp.length(b));
    CHECK((hb - sample_rows(h1, lp, b)).cwiseAbs().maxCoeff() < 1e-12);
  }
  fcm::zero_grad<double>(enc);
  const Matrix<double> dx = enc.backward(c, random_matrix(lp.rows(), 8, 42));
  CHECK(dx.rows() == 24);
  CHECK(padding_is_zero(dx, pad));
}

TEST_CASE("MotionEncoder rejects bad arguments", "[repr][vae]") {
  fcm::MotionEncoder<double> enc(tiny_encoder());
  CHECK_THROWS_AS(enc.forward(Matrix<double>::Zero(16, 4), Padding::full(2, 8)), fcm::ShapeError);  // width
  CHECK_THROWS_AS(enc.forward(Matrix<double>::Zero(15, 5), Padding::full(2, 8)), fcm::ShapeError);  // rows
  CHECK_THROWS_AS(enc.forward(Matrix<double>::Zero(16, 5), Padding(8, {8, 3})), fcm::ShapeError);   // < 4 frames
  CHECK_THROWS_AS(enc.forward(Matrix<double>::Zero(6, 5), Padding::full(2, 3)), fcm::ShapeError);   // T < 4
  CHECK_THROWS_AS(enc.forward(Matrix<double>::Zero(40, 5), Padding::full(2, 20)), fcm::ShapeError); // > max_latent_len
  CHECK_NOTHROW(enc.forward(Matrix<double>::Zero(38, 5), Padding::full(2, 19)));                   // 4 latent frames
}

// ---------------------------------------------------------------------------------------------------------
// Decoder

TEST_CASE("MotionDecoder passes the gradient check", "[repr][vae][gradcheck]") {
  for (Index layers : {2, 3}) {
    DYNAMIC_SECTION("layers " << layers) {
      fcm::MotionDecoder<double> dec(tiny_decoder(layers));
      randomize(dec, 50);
      const Padding frames(11, {11, 9});  // latent 2 x {2, 2}, half 5 x {5, 4}
      const auto rep = check_padded(dec, random_matrix(4, 6, 51), frames);
      INFO(rep);
      CHECK(rep.ok);
    }
  }
  SECTION("odd lengths at both stages, dropout on") {
    fcm::MotionDecoder<double> dec(tiny_decoder(1));
    randomize(dec, 52);
    const Padding frames(15, {15, 6});  // latent 3 x {3, 1}, half 7 x {7, 3}
    const auto rep = check_padded(dec, random_matrix(6, 6, 53), frames, 9);
    INFO(rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("MotionDecoder: output has the target's T, padded rows zero and without influence", "[repr][vae]") {
  fcm::MotionDecoder<double> dec(tiny_decoder());
  randomize(dec, 60);
  for (Index t : {8, 10, 11, 13, 14}) {
    const Padding frames(t, {t, t - 3});
    const Padding lp = dec.latent_padding(frames);
    Matrix<double> z = random_matrix(lp.rows(), 6, 61);
    fcm::MotionDecoder<double>::Context c;
    const Matrix<double> y1 = dec.forward(z, frames, nullptr, &c);
    CHECK(y1.rows() == 2 * t);
    CHECK(y1.cols() == 5);
    CHECK(padding_is_zero(y1, frames));
    CHECK_FALSE(y1.row(t + frames.length(1) - 1).isZero(0.0));  // the last valid frame is real output
    fill_padding(z, lp, 1e3);
    CHECK(dec.forward(z, frames) == y1);
    for (Index b = 0; b < 2; ++b) {
      const Padding alone = Padding::full(1, frames.length(b));
      const Matrix<double> yb = dec.forward(z.middleRows(b * lp.time, lp.length(b)), alone);
      CHECK((yb - sample_rows(y1, frames, b)).cwiseAbs().maxCoeff() < 1e-12);
    }
    fcm::zero_grad<double>(dec);
    const Matrix<double> dz = dec.backward(c, random_matrix(2 * t, 5, 62));
    CHECK(dz.rows() == lp.rows());
    CHECK(padding_is_zero(dz, lp));
  }
}

TEST_CASE("MotionDecoder rejects bad arguments", "[repr][vae]") {
  fcm::MotionDecoder<double> dec(tiny_decoder());
  CHECK_THROWS_AS(dec.forward(Matrix<double>::Zero(4, 5), Padding::full(2, 8)), fcm::ShapeError);  // width
  CHECK_THROWS_AS(dec.forward(Matrix<double>::Zero(6, 6), Padding::full(2, 8)), fcm::ShapeError);  // rows != 2 x 2
  CHECK_THROWS_AS(dec.forward(Matrix<double>::Zero(4, 6), Padding(8, {8, 2})), fcm::ShapeError);   // < 4 frames
  CHECK_NOTHROW(dec.forward(Matrix<double>::Zero(4, 6), Padding::full(2, 8)));
}

TEST_CASE("Encoder then decoder: a round trip keeps lengths, float runs", "[repr][vae]") {
  fcm::MotionEncoder<float> enc(tiny_encoder());
  fcm::MotionDecoderConfig dc = tiny_decoder();
  dc.latent = 8;
  fcm::MotionDecoder<float> dec(dc);
  fcm::initialize<float>(enc, 70);
  fcm::initialize<float>(dec, 71);
  const Padding frames(13, {13, 10});
  const Matrix<float> x = random_matrix(26, 5, 72).cast<float>();
  const Matrix<float> h = enc.forward(x, frames);
  const Matrix<float> y = dec.forward(h, frames);
  CHECK(y.rows() == 26);
  CHECK(y.allFinite());
  CHECK(padding_is_zero(y.cast<double>(), frames));
}
