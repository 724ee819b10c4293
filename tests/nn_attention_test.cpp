// Gradient checks and behaviour of multi-head attention (self, cross, cached K/V) and adaLN modulation.
#include <fcm/core.hpp>
#include <fcm/nn/attention.hpp>
#include <fcm/nn/modulation.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <cmath>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::testing::check_gradients;
using fcm::testing::random_matrix;

namespace {

using Mha = fcm::MultiHeadAttention<double>;

// Xavier weights plus non-trivial biases and norm scales, so a lost bias or an ignored norm weight shows.
template <class M>
void randomize(M& m, std::uint64_t seed) {
  fcm::initialize<double>(m, seed);
  fcm::Rng rng(seed + 100);
  for (auto& [name, p] : fcm::named_parameters<double>(m)) {
    const bool norm = name.find("norm") != std::string::npos;
    if (name.find("bias") != std::string::npos || norm)
      for (Index i = 0; i < p->value.size(); ++i) p->value.data()[i] = (norm ? 1.0 : 0.0) + 0.3 * rng.normal();
  }
}

fcm::testing::GradCheckReport check_self(Mha& m, const Matrix<double>& x, const Padding& pad) {
  return check_gradients(
      m, {x},
      [&](const std::vector<Matrix<double>>& in) {
        Mha::Context c;
        Matrix<double> y = m.forward_self(in[0], pad, &c);
        return std::pair<Matrix<double>, Mha::Context>(std::move(y), std::move(c));
      },
      [&](const Mha::Context& c, const Matrix<double>& dy) {
        auto g = m.backward(c, dy);
        CHECK(g.dmemory.size() == 0);
        return std::vector<Matrix<double>>{g.dx};
      });
}

fcm::testing::GradCheckReport check_cross(Mha& m, const Matrix<double>& x, const Padding& qpad,
                                          const Matrix<double>& mem, const Padding& kpad) {
  return check_gradients(
      m, {x, mem},
      [&](const std::vector<Matrix<double>>& in) {
        Mha::Context c;
        Matrix<double> y = m.forward(in[0], qpad, in[1], kpad, &c);
        return std::pair<Matrix<double>, Mha::Context>(std::move(y), std::move(c));
      },
      [&](const Mha::Context& c, const Matrix<double>& dy) {
        auto g = m.backward(c, dy);
        return std::vector<Matrix<double>>{g.dx, g.dmemory};
      });
}

bool rows_zero(const Matrix<double>& m, const Padding& pad, Index b, Index from) {
  for (Index t = from; t < pad.time; ++t)
    if (!m.row(b * pad.time + t).isZero(0.0)) return false;
  return true;
}

Matrix<double> softmax_rows(Matrix<double> s) {
  for (Index i = 0; i < s.rows(); ++i) {
    s.row(i).array() = (s.row(i).array() - s.row(i).maxCoeff()).exp();
    s.row(i) /= s.row(i).sum();
  }
  return s;
}

}  // namespace

TEST_CASE("Self attention passes the gradient checker with padding, with and without QK norm",
          "[nn][attention][gradcheck]") {
  for (bool qk_norm : {false, true}) {
    INFO("qk_norm " << qk_norm);
    Mha m(fcm::AttentionConfig{8, 2, 0, qk_norm});
    randomize(m, 1);
    const Padding pad(5, {3, 5});
    auto rep = check_self(m, random_matrix(10, 8, 2), pad);
    INFO(rep);
    CHECK(rep.ok);
    // 80 input values + 4 projections of 8x8+8 (+ two norm weights of 4)
    CHECK(rep.checked == 80 + 4 * 72 + (qk_norm ? 8 : 0));
  }
}

TEST_CASE("Cross attention passes the gradient checker: Tq != Tk, kv_dim != dim, padding on both sides",
          "[nn][attention][gradcheck]") {
  for (bool qk_norm : {false, true}) {
    INFO("qk_norm " << qk_norm);
    Mha m(fcm::AttentionConfig{8, 2, 6, qk_norm});
    randomize(m, 3);
    const Padding qpad(4, {2, 4}), kpad(5, {5, 3});
    auto rep = check_cross(m, random_matrix(8, 8, 4), qpad, random_matrix(10, 6, 5), kpad);
    INFO(rep);
    CHECK(rep.ok);
    CHECK(rep.checked == 8 * 8 + 10 * 6 + 2 * 72 + 2 * (8 * 6 + 8) + (qk_norm ? 8 : 0));
  }
}

