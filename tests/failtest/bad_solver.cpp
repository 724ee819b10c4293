// Compile-failure test: a solver that forgets its `name` (what a run's flow.solver and fcm::Model's
// description call it), put in fcm::FlowMatching, must stop the build with fcm's sentence naming the member
// (include/fcm/flow/solver.hpp). Built twice by ctest: as is (must compile) and with -DFCM_SHOULD_FAIL.
#include <fcm/flow/flow_matching.hpp>
#include <fcm/flow/solver.hpp>

struct HalfStepSolver {
  using Scalar = float;
  static constexpr int order = 1;
  static constexpr int evaluations = 1;
#ifndef FCM_SHOULD_FAIL
  static constexpr const char* name = "half_step";
#endif
  void reserve(fcm::Index rows, fcm::Index cols) { v_.resize(rows, cols); }
  template <class F>
  void step(F&& f, fcm::Matrix<float>& z, float t, float h) {
    f(z, t, v_);
    z += h * v_;
  }

 private:
  fcm::Matrix<float> v_;
};

int main() {
  fcm::FlowMatching<HalfStepSolver> fm;
  return fm.steps() == 40 ? 0 : 1;
}
