// A second translation unit that includes the whole library: any non-inline definition in a header
// makes the test executable fail to link (duplicate symbol), which is how header-only libraries break.
#include <fcm/fcm.hpp>

int fcm_odr_second_tu_anchor() { return static_cast<int>(sizeof(fcm::Linear<float>)); }
