// Gradient checks and behaviour of the sequence layers: Embedding, LearnedPositionalEmbedding,
// TimestepFeatures, Conv1d and TimeResample.
#include <fcm/core.hpp>
#include <fcm/nn/conv1d.hpp>
#include <fcm/nn/embedding.hpp>
#include <fcm/nn/pooling.hpp>
#include <fcm/nn/resample.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>

using fcm::Index;
using fcm::Matrix;
using fcm::testing::check_gradients;
using fcm::testing::check_layer;
using fcm::testing::random_matrix;
using Catch::Matchers::Contains;

namespace {
void randomise(auto& module, std::uint64_t seed) {
  fcm::Rng rng(seed);
  for (auto& [n, p] : fcm::named_parameters<double>(module))
    for (Index i = 0; i < p->value.size(); ++i) p->value.data()[i] = rng.normal(0.0, 0.5);
}

// A direct transcription of the Conv1d definition, one output element at a time, for the layer to agree with.
Matrix<double> naive_conv1d(fcm::Conv1d<double>& conv, const Matrix<double>& x, Index batch, Index time) {
  const auto& c = conv.config();
  const Index tout = conv.output_length(time);
  Matrix<double> y = Matrix<double>::Zero(batch * tout, c.out);
  for (Index b = 0; b < batch; ++b)
    for (Index t = 0; t < tout; ++t)
      for (Index o = 0; o < c.out; ++o) {
        double s = c.bias ? conv.bias().value(0, o) : 0.0;
        for (Index i = 0; i < c.in; ++i)
          for (Index j = 0; j < c.kernel; ++j) {
            const Index src = t * c.stride - c.padding + j * c.dilation;
            if (src >= 0 && src < time) s += conv.weight().value(o, i * c.kernel + j) * x(b * time + src, i);
          }
        y(b * tout + t, o) = s;
      }
  return y;
}
}  // namespace

// ---------------------------------------------------------------------------------------------- Embedding

TEST_CASE("Embedding passes the gradient checker with repeated ids", "[nn][gradcheck][sequence]") {
  const Index vocab = 7, dim = 3;
  fcm::Embedding<double> emb(vocab, dim);
  fcm::initialize<double>(emb, 1);
  using Ctx = fcm::Embedding<double>::Context;
  // The ids travel as a [N, 1] matrix only so the checker's interleaved forward sees other ids; their
  // gradient is "none" (an empty matrix), so no finite difference is taken over them.
  Matrix<double> ids(9, 1);
  ids << 2, 5, 2, 0, 2, 6, 5, 1, 2;
  auto to_ids = [&](const Matrix<double>& m) {
    std::vector<Index> v;
    for (Index i = 0; i < m.rows(); ++i) v.push_back(((std::lround(m(i, 0)) % vocab) + vocab) % vocab);
    return v;
  };
  auto rep = check_gradients(
      emb, {ids},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        Matrix<double> y = emb.forward(to_ids(in[0]), &c);
        return std::pair{y, c};
      },
      [&](const Ctx& c, const Matrix<double>& dy) {
        emb.backward(c, dy);
        return std::vector<Matrix<double>>{Matrix<double>()};
      });
  INFO(rep);
  CHECK(rep.ok);
  CHECK(rep.checked == vocab * dim);  // parameters only: indices are not differentiable
}

TEST_CASE("Embedding looks rows up and sums the gradient of a repeated id", "[nn][sequence]") {
  fcm::Embedding<double> emb(5, 4);
  fcm::initialize<double>(emb, 2);
  fcm::Embedding<double>::Context ctx;
  const Matrix<double> y = emb.forward({3, 1, 3}, &ctx);
  REQUIRE(y.rows() == 3);
  CHECK(y.row(0) == emb.weight().value.row(3));
  CHECK(y.row(1) == emb.weight().value.row(1));
  CHECK(y.row(2) == emb.weight().value.row(3));
  const Matrix<double> dy = random_matrix(3, 4, 3);
  emb.backward(ctx, dy);
  CHECK(emb.weight().grad.row(3).isApprox(dy.row(0) + dy.row(2)));
  CHECK(emb.weight().grad.row(1) == dy.row(1));
  CHECK(emb.weight().grad.row(0).isZero());
  CHECK(emb.forward({}).rows() == 0);
}

