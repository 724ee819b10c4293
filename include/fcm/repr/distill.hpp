// Multi-view teacher-student self-distillation of the latent branch (paper §3.3 eq. 3, appendix E.1
// "Dynamic Distillation Loss"), after DINO (Caron et al. 2021; facts in ml-anchors §9):
//
//   * make_views: 2 global views (the full sequence) and 4 local views (a crop of 30-70% of each sample's
//     length, time-warped, with Gaussian noise and a masked span) of a batch of motion features.
//   * ProjectionHead: masked mean pooling (eq. 27) of per-frame encoder features -> DINOHead (MLP with GELU,
//     L2-normalised bottleneck, weight-normalised prototype layer without bias).
//   * MultiViewDistillation: DINO's cross-entropy averaged over (teacher global view i, student view v != i),
//     the EMA centre, the loss-weight schedule (warmup -> hold -> decay to 0) and the teacher momentum.
//   * update_teacher: theta_t <- m theta_t + (1 - m) theta_s over two modules' named parameters.
//
// The encoder is not part of this file: the API takes per-frame features [B*n, d] + Padding produced by any
// encoder and returns the gradients with respect to the student's features. Choices the paper leaves open
// are recorded in docs/repr.md, "Multi-view distillation".
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/nn/activation.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/nn/loss.hpp"
#include "fcm/nn/pooling.hpp"
#include "fcm/nn/resample.hpp"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

// ---------------------------------------------------------------------------------------------------------
// Views
// ---------------------------------------------------------------------------------------------------------

struct ViewConfig {
  Index global_views = 2;
  Index local_views = 4;
  double crop_min = 0.3;  // local crop length, as a fraction of the sample's length (appendix E.1)
  double crop_max = 0.7;
  double warp_min = 0.8;  // time-warp length factor, drawn log-uniformly so speed-up and slow-down are
  double warp_max = 1.25;  // equally likely (0.8 = 1 / 1.25)
  double noise_std = 0.05;  // in the units of the (normalised) features
  double mask_fraction = 0.2;  // one contiguous span of round(fraction * length) frames is zeroed
  double global_noise_std = 0.0;  // global views are the clean sequence unless asked otherwise
  Index min_frames = 4;  // a crop or warped view keeps at least this many frames (one latent frame at 4x)
};

// One view of a batch: a padded [B*T_v, D] batch of its own length T_v, and what was drawn for each sample.
template <class T>
struct View {
  Matrix<T> x;  // [B*T_v, D], padded rows zero
  Padding pad;
  bool global = false;
  std::vector<Index> crop_start;   // first source frame of the crop (0 for a global view)
  std::vector<Index> crop_length;  // frames taken from the source (the sample's length for a global view)
  std::vector<double> warp;        // drawn length factor (1 for a global view)
  std::vector<Index> mask_start;   // first zeroed frame of the view (0 with mask_length 0 if none)
  std::vector<Index> mask_length;
};

namespace detail {
inline void check_view_config(const ViewConfig& c) {
  auto bad = [](const std::string& what) { return ShapeError("make_views: " + what); };
  if (c.global_views < 1 || c.local_views < 0)
    throw bad("need global_views >= 1 and local_views >= 0, got " + std::to_string(c.global_views) + " and " +
              std::to_string(c.local_views));
  if (!(c.crop_min > 0.0 && c.crop_min <= c.crop_max && c.crop_max <= 1.0))
    throw bad("need 0 < crop_min <= crop_max <= 1, got " + std::to_string(c.crop_min) + " and " +
              std::to_string(c.crop_max));
  if (!(c.warp_min > 0.0 && c.warp_min <= c.warp_max))
    throw bad("need 0 < warp_min <= warp_max, got " + std::to_string(c.warp_min) + " and " +
              std::to_string(c.warp_max));
  if (!(c.noise_std >= 0.0) || !(c.global_noise_std >= 0.0))
    throw bad("noise_std and global_noise_std must be >= 0");
  if (!(c.mask_fraction >= 0.0 && c.mask_fraction < 1.0))
    throw bad("mask_fraction must be in [0, 1), got " + std::to_string(c.mask_fraction));
  if (c.min_frames < 1) throw bad("min_frames must be >= 1, got " + std::to_string(c.min_frames));
}

inline Index round_index(double v) { return static_cast<Index>(std::llround(v)); }
}  // namespace detail

