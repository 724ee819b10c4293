// Text-to-motion generation metrics of Guo et al. 2022 on evaluator embeddings, as the field's evaluation
// code computes them (GuyTevet/motion-diffusion-model data_loaders/humanml/utils/metrics.py and
// eval/eval_humanml.py, EricGuo5513/text-to-motion final_evaluations.py; docs/evaluator.md, "Metrics"), and
// physical plausibility metrics on joint positions.
//
//   euclidean_distance_matrix   [n, d] x [m, d] -> [n, m]
//   r_precision                 top-1..k retrieval accuracy and MM-Dist over consecutive batches of 32
//   activation_statistics, frechet_distance, fid    FID between Gaussian fits of two embedding sets
//   diversity, multimodality    mean distance over random pairs (or explicit index lists)
//   mean_ci95                   mean and 95% interval over replications
//   generation_metrics, summarize   one table row per replication, and the row over replications
//   foot_skating_ratio, floor_penetration, mean_jerk, physical_metrics   on SMPL-22 joints [T, 66]
//
// Every embedding set is a Matrix<double> with one row per sample, of any width (512 for the T2M evaluator).
// Double precision throughout: the originals run on float32 embeddings, which only adds rounding.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/skeleton.hpp"

#include <Eigen/Core>
#include <Eigen/Eigenvalues>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <numeric>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::eval {

// The protocol's constants (eval_humanml.py / final_evaluations.py).
inline constexpr Index kRPrecisionBatch = 32;  // "This must be 32!": each text is ranked among 32 motions
inline constexpr Index kRPrecisionTopK = 3;
inline constexpr Index kDiversityTimes = 300;
inline constexpr Index kMModalityTimes = 10;
inline constexpr double kFidEps = 1e-6;  // the original's retry offset; see frechet_distance

namespace metrics_detail {

inline std::string num(Index v) { return std::to_string(v); }

inline void require_finite(std::string_view who, std::string_view what, const Matrix<double>& x) {
  if (!x.allFinite()) throw ShapeError(std::string(who) + ": " + std::string(what) + " has a non-finite value");
}

inline void require_rows(std::string_view who, std::string_view what, const Matrix<double>& x, Index min_rows) {
  if (x.rows() < min_rows || x.cols() < 1)
    throw ShapeError(std::string(who) + ": " + std::string(what) + " must be [n >= " + num(min_rows) +
                     ", d >= 1], got " + shape_of(x));
  require_finite(who, what, x);
}

inline void require_indices(std::string_view who, const std::vector<Index>& first, const std::vector<Index>& second,
                            Index n) {
  if (first.empty() || first.size() != second.size())
    throw ShapeError(std::string(who) + ": the index lists must be non-empty and of equal length, got " +
                     std::to_string(first.size()) + " and " + std::to_string(second.size()));
  for (const auto* list : {&first, &second})
    for (size_t k = 0; k < list->size(); ++k)
      if ((*list)[k] < 0 || (*list)[k] >= n)
        throw ShapeError(std::string(who) + ": index " + num((*list)[k]) + " at position " + std::to_string(k) +
                         " of the " + (list == &first ? "first" : "second") + " list is outside [0, " + num(n) + ")");
}

}  // namespace metrics_detail

// ---------------------------------------------------------------------------------------------------------
// Distances and R-precision.

// dist(i, j) = |a_i - b_j| through |a|^2 + |b|^2 - 2 a.b, the original's formula (one GEMM instead of n*m
// difference vectors). Rounding can make a zero square slightly negative; it is clamped to 0 before the
// square root, as later copies of the original do (MDM's own version takes the root unclamped and gives NaN).
inline Matrix<double> euclidean_distance_matrix(const Matrix<double>& a, const Matrix<double>& b) {
  if (a.cols() != b.cols())
    throw ShapeError("euclidean_distance_matrix: a " + shape_of(a) + " and b " + shape_of(b) +
                     " must have the same number of columns");
  const Eigen::VectorXd na = a.rowwise().squaredNorm();
  const Eigen::RowVectorXd nb = b.rowwise().squaredNorm().transpose();
  Matrix<double> d = -2.0 * (a * b.transpose());
  d.colwise() += na;
  d.rowwise() += nb;
  return d.cwiseMax(0.0).cwiseSqrt();
}

