// The flow head's sampling fast path against the reference path: FlowTransformer::velocity (workspace,
// column-split threads, precomputed step times) must equal forward() in evaluation mode; the sampler through
// FlowMatching must equal one driven by forward(); ForkJoin must cover every index once and rethrow; the
// sampling loops with the real network must not allocate after their first step; every packed GEMM kernel
// the CPU runs (fp32 AVX2 / AVX-512, bf16) must equal Eigen's product within its accuracy, and the kernels'
// exp, GELU and attention head the reference.
#include "support/allocation_counter.hpp"

#include <fcm/core/cpu.hpp>
#include <fcm/core/gemm.hpp>
#include <fcm/core/matmul.hpp>
#include <fcm/core/packed_gemm.hpp>
#include <fcm/core/parallel.hpp>
#include <fcm/core/vector_kernels.hpp>
#include <fcm/flow/diffusion.hpp>
#include <fcm/flow/flow_matching.hpp>
#include <fcm/flow/solver.hpp>
#include <fcm/flow/transformer.hpp>
#include <fcm/nn/attention.hpp>
#include <fcm/optim/adamw.hpp>

#include <catch2/catch.hpp>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <optional>
#include <span>
#include <stdexcept>
#include <string>
#include <tuple>
#include <type_traits>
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
      REQUIRE(cond.packed->blocks.size() == 2);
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

// The kernels this CPU runs (core/cpu.hpp); each test below runs every one of them, whatever FCM_ISA says.
std::vector<fcm::GemmKernel> packed_kernels_here() {
  std::vector<fcm::GemmKernel> out;
  for (auto k : {fcm::GemmKernel::avx2, fcm::GemmKernel::avx512, fcm::GemmKernel::avx512_bf16})
    if (fcm::kernel_supported(k)) out.push_back(k);
  return out;
}

TEST_CASE("every packed fp32 kernel equals Eigen's product at every row count, depth and column run", "[flow][perf][kernel]") {
  // in 40 and 41: one k-block (odd and even); 1024 and 1025: rows 4 KiB apart (the copy), k-blocks of 256
  // with a short odd last one. Rows: every tile height of both kernels and their remainders.
  for (const auto kernel : packed_kernels_here()) {
    if (kernel == fcm::GemmKernel::avx512_bf16) continue;
    for (Index in : {Index(40), Index(41), Index(1024), Index(1025)}) {
      fcm::Linear<float> lin(in, 96);
      randomize<float>(lin, 20);
      const auto packed = lin.pack(kernel);
      REQUIRE(packed.kernel == kernel);  // packed for this kernel: it is what runs below
      for (Index rows : {Index(1), Index(3), Index(6), Index(14), Index(15), Index(23), Index(98)}) {
        const Matrix<float> x = random<float>(rows, in, 21);
        // Eigen's product (Linear::forward itself runs the packed tiles now: core/matmul.hpp)
        const Matrix<float> ref = (x * lin.weight().value.transpose()).rowwise() + lin.bias().value.row(0);
        Matrix<float> y = Matrix<float>::Constant(rows, 96, 7.0f);
        lin.forward_columns(x, packed, y, 0, 32);
        lin.forward_columns(x, packed, y, 32, 64);
        INFO(fcm::kernel_name(kernel) << ", in " << in << ", rows " << rows);
        CHECK(max_abs_diff(y, ref) <= 1e-5 * max_abs(ref));
      }
    }
  }
}