// x [B*T, D] (normalised features, so a zero frame is the dataset's mean pose) with pad -> the
// global_views + local_views views, globals first (so student view i < global_views is teacher view i).
// Every random number comes from rng, in a fixed order: for each view, for each sample (sample b's from
// rng.sample(b), so with per-sample streams a sample's views do not depend on the rest of the batch).
template <class T>
std::vector<View<T>> make_views(const Matrix<T>& x, const Padding& pad, const ViewConfig& cfg, Rng& rng) {
  detail::check_view_config(cfg);
  pad.check_rows("make_views input", x.rows());
  const Index B = pad.batch, D = x.cols();
  std::vector<View<T>> views;
  views.reserve(static_cast<size_t>(cfg.global_views + cfg.local_views));

  for (Index g = 0; g < cfg.global_views; ++g) {
    View<T> v;
    v.global = true;
    v.x = x;
    zero_padding(v.x, pad);
    v.pad = pad;
    for (Index b = 0; b < B; ++b) {
      v.crop_start.push_back(0);
      v.crop_length.push_back(pad.length(b));
      v.warp.push_back(1.0);
      v.mask_start.push_back(0);
      v.mask_length.push_back(0);
      if (cfg.global_noise_std > 0.0)
        for (Index r = b * pad.time; r < b * pad.time + pad.length(b); ++r)
          for (Index c = 0; c < D; ++c) v.x(r, c) += static_cast<T>(rng.sample(b).normal(0.0, cfg.global_noise_std));
    }
    views.push_back(std::move(v));
  }

  const double log_lo = std::log(cfg.warp_min), log_hi = std::log(cfg.warp_max);
  for (Index l = 0; l < cfg.local_views; ++l) {
    View<T> v;
    std::vector<Matrix<T>> samples(static_cast<size_t>(B));
    std::vector<Index> lengths(static_cast<size_t>(B), 0);
    for (Index b = 0; b < B; ++b) {
      const Index len = pad.length(b);
      Index crop = 0, start = 0, out = 0, mstart = 0, mlen = 0;
      double warp = 1.0;
      if (len > 0) {
        const double frac = rng.sample(b).uniform(cfg.crop_min, cfg.crop_max);
        const Index floor_len = std::min(cfg.min_frames, len);
        crop = std::clamp(detail::round_index(frac * static_cast<double>(len)), floor_len, len);
        start = static_cast<Index>(rng.sample(b).below(static_cast<std::uint64_t>(len - crop + 1)));
        warp = std::exp(rng.sample(b).uniform(log_lo, log_hi));
        out = std::max(std::min(cfg.min_frames, crop), detail::round_index(warp * static_cast<double>(crop)));
        const Matrix<T> w = resample_weights(ResampleMode::Linear, crop, out).template cast<T>();
        Matrix<T> s(out, D);
        s.noalias() = w * x.middleRows(b * pad.time + start, crop);
        if (cfg.noise_std > 0.0)
          for (Index i = 0; i < s.size(); ++i) s.data()[i] += static_cast<T>(rng.sample(b).normal(0.0, cfg.noise_std));
        mlen = detail::round_index(cfg.mask_fraction * static_cast<double>(out));
        if (mlen > 0) {
          mstart = static_cast<Index>(rng.sample(b).below(static_cast<std::uint64_t>(out - mlen + 1)));
          s.middleRows(mstart, mlen).setZero();
        }
        samples[static_cast<size_t>(b)] = std::move(s);
      }
      lengths[static_cast<size_t>(b)] = out;
      v.crop_start.push_back(start);
      v.crop_length.push_back(crop);
      v.warp.push_back(warp);
      v.mask_start.push_back(mstart);
      v.mask_length.push_back(mlen);
    }
    const Index tv = lengths.empty() ? 0 : *std::max_element(lengths.begin(), lengths.end());
    v.pad = Padding(tv, lengths);
    v.x = Matrix<T>::Zero(B * tv, D);
    for (Index b = 0; b < B; ++b)
      if (lengths[static_cast<size_t>(b)] > 0)
        v.x.middleRows(b * tv, lengths[static_cast<size_t>(b)]) = samples[static_cast<size_t>(b)];
    views.push_back(std::move(v));
  }
  return views;
}

// ---------------------------------------------------------------------------------------------------------
// Projection head
// ---------------------------------------------------------------------------------------------------------

