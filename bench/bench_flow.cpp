// The flow head at the paper's size (15 blocks, d 512, 8 heads, MLP 2048, 49 latent frames, 32 text tokens,
// latent 256, text_dim 512): one velocity evaluation of the CFG batch (2 samples) and one full 40-step
// guided sample through FlowMatching, for both blocks, at 1 and 2 threads; plus the per-operation profile of
// one evaluation; every matrix kernel (Eigen's, AVX2, AVX-512, bf16) selectable by an argument. Run
// (docs/benchmarks.md, "Flow head"):
//   /tmp/fcm-bench-build/bench/fcm_bench_flow --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
#include "bench_common.hpp"

#include <fcm/core/cpu.hpp>
#include <fcm/flow/flow_matching.hpp>
#include <fcm/flow/solver.hpp>
#include <fcm/flow/transformer.hpp>

#include <string>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::bench::keep_freed_memory;
using fcm::bench::random_input;
using fcm::bench::set_flops;

namespace {

constexpr Index kFrames = 49, kTokens = 32, kSteps = 40;

fcm::FlowTransformerConfig paper_config() {
  fcm::FlowTransformerConfig cfg;  // defaults are the paper's: latent 256, d 512, depth 15, heads 8, mlp 4
  cfg.text_dim = 512;
  return cfg;
}

// Every parameter random (the zero-initialised adaLN / output layers would make the network trivial; the
// cost is the same, but the numbers stay honest about what runs).
template <class Model>
void randomize(Model& model) {
  fcm::Rng rng(7);
  model.visit_parameters([&](const std::string&, fcm::Parameter<float>& p) {
    for (Index i = 0; i < p.value.size(); ++i) p.value.data()[i] = static_cast<float>(0.05 * rng.normal());
  });
}

// The kernel argument of the benchmarks below: 0 the process's choice (gemm_kernel(): the CPU and FCM_ISA),
// 1 Eigen's product, 2 AVX2, 3 AVX-512, 4 AVX-512 BF16 (core/cpu.hpp). Returns false (and says why) when
// this CPU cannot run it.
bool select_kernel(benchmark::State& state, int arg, fcm::GemmKernel& kernel) {
  constexpr fcm::GemmKernel kKernels[] = {fcm::GemmKernel::eigen, fcm::GemmKernel::avx2, fcm::GemmKernel::avx512,
                                          fcm::GemmKernel::avx512_bf16};
  kernel = arg == 0 ? fcm::gemm_kernel() : kKernels[arg - 1];
  if (fcm::kernel_supported(kernel)) return true;
  state.SkipWithError((std::string("this CPU cannot run the ") + fcm::kernel_name(kernel) + " kernel").c_str());
  return false;
}

// Multiply-adds x 2 of one evaluation at batch `batch` (n latent rows and L text tokens per sample); the
// text side (prepare) is excluded, it runs once per sample.
template <class Block>
double velocity_flops(const fcm::FlowTransformerConfig& c, Index batch, Index n, Index L) {
  const double d = double(c.d_model), rows = double(batch * n), hidden = double(c.mlp_ratio * c.d_model);
  const bool orbit = std::is_same_v<Block, fcm::OrbitBlock<float>>;
  const double chunks = orbit ? 9 : 2;
  double f = 2 * rows * double(c.latent_dim) * d;               // input projection
  f += 2 * double(batch) * (d * 4 * d + 4 * d * d);             // time MLP
  double block = 2 * double(batch) * d * chunks * d;            // adaLN
  block += 2 * rows * d * d * 4 + 4 * double(batch) * n * n * d;  // self-attention: q k v out + scores, mix
  block += 2 * rows * d * d * 2 + 4 * double(batch) * n * L * d;  // cross-attention: q out (K/V cached)
  block += 2 * rows * d * hidden * 2;                            // MLP
  f += double(c.depth) * block;
  f += 2 * double(batch) * d * 2 * d + 2 * rows * d * double(c.latent_dim);  // final adaLN + projection
  return f;
}

template <class Block>
struct Setup {
  fcm::FlowTransformerConfig cfg = paper_config();
  fcm::FlowTransformer<Block> model{cfg};
  Padding pad = Padding::full(1, kFrames), text_pad = Padding::full(1, kTokens);
  Matrix<float> text = random_input(kTokens, 512, 3);
  // split: 0 auto (2 samples on 2 threads: by samples), 1 by samples, 2 by columns
  Setup(int threads, int split) {
    keep_freed_memory();
    randomize(model);
    using Split = typename fcm::FlowTransformer<Block>::Split;
    model.set_threads(threads, split == 1 ? Split::Samples : split == 2 ? Split::Columns : Split::Auto);
    state_label = std::to_string(threads) + (threads == 1 ? " thread" : " threads") +
                  (threads == 1 ? "" : split == 2 ? ", split by columns" : ", split by samples");
  }
  std::string state_label;
};

// One evaluation of the guided batch: 2 samples (conditional, unconditional), as the sampler runs it.
template <class Block>
void BM_FlowVelocity(benchmark::State& state) {
  fcm::GemmKernel kernel{};
  if (!select_kernel(state, static_cast<int>(state.range(2)), kernel)) return;
  Setup<Block> s(static_cast<int>(state.range(0)), static_cast<int>(state.range(1)));
  s.model.set_sampling_kernel(kernel);
  state.SetLabel(s.state_label + ", " + fcm::kernel_name(kernel));
  const Padding pad2 = Padding::full(2, kFrames), text_pad2 = Padding::full(2, kTokens);
  Matrix<float> text2 = Matrix<float>::Zero(2 * kTokens, 512);
  text2.topRows(kTokens) = s.text;
  auto cond = s.model.prepare(text2, text_pad2);
  const std::vector<float> times = {0.5f};
  s.model.prepare_times(cond, times);  // as FlowMatching does: adaLN outputs precomputed, weights packed
  const Matrix<float> z = random_input(2 * kFrames, s.cfg.latent_dim, 4);
  const Matrix<float> t = Matrix<float>::Constant(2, 1, 0.5f);
  typename fcm::FlowTransformer<Block>::Workspace ws;
  Matrix<float> out;
  for (auto _ : state) {
    s.model.velocity(z, pad2, t, cond, out, ws);
    benchmark::DoNotOptimize(out.data());
    benchmark::ClobberMemory();
  }
  set_flops(state, velocity_flops<Block>(s.cfg, 2, kFrames, kTokens));
}

// What a sample does once before its steps: the text side of the CFG batch (memory, every block's K/V) and
// prepare_times for 40 Euler steps (every adaLN output precomputed, the latent-side weights packed).
template <class Block>
void BM_FlowPrepare(benchmark::State& state) {
  Setup<Block> s(static_cast<int>(state.range(0)), 0);
  state.SetLabel(s.state_label);
  const Padding text_pad2 = Padding::full(2, kTokens);
  Matrix<float> text2 = Matrix<float>::Zero(2 * kTokens, 512);
  text2.topRows(kTokens) = s.text;
  std::vector<float> times;
  for (Index i = 0; i < kSteps; ++i) times.push_back(static_cast<float>(i) / static_cast<float>(kSteps));
  for (auto _ : state) {
    auto cond = s.model.prepare(text2, text_pad2);
    s.model.prepare_times(cond, times);
    benchmark::DoNotOptimize(cond.step_mod.data());
  }
}

// The whole guided 40-step sample as a user gets it: FlowMatching<Solver>::sample with cfg_scale 2. Args:
// threads, split, pinned (1: the weights are pinned, as fcm::Model does at load; 0: every sample packs its
// own copy, as a network still being trained does), kernel (select_kernel).
template <class Block, class Solver>
void BM_FlowSample(benchmark::State& state) {
  fcm::GemmKernel kernel{};
  if (!select_kernel(state, static_cast<int>(state.range(3)), kernel)) return;
  Setup<Block> s(static_cast<int>(state.range(0)), static_cast<int>(state.range(1)));
  s.model.set_sampling_kernel(kernel);
  if (state.range(2) != 0) s.model.pin_weights();
  state.SetLabel(s.state_label + (state.range(2) != 0 ? ", pinned, " : ", packing per sample, ") +
                 fcm::kernel_name(kernel));
  fcm::FlowMatchingConfig fc;
  fc.steps = kSteps;
  fc.cfg_scale = 2.0;
  fcm::FlowMatching<Solver> fm(fc);
  Matrix<float> z;
  for (auto _ : state) {
    fcm::Rng rng(11);
    z = fm.sample(s.model, s.text, s.text_pad, s.pad, s.cfg.latent_dim, rng);
    benchmark::DoNotOptimize(z.data());
  }
  set_flops(state, fm.evaluations() * velocity_flops<Block>(s.cfg, 2, kFrames, kTokens));
  if (kernel == fcm::GemmKernel::avx512_bf16) {  // what bf16 changes: the same sample (seed) in fp32, untimed
    s.model.set_precision(fcm::Precision::fp32);
    fcm::Rng rng(11);
    const Matrix<float> ref = fm.sample(s.model, s.text, s.text_pad, s.pad, s.cfg.latent_dim, rng);
    state.counters["latent_rel_diff"] = static_cast<double>((z - ref).cwiseAbs().maxCoeff() / ref.cwiseAbs().maxCoeff());
  }
}

// Per-operation profile of one Orbit block evaluation on the sampling path (the pieces OrbitBlock::infer
// runs, at the CFG batch of 2 x 49 rows), at 1 and 2 threads: where one velocity evaluation's time goes.
enum Op { kAdaLn, kNormModulate, kQkvProj, kSelfAttend, kOutProjGate, kCrossQProj, kCrossAttend, kFc1Gelu, kFc2Gate,
          kBlock, kNumOps };
const char* const kOpNames[] = {"adaln_per_step", "layernorm_modulate", "self_qkv_proj", "self_attend_heads",
                                "out_proj_gate", "cross_q_proj", "cross_attend_heads", "mlp_fc1_gelu",
                                "mlp_fc2_gate", "whole_block"};

void BM_FlowBlockOp(benchmark::State& state) {
  keep_freed_memory();
  const auto op = static_cast<Op>(state.range(0));
  const fcm::ForkJoin par(static_cast<int>(state.range(1)));
  state.SetLabel(kOpNames[op]);
  const Index d = 512, rows = 2 * kFrames, hidden = 2048;
  fcm::OrbitBlockConfig bc;
  bc.dim = d;
  bc.mlp_hidden = hidden;
  fcm::OrbitBlock<float> blk(bc);
  randomize(blk);
  const auto& cblk = blk;
  const Padding pad = Padding::full(2, kFrames), text_pad = Padding::full(2, kTokens);
  const Matrix<float> h0 = random_input(rows, d, 5), c = random_input(2, d, 6);
  const auto kv = blk.precompute_kv(random_input(2 * kTokens, d, 7), text_pad);
  const Matrix<float> mod = blk.modulation(c);
  const fcm::FlowBlockPacked<float> pk = blk.pack_weights();  // what the sampler uses (empty without AVX-512)
  fcm::FlowBlockWorkspace<float> ws;
  ws.reserve(rows, d, hidden, par.threads());
  ws.a = random_input(rows, d, 8);
  ws.q = random_input(rows, d, 9);
  ws.k = random_input(rows, d, 10);
  ws.v = random_input(rows, d, 11);
  ws.o = random_input(rows, d, 12);
  ws.hidden = random_input(rows, hidden, 13);
  Matrix<float> h = h0;
  const fcm::LayerNorm<float> norm(fcm::LayerNormConfig{d, false, 1e-6});
  const auto& sa = static_cast<const fcm::MultiHeadAttention<float>&>(blk.self_attn());
  const auto& ca = static_cast<const fcm::MultiHeadAttention<float>&>(blk.cross_attn());
  const auto& mlp = static_cast<const fcm::Mlp<float>&>(blk.mlp());
  const fcm::FlowBlockPass<float> pass{h, pad, mod, 0, kv, 0, ws, par, pk};  // add_gated_by_chunk(2): SA's gate
  double flops = 0;
  for (auto _ : state) {
    switch (op) {
      case kAdaLn: benchmark::DoNotOptimize(cblk.modulation(c).data()); break;
      case kNormModulate: fcm::detail::norm_modulate_rows(par, norm, h0, ws.a, kFrames, &mod, 0, 0, d); break;
      case kQkvProj:
        fcm::detail::split_columns(par, d, [&](Index c0, Index nc, int) {
          sa.q_proj().forward_columns(ws.a, pk.sa_q, ws.q, c0, nc);
          sa.k_proj().forward_columns(ws.a, pk.sa_k, ws.k, c0, nc);
          sa.v_proj().forward_columns(ws.a, pk.sa_v, ws.v, c0, nc);
        });
        break;
      case kSelfAttend: pass.attend(sa, ws.k, ws.v, pad, nullptr, 0); break;
      case kOutProjGate: pass.project_out(sa, pk.sa_out, pad, 0, pass.add_gated_by_chunk(2)); break;
      case kCrossQProj:
        fcm::detail::split_columns(par, d, [&](Index c0, Index nc, int) {
          ca.q_proj().forward_columns(ws.a, pk.ca_q, ws.q, c0, nc);
        });
        break;
      case kCrossAttend: pass.attend(ca, kv.k, kv.v, kv.kpad, nullptr, 0); break;
      case kFc1Gelu:
        fcm::detail::split_columns(par, hidden, [&](Index c0, Index nc, int) {
          mlp.fc1().forward_columns(ws.a, pk.fc1, ws.hidden, c0, nc);
          mlp.activation().forward_inplace(ws.hidden.middleCols(c0, nc));
        });
        break;
      case kFc2Gate:
        fcm::detail::split_columns(par, d, [&](Index c0, Index nc, int) {
          mlp.fc2().forward_columns(ws.hidden, pk.fc2, ws.u, c0, nc);
          pass.add_gated_by_chunk(2)(c0, nc);
        });
        break;
      case kBlock:
        h = h0;
        cblk.infer(h, pad, mod, 0, kv, ws, par, &pk);
        break;
      case kNumOps: break;
    }
    benchmark::ClobberMemory();
  }
  const double r = double(rows);
  switch (op) {
    case kAdaLn: flops = 2.0 * 2 * d * 9 * d; break;
    case kQkvProj: flops = 3 * 2.0 * r * d * d; break;
    case kSelfAttend: flops = 4.0 * 2 * kFrames * kFrames * d; break;
    case kOutProjGate: case kCrossQProj: flops = 2.0 * r * d * d; break;
    case kCrossAttend: flops = 4.0 * 2 * kFrames * kTokens * d; break;
    case kFc1Gelu: case kFc2Gate: flops = 2.0 * r * d * hidden; break;
    case kBlock:  // everything above but the adaLN, which infer() takes precomputed
      flops = 6 * 2.0 * r * d * d + 4.0 * 2 * kFrames * (kFrames + kTokens) * d + 2 * 2.0 * r * d * hidden;
      break;
    default: break;
  }
  if (flops > 0) set_flops(state, flops);
}
BENCHMARK(BM_FlowBlockOp)->ArgsProduct({benchmark::CreateDenseRange(0, kNumOps - 1, 1), {1, 2}})
    ->Unit(benchmark::kMicrosecond)->UseRealTime();

using Orbit = fcm::OrbitBlock<float>;
using Nova = fcm::NovaBlock<float>;

// Args: threads, split (0 auto = by samples here, 2 by columns), kernel (select_kernel: 0 the default, 1-4).
BENCHMARK_TEMPLATE(BM_FlowVelocity, Orbit)->ArgsProduct({{1, 2}, {0}, {0, 1, 2, 3, 4}})->Args({2, 2, 0})->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK_TEMPLATE(BM_FlowVelocity, Nova)->ArgsProduct({{1, 2}, {0}, {0, 1, 2, 3, 4}})->Args({2, 2, 0})->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK_TEMPLATE(BM_FlowPrepare, Orbit)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK_TEMPLATE(BM_FlowPrepare, Nova)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();
// Args: threads, split, pinned, kernel.
BENCHMARK_TEMPLATE(BM_FlowSample, Orbit, fcm::Euler<float>)->ArgsProduct({{1, 2}, {0}, {1}, {0, 1, 2, 3, 4}})->Args({2, 2, 1, 0})->Args({1, 0, 0, 0})->Args({2, 0, 0, 0})->Unit(benchmark::kMillisecond)->UseRealTime()->Iterations(1);
BENCHMARK_TEMPLATE(BM_FlowSample, Nova, fcm::Euler<float>)->ArgsProduct({{1, 2}, {0}, {1}, {0, 1, 2, 3, 4}})->Args({2, 2, 1, 0})->Args({1, 0, 0, 0})->Args({2, 0, 0, 0})->Unit(benchmark::kMillisecond)->UseRealTime()->Iterations(1);
BENCHMARK_TEMPLATE(BM_FlowSample, Orbit, fcm::Heun<float>)->Args({1, 0, 1, 0})->Args({2, 0, 1, 0})->Unit(benchmark::kMillisecond)->UseRealTime()->Iterations(1);
BENCHMARK_TEMPLATE(BM_FlowSample, Nova, fcm::Heun<float>)->Args({1, 0, 1, 0})->Args({2, 0, 1, 0})->Unit(benchmark::kMillisecond)->UseRealTime()->Iterations(1);

}  // namespace
