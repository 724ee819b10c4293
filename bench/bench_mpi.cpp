// The collectives of data-parallel training (fcm/train/data_parallel.hpp, fcm/train/mpi.hpp) between the ranks
// of an mpirun, at message sizes from 8 bytes to the paper-size stages' gradients, for the alpha-beta model of
// docs/distributed.md (alpha: the latency of a tiny message; beta: seconds per byte of a large one), and the
// gradient sizes themselves (trainable parameters of each stage at the paper's sizes, as counters).
//   mpirun -np 2 build/bench/fcm_bench_mpi --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
// Every rank runs every benchmark for a fixed number of iterations (collectives must match); rank 0 reports.
#include <fcm/flow/blocks.hpp>
#include <fcm/flow/transformer.hpp>
#include <fcm/train/mpi.hpp>
#include <fcm/train/trainer.hpp>

#include <benchmark/benchmark.h>

#include <cstddef>
#include <vector>

namespace {

fcm::train::MpiCommunicator* comm = nullptr;

// Ordered reduction's exchange: every rank's bucket gathered (what TrainLoop's Ordered mode sends).
void BM_Allgather(benchmark::State& state) {
  const auto bytes = static_cast<std::size_t>(state.range(0));
  std::vector<char> in(bytes, 1), out(bytes * static_cast<std::size_t>(comm->size()));
  for (auto _ : state) {
    comm->allgather(in.data(), bytes, out.data());
    benchmark::DoNotOptimize(out.data());
  }
  state.SetBytesProcessed(static_cast<std::int64_t>(state.iterations()) * static_cast<std::int64_t>(bytes));
  state.counters["ranks"] = comm->size();
}

// Allreduce reduction's exchange: MPI_Allreduce of float gradients.
void BM_AllreduceFloat(benchmark::State& state) {
  const auto bytes = static_cast<std::size_t>(state.range(0));
  std::vector<float> data(bytes / sizeof(float), 1.0f);
  for (auto _ : state) {
    comm->allreduce_sum(data.data(), data.size());
    benchmark::DoNotOptimize(data.data());
  }
  state.SetBytesProcessed(static_cast<std::int64_t>(state.iterations()) * static_cast<std::int64_t>(bytes));
  state.counters["ranks"] = comm->size();
}

template <class M>
double trainable(M& m) {
  double n = 0;
  fcm::for_each_parameter<float>(m, [&](const std::string&, fcm::Parameter<float>& p) {
    if (p.trainable) n += static_cast<double>(p.size());
  });
  return n;
}

// The gradients each stage exchanges per step at the paper's sizes (run::TrainConfig's defaults; the flow
// head of bench_train.cpp): trainable parameters, as counters (float: 4 bytes each).
void BM_PaperGradientSizes(benchmark::State& state) {
  fcm::train::TrainConfig cfg;
  fcm::train::Autoencoder<fcm::HybridRepr<float>> ae(cfg.model);
  fcm::train::Distiller<float> distill(ae.encoder().config(), ae.representation().latent().mu_head().config().out,
                                       cfg.distill, cfg.loss.distill, cfg.optim.steps);
  const double stage1 = trainable(ae) + trainable(distill.student_head());
  ae.set_stage(2);
  const double stage2 = trainable(ae);
  fcm::FlowTransformerConfig fc;
  fc.text_dim = 512;
  fcm::FlowTransformer<fcm::OrbitBlock<float>> flow(fc);
  const double stage3 = trainable(flow);
  for (auto _ : state) benchmark::DoNotOptimize(stage1);
  state.counters["stage1_params"] = stage1;
  state.counters["stage2_params"] = stage2;
  state.counters["stage3_flow_params"] = stage3;
}

}  // namespace

BENCHMARK(BM_Allgather)->RangeMultiplier(8)->Range(8, 64 << 20)->Iterations(20)->UseRealTime();
BENCHMARK(BM_AllreduceFloat)->RangeMultiplier(8)->Range(8, 64 << 20)->Iterations(20)->UseRealTime();
BENCHMARK(BM_PaperGradientSizes)->Iterations(1);

int main(int argc, char** argv) {
  fcm::train::MpiSession session(&argc, &argv);
  fcm::train::MpiCommunicator world;
  comm = &world;
  benchmark::Initialize(&argc, argv);
  struct Quiet : benchmark::ConsoleReporter {
    bool ReportContext(const Context&) override { return true; }
    void ReportRuns(const std::vector<Run>&) override {}
  } quiet;
  if (world.rank() == 0) {
    std::printf("%s\n", world.describe().c_str());
    benchmark::RunSpecifiedBenchmarks();
  } else {
    benchmark::RunSpecifiedBenchmarks(&quiet);
  }
  benchmark::Shutdown();
  return 0;
}