TEST_CASE("Embedding rejects an out-of-range id, naming it and the vocabulary size", "[nn][sequence]") {
  fcm::Embedding<float> emb(10, 4);
  CHECK_THROWS_AS(emb.forward({1, 10}), fcm::ShapeError);
  CHECK_THROWS_WITH(emb.forward({1, 12}), Contains("id 12") && Contains("vocab=10") && Contains("Embedding"));
  CHECK_THROWS_WITH(emb.forward({-1}), Contains("id -1"));
  CHECK_THROWS_AS(fcm::Embedding<float>(0, 4), fcm::ShapeError);
}

TEST_CASE("Embedding initialises like PyTorch: N(0, 1)", "[nn][sequence]") {
  fcm::Embedding<double> emb(200, 50);
  fcm::initialize<double>(emb, 4);
  const auto& w = emb.weight().value;
  const double mean = w.mean();
  const double var = (w.array() - mean).square().mean();
  CHECK(std::abs(mean) < 0.03);
  CHECK(std::sqrt(var) == Approx(1.0).margin(0.03));
  CHECK(emb.weight().shape == std::vector<Index>{200, 50});
}

// ------------------------------------------------------------------------------ LearnedPositionalEmbedding

TEST_CASE("LearnedPositionalEmbedding passes the gradient checker for several batch sizes", "[nn][gradcheck][sequence]") {
  for (Index batch : {1, 3}) {
    const Index time = 4, dim = 3;
    fcm::LearnedPositionalEmbedding<double> pos(6, dim);
    randomise(pos, 5);
    using Ctx = fcm::LearnedPositionalEmbedding<double>::Context;
    auto rep = check_gradients(
        pos, {random_matrix(batch * time, dim, 6)},
        [&](const std::vector<Matrix<double>>& in) {
          Ctx c;
          Matrix<double> y = pos.forward(in[0], batch, time, &c);
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{pos.backward(c, dy)}; });
    INFO("batch " << batch << "\n" << rep);
    CHECK(rep.ok);
    CHECK(rep.checked == batch * time * dim + 6 * dim);  // rows t >= T must get exactly zero gradient too
  }
}

TEST_CASE("LearnedPositionalEmbedding adds row t of its table to position t of every sample", "[nn][sequence]") {
  fcm::LearnedPositionalEmbedding<double> pos(fcm::LearnedPositionalEmbeddingConfig{5, 2});
  CHECK(pos.config().max_len == 5);
  CHECK(fcm::LearnedPositionalEmbeddingConfig{}.max_len == 1024);
  randomise(pos, 7);
  const Matrix<double> y = pos.forward(Matrix<double>::Zero(2 * 3, 2), 2, 3);
  for (Index b = 0; b < 2; ++b)
    for (Index t = 0; t < 3; ++t) CHECK(y.row(b * 3 + t) == pos.weight().value.row(t));
  CHECK_NOTHROW(pos.forward(Matrix<double>::Zero(5, 2), 1, 5));
  CHECK_THROWS_WITH(pos.forward(Matrix<double>::Zero(6, 2), 1, 6), Contains("exceeds max_len 5"));
  CHECK_THROWS_AS(pos.forward(Matrix<double>::Zero(6, 2), 2, 2), fcm::ShapeError);
}

// ---------------------------------------------------------------------------------------- TimestepFeatures

TEST_CASE("TimestepFeatures passes the gradient checker with respect to t", "[nn][gradcheck][sequence]") {
  struct Case {
    Index dim;
    double time_scale;
    double t_scale;
  };
  for (auto c : {Case{8, 1000.0, 1.0}, Case{7, 1000.0, 1.0}, Case{6, 1.0, 3.0}}) {
    fcm::TimestepFeatures<double> tf(fcm::TimestepFeaturesConfig{c.dim, 10000.0, c.time_scale});
    Matrix<double> t = random_matrix(4, 1, 8).cwiseAbs() * c.t_scale;
    fcm::testing::GradCheckOptions o;
    o.interleave_perturbation = 0.1;
    auto rep = check_layer(tf, t, o);
    INFO("dim " << c.dim << " time_scale " << c.time_scale << "\n" << rep);
    CHECK(rep.ok);
    CHECK(rep.checked == 4);
  }
}

TEST_CASE("TimestepFeatures follows DiT's formula: cosines first, zero column for odd dim", "[nn][sequence]") {
  fcm::TimestepFeatures<double> tf(fcm::TimestepFeaturesConfig{7, 10000.0, 1000.0});
  CHECK(fcm::TimestepFeaturesConfig{}.time_scale == 1000.0);
  Matrix<double> t(2, 1);
  t << 0.0, 0.25;
  const Matrix<double> y = tf.forward(t);
  REQUIRE(y.cols() == 7);
  CHECK(y.row(0).head(3).isOnes());   // cos(0)
  CHECK(y.row(0).tail(4).isZero());   // sin(0) and the padding column
  CHECK(y(1, 6) == 0.0);
  // half = 3, f_i = 10000^(-i/3), argument 250 * f_i
  for (Index i = 0; i < 3; ++i) {
    const double a = 250.0 * std::pow(10000.0, -static_cast<double>(i) / 3.0);
    CHECK(y(1, i) == Approx(std::cos(a)).margin(1e-12));
    CHECK(y(1, 3 + i) == Approx(std::sin(a)).margin(1e-12));
  }
  // time_scale multiplies t: features of t at scale 1000 are those of 1000 t at scale 1
  fcm::TimestepFeatures<double> raw(fcm::TimestepFeaturesConfig{7, 10000.0, 1.0});
  CHECK(raw.forward(t * 1000.0).isApprox(y, 1e-12));
  CHECK_THROWS_AS(tf.forward(Matrix<double>::Zero(2, 2)), fcm::ShapeError);
}

TEST_CASE("TimestepFeatures in float is accurate for t from 0 to 1 at time_scale 1000", "[nn][sequence]") {
  const Matrix<double> t = random_matrix(16, 1, 9).cwiseAbs().cwiseMin(1.0).cast<float>().cast<double>();
  const Matrix<double> yd = fcm::TimestepFeatures<double>(fcm::TimestepFeaturesConfig{64}).forward(t);
  const Matrix<float> yf = fcm::TimestepFeatures<float>(fcm::TimestepFeaturesConfig{64}).forward(t.cast<float>());
  CHECK((yf.cast<double>() - yd).cwiseAbs().maxCoeff() < 1e-6);
}

// ------------------------------------------------------------------------------------------------- Conv1d

TEST_CASE("Conv1d passes the gradient checker: stride, dilation, padding, no bias, several batches",
          "[nn][gradcheck][sequence]") {
  const fcm::Conv1dConfig configs[] = {
      {3, 4, 3, 1, 1, 1, true},   // 'same' length
      {3, 2, 3, 2, 1, 1, true},   // stride 2
      {2, 3, 3, 1, 2, 2, false},  // dilation 2, no bias
      {2, 3, 2, 2, 2, 0, true},   // stride and dilation, no padding
      {2, 2, 1, 1, 1, 0, true},   // pointwise
  };
  for (const auto& cfg : configs)
    for (Index batch : {1, 2, 3}) {
      const Index time = 7;
      fcm::Conv1d<double> conv(cfg);
      randomise(conv, 10);
      using Ctx = fcm::Conv1d<double>::Context;
      auto rep = check_gradients(
          conv, {random_matrix(batch * time, cfg.in, 11 + batch)},
          [&](const std::vector<Matrix<double>>& in) {
            Ctx c;
            Matrix<double> y = conv.forward(in[0], batch, time, &c);
            return std::pair{y, c};
          },
          [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{conv.backward(c, dy)}; });
      INFO("k=" << cfg.kernel << " s=" << cfg.stride << " d=" << cfg.dilation << " p=" << cfg.padding
                << " bias=" << cfg.bias << " batch=" << batch << "\n" << rep);
      CHECK(rep.ok);
      CHECK(rep.checked == batch * time * cfg.in + cfg.out * cfg.in * cfg.kernel + (cfg.bias ? cfg.out : 0));
    }
}

TEST_CASE("Conv1d on a padded batch passes the gradient checker", "[nn][gradcheck][sequence]") {
  fcm::Conv1d<double> conv(fcm::Conv1dConfig{2, 3, 3, 2, 1, 1, true});
  randomise(conv, 12);
  const fcm::Padding pad(6, {6, 3, 1});
  using Ctx = fcm::Conv1d<double>::Context;
  auto rep = check_gradients(
      conv, {random_matrix(pad.rows(), 2, 13)},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        Matrix<double> y = conv.forward(in[0], pad, &c);
        return std::pair{y, c};
      },
      [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{conv.backward(c, dy)}; });
  INFO(rep);
  CHECK(rep.ok);
}

