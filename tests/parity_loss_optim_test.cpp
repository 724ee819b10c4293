// PyTorch parity of the losses and the optimisation tools (fixtures from tests/parity/gen_loss_optim.py).
#include <fcm/nn/linear.hpp>
#include <fcm/nn/loss.hpp>
#include <fcm/optim/adamw.hpp>
#include <fcm/optim/clip.hpp>
#include <fcm/optim/schedule.hpp>

#include "parity/fixture.hpp"

#include <optional>

using fcm::Index;
using fcm::Matrix;
using fcm::parity::Fixture;

namespace {

Matrix<double> scalar_matrix(double v) { return Matrix<double>::Constant(1, 1, v); }

// Runs body(T{}, tol) in double (tight) and in float (what production runs).
template <class Body>
void both_precisions(Body&& body, double tol_double = 1e-12, double tol_float = 2e-6) {
  SECTION("double") { body(double{}, tol_double); }
  SECTION("float") { body(float{}, tol_float); }
}

template <class T>
void check_loss(const std::string& what, const fcm::Loss<T>& got, const Fixture& fx, const std::string& value_key,
                const std::string& grad_key, double tol) {
  Fixture::check_close(what + " value", scalar_matrix(static_cast<double>(got.value)),
                       scalar_matrix(fx.scalar(value_key)), tol);
  Fixture::check_close(what + " grad", got.grad.template cast<double>(), fx.matrix(grad_key), tol);
}

fcm::Padding padding_of(const Fixture& fx, Index time) { return fcm::Padding(time, fx.integers("lengths")); }

}  // namespace

TEST_CASE("mse_loss matches F.mse_loss", "[parity][loss]") {
  const Fixture fx("loss_mse");
  both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    check_loss("mse", fcm::mse_loss<T>(fx.matrix("pred").cast<T>(), fx.matrix("target").cast<T>()), fx, "value",
               "grad", tol);
  });
}

TEST_CASE("smooth_l1_loss matches F.smooth_l1_loss (beta 1 and 0.5)", "[parity][loss]") {
  for (const char* name : {"loss_smooth_l1_beta1", "loss_smooth_l1_beta05"}) {
    const Fixture fx(name);
    both_precisions([&](auto tag, double tol) {
      using T = decltype(tag);
      check_loss(name,
                 fcm::smooth_l1_loss<T>(fx.matrix("pred").cast<T>(), fx.matrix("target").cast<T>(), fx.scalar("beta")),
                 fx, "value", "grad", tol);
    });
  }
}

TEST_CASE("Masked MSE, smooth L1 and mean match masked sums over valid rows x D", "[parity][loss]") {
  const Fixture fx("loss_masked");
  const fcm::Padding pad = padding_of(fx, 4);
  both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    const Matrix<T> pred = fx.matrix("pred").cast<T>(), target = fx.matrix("target").cast<T>();
    check_loss("masked mse", fcm::masked_mse_loss<T>(pred, target, pad), fx, "value_mse", "grad_mse", tol);
    check_loss("masked smooth l1", fcm::masked_smooth_l1_loss<T>(pred, target, pad), fx, "value_smooth_l1",
               "grad_smooth_l1", tol);
    check_loss("masked mean", fcm::masked_mean<T>(fx.matrix("per_row").cast<T>(), pad), fx, "value_mean",
               "grad_mean", tol);
  });
}

TEST_CASE("gaussian_kl matches -0.5 (1 + logvar - mu^2 - exp(logvar)) in every reduction", "[parity][loss]") {
  const Fixture fx("loss_kl");
  const fcm::Padding pad = padding_of(fx, 4);
  both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    const Matrix<T> mu = fx.matrix("mu").cast<T>(), lv = fx.matrix("logvar").cast<T>();
    auto check = [&](const std::string& tag_, const fcm::Loss2<T>& got) {
      Fixture::check_close("kl " + tag_ + " value", scalar_matrix(static_cast<double>(got.value)),
                           scalar_matrix(fx.scalar("value_" + tag_)), tol);
      Fixture::check_close("kl " + tag_ + " grad mu", got.grad1.template cast<double>(), fx.matrix("grad_mu_" + tag_),
                           tol);
      Fixture::check_close("kl " + tag_ + " grad logvar", got.grad2.template cast<double>(),
                           fx.matrix("grad_logvar_" + tag_), tol);
    };
    check("mean", fcm::gaussian_kl<T>(mu, lv, fcm::KlReduction::Mean));
    check("sumdims", fcm::gaussian_kl<T>(mu, lv, fcm::KlReduction::SumDims));
    check("masked_mean", fcm::gaussian_kl<T>(mu, lv, pad, fcm::KlReduction::Mean));
    check("masked_sumdims", fcm::gaussian_kl<T>(mu, lv, pad, fcm::KlReduction::SumDims));
  });
}

TEST_CASE("dino_loss averaged over view pairs matches DINOLoss, and the centre update matches", "[parity][loss]") {
  const Fixture fx("loss_dino");
  const Index ncrops = fx.integers("ncrops")[0], n = fx.integers("batch")[0];
  const fcm::DinoLossConfig cfg{fx.scalar("teacher_temp"), fx.scalar("student_temp"), fx.scalar("center_momentum")};
  both_precisions(
      [&](auto tag, double tol) {
        using T = decltype(tag);
        const Matrix<T> t = fx.matrix("teacher").cast<T>(), s = fx.matrix("student").cast<T>();
        Matrix<T> c = fx.matrix("center").cast<T>();
        // DINO's multi-crop loss: each of the two teacher (global) views against every other student view.
        double value = 0.0;
        Matrix<T> grad = Matrix<T>::Zero(s.rows(), s.cols());
        int terms = 0;
        for (Index iq = 0; iq < 2; ++iq)
          for (Index v = 0; v < ncrops; ++v) {
            if (v == iq) continue;
            const auto l = fcm::dino_loss<T>(t.middleRows(iq * n, n), s.middleRows(v * n, n), c, cfg);
            value += static_cast<double>(l.value);
            grad.middleRows(v * n, n) += l.grad;
            ++terms;
          }
        Fixture::check_close("dino value", scalar_matrix(value / terms), scalar_matrix(fx.scalar("value")), tol);
        Fixture::check_close("dino grad", (grad / static_cast<T>(terms)).template cast<double>(),
                             fx.matrix("grad_student"), tol);
        fcm::update_dino_center<T>(c, t, cfg.center_momentum);
        Fixture::check_close("dino centre", c.template cast<double>(), fx.matrix("center_after"), tol);
      },
      1e-12, 1e-5);  // float: logits / 0.04 amplify rounding of the inputs
}

TEST_CASE("WarmupCosineSchedule matches LambdaLR with the same lambda", "[parity][optim]") {
  const Fixture fx("optim_schedule");
  const fcm::WarmupCosineSchedule sched({fx.scalar("base_lr"), fx.scalar("min_lr"), fx.integers("warmup_steps")[0],
                                         fx.integers("total_steps")[0]});
  const Matrix<double> want = fx.matrix("lr");
  for (Index s = 0; s < want.cols(); ++s) {
    INFO("step " << s << ": " << sched(s) << " vs " << want(0, s));
    CHECK(std::abs(sched(s) - want(0, s)) <= 1e-15 * std::abs(want(0, s)));
  }
}

