// Gradient checks and behaviour of Gru and BiGru (include/fcm/nn/gru.hpp).
#include <fcm/core.hpp>
#include <fcm/nn/gru.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <cmath>
#include <limits>
#include <string>
#include <utility>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::testing::check_gradients;
using fcm::testing::random_matrix;
using Catch::Matchers::Contains;

namespace {

// torch.nn.GRU's equations written out for one sample, one step and one unit at a time, with none of the
// layer's batching, sorting or GEMMs: rows 0 .. len-1 of the sample's block, in order or reversed.
std::pair<Matrix<double>, Matrix<double>> naive_gru(fcm::Gru<double>& gru, const Matrix<double>& x,
                                                    const Padding& pad) {
  const auto& c = gru.config();
  const Index H = c.hidden;
  const Matrix<double>& wi = gru.weight_ih().value;
  const Matrix<double>& wh = gru.weight_hh().value;
  auto bias = [&](fcm::Parameter<double>& p, Index k) { return c.bias ? p.value(0, k) : 0.0; };
  Matrix<double> y = Matrix<double>::Zero(pad.rows(), H), last(pad.batch, H);
  for (Index b = 0; b < pad.batch; ++b) {
    std::vector<double> h(static_cast<size_t>(H), 0.0);
    if (c.learn_h0)
      for (Index j = 0; j < H; ++j) h[static_cast<size_t>(j)] = gru.h0().value(0, j);
    for (Index s = 0; s < pad.length(b); ++s) {
      const Index row = b * pad.time + (c.reverse ? pad.length(b) - 1 - s : s);
      std::vector<double> hn(static_cast<size_t>(H));
      for (Index j = 0; j < H; ++j) {
        double ar = bias(gru.bias_ih(), j) + bias(gru.bias_hh(), j);
        double az = bias(gru.bias_ih(), H + j) + bias(gru.bias_hh(), H + j);
        double xn = bias(gru.bias_ih(), 2 * H + j), hh = bias(gru.bias_hh(), 2 * H + j);
        for (Index i = 0; i < c.input; ++i) {
          ar += wi(j, i) * x(row, i);
          az += wi(H + j, i) * x(row, i);
          xn += wi(2 * H + j, i) * x(row, i);
        }
        for (Index k = 0; k < H; ++k) {
          ar += wh(j, k) * h[static_cast<size_t>(k)];
          az += wh(H + j, k) * h[static_cast<size_t>(k)];
          hh += wh(2 * H + j, k) * h[static_cast<size_t>(k)];
        }
        const double r = 1.0 / (1.0 + std::exp(-ar)), z = 1.0 / (1.0 + std::exp(-az));
        const double n = std::tanh(xn + r * hh);
        hn[static_cast<size_t>(j)] = (1.0 - z) * n + z * h[static_cast<size_t>(j)];
      }
      h = hn;
      for (Index j = 0; j < H; ++j) y(row, j) = h[static_cast<size_t>(j)];
    }
    for (Index j = 0; j < H; ++j) last(b, j) = h[static_cast<size_t>(j)];
  }
  return {y, last};
}

// The checker takes one output: y [B*T, W] with last [B, W] stacked under it, so the random functional
// weighs the outputs and the final states together (and backward gets both gradients).
Matrix<double> stacked(const fcm::GruOutput<double>& o) {
  Matrix<double> s(o.y.rows() + o.last.rows(), o.y.cols());
  s << o.y, o.last;
  return s;
}

template <class Layer>
fcm::testing::GradCheckReport check_rnn(Layer& layer, const Matrix<double>& x, const Padding& pad) {
  using Ctx = typename Layer::Context;
  return check_gradients(
      layer, {x},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        Matrix<double> y = stacked(layer.forward(in[0], pad, &c));
        return std::pair{y, c};
      },
      [&](const Ctx& c, const Matrix<double>& d) {
        const Index n = pad.rows();
        const Matrix<double> dy = d.topRows(n), dlast = d.bottomRows(d.rows() - n);
        return std::vector<Matrix<double>>{layer.backward(c, dy, dlast)};
      });
}

}  // namespace

