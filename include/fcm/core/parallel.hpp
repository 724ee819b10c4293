// Fork-join over a few threads for the inference hot paths (the flow head's sampler).
//
// ForkJoin(threads).split(n, f) cuts [0, n) into `threads` contiguous ranges and runs f(begin, end, thread)
// for each non-empty one at the same time, returning when all have returned. With OpenMP (the `native`
// build) that is one `omp parallel` region: Eigen then runs every product inside it on one thread, as it
// does in any OpenMP region, so the split is the only parallelism. Without OpenMP a process-wide pool of
// persistent std::threads runs the ranges; its workers spin briefly between calls (the sampler calls split
// thousands of times per second) and then sleep. threads == 1 runs f inline, with no thread at all (and
// with Eigen's own OpenMP threading off for the duration).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <exception>
#include <mutex>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#if defined(_OPENMP)
#include <omp.h>
#endif
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

namespace fcm::inline FCM_ABI {

namespace detail {

inline void cpu_relax() {
#if defined(__x86_64__) || defined(__i386__)
  _mm_pause();
#else
  std::this_thread::yield();
#endif
}

// Whether this thread is running a range of a multi-threaded ForkJoin::split.
inline int& fork_join_depth() {
  thread_local int depth = 0;
  return depth;
}
inline bool inside_fork_join() { return fork_join_depth() > 0; }
struct InsideForkJoin {
  InsideForkJoin() { ++fork_join_depth(); }
  ~InsideForkJoin() { --fork_join_depth(); }
  InsideForkJoin(const InsideForkJoin&) = delete;
  InsideForkJoin& operator=(const InsideForkJoin&) = delete;
};

#if !defined(_OPENMP)
// Persistent workers 1..k; the caller is thread 0. One run at a time (a mutex serialises callers), and a run
// returns only when every worker has seen it.
class WorkerPool {
 public:
  using Job = void (*)(const void* closure, int thread);

  static WorkerPool& instance() {
    static WorkerPool pool;
    return pool;
  }

  ~WorkerPool() {
    stop_.store(true, std::memory_order_relaxed);
    generation_.fetch_add(1, std::memory_order_release);
    generation_.notify_all();
    for (auto& w : workers_) w.join();
  }

  // Calls job(closure, i) for i in [0, threads) concurrently, i = 0 on the calling thread.
  void run(int threads, Job job, const void* closure) {
    std::lock_guard<std::mutex> lock(run_mutex_);
    while (static_cast<int>(workers_.size()) < threads - 1) {
      const int index = static_cast<int>(workers_.size()) + 1;
      // It starts at the current generation: the runs before it are not its to see.
      workers_.emplace_back([this, index, seen = generation_.load(std::memory_order_relaxed)] { work(index, seen); });
    }
    job_ = job;
    closure_ = closure;
    active_ = threads - 1;
    // Every worker acknowledges every run, also one with no range in it: so none can still be reading this
    // run's job_ / active_ when the next run writes them (ThreadSanitizer found that race: a worker left out
    // of a smaller run, or one just started, could pick up the next run's parameters and miscount pending_).
    pending_.store(static_cast<int>(workers_.size()), std::memory_order_relaxed);
    generation_.fetch_add(1, std::memory_order_release);
    generation_.notify_all();
    job(closure, 0);
    for (int spin = 0;; ++spin) {
      const int left = pending_.load(std::memory_order_acquire);
      if (left == 0) break;
      if (spin < kSpins)
        cpu_relax();
      else
        pending_.wait(left, std::memory_order_acquire);
    }
  }

 private:
  static constexpr int kSpins = 20000;  // ~50-100 µs of pause: longer than the gaps between the sampler's calls

  WorkerPool() = default;

  void work(int index, std::uint64_t seen) {
    for (;;) {
      std::uint64_t now = generation_.load(std::memory_order_acquire);
      for (int spin = 0; now == seen; ++spin) {
        if (spin < kSpins)
          cpu_relax();
        else
          generation_.wait(seen, std::memory_order_acquire);
        now = generation_.load(std::memory_order_acquire);
      }
      seen = now;
      if (stop_.load(std::memory_order_relaxed)) return;
      if (index <= active_) job_(closure_, index);  // a run may need fewer threads than the pool has
      if (pending_.fetch_sub(1, std::memory_order_acq_rel) == 1) pending_.notify_one();
    }
  }

