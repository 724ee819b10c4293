// The other translation unit of mix_main.cpp, built with OpenMP (tests/CMakeLists.txt).
#include "mix_report.hpp"

#if !defined(_OPENMP)
#error "mix_other.cpp must be built with OpenMP"
#endif

TuReport other_tu_report() { return report_of_this_tu(); }