TEST_CASE("Gru passes the gradient checker for outputs and final states on ragged lengths", "[nn][gru][gradcheck]") {
  const Index I = 3, H = 4, T = 5;
  const Padding pad(T, {5, 1, 3});  // full, length 1, and a middle one
  for (bool reverse : {false, true})
    for (bool learn_h0 : {false, true}) {
      DYNAMIC_SECTION("reverse " << reverse << " learned h0 " << learn_h0) {
        fcm::Gru<double> gru(fcm::GruConfig{I, H, true, learn_h0, reverse});
        fcm::initialize<double>(gru, 11);
        const auto rep = check_rnn(gru, random_matrix(pad.rows(), I, 12), pad);
        INFO(rep);
        CHECK(rep.ok);
        // every input element (padded rows included: their gradient must be exactly the numeric 0) and
        // every parameter
        CHECK(rep.checked == pad.rows() * I + 3 * H * I + 3 * H * H + 6 * H + (learn_h0 ? H : 0));
      }
    }
}

TEST_CASE("Gru without biases passes the gradient checker", "[nn][gru][gradcheck]") {
  const Padding pad(4, {2, 4});
  fcm::Gru<double> gru(fcm::GruConfig{2, 3, false, true, true});
  fcm::initialize<double>(gru, 21);
  const auto rep = check_rnn(gru, random_matrix(pad.rows(), 2, 22), pad);
  INFO(rep);
  CHECK(rep.ok);
  CHECK(fcm::named_parameters<double>(gru).size() == 3);
}

TEST_CASE("Gru backward takes either gradient alone: an empty one counts as zero", "[nn][gru][gradcheck]") {
  const Index I = 2, H = 3;
  const Padding pad(4, {4, 2, 1});
  fcm::Gru<double> gru(fcm::GruConfig{I, H, true, true, true});
  fcm::initialize<double>(gru, 31);
  using Ctx = fcm::Gru<double>::Context;
  const Matrix<double> x = random_matrix(pad.rows(), I, 32);
  SECTION("final states only") {
    const auto rep = check_gradients(
        gru, {x},
        [&](const std::vector<Matrix<double>>& in) {
          Ctx c;
          Matrix<double> last = gru.forward(in[0], pad, &c).last;
          return std::pair{last, c};
        },
        [&](const Ctx& c, const Matrix<double>& d) { return std::vector<Matrix<double>>{gru.backward(c, {}, d)}; });
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("outputs only") {
    const auto rep = check_gradients(
        gru, {x},
        [&](const std::vector<Matrix<double>>& in) {
          Ctx c;
          Matrix<double> y = gru.forward(in[0], pad, &c).y;
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& d) { return std::vector<Matrix<double>>{gru.backward(c, d, {})}; });
    INFO(rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("BiGru passes the gradient checker for outputs and final states", "[nn][gru][gradcheck]") {
  const Index I = 3, H = 3;
  const Padding pad(5, {3, 5, 1, 4});
  for (bool learn_h0 : {false, true}) {
    DYNAMIC_SECTION("learned h0 " << learn_h0) {
      fcm::BiGru<double> gru(fcm::BiGruConfig{I, H, true, learn_h0});
      fcm::initialize<double>(gru, 41);
      const auto rep = check_rnn(gru, random_matrix(pad.rows(), I, 42), pad);
      INFO(rep);
      CHECK(rep.ok);
      CHECK(rep.checked == pad.rows() * I + 2 * (3 * H * I + 3 * H * H + 6 * H + (learn_h0 ? H : 0)));
    }
  }
}

TEST_CASE("Gru equals its equations run one sample at a time, and padding is inert", "[nn][gru]") {
  const Index I = 3, H = 4, T = 6;
  const Padding pad(T, {2, 6, 1, 4});
  const Matrix<double> x = random_matrix(pad.rows(), I, 51);
  Matrix<double> garbage = x;  // the same valid rows, other padded rows
  for (Index b = 0; b < pad.batch; ++b)
    for (Index t = pad.length(b); t < T; ++t) garbage.row(b * T + t).setConstant(1e3 * (t + 1));
  garbage(1 * T - 1, 0) = std::numeric_limits<double>::quiet_NaN();  // must not reach any output or gradient
  garbage(3 * T - 1, 2) = std::numeric_limits<double>::infinity();
  for (bool reverse : {false, true})
    for (bool learn_h0 : {false, true}) {
      DYNAMIC_SECTION("reverse " << reverse << " learned h0 " << learn_h0) {
        fcm::Gru<double> gru(fcm::GruConfig{I, H, true, learn_h0, reverse});
        fcm::initialize<double>(gru, 52);
        const auto [y_ref, last_ref] = naive_gru(gru, x, pad);
        fcm::Gru<double>::Context ctx;
        const auto out = gru.forward(x, pad, &ctx);
        CHECK((out.y - y_ref).cwiseAbs().maxCoeff() < 1e-12);
        CHECK((out.last - last_ref).cwiseAbs().maxCoeff() < 1e-12);
        for (Index b = 0; b < pad.batch; ++b)
          for (Index t = pad.length(b); t < T; ++t) CHECK(out.y.row(b * T + t).isZero(0.0));
        // The final state is the state after the sample's last step: its last valid row forward, row 0 reverse.
        for (Index b = 0; b < pad.batch; ++b)
          CHECK(out.last.row(b) == out.y.row(b * T + (reverse ? 0 : pad.length(b) - 1)));

        fcm::Gru<double>::Context gctx;
        const auto g = gru.forward(garbage, pad, &gctx);
        CHECK(g.y == out.y);
        CHECK(g.last == out.last);
        // Upstream gradient on padded output rows is ignored; dx of padded rows is exactly 0.
        Matrix<double> dy = random_matrix(pad.rows(), H, 53);
        const Matrix<double> dlast = random_matrix(pad.batch, H, 54);
        fcm::zero_grad<double>(gru);
        const Matrix<double> dx = gru.backward(ctx, dy, dlast);
        for (Index b = 0; b < pad.batch; ++b)
          for (Index t = pad.length(b); t < T; ++t) {
            CHECK(dx.row(b * T + t).isZero(0.0));
            dy.row(b * T + t).setConstant(std::numeric_limits<double>::quiet_NaN());
          }
        const auto grads = fcm::named_parameters<double>(gru);
        std::vector<Matrix<double>> first;
        for (auto& [n, p] : grads) first.push_back(p->grad);
        fcm::zero_grad<double>(gru);
        CHECK(gru.backward(gctx, dy, dlast) == dx);
        for (size_t k = 0; k < grads.size(); ++k) CHECK(grads[k].second->grad == first[k]);
      }
    }
}

TEST_CASE("A Gru sample of length 0 runs no step: zero outputs, final state h0", "[nn][gru]") {
  fcm::Gru<double> gru(fcm::GruConfig{2, 3, true, true, false});
  fcm::initialize<double>(gru, 61);
  const Padding pad(3, {0, 3});
  fcm::Gru<double>::Context ctx;
  const auto out = gru.forward(random_matrix(pad.rows(), 2, 62), pad, &ctx);
  CHECK(out.y.topRows(3).isZero(0.0));
  CHECK(out.last.row(0) == gru.h0().value.row(0));
  fcm::zero_grad<double>(gru);
  Matrix<double> dlast = Matrix<double>::Zero(2, 3);
  dlast.row(0) << 1, 2, 3;
  const Matrix<double> dx = gru.backward(ctx, {}, dlast);
  CHECK(dx.isZero(0.0));
  CHECK(gru.h0().grad == dlast.row(0));  // h0 is the final state itself
}

TEST_CASE("BiGru concatenates forward and reverse: outputs per row, final states forward first", "[nn][gru]") {
  const Index I = 2, H = 3, T = 4;
  const Padding pad(T, {4, 2, 3});
  fcm::BiGru<double> bi(fcm::BiGruConfig{I, H, true, true});
  fcm::initialize<double>(bi, 71);
  const Matrix<double> x = random_matrix(pad.rows(), I, 72);
  const auto out = bi.forward(x, pad);
  REQUIRE(out.y.rows() == pad.rows());
  REQUIRE(out.y.cols() == 2 * H);
  REQUIRE(out.last.rows() == 3);
  REQUIRE(out.last.cols() == 2 * H);
  const auto f = bi.forward_direction().forward(x, pad);
  const auto r = bi.reverse_direction().forward(x, pad);
  CHECK(out.y.leftCols(H) == f.y);
  CHECK(out.y.rightCols(H) == r.y);
  CHECK(out.last.leftCols(H) == f.last);
  CHECK(out.last.rightCols(H) == r.last);
  CHECK(bi.reverse_direction().config().reverse);
  CHECK_FALSE(bi.forward_direction().config().reverse);
}

TEST_CASE("Gru and BiGru name their parameters as torch.nn.GRU's state_dict", "[nn][gru]") {
  auto names = [](auto& m) {
    std::vector<std::string> v;
    for (auto& [n, p] : fcm::named_parameters<double>(m)) v.push_back(n);
    return v;
  };
  fcm::Gru<double> uni(fcm::GruConfig{5, 7});
  CHECK(names(uni) == std::vector<std::string>{"weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"});
  CHECK(uni.weight_ih().value.rows() == 21);
  CHECK(uni.weight_ih().value.cols() == 5);
  CHECK(uni.weight_hh().value.rows() == 21);
  CHECK(uni.weight_hh().value.cols() == 7);
  CHECK(uni.bias_ih().shape == std::vector<Index>{21});
  CHECK(uni.bias_hh().value.cols() == 21);
  fcm::BiGru<double> bi(fcm::BiGruConfig{5, 7, true, true});
  CHECK(names(bi) == std::vector<std::string>{"weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0", "h0_l0",
                                              "weight_ih_l0_reverse", "weight_hh_l0_reverse", "bias_ih_l0_reverse",
                                              "bias_hh_l0_reverse", "h0_l0_reverse"});
  CHECK(bi.forward_direction().h0().shape == std::vector<Index>{1, 7});
  CHECK(fcm::parameter_count<double>(bi) == 2 * (21 * 5 + 21 * 7 + 2 * 21 + 7));
  // torch's initialisation: every weight and bias within 1/sqrt(H)
  fcm::initialize<double>(uni, 81);
  for (auto& [n, p] : fcm::named_parameters<double>(uni)) CHECK(p->value.cwiseAbs().maxCoeff() <= 1.0 / std::sqrt(7.0));
}

TEST_CASE("Gru and BiGru reject bad shapes and settings", "[nn][gru]") {
  CHECK_THROWS_AS(fcm::Gru<double>(fcm::GruConfig{0, 3}), fcm::ConfigError);
  CHECK_THROWS_AS(fcm::Gru<double>(fcm::GruConfig{3, 0}), fcm::ConfigError);
  CHECK_THROWS_AS(fcm::BiGru<double>(fcm::BiGruConfig{3, -1}), fcm::ConfigError);
  fcm::Gru<double> gru(fcm::GruConfig{3, 2});
  const Padding pad(4, {4, 2});
  CHECK_THROWS_AS(gru.forward(Matrix<double>::Zero(8, 2), pad), fcm::ShapeError);
  CHECK_THROWS_WITH(gru.forward(Matrix<double>::Zero(7, 3), pad), Contains("Gru.forward input") && Contains("[8, 3]"));
  fcm::Gru<double>::Context ctx;
  gru.forward(Matrix<double>::Zero(8, 3), pad, &ctx);
  CHECK_THROWS_WITH(gru.backward(ctx, Matrix<double>::Zero(8, 3), {}), Contains("gradient of y"));
  CHECK_THROWS_WITH(gru.backward(ctx, {}, Matrix<double>::Zero(3, 2)), Contains("gradient of last"));
  CHECK_NOTHROW(gru.backward(ctx, {}, {}));
  fcm::BiGru<double> bi(fcm::BiGruConfig{3, 2});
  CHECK_THROWS_AS(bi.forward(Matrix<double>::Zero(8, 4), pad), fcm::ShapeError);
  fcm::BiGru<double>::Context bctx;
  bi.forward(Matrix<double>::Zero(8, 3), pad, &bctx);
  CHECK_THROWS_WITH(bi.backward(bctx, Matrix<double>::Zero(8, 2), {}), Contains("BiGru.backward gradient of y"));
  CHECK_THROWS_WITH(bi.backward(bctx, {}, Matrix<double>::Zero(2, 2)), Contains("BiGru.backward gradient of last"));
}
