// PyTorch parity of the sequence layers (fixtures from tests/parity/gen_sequence.py): nn.Embedding, a learned
// positional table, DiT's timestep_embedding, nn.Conv1d (also on a padded batch) and F.interpolate.
#include <fcm/nn/conv1d.hpp>
#include <fcm/nn/embedding.hpp>
#include <fcm/nn/pooling.hpp>
#include <fcm/nn/resample.hpp>

#include "parity/fixture.hpp"

#include <string>

using fcm::Index;
using fcm::Matrix;
using fcm::parity::Fixture;

namespace {
constexpr double kTolDouble = 1e-10;
constexpr double kTolFloat = 2e-5;

// Runs `body(tag, tol)` once in double and once in float, as the basic layers' parity does.
template <class Body>
void in_both_precisions(Body&& body) {
  SECTION("double") { body(double{}, kTolDouble); }
  SECTION("float") { body(float{}, kTolFloat); }
}

// Fixture tensors over time are [B, T, C]; the layers want [B*T, C] with (B, T) alongside.
struct BatchShape {
  Index batch, time;
};
BatchShape batch_shape(const Fixture& fx, const std::string& key) {
  const auto s = fx.shape(key);
  REQUIRE(s.size() == 3);
  return {s[0], s[1]};
}

void check_conv1d(const std::string& name, const fcm::Conv1dConfig& cfg) {
  const Fixture fx(name);
  const auto [batch, time] = batch_shape(fx, "x");
  const bool padded = fx.has("lengths");
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::Conv1d<T> conv(cfg);
    fx.load_parameters<T>(conv);
    typename fcm::Conv1d<T>::Context ctx;
    const Matrix<T> x = fx.matrix("x").cast<T>();
    const Matrix<T> y = padded ? conv.forward(x, fcm::Padding(time, fx.integers("lengths")), &ctx)
                               : conv.forward(x, batch, time, &ctx);
    Fixture::check_close(name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dx = conv.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close(name + " dx", dx.template cast<double>(), fx.matrix("dx"), tol);
    fx.check_parameter_grads<T>(conv, tol);
  });
}

void check_resample(const std::string& name, fcm::ResampleMode mode) {
  const Fixture fx(name);
  const auto [batch, t_in] = batch_shape(fx, "x");
  const Index t_out = batch_shape(fx, "y").time;
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::TimeResample<T> rs(mode, t_in, t_out);
    typename fcm::TimeResample<T>::Context ctx;
    const Matrix<T> y = rs.forward(fx.matrix("x").cast<T>(), batch, &ctx);
    Fixture::check_close(name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dx = rs.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close(name + " dx", dx.template cast<double>(), fx.matrix("dx"), tol);
  });
}

void check_timestep(const std::string& name, const fcm::TimestepFeaturesConfig& cfg) {
  const Fixture fx(name);
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::TimestepFeatures<T> tf(cfg);
    typename fcm::TimestepFeatures<T>::Context ctx;
    const Matrix<T> y = tf.forward(fx.matrix("t").cast<T>(), &ctx);
    Fixture::check_close(name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dt = tf.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close(name + " dt", dt.template cast<double>(), fx.matrix("dt"), tol);
  });
}
}  // namespace

TEST_CASE("Embedding matches torch.nn.Embedding, repeated ids included", "[parity][sequence]") {
  const Fixture fx("embedding_repeated_ids");
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::Embedding<T> emb(11, 6);
    fx.load_parameters<T>(emb);
    typename fcm::Embedding<T>::Context ctx;
    const Matrix<T> y = emb.forward(fx.integers("ids"), &ctx);
    Fixture::check_close("embedding y", y.template cast<double>(), fx.matrix("y"), tol);
    emb.backward(ctx, fx.matrix("dy").cast<T>());
    fx.check_parameter_grads<T>(emb, tol);
  });
}

TEST_CASE("LearnedPositionalEmbedding matches x plus the first T rows of its table", "[parity][sequence]") {
  const Fixture fx("posemb_add");
  const auto [batch, time] = batch_shape(fx, "x");
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::LearnedPositionalEmbedding<T> pos(9, 5);
    fx.load_parameters<T>(pos);
    typename fcm::LearnedPositionalEmbedding<T>::Context ctx;
    const Matrix<T> y = pos.forward(fx.matrix("x").cast<T>(), batch, time, &ctx);
    Fixture::check_close("posemb y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dx = pos.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close("posemb dx", dx.template cast<double>(), fx.matrix("dx"), tol);
    fx.check_parameter_grads<T>(pos, tol);
  });
}

TEST_CASE("TimestepFeatures matches DiT's timestep_embedding of 1000 t (even dim)", "[parity][sequence]") {
  check_timestep("timestep_even", fcm::TimestepFeaturesConfig{8, 10000.0, 1000.0});
}
TEST_CASE("TimestepFeatures matches DiT's timestep_embedding of 1000 t (odd dim, zero column)", "[parity][sequence]") {
  check_timestep("timestep_odd", fcm::TimestepFeaturesConfig{7, 10000.0, 1000.0});
}
TEST_CASE("TimestepFeatures matches DiT's timestep_embedding unscaled, max_period 100", "[parity][sequence]") {
  check_timestep("timestep_unscaled", fcm::TimestepFeaturesConfig{6, 100.0, 1.0});
}

TEST_CASE("Conv1d matches torch.nn.Conv1d (k=3, padding 1)", "[parity][sequence]") {
  check_conv1d("conv1d_basic", fcm::Conv1dConfig{3, 4, 3, 1, 1, 1, true});
}
TEST_CASE("Conv1d matches torch.nn.Conv1d (k=4, stride 2, padding 1)", "[parity][sequence]") {
  check_conv1d("conv1d_stride2", fcm::Conv1dConfig{4, 5, 4, 2, 1, 1, true});
}
TEST_CASE("Conv1d matches torch.nn.Conv1d (dilation 2, padding 2, no bias)", "[parity][sequence]") {
  check_conv1d("conv1d_dilation2_nobias", fcm::Conv1dConfig{3, 2, 3, 1, 2, 2, false});
}
TEST_CASE("Conv1d on a padded batch matches torch.nn.Conv1d on each sample alone", "[parity][sequence]") {
  check_conv1d("conv1d_padded", fcm::Conv1dConfig{3, 4, 3, 2, 1, 1, true});
}

TEST_CASE("Area resampling matches F.interpolate(mode='area')", "[parity][sequence]") {
  for (const char* lengths : {"49_13", "12_4", "10_3", "7_10", "5_5"}) {
    DYNAMIC_SECTION("area " << lengths) { check_resample(std::string("resample_area_") + lengths, fcm::ResampleMode::Area); }
  }
}

TEST_CASE("Linear resampling matches F.interpolate(mode='linear', align_corners=False)", "[parity][sequence]") {
  for (const char* lengths : {"7_49", "13_49", "4_12", "10_7", "49_13"}) {
    DYNAMIC_SECTION("linear " << lengths) {
      check_resample(std::string("resample_linear_") + lengths, fcm::ResampleMode::Linear);
    }
  }
}

TEST_CASE("MaskedMeanPool matches eq. (27) computed with a torch mask", "[parity][sequence]") {
  const Fixture fx("pool_masked_mean");
  in_both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    const auto shape = batch_shape(fx, "x");
    const fcm::Padding pad(shape.time, fx.integers("lengths"));
    fcm::MaskedMeanPool<T> pool;
    typename fcm::MaskedMeanPool<T>::Context ctx;
    const Matrix<T> y = pool.forward(fx.matrix("x").cast<T>(), pad, &ctx);
    Fixture::check_close("pool y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dx = pool.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close("pool dx", dx.template cast<double>(), fx.matrix("dx"), tol);
  });
}
