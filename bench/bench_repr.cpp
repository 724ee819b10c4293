// Benchmarks of the motion VAE's encoder and decoder (include/fcm/repr/vae.hpp) at paper-ish shapes:
// T = 196 frames (49 latent frames), 263 features, 6 layers, 4 heads, MLP 1024 (4*d at d 512), d 256 or 512,
// batch 4 with one padded sample. Reported per iteration, with frames/s (items) over the batch. Run:
//   fcm_bench_repr --benchmark_repetitions=3 --benchmark_report_aggregates_only=true
// The training forwards build a fresh Context per iteration (~20 MB at d 256): with glibc's default trimming
// that memory goes back to the OS on every free and is page-faulted in again, which on the 2-core VM tripled
// the forward time. MALLOC_TRIM_THRESHOLD_=4000000000 MALLOC_MMAP_THRESHOLD_=1000000000 removes that effect
// (a trainer can do the same with mallopt).
#include "bench_common.hpp"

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
