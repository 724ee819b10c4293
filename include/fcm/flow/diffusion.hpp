// The diffusion baseline of Table 4 on the flow head's backbone: DDPM training with epsilon- or
// v-prediction, DDPM ancestral and DDIM sampling, linear and cosine beta schedules, classifier-free
// guidance as in FlowMatching. Same training-pair and sample() API as FlowMatching, so the comparison is
// a change of the generator type.
//
// Discrete steps k = 0 .. K-1 (K = train_steps, 1000 by default), abar_k = prod_{i<=k} (1 - beta_i):
//   x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) eps,   v = sqrt(abar_k) eps - sqrt(1 - abar_k) x0.
// The network's time input is tau = k / K in [0, 1): 0 is (almost) clean data and it grows with the noise,
// the opposite direction of the flow's t. With K = 1000, TimestepFeatures' x1000 turns tau back into the
// integer step k that DDPM's sinusoidal embedding expects.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/flow/flow_matching.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <span>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI {

enum class Prediction { Epsilon, Velocity };
enum class BetaSchedule { Linear, Cosine };
enum class DiffusionSampler { Ddpm, Ddim };

struct DiffusionConfig {
  int train_steps = 1000;                        // K
  BetaSchedule schedule = BetaSchedule::Linear;  // Ho et al.'s linear betas
  double beta_start = 1e-4;                      // linear: beta_0
  double beta_end = 0.02;                        // linear: beta_{K-1}
  double cosine_offset = 0.008;                  // cosine (Nichol & Dhariwal): s
  double max_beta = 0.999;                       // cosine: betas clipped here
  Prediction prediction = Prediction::Epsilon;
  DiffusionSampler sampler = DiffusionSampler::Ddpm;
  int steps = 1000;  // sampling steps in [1, K], "trailing" spacing (the first step is always k = K-1)
  double eta = 0.0;  // DDIM only: 0 deterministic, 1 the DDPM posterior variance
  double cfg_scale = 2.0;
  bool cfg = true;
  double p_uncond = 0.1;
};

// sample() reuses its buffers across calls (not const): one generator per thread.
template <class T>
class Diffusion : public detail::Generator<Diffusion<T>, T> {
 public:
  static constexpr const char* kName = "Diffusion";
  using Scalar = T;
  using Config = DiffusionConfig;

  explicit Diffusion(Config cfg = {}) : cfg_(std::move(cfg)) {
    validate();
    const int K = cfg_.train_steps;
    betas_.resize(static_cast<size_t>(K));
    if (cfg_.schedule == BetaSchedule::Linear) {
      for (int k = 0; k < K; ++k)
        betas_[static_cast<size_t>(k)] = cfg_.beta_start + (cfg_.beta_end - cfg_.beta_start) * k / (K - 1);
    } else {
      const double s = cfg_.cosine_offset, half_pi = 1.5707963267948966;
      auto f = [&](double u) {
        const double c = std::cos((u + s) / (1.0 + s) * half_pi);
        return c * c;
      };
      for (int k = 0; k < K; ++k)
        betas_[static_cast<size_t>(k)] = std::min(1.0 - f(double(k + 1) / K) / f(double(k) / K), cfg_.max_beta);
    }
    alpha_bar_.resize(static_cast<size_t>(K));
    double prod = 1.0;
    for (int k = 0; k < K; ++k) alpha_bar_[static_cast<size_t>(k)] = prod *= 1.0 - betas_[static_cast<size_t>(k)];
    // Trailing spacing k_i = round(K - i K / S) - 1: starts at the noisiest step K-1 for every S (the
    // "leading" spacing would start below it and never see the step the prior N(0, I) stands for).
    const int S = cfg_.steps;
    timesteps_.resize(static_cast<size_t>(S));
    for (int i = 0; i < S; ++i)
      timesteps_[static_cast<size_t>(i)] = static_cast<int>(std::lround(K - double(i) * K / S)) - 1;
  }

  const Config& config() const { return cfg_; }
  const std::vector<double>& betas() const { return betas_; }
  const std::vector<double>& alpha_bar() const { return alpha_bar_; }
  // The sampling steps, descending from K-1.
  const std::vector<int>& timesteps() const { return timesteps_; }
  int steps() const { return cfg_.steps; }
  int evaluations() const { return cfg_.steps; }
  double network_time(int k) const { return static_cast<double>(k) / cfg_.train_steps; }
  // The step k whose network time is tau (inverse of network_time).
  int step_of(double tau) const { return static_cast<int>(std::lround(tau * cfg_.train_steps)); }

  // ---- training ---------------------------------------------------------------------------------------
  // x0 [B*n, D] (the latent z1 of the flow) with `pad`, text [B*L, E]. Per sample: k ~ U{0..K-1}, then
  // the dropout uniform; then eps over the valid rows. Target eps or v per config.prediction.
  TrainingPair<T> training_pair(const Matrix<T>& x0, const Padding& pad, const Matrix<T>& text,
                                const Padding& text_pad, Rng& rng) const {
    TrainingPair<T> pair;
    std::vector<int> ks;
    detail::draw_pair_common(
        pair, x0, pad, text, text_pad, cfg_.p_uncond, rng,
        [&](Rng& r) {
          ks.push_back(static_cast<int>(r.below(static_cast<std::uint64_t>(cfg_.train_steps))));
          return network_time(ks.back());
        },
        "Diffusion::training_pair");
    pair.input.resize(x0.rows(), x0.cols());
    pair.target.resize(x0.rows(), x0.cols());
    for (Index b = 0; b < pad.batch; ++b) {
      const double ab = alpha_bar_[static_cast<size_t>(ks[static_cast<size_t>(b)])];
      const T a = static_cast<T>(std::sqrt(ab)), s = static_cast<T>(std::sqrt(1.0 - ab));
      const auto x = x0.middleRows(b * pad.time, pad.time);
      const auto eps = pair.noise.middleRows(b * pad.time, pad.time);
      pair.input.middleRows(b * pad.time, pad.time) = a * x + s * eps;
      if (cfg_.prediction == Prediction::Epsilon)
        pair.target.middleRows(b * pad.time, pad.time) = eps;
      else
        pair.target.middleRows(b * pad.time, pad.time) = a * eps - s * x;
    }
    zero_padding(pair.input, pad);
    zero_padding(pair.target, pad);
    return pair;
  }

  // ---- sampling: sample() and loss() (detail::Generator) ---------------------------------------------
  // From a given x_{K-1} [B*n, D]. `rng` may be null only for deterministic DDIM (eta = 0).
  //   x0_hat = (x - sqrt(1-ab) eps_hat) / sqrt(ab)      (epsilon)   or  sqrt(ab) x - sqrt(1-ab) v_hat   (v)
  //   eps_hat = (x - sqrt(ab) x0_hat) / sqrt(1-ab)                  or  sqrt(1-ab) x + sqrt(ab) v_hat
  // with ab = abar at the current step and ap = abar at the next (1 after the last), alpha = ab / ap:
  //   DDPM: x <- sqrt(ap)(1-alpha)/(1-ab) x0_hat + sqrt(alpha)(1-ap)/(1-ab) x + sqrt((1-ap)/(1-ab)(1-alpha)) z
  //   DDIM: x <- sqrt(ap) x0_hat + sqrt(1-ap-sigma^2) eps_hat + sigma z,  sigma = eta sqrt((1-ap)/(1-ab)(1-alpha))
  // DDIM with eta = 1 is the DDPM step (same mean and variance); the tests hold both to it.
  template <class Model, class OnStep = NoProgress>
  Matrix<T> sample_from(const Model& model, const Matrix<T>& text, const Padding& text_pad, const Padding& pad,
                        Matrix<T> x, Rng* rng = nullptr, OnStep&& on_step = {}) {
    pad.check_rows("Diffusion::sample x", x.rows());
    const bool stochastic = cfg_.sampler == DiffusionSampler::Ddpm || cfg_.eta > 0.0;
    if (stochastic && rng == nullptr)
      throw ConfigError("Diffusion::sample_from: DDPM and DDIM with eta > 0 need an Rng, got nullptr");
    std::vector<T> times;  // the network times of all steps
    times.reserve(timesteps_.size());
    for (int k : timesteps_) times.push_back(static_cast<T>(network_time(k)));
    for (Matrix<T>* m : {&out_, &x0_, &eps_, &noise_}) m->resize(x.rows(), x.cols());
    return detail::guided_sampling(
        model, text, text_pad, pad, std::move(x), cfg_, std::span<const T>(times), cfg_.steps,
        std::array<const Matrix<T>*, 4>{&out_, &x0_, &eps_, &noise_},
        [&](auto& guided, Matrix<T>& state, int i) { denoise_step(guided, state, i, pad, rng); },
        std::forward<OnStep>(on_step));
  }

 private:
  // Denoising step i (0-based) of x from k_i to the next step (formulas at sample_from).
  template <class Guided>
  void denoise_step(Guided& guided, Matrix<T>& x, int i, const Padding& pad, Rng* rng) {
    const int k = timesteps_[static_cast<size_t>(i)];
    const double ab = alpha_bar_[static_cast<size_t>(k)];
    const double ap = i + 1 < cfg_.steps ? alpha_bar_[static_cast<size_t>(timesteps_[static_cast<size_t>(i + 1)])] : 1.0;
    guided(x, static_cast<T>(network_time(k)), out_);
    const T a = static_cast<T>(std::sqrt(ab)), s = static_cast<T>(std::sqrt(1.0 - ab));
    if (cfg_.prediction == Prediction::Epsilon) {
      eps_ = out_;
      x0_ = (x - s * eps_) / a;
    } else {
      x0_ = a * x - s * out_;
      eps_ = s * x + a * out_;
    }
    const double alpha = ab / ap;
    const double var = (1.0 - ap) / (1.0 - ab) * (1.0 - alpha);  // DDPM posterior variance (beta tilde)
    double sd = 0.0;
    if (cfg_.sampler == DiffusionSampler::Ddpm) {
      sd = std::sqrt(std::max(var, 0.0));
      const T c0 = static_cast<T>(std::sqrt(ap) * (1.0 - alpha) / (1.0 - ab));
      const T cx = static_cast<T>(std::sqrt(alpha) * (1.0 - ap) / (1.0 - ab));
      x = c0 * x0_ + cx * x;
    } else {
      sd = cfg_.eta * std::sqrt(std::max(var, 0.0));
      const T c0 = static_cast<T>(std::sqrt(ap));
      const T ce = static_cast<T>(std::sqrt(std::max(1.0 - ap - sd * sd, 0.0)));
      x = c0 * x0_ + ce * eps_;
    }
    if (sd > 0.0) {
      detail::fill_gaussian(noise_, pad, *rng);
      x += static_cast<T>(sd) * noise_;
    }
  }

  void validate() const {
    const std::string who = "Diffusion";
    if (cfg_.train_steps < 2)
      throw ConfigError(who + ": train_steps must be >= 2, got " + std::to_string(cfg_.train_steps));
    if (cfg_.steps < 1 || cfg_.steps > cfg_.train_steps)
      throw ConfigError(who + ": steps must be in [1, train_steps = " + std::to_string(cfg_.train_steps) +
                                  "], got " + std::to_string(cfg_.steps));
    if (cfg_.schedule == BetaSchedule::Linear &&
        !(cfg_.beta_start > 0.0 && cfg_.beta_start <= cfg_.beta_end && cfg_.beta_end < 1.0))
      throw ConfigError(who + ": linear schedule needs 0 < beta_start <= beta_end < 1, got " +
                                  std::to_string(cfg_.beta_start) + ", " + std::to_string(cfg_.beta_end));
    if (cfg_.schedule == BetaSchedule::Cosine &&
        !(cfg_.cosine_offset > 0.0 && cfg_.max_beta > 0.0 && cfg_.max_beta < 1.0))
      throw ConfigError(who + ": cosine schedule needs cosine_offset > 0 and 0 < max_beta < 1, got " +
                                  std::to_string(cfg_.cosine_offset) + ", " + std::to_string(cfg_.max_beta));
    detail::check_probability(who, "eta", cfg_.eta);
    detail::check_guidance(who, cfg_.cfg_scale);
    detail::check_probability(who, "p_uncond", cfg_.p_uncond);
  }

  Config cfg_;
  std::vector<double> betas_, alpha_bar_;
  std::vector<int> timesteps_;
  Matrix<T> out_, x0_, eps_, noise_;  // [B*n, D] sampling buffers, reused across calls
};

}  // namespace fcm
