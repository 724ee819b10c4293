// Multi-view distillation inside stage 1 (paper §3.3 eq. 3, appendix E.1): the training-time state around
// fcm::MultiViewDistillation (repr/distill.hpp) that ties it to the autoencoder being trained.
//
// What is distilled: the latent branch ("In the latent branch, we apply multi-view distillation to regularize
// the continuous latent space", §1/§3.3), i.e. the per-latent-frame mean mu = W_mu E(x) + b_mu of the Gaussian
// branch. The teacher is the EMA of the encoder and of the mu head; the projection heads g_s, g_t and the
// EMA centre are the DINO parts. A representation without a latent branch (TokenOnly) has nothing to distill
// and runs no distillation (has_latent_branch<R> is false).
//
// One step (Autoencoder::forward_backward calls run()):
//   views    = make_views(x): 2 global views (the clean sequence) and L local views (crop 30-70%, warp, noise,
//              masked span), drawn from the step's Rng after the main forward's draws
//   teacher  = mu_t(x), evaluation mode, no gradient; both global views are the same clean sequence, so it is
//              computed once and used for both teacher views
//   student  = global views: the main reconstruction forward's own mu (same input, same dropout draw), so no
//              extra pass; local views: student encoder + mu head in training mode, one pass each
//   loss     = weight(step) * mean over the 2 * (2 + L) - 2 pairs of DINO's cross-entropy; gradients go back
//              through the student head, the mu head and the encoder and add to the reconstruction's
//   centre   <- EMA of the teacher logits (update_center, by the trainer after the optimiser step)
// After the optimiser step, Trainer calls update_teacher(): theta_t <- m theta_t + (1 - m) theta_s with DINO's
// cosine momentum 0.996 -> 1 over the stage's steps. With weight(step) == 0 (warm-up start, after the decay)
// nothing is computed; the teacher is still updated, so it stays the EMA of the student.
//
// The state (teacher encoder, teacher mu head, both heads, the centre) is a module of its own: the trainer
// saves it as distill.safetensors next to model.safetensors, so the model checkpoint holds only what
// inference needs, and a resumed run restores the teacher bit-exactly.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/repr/distill.hpp"
#include "fcm/repr/vae.hpp"
#include "fcm/train/config.hpp"

#include <cstdint>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::train {

// A representation whose latent branch exposes its mu head (Hybrid, LatentOnly with GaussianBranch).
template <class R>
concept HasLatentBranch = requires(R& r) { r.latent().mu_head(); };

inline ViewConfig view_config(const DistillConfig& d) {
  ViewConfig v;
  v.global_views = 2;  // the paper's two global views (both the clean sequence: see the file comment)
  v.local_views = d.local_views;
  v.crop_min = d.crop_min;
  v.crop_max = d.crop_max;
  v.warp_min = d.warp_min;
  v.warp_max = d.warp_max;
  v.noise_std = d.noise_std;
  v.mask_fraction = d.mask_fraction;
  v.global_noise_std = 0.0;  // required: the student's global views reuse the main forward
  return v;
}

inline MultiViewDistillationConfig distillation_config(const DistillConfig& d, double peak, std::int64_t total_steps) {
  MultiViewDistillationConfig c;
  c.out = d.prototypes;
  c.dino.teacher_temp = d.teacher_temp;
  c.dino.student_temp = d.student_temp;
  c.dino.center_momentum = d.center_momentum;
  c.weight = DistillWeightSchedule{peak, d.warmup_steps, d.hold_steps, d.decay_steps};
  c.teacher_momentum_base = d.teacher_momentum;
  c.teacher_momentum_final = 1.0;
  c.total_steps = total_steps;
  return c;
}

template <class T>
struct DistillResult {
  double value = 0;   // unweighted loss (0 when not computed)
  double weight = 0;  // lambda_dis at this step
  Matrix<T> dmu;      // [B*n, latent_dim] gradient on the main forward's mu (empty when not computed)
};

template <class T>
class Distiller {
 public:
  // encoder: the student encoder's configuration; latent_dim: the width of the distilled mu.
  Distiller(const MotionEncoderConfig& encoder, Index latent_dim, const DistillConfig& d, double peak,
            std::int64_t total_steps)
      : cfg_(d),
        views_(view_config(d)),
        teacher_encoder_(encoder),
        teacher_mu_(LinearConfig{encoder.d_model, latent_dim}),
        student_head_(head_config(d, latent_dim)),
        teacher_head_(head_config(d, latent_dim)),
        mv_(distillation_config(d, peak, total_steps)),
        center_("center", {1, d.prototypes}, Init::zeros()) {
    center_.value = Matrix<T>::Zero(1, d.prototypes);
    center_.grad = Matrix<T>::Zero(1, d.prototypes);
    center_.trainable = false;
    for_each_parameter<T>(teacher_encoder_, [](const std::string&, Parameter<T>& p) { p.trainable = false; });
    for_each_parameter<T>(teacher_mu_, [](const std::string&, Parameter<T>& p) { p.trainable = false; });
    for_each_parameter<T>(teacher_head_, [](const std::string&, Parameter<T>& p) { p.trainable = false; });
  }

  // The teacher starts as the student (DINO): call after the student is initialised or loaded, and before
  // the first step. initialize() of this module draws the student head.
  template <class Encoder>
  void start_teacher_from(Encoder& encoder, Linear<T>& mu_head) {
    copy_parameters<T, T>(teacher_encoder_, encoder);
    copy_parameters<T, T>(teacher_mu_, mu_head);
    copy_parameters<T, T>(teacher_head_, student_head_);
  }

  double weight(std::int64_t step) const { return mv_.weight(step); }

  // One step's distillation (see the file comment). encoder / mu_head: the student's; main_mu: mu of the
  // main forward on x [B*n, latent_dim] with `latent` = encoder.latent_padding(frames). Accumulates the
  // parameter gradients of the student head, the mu head and the encoder for the local views, and returns
  // the gradient on main_mu for the caller to send back through its own contexts.
  template <class Encoder>
  DistillResult<T> run(const Matrix<T>& x, const Padding& frames, const Matrix<T>& main_mu, const Padding& latent,
                       Encoder& encoder, Linear<T>& mu_head, Rng& rng, std::int64_t step) {
    DistillResult<T> out;
    out.weight = weight(step);
    teacher_logits_.clear();
    if (out.weight == 0.0) return out;
    const std::vector<View<T>> views = make_views(x, frames, views_, rng);

    Matrix<T> teacher = teacher_mu_.forward(teacher_encoder_.forward(x, frames, nullptr, nullptr), nullptr);
    zero_padding(teacher, latent);

    const size_t L = views.size() - 2;
    std::vector<typename Encoder::Context> enc_ctx(L);
    std::vector<typename Linear<T>::Context> mu_ctx(L);
    std::vector<Matrix<T>> student{main_mu, main_mu};
    std::vector<Padding> student_pad{latent, latent};
    for (size_t l = 0; l < L; ++l) {
      const View<T>& v = views[2 + l];
      Matrix<T> mu = mu_head.forward(encoder.forward(v.x, v.pad, &rng, &enc_ctx[l]), &mu_ctx[l]);
      student_pad.push_back(encoder.latent_padding(v.pad));
      zero_padding(mu, student_pad.back());
      student.push_back(std::move(mu));
    }

    mv_.center() = center_.value;
    const DistillStep<T> s = mv_.step(student_head_, teacher_head_, {teacher, teacher}, {latent, latent}, student,
                                      student_pad, out.weight);
    out.value = static_cast<double>(s.value);
    out.dmu = s.dfeatures[0] + s.dfeatures[1];
    for (size_t l = 0; l < L; ++l) encoder.backward(enc_ctx[l], mu_head.backward(mu_ctx[l], s.dfeatures[2 + l]));
    teacher_logits_ = s.teacher_out;
    return out;
  }

  // The teacher logits of the last run() per global view ([B, K]; empty when its weight was 0), for the centre
  // update after the step (data-parallel training merges the shards' first).
  const std::vector<Matrix<T>>& teacher_logits() const { return teacher_logits_; }

  // c <- m c + (1 - m) mean of the teacher logits (DINO's centre). Called after the optimiser step: only the
  // next step's loss reads the centre.
  void update_center(const std::vector<Matrix<T>>& teacher) {
    mv_.center() = center_.value;
    mv_.update_center(teacher);
    center_.value = mv_.center();
  }

  // After the optimiser step of `step` (0-based): the EMA teacher follows the student.
  template <class Encoder>
  void update_teacher(Encoder& encoder, Linear<T>& mu_head, std::int64_t step) {
    const double m = mv_.teacher_momentum(step);
    fcm::update_teacher<T>(teacher_encoder_, encoder, m);
    fcm::update_teacher<T>(teacher_mu_, mu_head, m);
    fcm::update_teacher<T>(teacher_head_, student_head_, m);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    teacher_encoder_.visit_parameters(f, prefix + "teacher_encoder.");
    teacher_mu_.visit_parameters(f, prefix + "teacher_mu.");
    student_head_.visit_parameters(f, prefix + "student_head.");
    teacher_head_.visit_parameters(f, prefix + "teacher_head.");
    f(prefix + center_.name, center_);
  }

  const DistillConfig& config() const { return cfg_; }
  const Matrix<T>& center() const { return center_.value; }
  ProjectionHead<T>& student_head() { return student_head_; }

 private:
  static ProjectionHeadConfig head_config(const DistillConfig& d, Index in) {
    ProjectionHeadConfig h;
    h.in = in;
    h.hidden = d.head_hidden;
    h.bottleneck = d.head_bottleneck;
    h.out = d.prototypes;
    return h;
  }

  DistillConfig cfg_;
  ViewConfig views_;
  MotionEncoder<T> teacher_encoder_;
  Linear<T> teacher_mu_;
  ProjectionHead<T> student_head_;
  ProjectionHead<T> teacher_head_;
  MultiViewDistillation<T> mv_;
  Parameter<T> center_;
  std::vector<Matrix<T>> teacher_logits_;
};

}  // namespace fcm::train
