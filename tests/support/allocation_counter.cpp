// The counting allocator behind tests/support/allocation_counter.hpp.
//
// A program may replace glibc's malloc by defining malloc, free, calloc and realloc itself (glibc manual,
// "Replacing malloc"); these forward to glibc's own implementation through its exported __libc_* entry points
// and bump a counter while counting is on. The memalign family is replaced too, so that Eigen's and
// operator new's aligned allocations are counted. free is forwarded uncounted: releasing is not allocating.
#include "allocation_counter.hpp"

#include <atomic>
#include <cerrno>
#include <cstddef>

// AddressSanitizer and ThreadSanitizer own malloc themselves (a replacement here crashes TSan at start-up).
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define FCM_COUNTING_MALLOC 0
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
#define FCM_COUNTING_MALLOC 0
#endif
#endif
#ifndef FCM_COUNTING_MALLOC
#if defined(__GLIBC__) || defined(__linux__)
#define FCM_COUNTING_MALLOC 1
#else
#define FCM_COUNTING_MALLOC 0
#endif
#endif

namespace {
std::atomic<int> g_counters{0};
std::atomic<long> g_allocations{0};

inline void note_allocation() {
  if (g_counters.load(std::memory_order_relaxed) > 0) g_allocations.fetch_add(1, std::memory_order_relaxed);
}
}  // namespace

#if FCM_COUNTING_MALLOC
extern "C" {
void* __libc_malloc(std::size_t);
void* __libc_calloc(std::size_t, std::size_t);
void* __libc_realloc(void*, std::size_t);
void* __libc_memalign(std::size_t, std::size_t);
void __libc_free(void*);

void* malloc(std::size_t n) {
  note_allocation();
  return __libc_malloc(n);
}
void* calloc(std::size_t count, std::size_t n) {
  note_allocation();
  return __libc_calloc(count, n);
}
void* realloc(void* p, std::size_t n) {
  note_allocation();
  return __libc_realloc(p, n);
}
void free(void* p) { __libc_free(p); }
void* memalign(std::size_t alignment, std::size_t n) {
  note_allocation();
  return __libc_memalign(alignment, n);
}
void* aligned_alloc(std::size_t alignment, std::size_t n) {
  note_allocation();
  return __libc_memalign(alignment, n);
}
int posix_memalign(void** out, std::size_t alignment, std::size_t n) {
  if (alignment < sizeof(void*) || (alignment & (alignment - 1)) != 0) return EINVAL;
  note_allocation();
  void* p = __libc_memalign(alignment, n);
  if (!p) return ENOMEM;
  *out = p;
  return 0;
}
}
#endif

namespace fcm::test {

bool allocation_counting_available() { return FCM_COUNTING_MALLOC != 0; }

CountAllocations::CountAllocations() {
  g_counters.fetch_add(1, std::memory_order_seq_cst);
  start_ = g_allocations.load(std::memory_order_seq_cst);
}
CountAllocations::~CountAllocations() { g_counters.fetch_sub(1, std::memory_order_seq_cst); }
long CountAllocations::count() const { return g_allocations.load(std::memory_order_seq_cst) - start_; }

}  // namespace fcm::test
