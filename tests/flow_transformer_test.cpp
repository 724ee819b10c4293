// Gradient checks and behaviour of the flow head: OrbitBlock, NovaBlock and FlowTransformer<Block>.
#include <fcm/flow/transformer.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

#include <cmath>
#include <string>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::testing::check_gradients;
using fcm::testing::random_matrix;

namespace {

using Orbit = fcm::OrbitBlock<double>;
using Nova = fcm::NovaBlock<double>;
using OrbitNet = fcm::FlowTransformer<Orbit>;
using NovaNet = fcm::FlowTransformer<Nova>;

// Every parameter random and non-zero: adaLN-Zero, the zero gates and the zero final layer would otherwise
// make most gradients trivially zero. Weights ~ N(0, 0.8^2 / fan_in), norm scales ~ 1 + N(0, 0.2^2), the
// rest (biases, gates, positions) ~ N(0, 0.3^2).
template <class M>
void randomize(M& m, std::uint64_t seed) {
  fcm::Rng rng(seed);
  for (auto& [name, p] : fcm::named_parameters<double>(m)) {
    const bool matrix = p->shape.size() == 2 && name.find("pos_embed") == std::string::npos;
    const bool norm_scale = name.find("norm.weight") != std::string::npos || name.find("norm1.weight") != std::string::npos ||
                            name.find("norm3.weight") != std::string::npos;
    for (Index i = 0; i < p->value.size(); ++i) {
      const double r = rng.normal();
      p->value.data()[i] = matrix ? r * 0.8 / std::sqrt(double(p->value.cols())) : norm_scale ? 1.0 + 0.2 * r : 0.3 * r;
    }
  }
}

template <class Block>
typename Block::Config block_config(Index dim, Index heads, Index hidden, double dropout) {
  typename Block::Config c;
  c.dim = dim;
  c.heads = heads;
  c.mlp_hidden = hidden;
  c.dropout = dropout;
  return c;
}

fcm::FlowTransformerConfig small_config() {
  fcm::FlowTransformerConfig c;
  c.latent_dim = 5;
  c.d_model = 16;
  c.depth = 2;
  c.heads = 2;
  c.text_dim = 6;
  c.max_len = 8;
  return c;
}

// A padded latent batch (3 samples, lengths 4, 2, 3) and a padded text batch (lengths 3, 1, 2).
const Padding kPad(4, {4, 2, 3});
const Padding kTextPad(3, {3, 1, 2});

Matrix<double> times() {
  Matrix<double> t(3, 1);
  t << 0.05, 0.6, 0.93;
  return t;
}

// Block gradients w.r.t. x, c and memory; with dropout > 0 each forward draws the same mask from a fresh
// Rng, so the checked function is deterministic.
template <class Block>
fcm::testing::GradCheckReport check_block(Block& blk, bool training) {
  const Index d = blk.config().dim;
  const Matrix<double> x = random_matrix(kPad.rows(), d, 11), c = random_matrix(kPad.batch, d, 12),
                       mem = random_matrix(kTextPad.rows(), d, 13);
  using Ctx = typename Block::Context;
  return check_gradients(
      blk, {x, c, mem},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx ctx;
        fcm::Rng rng(99);
        Matrix<double> y = blk.forward(in[0], kPad, in[1], in[2], kTextPad, training ? &rng : nullptr, &ctx);
        return std::pair<Matrix<double>, Ctx>(std::move(y), std::move(ctx));
      },
      [&](const Ctx& ctx, const Matrix<double>& dy) {
        auto g = blk.backward(ctx, dy);
        return std::vector<Matrix<double>>{g.dx, g.dc, g.dmemory};
      });
}

template <class Net>
fcm::testing::GradCheckReport check_net(Net& net) {
  const auto& cfg = net.config();
  const Matrix<double> z = random_matrix(kPad.rows(), cfg.latent_dim, 21),
                       text = random_matrix(kTextPad.rows(), cfg.text_dim, 22), t = times();
  using Ctx = typename Net::Context;
  return check_gradients(
      net, {z, text},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx ctx;
        Matrix<double> v = net.forward(in[0], kPad, t, in[1], kTextPad, nullptr, &ctx);
        return std::pair<Matrix<double>, Ctx>(std::move(v), std::move(ctx));
      },
      [&](const Ctx& ctx, const Matrix<double>& dv) {
        auto g = net.backward(ctx, dv);
        return std::vector<Matrix<double>>{g.dz, g.dtext};
      });
}