TEST_CASE("matmul equals the double product in every layout, kernel and shape, bit-identical at any thread count", "[flow][perf][kernel]") {
  // m: under the packed threshold, a 14-row tile and remainders, more than one 336-row block; k: 1, one
  // k-block, k-blocks of 256 with a short last one; n: under one panel, one, three and a remainder.
  using fcm::detail::Layout;
  std::vector<fcm::GemmKernel> kernels = packed_kernels_here();
  kernels.push_back(fcm::GemmKernel::eigen);
  for (const auto kernel : kernels)
    for (Layout al : {Layout::as_is, Layout::transposed})
      for (Layout bl : {Layout::as_is, Layout::transposed})
        for (Index m : {Index(3), Index(29), Index(337)})
          for (Index k : {Index(1), Index(40), Index(1025)})
            for (Index n : {Index(31), Index(96), Index(70)})
              for (bool accumulate : {false, true}) {
                // Stored operands: A [m, k] or A^T [k, m]; B [k, n] or B^T [n, k]; row strides wider than the
                // rows, so a stride mix-up reads the wrong numbers.
                const Index ar = al == Layout::as_is ? m : k, ac = al == Layout::as_is ? k : m;
                const Index br = bl == Layout::as_is ? k : n, bc = bl == Layout::as_is ? n : k;
                const Matrix<float> a = random<float>(ar, ac + 3, 40), b = random<float>(br, bc + 5, 41);
                const Matrix<float> bias = random<float>(1, n, 42), c0 = random<float>(m, n + 2, 43);
                const Matrix<double> A = al == Layout::as_is ? Matrix<double>(a.leftCols(k).cast<double>())
                                                             : Matrix<double>(a.leftCols(m).cast<double>().transpose());
                const Matrix<double> B = bl == Layout::as_is ? Matrix<double>(b.leftCols(n).cast<double>())
                                                             : Matrix<double>(b.leftCols(k).cast<double>().transpose());
                Matrix<double> ref = A * B;
                if (accumulate)
                  ref += c0.leftCols(n).cast<double>();
                else
                  ref.rowwise() += bias.cast<double>().row(0);
                std::optional<Matrix<float>> first;
                for (int threads : {1, 2, 3}) {
                  fcm::set_compute_threads(threads);
                  Matrix<float> c = c0;
                  fcm::matmul<float>(a.data(), a.cols(), al, m, k, b.data(), b.cols(), bl, n, bias.data(), c.data(),
                                     c.cols(), accumulate, kernel);
                  fcm::set_compute_threads(1);
                  INFO(fcm::kernel_name(kernel) << " A " << (al == Layout::as_is ? "as is" : "transposed") << " B "
                                                << (bl == Layout::as_is ? "as is" : "transposed") << " m " << m << " k "
                                                << k << " n " << n << " accumulate " << accumulate << " threads " << threads);
                  const double scale = std::sqrt(double(k)) * 4 + 1;
                  CHECK((c.leftCols(n).cast<double>() - ref).cwiseAbs().maxCoeff() <= 1e-5 * scale);
                  CHECK((c.rightCols(2) - c0.rightCols(2)).cwiseAbs().maxCoeff() == 0);  // nothing past n written
                  if (!first)
                    first = c;
                  else
                    CHECK((c - *first).cwiseAbs().maxCoeff() == 0);  // bit for bit at any thread count
                }
              }
  CHECK_THROWS_AS(fcm::set_compute_threads(-1), fcm::ConfigError);
}

TEST_CASE("attention and AdamW give the same bits at any compute thread count", "[flow][perf][kernel][parallel]") {
  // Attention splits its samples, AdamW the elements of a large parameter (core/parallel.hpp); padded samples
  // and a sample without keys sit between full ones, so a split that mixed samples would show.
  fcm::AttentionConfig ac;
  ac.dim = 64;
  ac.heads = 4;
  ac.qk_norm = true;
  const Padding pad(9, {9, 4, 0, 9, 7});
  const Matrix<float> x = random<float>(pad.rows(), 64, 50), dy = random<float>(pad.rows(), 64, 51);
  std::optional<Matrix<float>> y1, dx1, dw1, w1;
  for (int threads : {1, 2, 3}) {
    fcm::set_compute_threads(threads);
    fcm::MultiHeadAttention<float> attn(ac);
    randomize<float>(attn, 52);
    fcm::MultiHeadAttention<float>::Context ctx;
    const Matrix<float> y = attn.forward_self(x, pad, &ctx);
    const Matrix<float> dx = attn.backward(ctx, dy).dx;
    const Matrix<float> dw = attn.q_proj().weight().grad;
    fcm::Linear<float> big(512, 256);  // 131k weights: over AdamW's split threshold
    randomize<float>(big, 53);
    big.weight().grad = random<float>(256, 512, 54);
    fcm::AdamW<float> opt;
    opt.step(big);
    opt.step(big);
    fcm::set_compute_threads(1);
    INFO("threads " << threads);
    if (!y1) {
      y1 = y, dx1 = dx, dw1 = dw, w1 = big.weight().value;
      continue;
    }
    CHECK((y - *y1).cwiseAbs().maxCoeff() == 0);
    CHECK((dx - *dx1).cwiseAbs().maxCoeff() == 0);
    CHECK((dw - *dw1).cwiseAbs().maxCoeff() == 0);
    CHECK((big.weight().value - *w1).cwiseAbs().maxCoeff() == 0);
  }
}