TEST_CASE("Conv1d equals its definition and PyTorch's output-length formula", "[nn][sequence]") {
  const fcm::Conv1dConfig configs[] = {{3, 4, 3, 1, 1, 1, true}, {3, 2, 4, 2, 1, 1, true}, {2, 3, 3, 3, 2, 2, false}};
  for (const auto& cfg : configs) {
    fcm::Conv1d<double> conv(cfg);
    randomise(conv, 14);
    const Matrix<double> x = random_matrix(2 * 9, cfg.in, 15);
    const Matrix<double> y = conv.forward(x, 2, 9);
    CHECK(y.rows() == 2 * conv.output_length(9));
    CHECK(y.isApprox(naive_conv1d(conv, x, 2, 9), 1e-12));
  }
  // floor((T + 2p - d(k-1) - 1)/s) + 1
  CHECK(fcm::Conv1d<float>(fcm::Conv1dConfig{1, 1, 3, 1, 1, 1}).output_length(10) == 10);
  CHECK(fcm::Conv1d<float>(fcm::Conv1dConfig{1, 1, 4, 2, 1, 1}).output_length(196) == 98);
  CHECK(fcm::Conv1d<float>(fcm::Conv1dConfig{1, 1, 3, 2, 1, 1}).output_length(7) == 4);
  CHECK(fcm::Conv1d<float>(fcm::Conv1dConfig{1, 1, 3, 1, 3, 0}).output_length(7) == 1);
  CHECK(fcm::Conv1d<float>(fcm::Conv1dConfig{1, 1, 5, 3, 2, 2}).output_length(11) == 3);
  fcm::Conv1d<float> big(fcm::Conv1dConfig{1, 1, 3, 1, 3, 0});
  CHECK_THROWS_WITH(big.output_length(6), Contains("too short"));
  CHECK_THROWS_AS(big.forward(Matrix<float>::Zero(6, 1), 1, 6), fcm::ShapeError);
  CHECK_THROWS_AS(big.forward(Matrix<float>::Zero(8, 2), 1, 8), fcm::ShapeError);  // wrong channel count
  CHECK_THROWS_AS(fcm::Conv1d<float>(fcm::Conv1dConfig{1, 1, 3, 0}), fcm::ShapeError);
  // The weight's logical shape is PyTorch's [out, in, k], stored [out, in*k].
  fcm::Conv1d<float> c(fcm::Conv1dConfig{3, 4, 5});
  CHECK(c.weight().shape == std::vector<Index>{4, 3, 5});
  CHECK(c.weight().value.rows() == 4);
  CHECK(c.weight().value.cols() == 15);
}

TEST_CASE("Conv1d on wide channels, every kernel size 1..6, matches its definition and gradients in both precisions",
          "[nn][gradcheck][sequence]") {
  // im2col / col2im have a compile-time-k path for k <= 4 (vectorised over channels) and a generic one beyond;
  // 37 channels run the vector bodies and their remainders, which the few-channel cases above never reach.
  const Index batch = 2, time = 13;
  for (Index k = 1; k <= 6; ++k) {
    const fcm::Conv1dConfig cfg{37, 5, k, 2, k % 2 + 1, k / 2, true};  // stride 2, dilation 2 or 1, padding
    fcm::Conv1d<double> conv(cfg);
    randomise(conv, 20 + static_cast<std::uint64_t>(k));
    const Matrix<double> x = random_matrix(batch * time, cfg.in, 30 + static_cast<std::uint64_t>(k));
    INFO("k=" << k);
    CHECK(conv.forward(x, batch, time).isApprox(naive_conv1d(conv, x, batch, time), 1e-12));

    using Ctx = fcm::Conv1d<double>::Context;
    fcm::Conv1d<double> checked = conv;
    auto rep = check_gradients(
        checked, {x},
        [&](const std::vector<Matrix<double>>& in) {
          Ctx c;
          Matrix<double> y = checked.forward(in[0], batch, time, &c);
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{checked.backward(c, dy)}; });
    INFO(rep);
    CHECK(rep.ok);

    // float runs the same code at twice the vector width; it must agree with double to float precision.
    fcm::Conv1d<float> convf(cfg);
    convf.weight().value = conv.weight().value.cast<float>();
    convf.bias().value = conv.bias().value.cast<float>();
    const Matrix<double> dy = random_matrix(batch * conv.output_length(time), cfg.out, 40);
    Ctx cd;
    fcm::Conv1d<float>::Context cf;
    const Matrix<double> yd = conv.forward(x, batch, time, &cd);
    const Matrix<float> yf = convf.forward(x.cast<float>(), batch, time, &cf);
    const Matrix<double> dxd = conv.backward(cd, dy);
    const Matrix<float> dxf = convf.backward(cf, dy.cast<float>());
    CHECK(yf.cast<double>().isApprox(yd, 1e-5));
    CHECK(dxf.cast<double>().isApprox(dxd, 1e-5));
    CHECK(convf.weight().grad.cast<double>().isApprox(conv.weight().grad, 1e-5));
    CHECK(convf.bias().grad.cast<double>().isApprox(conv.bias().grad, 1e-5));
  }
}

TEST_CASE("Conv1d on a padded batch equals each sample alone and ignores what padding rows hold",
          "[nn][sequence]") {
  fcm::Conv1d<double> conv(fcm::Conv1dConfig{2, 3, 3, 2, 1, 1, true});
  randomise(conv, 16);
  const fcm::Padding pad(8, {8, 5, 1});
  Matrix<double> x = random_matrix(pad.rows(), 2, 17);
  const Matrix<double> y = conv.forward(x, pad);
  const fcm::Padding opad = conv.output_padding(pad);
  CHECK(opad.time == 4);
  CHECK(opad.lengths == std::vector<Index>{4, 3, 1});
  for (Index b = 0; b < pad.batch; ++b) {
    const Index n = pad.length(b), m = opad.length(b);
    const Matrix<double> alone = conv.forward(x.middleRows(b * 8, n), 1, n);
    CHECK(y.middleRows(b * 4, m).isApprox(alone, 1e-12));
    CHECK(y.middleRows(b * 4 + m, 4 - m).isZero());
  }
  for (Index r = 0; r < pad.rows(); ++r)
    if (!pad.valid(r)) x.row(r).setConstant(1e6);
  CHECK(conv.forward(x, pad) == y);
}

TEST_CASE("Conv1d initialises Xavier-uniform over fan_in = in*k, fan_out = out*k, zero bias", "[nn][sequence]") {
  fcm::Conv1d<double> conv(fcm::Conv1dConfig{16, 8, 3});
  fcm::initialize<double>(conv, 18);
  const double bound = std::sqrt(6.0 / (16 * 3 + 8 * 3));
  CHECK(conv.weight().value.cwiseAbs().maxCoeff() <= bound);
  CHECK(conv.weight().value.cwiseAbs().maxCoeff() > 0.9 * bound);
  CHECK(conv.bias().value.isZero());
}

// -------------------------------------------------------------------------------------------- TimeResample

TEST_CASE("TimeResample (area and linear) passes the gradient checker for uneven lengths", "[nn][gradcheck][sequence]") {
  struct Case {
    fcm::ResampleMode mode;
    Index t_in, t_out;
  };
  using M = fcm::ResampleMode;
  for (auto c : {Case{M::Area, 9, 4}, Case{M::Area, 8, 4}, Case{M::Area, 4, 7}, Case{M::Area, 5, 5},
                 Case{M::Linear, 4, 9}, Case{M::Linear, 3, 6}, Case{M::Linear, 9, 4}, Case{M::Linear, 5, 5}})
    for (Index batch : {1, 2}) {
      fcm::TimeResample<double> rs(c.mode, c.t_in, c.t_out);
      fcm::testing::NoParameters none;
      using Ctx = fcm::TimeResample<double>::Context;
      auto rep = check_gradients(
          none, {random_matrix(batch * c.t_in, 2, 19)},
          [&](const std::vector<Matrix<double>>& in) {
            Ctx ctx;
            Matrix<double> y = rs.forward(in[0], batch, &ctx);
            return std::pair{y, ctx};
          },
          [&](const Ctx& ctx, const Matrix<double>& dy) { return std::vector<Matrix<double>>{rs.backward(ctx, dy)}; });
      INFO(fcm::resample_mode_name(c.mode) << " " << c.t_in << " -> " << c.t_out << " batch " << batch << "\n" << rep);
      CHECK(rep.ok);
      CHECK(rep.checked == batch * c.t_in * 2);
    }
}