bool padded_rows_zero(const Matrix<double>& m, const Padding& pad) {
  for (Index r = 0; r < m.rows(); ++r)
    if (!pad.valid(r) && !m.row(r).isZero(0.0)) return false;
  return true;
}

Matrix<double> junk_in_padding(Matrix<double> m, const Padding& pad, std::uint64_t seed) {
  const Matrix<double> junk = random_matrix(m.rows(), m.cols(), seed, 50.0);
  for (Index r = 0; r < m.rows(); ++r)
    if (!pad.valid(r)) m.row(r) = junk.row(r);
  return m;
}

template <class Net>
void check_padding_invariance(Net& net) {
  const auto& cfg = net.config();
  const Matrix<double> z = random_matrix(kPad.rows(), cfg.latent_dim, 31),
                       text = random_matrix(kTextPad.rows(), cfg.text_dim, 32), t = times();
  typename Net::Context ctx;
  const Matrix<double> v = net.forward(z, kPad, t, text, kTextPad, nullptr, &ctx);
  const Matrix<double> vj = net.forward(junk_in_padding(z, kPad, 33), kPad, t, junk_in_padding(text, kTextPad, 34),
                                        kTextPad);
  CHECK(padded_rows_zero(v, kPad));
  CHECK(padded_rows_zero(vj, kPad));
  CHECK((v - vj).cwiseAbs().maxCoeff() == 0.0);  // row-wise maths and masked attention: bit-identical
  Matrix<double> vi;
  net.velocity(junk_in_padding(z, kPad, 35), kPad, t, net.prepare(junk_in_padding(text, kTextPad, 36), kTextPad), vi);
  CHECK(padded_rows_zero(vi, kPad));
  CHECK((vi - v).cwiseAbs().maxCoeff() < 1e-12);

  // An upstream gradient on padded rows is ignored, and padded inputs get exactly zero gradient.
  const auto g = net.backward(ctx, random_matrix(v.rows(), v.cols(), 37));
  CHECK(padded_rows_zero(g.dz, kPad));
  CHECK(padded_rows_zero(g.dtext, kTextPad));
  CHECK(g.dz.norm() > 0.0);
  CHECK(g.dtext.norm() > 0.0);

  // Each sample alone (unpadded) gives its rows of the padded batch.
  for (Index b = 0; b < kPad.batch; ++b) {
    const Index n = kPad.length(b), L = kTextPad.length(b);
    const Matrix<double> vb = net.forward(z.middleRows(b * kPad.time, n), Padding::full(1, n), t.row(b),
                                          text.middleRows(b * kTextPad.time, L), Padding::full(1, L));
    CHECK((vb - v.middleRows(b * kPad.time, n)).cwiseAbs().maxCoeff() < 1e-12);
  }
}

template <class Net>
void check_velocity_equals_forward(Net& net) {
  const auto& cfg = net.config();
  const Matrix<double> z = random_matrix(kPad.rows(), cfg.latent_dim, 41),
                       text = random_matrix(kTextPad.rows(), cfg.text_dim, 42), t = times();
  const Matrix<double> v = net.forward(z, kPad, t, text, kTextPad);  // evaluation mode: no Rng
  const auto cond = net.prepare(text, kTextPad);
  REQUIRE(cond.kv.size() == static_cast<size_t>(cfg.depth));
  Matrix<double> out;
  net.velocity(z, kPad, t, cond, out);
  REQUIRE(out.rows() == v.rows());
  REQUIRE(out.cols() == v.cols());
  CHECK((out - v).cwiseAbs().maxCoeff() < 1e-12);
  CHECK(v.cwiseAbs().maxCoeff() > 1e-3);  // not trivially zero

  // The same condition serves further steps with other latents and times.
  const Matrix<double> z2 = random_matrix(kPad.rows(), cfg.latent_dim, 43);
  const Matrix<double> t2 = Matrix<double>::Constant(3, 1, 0.25);
  net.velocity(z2, kPad, t2, cond, out);
  CHECK((out - net.forward(z2, kPad, t2, text, kTextPad)).cwiseAbs().maxCoeff() < 1e-12);
}