TEST_CASE("a split inside a split runs on the calling thread instead of waiting for itself", "[parallel]") {
  const fcm::ForkJoin outer(2), inner(2);
  std::atomic<int> covered{0};
  outer.split(4, [&](Index b, Index e, int) {
    for (Index i = b; i < e; ++i)
      inner.split(10, [&](Index ib, Index ie, int thread) {
        CHECK(thread == 0);  // nested: one range, on this thread
        covered += static_cast<int>(ie - ib);
      });
  });
  CHECK(covered == 40);
}

TEST_CASE("the bf16 kernel sums bf16-rounded weights and activations exactly up to float accumulation", "[flow][perf][kernel]") {
  if (!fcm::kernel_supported(fcm::GemmKernel::avx512_bf16)) {
    WARN("SKIPPED: this CPU has no AVX-512 BF16");
    return;
  }
  using fcm::detail::from_bf16;
  using fcm::detail::to_bf16;
  for (Index in : {Index(40), Index(41), Index(1024), Index(1025)}) {
    fcm::Linear<float> lin(in, 64);
    randomize<float>(lin, 22);
    const auto packed = lin.pack(fcm::GemmKernel::avx512_bf16);
    REQUIRE(packed.kernel == fcm::GemmKernel::avx512_bf16);
    REQUIRE(packed.bytes() == static_cast<std::size_t>(64 * ((in + 1) / 2) * 2 * 2));  // half of fp32's
    for (Index rows : {Index(1), Index(2), Index(7), Index(15), Index(98)}) {
      const Matrix<float> x = random<float>(rows, in, 23);
      Matrix<float> y = Matrix<float>::Constant(rows, 64, 7.0f);
      lin.forward_columns(x, packed, y, 0, 32);
      lin.forward_columns(x, packed, y, 32, 32);
      // The exact sum of the rounded operands (each product is exact in double), and the bound of float
      // accumulation over in terms: in * eps * sum |x||w|, twice for the order of VDPBF16PS's pair sums.
      double worst_exact = 0, worst_fp32 = 0, bound_exact = 0, bound_fp32 = 0;
      const Matrix<float> fp32 = lin.forward(x);
      for (Index r = 0; r < rows; ++r)
        for (Index c = 0; c < 64; ++c) {
          double exact = lin.bias().value(0, c), magnitude = std::abs(exact);
          for (Index k = 0; k < in; ++k) {
            const double term = double(from_bf16(to_bf16(x(r, k)))) * double(from_bf16(to_bf16(lin.weight().value(c, k))));
            exact += term;
            magnitude += std::abs(term);
          }
          worst_exact = std::max(worst_exact, std::abs(exact - y(r, c)));
          bound_exact = std::max(bound_exact, 2.0 * double(in) * double(std::numeric_limits<float>::epsilon()) * magnitude);
          worst_fp32 = std::max(worst_fp32, std::abs(double(fp32(r, c)) - y(r, c)));
          bound_fp32 = std::max(bound_fp32, 2.0 * std::ldexp(1.0, -8) * magnitude);  // 2 roundings of 2^-9 each
        }
      INFO("in " << in << ", rows " << rows);
      CHECK(worst_exact <= bound_exact);
      CHECK(worst_fp32 <= bound_fp32);
      CHECK(worst_fp32 > 0.0);  // it really computed in bf16
    }
  }
}

TEST_CASE("the kernels' exp, GELU and attention head equal the reference within float rounding", "[flow][perf][kernel]") {
  for (const auto kernel : packed_kernels_here()) {
    INFO(fcm::kernel_name(kernel));
    // exp over the whole float range it is used on, against double: Cephes' bound is 2 ulp.
    std::vector<float> in, out;
    for (float x = -87.0f; x < 88.0f; x += 0.00731f) in.push_back(x);
    in.push_back(0.0f);
    out.resize(in.size());
    REQUIRE(fcm::detail::exp_kernel(kernel, in.data(), out.data(), static_cast<Index>(in.size())));
    double worst = 0;
    for (size_t i = 0; i < in.size(); ++i) {
      const double ref = std::exp(double(in[i]));
      worst = std::max(worst, std::abs(double(out[i]) - ref) / ref);
    }
    CHECK(worst <= 2.0 * double(std::numeric_limits<float>::epsilon()));
    CHECK(out.back() == 1.0f);
    // tanh GELU on a block of a wider matrix (stride != cols, a tail that is not a whole vector), beside
    // Gelu's Eigen expression; the columns outside the block stay as they were.
    const fcm::Gelu<float> gelu;
    const Matrix<float> x = 3.0f * random<float>(7, 45, 30);
    Matrix<float> ref = x, got = x;
    gelu.forward_inplace(ref.middleCols(3, 37));
    REQUIRE(fcm::detail::gelu_tanh_rows(kernel, got.data() + 3, 7, 37, got.cols()));
    CHECK(max_abs_diff(got, ref) <= 4e-7 * max_abs(ref));
    CHECK(got.leftCols(3) == x.leftCols(3));
    CHECK(got.rightCols(5) == x.rightCols(5));
    // One attention head against MultiHeadAttention::attend_head: head widths 48 and 64, key counts below,
    // at and past a vector width, the second head of a wider row, rows offset in q, k, v and o.
    for (Index hd : {Index(48), Index(64)})
      for (Index lk : {Index(1), Index(7), Index(16), Index(17), Index(49), Index(70)}) {
        fcm::AttentionConfig ac;
        ac.dim = 2 * hd;
        ac.heads = 2;
        ac.qk_norm = false;
        const fcm::MultiHeadAttention<float> attn(ac);
        const Index lq = 13;
        const Matrix<float> q = random<float>(lq + 3, 2 * hd, 31), k = random<float>(lk + 2, 2 * hd, 32),
                            v = random<float>(lk + 2, 2 * hd, 33);
        Matrix<float> o_ref = Matrix<float>::Constant(lq + 3, 2 * hd, 5.0f), o = o_ref, scores;
        Eigen::Matrix<float, Eigen::Dynamic, 1> red;
        attn.attend_head(q, k, v, 2, lq, 1, lk, 1, o_ref, scores, red);
        REQUIRE(fcm::detail::attend_head_kernel(kernel, q.data(), q.cols(), 2, lq, k.data(), k.cols(), v.data(),
                                                v.cols(), 1, lk, hd, hd, 1.0f / std::sqrt(float(hd)), o.data(), o.cols()));
        INFO("head width " << hd << ", keys " << lk);
        CHECK(max_abs_diff(o, o_ref) <= 2e-6 * max_abs(Matrix<float>(o_ref.middleRows(2, lq))));
        CHECK(o.leftCols(hd) == o_ref.leftCols(hd));  // the other head's columns untouched
      }
  }
  // What does not fit goes to the caller's path.
  CHECK_FALSE(fcm::detail::attention_kernel_fits(fcm::GemmKernel::avx512, 40));
  CHECK_FALSE(fcm::detail::attention_kernel_fits(fcm::GemmKernel::eigen, 64));
  float one = 1.0f;
  CHECK_FALSE(fcm::detail::gelu_tanh_rows(fcm::GemmKernel::eigen, &one, 1, 1, 1));
}

TEST_CASE("kernel choice follows the CPU and the FCM_ISA cap, and refuses what cannot run", "[flow][perf][kernel]") {
  using fcm::GemmKernel;
  using fcm::IsaCap;
  using fcm::Precision;
  const fcm::CpuFeatures all{true, true, true}, avx2_only{true, false, false}, none{};
  CHECK(fcm::choose_gemm_kernel(Precision::fp32, all, IsaCap::avx512) == GemmKernel::avx512);
  CHECK(fcm::choose_gemm_kernel(Precision::fp32, all, IsaCap::avx2) == GemmKernel::avx2);
  CHECK(fcm::choose_gemm_kernel(Precision::fp32, all, IsaCap::scalar) == GemmKernel::eigen);
  CHECK(fcm::choose_gemm_kernel(Precision::fp32, avx2_only, IsaCap::avx512) == GemmKernel::avx2);
  CHECK(fcm::choose_gemm_kernel(Precision::fp32, none, IsaCap::avx512) == GemmKernel::eigen);
  CHECK(fcm::choose_gemm_kernel(Precision::bf16, all, IsaCap::avx512) == GemmKernel::avx512_bf16);
  CHECK_THROWS_WITH(fcm::choose_gemm_kernel(Precision::bf16, avx2_only, IsaCap::avx512),
                    Catch::Contains("AVX-512 BF16") && Catch::Contains("use fp32"));
  CHECK_THROWS_WITH(fcm::choose_gemm_kernel(Precision::bf16, all, IsaCap::avx2), Catch::Contains("FCM_ISA caps"));
  CHECK(fcm::parse_isa_cap(nullptr) == IsaCap::avx512);
  CHECK(fcm::parse_isa_cap("") == IsaCap::avx512);
  CHECK(fcm::parse_isa_cap("avx2") == IsaCap::avx2);
  CHECK(fcm::parse_isa_cap("scalar") == IsaCap::scalar);
  CHECK_THROWS_AS(fcm::parse_isa_cap("sse9"), fcm::ConfigError);
  CHECK_THROWS_WITH(fcm::parse_isa_cap("sse9"), Catch::Contains("FCM_ISA") && Catch::Contains("'sse9'"));
  CHECK_THROWS_WITH(fcm::parse_precision("fp16", "--precision"), Catch::Contains("--precision") && Catch::Contains("'fp16'"));
  // Eigen packs nothing; a double weight is never packed.
  fcm::Linear<float> lin(8, 32);
  CHECK(lin.pack(GemmKernel::eigen).empty());
  fcm::Linear<double> dlin(8, 32);
  for (const auto k : packed_kernels_here()) CHECK(dlin.pack(k).empty());
  // A network refuses bf16 when it is double, or a kernel the CPU lacks.
  fcm::FlowTransformer<fcm::OrbitBlock<double>> dnet(config());
  CHECK_THROWS_AS(dnet.set_precision(Precision::bf16), fcm::ConfigError);
  CHECK(dnet.sampling_kernel() == GemmKernel::eigen);
  for (const auto k : {GemmKernel::avx2, GemmKernel::avx512, GemmKernel::avx512_bf16})
    if (!fcm::kernel_supported(k)) CHECK_THROWS_AS(lin.pack(k), fcm::ConfigError);
}

