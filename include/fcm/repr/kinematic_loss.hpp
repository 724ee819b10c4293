// The kinematic losses of representation stages 1 and 2 (paper appendix E.1 and §3.5): reconstruction
// (eq. 25), forward kinematics (eq. 26), velocity / acceleration / jerk and the global root trajectory.
//
// Inputs are the decoder's prediction and the target as NORMALISED HumanML3D features [B*T, 263] with a
// Padding; the joint-space terms denormalise both (motion::Normalizer) and recover joints [B*T, 66] in metres
// with the differentiable motion::FeaturesToJoints. One recovery of each side serves FK, the derivatives and
// the trajectory, and one backward through it carries their summed gradient.
//
// Every term is a masked mean of squared errors ("MSE"), with these element counts:
//   rec      valid rows x 263, on normalised features (MSE, eq. 25; SmoothL1(beta) as MoMask's option)
//   fk       valid rows x 66, joint coordinates in metres (so the value is in m^2)
//   vel/acc/jerk  sum_b max(len_b - k, 0) x 66 for k = 1, 2, 3: k-th order forward differences along time of
//            the joints, within each sample over its valid frames only (m^2 per frame^2k, no fps factor)
//   global   valid rows x 2 (root x, z) or x 3 (x, y, z when KinematicLossConfig::global_height)
// Derivatives are taken of the JOINTS, not of the features: the features already mix orders (dims 0:3 are
// per-frame root velocities, 4:67 positions in a moving facing frame, 193:259 velocities), so differences of
// features have no single physical order; differences of world-space joints are velocity, acceleration and
// jerk of every joint, as the paper's terms read. A derivative term with no difference anywhere in the batch
// (every sample shorter than k + 1 frames) is 0 with zero gradient, not an error: short clips are legitimate.
// The gradient is always w.r.t. the predicted normalised features; the target is a constant.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/recover.hpp"
#include "fcm/nn/loss.hpp"

#include <algorithm>
#include <cmath>
#include <string>
#include <utility>

namespace fcm::inline FCM_ABI {

enum class ReconstructionKind {
  Mse,       // eq. (25): mean squared error
  SmoothL1,  // MoMask / MoMask++'s reconstruction: F.smooth_l1_loss with beta
};

struct KinematicLossConfig {
  double rec = 1.0;  // lambda_rec = 1 in both stages (E.1)
  double fk = 0.5;
  double vel = 0.0;
  double acc = 0.0;
  double jerk = 0.0;
  double global = 0.0;
  ReconstructionKind rec_kind = ReconstructionKind::Mse;
  double smooth_l1_beta = 1.0;  // torch's default, what MoMask's nn.SmoothL1Loss() uses
  bool global_height = false;   // global trajectory on root x, z (false) or x, y, z (true)

  // Stage 1: rec + 0.5 FK (commitment, distillation and KL are added by their own modules).
  static KinematicLossConfig stage1() { return {}; }
  // Stage 2: rec + 0.2 vel + 0.05 acc + 0.01 jerk + global + 0.1 FK. The paper gives no lambda_global;
  // 1 is the brief's reading of "+ L_global".
  static KinematicLossConfig stage2() {
    KinematicLossConfig c;
    c.fk = 0.1;
    c.vel = 0.2;
    c.acc = 0.05;
    c.jerk = 0.01;
    c.global = 1.0;
    return c;
  }
};

// Unweighted values of every term (for logging).
template <class T>
struct KinematicTerms {
  T rec = T(0), fk = T(0), vel = T(0), acc = T(0), jerk = T(0), global = T(0);
};

template <class T>
struct KinematicLossResult {
  T total = T(0);            // sum of weight x term
  KinematicTerms<T> terms;   // each term unweighted, whatever its weight (zero-weight terms are still logged)
  Matrix<T> grad;            // d total / d pred (normalised features) [B*T, 263]; padded rows exactly 0
};

enum class KinematicTerm { Rec, Fk, Vel, Acc, Jerk, Global };

template <class T>
class KinematicLoss {
 public:
  static constexpr Index kFeatures = motion::FeaturesToJoints<T>::kInDim;
  static constexpr Index kJointDims = motion::FeaturesToJoints<T>::kOutDim;

