// Counts heap allocations: every call of malloc, calloc, realloc, memalign, aligned_alloc and posix_memalign
// made by any thread of the test executable while a CountAllocations is alive. operator new, std::vector
// and Eigen all allocate through malloc, so this sees what Eigen's EIGEN_RUNTIME_NO_MALLOC sees and also
// what it does not (standard containers, strings, thread pools), without changing any inline function of
// Eigen (that macro would, an ODR hazard in a shared executable: docs/decisions.md).
//
// The counting malloc is defined in allocation_counter.cpp, linked into fcm_tests only. Under
// AddressSanitizer (which owns malloc) it is left out and counting_available() is false.
#pragma once

namespace fcm::test {

bool allocation_counting_available();

class CountAllocations {
 public:
  CountAllocations();
  ~CountAllocations();
  CountAllocations(const CountAllocations&) = delete;
  CountAllocations& operator=(const CountAllocations&) = delete;
  // Allocations seen since this object was made (by every thread, including those of other live counters).
  long count() const;

 private:
  long start_;
};

}  // namespace fcm::test
