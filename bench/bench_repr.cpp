// Benchmarks of the motion VAE's encoder and decoder (include/fcm/repr/vae.hpp) and of the multi-scale
// quantiser (include/fcm/repr/quantizer.hpp) at paper-ish shapes:
// T = 196 frames (49 latent frames), 263 features, 6 layers, 4 heads, MLP 1024 (4*d at d 512), d 256 or 512,
// batch 4 with one padded sample. Reported per iteration, with frames/s (items) over the batch. Run:
//   fcm_bench_repr --benchmark_repetitions=3 --benchmark_report_aggregates_only=true
// The training forwards build a fresh Context per iteration (~20 MB at d 256): with glibc's default trimming
// that memory goes back to the OS on every free and is page-faulted in again, which on the 2-core VM tripled
// the forward time. MALLOC_TRIM_THRESHOLD_=4000000000 MALLOC_MMAP_THRESHOLD_=1000000000 removes that effect
// (a trainer can do the same with mallopt).
#include "bench_common.hpp"

#include <fcm/repr/quantizer.hpp>
#include <fcm/repr/vae.hpp>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::bench::random_input;

namespace {

constexpr Index kFrames = 196;
constexpr Index kBatch = 4;

Padding frames_padding() { return Padding(kFrames, {kFrames, kFrames, 150, 96}); }

fcm::MotionEncoderConfig encoder_config(Index d) {
  fcm::MotionEncoderConfig c;
  c.d_model = d;
  c.mlp_hidden = d == 512 ? 2048 : 1024;
  return c;
}

fcm::MotionDecoderConfig decoder_config(Index d) {
  fcm::MotionDecoderConfig c;
  c.d_model = d;
  c.mlp_hidden = d == 512 ? 2048 : 1024;
  return c;
}

void BM_EncoderForward(benchmark::State& state) {
  fcm::MotionEncoder<float> enc(encoder_config(state.range(0)));
  fcm::initialize<float>(enc, 1);
  const Padding pad = frames_padding();
  const Matrix<float> x = random_input(pad.rows(), 263);
  fcm::Rng rng(2);
  for (auto _ : state) {
    fcm::MotionEncoder<float>::Context ctx;  // a training forward: dropout on, context saved
    benchmark::DoNotOptimize(enc.forward(x, pad, &rng, &ctx).data());
  }
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
}
BENCHMARK(BM_EncoderForward)->Arg(256)->Arg(512)->Unit(benchmark::kMillisecond);

void BM_EncoderBackward(benchmark::State& state) {
  fcm::MotionEncoder<float> enc(encoder_config(state.range(0)));
  fcm::initialize<float>(enc, 1);
  const Padding pad = frames_padding();
  const Matrix<float> x = random_input(pad.rows(), 263);
  fcm::Rng rng(2);
  fcm::MotionEncoder<float>::Context ctx;
  const Matrix<float> h = enc.forward(x, pad, &rng, &ctx);
  const Matrix<float> dh = random_input(h.rows(), h.cols(), 3);
  for (auto _ : state) benchmark::DoNotOptimize(enc.backward(ctx, dh).data());
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
}
BENCHMARK(BM_EncoderBackward)->Arg(256)->Arg(512)->Unit(benchmark::kMillisecond);

void BM_DecoderForward(benchmark::State& state) {
  fcm::MotionDecoder<float> dec(decoder_config(state.range(0)));
  fcm::initialize<float>(dec, 1);
  const Padding pad = frames_padding();
  const Matrix<float> z = random_input(fcm::vae_latent_padding(pad).rows(), 256);
  fcm::Rng rng(2);
  for (auto _ : state) {
    fcm::MotionDecoder<float>::Context ctx;
    benchmark::DoNotOptimize(dec.forward(z, pad, &rng, &ctx).data());
  }
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
}
BENCHMARK(BM_DecoderForward)->Arg(256)->Arg(512)->Unit(benchmark::kMillisecond);

void BM_DecoderBackward(benchmark::State& state) {
  fcm::MotionDecoder<float> dec(decoder_config(state.range(0)));
  fcm::initialize<float>(dec, 1);
  const Padding pad = frames_padding();
  const Matrix<float> z = random_input(fcm::vae_latent_padding(pad).rows(), 256);
  fcm::Rng rng(2);
  fcm::MotionDecoder<float>::Context ctx;
  const Matrix<float> y = dec.forward(z, pad, &rng, &ctx);
  const Matrix<float> dy = random_input(y.rows(), y.cols(), 3);
  for (auto _ : state) benchmark::DoNotOptimize(dec.backward(ctx, dy).data());
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
}
BENCHMARK(BM_DecoderBackward)->Arg(256)->Arg(512)->Unit(benchmark::kMillisecond);

// Inference (no Rng, no context), what decoding a generated latent costs.
void BM_DecoderInference(benchmark::State& state) {
  fcm::MotionDecoder<float> dec(decoder_config(state.range(0)));
  fcm::initialize<float>(dec, 1);
  const Padding pad = frames_padding();
  const Matrix<float> z = random_input(fcm::vae_latent_padding(pad).rows(), 256);
  for (auto _ : state) benchmark::DoNotOptimize(dec.forward(z, pad).data());
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
}
BENCHMARK(BM_DecoderInference)->Arg(256)->Arg(512)->Unit(benchmark::kMillisecond);

}  // namespace

