// Micro-benchmarks of every layer at the paper's shapes (49 or 196 rows = latent frames, width 512,
// 8 heads, MLP 2048), with the raw Eigen GEMM of the same shapes as the baseline. Run:
//   build-native/bench/fcm_bench --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
#include "bench_common.hpp"

#include <fcm/nn.hpp>

#include <string>

using fcm::Index;
using fcm::Matrix;
using fcm::bench::random_input;
using fcm::bench::set_flops;

namespace {

constexpr Index kWidth = 512;
constexpr Index kHidden = 2048;

// Baseline: the GEMM a Linear layer performs, y = x W^T, as a bare Eigen product.
void BM_Gemm_xWt(benchmark::State& state) {
  const Index rows = state.range(0), in = state.range(1), out = state.range(2);
  const Matrix<float> x = random_input(rows, in), w = random_input(out, in, 2);
  Matrix<float> y(rows, out);
  for (auto _ : state) {
    y.noalias() = x * w.transpose();
    benchmark::DoNotOptimize(y.data());
    benchmark::ClobberMemory();
  }
  set_flops(state, 2.0 * rows * in * out);
}
BENCHMARK(BM_Gemm_xWt)->Args({49, kWidth, kWidth})->Args({196, kWidth, kWidth})->Args({49, kWidth, kHidden})
    ->Args({196, kWidth, kHidden})->Args({196, kHidden, kWidth});

// The packed kernels of the sampling path (core/packed_gemm.hpp) at the flow head's shapes (the CFG batch:
// 98 rows), through Linear::forward_columns as the head calls them. Args: rows, in, out, kernel (0 Eigen's
// product through the same call, 1 AVX2, 2 AVX-512, 3 AVX-512 BF16).
void BM_PackedGemm(benchmark::State& state) {
  const Index rows = state.range(0), in = state.range(1), out = state.range(2);
  constexpr fcm::GemmKernel kKernels[] = {fcm::GemmKernel::eigen, fcm::GemmKernel::avx2, fcm::GemmKernel::avx512,
                                          fcm::GemmKernel::avx512_bf16};
  const fcm::GemmKernel kernel = kKernels[state.range(3)];
  if (!fcm::kernel_supported(kernel)) {
    state.SkipWithError((std::string("this CPU cannot run the ") + fcm::kernel_name(kernel) + " kernel").c_str());
    return;
  }
  fcm::Linear<float> lin(in, out);
  fcm::initialize<float>(lin, 1);
  const auto packed = lin.pack(kernel);
  const Matrix<float> x = random_input(rows, in);
  Matrix<float> y(rows, out);
  for (auto _ : state) {
    lin.forward_columns(x, packed, y, 0, out);
    benchmark::DoNotOptimize(y.data());
    benchmark::ClobberMemory();
  }
  state.SetLabel(fcm::kernel_name(kernel));
  set_flops(state, 2.0 * rows * in * out);
}
BENCHMARK(BM_PackedGemm)->ArgsProduct({{98}, {kWidth}, {kWidth, kHidden}, {0, 1, 2, 3}})
    ->ArgsProduct({{98}, {kHidden}, {kWidth}, {0, 1, 2, 3}});

void BM_LinearForward(benchmark::State& state) {
  const Index rows = state.range(0), in = state.range(1), out = state.range(2);
  fcm::Linear<float> lin(in, out);
  fcm::initialize<float>(lin, 1);
  const Matrix<float> x = random_input(rows, in);
  for (auto _ : state) benchmark::DoNotOptimize(lin.forward(x).data());
  set_flops(state, 2.0 * rows * in * out);
}
BENCHMARK(BM_LinearForward)->Args({49, kWidth, kWidth})->Args({196, kWidth, kWidth})->Args({196, kWidth, kHidden});

void BM_LinearBackward(benchmark::State& state) {
  const Index rows = state.range(0), in = state.range(1), out = state.range(2);
  fcm::Linear<float> lin(in, out);
  fcm::initialize<float>(lin, 1);
  fcm::Linear<float>::Context ctx;
  lin.forward(random_input(rows, in), &ctx);
  const Matrix<float> dy = random_input(rows, out, 3);
  for (auto _ : state) benchmark::DoNotOptimize(lin.backward(ctx, dy).data());
  set_flops(state, 4.0 * rows * in * out);  // dW and dx
}
BENCHMARK(BM_LinearBackward)->Args({49, kWidth, kWidth})->Args({196, kWidth, kWidth});

void BM_MlpForward(benchmark::State& state) {
  const Index rows = state.range(0);
  fcm::Mlp<float> mlp(fcm::MlpConfig{kWidth, kHidden, kWidth});
  fcm::initialize<float>(mlp, 1);
  const Matrix<float> x = random_input(rows, kWidth);
  for (auto _ : state) benchmark::DoNotOptimize(mlp.forward(x).data());
  set_flops(state, 2.0 * 2.0 * rows * kWidth * kHidden);
}
BENCHMARK(BM_MlpForward)->Arg(49)->Arg(196);

void BM_MlpBackward(benchmark::State& state) {
  const Index rows = state.range(0);
  fcm::Mlp<float> mlp(fcm::MlpConfig{kWidth, kHidden, kWidth});
  fcm::initialize<float>(mlp, 1);
  fcm::Mlp<float>::Context ctx;
  mlp.forward(random_input(rows, kWidth), &ctx);
  const Matrix<float> dy = random_input(rows, kWidth, 3);
  for (auto _ : state) benchmark::DoNotOptimize(mlp.backward(ctx, dy).data());
  set_flops(state, 2.0 * 4.0 * rows * kWidth * kHidden);
}
BENCHMARK(BM_MlpBackward)->Arg(49)->Arg(196);

template <class Layer>
void unary_forward(benchmark::State& state, Layer layer, Index cols) {
  const Matrix<float> x = random_input(state.range(0), cols);
  for (auto _ : state) benchmark::DoNotOptimize(layer.forward(x).data());
  state.SetItemsProcessed(state.iterations() * x.size());
}
template <class Layer>
void unary_backward(benchmark::State& state, Layer layer, Index cols) {
  typename Layer::Context ctx;
  layer.forward(random_input(state.range(0), cols), &ctx);
  const Matrix<float> dy = random_input(state.range(0), cols, 3);
  for (auto _ : state) benchmark::DoNotOptimize(layer.backward(ctx, dy).data());
  state.SetItemsProcessed(state.iterations() * dy.size());
}

void BM_LayerNormForward(benchmark::State& s) { unary_forward(s, fcm::LayerNorm<float>(kWidth), kWidth); }
void BM_LayerNormBackward(benchmark::State& s) { unary_backward(s, fcm::LayerNorm<float>(kWidth), kWidth); }
void BM_RmsNormForward(benchmark::State& s) { unary_forward(s, fcm::RmsNorm<float>(kWidth), kWidth); }
void BM_RmsNormBackward(benchmark::State& s) { unary_backward(s, fcm::RmsNorm<float>(kWidth), kWidth); }
void BM_GeluTanhForward(benchmark::State& s) { unary_forward(s, fcm::Gelu<float>(fcm::GeluForm::Tanh), kHidden); }
void BM_GeluErfForward(benchmark::State& s) { unary_forward(s, fcm::Gelu<float>(fcm::GeluForm::Erf), kHidden); }
void BM_GeluTanhBackward(benchmark::State& s) { unary_backward(s, fcm::Gelu<float>(fcm::GeluForm::Tanh), kHidden); }
void BM_SiluForward(benchmark::State& s) { unary_forward(s, fcm::Silu<float>(), kWidth); }
void BM_SiluBackward(benchmark::State& s) { unary_backward(s, fcm::Silu<float>(), kWidth); }
BENCHMARK(BM_LayerNormForward)->Arg(49)->Arg(196);
BENCHMARK(BM_LayerNormBackward)->Arg(49)->Arg(196);
BENCHMARK(BM_RmsNormForward)->Arg(49)->Arg(196);
BENCHMARK(BM_RmsNormBackward)->Arg(49)->Arg(196);
BENCHMARK(BM_GeluTanhForward)->Arg(49)->Arg(196);
BENCHMARK(BM_GeluErfForward)->Arg(49)->Arg(196);
BENCHMARK(BM_GeluTanhBackward)->Arg(49)->Arg(196);
BENCHMARK(BM_SiluForward)->Arg(49)->Arg(196);
BENCHMARK(BM_SiluBackward)->Arg(49)->Arg(196);

void BM_DropoutTrain(benchmark::State& state) {
  fcm::Dropout<float> d(0.1);
  const Matrix<float> x = random_input(state.range(0), kWidth);
  fcm::Rng rng(1);
  for (auto _ : state) benchmark::DoNotOptimize(d.forward(x, rng).data());
  state.SetItemsProcessed(state.iterations() * x.size());
}
BENCHMARK(BM_DropoutTrain)->Arg(49)->Arg(196);

}  // namespace

namespace {

// The encoder's temporal downsampling: Conv1d(512 -> 512, k=4, stride 2, pad 1) over 196 frames (MoMask's).
void BM_Conv1dForward(benchmark::State& state) {
  const Index batch = 1, time = state.range(0), k = 4;
  fcm::Conv1d<float> conv(fcm::Conv1dConfig{kWidth, kWidth, k, 2, 1, 1});
  fcm::initialize<float>(conv, 1);
  const Matrix<float> x = random_input(batch * time, kWidth);
  for (auto _ : state) benchmark::DoNotOptimize(conv.forward(x, batch, time).data());
  set_flops(state, 2.0 * batch * conv.output_length(time) * kWidth * kWidth * k);
}
BENCHMARK(BM_Conv1dForward)->Arg(196);

void BM_Conv1dBackward(benchmark::State& state) {
  const Index batch = 1, time = state.range(0), k = 4;
  fcm::Conv1d<float> conv(fcm::Conv1dConfig{kWidth, kWidth, k, 2, 1, 1});
  fcm::initialize<float>(conv, 1);
  fcm::Conv1d<float>::Context ctx;
  const Matrix<float> y = conv.forward(random_input(batch * time, kWidth), batch, time, &ctx);
  const Matrix<float> dy = random_input(y.rows(), y.cols(), 3);
  for (auto _ : state) benchmark::DoNotOptimize(conv.backward(ctx, dy).data());
  set_flops(state, 4.0 * batch * conv.output_length(time) * kWidth * kWidth * k);
}
BENCHMARK(BM_Conv1dBackward)->Arg(196);

// Multi-scale quantisation resamples the 49-frame latent (64 channels) to 49/8 and back.
void BM_ResampleAreaDown(benchmark::State& state) {
  fcm::TimeResample<float> r(fcm::ResampleMode::Area, 49, state.range(0));
  const Matrix<float> x = random_input(49, 64);
  for (auto _ : state) benchmark::DoNotOptimize(r.forward(x, 1).data());
  state.SetItemsProcessed(state.iterations() * x.size());
}
BENCHMARK(BM_ResampleAreaDown)->Arg(7)->Arg(13)->Arg(25);

void BM_ResampleLinearUp(benchmark::State& state) {
  fcm::TimeResample<float> r(fcm::ResampleMode::Linear, state.range(0), 49);
  const Matrix<float> x = random_input(state.range(0), 64);
  for (auto _ : state) benchmark::DoNotOptimize(r.forward(x, 1).data());
  state.SetItemsProcessed(state.iterations() * 49 * 64);
}
BENCHMARK(BM_ResampleLinearUp)->Arg(7)->Arg(13)->Arg(25);

void BM_PositionalEmbedding(benchmark::State& state) {
  fcm::LearnedPositionalEmbedding<float> pos(1024, kWidth);
  fcm::initialize<float>(pos, 1);
  const Matrix<float> x = random_input(state.range(0), kWidth);
  for (auto _ : state) benchmark::DoNotOptimize(pos.forward(x, 1, state.range(0)).data());
  state.SetItemsProcessed(state.iterations() * x.size());
}
BENCHMARK(BM_PositionalEmbedding)->Arg(49)->Arg(196);

void BM_TimestepFeatures(benchmark::State& state) {
  fcm::TimestepFeatures<float> tf(fcm::TimestepFeaturesConfig{kWidth});
  const Matrix<float> t = Matrix<float>::Constant(state.range(0), 1, 0.37f);
  for (auto _ : state) benchmark::DoNotOptimize(tf.forward(t).data());
  state.SetItemsProcessed(state.iterations() * state.range(0) * kWidth);
}
BENCHMARK(BM_TimestepFeatures)->Arg(1)->Arg(32);

void BM_EmbeddingLookup(benchmark::State& state) {
  fcm::Embedding<float> emb(4096, kWidth);
  fcm::initialize<float>(emb, 1);
  std::vector<Index> ids(static_cast<size_t>(state.range(0)));
  for (size_t i = 0; i < ids.size(); ++i) ids[i] = static_cast<Index>((i * 2654435761u) % 4096);
  for (auto _ : state) benchmark::DoNotOptimize(emb.forward(ids).data());
  state.SetItemsProcessed(state.iterations() * state.range(0) * kWidth);
}
BENCHMARK(BM_EmbeddingLookup)->Arg(32)->Arg(77);

}  // namespace