TEST_CASE("Attention backward through cached K/V passes the gradient checker (memory and K/V frozen)",
          "[nn][attention][gradcheck]") {
  Mha m(fcm::AttentionConfig{8, 2, 6, true});
  randomize(m, 6);
  const Padding qpad(4, {4, 3}), kpad(5, {2, 5});
  const Matrix<double> mem = random_matrix(10, 6, 7);
  const Mha::KvCache cache = m.precompute_kv(mem, kpad);
  // The cache is built once outside the checked function, so perturbing k_proj/v_proj/k_norm leaves the
  // output unchanged: their numeric gradients are 0, and backward must not add anything to them either.
  auto rep = check_gradients(
      m, {random_matrix(8, 8, 8)},
      [&](const std::vector<Matrix<double>>& in) {
        Mha::Context c;
        Matrix<double> y = m.forward_cached(in[0], qpad, cache, &c);
        return std::pair<Matrix<double>, Mha::Context>(std::move(y), std::move(c));
      },
      [&](const Mha::Context& c, const Matrix<double>& dy) {
        auto g = m.backward(c, dy);
        CHECK(g.dmemory.size() == 0);
        return std::vector<Matrix<double>>{g.dx};
      });
  INFO(rep);
  CHECK(rep.ok);
}

TEST_CASE("Attention to a sample with zero valid keys outputs zeros, without NaN, and is differentiable",
          "[nn][attention][gradcheck]") {
  Mha m(fcm::AttentionConfig{8, 2, 6, true});
  randomize(m, 9);
  const Padding qpad(3, {3, 2}), kpad(4, {0, 3});
  const Matrix<double> x = random_matrix(6, 8, 10), mem = random_matrix(8, 6, 11);
  Mha::Context c;
  const Matrix<double> y = m.forward(x, qpad, mem, kpad, &c);
  CHECK(y.allFinite());
  CHECK(rows_zero(y, qpad, 0, 0));
  CHECK(!y.row(3).isZero());
  const auto g = m.backward(c, random_matrix(6, 8, 12));
  CHECK(g.dx.allFinite());
  CHECK(g.dmemory.allFinite());
  CHECK(g.dx.topRows(3).isZero(0.0));
  CHECK(g.dmemory.topRows(4).isZero(0.0));
  auto rep = check_cross(m, x, qpad, mem, kpad);
  INFO(rep);
  CHECK(rep.ok);
  // and through the cache
  const Matrix<double> yc = m.forward_cached(x, qpad, m.precompute_kv(mem, kpad));
  CHECK(yc.allFinite());
  CHECK(rows_zero(yc, qpad, 0, 0));
}

TEST_CASE("Cached K/V give the uncached result and the same query-side gradients", "[nn][attention]") {
  SECTION("float forward") {
    fcm::MultiHeadAttention<float> m(fcm::AttentionConfig{16, 4, 12, true});
    fcm::initialize<float>(m, 13);
    const Padding qpad(6, {6, 4}), kpad(7, {5, 7});
    const Matrix<float> x = random_matrix(12, 16, 14).cast<float>(), mem = random_matrix(14, 12, 15).cast<float>();
    const Matrix<float> y = m.forward(x, qpad, mem, kpad);
    const Matrix<float> yc = m.forward_cached(x, qpad, m.precompute_kv(mem, kpad));
    CHECK((y - yc).cwiseAbs().maxCoeff() <= 1e-6f * std::max(1.0f, y.cwiseAbs().maxCoeff()));
  }
  SECTION("double backward") {
    Mha a(fcm::AttentionConfig{8, 2, 6, true});
    randomize(a, 16);
    Mha b = a;
    const Padding qpad(4, {3, 4}), kpad(5, {5, 2});
    const Matrix<double> x = random_matrix(8, 8, 17), mem = random_matrix(10, 6, 18), dy = random_matrix(8, 8, 19);
    Mha::Context ca, cb;
    const Matrix<double> ya = a.forward(x, qpad, mem, kpad, &ca);
    const Matrix<double> yb = b.forward_cached(x, qpad, b.precompute_kv(mem, kpad), &cb);
    CHECK((ya - yb).cwiseAbs().maxCoeff() < 1e-14);
    fcm::zero_grad<double>(a);
    fcm::zero_grad<double>(b);
    const auto ga = a.backward(ca, dy);
    const auto gb = b.backward(cb, dy);
    CHECK((ga.dx - gb.dx).cwiseAbs().maxCoeff() < 1e-13);
    auto pa = fcm::named_parameters<double>(a);
    auto pb = fcm::named_parameters<double>(b);
    for (size_t i = 0; i < pa.size(); ++i) {
      INFO(pa[i].first);
      const std::string& n = pa[i].first;
      const bool query_side = n.rfind("q_", 0) == 0 || n.rfind("out_proj", 0) == 0;
      if (query_side)
        CHECK((pa[i].second->grad - pb[i].second->grad).cwiseAbs().maxCoeff() < 1e-13);
      else
        CHECK(pb[i].second->grad.isZero(0.0));
    }
  }
}