  KinematicLoss(const KinematicLossConfig& cfg, motion::Normalizer normalizer)
      : cfg_(cfg), norm_(std::move(normalizer)) {
    if (norm_.dim() != kFeatures)
      throw ShapeError("KinematicLoss: the normalizer has " + std::to_string(norm_.dim()) + " dims, expected " +
                       std::to_string(kFeatures) + " (HumanML3D features)");
    const std::pair<const char*, double> weights[] = {{"rec", cfg.rec},   {"fk", cfg.fk},     {"vel", cfg.vel},
                                                      {"acc", cfg.acc},   {"jerk", cfg.jerk}, {"global", cfg.global}};
    for (const auto& [name, w] : weights)
      if (!(w >= 0.0) || !std::isfinite(w))
        throw ConfigError(std::string("KinematicLoss: weight ") + name + " = " + std::to_string(w) +
                                    ", expected a finite value >= 0");
    if (!(cfg.smooth_l1_beta >= 0.0) || !std::isfinite(cfg.smooth_l1_beta))
      throw ConfigError("KinematicLoss: smooth_l1_beta = " + std::to_string(cfg.smooth_l1_beta) +
                                  ", expected a finite value >= 0");
  }

  const KinematicLossConfig& config() const { return cfg_; }
  const motion::Normalizer& normalizer() const { return norm_; }

  // pred, target [B*T, 263] normalised, pad with at least one valid row -> total, every term, d total / d pred.
  KinematicLossResult<T> operator()(const Matrix<T>& pred, const Matrix<T>& target, const Padding& pad) const {
    return evaluate(cfg_, pred, target, pad);
  }

  // One term alone (weight 1, the others 0), with its gradient w.r.t. pred: for tests and ablations.
  Loss<T> term(KinematicTerm which, const Matrix<T>& pred, const Matrix<T>& target, const Padding& pad) const {
    KinematicLossConfig c = cfg_;
    c.rec = c.fk = c.vel = c.acc = c.jerk = c.global = 0.0;
    switch (which) {
      case KinematicTerm::Rec: c.rec = 1; break;
      case KinematicTerm::Fk: c.fk = 1; break;
      case KinematicTerm::Vel: c.vel = 1; break;
      case KinematicTerm::Acc: c.acc = 1; break;
      case KinematicTerm::Jerk: c.jerk = 1; break;
      case KinematicTerm::Global: c.global = 1; break;
    }
    KinematicLossResult<T> r = evaluate(c, pred, target, pad);
    return {r.total, std::move(r.grad)};
  }

 private:
  // Forward difference along time of a block of n rows -> n - 1 rows, and its adjoint (n - 1 -> n rows).
  static Matrix<T> diff(const Matrix<T>& x) { return x.bottomRows(x.rows() - 1) - x.topRows(x.rows() - 1); }
  static Matrix<T> diff_adjoint(const Matrix<T>& g) {
    Matrix<T> out = Matrix<T>::Zero(g.rows() + 1, g.cols());
    out.bottomRows(g.rows()) += g;
    out.topRows(g.rows()) -= g;
    return out;
  }

