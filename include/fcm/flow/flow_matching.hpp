// Rectified-flow generator of the flow head (paper §3.4, appendix E.4): training pairs on the linear path,
// the masked flow-matching loss, and ODE sampling from N(0, I) with classifier-free guidance.
//
//   training:  z0 ~ N(0, I), t ~ policy, z_t = t z1 + (1 - t) z0, target u = z1 - z0      (eqs. 5-7, 28)
//   sampling:  z(0) ~ N(0, I), dz/dt = v_u + s (v_c - v_u) integrated 0 -> 1 by the Solver   (eq. 29)
// t = 0 is noise and t = 1 is data. The network receives t in [0, 1] as is (TimestepFeatures scales it).
//
// The pieces shared with the diffusion baseline (diffusion.hpp) live here too: the VelocityModel concept,
// the guided 2B-batch evaluator, TrainingPair and the progress callback, so that Table 4's flow-vs-diffusion
// comparison is a change of the generator type and nothing else.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/flow/solver.hpp"
#include "fcm/nn/loss.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <concepts>
#include <cstdint>
#include <span>
#include <string>
#include <type_traits>
#include <utility>
#include <variant>
#include <vector>

namespace fcm::inline FCM_ABI {

// ---------------------------------------------------------------------------------------------------------
// The velocity-model interface (inference part). The network is FlowTransformer; any type with these two
// members works:
//   model.prepare(text [B*L, E], text_pad) const -> Cond            // per-batch text work, once per sampling
//   model.velocity(z [B*n, D], pad, t [B, 1], const Cond&, out [B*n, D]) const
// velocity() must treat the samples of a batch independently (true of a transformer without batch
// statistics): the guided evaluator stacks the conditional and unconditional halves into one batch.

namespace detail {

template <class M, class T>
concept ModelPrepare = requires(const M& m, const Matrix<T>& text, const Padding& text_pad) {
  { m.prepare(text, text_pad) } -> std::move_constructible;
};

template <class M, class T>
using model_cond_t = std::remove_cvref_t<decltype(std::declval<const M&>().prepare(
    std::declval<const Matrix<T>&>(), std::declval<const Padding&>()))>;

template <class M, class T>
concept ModelVelocity = ModelPrepare<M, T> && requires(const M& m, const Matrix<T>& z, const Padding& pad,
                                                       const Matrix<T>& t, const model_cond_t<M, T>& c,
                                                       Matrix<T>& out) { m.velocity(z, pad, t, c, out); };

}  // namespace detail

template <class M, class T>
concept VelocityModel = detail::ModelPrepare<M, T> && detail::ModelVelocity<M, T>;

// Optional members a model may add for speed; the sampler uses them when present (FlowTransformer has both):
//   typename Model::Workspace + velocity(z, pad, t, cond, out, Workspace&) const   // reused buffers
//   prepare_times(Cond&, std::span<const T> times) const   // precompute what depends only on t and the text
namespace detail {

template <class M, class T>
concept ModelWorkspace = ModelPrepare<M, T> && requires { typename M::Workspace; } &&
                         std::default_initializable<typename M::Workspace> &&
                         requires(const M& m, const Matrix<T>& z, const Padding& pad, const Matrix<T>& t,
                                  const model_cond_t<M, T>& c, Matrix<T>& out, typename M::Workspace& ws) {
                           m.velocity(z, pad, t, c, out, ws);
                         };

template <class M, class T>
concept ModelPrepareTimes = ModelPrepare<M, T> && requires(const M& m, model_cond_t<M, T>& c, std::span<const T> times) {
  m.prepare_times(c, times);
};

template <class M, class T, bool = ModelWorkspace<M, T>>
struct model_workspace {
  using type = std::monostate;
};
template <class M, class T>
struct model_workspace<M, T, true> {
  using type = typename M::Workspace;
};

// The first broken clause of the VelocityModel contract as one sentence; always true, like check_solver.
template <class M, class T>
constexpr bool check_model() {
  if constexpr (!ModelPrepare<M, T>)
    static_assert(ModelPrepare<M, T>,
                  "the model needs prepare(text, text_pad) const taking (const Matrix<T>& [B*L, E], const "
                  "Padding&) and returning the prepared text condition by value; see docs/flow-sampling.md");
  else
    static_assert(ModelVelocity<M, T>,
                  "the model needs velocity(z, pad, t, cond, out) const taking (const Matrix<T>& [B*n, D], "
                  "const Padding&, const Matrix<T>& [B, 1], const Cond& from prepare(), Matrix<T>& out "
                  "[B*n, D]); see docs/flow-sampling.md");
  return true;
}

}  // namespace detail

// ---------------------------------------------------------------------------------------------------------
// Classifier-free guidance on one batch.
//
// The unconditional input is the same text with every feature zeroed (paper E.4) and the same text padding,
// exactly what condition dropout trains. With guidance on, prepare() runs once on the 2B text batch
// [text; 0] and each evaluation copies z into both halves of a 2B buffer, so the network sees one batch of
// 2B; the result is out = v_u + s (v_c - v_u). With guidance off (or s == 1, where it equals v_c exactly)
// the batch is B.
template <class T, class Model>
class GuidedModel {
  static_assert(detail::check_model<Model, T>());