TEST_CASE("velocity through every kernel and precision equals forward within its accuracy", "[flow][perf][kernel]") {
  using Net = fcm::FlowTransformer<fcm::OrbitBlock<float>>;
  Net net(kernel_config());
  randomize<float>(net, 70);
  const Matrix<float> z = random<float>(kPad.rows(), 32, 71), text = random<float>(kTextPad.rows(), 12, 72);
  const Matrix<float> t = Matrix<float>::Constant(3, 1, 0.4f);
  const Matrix<float> ref = net.forward(z, kPad, t, text, kTextPad);
  std::vector<fcm::GemmKernel> kernels = packed_kernels_here();
  kernels.push_back(fcm::GemmKernel::eigen);
  for (const auto kernel : kernels)
    for (bool pinned : {false, true}) {
      net.set_sampling_kernel(kernel);
      if (pinned) net.pin_weights();
      auto cond = net.prepare(text, kTextPad);
      const std::vector<float> times = {0.4f};
      net.prepare_times(cond, times);
      REQUIRE(cond.packed->kernel == kernel);
      for (const auto& w : cond.packed->blocks) CHECK(w.fc1.kernel == kernel);
      for (int threads : {1, 2}) {
        net.set_threads(threads);
        Matrix<float> out;
        net.velocity(z, kPad, t, cond, out);
        INFO(fcm::kernel_name(kernel) << (pinned ? ", pinned" : "") << ", threads " << threads);
        // bf16: ~2^-8 per rounding through 2 blocks of ~7 products (measured ~1e-2 of max |v| here).
        const double tol = kernel == fcm::GemmKernel::avx512_bf16 ? 5e-2 : 1e-4;
        CHECK(max_abs_diff(out, ref) <= tol * max_abs(ref));
        if (kernel == fcm::GemmKernel::avx512_bf16) CHECK(max_abs_diff(out, ref) > 1e-6 * max_abs(ref));
      }
      net.unpin_weights();
    }
  if (fcm::kernel_supported(fcm::GemmKernel::avx512_bf16)) {
    net.set_precision(fcm::Precision::bf16);
    CHECK(net.precision() == fcm::Precision::bf16);
    CHECK(net.sampling_kernel() == fcm::GemmKernel::avx512_bf16);
  }
  net.set_precision(fcm::Precision::fp32);
  CHECK(net.precision() == fcm::Precision::fp32);
  CHECK(net.sampling_kernel() == fcm::gemm_kernel());
}