  std::mutex run_mutex_;
  std::vector<std::thread> workers_;
  std::atomic<std::uint64_t> generation_{0};
  std::atomic<int> pending_{0};
  std::atomic<bool> stop_{false};
  Job job_ = nullptr;          // written before generation_ is released, read after it is acquired
  const void* closure_ = nullptr;
  int active_ = 0;
};
#endif

}  // namespace detail

namespace detail {
inline std::atomic<int>& compute_threads_slot() {
  static std::atomic<int> threads{1};
  return threads;
}
}  // namespace detail

// Threads of the layers' own forward and backward (the matrix products of core/matmul.hpp, attention over
// samples): process-wide, like torch.set_num_threads; default 1; 0 means every hardware thread. Results are
// the same bit for bit at any count (each thread owns whole output panels, whole samples). The flow head's
// sampler has its own per-model count (FlowTransformer::set_threads).
inline void set_compute_threads(int threads) {
  if (threads < 0) throw ConfigError("set_compute_threads: threads must be >= 0, got " + std::to_string(threads));
  if (threads == 0) threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  detail::compute_threads_slot().store(threads, std::memory_order_relaxed);
}
inline int compute_threads() { return detail::compute_threads_slot().load(std::memory_order_relaxed); }

class ForkJoin {
 public:
  explicit ForkJoin(int threads = 1) : threads_(threads) {
    if (threads < 1) throw ConfigError("ForkJoin: threads must be >= 1, got " + std::to_string(threads));
  }

  int threads() const { return threads_; }

  // f(begin, end, thread) for the `thread`-th of threads() contiguous ranges of [0, n); thread < threads().
  template <class F>
  void split(Index n, F&& f) const {
    if (n <= 0) return;
    // Inside another split's range (a product called from a thread of a split) the range runs here: the
    // pool runs one split at a time, so a nested one would wait for itself.
    const int nt = detail::inside_fork_join() ? 1 : static_cast<int>(std::min<Index>(threads_, n));
    if (nt == 1) {
#if defined(_OPENMP)
      // One thread means one: Eigen would otherwise open its own OpenMP team for the products inside f (it
      // reads omp_get_max_threads() per product), which is slower at these sizes and stalls on a busy machine.
      struct OneThread {
        int saved = omp_get_max_threads();
        OneThread() { omp_set_num_threads(1); }
        ~OneThread() { omp_set_num_threads(saved); }
      } one;
#endif
      f(Index(0), n, 0);
      return;
    }
    std::exception_ptr error;
    std::atomic<bool> failed{false};
    auto range = [&](int i, int of) {
      const Index begin = n * i / of, end = n * (i + 1) / of;
      if (begin == end) return;
      const detail::InsideForkJoin inside;
      try {
        f(begin, end, i);
      } catch (...) {
        if (!failed.exchange(true)) error = std::current_exception();
      }
    };
#if defined(_OPENMP)
    // Always a team of threads(), whose members past nt have no range: libgomp reuses its last team only
    // when the size matches, and builds (allocates) a new one otherwise, so alternating sizes would allocate
    // on every call. The team may be smaller than asked (nesting).
#pragma omp parallel num_threads(threads_)
    {
      const int of = std::min(nt, omp_get_num_threads());
      if (omp_get_thread_num() < of) range(omp_get_thread_num(), of);
    }
#else
    struct Closure {
      decltype(range)* r;
      int of;
    } closure{&range, nt};
    detail::WorkerPool::instance().run(
        nt, [](const void* c, int i) {
          const auto* cl = static_cast<const Closure*>(c);
          (*cl->r)(i, cl->of);
        },
        &closure);
#endif
    if (error) std::rethrow_exception(error);
  }

 private:
  int threads_ = 1;
};

}  // namespace fcm