  KinematicLossResult<T> evaluate(const KinematicLossConfig& c, const Matrix<T>& pred, const Matrix<T>& target,
                                  const Padding& pad) const {
    require_shape("KinematicLoss pred", pred.rows(), pred.cols(), -1, kFeatures);
    pad.check_rows("KinematicLoss pred", pred.rows());
    require_shape("KinematicLoss target", target.rows(), target.cols(), pred.rows(), kFeatures);
    if (pad.counted_rows() == 0) throw ShapeError("KinematicLoss: the padding has no valid row, so every mean is undefined");

    KinematicLossResult<T> out;
    // Reconstruction, directly on the normalised features.
    Loss<T> rec = c.rec_kind == ReconstructionKind::Mse ? masked_mse_loss(pred, target, pad)
                                                       : masked_smooth_l1_loss(pred, target, pad, c.smooth_l1_beta);
    out.terms.rec = rec.value;
    out.grad = static_cast<T>(c.rec) * rec.grad;

    // Joints of both sides [B*T, 66]; padded rows come out 0.
    const motion::FeaturesToJoints<T> f2j;
    typename motion::FeaturesToJoints<T>::Context ctx;
    const Matrix<T> jp = f2j.forward(norm_.denormalized(pred), pad, &ctx);
    const Matrix<T> jt = f2j.forward(norm_.denormalized(target), pad);
    Matrix<T> err = jp - jt;
    zero_padding(err, pad);
    // Derivatives are linear, so D^k(jp) - D^k(jt) = D^k(err): one difference chain per sample.

    // The counts of the whole batch when pad is a shard of it (Padding::counted_lengths).
    const double valid = static_cast<double>(pad.counted_rows());
    double n_k[4] = {valid * kJointDims, 0, 0, 0};
    for (const Index len : pad.counted_lengths())
      for (int k = 1; k <= 3; ++k) n_k[k] += static_cast<double>(std::max<Index>(len - k, 0)) * kJointDims;
    const Index gcols = c.global_height ? 3 : 2;
    const double n_global = valid * static_cast<double>(gcols);

    double sum_fk = 0, sum_d[4] = {0, 0, 0, 0}, sum_global = 0;
    const double w_d[4] = {0, c.vel, c.acc, c.jerk};
    // Gradient of the total w.r.t. the predicted joints; FK first (2 w err / n).
    Matrix<T> gj = static_cast<T>(2.0 * c.fk / n_k[0]) * err;
    for (Index b = 0; b < pad.batch; ++b) {
      const Index base = b * pad.time, len = pad.length(b);
      if (len == 0) continue;
      const Matrix<T> e = err.middleRows(base, len);
      sum_fk += static_cast<double>(e.squaredNorm());
      const T ex = e.col(0).squaredNorm(), ey = e.col(1).squaredNorm(), ez = e.col(2).squaredNorm();
      sum_global += static_cast<double>(ex + ez + (c.global_height ? ey : T(0)));

      // d[k] = D^k e (len - k rows); gradient sum_k (2 w_k / n_k) (D^T)^k d[k], evaluated Horner-style.
      Matrix<T> d[4];
      d[0] = e;
      int kmax = 0;
      for (int k = 1; k <= 3 && len - k >= 1; ++k) {
        d[k] = diff(d[k - 1]);
        sum_d[k] += static_cast<double>(d[k].squaredNorm());
        kmax = k;
      }
      if (kmax > 0 && (c.vel != 0 || c.acc != 0 || c.jerk != 0)) {
        Matrix<T> g = static_cast<T>(2.0 * w_d[kmax] / n_k[kmax]) * d[kmax];
        for (int k = kmax; k >= 1; --k) {
          g = diff_adjoint(g);
          if (k > 1) g += static_cast<T>(2.0 * w_d[k - 1] / n_k[k - 1]) * d[k - 1];
        }
        gj.middleRows(base, len) += g;
      }
      if (c.global != 0) {
        const T s = static_cast<T>(2.0 * c.global / n_global);
        gj.block(base, 0, len, 1) += s * e.col(0);
        gj.block(base, 2, len, 1) += s * e.col(2);
        if (c.global_height) gj.block(base, 1, len, 1) += s * e.col(1);
      }
    }
    out.terms.fk = static_cast<T>(sum_fk / n_k[0]);
    out.terms.vel = n_k[1] > 0 ? static_cast<T>(sum_d[1] / n_k[1]) : T(0);
    out.terms.acc = n_k[2] > 0 ? static_cast<T>(sum_d[2] / n_k[2]) : T(0);
    out.terms.jerk = n_k[3] > 0 ? static_cast<T>(sum_d[3] / n_k[3]) : T(0);
    out.terms.global = static_cast<T>(sum_global / n_global);

    const double total = c.rec * static_cast<double>(out.terms.rec) + c.fk * static_cast<double>(out.terms.fk) +
                         c.vel * static_cast<double>(out.terms.vel) + c.acc * static_cast<double>(out.terms.acc) +
                         c.jerk * static_cast<double>(out.terms.jerk) +
                         c.global * static_cast<double>(out.terms.global);
    out.total = static_cast<T>(total);

    if (c.fk != 0 || c.vel != 0 || c.acc != 0 || c.jerk != 0 || c.global != 0)
      out.grad += norm_.denormalize_backward(f2j.backward(ctx, gj));
    zero_padding(out.grad, pad);
    return out;
  }

  KinematicLossConfig cfg_;
  motion::Normalizer norm_;
};

}  // namespace fcm