template <int AOrder, int BOrder, class T>
void check_gemm(Index m, Index n, Index k, T alpha, bool public_api = false) {
  using Dyn = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, AOrder>;
  using DynB = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, BOrder>;
  // Operands inside larger matrices, so the strides are not the widths.
  const Dyn a_store = random<T>(m + 3, k + 5, 51);
  const DynB b_store = random<T>(k + 2, n + 7, 52);
  const auto a = a_store.block(1, 2, m, k);
  const auto b = b_store.block(2, 3, k, n);
  Matrix<T> c = random<T>(m + 1, n + 4, 53);
  Matrix<T> ref = c;
  ref.block(1, 2, m, n).noalias() += alpha * (a * b);
  const Index lda = AOrder == Eigen::RowMajor ? a_store.cols() : a_store.rows();
  const Index ldb = BOrder == Eigen::RowMajor ? b_store.cols() : b_store.rows();
  (public_api ? fcm::detail::gemm_accumulate_public<AOrder, BOrder, T> : fcm::detail::gemm_accumulate<AOrder, BOrder, T>)(
      m, n, k, a.data(), lda, b.data(), ldb, c.data() + c.cols() + 2, c.cols(), alpha);
  // The summation order may differ (blocking, threads): the bound for k terms, k eps sum |a||b|, twice.
  const double scale = static_cast<double>((a.cwiseAbs() * b.cwiseAbs()).maxCoeff()) * std::abs(double(alpha));
  const double tol = 2.0 * double(k) * double(std::numeric_limits<T>::epsilon()) * scale;
  INFO("m " << m << ", n " << n << ", k " << k << ", orders " << AOrder << BOrder << (public_api ? ", public API" : ""));
  CHECK(max_abs_diff(c, ref) <= tol);
  CHECK(max_abs_diff(c, random<T>(m + 1, n + 4, 53)) > 0.0);  // it did add something
}

