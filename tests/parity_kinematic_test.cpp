// PyTorch parity of the stage-1/2 kinematic losses (fixtures from tests/parity/gen_kinematic.py: the whole
// loss in float64 torch, with a port of recover_from_ric, differentiated by autograd).
#include <fcm/repr/kinematic_loss.hpp>

#include "parity/fixture.hpp"

namespace {

void check_kinematic_parity(const std::string& case_name) {
  const fcm::parity::Fixture fx(case_name);
  const std::vector<fcm::Index> lengths = fx.integers("lengths");
  const fcm::Matrix<double> pred = fx.matrix("pred"), target = fx.matrix("target");
  const fcm::Padding pad(pred.rows() / static_cast<fcm::Index>(lengths.size()), lengths);
  const fcm::Matrix<double> cfgv = fx.matrix("config");  // [1, 9]
  REQUIRE(cfgv.size() == 9);
  fcm::KinematicLossConfig cfg;
  cfg.rec = cfgv(0);
  cfg.fk = cfgv(1);
  cfg.vel = cfgv(2);
  cfg.acc = cfgv(3);
  cfg.jerk = cfgv(4);
  cfg.global = cfgv(5);
  cfg.rec_kind = cfgv(6) != 0 ? fcm::ReconstructionKind::SmoothL1 : fcm::ReconstructionKind::Mse;
  cfg.smooth_l1_beta = cfgv(7);
  cfg.global_height = cfgv(8) != 0;
  const fcm::motion::Normalizer norm(fx.matrix("mean"), fx.matrix("std"));

  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    const fcm::KinematicLoss<T> loss(cfg, norm);
    const auto r = loss(pred.cast<T>(), target.cast<T>(), pad);
    const std::pair<const char*, T> terms[] = {{"rec", r.terms.rec},   {"fk", r.terms.fk},
                                               {"vel", r.terms.vel},   {"acc", r.terms.acc},
                                               {"jerk", r.terms.jerk}, {"global", r.terms.global}};
    for (const auto& [name, value] : terms) {
      const double want = fx.scalar(std::string("term.") + name);
      INFO(case_name << " term " << name << ": got " << value << ", want " << want);
      CHECK(std::abs(static_cast<double>(value) - want) <= tol * std::max(1.0, std::abs(want)));
    }
    INFO(case_name << " total: got " << r.total << ", want " << fx.scalar("total"));
    CHECK(std::abs(static_cast<double>(r.total) - fx.scalar("total")) <= tol * std::max(1.0, fx.scalar("total")));
    // Gradients are O(1 / elements): compare relative to their own largest value.
    const fcm::Matrix<double> want = fx.matrix("dpred");
    const double scale = want.cwiseAbs().maxCoeff();
    REQUIRE(scale > 0);
    fcm::parity::Fixture::check_close(case_name + " dpred / max|dpred|", r.grad.template cast<double>() / scale,
                                      want / scale, tol);
  };
  SECTION("double") { run(double{}, 1e-11); }
  SECTION("float") { run(float{}, 2e-5); }
}

}  // namespace

TEST_CASE("KinematicLoss matches torch autograd: stage-1 weights", "[parity][repr][kinematic]") {
  check_kinematic_parity("kinematic_stage1");
}

TEST_CASE("KinematicLoss matches torch autograd: stage-2 weights, a padded batch with 1- and 3-frame samples",
          "[parity][repr][kinematic]") {
  check_kinematic_parity("kinematic_stage2");
}

TEST_CASE("KinematicLoss matches torch autograd: smooth L1 reconstruction, xyz trajectory, every weight",
          "[parity][repr][kinematic]") {
  check_kinematic_parity("kinematic_smoothl1_xyz");
}