struct ProjectionHeadConfig {
  Index in = 0;           // per-frame feature width of the encoder
  Index hidden = 256;
  Index bottleneck = 64;
  Index out = 1024;       // prototypes K
  Index layers = 3;       // MLP Linear layers before the bottleneck normalisation (DINO: 3)
  bool norm_last_layer = true;  // weight-normalised prototypes with the norm fixed at 1 (DINO's default)
  GeluForm activation = GeluForm::Erf;  // DINOHead uses nn.GELU()
  double pool_eps = 1e-6;   // eq. 27's epsilon
  double l2_eps = 1e-12;    // F.normalize's
  double init_std = 0.02;   // DINO's trunc_normal_(std=.02), untruncated here; biases start at 0
};

// Parameter names follow torch's DINOHead state dict: mlp.0, mlp.2, ... (Linear layers of the Sequential,
// GELUs between them) and last_layer.weight_v (weight_norm's direction; its fixed g = 1 is not stored), or
// last_layer.weight for the plain Linear.
template <class T>
class ProjectionHead {
 public:
  struct Context {
    typename MaskedMeanPool<T>::Context pool;
    std::vector<typename Linear<T>::Context> fc;
    std::vector<typename Gelu<T>::Context> act;
    Matrix<T> h;                   // [B, bottleneck], normalised: the last layer's input
    detail::ColumnVector<T> norm;  // [B], max(||bottleneck||, eps)
    std::vector<bool> clamped;     // rows whose norm was below eps (gradient is then dy / eps)
  };

  ProjectionHead() = default;
  explicit ProjectionHead(const ProjectionHeadConfig& cfg)
      : cfg_(cfg), pool_(MaskedMeanPoolConfig{cfg.pool_eps}), act_(cfg.activation) {
    if (cfg.in <= 0 || cfg.bottleneck <= 0 || cfg.out <= 0 || cfg.layers < 1 || (cfg.layers > 1 && cfg.hidden <= 0))
      throw ShapeError("ProjectionHead: need in, bottleneck, out > 0, layers >= 1 and hidden > 0 when layers > 1, got in=" +
                       std::to_string(cfg.in) + " hidden=" + std::to_string(cfg.hidden) +
                       " bottleneck=" + std::to_string(cfg.bottleneck) + " out=" + std::to_string(cfg.out) +
                       " layers=" + std::to_string(cfg.layers));
    for (Index j = 0; j < cfg.layers; ++j) {
      const Index i = j == 0 ? cfg.in : cfg.hidden;
      const Index o = j == cfg.layers - 1 ? cfg.bottleneck : cfg.hidden;
      fc_.emplace_back(LinearConfig{i, o});
      fc_.back().weight().init = Init::normal(cfg.init_std);
    }
    last_ = Parameter<T>(cfg.norm_last_layer ? "weight_v" : "weight", {cfg.out, cfg.bottleneck},
                         Init::normal(cfg.init_std));
  }

  // features [B*n, in] with pad -> logits [B, out]. Padded rows never contribute.
  Matrix<T> forward(const Matrix<T>& features, const Padding& pad, Context* ctx = nullptr) const {
    require_shape("ProjectionHead.forward features", features.rows(), features.cols(), -1, cfg_.in);
    pad.check_rows("ProjectionHead.forward features", features.rows());
    if (ctx) {
      ctx->fc.assign(fc_.size(), {});
      ctx->act.assign(fc_.size() - 1, {});
    }
    Matrix<T> z = pool_.forward(features, pad, ctx ? &ctx->pool : nullptr);
    for (size_t j = 0; j < fc_.size(); ++j) {
      z = fc_[j].forward(z, ctx ? &ctx->fc[j] : nullptr);
      if (j + 1 < fc_.size()) z = act_.forward(z, ctx ? &ctx->act[j] : nullptr);
    }
    const T eps = static_cast<T>(cfg_.l2_eps);
    detail::ColumnVector<T> norm = z.rowwise().norm();
    std::vector<bool> clamped(static_cast<size_t>(z.rows()));
    for (Index r = 0; r < z.rows(); ++r) {
      clamped[static_cast<size_t>(r)] = !(norm(r) > eps);
      if (clamped[static_cast<size_t>(r)]) norm(r) = eps;
      z.row(r) /= norm(r);
    }
    Matrix<T> y(z.rows(), cfg_.out);
    y.noalias() = z * last_weight().transpose();
    if (ctx) {
      ctx->h = std::move(z);
      ctx->norm = std::move(norm);
      ctx->clamped = std::move(clamped);
    }
    return y;
  }

  // dy [B, out] -> d features [B*n, in] (zero on padded rows); accumulates every parameter gradient.
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) {
    require_shape("ProjectionHead.backward gradient", dy.rows(), dy.cols(), ctx.h.rows(), cfg_.out);
    const Matrix<T> w = last_weight();
    Matrix<T> dw(cfg_.out, cfg_.bottleneck);
    dw.noalias() = dy.transpose() * ctx.h;
    if (cfg_.norm_last_layer) {
      // W = V / ||V||_row: dV = (dW - W rowdot(W, dW)) / ||V||_row
      const detail::ColumnVector<T> vn = last_.value.rowwise().norm();
      const detail::ColumnVector<T> proj = (w.array() * dw.array()).rowwise().sum().matrix();
      Matrix<T> dv = dw - (w.array().colwise() * proj.array()).matrix();
      dv.array().colwise() /= vn.array();
      last_.grad += dv;
    } else {
      last_.grad += dw;
    }
    Matrix<T> dh(dy.rows(), cfg_.bottleneck);
    dh.noalias() = dy * w;
    // h = z / |z|: dz = (dh - h (h . dh)) / |z|, or dh / eps where the norm was clamped (F.normalize's)
    for (Index r = 0; r < dh.rows(); ++r) {
      if (!ctx.clamped[static_cast<size_t>(r)]) dh.row(r) -= ctx.h.row(r) * ctx.h.row(r).dot(dh.row(r));
      dh.row(r) /= ctx.norm(r);
    }
    Matrix<T> g = std::move(dh);
    for (size_t j = fc_.size(); j-- > 0;) {
      if (j + 1 < fc_.size()) g = act_.backward(ctx.act[j], g);
      g = fc_[j].backward(ctx.fc[j], g);
    }
    return pool_.backward(ctx.pool, g);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    for (size_t j = 0; j < fc_.size(); ++j) fc_[j].visit_parameters(f, prefix + "mlp." + std::to_string(2 * j) + ".");
    f(prefix + "last_layer." + last_.name, last_);
  }

  // The effective prototype matrix [out, bottleneck] (rows of unit norm when norm_last_layer).
  Matrix<T> last_weight() const {
    if (!cfg_.norm_last_layer) return last_.value;
    const detail::ColumnVector<T> vn = last_.value.rowwise().norm();
    return (last_.value.array().colwise() / vn.array()).matrix();
  }

  const ProjectionHeadConfig& config() const { return cfg_; }
  Linear<T>& layer(Index j) { return fc_.at(static_cast<size_t>(j)); }
  Parameter<T>& last_layer() { return last_; }

 private:
  ProjectionHeadConfig cfg_;
  MaskedMeanPool<T> pool_;
  Gelu<T> act_{GeluForm::Erf};
  std::vector<Linear<T>> fc_;
  Parameter<T> last_;
};

// ---------------------------------------------------------------------------------------------------------
// Schedules
// ---------------------------------------------------------------------------------------------------------

// lambda_dis(step), appendix E.1: linear warmup 0 -> peak over warmup_steps, peak for hold_steps, linear
// decay to 0 over decay_steps, then 0. The step counts are ours (the paper gives only the shape and 0.02).
struct DistillWeightSchedule {
  double peak = 0.02;
  std::int64_t warmup_steps = 2000;
  std::int64_t hold_steps = 20000;
  std::int64_t decay_steps = 10000;

  double operator()(std::int64_t step) const {
    if (step < 0 || warmup_steps < 0 || hold_steps < 0 || decay_steps < 0 || !(peak >= 0.0))
      throw ShapeError("DistillWeightSchedule: step, step counts and peak must be >= 0, got step " +
                       std::to_string(step));
    if (step < warmup_steps) return peak * static_cast<double>(step) / static_cast<double>(warmup_steps);
    step -= warmup_steps;
    if (step < hold_steps) return peak;
    step -= hold_steps;
    if (step < decay_steps) return peak * (1.0 - static_cast<double>(step) / static_cast<double>(decay_steps));
    return 0.0;
  }
};

// DINO's teacher momentum: m(s) = final - (final - base) (1 + cos(pi s / total)) / 2, i.e. base at s = 0 and
// final at s >= total (DINO's utils.cosine_scheduler over all iterations).
inline double teacher_momentum(std::int64_t step, std::int64_t total_steps, double base = 0.996, double final_ = 1.0) {
  if (total_steps <= 0 || step < 0)
    throw ShapeError("teacher_momentum: need total_steps > 0 and step >= 0, got step " + std::to_string(step) +
                     " total_steps " + std::to_string(total_steps));
  if (step >= total_steps) return final_;
  return final_ + 0.5 * (base - final_) *
                      (1.0 + std::cos(3.141592653589793 * static_cast<double>(step) / static_cast<double>(total_steps)));
}

// theta_teacher <- m theta_teacher + (1 - m) theta_student over every parameter, matched by name and shape
// (the teacher receives no gradients; start it with copy_parameters). Works for any two module trees of the
// same structure: the encoder and its projection head alike. fcm::Ema does the same with a shadow map.
template <class T, class Teacher, class Student>
void update_teacher(Teacher& teacher, Student& student, double momentum) {
  if (!(momentum >= 0.0 && momentum <= 1.0))
    throw ShapeError("update_teacher: momentum must be in [0, 1], got " + std::to_string(momentum));
  auto t = named_parameters<T>(teacher);
  auto s = named_parameters<T>(student);
  if (t.size() != s.size())
    throw ShapeError("update_teacher: teacher has " + std::to_string(t.size()) + " parameters, student " +
                     std::to_string(s.size()));
  const T m = static_cast<T>(momentum), om = static_cast<T>(1.0 - momentum);
  for (size_t i = 0; i < t.size(); ++i) {
    Matrix<T>& tv = t[i].second->value;
    const Matrix<T>& sv = s[i].second->value;
    if (t[i].first != s[i].first || tv.rows() != sv.rows() || tv.cols() != sv.cols())
      throw ShapeError("update_teacher: parameter " + std::to_string(i) + " is '" + t[i].first + "' " + shape_of(tv) +
                       " in the teacher but '" + s[i].first + "' " + shape_of(sv) + " in the student");
    tv = tv * m + sv * om;
  }
}

// ---------------------------------------------------------------------------------------------------------
// The multi-view loss
// ---------------------------------------------------------------------------------------------------------

struct MultiViewDistillationConfig {
  Index out = 1024;  // prototypes K, the heads' output width
  DinoLossConfig dino{};  // teacher 0.04, student 0.07, centre momentum 0.9 (appendix E.1, DINO)
  DistillWeightSchedule weight{};
  double teacher_momentum_base = 0.996;
  double teacher_momentum_final = 1.0;
  std::int64_t total_steps = 100000;  // length of the teacher momentum cosine
};

template <class T>
struct DistillLoss {
  T value = T(0);                 // mean over the pairs of dino_loss (unweighted)
  std::vector<Matrix<T>> grad;    // d (weight * value) / d student logits, one [B, K] per student view
  Index pairs = 0;
};

template <class T>
struct DistillStep {
  T value = T(0);                       // unweighted, as DistillLoss::value
  std::vector<Matrix<T>> dfeatures;     // d (weight * value) / d student features, one per student view
  std::vector<Matrix<T>> teacher_out;   // teacher logits per global view, for update_center
  std::vector<Matrix<T>> student_out;
};

template <class T>
class MultiViewDistillation {
 public:
  explicit MultiViewDistillation(const MultiViewDistillationConfig& cfg = {})
      : cfg_(cfg), center_(Matrix<T>::Zero(1, cfg.out)) {
    if (cfg.out <= 0) throw ShapeError("MultiViewDistillation: out must be positive, got " + std::to_string(cfg.out));
  }

  // teacher: G logits [B, K] (global views); student: V >= G logits [B, K], globals first, so student view i
  // is the same crop as teacher view i and that pair is skipped (DINO). value = mean over the G * V - G pairs.
  // counted > 0: the rows are one shard of a batch of that many samples (dino_loss).
  DistillLoss<T> loss(const std::vector<Matrix<T>>& teacher, const std::vector<Matrix<T>>& student,
                      double weight = 1.0, Index counted = 0) const {
    const size_t G = teacher.size(), V = student.size();
    if (G == 0 || V < G || (V == G && G < 2))
      throw ShapeError("MultiViewDistillation.loss: need at least one teacher view and student views >= teacher views "
                       "with at least one pair, got " + std::to_string(G) + " teacher and " + std::to_string(V) +
                       " student views");
    for (size_t v = 0; v < V; ++v)
      require_shape("MultiViewDistillation.loss student view " + std::to_string(v), student[v].rows(),
                    student[v].cols(), teacher[0].rows(), cfg_.out);
    for (size_t i = 0; i < G; ++i)
      require_shape("MultiViewDistillation.loss teacher view " + std::to_string(i), teacher[i].rows(),
                    teacher[i].cols(), teacher[0].rows(), cfg_.out);
    DistillLoss<T> out;
    out.pairs = static_cast<Index>(G * V - G);
    out.grad.assign(V, Matrix<T>::Zero(teacher[0].rows(), cfg_.out));
    const T scale = static_cast<T>(weight / static_cast<double>(out.pairs));
    double total = 0.0;
    for (size_t i = 0; i < G; ++i)
      for (size_t v = 0; v < V; ++v) {
        if (v == i) continue;
        const Loss<T> l = dino_loss<T>(teacher[i], student[v], center_, cfg_.dino, counted);
        total += static_cast<double>(l.value);
        out.grad[v] += l.grad * scale;
      }
    out.value = static_cast<T>(total / static_cast<double>(out.pairs));
    return out;
  }

  // The whole student path for one step: both heads on per-frame features, the pair-averaged loss, and its
  // gradient (times weight) back through the student head, whose parameter gradients accumulate. The
  // teacher head runs without a context (stop-gradient). Features: [B*n_v, in] with that view's Padding.
  DistillStep<T> step(ProjectionHead<T>& student_head, const ProjectionHead<T>& teacher_head,
                      const std::vector<Matrix<T>>& teacher_features, const std::vector<Padding>& teacher_pads,
                      const std::vector<Matrix<T>>& student_features, const std::vector<Padding>& student_pads,
                      double weight = 1.0) const {
    if (teacher_features.size() != teacher_pads.size() || student_features.size() != student_pads.size())
      throw ShapeError("MultiViewDistillation.step: one Padding per view is needed, got " +
                       std::to_string(teacher_features.size()) + " teacher features / " +
                       std::to_string(teacher_pads.size()) + " paddings and " + std::to_string(student_features.size()) +
                       " student features / " + std::to_string(student_pads.size()) + " paddings");
    DistillStep<T> out;
    for (size_t i = 0; i < teacher_features.size(); ++i)
      out.teacher_out.push_back(teacher_head.forward(teacher_features[i], teacher_pads[i]));
    std::vector<typename ProjectionHead<T>::Context> ctx(student_features.size());
    for (size_t v = 0; v < student_features.size(); ++v)
      out.student_out.push_back(student_head.forward(student_features[v], student_pads[v], &ctx[v]));
    DistillLoss<T> l = loss(out.teacher_out, out.student_out, weight, teacher_pads.at(0).counted_batch());
    out.value = l.value;
    for (size_t v = 0; v < student_features.size(); ++v) out.dfeatures.push_back(student_head.backward(ctx[v], l.grad[v]));
    return out;
  }

  // c <- m c + (1 - m) mean over all teacher rows of all global views (DINO centres on the concatenation).
  void update_center(const std::vector<Matrix<T>>& teacher) {
    if (teacher.empty()) throw ShapeError("MultiViewDistillation.update_center: no teacher views");
    Index rows = 0;
    for (const auto& t : teacher) rows += t.rows();
    Matrix<T> all(rows, cfg_.out);
    Index r = 0;
    for (size_t i = 0; i < teacher.size(); ++i) {
      require_shape("MultiViewDistillation.update_center teacher view " + std::to_string(i), teacher[i].rows(),
                    teacher[i].cols(), -1, cfg_.out);
      all.middleRows(r, teacher[i].rows()) = teacher[i];
      r += teacher[i].rows();
    }
    update_dino_center(center_, all, cfg_.dino.center_momentum);
  }

  double weight(std::int64_t step) const { return cfg_.weight(step); }
  double teacher_momentum(std::int64_t step) const {
    return fcm::teacher_momentum(step, cfg_.total_steps, cfg_.teacher_momentum_base, cfg_.teacher_momentum_final);
  }

  const Matrix<T>& center() const { return center_; }
  Matrix<T>& center() { return center_; }  // for checkpoints
  const MultiViewDistillationConfig& config() const { return cfg_; }

 private:
  MultiViewDistillationConfig cfg_;
  Matrix<T> center_;  // [1, K], zeros at start (DINO)
};

}  // namespace fcm
