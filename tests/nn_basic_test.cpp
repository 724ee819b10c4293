// Gradient checks and behaviour of the basic layers: Linear, activations, norms, Dropout, MLP.
#include <fcm/core.hpp>
#include <fcm/nn.hpp>
#include <fcm/testing/gradcheck.hpp>

#include <catch2/catch.hpp>

using fcm::Matrix;
using fcm::testing::check_gradients;
using fcm::testing::check_layer;
using fcm::testing::random_matrix;

TEST_CASE("Linear passes the gradient checker, with and without bias", "[nn][gradcheck]") {
  for (bool bias : {true, false}) {
    fcm::Linear<double> lin(fcm::LinearConfig{5, 3, bias});
    fcm::initialize<double>(lin, 1);
    if (bias) lin.bias().value.setRandom();
    auto rep = check_layer(lin, random_matrix(4, 5, 2));
    INFO(rep);
    CHECK(rep.ok);
    CHECK(rep.checked == 4 * 5 + 15 + (bias ? 3 : 0));
  }
}

TEST_CASE("GELU (erf and tanh forms) and SiLU pass the gradient checker", "[nn][gradcheck]") {
  for (auto form : {fcm::GeluForm::Erf, fcm::GeluForm::Tanh}) {
    fcm::Gelu<double> g(form);
    auto rep = check_layer(g, random_matrix(3, 7, 3, 2.0));
    INFO(rep);
    CHECK(rep.ok);
  }
  fcm::Silu<double> s;
  auto rep = check_layer(s, random_matrix(3, 7, 4, 2.0));
  INFO(rep);
  CHECK(rep.ok);
}

TEST_CASE("LeakyReLU passes the gradient checker and matches its definition", "[nn][gradcheck]") {
  fcm::LeakyRelu<double> a(0.2);
  auto rep = check_layer(a, random_matrix(3, 7, 5, 2.0));
  INFO(rep);
  CHECK(rep.ok);
  Matrix<double> x(1, 4);
  x << -2.0, -0.5, 0.0, 3.0;
  const Matrix<double> y = a.forward(x);
  CHECK(y(0, 0) == Approx(-0.4).epsilon(1e-15));
  CHECK(y(0, 1) == Approx(-0.1).epsilon(1e-15));
  CHECK(y(0, 2) == 0.0);
  CHECK(y(0, 3) == 3.0);
  CHECK(fcm::LeakyRelu<double>().negative_slope() == 0.01);  // torch's default
}

TEST_CASE("GELU forms agree with their closed forms at known points", "[nn]") {
  Matrix<double> x(1, 3);
  x << -1.0, 0.0, 2.0;
  const Matrix<double> erf = fcm::Gelu<double>(fcm::GeluForm::Erf).forward(x);
  CHECK(erf(0, 0) == Approx(-0.15865525393145707).epsilon(1e-12));
  CHECK(erf(0, 1) == 0.0);
  CHECK(erf(0, 2) == Approx(1.9544997361036416).epsilon(1e-12));
  const Matrix<double> th = fcm::Gelu<double>(fcm::GeluForm::Tanh).forward(x);
  CHECK(th(0, 0) == Approx(-0.15880800939172324).epsilon(1e-12));
}

TEST_CASE("LayerNorm (affine and not) and RMSNorm pass the gradient checker", "[nn][gradcheck]") {
  for (bool affine : {true, false}) {
    fcm::LayerNorm<double> ln(6, affine);
    fcm::testing::GradCheckOptions o;
    if (affine) {
      fcm::Rng rng(5);
      for (auto& [n, p] : fcm::named_parameters<double>(ln)) p->value.setRandom();
    }
    auto rep = check_layer(ln, random_matrix(4, 6, 6), o);
    INFO(rep);
    CHECK(rep.ok);
  }
  fcm::RmsNorm<double> rms(6);
  for (auto& [n, p] : fcm::named_parameters<double>(rms)) p->value.setRandom();
  auto rep = check_layer(rms, random_matrix(4, 6, 7));
  INFO(rep);
  CHECK(rep.ok);
}

TEST_CASE("LayerNorm output rows have zero mean and unit variance", "[nn]") {
  fcm::LayerNorm<double> ln(16, false, 0.0);
  const Matrix<double> y = ln.forward(random_matrix(5, 16, 8, 3.0));
  for (fcm::Index i = 0; i < 5; ++i) {
    CHECK(std::abs(y.row(i).mean()) < 1e-12);
    CHECK(y.row(i).squaredNorm() / 16 == Approx(1.0).epsilon(1e-10));
  }
}

TEST_CASE("Dropout: identity in eval, seeded mask in training, gradient through the mask", "[nn][gradcheck]") {
  fcm::Dropout<double> d(0.3);
  const Matrix<double> x = random_matrix(20, 50, 9);
  d.eval();
  fcm::Rng rng(1);
  CHECK(d.forward(x, rng) == x);
  d.train();
  fcm::Rng r1(42), r2(42);
  const Matrix<double> a = d.forward(x, r1), b = d.forward(x, r2);
  CHECK(a == b);
  const double dropped = static_cast<double>((a.array() == 0).count()) / static_cast<double>(a.size());
  CHECK(dropped == Approx(0.3).margin(0.05));
  // surviving elements are scaled by 1/(1-p) so the expectation is unchanged
  for (fcm::Index i = 0; i < a.size(); ++i)
    if (a.data()[i] != 0) REQUIRE(a.data()[i] == Approx(x.data()[i] / 0.7));
  fcm::testing::NoParameters none;
  using Ctx = fcm::Dropout<double>::Context;
  auto rep = check_gradients(
      none, {x.topRows(3)},
      [&](const std::vector<Matrix<double>>& in) {
        fcm::Rng r(7);
        Ctx c;
        Matrix<double> y = d.forward(in[0], r, &c);
        return std::pair{y, c};
      },
      [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{d.backward(c, dy)}; });
  INFO(rep);
  CHECK(rep.ok);
}

TEST_CASE("MLP passes the gradient checker and names its parameters hierarchically", "[nn][gradcheck]") {
  fcm::Mlp<double> mlp(fcm::MlpConfig{4, 9, 3});
  fcm::initialize<double>(mlp, 11);
  auto names = fcm::named_parameters<double>(mlp, "block.mlp.");
  REQUIRE(names.size() == 4);
  CHECK(names[0].first == "block.mlp.fc1.weight");
  CHECK(names[3].first == "block.mlp.fc2.bias");
  for (auto& [n, p] : names) p->value.setRandom();
  auto rep = check_layer(mlp, random_matrix(5, 4, 12));
  INFO(rep);
  CHECK(rep.ok);
}

namespace {
// A layer whose backward overwrites its parameter gradient instead of accumulating.
struct Overwrites {
  struct Context {
    Matrix<double> x;
  };
  fcm::Parameter<double> w{"w", {3}, fcm::Init::ones()};
  Matrix<double> forward(const Matrix<double>& x, Context* c) const {
    if (c) c->x = x;
    return (x.array().rowwise() * w.value.row(0).array()).matrix();
  }
  Matrix<double> backward(const Context& c, const Matrix<double>& dy) {
    w.grad = (dy.array() * c.x.array()).colwise().sum().matrix();
    return (dy.array().rowwise() * w.value.row(0).array()).matrix();
  }
  template <class F>
  void visit_parameters(F&& f, const std::string& p = "") { f(p + "w", w); }
};

// A layer whose input gradient is wrong (d/dx x^2 is 2x, not 1).
struct WrongInputGrad {
  struct Context {};
  Matrix<double> forward(const Matrix<double>& x, Context*) const { return x.array().square().matrix(); }
  Matrix<double> backward(const Context&, const Matrix<double>& dy) { return dy; }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};
}  // namespace

TEST_CASE("The gradient checker catches a wrong backward and an overwriting one", "[gradcheck]") {
  Overwrites bad;
  CHECK_FALSE(check_layer(bad, random_matrix(2, 3, 1)).ok);
  WrongInputGrad wrong;
  CHECK_FALSE(check_layer(wrong, random_matrix(2, 3, 1)).ok);
}

TEST_CASE("Initialisation is deterministic and follows each parameter's rule", "[core]") {
  fcm::Linear<float> a(64, 32), b(64, 32);
  fcm::initialize<float>(a, 3);
  fcm::initialize<float>(b, 3);
  CHECK(a.weight().value == b.weight().value);
  const double bound = std::sqrt(6.0 / (64 + 32));
  CHECK(a.weight().value.cwiseAbs().maxCoeff() <= bound);
  CHECK(a.weight().value.cwiseAbs().maxCoeff() > 0.9 * bound);
  CHECK(a.bias().value.isZero());
  fcm::Linear<float> z(fcm::LinearConfig{8, 8, true, true});
  fcm::initialize<float>(z, 3);
  CHECK(z.weight().value.isZero());
}
