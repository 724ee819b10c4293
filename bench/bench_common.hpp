// Helpers shared by the benchmarks: seeded inputs and the GFLOP/s counter (ggml / Eigen bench_gemm style).
#pragma once

#include <fcm/core.hpp>

#include <benchmark/benchmark.h>

namespace fcm::bench {

inline Matrix<float> random_input(Index rows, Index cols, std::uint64_t seed = 1) {
  Rng rng(seed);
  Matrix<float> m(rows, cols);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<float>(rng.normal());
  return m;
}

// flops = floating-point operations of ONE iteration; reported as GFLOP/s over the measured time.
inline void set_flops(benchmark::State& state, double flops) {
  state.counters["GFLOPS"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}

}  // namespace fcm::bench