struct RPrecision {
  Index rows = 0;             // rows ranked: whole batches only
  Index dropped = 0;          // rows of the last, partial batch, not ranked (the original's drop_last)
  std::vector<Index> counts;  // counts[k-1]: texts whose own motion is among their k nearest of the batch
  std::vector<double> top;    // top[k-1] = counts[k-1] / rows; cumulative, so top-2 includes top-1
  double mm_dist = 0;         // MM-Dist ("Matching Score"): mean |text_i - motion_i| over the ranked rows
};

// Row i of `text` and row i of `motion` are a pair. Rows go in consecutive batches of `batch_size`; a last
// partial batch is dropped, as the original's DataLoader(drop_last=True) never yields it, and the fractions
// divide by the ranked rows only. Within a batch, text i ranks the batch's motions by distance and scores a
// hit at k when its own motion is among the first k. The original ranks with np.argsort (quicksort), whose
// order among exactly equal distances is unspecified; here a tie goes to the lower index (what
// np.argsort(kind="stable") gives), so the rank of motion i is #{j : d_ij < d_ii} + #{j < i : d_ij == d_ii}.
inline RPrecision r_precision(const Matrix<double>& text, const Matrix<double>& motion,
                              Index batch_size = kRPrecisionBatch, Index top_k = kRPrecisionTopK) {
  using metrics_detail::num;
  if (batch_size < 1) throw ConfigError("r_precision: batch_size must be >= 1, got " + num(batch_size));
  if (top_k < 1 || top_k > batch_size)
    throw ConfigError("r_precision: top_k must be in [1, batch_size = " + num(batch_size) + "], got " + num(top_k));
  if (text.rows() != motion.rows() || text.cols() != motion.cols())
    throw ShapeError("r_precision: text " + shape_of(text) + " and motion " + shape_of(motion) +
                     " must have the same shape (row i of each is a pair)");
  if (text.rows() < batch_size)
    throw ShapeError("r_precision: " + num(text.rows()) + " rows make no whole batch of " + num(batch_size));
  metrics_detail::require_finite("r_precision", "text", text);
  metrics_detail::require_finite("r_precision", "motion", motion);
  RPrecision out;
  const Index batches = text.rows() / batch_size;
  out.rows = batches * batch_size;
  out.dropped = text.rows() - out.rows;
  out.counts.assign(static_cast<size_t>(top_k), 0);
  double trace = 0;
  for (Index b = 0; b < batches; ++b) {
    const Matrix<double> d = euclidean_distance_matrix(text.middleRows(b * batch_size, batch_size),
                                                       motion.middleRows(b * batch_size, batch_size));
    for (Index i = 0; i < batch_size; ++i) {
      const double own = d(i, i);
      trace += own;
      Index rank = 0;
      for (Index j = 0; j < batch_size; ++j) rank += (d(i, j) < own || (j < i && d(i, j) == own)) ? 1 : 0;
      for (Index k = rank; k < top_k; ++k) ++out.counts[static_cast<size_t>(k)];
    }
  }
  for (Index c : out.counts) out.top.push_back(static_cast<double>(c) / static_cast<double>(out.rows));
  out.mm_dist = trace / static_cast<double>(out.rows);
  return out;
}

// ---------------------------------------------------------------------------------------------------------
// FID.

struct ActivationStatistics {
  RowVector<double> mu;  // [1, d]
  Matrix<double> sigma;  // [d, d], divided by n - 1 (np.cov(rowvar=False))
};

inline ActivationStatistics activation_statistics(const Matrix<double>& x) {
  metrics_detail::require_rows("activation_statistics", "x", x, 2);
  ActivationStatistics s;
  s.mu = x.colwise().mean();
  const Matrix<double> c = x.rowwise() - s.mu;
  s.sigma = (c.transpose() * c) / static_cast<double>(x.rows() - 1);
  return s;
}