template <class E>
std::string message_of(E&& f) {
  try {
    f();
  } catch (const fcm::ShapeError& e) {
    return e.what();
  }
  return "(no exception)";
}

}  // namespace

TEST_CASE("OrbitBlock passes the gradient checker on padded latent and text batches", "[flow][gradcheck]") {
  Orbit blk(block_config<Orbit>(8, 2, 16, 0.1));
  randomize(blk, 1);
  const auto rep = check_block(blk, false);
  INFO(rep);
  CHECK(rep.ok);
}

TEST_CASE("NovaBlock passes the gradient checker on padded latent and text batches", "[flow][gradcheck]") {
  Nova blk(block_config<Nova>(8, 2, 16, 0.1));
  randomize(blk, 2);
  const auto rep = check_block(blk, false);
  INFO(rep);
  CHECK(rep.ok);
}

TEST_CASE("Both blocks pass the gradient checker in training mode with dropout", "[flow][gradcheck]") {
  Orbit orbit(block_config<Orbit>(8, 2, 16, 0.3));
  randomize(orbit, 3);
  const auto ro = check_block(orbit, true);
  INFO(ro);
  CHECK(ro.ok);
  Nova nova(block_config<Nova>(8, 2, 16, 0.3));
  randomize(nova, 4);
  const auto rn = check_block(nova, true);
  INFO(rn);
  CHECK(rn.ok);
}

TEST_CASE("FlowTransformer with Orbit blocks passes the gradient checker for z, text and every parameter",
          "[flow][gradcheck]") {
  OrbitNet net(small_config());
  randomize(net, 5);
  const auto rep = check_net(net);
  INFO(rep);
  CHECK(rep.ok);
  CHECK(rep.checked > fcm::parameter_count<double>(net));
}

TEST_CASE("FlowTransformer with Nova blocks passes the gradient checker for z, text and every parameter",
          "[flow][gradcheck]") {
  NovaNet net(small_config());
  randomize(net, 6);
  const auto rep = check_net(net);
  INFO(rep);
  CHECK(rep.ok);
  CHECK(rep.checked > fcm::parameter_count<double>(net));
}

TEST_CASE("velocity with a prepared condition equals forward in evaluation mode, per-sample times", "[flow]") {
  SECTION("Orbit") {
    OrbitNet net(small_config());
    randomize(net, 7);
    check_velocity_equals_forward(net);
  }
  SECTION("Nova") {
    NovaNet net(small_config());
    randomize(net, 8);
    check_velocity_equals_forward(net);
  }
}

TEST_CASE("Padded rows of z and text cannot influence valid outputs and padded outputs are exactly zero", "[flow]") {
  SECTION("Orbit") {
    OrbitNet net(small_config());
    randomize(net, 9);
    check_padding_invariance(net);
  }
  SECTION("Nova") {
    NovaNet net(small_config());
    randomize(net, 10);
    check_padding_invariance(net);
  }
}

TEST_CASE("A sample without valid text tokens still gets a finite velocity from time and biases", "[flow]") {
  OrbitNet net(small_config());
  randomize(net, 11);
  const Padding tpad(3, {3, 0, 2});
  const Matrix<double> z = random_matrix(kPad.rows(), 5, 51), text = random_matrix(tpad.rows(), 6, 52);
  const Matrix<double> v = net.forward(z, kPad, times(), text, tpad);
  CHECK(v.allFinite());
  CHECK(padded_rows_zero(v, kPad));
  // Its velocity does not depend on its (all padded) text.
  const Matrix<double> v2 = net.forward(z, kPad, times(), junk_in_padding(text, tpad, 53), tpad);
  CHECK((v - v2).cwiseAbs().maxCoeff() == 0.0);
}

