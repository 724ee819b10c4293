// The flow head's sampling fast path against the reference path: FlowTransformer::velocity (workspace,
// column-split threads, precomputed step times) must equal forward() in evaluation mode; the sampler through
// FlowMatching must equal one driven by forward(); ForkJoin must cover every index once and rethrow.
#include <fcm/core/parallel.hpp>
#include <fcm/flow/flow_matching.hpp>
#include <fcm/flow/solver.hpp>
#include <fcm/flow/transformer.hpp>

#include <catch2/catch.hpp>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <span>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;

namespace {

template <class T, class M>
void randomize(M& m, std::uint64_t seed) {
  fcm::Rng rng(seed);
  for (auto& [name, p] : fcm::named_parameters<T>(m)) {
    const bool matrix = p->shape.size() == 2 && name.find("pos_embed") == std::string::npos;
    for (Index i = 0; i < p->value.size(); ++i) {
      const double r = rng.normal();
      p->value.data()[i] = static_cast<T>(matrix ? r * 0.8 / std::sqrt(double(p->value.cols())) : 0.3 * r);
    }
  }
}

template <class T>
Matrix<T> random(Index rows, Index cols, std::uint64_t seed) {
  fcm::Rng rng(seed);
  Matrix<T> m(rows, cols);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<T>(rng.normal());
  return m;
}

// Widths that are not multiples of the 16-column runs the threads split, and several of them, so that two
// and three threads all get (unequal) work.
fcm::FlowTransformerConfig config() {
  fcm::FlowTransformerConfig c;
  c.latent_dim = 20;
  c.d_model = 56;
  c.depth = 2;
  c.heads = 4;
  c.text_dim = 12;
  c.max_len = 8;
  return c;
}

// Widths that are multiples of 32, so that float builds with AVX-512 run the packed GEMM kernel, with an MLP
// hidden width of 1024 (its rows 4 KiB apart take the kernel's copy and k-blocking branch).
fcm::FlowTransformerConfig kernel_config() {
  fcm::FlowTransformerConfig c;
  c.latent_dim = 32;
  c.d_model = 64;
  c.depth = 2;
  c.heads = 4;
  c.mlp_ratio = 16;
  c.text_dim = 12;
  c.max_len = 8;
  return c;
}

// 3 samples: padded latents, and the last sample has no valid text token (its attention outputs are 0).
const Padding kPad(5, {5, 2, 4});
const Padding kTextPad(3, {3, 1, 0});

template <class T>
double max_abs_diff(const Matrix<T>& a, const Matrix<T>& b) {
  REQUIRE(a.rows() == b.rows());
  REQUIRE(a.cols() == b.cols());
  return static_cast<double>((a - b).cwiseAbs().maxCoeff());
}

template <class T>
double max_abs(const Matrix<T>& a) {
  return static_cast<double>(a.cwiseAbs().maxCoeff());
}

// velocity() with a reused workspace, at 1-4 threads split by samples or by columns, with the condition as prepare() leaves it and as the
// sampler's prepare_times() leaves it (adaLN memo, packed weights), against forward() in evaluation mode.
template <class Block>
void check_velocity_equals_forward(const fcm::FlowTransformerConfig& cfg, double tol) {
  using T = typename Block::Scalar;
  fcm::FlowTransformer<Block> net(cfg);
  randomize<T>(net, 5);
  const Matrix<T> z = random<T>(kPad.rows(), cfg.latent_dim, 6), text = random<T>(kTextPad.rows(), 12, 7);
  const Matrix<T> t = Matrix<T>::Constant(3, 1, T(0.55));
  const Matrix<T> ref = net.forward(z, kPad, t, text, kTextPad);
  REQUIRE(max_abs(ref) > 0.1);  // a non-trivial output, so equality means something

  auto cond = net.prepare(text, kTextPad);
  typename fcm::FlowTransformer<Block>::Workspace ws;
  for (bool prepared : {false, true}) {
    if (prepared) {
      const std::vector<T> times = {T(0.55), T(0.2)};
      net.prepare_times(cond, times);
      REQUIRE(cond.packed.size() == 2);
    }
    using Split = typename fcm::FlowTransformer<Block>::Split;
    // Auto on 2 threads splits the 3 samples by columns, on 3 threads by samples; then both forced.
    const std::vector<std::pair<int, Split>> runs = {{1, Split::Auto},    {2, Split::Auto},    {3, Split::Auto},
                                                     {2, Split::Samples}, {3, Split::Columns}, {4, Split::Samples}};
    for (const auto& [threads, split] : runs) {
      net.set_threads(threads, split);
      Matrix<T> out;
      net.velocity(z, kPad, t, cond, out, ws);  // the workspace is reused across thread counts and splits
      INFO("threads " << threads << ", split " << static_cast<int>(split) << (prepared ? ", prepared times" : ""));
      CHECK(max_abs_diff(out, ref) <= tol * max_abs(ref));
      for (Index r = 0; r < kPad.rows(); ++r)
        if (!kPad.valid(r)) CHECK(out.row(r).cwiseAbs().maxCoeff() == T(0));
      Matrix<T> plain;
      net.velocity(z, kPad, t, cond, plain);  // the overload without a workspace
      CHECK(max_abs_diff(plain, out) == 0.0);
    }
  }
}

TEST_CASE("workspace velocity equals forward in evaluation mode, Orbit, any thread count", "[flow][perf]") {
  check_velocity_equals_forward<fcm::OrbitBlock<double>>(config(), 1e-12);
  check_velocity_equals_forward<fcm::OrbitBlock<float>>(config(), 2e-5);
  check_velocity_equals_forward<fcm::OrbitBlock<double>>(kernel_config(), 1e-12);
  check_velocity_equals_forward<fcm::OrbitBlock<float>>(kernel_config(), 2e-5);
}

TEST_CASE("workspace velocity equals forward in evaluation mode, Nova, any thread count", "[flow][perf]") {
  check_velocity_equals_forward<fcm::NovaBlock<double>>(config(), 1e-12);
  check_velocity_equals_forward<fcm::NovaBlock<float>>(config(), 2e-5);
  check_velocity_equals_forward<fcm::NovaBlock<float>>(kernel_config(), 2e-5);
}

TEST_CASE("the packed GEMM kernel equals Eigen's product at every row count and column run", "[flow][perf]") {
  for (Index in : {Index(40), Index(1024)}) {
    fcm::Linear<float> lin(in, 96);
    randomize<float>(lin, 20);
    const auto packed = lin.pack();
#if defined(__AVX512F__)
    REQUIRE_FALSE(packed.empty());  // this build has the kernel: it must be what runs below
#endif
    for (Index rows : {Index(1), Index(6), Index(14), Index(15), Index(23), Index(98)}) {
      const Matrix<float> x = random<float>(rows, in, 21);
      const Matrix<float> ref = lin.forward(x);
      Matrix<float> y = Matrix<float>::Constant(rows, 96, 7.0f);
      lin.forward_columns(x, packed, y, 0, 32);
      lin.forward_columns(x, packed, y, 32, 64);
      INFO("in " << in << ", rows " << rows);
      CHECK(max_abs_diff(y, ref) <= 1e-5 * max_abs(ref));
    }
  }
}

TEST_CASE("prepared step times give the same velocity, and other times still work", "[flow][perf]") {
  using Net = fcm::FlowTransformer<fcm::OrbitBlock<double>>;
  Net net(config());
  randomize<double>(net, 8);
  const Matrix<double> z = random<double>(kPad.rows(), 20, 9), text = random<double>(kTextPad.rows(), 12, 10);
  auto cond = net.prepare(text, kTextPad);
  const std::vector<double> times = {0.5, 0.25, 0.5, 0.0};  // unsorted, a duplicate
  net.prepare_times(cond, times);
  REQUIRE(cond.step_times == std::vector<double>{0.0, 0.25, 0.5});
  REQUIRE(cond.step_mod.size() == 3);  // 2 blocks + the final layer
  const auto bare = net.prepare(text, kTextPad);
  for (double tv : {0.25, 0.5, 0.3}) {  // 0.3 was not prepared
    const Matrix<double> t = Matrix<double>::Constant(3, 1, tv);
    Matrix<double> fast, slow;
    net.velocity(z, kPad, t, cond, fast);
    net.velocity(z, kPad, t, bare, slow);
    INFO("t = " << tv);
    CHECK(max_abs_diff(fast, slow) <= 1e-12 * max_abs(slow));
    CHECK(max_abs(slow) > 0.1);
  }
  // Mixed times per sample are not in the memo: computed directly, still equal to forward().
  Matrix<double> t(3, 1);
  t << 0.25, 0.5, 0.5;
  Matrix<double> out;
  net.velocity(z, kPad, t, cond, out);
  CHECK(max_abs_diff(out, net.forward(z, kPad, t, text, kTextPad)) <= 1e-12 * max_abs(out));
}

// The reference model of the sampler: prepare() keeps the text and velocity() runs the full forward().
template <class Net>
struct ForwardOnly {
  using T = typename Net::Scalar;
  struct Cond {
    Matrix<T> text;
    Padding text_pad;
  };
  const Net& net;
  Cond prepare(const Matrix<T>& text, const Padding& text_pad) const { return {text, text_pad}; }
  void velocity(const Matrix<T>& z, const Padding& pad, const Matrix<T>& t, const Cond& c, Matrix<T>& out) const {
    out = net.forward(z, pad, t, c.text, c.text_pad);
  }
};

template <class Solver>
void check_sample_equals_reference(int threads) {
  using Net = fcm::FlowTransformer<fcm::OrbitBlock<double>>;
  Net net(config());
  randomize<double>(net, 12);
  net.set_threads(threads);
  const Matrix<double> text = random<double>(kTextPad.rows(), 12, 13);
  fcm::FlowMatchingConfig fc;
  fc.steps = 6;
  fc.cfg_scale = 2.5;
  fcm::FlowMatching<Solver> fast(fc), slow(fc);
  fcm::Rng a(14), b(14);
  const Matrix<double> za = fast.sample(net, text, kTextPad, kPad, 20, a);
  const Matrix<double> zb = slow.sample(ForwardOnly<Net>{net}, text, kTextPad, kPad, 20, b);
  CHECK(max_abs_diff(za, zb) <= 1e-11 * max_abs(zb));
  CHECK(max_abs(za) > 0.1);
}

TEST_CASE("FlowMatching sample through the fast path equals the forward-only reference", "[flow][perf]") {
  check_sample_equals_reference<fcm::Euler<double>>(1);
  check_sample_equals_reference<fcm::Heun<double>>(2);
  check_sample_equals_reference<fcm::RK4<double>>(2);
}

// Records the times prepare_times() announces and the times velocity() is then called at.
struct TimeSpy {
  struct Cond {};
  std::vector<float>* prepared;
  std::vector<float>* called;
  Cond prepare(const Matrix<float>&, const Padding&) const { return {}; }
  void prepare_times(Cond&, std::span<const float> times) const { prepared->assign(times.begin(), times.end()); }
  void velocity(const Matrix<float>& z, const Padding&, const Matrix<float>& t, const Cond&, Matrix<float>& out) const {
    called->push_back(t(0, 0));
    out = -z;
  }
};

std::vector<float> sorted_unique(std::vector<float> v) {
  std::sort(v.begin(), v.end());
  v.erase(std::unique(v.begin(), v.end()), v.end());
  return v;
}

template <class Solver>
void check_prepared_times() {
  std::vector<float> prepared, called;
  fcm::FlowMatchingConfig fc;
  fc.grid = {0.0, 0.1, 0.35, 0.7, 1.0};  // non-uniform: stage times are sums computed in float
  fcm::FlowMatching<Solver> fm(fc);
  fcm::Rng rng(3);
  fm.sample(TimeSpy{&prepared, &called}, Matrix<float>::Zero(kTextPad.rows(), 2), kTextPad, kPad, 3, rng);
  INFO(Solver::name);
  CHECK(prepared.size() == called.size());
  CHECK(sorted_unique(prepared) == sorted_unique(called));  // bit-exact floats: every step hits the memo
}

TEST_CASE("the sampler announces exactly the times its solver evaluates at", "[flow][perf]") {
  check_prepared_times<fcm::Euler<float>>();
  check_prepared_times<fcm::Heun<float>>();
  check_prepared_times<fcm::Midpoint<float>>();
  check_prepared_times<fcm::RK4<float>>();
}

TEST_CASE("ForkJoin covers every index exactly once and rethrows a task's exception", "[parallel]") {
  for (int threads : {1, 2, 3, 5}) {
    const fcm::ForkJoin par(threads);
    for (Index n : {Index(0), Index(1), Index(2), Index(7), Index(100)}) {
      std::vector<std::atomic<int>> hits(static_cast<size_t>(n));
      std::atomic<int> bad_thread{0};
      par.split(n, [&](Index b, Index e, int thread) {
        if (thread < 0 || thread >= threads) ++bad_thread;
        for (Index i = b; i < e; ++i) ++hits[static_cast<size_t>(i)];
      });
      INFO("threads " << threads << ", n " << n);
      CHECK(bad_thread == 0);
      for (const auto& h : hits) CHECK(h == 1);
    }
    CHECK_THROWS_AS(par.split(10, [](Index b, Index, int) {
                      if (b == 0) throw std::runtime_error("task failed");
                    }),
                    std::runtime_error);
  }
  CHECK_THROWS_AS(fcm::ForkJoin(0), std::invalid_argument);
}

}  // namespace
