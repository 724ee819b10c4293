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

#include <fcm/core/cpu.hpp>
#include <fcm/core/parallel.hpp>
#include <fcm/repr/quantizer.hpp>
#include <fcm/repr/vae.hpp>
#include <fcm/train/autoencoder.hpp>
#include <fcm/train/trainer.hpp>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::bench::keep_freed_memory;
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

// ------------------------------------------------------------------------------------------------------------
// One paper-size stage-1 training step (issue 16, target 3(b)), what train::Trainer::train_step does minus
// fetching the batch and logging: zero_grad, Autoencoder<HybridRepr>::forward_backward with the stage-1
// KinematicLoss (rec + 0.5 FK), commit 0.01 and KL 1e-4 (and, with the argument 1, multi-view distillation at
// its peak weight 0.02), the global-norm check and clip at 1, the warmup-cosine lr, AdamW, then the EMA
// codebook step and (with distillation) the teacher's EMA step. The sizes are run::TrainConfig's defaults,
// the paper's where it gives them: d 256, 6 layers, 4 heads, MLP 1024, dropout 0.1, token 64 + latent 192,
// 1024 codes, scales {8, 4, 2, 1}. The paper gives no VAE batch size; data.batch_size's default 64 (MoMask's)
// is used, every sample a full 196-frame crop (HumanML3D's max_motion_length), so 12544 frames per step.
// bench/compare_vae_train_torch.py runs the same step in PyTorch in the same run.

namespace {

constexpr Index kStepBatch = 64;

// A synthetic normaliser (mean 0, std 0.1): denormalised features of a few cm / rad per frame, so the FK
// term's recovered joints stay in a plausible range. The cost of a step does not depend on the values.
fcm::motion::Normalizer synthetic_normalizer() {
  return fcm::motion::Normalizer(fcm::RowVector<double>::Zero(263), fcm::RowVector<double>::Constant(263, 0.1));
}

// Args: 1 with multi-view distillation (the step at the schedule's hold phase, lambda_dis = 0.02), 0 without;
// compute threads (set_compute_threads: the matrix products and attention).
void BM_VaeStage1Step(benchmark::State& state) {
  keep_freed_memory();
  fcm::set_compute_threads(static_cast<int>(state.range(1)));
  using R = fcm::HybridRepr<float>;
  namespace train = fcm::train;
  const bool with_distill = state.range(0) != 0;
  train::TrainConfig cfg;  // the paper's defaults (run/config.hpp)
  if (!with_distill) cfg.loss.distill = 0.0;
  train::Autoencoder<R> model(cfg.model);
  fcm::initialize<float>(model, 1);
  model.set_stage(1);
  std::unique_ptr<train::Distiller<float>> distill;
  if (with_distill) {  // as Trainer's constructor builds it
    auto& mu_head = model.representation().latent().mu_head();
    distill = std::make_unique<train::Distiller<float>>(model.encoder().config(), mu_head.config().out, cfg.distill,
                                                        cfg.loss.distill, cfg.optim.steps);
    fcm::initialize<float>(*distill, 3);
    distill->start_teacher_from(model.encoder(), mu_head);
  }
  train::TrainedModules<train::Autoencoder<R>, train::Distiller<float>> trained{model, distill.get()};
  const fcm::KinematicLoss<float> kin(cfg.loss.stage1, synthetic_normalizer());
  fcm::AdamW<float> adamw(fcm::AdamWConfig{cfg.optim.lr, cfg.optim.beta1, cfg.optim.beta2, cfg.optim.eps,
                                           cfg.optim.weight_decay});
  const fcm::WarmupCosineConfig schedule{cfg.optim.lr, cfg.optim.min_lr, cfg.optim.warmup_steps, cfg.optim.steps};
  const Padding pad = Padding::full(kStepBatch, kFrames);
  const Matrix<float> x = random_input(pad.rows(), 263, 11);  // normalised features ~ N(0, 1)
  // A step inside the distillation schedule's hold phase, so lambda_dis is at its peak and the views run.
  std::int64_t s = cfg.distill.warmup_steps;
  double last_loss = 0;
  auto step = [&] {
    fcm::Rng rng(1000 + static_cast<std::uint64_t>(s));
    fcm::zero_grad<float>(trained);
    train::Autoencoder<R>::Context ctx;
    const train::StepLosses l = model.forward_backward(x, pad, kin, cfg.loss, &rng, ctx, distill.get(), s);
    const double norm = fcm::grad_norm<float>(trained);
    if (!std::isfinite(l.total) || !std::isfinite(norm)) throw std::runtime_error("BM_VaeStage1Step: non-finite");
    fcm::clip_grad_norm_given<float>(trained, cfg.optim.clip, norm);
    adamw.set_lr(fcm::warmup_cosine_lr(schedule, s));
    adamw.step(trained);
    model.update_codebook(ctx, rng);
    if (distill) distill->update_teacher(model.encoder(), model.representation().latent().mu_head(), s);
    last_loss = l.total;
    ++s;
  };
  step();  // warm-up: the codebook is filled from the first batch, AdamW allocates its moments
  for (auto _ : state) step();
  state.SetItemsProcessed(state.iterations() * pad.valid_rows());
  state.counters["loss"] = last_loss;
  state.SetLabel(std::string(with_distill ? "with distillation, " : "without distillation, ") +
                 std::to_string(state.range(1)) + " compute thread(s), " + fcm::kernel_name(fcm::gemm_kernel()));
}
BENCHMARK(BM_VaeStage1Step)->ArgsProduct({{0, 1}, {1, 2}})->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace
