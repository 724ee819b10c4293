// Helpers shared by the benchmarks: seeded inputs, the GFLOP/s counter (ggml / Eigen bench_gemm style) and
// the allocator setting of the training benchmarks.
#pragma once

#include <fcm/core.hpp>

#include <benchmark/benchmark.h>

#if defined(__GLIBC__)
#include <malloc.h>
#endif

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

// A training step (or an evaluation) frees its buffers and allocates them again at the next; with glibc's
// defaults that memory goes back to the OS and is faulted in again every time (at the flow head's batch 64, a
// fifth of the step in the kernel). Every block comes from the heap (32 MB: glibc's largest mmap threshold on
// 64-bit) and the heap is never trimmed; examples/cli/train.cpp does the same for its own process.
inline void keep_freed_memory() {
#if defined(__GLIBC__)
  static const bool once = [] {
    mallopt(M_MMAP_THRESHOLD, 32 << 20);
    mallopt(M_TRIM_THRESHOLD, -1);
    return true;
  }();
  (void)once;
#endif
}

}  // namespace fcm::bench