 public:
  using Cond = detail::model_cond_t<Model, T>;

  GuidedModel(const Model& model, const Matrix<T>& text, const Padding& text_pad, const Padding& pad, Index dim,
              double scale, bool guidance)
      : model_(model),
        pad_(pad),
        dim_(dim),
        scale_(scale),
        stacked_(guidance && scale != 1.0),
        cond_(prepare(model, text, text_pad, pad, stacked_)) {
    if (!std::isfinite(scale)) throw ConfigError("GuidedModel: guidance scale must be finite");
    if (dim < 1) throw ShapeError("GuidedModel: latent dim must be >= 1, got " + std::to_string(dim));
    const Index n = pad.rows();
    if (stacked_) {
      pad2_ = Padding(pad.time, twice(pad.lengths));
      z2_.resize(2 * n, dim);
      v2_.resize(2 * n, dim);
      t_.resize(2 * pad.batch, 1);
    } else {
      t_.resize(pad.batch, 1);
    }
  }

  bool stacked() const { return stacked_; }
  const Cond& condition() const { return cond_; }

  // The times the solver will evaluate at, when the model can precompute their time-only work (else a no-op).
  void prepare_times(std::span<const T> times) {
    if constexpr (detail::ModelPrepareTimes<Model, T>) model_.prepare_times(cond_, times);
  }

  // out [B*n, D] = guided model output at (z [B*n, D], t). Shapes are compared before any message is built:
  // a std::string made per call would be a heap allocation inside the solver loop.
  void operator()(const Matrix<T>& z, T t, Matrix<T>& out) {
    if (z.rows() != pad_.rows() || z.cols() != dim_)
      require_shape("GuidedModel z", z.rows(), z.cols(), pad_.rows(), dim_);
    t_.setConstant(t);
    if (!stacked_) {
      out.resize(z.rows(), z.cols());
      evaluate(z, pad_, out);
      if (out.rows() != z.rows() || out.cols() != z.cols())
        require_shape("GuidedModel: model.velocity output", out.rows(), out.cols(), z.rows(), z.cols());
      return;
    }
    const Index n = z.rows();
    z2_.topRows(n) = z;
    z2_.bottomRows(n) = z;
    evaluate(z2_, pad2_, v2_);
    if (v2_.rows() != 2 * n || v2_.cols() != z.cols())
      require_shape("GuidedModel: model.velocity output (2B batch)", v2_.rows(), v2_.cols(), 2 * n, z.cols());
    const T s = static_cast<T>(scale_);
    out = v2_.bottomRows(n) + s * (v2_.topRows(n) - v2_.bottomRows(n));
  }

  // The matrices an evaluation writes into; their storage must not change from one step to the next.
  std::array<const Matrix<T>*, 3> buffers() const { return {&z2_, &v2_, &t_}; }

 private:
  void evaluate(const Matrix<T>& z, const Padding& pad, Matrix<T>& out) {
    if constexpr (detail::ModelWorkspace<Model, T>)
      model_.velocity(z, pad, t_, cond_, out, workspace_);
    else
      model_.velocity(z, pad, t_, cond_, out);
  }

  static std::vector<Index> twice(const std::vector<Index>& l) {
    std::vector<Index> out(l);
    out.insert(out.end(), l.begin(), l.end());
    return out;
  }

