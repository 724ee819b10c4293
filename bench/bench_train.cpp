// One training step of the flow head at the paper's size (15 blocks, d 512, 8 heads, MLP 2048, latent 256,
// text_dim 512) on a batch of 64 samples of 49 latent frames and 32 text tokens: the flow-matching pair,
// forward with dropout, masked MSE, backward, AdamW. This is FlowTrainer::forward_backward without the text
// encoder (the paper's is a frozen T5; here the text features are an input) and without the data pipeline.
// Args: compute threads (set_compute_threads: the products and attention). The products' kernel is the process's choice (FCM_ISA=scalar
// gives Eigen's product, the path of every build before the packed training products). Run
// (docs/benchmarks.md, "Training steps"):
//   fcm_bench_train --benchmark_repetitions=3 --benchmark_report_aggregates_only=true
// and against PyTorch in the same run: bench/compare_flow_train_torch.py.
#include "bench_common.hpp"

#include <fcm/core/cpu.hpp>
#include <fcm/core/matmul.hpp>
#include <fcm/flow/flow_matching.hpp>
#include <fcm/flow/solver.hpp>
#include <fcm/flow/transformer.hpp>
#include <fcm/optim/adamw.hpp>

#include <string>
#include <type_traits>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::bench::keep_freed_memory;
using fcm::bench::random_input;
using fcm::bench::set_flops;

namespace {

constexpr Index kBatch = 64, kFrames = 49, kTokens = 32;

// Multiply-adds x 2 of the step's products: forward, and backward's two products per product (dx and dW).
// Attention's per-head products count too; elementwise work does not.
template <class Block>
double step_flops(const fcm::FlowTransformerConfig& c) {
  const double d = double(c.d_model), rows = double(kBatch * kFrames), text_rows = double(kBatch * kTokens);
  const double hidden = double(c.mlp_ratio * c.d_model), chunks = std::is_same_v<Block, fcm::OrbitBlock<float>> ? 9 : 2;
  double f = 2 * rows * double(c.latent_dim) * d * 2;                                // input + final projection
  f += 2 * double(kBatch) * (d * 4 * d + 4 * d * d + d * 2 * d);                     // time MLP, final adaLN
  f += 2 * text_rows * double(c.text_dim) * d + 2 * double(kBatch) * 2 * d * d;        // text projection, pooled MLP
  double block = 2 * double(kBatch) * d * chunks * d;                                // adaLN
  block += 2 * rows * d * d * 4 + 4 * double(kBatch) * kFrames * kFrames * d;        // self-attention
  block += 2 * rows * d * d * 2 + 2 * text_rows * d * d * 2 + 4 * double(kBatch) * kFrames * kTokens * d;  // cross
  block += 2 * rows * d * hidden * 2;                                                // MLP
  f += double(c.depth) * block;
  return 3 * f;  // backward: twice the forward's products
}

template <class Block>
void BM_FlowTrainStep(benchmark::State& state) {
  keep_freed_memory();
  fcm::set_compute_threads(static_cast<int>(state.range(0)));
  fcm::FlowTransformerConfig cfg;  // the paper's: latent 256, d 512, depth 15, heads 8, MLP 4x, dropout 0.1
  cfg.text_dim = 512;
  fcm::FlowTransformer<Block> net(cfg);
  {
    fcm::Rng rng(7);  // every weight random: zero-initialised gates would skip no work, but say what runs
    net.visit_parameters([&](const std::string&, fcm::Parameter<float>& p) {
      for (Index i = 0; i < p.value.size(); ++i) p.value.data()[i] = static_cast<float>(0.05 * rng.normal());
    });
  }
  fcm::AdamWConfig oc;
  oc.lr = 1e-4;
  fcm::AdamW<float> adamw(oc);
  fcm::FlowMatching<fcm::Euler<float>> gen{fcm::FlowMatchingConfig{}};
  const Padding pad = Padding::full(kBatch, kFrames), text_pad = Padding::full(kBatch, kTokens);
  const Matrix<float> z1 = random_input(kBatch * kFrames, cfg.latent_dim, 3);
  const Matrix<float> text = random_input(kBatch * kTokens, cfg.text_dim, 4);
  fcm::Rng rng(11);
  state.SetLabel(std::to_string(state.range(0)) + " compute thread(s), " + fcm::kernel_name(fcm::gemm_kernel()));
  auto step = [&] {
    fcm::zero_grad<float>(net);
    const fcm::TrainingPair<float> pair = gen.training_pair(z1, pad, text, text_pad, rng);
    typename fcm::FlowTransformer<Block>::Context ctx;
    const Matrix<float> v = net.forward(pair.input, pad, pair.t, pair.text, text_pad, &rng, &ctx);
    const fcm::Loss<float> l = gen.loss(v, pair, pad);
    benchmark::DoNotOptimize(net.backward(ctx, l.grad).dtext.data());
    adamw.step(net);
    benchmark::ClobberMemory();
  };
  step();  // untimed, as torch's side warms up: the first step faults the heap in and creates AdamW's state
  for (auto _ : state) step();
  set_flops(state, step_flops<Block>(cfg));
  state.SetItemsProcessed(state.iterations() * kBatch);
}

BENCHMARK_TEMPLATE(BM_FlowTrainStep, fcm::OrbitBlock<float>)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK_TEMPLATE(BM_FlowTrainStep, fcm::NovaBlock<float>)->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace
