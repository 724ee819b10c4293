// The latent branch (§3.3): a diagonal Gaussian per latent frame, sampled by reparameterisation.
//
//   mu = h W_mu^T + b_mu,  logvar = clamp(h W_lv^T + b_lv, logvar_min, logvar_max)
//   z_c = mu + exp(0.5 logvar) * eps,  eps ~ N(0, I) from fcm::Rng   (no Rng: z_c = mu, evaluation mode)
//   kl = KL(N(mu, exp(logvar)) || N(0, I)), the mean over the valid rows x dim elements (MLD's reduction,
//        ml-anchors §6.2); padded rows count neither in the value nor in the divisor.
// Padded rows of z_c, mu and logvar are exactly zero and their rows of dh are zero. docs/repr.md.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/nn/loss.hpp"

#include <string>
#include <utility>

namespace fcm::inline FCM_ABI {

struct GaussianBranchConfig {
  Index in = 256;            // d_model of the encoder
  Index dim = 192;           // 192 in the hybrid representation, 256 when it is the only branch (Table 3)
  double logvar_min = -30.0;  // the clamp of latent-diffusion's DiagonalGaussianDistribution: exp() stays finite
  double logvar_max = 20.0;
  KlReduction kl_reduction = KlReduction::Mean;
};

template <class T>
struct GaussianOutput {
  Matrix<T> z_c;     // [N, dim]
  Matrix<T> mu;      // [N, dim]
  Matrix<T> logvar;  // [N, dim], after the clamp
  T kl = T(0);       // unweighted; the weight enters in backward
};

template <class T>
class GaussianBranch {
 public:
  using Scalar = T;
  using Config = GaussianBranchConfig;
  using Output = GaussianOutput<T>;

  struct Context {
    typename Linear<T>::Context head;  // both heads read the same h: saved once
    Padding pad;
    Matrix<T> eps;        // [N, dim]; empty in evaluation mode
    Matrix<T> sigma;      // [N, dim] exp(0.5 logvar)
    Matrix<T> in_range;   // [N, dim] 1 where the clamp let the gradient through (torch: min <= x <= max)
    Matrix<T> dkl_dmu;    // [N, dim] gradients of the unweighted kl
    Matrix<T> dkl_dlogvar;
  };

  GaussianBranch() = default;
  explicit GaussianBranch(const Config& cfg)
      : cfg_(cfg), mu_(LinearConfig{cfg.in, cfg.dim}), logvar_(LinearConfig{cfg.in, cfg.dim}) {
    if (!(cfg.logvar_min < cfg.logvar_max))
      throw ShapeError("GaussianBranch: logvar_min must be below logvar_max, got [" + std::to_string(cfg.logvar_min) +
                       ", " + std::to_string(cfg.logvar_max) + "]");
  }

  // h [N, in] -> z_c [N, dim]. eps is drawn row by row for every row (padded ones too), so a batch's noise
  // depends only on the seed and the shape (with per-sample streams: on each sample's key and row within it).
  Output forward(const Matrix<T>& h, const Padding& pad, Rng* rng, Context* ctx = nullptr) const {
    if (!rng) return forward_with_noise(h, pad, nullptr, ctx);
    Matrix<T> eps(h.rows(), cfg_.dim);
    if (rng->sample_streams() == 0) {
      for (Index i = 0; i < eps.size(); ++i) eps.data()[i] = static_cast<T>(rng->normal());
    } else {  // per-sample keys: sample b's noise does not depend on the padding (Rng::for_each_keyed)
      rng->for_each_keyed(eps.rows(), eps.cols(), [&](Index r, Index c, std::uint64_t key, std::uint64_t i) {
        eps(r, c) = static_cast<T>(keyed_normal(key, i));
      });
    }
    return forward_with_noise(h, pad, &eps, ctx);
  }

  // The same with the noise given (nullptr: z_c = mu), for parity tests and for callers that own the noise.
  Output forward_with_noise(const Matrix<T>& h, const Padding& pad, const Matrix<T>* eps,
                            Context* ctx = nullptr) const {
    require_shape("GaussianBranch.forward h", h.rows(), h.cols(), -1, cfg_.in);
    pad.check_rows("GaussianBranch.forward h", h.rows());
    if (eps) require_shape("GaussianBranch.forward eps", eps->rows(), eps->cols(), h.rows(), cfg_.dim);
    Output out;
    out.mu = mu_.forward(h, ctx ? &ctx->head : nullptr);
    const Matrix<T> raw = logvar_.forward(h, nullptr);
    const T lo = static_cast<T>(cfg_.logvar_min), hi = static_cast<T>(cfg_.logvar_max);
    out.logvar = raw.cwiseMax(lo).cwiseMin(hi);
    zero_padding(out.mu, pad);
    zero_padding(out.logvar, pad);
    Matrix<T> sd = (out.logvar.array() * T(0.5)).exp().matrix();
    if (eps) {
      out.z_c = (out.mu.array() + sd.array() * eps->array()).matrix();
      zero_padding(out.z_c, pad);
    } else {
      out.z_c = out.mu;
    }
    Loss2<T> kl = gaussian_kl(out.mu, out.logvar, pad, cfg_.kl_reduction);
    out.kl = kl.value;
    if (ctx) {
      ctx->pad = pad;
      ctx->eps = eps ? *eps : Matrix<T>();
      ctx->sigma = std::move(sd);
      ctx->in_range = ((raw.array() >= lo) && (raw.array() <= hi)).template cast<T>().matrix();
      ctx->dkl_dmu = std::move(kl.grad1);
      ctx->dkl_dlogvar = std::move(kl.grad2);
    }
    return out;
  }

  // dz_c [N, dim] -> dh [N, in]; the loss differentiated is sum(z_c * dz_c) + kl_weight * kl.
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dz_c, double kl_weight) {
    require_shape("GaussianBranch.backward dz_c", dz_c.rows(), dz_c.cols(), ctx.head.x.rows(), cfg_.dim);
    Matrix<T> dz = dz_c;
    zero_padding(dz, ctx.pad);  // padded z_c rows are constants (zero)
    const T w = static_cast<T>(kl_weight);
    const Matrix<T> dmu = dz + w * ctx.dkl_dmu;
    Matrix<T> dlv = w * ctx.dkl_dlogvar;
    if (ctx.eps.size() != 0) dlv.array() += dz.array() * ctx.eps.array() * ctx.sigma.array() * T(0.5);
    dlv.array() *= ctx.in_range.array();
    zero_padding(dlv, ctx.pad);  // padded logvar rows were overwritten with zero
    Matrix<T> dh = mu_.backward(ctx.head, dmu);
    dh.noalias() += logvar_.backward(ctx.head, dlv);
    return dh;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    mu_.visit_parameters(f, prefix + "mu.");
    logvar_.visit_parameters(f, prefix + "logvar.");
  }

  const Config& config() const { return cfg_; }
  Index in_dim() const { return cfg_.in; }
  Index out_dim() const { return cfg_.dim; }
  Linear<T>& mu_head() { return mu_; }
  Linear<T>& logvar_head() { return logvar_; }

 private:
  Config cfg_;
  Linear<T> mu_;
  Linear<T> logvar_;
};

}  // namespace fcm