  static Cond prepare(const Model& model, const Matrix<T>& text, const Padding& text_pad, const Padding& pad,
                      bool stacked) {
    text_pad.check_rows("GuidedModel text", text.rows());
    if (text_pad.batch != pad.batch)
      throw ShapeError("GuidedModel: text has " + std::to_string(text_pad.batch) + " samples, the latent " +
                       std::to_string(pad.batch));
    if (!stacked) return model.prepare(text, text_pad);
    Matrix<T> text2 = Matrix<T>::Zero(2 * text.rows(), text.cols());
    text2.topRows(text.rows()) = text;
    return model.prepare(text2, Padding(text_pad.time, twice(text_pad.lengths)));
  }

  const Model& model_;
  Padding pad_, pad2_;
  Index dim_;
  double scale_;
  bool stacked_;
  Cond cond_;
  Matrix<T> z2_, v2_;  // [2B*n, D]: z in both halves; [v_c; v_u]
  Matrix<T> t_;        // [B, 1] or [2B, 1]
  typename detail::model_workspace<Model, T>::type workspace_;  // the model's buffers, kept across steps
};

// ---------------------------------------------------------------------------------------------------------
// Progress after each solver / denoising step.
template <class T>
struct SampleStep {
  int step = 0;   // steps done, 1-based
  int steps = 0;  // steps in the run
  const Matrix<T>& state;
  // Every matrix the loop writes into (solver stages, the 2B buffers, the state). A test asserts that their
  // storage does not move after the first step, i.e. that the loop itself allocates nothing.
  std::span<const Matrix<T>* const> workspace;
};

struct NoProgress {
  template <class S>
  void operator()(const S&) const {}
};

namespace detail {

// The sampling loop of both generators (FlowMatching, Diffusion): z [B*n, D] with padded rows set to 0,
// guidance on `text` as cfg.cfg / cfg.cfg_scale say, the network times of all steps announced to the model
// (so that it can precompute per-time work); then `steps` times: step(guided, z, i) advances z by step i
// (0-based), padded rows are set to 0 again (the latent validity mask, appendix E.4) and on_step reports
// it with every matrix the loop writes into: the generator's `buffers`, the guidance's and z.
template <class T, class Model, class Config, size_t N, class Step, class OnStep>
Matrix<T> guided_sampling(const Model& model, const Matrix<T>& text, const Padding& text_pad, const Padding& pad,
                          Matrix<T> z, const Config& cfg, std::span<const T> times, int steps,
                          const std::array<const Matrix<T>*, N>& buffers, Step&& step, OnStep&& on_step) {
  zero_padding(z, pad);
  GuidedModel<T, Model> guided(model, text, text_pad, pad, z.cols(), cfg.cfg_scale, cfg.cfg);
  guided.prepare_times(times);
  std::array<const Matrix<T>*, N + std::tuple_size_v<decltype(guided.buffers())> + 1> workspace{};
  std::ranges::copy(guided.buffers(), std::ranges::copy(buffers, workspace.begin()).out);
  workspace.back() = &z;
  for (int i = 0; i < steps; ++i) {
    step(guided, z, i);
    zero_padding(z, pad);
    on_step(SampleStep<T>{i + 1, steps, z, std::span<const Matrix<T>* const>(workspace)});
  }
  return z;
}

}  // namespace detail

// What a generator hands the trainer: the network input, its time, the regression target, the text to
// condition on (condition dropout applied) and which samples were dropped.
template <class T>
struct TrainingPair {
  Matrix<T> input;            // [B*n, D] z_t (flow) or x_k (diffusion); padded rows 0
  Matrix<T> t;                // [B, 1] the network's time input in [0, 1]
  Matrix<T> target;           // [B*n, D] u = z1 - z0 (flow), eps or v (diffusion); padded rows 0
  Matrix<T> noise;            // [B*n, D] z0 / eps; padded rows 0
  Matrix<T> text;             // [B*L, E] text features, all rows of a dropped sample zeroed
  std::vector<bool> dropped;  // [B] true: the sample is trained as unconditional
};

// Time-sampling policies for training. The paper does not say which it uses; uniform is the rectified-flow
// original, logit-normal (SD3's "rf/lognorm(m, s)") puts more weight on the middle of the path.
struct UniformTime {
  double lo = 0.0;
  double hi = 1.0;
};
struct LogitNormalTime {
  double m = 0.0;
  double s = 1.0;
};
using TimeSampling = std::variant<UniformTime, LogitNormalTime>;

inline void validate_time_sampling(const TimeSampling& policy, const std::string& who) {
  if (const auto* u = std::get_if<UniformTime>(&policy)) {
    if (!(u->lo >= 0.0 && u->lo < u->hi && u->hi <= 1.0))
      throw ConfigError(who + ": UniformTime needs 0 <= lo < hi <= 1, got lo = " + std::to_string(u->lo) +
                                  ", hi = " + std::to_string(u->hi));
  } else {
    const auto& l = std::get<LogitNormalTime>(policy);
    if (!std::isfinite(l.m) || !(l.s > 0.0 && std::isfinite(l.s)))
      throw ConfigError(who + ": LogitNormalTime needs a finite m and s > 0, got m = " +
                                  std::to_string(l.m) + ", s = " + std::to_string(l.s));
  }
}

// One draw: U[lo, hi), or sigmoid(m + s N(0, 1)) in (0, 1).
inline double sample_time(const TimeSampling& policy, Rng& rng) {
  if (const auto* u = std::get_if<UniformTime>(&policy)) return rng.uniform(u->lo, u->hi);
  const auto& l = std::get<LogitNormalTime>(policy);
  return 1.0 / (1.0 + std::exp(-(l.m + l.s * rng.normal())));
}

namespace detail {

inline void check_probability(const std::string& who, const char* name, double p) {
  if (!(p >= 0.0 && p <= 1.0))
    throw ConfigError(who + ": " + name + " must be in [0, 1], got " + std::to_string(p));
}

inline void check_guidance(const std::string& who, double scale) {
  if (!(std::isfinite(scale) && scale >= 0.0))
    throw ConfigError(who + ": cfg_scale must be finite and >= 0, got " + std::to_string(scale));
}

// N(0, I) on the valid rows (drawn in row order, sample by sample), exactly 0 on padded rows.
template <class T>
void fill_gaussian(Matrix<T>& x, const Padding& pad, Rng& rng) {
  x.setZero();
  for (Index b = 0; b < pad.batch; ++b)
    for (Index r = b * pad.time; r < b * pad.time + pad.length(b); ++r)
      for (Index d = 0; d < x.cols(); ++d) x(r, d) = static_cast<T>(rng.sample(b).normal());
}

// Per-sample draws shared by both generators: for each sample, first its time draw (by `draw_t`), then one
// uniform for condition dropout (drawn even when p_uncond = 0, so p does not shift the other streams).
// Then the noise of all samples. Fills pair.t, pair.dropped, pair.text, pair.noise. (Sample b's draws are
// rng.sample(b)'s: with per-sample streams they do not depend on the rest of the batch.)
template <class T, class DrawT>
void draw_pair_common(TrainingPair<T>& pair, const Matrix<T>& x1, const Padding& pad, const Matrix<T>& text,
                      const Padding& text_pad, double p_uncond, Rng& rng, DrawT&& draw_t, const std::string& who) {
  pad.check_rows(who + " latent", x1.rows());
  text_pad.check_rows(who + " text", text.rows());
  if (text_pad.batch != pad.batch)
    throw ShapeError(who + ": text has " + std::to_string(text_pad.batch) + " samples, the latent " +
                     std::to_string(pad.batch));
  pair.t.resize(pad.batch, 1);
  pair.dropped.assign(static_cast<size_t>(pad.batch), false);
  for (Index b = 0; b < pad.batch; ++b) {
    pair.t(b, 0) = static_cast<T>(draw_t(rng.sample(b)));
    pair.dropped[static_cast<size_t>(b)] = rng.sample(b).uniform() < p_uncond;
  }
  pair.text = text;
  for (Index b = 0; b < pad.batch; ++b)
    if (pair.dropped[static_cast<size_t>(b)]) pair.text.middleRows(b * text_pad.time, text_pad.time).setZero();
  pair.noise.resize(x1.rows(), x1.cols());
  fill_gaussian(pair.noise, pad, rng);
}

// sample() and loss(), the same for both generators (Gen: FlowMatching, Diffusion, with kName and sample_from).
template <class Gen, class T>
class Generator {
 public:
  // The start ~ N(0, I) from `rng` (padded rows 0), then Gen::sample_from(..., &rng, on_step): z(0) integrated
  // to z(1), or x_{K-1} denoised to x0 with DDPM's ancestral noise from the same stream. Returns [B*n, dim].
  template <class Model, class OnStep = NoProgress>
  Matrix<T> sample(const Model& model, const Matrix<T>& text, const Padding& text_pad, const Padding& pad,
                   Index dim, Rng& rng, OnStep&& on_step = {}) {
    if (dim < 1)
      throw ShapeError(std::string(Gen::kName) + "::sample: latent dim must be >= 1, got " + std::to_string(dim));
    Matrix<T> z(pad.rows(), dim);
    fill_gaussian(z, pad, rng);
    return static_cast<Gen&>(*this).sample_from(model, text, text_pad, pad, std::move(z), &rng,
                                                std::forward<OnStep>(on_step));
  }

  // Mean over the valid rows x D of (prediction - target)^2; grad = d loss / d prediction (0 on padding).
  // Eq. (7) writes a squared norm (a sum over D); the mean differs by the constant factor D.
  Loss<T> loss(const Matrix<T>& prediction, const TrainingPair<T>& pair, const Padding& pad) const {
    return masked_mse_loss(prediction, pair.target, pad);
  }
};

}  // namespace detail

struct FlowMatchingConfig {
  int steps = 40;            // ODE steps (appendix E.4: 40 Euler steps); ignored when `grid` is given
  std::vector<double> grid;  // custom step points 0 = t_0 < ... < t_N = 1; empty: uniform over `steps`
  double cfg_scale = 2.0;    // s in v = v_u + s (v_c - v_u) (eq. 29, Figure 8's optimum)
  bool cfg = true;           // false: conditional velocity only, one batch of B
  double p_uncond = 0.1;     // condition dropout in training (the value of MLD, MoMask++, DiT)
  TimeSampling time = UniformTime{};
};

// Solver: a type such as Euler<float> (its Scalar is the model's scalar). sample() reuses the solver's stage
// buffers across calls, so it is not const: use one generator per thread.
// Latent rows fixed by known motion (docs/control.md): the rows r with rows[r] != 0 must end at value.row(r)
// at t = 1; the others are generated. value [B*n, D] is read on the marked rows only.
template <class T>
struct KnownLatent {
  Matrix<T> value;
  std::vector<std::uint8_t> rows;
};

template <class S>
class FlowMatching : public detail::Generator<FlowMatching<S>, typename detail::solver_scalar_or<S, float>::type> {
  static_assert(detail::check_solver<S>());

 public:
  static constexpr const char* kName = "FlowMatching";
  using Scalar = typename detail::solver_scalar_or<S, float>::type;
  using T = Scalar;
  using Config = FlowMatchingConfig;
  using SolverType = S;

  explicit FlowMatching(Config cfg = {}) : cfg_(std::move(cfg)), grid_(make_grid(cfg_)) {
    detail::check_guidance("FlowMatching", cfg_.cfg_scale);
    detail::check_probability("FlowMatching", "p_uncond", cfg_.p_uncond);
    validate_time_sampling(cfg_.time, "FlowMatching");
  }

  const Config& config() const { return cfg_; }
  const TimeGrid& grid() const { return grid_; }
  int steps() const { return grid_.steps(); }
  // Network evaluations per sample() call (each of batch B, or 2B with guidance).
  int evaluations() const { return grid_.steps() * S::evaluations; }

  // ---- training (eqs. 5-7) --------------------------------------------------------------------------
  // z1 [B*n, D] with `pad`, text [B*L, E] with `text_pad`. Draw order: per sample t then the dropout
  // uniform; then z0 over the valid rows.
  TrainingPair<T> training_pair(const Matrix<T>& z1, const Padding& pad, const Matrix<T>& text,
                                const Padding& text_pad, Rng& rng) const {
    TrainingPair<T> pair;
    detail::draw_pair_common(
        pair, z1, pad, text, text_pad, cfg_.p_uncond, rng, [&](Rng& r) { return sample_time(cfg_.time, r); },
        "FlowMatching::training_pair");
    pair.input.resize(z1.rows(), z1.cols());
    for (Index b = 0; b < pad.batch; ++b) {
      const T t = pair.t(b, 0);
      auto rows = [&](const Matrix<T>& m) { return m.middleRows(b * pad.time, pad.time); };
      pair.input.middleRows(b * pad.time, pad.time) = t * rows(z1) + (T(1) - t) * rows(pair.noise);
    }
    pair.target = z1 - pair.noise;
    zero_padding(pair.input, pad);
    zero_padding(pair.target, pad);
    return pair;
  }

