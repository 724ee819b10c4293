// Two translation units of one program built with different flags: this one without OpenMP, mix_other.cpp
// with it (flags that change what fcm's headers compile to; -mavx512f is the other one). Each must get its
// own fcm symbols (include/fcm/core/abi.hpp): were they shared, the linker would keep one ForkJoin and one
// Linear for both units, and the type names compared below would be equal.
#include "mix_report.hpp"

#include <cstdio>
#include <cstring>

#if defined(_OPENMP)
#error "mix_main.cpp must be built without OpenMP"
#endif

int main() {
  const TuReport a = report_of_this_tu(), b = other_tu_report();
  std::printf("this unit: %s (%s), other unit: %s (%s)\n", a.abi, a.fork_join_type, b.abi, b.fork_join_type);
  int failures = 0;
  auto check = [&](bool ok, const char* what) {
    std::printf("%s: %s\n", ok ? "ok" : "FAILED", what);
    failures += !ok;
  };
  check(std::strcmp(a.abi, b.abi) != 0, "the two units have different ABI namespaces");
  check(std::strcmp(a.fork_join_type, b.fork_join_type) != 0, "fcm::ForkJoin is a different type in each");
  check(a.linear_sum == b.linear_sum, "both Linear forwards give the same result");
  check(a.split_ranges == 2 && b.split_ranges == 2, "both ForkJoin splits ran two ranges");
  return failures == 0 ? 0 : 1;
}