TEST_CASE("gemm_accumulate equals Eigen's product in every storage order", "[flow][perf]") {
  // Small, odd, and past Eigen's 128 KB stack limit for its packing buffers (98 x 512 x 512, double).
  for (const auto& [m, n, k] : {std::tuple<Index, Index, Index>{1, 1, 1}, {7, 3, 5}, {49, 49, 64}, {98, 512, 512},
                                {13, 300, 1100}}) {
    check_gemm<Eigen::RowMajor, Eigen::ColMajor>(m, n, k, 1.0);
    check_gemm<Eigen::RowMajor, Eigen::RowMajor>(m, n, k, 0.25);
    check_gemm<Eigen::ColMajor, Eigen::RowMajor>(m, n, k, -1.5);
    check_gemm<Eigen::ColMajor, Eigen::ColMajor>(m, n, k, 2.0);
    check_gemm<Eigen::RowMajor, Eigen::ColMajor, float>(m, n, k, 0.5f);
    // The path for Eigen versions whose internal interface is not the checked one.
    check_gemm<Eigen::RowMajor, Eigen::ColMajor>(m, n, k, 1.0, true);
    check_gemm<Eigen::ColMajor, Eigen::RowMajor, float>(m, n, k, -0.5f, true);
  }
  Matrix<double> c = Matrix<double>::Constant(2, 2, 3.0);
  const Matrix<double> a = Matrix<double>::Ones(2, 0), b = Matrix<double>::Ones(0, 2);
  fcm::detail::gemm_accumulate<Eigen::RowMajor, Eigen::RowMajor>(2, 2, 0, a.data(), 0, b.data(), 2, c.data(), 2, 1.0);
  CHECK(c == Matrix<double>::Constant(2, 2, 3.0));  // k = 0 adds nothing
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

  // Over the memo limit nothing is precomputed (weights are still packed) and the result is the same.
  // 3 samples x (2 blocks x 9 + 2 chunks) x 56 wide x 8 bytes = 26880 bytes per time.
  net.set_step_memo_limit(3 * 26880 - 1);
  auto capped = net.prepare(text, kTextPad);
  net.prepare_times(capped, times);
  CHECK(capped.step_mod.empty());
  CHECK(capped.packed->blocks.size() == 2);
  net.set_step_memo_limit(3 * 26880);
  net.prepare_times(capped, times);
  CHECK(capped.step_mod.size() == 3);
  net.set_step_memo_limit(0);
  net.prepare_times(capped, times);
  REQUIRE(capped.step_mod.empty());
  const Matrix<double> tp = Matrix<double>::Constant(3, 1, 0.25);
  Matrix<double> unmemo, memo;
  net.velocity(z, kPad, tp, capped, unmemo);
  net.velocity(z, kPad, tp, cond, memo);
  CHECK(max_abs_diff(unmemo, memo) <= 1e-12 * max_abs(memo));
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

TEST_CASE("pinned weights are shared by every condition and give the same samples", "[flow][perf]") {
  using Net = fcm::FlowTransformer<fcm::OrbitBlock<float>>;
  Net net(kernel_config());
  randomize<float>(net, 60);
  const Matrix<float> text = random<float>(kTextPad.rows(), 12, 61);
  const std::vector<float> times = {0.0f, 0.5f};
  auto c1 = net.prepare(text, kTextPad), c2 = net.prepare(text, kTextPad);
  net.prepare_times(c1, times);
  net.prepare_times(c2, times);
  CHECK(c1.packed != c2.packed);  // unpinned: each condition packs its own copy
  fcm::FlowMatchingConfig fc;
  fc.steps = 5;
  fcm::FlowMatching<fcm::Heun<float>> fm(fc);
  fcm::Rng r1(62), r2(62);
  const Matrix<float> unpinned = fm.sample(net, text, kTextPad, kPad, 32, r1);

  net.pin_weights();
  REQUIRE(net.weights_pinned());
  net.prepare_times(c1, times);
  net.prepare_times(c2, times);
  CHECK(c1.packed == c2.packed);  // one shared copy
  const Matrix<float> pinned = fm.sample(net, text, kTextPad, kPad, 32, r2);
  CHECK(max_abs_diff(pinned, unpinned) == 0.0);
  CHECK(max_abs(pinned) > 0.1);

  const Net copy = net;  // a copy has weights of its own to change: it is not pinned
  CHECK_FALSE(copy.weights_pinned());
  net.unpin_weights();
  CHECK_FALSE(net.weights_pinned());
  net.prepare_times(c1, times);
  CHECK(c1.packed != c2.packed);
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
  CHECK_THROWS_AS(fcm::ForkJoin(0), fcm::ConfigError);
}

// ---- no heap allocation in the solver loop -----------------------------------------------------------
// Counted with the test executable's counting malloc (tests/support/allocation_counter.hpp): every thread,
// Eigen and the standard library alike, from the end of step 1 to the end of the last step.
struct CountFromStepTwo {
  std::optional<fcm::test::CountAllocations>* counter;
  long* allocations;
  template <class S>
  void operator()(const S& s) const {
    if (s.step == 1) counter->emplace();
    if (s.step == s.steps) *allocations = (*counter)->count();
  }
};

template <class Generator, class Model, class T>
long allocations_after_step_one(Generator& gen, const Model& model, const Matrix<T>& text, const Padding& text_pad,
                                const Padding& pad, Index dim) {
  std::optional<fcm::test::CountAllocations> counter;
  long allocations = -1;
  fcm::Rng rng(31);
  const Matrix<T> z = gen.sample(model, text, text_pad, pad, dim, rng, CountFromStepTwo{&counter, &allocations});
  REQUIRE(allocations >= 0);  // the callback ran at the last step
  REQUIRE(z.allFinite());
  return allocations;
}

// The network without its Workspace overload: every evaluation makes its buffers afresh, as a model that
// forgot to reuse them would. The counter must see that.
template <class Net>
struct WithoutWorkspace {
  using T = typename Net::Scalar;
  const Net& net;
  auto prepare(const Matrix<T>& text, const Padding& text_pad) const { return net.prepare(text, text_pad); }
  template <class Cond>
  void velocity(const Matrix<T>& z, const Padding& pad, const Matrix<T>& t, const Cond& c, Matrix<T>& out) const {
    net.velocity(z, pad, t, c, out);
  }
};

TEST_CASE("the allocation counter sees Eigen, standard containers and worker threads", "[flow][alloc]") {
  if (!fcm::test::allocation_counting_available()) {
    WARN("SKIPPED: a sanitizer (ASan or TSan) owns malloc in this build, so allocations are not counted");
    return;
  }
  {
    fcm::test::CountAllocations count;
    Matrix<float> m(64, 64);
    m.setZero();
    CHECK(count.count() >= 1);
  }
  {
    fcm::test::CountAllocations count;
    std::vector<int> v(100, 1);
    CHECK(count.count() >= 1);
    CHECK(v[99] == 1);
  }
  {
    const fcm::ForkJoin par(2);
    par.split(2, [](Index, Index, int) {});  // the workers exist before counting starts
    std::atomic<double> sum{0.0};
    fcm::test::CountAllocations count;
    par.split(2, [&](Index b, Index, int) {
      if (b == 1) sum = Matrix<double>::Ones(50, 50).eval().sum();  // a temporary on the worker
    });
    CHECK(sum == 2500.0);
    CHECK(count.count() >= 1);
  }
  {
    fcm::test::CountAllocations count;
    const Matrix<float> a = Matrix<float>::Ones(8, 8);
    Matrix<float> b(8, 8);
    const long before = count.count();
    b.noalias() = a * a;  // into existing storage: nothing new
    CHECK(count.count() == before);
    CHECK(b(0, 0) == 8.0f);
  }
}

template <class Block>
void check_flow_loop_allocates_nothing(const fcm::FlowTransformerConfig& cfg, fcm::GemmKernel kernel) {
  using T = typename Block::Scalar;
  using Net = fcm::FlowTransformer<Block>;
  Net net(cfg);
  randomize<T>(net, 40);
  net.set_sampling_kernel(kernel);
  const Matrix<T> text = random<T>(kTextPad.rows(), cfg.text_dim, 41);
  const Padding one_pad(5, {4}), one_text_pad(3, {3});
  const Matrix<T> one_text = random<T>(one_text_pad.rows(), cfg.text_dim, 42);
  using Split = typename Net::Split;
  const std::vector<std::pair<int, Split>> runs = {
      {1, Split::Auto}, {2, Split::Samples}, {2, Split::Columns}, {3, Split::Auto}};
  // With the step memo (adaLN outputs precomputed for every time) and without it (limit 0: computed each step).
  for (std::size_t memo_limit : {net.step_memo_limit(), std::size_t(0)})
  for (const auto& [threads, split] : runs) {
    net.set_threads(threads, split);
    net.set_step_memo_limit(memo_limit);
    for (bool cfg_on : {true, false}) {
      fcm::FlowMatchingConfig fc;
      fc.steps = 4;
      fc.cfg = cfg_on;
      fcm::FlowMatching<fcm::Euler<T>> euler(fc);
      fcm::FlowMatching<fcm::Heun<T>> heun(fc);
      fcm::FlowMatching<fcm::RK4<T>> rk4(fc);
      INFO(fcm::kernel_name(kernel) << " kernel, threads " << threads << ", split " << static_cast<int>(split)
                                    << ", cfg " << cfg_on << ", memo limit " << memo_limit);
      CHECK(allocations_after_step_one(euler, net, text, kTextPad, kPad, cfg.latent_dim) == 0);
      CHECK(allocations_after_step_one(heun, net, text, kTextPad, kPad, cfg.latent_dim) == 0);
      CHECK(allocations_after_step_one(rk4, net, text, kTextPad, kPad, cfg.latent_dim) == 0);
      // One sample: with guidance, the paper's batch of 2 (split by sample on 2 threads).
      CHECK(allocations_after_step_one(euler, net, one_text, one_text_pad, one_pad, cfg.latent_dim) == 0);

      fcm::DiffusionConfig dc;
      dc.train_steps = 50;
      dc.steps = 4;
      dc.cfg = cfg_on;
      for (auto sampler : {fcm::DiffusionSampler::Ddpm, fcm::DiffusionSampler::Ddim}) {
        dc.sampler = sampler;
        fcm::Diffusion<T> diffusion(dc);
        CHECK(allocations_after_step_one(diffusion, net, text, kTextPad, kPad, cfg.latent_dim) == 0);
      }
    }
  }
  // The same loop around a network that allocates per evaluation is caught: the check can fail.
  net.set_threads(1);
  net.set_step_memo_limit(std::size_t(64) << 20);
  fcm::FlowMatching<fcm::Euler<T>> euler;
  CHECK(allocations_after_step_one(euler, WithoutWorkspace<Net>{net}, text, kTextPad, kPad, cfg.latent_dim) > 0);
}

TEST_CASE("the flow and diffusion sampling loops allocate nothing after the first step with Orbit blocks", "[flow][alloc]") {
  if (!fcm::test::allocation_counting_available()) {
    WARN("SKIPPED: a sanitizer (ASan or TSan) owns malloc in this build, so allocations are not counted");
    return;
  }
  for (const auto kernel : packed_kernels_here())  // every kernel this CPU runs, and Eigen's product
    check_flow_loop_allocates_nothing<fcm::OrbitBlock<float>>(kernel_config(), kernel);
  check_flow_loop_allocates_nothing<fcm::OrbitBlock<float>>(kernel_config(), fcm::GemmKernel::eigen);
  check_flow_loop_allocates_nothing<fcm::OrbitBlock<double>>(config(), fcm::GemmKernel::eigen);
}

TEST_CASE("the flow and diffusion sampling loops allocate nothing after the first step with Nova blocks", "[flow][alloc]") {
  if (!fcm::test::allocation_counting_available()) {
    WARN("SKIPPED: a sanitizer (ASan or TSan) owns malloc in this build, so allocations are not counted");
    return;
  }
  for (const auto kernel : packed_kernels_here())  // every kernel this CPU runs, and Eigen's product
    check_flow_loop_allocates_nothing<fcm::NovaBlock<float>>(kernel_config(), kernel);
  check_flow_loop_allocates_nothing<fcm::NovaBlock<float>>(kernel_config(), fcm::GemmKernel::eigen);
  check_flow_loop_allocates_nothing<fcm::NovaBlock<double>>(config(), fcm::GemmKernel::eigen);
}

}  // namespace