TEST_CASE("At initialisation the velocity is exactly zero, the text gate is 0.02 and every block is the identity",
          "[flow]") {
  OrbitNet orbit(small_config());
  fcm::initialize<double>(orbit, 3);
  const Matrix<double> z = random_matrix(kPad.rows(), 5, 61), text = random_matrix(kTextPad.rows(), 6, 62);
  CHECK(orbit.forward(z, kPad, times(), text, kTextPad).isZero(0.0));
  CHECK(orbit.text_conditioner().gate().value(0, 0) == Approx(0.02));

  // adaLN-Zero: an Orbit block starts as the identity on valid rows.
  Orbit blk(block_config<Orbit>(8, 2, 16, 0.1));
  fcm::initialize<double>(blk, 4);
  const Matrix<double> x = random_matrix(kPad.rows(), 8, 63);
  Matrix<double> xz = x;
  fcm::zero_padding(xz, kPad);
  CHECK((blk.forward(x, kPad, random_matrix(3, 8, 64), random_matrix(kTextPad.rows(), 8, 65), kTextPad) - xz)
            .cwiseAbs()
            .maxCoeff() == 0.0);
  // The Nova block's cross-attention gate starts at zero: the condition has no effect yet.
  Nova nova(block_config<Nova>(8, 2, 16, 0.1));
  fcm::initialize<double>(nova, 5);
  CHECK(nova.gate().value.isZero(0.0));
  const Matrix<double> mem = random_matrix(kTextPad.rows(), 8, 66);
  CHECK((nova.forward(x, kPad, random_matrix(3, 8, 67), mem, kTextPad) -
         nova.forward(x, kPad, random_matrix(3, 8, 68), mem, kTextPad))
            .cwiseAbs()
            .maxCoeff() == 0.0);
}

TEST_CASE("Dropout is active only when an Rng is passed and is reproducible from its seed", "[flow]") {
  auto cfg = small_config();
  cfg.dropout = 0.2;
  OrbitNet net(cfg);
  randomize(net, 12);
  const Matrix<double> z = random_matrix(kPad.rows(), 5, 71), text = random_matrix(kTextPad.rows(), 6, 72);
  const Matrix<double> eval1 = net.forward(z, kPad, times(), text, kTextPad);
  const Matrix<double> eval2 = net.forward(z, kPad, times(), text, kTextPad);
  CHECK((eval1 - eval2).cwiseAbs().maxCoeff() == 0.0);
  fcm::Rng r1(5), r2(5), r3(6);
  const Matrix<double> a = net.forward(z, kPad, times(), text, kTextPad, &r1);
  const Matrix<double> b = net.forward(z, kPad, times(), text, kTextPad, &r2);
  const Matrix<double> c = net.forward(z, kPad, times(), text, kTextPad, &r3);
  CHECK((a - b).cwiseAbs().maxCoeff() == 0.0);
  CHECK((a - eval1).cwiseAbs().maxCoeff() > 1e-3);
  CHECK((a - c).cwiseAbs().maxCoeff() > 1e-3);
  CHECK(padded_rows_zero(a, kPad));
}

TEST_CASE("Parameter names follow the module tree and the paper defaults are the config defaults", "[flow]") {
  const fcm::FlowTransformerConfig def;
  CHECK(def.latent_dim == 256);
  CHECK(def.d_model == 512);
  CHECK(def.depth == 15);
  CHECK(def.heads == 8);
  CHECK(def.mlp_ratio == 4);
  CHECK(def.dropout == 0.1);
  CHECK(def.text_dim == 512);
  CHECK(def.max_len == 1024);
  CHECK(def.time_max_period == 10000.0);
  CHECK(def.text_gate_init == 0.02);

  OrbitNet net(small_config());
  std::vector<std::string> names;
  for (auto& [n, p] : fcm::named_parameters<double>(net)) names.push_back(n);
  auto has = [&](const std::string& n) { return std::find(names.begin(), names.end(), n) != names.end(); };
  for (const char* n : {"input_proj.weight", "pos_embed.weight", "time_embed.fc1.weight", "time_embed.fc2.bias",
                        "text.proj.weight", "text.norm.weight", "text.summary.fc1.weight", "text.summary.fc2.bias",
                        "text.gate", "blocks.0.adaln.linear.weight", "blocks.1.self_attn.q_norm.weight",
                        "blocks.1.cross_attn.k_norm.weight", "blocks.1.mlp.fc2.weight", "final.adaln.linear.bias",
                        "final.proj.weight"}) {
    INFO(n);
    CHECK(has(n));
  }
  // d = 16, latent 5, text 6, max_len 8, 2 Orbit blocks of 9-chunk adaLN, two QK-normed attentions, MLP 64.
  const Index d = 16, attn = 4 * (d * d + d) + 2 * (d / 2);
  const Index block = (d * 9 * d + 9 * d) + 2 * attn + (d * 4 * d + 4 * d) + (4 * d * d + d);
  const Index expected = (5 * d + d) + 8 * d + (d * 4 * d + 4 * d) + (4 * d * d + d) + (6 * d + d) + 2 * d +
                         2 * (d * d + d) + 1 + 2 * block + (d * 2 * d + 2 * d) + (d * 5 + 5);
  CHECK(fcm::parameter_count<double>(net) == expected);
}