namespace {

// 10 steps of fcm::AdamW on fcm::Linear against torch.optim.AdamW on nn.Linear, step by step.
template <class T>
void check_adamw_run(const Fixture& fx, double tol, bool schedule) {
  fcm::Linear<T> lin(4, 3);
  fx.load_parameters<T>(lin);
  if (schedule) lin.bias().trainable = false;
  fcm::AdamW<T> opt({fx.scalar("lr"), fx.scalar("beta1"), fx.scalar("beta2"), fx.scalar("eps"),
                     fx.scalar("weight_decay")});
  const Matrix<T> x = fx.matrix("x").cast<T>(), y = fx.matrix("y").cast<T>();
  const Matrix<double> losses = fx.matrix("loss"), lrs = fx.matrix("lrs");
  const Index steps = fx.integers("steps")[0];
  std::optional<fcm::WarmupCosineSchedule> sched;
  if (schedule)
    sched.emplace(fcm::WarmupCosineConfig{fx.scalar("base_lr"), fx.scalar("min_lr"), fx.integers("warmup_steps")[0],
                                          fx.integers("total_steps")[0]});
  for (Index k = 1; k <= steps; ++k) {
    INFO("step " << k);
    if (sched) opt.set_lr((*sched)(opt.steps()));
    CHECK(std::abs(opt.lr() - lrs(0, k - 1)) <= 1e-15 * std::max(1.0, lrs(0, k - 1)));
    fcm::zero_grad<T>(lin);
    typename fcm::Linear<T>::Context ctx;
    const auto l = fcm::mse_loss<T>(lin.forward(x, &ctx), y);
    lin.backward(ctx, l.grad);
    opt.step(lin);
    Fixture::check_close("loss", scalar_matrix(static_cast<double>(l.value)), scalar_matrix(losses(0, k - 1)), tol);
    const std::string p = "step" + std::to_string(k) + ".";
    Fixture::check_close(p + "weight", lin.weight().value.template cast<double>(), fx.parameter(p + "weight"), tol);
    Fixture::check_close(p + "bias", lin.bias().value.template cast<double>(), fx.parameter(p + "bias"), tol);
  }
  for (const char* n : {"weight", "bias"}) {
    const bool trained = fx.has(std::string("exp_avg.") + n);
    REQUIRE(opt.state().count(n) == (trained ? 1u : 0u));
    if (!trained) continue;
    const auto& s = opt.state().at(n);
    CHECK(s.step == steps);
    Fixture::check_close(std::string("exp_avg.") + n, s.exp_avg.template cast<double>(),
                         fx.parameter(std::string("exp_avg.") + n), tol);
    Fixture::check_close(std::string("exp_avg_sq.") + n, s.exp_avg_sq.template cast<double>(),
                         fx.parameter(std::string("exp_avg_sq.") + n), tol);
  }
}

}  // namespace

TEST_CASE("AdamW matches torch.optim.AdamW over 10 steps on a Linear", "[parity][optim]") {
  const Fixture fx("optim_adamw");
  both_precisions([&](auto tag, double tol) { check_adamw_run<decltype(tag)>(fx, tol, false); }, 1e-12, 1e-5);
}

TEST_CASE("AdamW under the warmup-cosine schedule, with a frozen bias, matches torch (AdamW + LambdaLR)",
          "[parity][optim]") {
  const Fixture fx("optim_adamw_sched");
  both_precisions([&](auto tag, double tol) { check_adamw_run<decltype(tag)>(fx, tol, true); }, 1e-12, 1e-5);
}

TEST_CASE("clip_grad_norm matches torch.nn.utils.clip_grad_norm_ (clipping and not)", "[parity][optim]") {
  const Fixture fx("optim_clip");
  both_precisions([&](auto tag, double tol) {
    using T = decltype(tag);
    for (const std::string which : {"small", "large"}) {
      fcm::Linear<T> lin(4, 5);
      lin.weight().grad = fx.parameter("grad.weight").cast<T>();
      lin.bias().grad = fx.parameter("grad.bias").cast<T>();
      const double norm = fcm::clip_grad_norm<T>(lin, fx.scalar("max_norm_" + which));
      Fixture::check_close("total norm " + which, scalar_matrix(norm), scalar_matrix(fx.scalar("total_norm_" + which)),
                           tol);
      Fixture::check_close("clipped weight " + which, lin.weight().grad.template cast<double>(),
                           fx.parameter("clipped_" + which + ".weight"), tol);
      Fixture::check_close("clipped bias " + which, lin.bias().grad.template cast<double>(),
                           fx.parameter("clipped_" + which + ".bias"), tol);
    }
  });
}