  // ---- sampling: sample() and loss() (detail::Generator) ---------------------------------------------
  // From a given z(0) [B*n, D]. The ODE is deterministic: `rng` is unused (the diffusion sampler's DDPM
  // needs one; the argument keeps the two generators interchangeable).
  template <class Model, class OnStep = NoProgress>
  Matrix<T> sample_from(const Model& model, const Matrix<T>& text, const Padding& text_pad, const Padding& pad,
                        Matrix<T> z, Rng* /*rng*/ = nullptr, OnStep&& on_step = {}) {
    pad.check_rows("FlowMatching::sample z0", z.rows());
    solver_.reserve(z.rows(), z.cols());
    return detail::guided_sampling(
        model, text, text_pad, pad, std::move(z), cfg_, std::span<const T>(stage_times()), grid_.steps(),
        solver_buffers(), [&](auto& guided, Matrix<T>& state, int i) { grid_step(solver_, guided, state, grid_, i); },
        std::forward<OnStep>(on_step));
  }

  // sample_from with the rows of `known` replaced after every step by their point on the training path
  // (eq. 5), z_t = t z1 + (1 - t) z0, with z1 the known value and z0 the row's own starting noise: the
  // network sees, at every t, the known part as it would be on its way to the data, and generates the rest
  // around it. After the last step (t = 1 exactly) the known rows are exactly known.value. Replacement
  // rather than guidance by the decoded constraint: it needs no gradient of the network and no extra
  // evaluation, so it costs what sample_from costs (docs/control.md says what it cannot do).
  template <class Model, class OnStep = NoProgress>
  Matrix<T> sample_known(const Model& model, const Matrix<T>& text, const Padding& text_pad, const Padding& pad,
                         Matrix<T> z, const KnownLatent<T>& known, OnStep&& on_step = {}) {
    pad.check_rows("FlowMatching::sample_known z0", z.rows());
    if (known.value.rows() != z.rows() || known.value.cols() != z.cols() ||
        known.rows.size() != static_cast<size_t>(z.rows()))
      throw ShapeError("FlowMatching::sample_known: known latent must be " + shape_of(z) + " with one mark per row, got " +
                       shape_of(known.value) + " and " + std::to_string(known.rows.size()) + " marks");
    const Matrix<T> noise = z;
    solver_.reserve(z.rows(), z.cols());
    const auto replace = [&](Matrix<T>& state, T t) {
      for (Index r = 0; r < state.rows(); ++r)
        if (known.rows[static_cast<size_t>(r)]) state.row(r) = t * known.value.row(r) + (T(1) - t) * noise.row(r);
    };
    return detail::guided_sampling(
        model, text, text_pad, pad, std::move(z), cfg_, std::span<const T>(stage_times()), grid_.steps(),
        solver_buffers(),
        [&](auto& guided, Matrix<T>& state, int i) {
          grid_step(solver_, guided, state, grid_, i);
          replace(state, static_cast<T>(grid_[i + 1]));
        },
        std::forward<OnStep>(on_step));
  }

 private:
  // The solver's stage matrices for on_step's report of every matrix sampling writes into, when the solver
  // exposes them (the library's do; a solver of one's own need not).
  auto solver_buffers() const {
    if constexpr (requires { solver_.buffers(); })
      return solver_.buffers();
    else
      return std::array<const Matrix<T>*, 0>{};
  }

  // Every t the solver passes to the model over the grid, in float exactly as step() computes it: found by
  // a dry run of a fresh solver on a 1 x 1 state with a zero velocity that records its times.
  std::vector<T> stage_times() const {
    std::vector<T> times;
    times.reserve(static_cast<size_t>(evaluations()));
    S dry;
    Matrix<T> z = Matrix<T>::Zero(1, 1);
    integrate(dry, [&](const Matrix<T>&, T t, Matrix<T>& v) {
      times.push_back(t);
      v.setZero(1, 1);
    }, z, grid_);
    return times;
  }

  static TimeGrid make_grid(const Config& cfg) {
    if (!cfg.grid.empty()) return TimeGrid(cfg.grid);
    if (cfg.steps < 1) throw ConfigError("FlowMatching: steps must be >= 1, got " + std::to_string(cfg.steps));
    return TimeGrid::uniform(cfg.steps);
  }

  Config cfg_;
  TimeGrid grid_;
  S solver_;
};

}  // namespace fcm
