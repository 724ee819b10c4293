// Compile-failure test: a type without visit_parameters handed to a generic module algorithm must stop
// the build with fcm's own sentence, not a page of template backtrace. Built twice by ctest: as is (must
// compile) and with -DFCM_SHOULD_FAIL (must fail, printing the message).
#include <fcm/core.hpp>

struct NotAModule {
  int weights = 0;
};

struct AModule {
  fcm::Parameter<float> w{"w", {2}, fcm::Init::zeros()};
  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + "w", w);
  }
};

int main() {
#ifdef FCM_SHOULD_FAIL
  NotAModule m;
#else
  AModule m;
#endif
  return static_cast<int>(fcm::parameter_count<float>(m)) - 2;
}