TEST_CASE("Area downsampling averages PyTorch's adaptive windows and keeps a constant constant", "[nn][sequence]") {
  using M = fcm::ResampleMode;
  for (auto [t_in, t_out] : {std::pair<Index, Index>{49, 13}, {10, 3}, {7, 10}, {6, 6}}) {
    const Matrix<double> c = Matrix<double>::Constant(2 * t_in, 3, 2.5);
    CHECK(fcm::TimeResample<double>(M::Area, t_in, t_out).forward(c, 2).isApprox(Matrix<double>::Constant(2 * t_out, 3, 2.5)));
  }
  // 10 -> 3: windows [0, 4), [3, 7), [6, 10)
  Matrix<double> x(10, 1);
  for (Index t = 0; t < 10; ++t) x(t, 0) = static_cast<double>(t * t);
  const Matrix<double> y = fcm::TimeResample<double>(M::Area, 10, 3).forward(x, 1);
  CHECK(y(0, 0) == Approx((0 + 1 + 4 + 9) / 4.0));
  CHECK(y(1, 0) == Approx((9 + 16 + 25 + 36) / 4.0));
  CHECK(y(2, 0) == Approx((36 + 49 + 64 + 81) / 4.0));
  // divisible: plain block means; upsampling by an integer factor: repetition
  const Matrix<double> w = fcm::resample_weights(M::Area, 6, 2);
  CHECK(w.row(0).head(3).isConstant(1.0 / 3));
  CHECK(w.row(0).tail(3).isZero());
  const Matrix<double> up = fcm::resample_weights(M::Area, 2, 6);
  CHECK(up.col(0).head(3).isOnes());
  CHECK(up.col(1).tail(3).isOnes());
}

TEST_CASE("Linear resampling interpolates a ramp exactly, clamped at both ends", "[nn][sequence]") {
  using M = fcm::ResampleMode;
  for (auto [t_in, t_out] : {std::pair<Index, Index>{7, 49}, {4, 9}, {10, 7}, {49, 13}}) {
    Matrix<double> x(t_in, 2);
    for (Index t = 0; t < t_in; ++t) x.row(t) << 1.0 + 0.5 * static_cast<double>(t), -2.0 * static_cast<double>(t);
    const Matrix<double> y = fcm::TimeResample<double>(M::Linear, t_in, t_out).forward(x, 1);
    const double scale = static_cast<double>(t_in) / static_cast<double>(t_out);
    for (Index i = 0; i < t_out; ++i) {
      const double src = std::clamp((static_cast<double>(i) + 0.5) * scale - 0.5, 0.0, static_cast<double>(t_in - 1));
      CHECK(y(i, 0) == Approx(1.0 + 0.5 * src).margin(1e-12));
      CHECK(y(i, 1) == Approx(-2.0 * src).margin(1e-12));
    }
  }
  for (auto mode : {M::Area, M::Linear}) {
    CHECK(fcm::resample_weights(mode, 5, 5).isIdentity());
    for (auto [a, b] : {std::pair<Index, Index>{7, 49}, {49, 13}, {3, 4}})
      CHECK(fcm::resample_weights(mode, a, b).rowwise().sum().isOnes(1e-12));
  }
  CHECK_THROWS_AS(fcm::resample_weights(M::Linear, 0, 3), fcm::ShapeError);
  fcm::TimeResample<float> rs(M::Linear, 4, 8);
  CHECK_THROWS_WITH(rs.forward(Matrix<float>::Zero(9, 2), 2), Contains("TimeResample(linear)"));
}

TEST_CASE("MaskedMeanPool is eq. (27): gradient-checked, padded rows inert, empty sample gives 0", "[nn][gradcheck]") {
  const fcm::Padding pad(4, {4, 2, 0});
  fcm::MaskedMeanPool<double> pool;
  Matrix<double> x = fcm::testing::random_matrix(12, 3, 31);
  using Ctx = fcm::MaskedMeanPool<double>::Context;
  fcm::testing::NoParameters none;
  auto rep = fcm::testing::check_gradients(
      none, {x},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        Matrix<double> y = pool.forward(in[0], pad, &c);
        return std::pair{y, c};
      },
      [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{pool.backward(c, dy)}; });
  INFO(rep);
  CHECK(rep.ok);

  const Matrix<double> y = pool.forward(x, pad);
  const Matrix<double> want0 = x.topRows(4).colwise().sum() / (4 + 1e-6);
  CHECK((y.row(0) - want0).cwiseAbs().maxCoeff() < 1e-15);
  CHECK(y.row(2).isZero());
  x.middleRows(6, 2).setConstant(1e9);  // padding of sample 1
  CHECK(pool.forward(x, pad) == y);
}
