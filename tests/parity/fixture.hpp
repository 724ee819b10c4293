// Reads a PyTorch parity fixture written by tests/parity/fixture_io.py: a folder of float64 .npy files, read
// through the library's own validated loader. matrix() returns a tensor [d0, ..., dk] as [d0*...*d(k-1), dk]
// (the batch layout of every layer); parameter() as [d0, d1*...*dk] (the layout of a Parameter).
#pragma once

#include <fcm/core.hpp>
#include <fcm/io/npy.hpp>

#include <catch2/catch.hpp>

#include <filesystem>
#include <fstream>
#include <string>

namespace fcm::parity {

class Fixture {
 public:
  explicit Fixture(const std::string& name) : dir_(std::filesystem::path(FCM_TEST_FIXTURES_DIR) / name) {
    if (!std::filesystem::is_directory(dir_))
      throw std::runtime_error("parity fixture " + dir_.string() +
                               " is missing: regenerate with /usr/bin/python3 tests/parity/gen_*.py");
  }

  bool has(const std::string& key) const { return std::filesystem::exists(path(key)); }

  std::vector<Index> shape(const std::string& key) const { return load(key).shape; }

  // [d0*...*d(k-1), dk]
  Matrix<double> matrix(const std::string& key) const {
    const auto a = load(key);
    const Index cols = a.shape.empty() ? 1 : a.shape.back();
    const Index rows = cols == 0 ? 0 : a.numel() / cols;
    return to_matrix(a, rows, cols);
  }

  // [d0, d1*...*dk]: the layout of a Parameter (bias [N] -> [1, N]).
  Matrix<double> parameter(const std::string& key) const {
    const auto a = load(key);
    if (a.shape.size() <= 1) return to_matrix(a, 1, a.numel());
    const Index rows = a.shape[0];
    return to_matrix(a, rows, rows == 0 ? 0 : a.numel() / rows);
  }

  std::vector<Index> integers(const std::string& key) const {
    if (!has(key)) throw std::runtime_error("parity fixture " + dir_.string() + " has no tensor '" + key + "'");
    const auto a = load_npy<std::int64_t>(path(key));
    return std::vector<Index>(a.data.begin(), a.data.end());
  }

  double scalar(const std::string& key) const { return matrix(key)(0, 0); }

  // Sets every parameter of `module` from "param.<name>" in the fixture; fails the test for a missing one.
  template <class T, class M>
  void load_parameters(M& module, const std::string& prefix = "") const {
    for (auto& [n, p] : named_parameters<T>(module)) {
      const std::string key = "param." + prefix + n;
      INFO("fixture " << dir_.string() << " tensor " << key);
      REQUIRE(has(key));
      const Matrix<double> v = parameter(key);
      REQUIRE(v.rows() == p->value.rows());
      REQUIRE(v.cols() == p->value.cols());
      p->value = v.cast<T>();
    }
  }

  // Compares each parameter gradient with "grad.<name>"; every parameter must have one.
  template <class T, class M>
  void check_parameter_grads(M& module, double tol, const std::string& prefix = "") const {
    for (auto& [n, p] : named_parameters<T>(module)) {
      const std::string key = "grad." + prefix + n;
      INFO("fixture " << dir_.string() << " gradient " << key);
      REQUIRE(has(key));
      check_close(key, p->grad.template cast<double>(), parameter(key), tol);
    }
  }

  // max |a - b| <= tol * max(1, max |b|), with the worst element reported.
  static void check_close(const std::string& what, const Matrix<double>& got, const Matrix<double>& want,
                          double tol) {
    INFO(what << ": got " << shape_of(got) << ", want " << shape_of(want));
    REQUIRE(got.rows() == want.rows());
    REQUIRE(got.cols() == want.cols());
    if (want.size() == 0) return;
    Index r = 0, c = 0;
    const double err = (got - want).cwiseAbs().maxCoeff(&r, &c);
    const double scale = std::max(1.0, want.cwiseAbs().maxCoeff());
    INFO(what << ": max abs diff " << err << " at [" << r << "," << c << "] (got " << got(r, c) << ", want "
              << want(r, c) << "), tolerance " << tol * scale);
    CHECK(err <= tol * scale);
  }

 private:
  std::string path(const std::string& key) const { return (dir_ / (key + ".npy")).string(); }
  NpyArray<double> load(const std::string& key) const {
    if (!has(key)) throw std::runtime_error("parity fixture " + dir_.string() + " has no tensor '" + key + "'");
    return load_npy<double>(path(key));
  }
  static Matrix<double> to_matrix(const NpyArray<double>& a, Index rows, Index cols) {
    Matrix<double> m(rows, cols);
    std::copy(a.data.begin(), a.data.end(), m.data());
    return m;
  }
  std::filesystem::path dir_;
};

}  // namespace fcm::parity

namespace fcm::parity {

// For a one-input layer built twice (double and float) from the same config: loads the fixture's parameters,
// runs forward and backward with the fixture's dy, and compares y, dx and every parameter gradient, in
// double (tight: the same arithmetic as PyTorch in float64) and in float (what production runs).
template <template <class> class Layer, class Config>
void check_unary_parity(const std::string& case_name, const Config& cfg, double tol_double = 1e-10,
                        double tol_float = 2e-5) {
  const Fixture fx(case_name);
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    Layer<T> layer(cfg);
    fx.load_parameters<T>(layer);
    typename Layer<T>::Context ctx;
    const Matrix<T> y = layer.forward(fx.matrix("x").cast<T>(), &ctx);
    Fixture::check_close(case_name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const Matrix<T> dx = layer.backward(ctx, fx.matrix("dy").cast<T>());
    Fixture::check_close(case_name + " dx", dx.template cast<double>(), fx.matrix("dx"), tol);
    fx.check_parameter_grads<T>(layer, tol);
  };
  SECTION("double") { run(double{}, tol_double); }
  SECTION("float") { run(float{}, tol_float); }
}

}  // namespace fcm::parity