TEST_CASE("Padded query rows output exactly 0 and pass no gradient", "[nn][attention]") {
  Mha m(fcm::AttentionConfig{8, 2, 0, true});
  randomize(m, 20);
  const Padding pad(5, {3, 5});
  Matrix<double> x = random_matrix(10, 8, 21);
  Mha::Context c;
  const Matrix<double> y = m.forward_self(x, pad, &c);
  CHECK(rows_zero(y, pad, 0, 3));
  CHECK(!y.row(2).isZero());
  fcm::zero_grad<double>(m);
  const auto g = m.backward(c, random_matrix(10, 8, 22));  // dy is non-zero on the padded rows too
  CHECK(rows_zero(g.dx, pad, 0, 3));
  // the out_proj bias gradient only sees the 8 real rows
  fcm::zero_grad<double>(m);
  Matrix<double> ones = Matrix<double>::Ones(10, 8);
  m.backward(c, ones);
  CHECK(m.out_proj().bias().grad.isApprox(Matrix<double>::Constant(1, 8, 8.0)));
}

TEST_CASE("Changing a padded key or query row changes no output", "[nn][attention]") {
  Mha m(fcm::AttentionConfig{8, 2, 6, true});
  randomize(m, 23);
  const Padding qpad(4, {2, 4}), kpad(5, {3, 5});
  Matrix<double> x = random_matrix(8, 8, 24), mem = random_matrix(10, 6, 25);
  const Matrix<double> y = m.forward(x, qpad, mem, kpad);
  mem.row(3) *= -50.0;  // sample 0, t = 3: padding
  mem.row(4).setConstant(1e3);
  x.row(2).setConstant(7.0);  // sample 0, t = 2: padded query
  CHECK(m.forward(x, qpad, mem, kpad) == y);

  const Padding pad(5, {3, 5});
  Mha s(fcm::AttentionConfig{8, 2});
  randomize(s, 26);
  Matrix<double> xs = random_matrix(10, 8, 27);
  const Matrix<double> ys = s.forward_self(xs, pad);
  xs.row(4).setConstant(-9.0);
  CHECK(s.forward_self(xs, pad) == ys);
}

TEST_CASE("Permuting keys together with their values leaves the output unchanged", "[nn][attention]") {
  Mha m(fcm::AttentionConfig{8, 2, 6, true});
  randomize(m, 28);
  const Padding qpad(4, {4, 3}), kpad(5, {4, 5});
  const Matrix<double> x = random_matrix(8, 8, 29), mem = random_matrix(10, 6, 30);
  const Matrix<double> y = m.forward(x, qpad, mem, kpad);
  const std::vector<Index> perm = {2, 0, 3, 1, 4, /* sample 1 */ 9, 7, 5, 8, 6};
  Matrix<double> pm(10, 6);
  for (Index i = 0; i < 10; ++i) pm.row(i) = mem.row(perm[static_cast<size_t>(i)]);
  const Matrix<double> yp = m.forward(x, qpad, pm, kpad);
  CHECK((y - yp).cwiseAbs().maxCoeff() < 1e-13);
}