TEST_CASE("Config validation errors name the field", "[flow]") {
  auto with = [](auto edit) {
    auto c = small_config();
    edit(c);
    return message_of([&] { OrbitNet net(c); });
  };
  CHECK_THAT(with([](auto& c) { c.heads = 3; }), Catch::Contains("heads") && Catch::Contains("d_model"));
  CHECK_THAT(with([](auto& c) { c.depth = 0; }), Catch::Contains("depth"));
  CHECK_THAT(with([](auto& c) { c.latent_dim = 0; }), Catch::Contains("latent_dim"));
  CHECK_THAT(with([](auto& c) { c.text_dim = -1; }), Catch::Contains("text_dim"));
  CHECK_THAT(with([](auto& c) { c.dropout = 1.0; }), Catch::Contains("dropout"));
  CHECK_THAT(with([](auto& c) { c.mlp_ratio = 0; }), Catch::Contains("mlp_ratio"));
  CHECK_THAT(with([](auto& c) { c.max_len = 0; }), Catch::Contains("max_len"));
  CHECK_THAT(with([](auto& c) { c.time_scale = 0.0; }), Catch::Contains("time_scale"));
  CHECK_THAT(message_of([] { Orbit b(block_config<Orbit>(10, 4, 0, 0.1)); }),
             Catch::Contains("OrbitBlockConfig.heads"));
  CHECK_THAT(message_of([] { Nova b(block_config<Nova>(8, 2, -1, 0.1)); }), Catch::Contains("NovaBlockConfig.mlp_hidden"));
}

TEST_CASE("Bad inputs throw a ShapeError naming the argument", "[flow]") {
  OrbitNet net(small_config());
  const Matrix<double> z = random_matrix(kPad.rows(), 5, 81), text = random_matrix(kTextPad.rows(), 6, 82), t = times();
  CHECK_THAT(message_of([&] { net.forward(random_matrix(kPad.rows(), 4, 1), kPad, t, text, kTextPad); }),
             Catch::Contains("z"));
  CHECK_THAT(message_of([&] { net.forward(z, kPad, Matrix<double>::Zero(2, 1), text, kTextPad); }),
             Catch::Contains("t (one time per sample)"));
  CHECK_THAT(message_of([&] { net.forward(z, kPad, t, random_matrix(kTextPad.rows(), 7, 2), kTextPad); }),
             Catch::Contains("text"));
  CHECK_THAT(message_of([&] { net.forward(z, kPad, t, text.topRows(6), Padding(3, {3, 1})); }),
             Catch::Contains("text padding has 2 samples"));
  const Padding too_long(9, {9, 9, 9});
  CHECK_THAT(message_of([&] { net.forward(random_matrix(27, 5, 3), too_long, t, text, kTextPad); }),
             Catch::Contains("exceed max_len"));
  auto cfg3 = small_config();
  cfg3.depth = 3;
  const OrbitNet deeper(cfg3);
  Matrix<double> out;
  CHECK_THAT(message_of([&] { net.velocity(z, kPad, t, deeper.prepare(text, kTextPad), out); }),
             Catch::Contains("K/V for 3 blocks"));
}