namespace {

constexpr Index kHeads = 8;
constexpr Index kTextTokens = 32;  // a typical caption in T5 tokens

double attention_flops(Index rows_q, Index rows_k, bool project_kv) {
  const double d = kWidth;
  double f = 2.0 * 2.0 * rows_q * d * d;                  // q and out projections
  if (project_kv) f += 2.0 * 2.0 * rows_k * d * d;        // k and v projections
  return f + 2.0 * 2.0 * rows_q * rows_k * d;             // scores and probabilities x values
}

fcm::MultiHeadAttention<float> make_attention(bool qk_norm) {
  fcm::MultiHeadAttention<float> a(fcm::AttentionConfig{kWidth, kHeads, 0, qk_norm});
  fcm::initialize<float>(a, 1);
  return a;
}

void BM_SelfAttentionForward(benchmark::State& state) {
  const Index rows = state.range(0);
  const auto attn = make_attention(state.range(1) != 0);
  const Matrix<float> x = random_input(rows, kWidth);
  const fcm::Padding pad = fcm::Padding::full(1, rows);
  for (auto _ : state) benchmark::DoNotOptimize(attn.forward_self(x, pad).data());
  set_flops(state, attention_flops(rows, rows, true));
}
BENCHMARK(BM_SelfAttentionForward)->Args({49, 0})->Args({49, 1})->Args({196, 1});

void BM_SelfAttentionBackward(benchmark::State& state) {
  const Index rows = state.range(0);
  auto attn = make_attention(true);
  const fcm::Padding pad = fcm::Padding::full(1, rows);
  fcm::MultiHeadAttention<float>::Context ctx;
  attn.forward_self(random_input(rows, kWidth), pad, &ctx);
  const Matrix<float> dy = random_input(rows, kWidth, 3);
  for (auto _ : state) benchmark::DoNotOptimize(attn.backward(ctx, dy).dx.data());
  set_flops(state, 2.0 * attention_flops(rows, rows, true));
}
BENCHMARK(BM_SelfAttentionBackward)->Arg(49)->Arg(196);

// Cross-attention to the text memory, recomputing K/V every call ...
void BM_CrossAttentionForward(benchmark::State& state) {
  const Index rows = state.range(0);
  const auto attn = make_attention(true);
  const Matrix<float> x = random_input(rows, kWidth), memory = random_input(kTextTokens, kWidth, 2);
  const fcm::Padding qpad = fcm::Padding::full(1, rows), kpad = fcm::Padding::full(1, kTextTokens);
  for (auto _ : state) benchmark::DoNotOptimize(attn.forward(x, qpad, memory, kpad).data());
  set_flops(state, attention_flops(rows, kTextTokens, true));
}
BENCHMARK(BM_CrossAttentionForward)->Arg(49)->Arg(196);

// ... and with K/V cached once per sample, as every ODE step after the first runs it.
void BM_CrossAttentionCached(benchmark::State& state) {
  const Index rows = state.range(0);
  const auto attn = make_attention(true);
  const Matrix<float> x = random_input(rows, kWidth);
  const auto cache = attn.precompute_kv(random_input(kTextTokens, kWidth, 2), fcm::Padding::full(1, kTextTokens));
  const fcm::Padding qpad = fcm::Padding::full(1, rows);
  for (auto _ : state) benchmark::DoNotOptimize(attn.forward_cached(x, qpad, cache).data());
  set_flops(state, attention_flops(rows, kTextTokens, false));
}
BENCHMARK(BM_CrossAttentionCached)->Arg(49)->Arg(196);

// adaLN: SiLU -> Linear(512 -> 6*512) on one condition vector per sample, then modulate 49 rows.
void BM_AdaLnModulation(benchmark::State& state) {
  const Index batch = state.range(0);
  fcm::AdaLnModulation<float> mod(fcm::AdaLnModulationConfig{kWidth, kWidth, 6});
  for (auto& [n, p] : fcm::named_parameters<float>(mod)) p->value = random_input(p->value.rows(), p->value.cols());
  const Matrix<float> c = random_input(batch, kWidth);
  for (auto _ : state) benchmark::DoNotOptimize(mod.forward(c).data());
  set_flops(state, 2.0 * batch * kWidth * 6 * kWidth);
}
BENCHMARK(BM_AdaLnModulation)->Arg(1)->Arg(32);

void BM_Modulate(benchmark::State& state) {
  const Index rows = state.range(0);
  const Matrix<float> x = random_input(rows, kWidth), shift = random_input(1, kWidth, 2),
                      scale = random_input(1, kWidth, 3);
  for (auto _ : state) benchmark::DoNotOptimize(fcm::modulate(x, shift, scale, rows).data());
  state.SetItemsProcessed(state.iterations() * x.size());
}
BENCHMARK(BM_Modulate)->Arg(49)->Arg(196);

}  // namespace