TEST_CASE("One head is softmax(q k^T / sqrt(d)) v computed by hand", "[nn][attention]") {
  Mha m(fcm::AttentionConfig{4, 1, 3});
  randomize(m, 31);
  const Padding qpad = Padding::full(1, 3), kpad = Padding::full(1, 4);  // no padding
  const Matrix<double> x = random_matrix(3, 4, 32), mem = random_matrix(4, 3, 33);
  auto lin = [](fcm::Linear<double>& l, const Matrix<double>& in) {
    Matrix<double> out = in * l.weight().value.transpose();
    out.rowwise() += l.bias().value.row(0);
    return out;
  };
  const Matrix<double> q = lin(m.q_proj(), x), k = lin(m.k_proj(), mem), v = lin(m.v_proj(), mem);
  const Matrix<double> p = softmax_rows(q * k.transpose() / std::sqrt(4.0));
  const Matrix<double> want = lin(m.out_proj(), p * v);
  const Matrix<double> got = m.forward(x, qpad, mem, kpad);
  CHECK((got - want).cwiseAbs().maxCoeff() < 1e-13);
}

TEST_CASE("Attention names its parameters, honours zero_init_output and rejects bad shapes", "[nn][attention]") {
  Mha m(fcm::AttentionConfig{8, 2, 6, true, 1e-6, true, true});
  fcm::initialize<double>(m, 1);
  const auto names = fcm::named_parameters<double>(m, "blocks.0.attn.");
  REQUIRE(names.size() == 10);
  CHECK(names[0].first == "blocks.0.attn.q_proj.weight");
  CHECK(names[2].first == "blocks.0.attn.k_proj.weight");
  CHECK(names[2].second->value.cols() == 6);
  CHECK(names[7].first == "blocks.0.attn.out_proj.bias");
  CHECK(names[8].first == "blocks.0.attn.q_norm.weight");
  CHECK(names[9].first == "blocks.0.attn.k_norm.weight");
  CHECK(names[9].second->value.cols() == 4);
  CHECK(m.out_proj().weight().value.isZero());
  CHECK(!m.q_proj().weight().value.isZero());
  Mha nobias(fcm::AttentionConfig{8, 2, 0, false, 1e-6, false});
  CHECK(fcm::named_parameters<double>(nobias).size() == 4);

  CHECK_THROWS_AS(Mha(fcm::AttentionConfig{8, 3}), fcm::ShapeError);
  CHECK_THROWS_AS(Mha(fcm::AttentionConfig{0, 1}), fcm::ShapeError);
  const Padding qpad(4, {4, 4}), kpad(5, {5, 5});
  CHECK_THROWS_AS(m.forward(random_matrix(8, 7, 1), qpad, random_matrix(10, 6, 2), kpad), fcm::ShapeError);
  CHECK_THROWS_AS(m.forward(random_matrix(8, 8, 1), qpad, random_matrix(10, 8, 2), kpad), fcm::ShapeError);
  CHECK_THROWS_AS(m.forward(random_matrix(8, 8, 1), qpad, random_matrix(9, 6, 2), kpad), fcm::ShapeError);
  CHECK_THROWS_AS(m.forward(random_matrix(8, 8, 1), qpad, random_matrix(5, 6, 2), Padding(5, {5})),
                  fcm::ShapeError);
  CHECK_THROWS_AS(m.forward_self(random_matrix(8, 8, 1), qpad), fcm::ShapeError);  // kv_dim != dim
  Mha::Context c;
  m.forward(random_matrix(8, 8, 1), qpad, random_matrix(10, 6, 2), kpad, &c);
  CHECK_THROWS_AS(m.backward(c, random_matrix(8, 7, 3)), fcm::ShapeError);
}

