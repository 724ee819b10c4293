// PyTorch parity of the differentiable features -> joints map (fixtures from tests/parity/gen_motion.py,
// a float64 torch port of recover_from_ric differentiated by autograd).
#include <fcm/motion/recover.hpp>

#include "parity/fixture.hpp"

namespace {

void check_recover_parity(const std::string& case_name) {
  const fcm::parity::Fixture fx(case_name);
  const std::vector<fcm::Index> lengths = fx.integers("lengths");
  const fcm::Matrix<double> x = fx.matrix("x");
  const fcm::Index time = x.rows() / static_cast<fcm::Index>(lengths.size());
  const fcm::Padding pad(time, lengths);
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    const fcm::motion::FeaturesToJoints<T> f2j;
    typename fcm::motion::FeaturesToJoints<T>::Context ctx;
    const fcm::Matrix<T> y = f2j.forward(x.cast<T>(), pad, &ctx);
    fcm::parity::Fixture::check_close(case_name + " y", y.template cast<double>(), fx.matrix("y"), tol);
    const fcm::Matrix<T> dx = f2j.backward(ctx, fx.matrix("dy").cast<T>());
    fcm::parity::Fixture::check_close(case_name + " dx", dx.template cast<double>(), fx.matrix("dx"), tol);
  };
  SECTION("double") { run(double{}, 1e-12); }
  SECTION("float") { run(float{}, 2e-6); }
}

}  // namespace

TEST_CASE("FeaturesToJoints matches torch's recover_from_ric and its autograd (one sample)", "[parity][motion]") {
  check_recover_parity("motion_recover_single");
}

TEST_CASE("FeaturesToJoints matches torch per sample of a padded batch", "[parity][motion]") {
  check_recover_parity("motion_recover_batch");
}