namespace metrics_detail {

inline void require_covariance(std::string_view what, const Matrix<double>& s, Index d) {
  if (s.rows() != d || s.cols() != d)
    throw ShapeError("frechet_distance: " + std::string(what) + " must be [" + num(d) + ", " + num(d) + "], got " +
                     shape_of(s));
  require_finite("frechet_distance", what, s);
  const double scale = std::max(1.0, s.cwiseAbs().maxCoeff());
  if ((s - s.transpose()).cwiseAbs().maxCoeff() > 1e-9 * scale)
    throw ShapeError("frechet_distance: " + std::string(what) + " must be symmetric (a covariance)");
}

// Tr((s1 s2)^{1/2}) for symmetric positive semi-definite s1, s2. s1 s2 is not symmetric, but with r = s1^{1/2}
// it equals r (r s2 r) r^{-1} when s1 is invertible, and AB and BA share their non-zero eigenvalues in any
// case (A = r, B = r s2): s1 s2 has the eigenvalues of the symmetric PSD m = r s2 r, all real and >= 0. The
// principal square root that scipy.linalg.sqrtm returns has the square roots of those eigenvalues, so its
// trace is sum_i sqrt(lambda_i(m)). Two symmetric eigensolvers give it without the complex Schur form,
// without an imaginary part to discard, and without failing on a singular product. Eigenvalues that rounding
// makes slightly negative are clamped to 0, and no other: a small positive one can be real (ill-conditioned
// evaluator covariances have eigenvalues of m near 1e-16 whose roots add 1e-8 that sqrtm keeps too). The price
// is on singular products: each null direction comes back as about +-d * eps * lambda_max, and its root adds
// up to sqrt(d * eps * lambda_max) of rounding, as the sqrtm route would at best.
inline double trace_sqrt_product(const Matrix<double>& s1, const Matrix<double>& s2) {
  const Eigen::MatrixXd a = 0.5 * (s1 + s1.transpose()), b = 0.5 * (s2 + s2.transpose());
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> e1(a);
  if (e1.info() != Eigen::Success) throw std::logic_error("frechet_distance: the eigensolver did not converge on sigma1");
  const Eigen::VectorXd root = e1.eigenvalues().cwiseMax(0.0).cwiseSqrt();
  const Eigen::MatrixXd r = e1.eigenvectors() * root.asDiagonal() * e1.eigenvectors().transpose();
  Eigen::MatrixXd m = r * b * r;
  m = 0.5 * (m + m.transpose()).eval();
  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> e2(m, Eigen::EigenvaluesOnly);
  if (e2.info() != Eigen::Success) throw std::logic_error("frechet_distance: the eigensolver did not converge");
  return e2.eigenvalues().cwiseMax(0.0).cwiseSqrt().sum();
}

}  // namespace metrics_detail

// |mu1 - mu2|^2 + Tr(sigma1) + Tr(sigma2) - 2 Tr((sigma1 sigma2)^{1/2}), the Frechet distance of two Gaussians.
// The original takes scipy.linalg.sqrtm of sigma1 sigma2, and when that is not finite (a singular product)
// prints a warning and retries with eps = 1e-6 added to both diagonals; it raises when the diagonal of the
// root has an imaginary part above 1e-3. The eigenvalue route (metrics_detail::trace_sqrt_product) needs
// neither: it is exact for singular products too, which is the eps -> 0 limit of the original's retry (the
// retry shifts the result by O(sqrt(eps) * ...) per null direction, so the two differ only where the
// original had to retry).
inline double frechet_distance(const RowVector<double>& mu1, const Matrix<double>& sigma1, const RowVector<double>& mu2,
                               const Matrix<double>& sigma2) {
  const Index d = mu1.cols();
  if (d < 1 || mu2.cols() != d)
    throw ShapeError("frechet_distance: mu1 " + shape_of(mu1) + " and mu2 " + shape_of(mu2) +
                     " must be [1, d] with the same d >= 1");
  if (!mu1.allFinite() || !mu2.allFinite()) throw ShapeError("frechet_distance: mu1 or mu2 has a non-finite value");
  metrics_detail::require_covariance("sigma1", sigma1, d);
  metrics_detail::require_covariance("sigma2", sigma2, d);
  return (mu1 - mu2).squaredNorm() + sigma1.trace() + sigma2.trace() -
         2.0 * metrics_detail::trace_sqrt_product(sigma1, sigma2);
}

inline double frechet_distance(const ActivationStatistics& a, const ActivationStatistics& b) {
  return frechet_distance(a.mu, a.sigma, b.mu, b.sigma);
}

// FID between two embedding sets (rows are samples; the counts may differ).
inline double fid(const Matrix<double>& x1, const Matrix<double>& x2) {
  if (x1.cols() != x2.cols())
    throw ShapeError("fid: x1 " + shape_of(x1) + " and x2 " + shape_of(x2) + " must have the same width");
  return frechet_distance(activation_statistics(x1), activation_statistics(x2));
}

// ---------------------------------------------------------------------------------------------------------
// Diversity and MModality.

// k distinct indices of [0, n) in random order, np.random.choice(n, k, replace=False)'s distribution (not
// its stream): a partial Fisher-Yates shuffle driven by fcm::Rng, so a seed gives the same list everywhere.
inline std::vector<Index> choose_without_replacement(Index n, Index k, Rng& rng) {
  if (k < 0 || k > n)
    throw ConfigError("choose_without_replacement: k must be in [0, n = " + metrics_detail::num(n) + "], got " +
                      metrics_detail::num(k));
  std::vector<Index> pool(static_cast<size_t>(n));
  std::iota(pool.begin(), pool.end(), Index{0});
  for (Index i = 0; i < k; ++i) {
    const Index j = i + static_cast<Index>(rng.below(static_cast<std::uint64_t>(n - i)));
    std::swap(pool[static_cast<size_t>(i)], pool[static_cast<size_t>(j)]);
  }
  pool.resize(static_cast<size_t>(k));
  return pool;
}

// Mean |x[first[k]] - x[second[k]]| over k: the pairs are the two lists side by side.
inline double diversity(const Matrix<double>& x, const std::vector<Index>& first, const std::vector<Index>& second) {
  metrics_detail::require_rows("diversity", "x", x, 1);
  metrics_detail::require_indices("diversity", first, second, x.rows());
  double sum = 0;
  for (size_t k = 0; k < first.size(); ++k) sum += (x.row(first[k]) - x.row(second[k])).norm();
  return sum / static_cast<double>(first.size());
}

// The original draws the two lists independently, each without replacement (so a pair may be a row with
// itself), and asserts n > times: equality is refused too, as there.
inline double diversity(const Matrix<double>& x, Index times, Rng& rng) {
  using metrics_detail::num;
  if (times < 1) throw ConfigError("diversity: times must be >= 1, got " + num(times));
  if (x.rows() <= times)
    throw ShapeError("diversity: x has " + num(x.rows()) + " rows, needs more than times = " + num(times));
  auto first = choose_without_replacement(x.rows(), times, rng);
  auto second = choose_without_replacement(x.rows(), times, rng);
  return diversity(x, first, second);
}

namespace metrics_detail {

inline void require_captions(const std::vector<Matrix<double>>& per_caption) {
  if (per_caption.empty()) throw ShapeError("multimodality: no captions");
  const Index r = per_caption.front().rows(), d = per_caption.front().cols();
  for (size_t c = 0; c < per_caption.size(); ++c) {
    if (per_caption[c].rows() != r || per_caption[c].cols() != d || r < 1 || d < 1)
      throw ShapeError("multimodality: caption " + std::to_string(c) + " has " + shape_of(per_caption[c]) +
                       ", expected " + shape_string(r, d) + " like caption 0 (every caption the same repeats)");
    require_finite("multimodality", "caption " + std::to_string(c), per_caption[c]);
  }
}

inline std::vector<Matrix<double>> split_captions(const Matrix<double>& stacked, Index repeats) {
  if (repeats < 1 || stacked.rows() == 0 || stacked.rows() % repeats != 0)
    throw ShapeError("multimodality: stacked " + shape_of(stacked) + " must have a positive multiple of repeats = " +
                     num(repeats) + " rows");
  std::vector<Matrix<double>> out;
  for (Index c = 0; c < stacked.rows() / repeats; ++c) out.emplace_back(stacked.middleRows(c * repeats, repeats));
  return out;
}

}  // namespace metrics_detail

// per_caption[c]: [repeats, d], the motions generated for caption c. Mean over captions and k of
// |x_c[first[k]] - x_c[second[k]]|: one pair of index lists serves every caption, as in the original, which
// indexes activation[:, first] - activation[:, second] with lists drawn once.
inline double multimodality(const std::vector<Matrix<double>>& per_caption, const std::vector<Index>& first,
                            const std::vector<Index>& second) {
  metrics_detail::require_captions(per_caption);
  metrics_detail::require_indices("multimodality", first, second, per_caption.front().rows());
  double sum = 0;
  for (const auto& x : per_caption)
    for (size_t k = 0; k < first.size(); ++k) sum += (x.row(first[k]) - x.row(second[k])).norm();
  return sum / static_cast<double>(first.size() * per_caption.size());
}

// Two lists of `times` indices of [0, repeats), each without replacement; the original asserts repeats > times.
inline double multimodality(const std::vector<Matrix<double>>& per_caption, Index times, Rng& rng) {
  using metrics_detail::num;
  if (times < 1) throw ConfigError("multimodality: times must be >= 1, got " + num(times));
  metrics_detail::require_captions(per_caption);
  const Index repeats = per_caption.front().rows();
  if (repeats <= times)
    throw ShapeError("multimodality: " + num(repeats) + " repeats per caption, needs more than times = " + num(times));
  auto first = choose_without_replacement(repeats, times, rng);
  auto second = choose_without_replacement(repeats, times, rng);
  return multimodality(per_caption, first, second);
}

// stacked [n_captions * repeats, d]: row c * repeats + r is repeat r of caption c (the batch layout).
inline double multimodality(const Matrix<double>& stacked, Index repeats, const std::vector<Index>& first,
                            const std::vector<Index>& second) {
  return multimodality(metrics_detail::split_captions(stacked, repeats), first, second);
}

inline double multimodality(const Matrix<double>& stacked, Index repeats, Index times, Rng& rng) {
  return multimodality(metrics_detail::split_captions(stacked, repeats), times, rng);
}

// ---------------------------------------------------------------------------------------------------------
// Replications.

struct MeanCi {
  double mean = 0;
  double ci95 = 0;  // half-width: 1.96 * std / sqrt(n), std with ddof = 0 (np.std), as get_metric_statistics
};

inline MeanCi mean_ci95(const std::vector<double>& values) {
  if (values.empty()) throw ShapeError("mean_ci95: no values");
  const double n = static_cast<double>(values.size());
  MeanCi m;
  for (double v : values) m.mean += v;
  m.mean /= n;
  double ss = 0;
  for (double v : values) ss += (v - m.mean) * (v - m.mean);
  m.ci95 = 1.96 * std::sqrt(ss / n) / std::sqrt(n);
  return m;
}

// One replication of one table row.
struct GenerationMetrics {
  double fid = 0;
  std::array<double, 3> r_precision{};  // top-1, top-2, top-3
  double mm_dist = 0;
  double diversity = 0;
  std::optional<double> mmodality;  // when the replication generated the MModality set
  Index rows = 0;                   // rows every metric of this row saw (whole batches)
};

struct GenerationOptions {
  Index batch_size = kRPrecisionBatch;
  Index diversity_times = kDiversityTimes;
  Index mm_times = kMModalityTimes;
};

// The original's loop for one motion loader (the "Real" row passes the real motions as `motion`):
// text [n, d] and motion [n, d] are pairs; only the rows of whole batches exist for every metric, because the
// loaders drop the last partial batch before anything is embedded: R-precision and MM-Dist of text against
// motion, FID between those motion rows and the whole batches of `real` (the test split's embeddings; its
// loader drops its partial batch too), diversity of those motion rows. Draws from rng: diversity's two lists.
inline GenerationMetrics generation_metrics(const Matrix<double>& real, const Matrix<double>& motion,
                                            const Matrix<double>& text, Rng& rng, const GenerationOptions& opt = {}) {
  if (real.cols() != motion.cols())
    throw ShapeError("generation_metrics: real " + shape_of(real) + " and motion " + shape_of(motion) +
                     " must have the same width");
  const RPrecision rp = r_precision(text, motion, opt.batch_size, kRPrecisionTopK);
  if (real.rows() < opt.batch_size)
    throw ShapeError("generation_metrics: real has " + metrics_detail::num(real.rows()) +
                     " rows, no whole batch of " + metrics_detail::num(opt.batch_size));
  const Matrix<double> kept = motion.topRows(rp.rows);
  GenerationMetrics g;
  g.rows = rp.rows;
  for (size_t k = 0; k < 3; ++k) g.r_precision[k] = rp.top[k];
  g.mm_dist = rp.mm_dist;
  g.fid = fid(real.topRows((real.rows() / opt.batch_size) * opt.batch_size), kept);
  g.diversity = diversity(kept, opt.diversity_times, rng);
  return g;
}

// The same, with MModality of mm [n_captions][repeats, d]; rng draws diversity's lists, then MModality's.
inline GenerationMetrics generation_metrics(const Matrix<double>& real, const Matrix<double>& motion,
                                            const Matrix<double>& text, const std::vector<Matrix<double>>& mm,
                                            Rng& rng, const GenerationOptions& opt = {}) {
  GenerationMetrics g = generation_metrics(real, motion, text, rng, opt);
  g.mmodality = multimodality(mm, opt.mm_times, rng);
  return g;
}

// The reported row: mean and 95% interval of each metric over the replications.
struct GenerationSummary {
  Index replications = 0;
  MeanCi fid, mm_dist, diversity;
  std::array<MeanCi, 3> r_precision{};
  std::optional<MeanCi> mmodality;
};

inline GenerationSummary summarize(const std::vector<GenerationMetrics>& reps) {
  if (reps.empty()) throw ShapeError("summarize: no replications");
  const auto over = [&](auto field) {
    std::vector<double> v;
    for (const auto& r : reps) v.push_back(field(r));
    return mean_ci95(v);
  };
  GenerationSummary s;
  s.replications = static_cast<Index>(reps.size());
  s.fid = over([](const GenerationMetrics& r) { return r.fid; });
  s.mm_dist = over([](const GenerationMetrics& r) { return r.mm_dist; });
  s.diversity = over([](const GenerationMetrics& r) { return r.diversity; });
  for (size_t k = 0; k < 3; ++k) s.r_precision[k] = over([k](const GenerationMetrics& r) { return r.r_precision[k]; });
  const auto with_mm = std::count_if(reps.begin(), reps.end(), [](const auto& r) { return r.mmodality.has_value(); });
  if (with_mm != 0 && with_mm != static_cast<std::ptrdiff_t>(reps.size()))
    throw ShapeError("summarize: " + std::to_string(with_mm) + " of " + std::to_string(reps.size()) +
                     " replications have MModality; all or none must");
  if (with_mm != 0) s.mmodality = over([](const GenerationMetrics& r) { return *r.mmodality; });
  return s;
}

// ---------------------------------------------------------------------------------------------------------
// Physical metrics on joint positions [T, 66] (SMPL-22, x y z per joint, metres, Y up).

// The toes (left_foot 10, right_foot 11) are the joints that touch the floor first and last in a step, and
// the ones GMD's calculate_skating_ratio uses; the ankles (7, 8) stay 8 cm or more above the floor even in
// stance (the Bandai clips of shared/golden/humanml3d), above the 5 cm contact height, so they would never count. Penetration looks at all four.
inline constexpr std::array<int, 2> kSkatingJoints = {motion::kFootLeft[1], motion::kFootRight[1]};
inline constexpr std::array<int, 4> kFootJoints = {motion::kFootLeft[0], motion::kFootRight[0], motion::kFootLeft[1],
                                                   motion::kFootRight[1]};

// Defaults: the issue tracker's "a foot below 5 cm that moves faster than 2.5 cm per frame at 20 fps counts
// as skating" (0.5 m/s, GMD's thresholds), and a penetration deeper than 1 cm counting a frame.
struct PhysicalThresholds {
  double contact_height_m = 0.05;  // a toe below this height above the floor is in contact
  double skate_step_m = 0.025;     // horizontal step per frame at 20 fps; at fps f the step limit is this * 20 / f
  double penetration_m = 0.01;     // a frame whose lowest foot joint is deeper than this is penetrating
  double floor_y = 0.0;            // the floor: HumanML3D's processing puts each clip's lowest joint at y = 0
};

namespace metrics_detail {

inline void check_joints(std::string_view who, const Matrix<double>& joints, Index min_frames) {
  if (joints.cols() != 3 * motion::kNumJoints || joints.rows() < min_frames)
    throw ShapeError(std::string(who) + ": joints must be [T >= " + num(min_frames) + ", 66] (SMPL-22), got " +
                     shape_of(joints));
  require_finite(who, "joints", joints);
}

inline void check_fps(std::string_view who, double fps) {
  if (!(fps > 0) || !std::isfinite(fps)) throw ConfigError(std::string(who) + ": fps must be > 0, got " + std::to_string(fps));
}

inline void check_thresholds(std::string_view who, const PhysicalThresholds& th) {
  if (!(th.contact_height_m >= 0) || !(th.skate_step_m >= 0) || !(th.penetration_m >= 0) || !std::isfinite(th.floor_y) ||
      !std::isfinite(th.contact_height_m) || !std::isfinite(th.skate_step_m) || !std::isfinite(th.penetration_m))
    throw ConfigError(std::string(who) + ": thresholds must be finite and >= 0 (contact_height_m, skate_step_m, "
                                         "penetration_m; floor_y finite)");
}

}  // namespace metrics_detail

// Fraction of the T - 1 frame transitions t-1 -> t in which a toe skates: it is below contact_height_m above
// the floor at both t-1 and t (in contact throughout the step) and its horizontal (x, z) displacement exceeds
// the step limit. The height is taken above floor_y, not above the clip's lowest toe: a clip sunk into the
// floor must not have its contact frames moved with it. GMD also averages the speed over a 5-frame window;
// the raw per-transition step is the tracker's definition.
inline double foot_skating_ratio(const Matrix<double>& joints, double fps = motion::kFps, const PhysicalThresholds& th = {}) {
  metrics_detail::check_joints("foot_skating_ratio", joints, 2);
  metrics_detail::check_fps("foot_skating_ratio", fps);
  metrics_detail::check_thresholds("foot_skating_ratio", th);
  const double limit = th.skate_step_m * motion::kFps / fps;
  Index skating = 0;
  for (Index t = 1; t < joints.rows(); ++t) {
    bool any = false;
    for (int j : kSkatingJoints) {
      const double h0 = joints(t - 1, 3 * j + 1) - th.floor_y, h1 = joints(t, 3 * j + 1) - th.floor_y;
      const double dx = joints(t, 3 * j) - joints(t - 1, 3 * j), dz = joints(t, 3 * j + 2) - joints(t - 1, 3 * j + 2);
      any = any || (h0 < th.contact_height_m && h1 < th.contact_height_m && std::sqrt(dx * dx + dz * dz) > limit);
    }
    skating += any ? 1 : 0;
  }
  return static_cast<double>(skating) / static_cast<double>(joints.rows() - 1);
}

struct FloorPenetration {
  double mean_m = 0;  // mean over frames of max(0, floor_y - lowest foot joint's y)
  double ratio = 0;   // fraction of frames deeper than penetration_m
};

inline FloorPenetration floor_penetration(const Matrix<double>& joints, const PhysicalThresholds& th = {}) {
  metrics_detail::check_joints("floor_penetration", joints, 1);
  metrics_detail::check_thresholds("floor_penetration", th);
  FloorPenetration p;
  Index deep = 0;
  for (Index t = 0; t < joints.rows(); ++t) {
    double lowest = joints(t, 3 * kFootJoints[0] + 1);
    for (int j : kFootJoints) lowest = std::min(lowest, joints(t, 3 * j + 1));
    const double depth = std::max(0.0, th.floor_y - lowest);
    p.mean_m += depth;
    deep += depth > th.penetration_m ? 1 : 0;
  }
  p.mean_m /= static_cast<double>(joints.rows());
  p.ratio = static_cast<double>(deep) / static_cast<double>(joints.rows());
  return p;
}

// Mean over joints and the T - 3 windows of |x[t+3] - 3 x[t+2] + 3 x[t+1] - x[t]| * fps^3 (m/s^3): the third
// finite difference, exact for a cubic track and zero for constant acceleration.
inline double mean_jerk(const Matrix<double>& joints, double fps = motion::kFps) {
  metrics_detail::check_joints("mean_jerk", joints, 4);
  metrics_detail::check_fps("mean_jerk", fps);
  const Index windows = joints.rows() - 3;
  // grouped as differences of neighbours, so a constant or linear track gives exactly 0
  const Matrix<double> d3 = (joints.bottomRows(windows) - joints.topRows(windows)) -
                            3.0 * (joints.middleRows(2, windows) - joints.middleRows(1, windows));
  double sum = 0;
  for (Index t = 0; t < windows; ++t)
    for (Index j = 0; j < motion::kNumJoints; ++j) sum += d3.block(t, 3 * j, 1, 3).norm();
  return sum * fps * fps * fps / static_cast<double>(windows * motion::kNumJoints);
}

struct PhysicalMetrics {
  double skating_ratio = 0;
  double penetration_m = 0, penetration_ratio = 0;
  double jerk = 0;  // m/s^3
};

inline PhysicalMetrics physical_metrics(const Matrix<double>& joints, double fps = motion::kFps,
                                        const PhysicalThresholds& th = {}) {
  PhysicalMetrics m;
  m.skating_ratio = foot_skating_ratio(joints, fps, th);
  const FloorPenetration p = floor_penetration(joints, th);
  m.penetration_m = p.mean_m;
  m.penetration_ratio = p.ratio;
  m.jerk = mean_jerk(joints, fps);
  return m;
}

}  // namespace fcm::eval