namespace {

// The token branch at the paper's shapes: 49 latent frames per sample, batch 4 (two padded), 64-d codes, 1024
// codes, scales {8, 4, 2, 1}. The nearest-code search is one [rows, 64] x [64, 1024] product per scale.
Padding latent_padding() { return Padding(49, {49, 49, 37, 24}); }

fcm::MultiScaleRvq<float> trained_looking_quantizer() {
  fcm::MultiScaleRvq<float> q;
  q.set_codebook(random_input(1024, 64, 5));
  return q;
}

double search_flops(const Padding& pad) {
  double rows = 0;
  for (Index s : {8, 4, 2, 1})
    for (Index b = 0; b < pad.batch; ++b) rows += static_cast<double>(std::max<Index>(1, pad.length(b) / s));
  return 2.0 * rows * 64 * 1024;
}

void BM_QuantizerForward(benchmark::State& state) {
  const auto q = trained_looking_quantizer();
  const Padding pad = latent_padding();
  const Matrix<float> z = random_input(pad.rows(), 64, 6);
  for (auto _ : state) {
    fcm::MultiScaleRvq<float>::Context ctx;
    benchmark::DoNotOptimize(q.forward(z, pad, nullptr, &ctx).z_q.data());
  }
  fcm::bench::set_flops(state, search_flops(pad));
}
BENCHMARK(BM_QuantizerForward)->Unit(benchmark::kMicrosecond);

void BM_QuantizerBackward(benchmark::State& state) {
  const auto q = trained_looking_quantizer();
  const Padding pad = latent_padding();
  fcm::MultiScaleRvq<float>::Context ctx;
  const Matrix<float> zq = q.forward(random_input(pad.rows(), 64, 6), pad, nullptr, &ctx).z_q;
  const Matrix<float> dz = random_input(zq.rows(), zq.cols(), 7);
  for (auto _ : state) benchmark::DoNotOptimize(q.backward(ctx, dz, 0.01).data());
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
}
BENCHMARK(BM_QuantizerBackward)->Unit(benchmark::kMicrosecond);

void BM_QuantizerCodebookUpdate(benchmark::State& state) {
  auto q = trained_looking_quantizer();
  const Padding pad = latent_padding();
  fcm::MultiScaleRvq<float>::Context ctx;
  q.forward(random_input(pad.rows(), 64, 6), pad, nullptr, &ctx);
  fcm::Rng rng(8);
  for (auto _ : state) benchmark::DoNotOptimize(q.update_codebook(ctx, rng).reset_codes);
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
}
BENCHMARK(BM_QuantizerCodebookUpdate)->Unit(benchmark::kMicrosecond);

}  // namespace