TEST_CASE("modulate and gate compute x*(1+scale_b)+shift_b and g_b*y and pass the gradient checker",
          "[nn][adaln][gradcheck]") {
  const Index T = 3;
  const Matrix<double> x = random_matrix(6, 4, 40), shift = random_matrix(2, 4, 41), scale = random_matrix(2, 4, 42);
  const Matrix<double> y = fcm::modulate(x, shift, scale, T);
  for (Index r = 0; r < 6; ++r)
    for (Index d = 0; d < 4; ++d)
      REQUIRE(y(r, d) == Approx(x(r, d) * (1 + scale(r / T, d)) + shift(r / T, d)).epsilon(1e-14));
  const Matrix<double> gated = fcm::gate(x, scale, T);
  for (Index r = 0; r < 6; ++r)
    for (Index d = 0; d < 4; ++d) REQUIRE(gated(r, d) == Approx(scale(r / T, d) * x(r, d)).epsilon(1e-14));

  fcm::testing::NoParameters none;
  using MC = fcm::ModulateContext<double>;
  auto rep = check_gradients(
      none, {x, shift, scale},
      [&](const std::vector<Matrix<double>>& in) {
        MC c;
        Matrix<double> out = fcm::modulate(in[0], in[1], in[2], T, &c);
        return std::pair<Matrix<double>, MC>(std::move(out), std::move(c));
      },
      [&](const MC& c, const Matrix<double>& dy) {
        auto g = fcm::modulate_backward(c, dy);
        return std::vector<Matrix<double>>{g.dx, g.dshift, g.dscale};
      });
  INFO(rep);
  CHECK(rep.ok);
  CHECK(rep.checked == 24 + 8 + 8);

  using GC = fcm::GateContext<double>;
  auto rep2 = check_gradients(
      none, {x, scale},
      [&](const std::vector<Matrix<double>>& in) {
        GC c;
        Matrix<double> out = fcm::gate(in[0], in[1], T, &c);
        return std::pair<Matrix<double>, GC>(std::move(out), std::move(c));
      },
      [&](const GC& c, const Matrix<double>& dout) {
        auto g = fcm::gate_backward(c, dout);
        return std::vector<Matrix<double>>{g.dy, g.dg};
      });
  INFO(rep2);
  CHECK(rep2.ok);

  CHECK_THROWS_AS(fcm::modulate(x, shift, scale, 4), fcm::ShapeError);        // 6 rows, time 4
  CHECK_THROWS_AS(fcm::modulate(x, shift, scale, 2), fcm::ShapeError);        // 3 samples, shift has 2
  CHECK_THROWS_AS(fcm::gate(x, random_matrix(2, 5, 1), T), fcm::ShapeError);  // width
}

TEST_CASE("AdaLnModulation starts at zero, names its linear layer and passes the gradient checker",
          "[nn][adaln][gradcheck]") {
  using Ada = fcm::AdaLnModulation<double>;
  Ada ada(fcm::AdaLnModulationConfig{5, 4, 3});
  fcm::initialize<double>(ada, 50);
  const Matrix<double> c = random_matrix(2, 5, 51);
  CHECK(ada.forward(c).isZero(0.0));  // adaLN-Zero
  const auto names = fcm::named_parameters<double>(ada, "adaLN_modulation.");
  REQUIRE(names.size() == 2);
  CHECK(names[0].first == "adaLN_modulation.linear.weight");
  CHECK(names[0].second->value.rows() == 12);
  CHECK(names[0].second->value.cols() == 5);
  CHECK(names[1].first == "adaLN_modulation.linear.bias");

  for (auto& [n, p] : fcm::named_parameters<double>(ada)) p->value = random_matrix(p->value.rows(), p->value.cols(), 52);
  auto rep = fcm::testing::check_layer(ada, c);
  INFO(rep);
  CHECK(rep.ok);

  const Matrix<double> out = ada.forward(c);
  CHECK(ada.chunk(out, 1) == out.middleCols(4, 4));
  CHECK_THROWS_AS(ada.chunk(out, 3), fcm::ShapeError);
  CHECK_THROWS_AS(ada.chunk(out.leftCols(8), 0), fcm::ShapeError);

  // The accessor pair through a real use: shift = chunk 0, scale = chunk 2, y = modulate(x, shift, scale);
  // chunk 1 is unused and must get zero gradient.
  const Index T = 3;
  struct Ctx {
    Ada::Context ada;
    fcm::ModulateContext<double> mod;
  };
  auto rep2 = check_gradients(
      ada, {c, random_matrix(6, 4, 53)},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx k;
        const Matrix<double> o = ada.forward(in[0], &k.ada);
        Matrix<double> y = fcm::modulate(in[1], ada.chunk(o, 0), ada.chunk(o, 2), T, &k.mod);
        return std::pair<Matrix<double>, Ctx>(std::move(y), std::move(k));
      },
      [&](const Ctx& k, const Matrix<double>& dy) {
        const auto g = fcm::modulate_backward(k.mod, dy);
        Matrix<double> dout;
        ada.add_chunk_grad(dout, 2, g.dscale);
        ada.add_chunk_grad(dout, 0, g.dshift);
        CHECK(dout.middleCols(4, 4).isZero(0.0));
        return std::vector<Matrix<double>>{ada.backward(k.ada, dout), g.dx};
      });
  INFO(rep2);
  CHECK(rep2.ok);
  CHECK_THROWS_AS(Ada(fcm::AdaLnModulationConfig{5, 4, 0}), fcm::ShapeError);
}
