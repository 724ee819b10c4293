// Data-parallel training in one process (fcm/train/data_parallel.hpp): the parts that make shards add up to
// the whole batch (per-sample random streams, whole-batch counts in every loss, merged codebook contexts),
// and Trainer with micro_batches against the same Trainer on the whole batch. The runs across processes
// (mpirun) are tests/cli/parallel_test.py.
#include <catch2/catch.hpp>

#include "fcm/data/bandai.hpp"
#include "fcm/nn/dropout.hpp"
#include "fcm/nn/loss.hpp"
#include "fcm/repr/quantizer.hpp"
#include "fcm/train/data_parallel.hpp"
#include "fcm/train/trainer.hpp"
#include "support/bandai_clips.hpp"
#include "support/paths.hpp"
#include "support/tiny_config.hpp"

#include <algorithm>
#include <barrier>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <memory>
#include <thread>

#include <unistd.h>

namespace fs = std::filesystem;
using namespace fcm;
using namespace fcm::train;

namespace {

TrainConfig small_config() {
  TrainConfig c = fcm::test::tiny_three_stage_config();
  c.seed = 11;
  c.model.dropout = 0.1;
  c.optim.lr = 2e-3;
  c.optim.warmup_steps = 4;
  c.optim.steps = 24;
  c.data.batch_size = 6;
  c.data.max_length = 64;
  c.distill.warmup_steps = 2;
  c.distill.hold_steps = 40;
  c.distill.prototypes = 32;
  c.distill.head_hidden = 32;
  c.distill.head_bottleneck = 16;
  c.log.every = 1000;
  return c;
}

const char* kClips[] = {"dataset-1_bow_active_001",   "dataset-1_walk_normal_002", "dataset-1_run_normal_001",
                        "dataset-1_byebye_angry_001", "dataset-1_dash_normal_001", "dataset-1_kick_normal_001",
                        "dataset-1_walk_happy_001"};

// A handful of real clips, imported once for the whole file.
const fcm::test::RealClips& real_data() {
  static const fcm::test::RealClips d = fcm::test::load_real_clips({std::begin(kClips), std::end(kClips)});
  return d;
}

using fcm::test::batch_config;

// Every parameter (trainable or not: the codebook's EMA state, the distiller's teacher and centre).
template <class M>
std::map<std::string, Matrix<float>> snapshot(M& m) {
  std::map<std::string, Matrix<float>> out;
  for_each_parameter<float>(m, [&](const std::string& n, Parameter<float>& p) { out[n] = p.value; });
  return out;
}

// Attention's key bias adds the same number to every score of a query, which softmax ignores: its gradient
// is zero in exact arithmetic, so in float it is rounding noise, and Adam (g / sqrt(v)) turns noise into full
// steps of lr. Two summation orders therefore move it differently by O(lr) per step; it is left out.
bool gradient_is_zero_in_exact_arithmetic(const std::string& name) { return name.ends_with("k_proj.bias"); }

// The largest |a - b| / (max |a| + 1e-3) over the parameters, and the parameter it is in.
std::pair<double, std::string> largest_difference(const std::map<std::string, Matrix<float>>& a,
                                                  const std::map<std::string, Matrix<float>>& b) {
  std::pair<double, std::string> worst{0.0, ""};
  for (const auto& [name, v] : a) {
    if (gradient_is_zero_in_exact_arithmetic(name)) continue;
    const Matrix<float>& w = b.at(name);
    const double scale = static_cast<double>(v.cwiseAbs().maxCoeff()) + 1e-3;
    const double d = static_cast<double>((v - w).cwiseAbs().maxCoeff()) / scale;
    if (d > worst.first) worst = {d, name};
  }
  return worst;
}

template <class R>
struct Run {
  std::vector<StepRecord> records;
  std::map<std::string, Matrix<float>> params;
};

template <class R>
Run<R> train_run(const TrainConfig& cfg, int steps, int micro_batches,
                 GradientReduction reduction = GradientReduction::Ordered) {
  const fcm::test::RealClips& d = real_data();
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(cfg), &d.norm);
  const KinematicLoss<float> loss(cfg.loss.stage1, d.norm);
  Autoencoder<R> model(cfg.model);
  initialize<float>(model, cfg.seed);
  Trainer<R, data::BandaiDataset> trainer(cfg, 1, model, batcher, loss);
  SingleProcess one;
  if (micro_batches > 1) trainer.set_data_parallel(&one, DataParallelConfig{micro_batches, reduction, 4096});
  Run<R> run;
  for (int s = 0; s < steps; ++s) run.records.push_back(trainer.train_step());
  run.params = snapshot(model);
  if (trainer.distiller())
    for (auto& [n, m] : snapshot(*trainer.distiller())) run.params["distill." + n] = m;
  return run;
}

// Ranks as threads of one process: a Communicator whose collectives meet at a barrier. Each rank posts its
// buffer, waits for all, reads every rank's (in rank order), and waits again before the buffers may change.
class ThreadGroup {
 public:
  explicit ThreadGroup(int n) : n_(n), posted_(static_cast<size_t>(n)), sync_(n) {}
  class Rank final : public Communicator {
   public:
    Rank(ThreadGroup& g, int r) : g_(g), r_(r) {}
    int rank() const override { return r_; }
    int size() const override { return g_.n_; }
    void allgather(const void* in, std::size_t bytes, void* out) override {
      g_.posted_[static_cast<size_t>(r_)] = in;
      g_.sync_.arrive_and_wait();
      for (int q = 0; q < g_.n_; ++q) std::memcpy(static_cast<char*>(out) + static_cast<size_t>(q) * bytes, g_.posted_[static_cast<size_t>(q)], bytes);
      g_.sync_.arrive_and_wait();
    }
    void allreduce_sum(float* data, std::size_t n) override { reduce(data, n); }
    void allreduce_sum(double* data, std::size_t n) override { reduce(data, n); }
    std::string describe() const override { return "threads"; }

   private:
    template <class P>
    void reduce(P* data, std::size_t n) {
      std::vector<P> all(n * static_cast<size_t>(g_.n_)), sum(n, P(0));
      allgather(data, n * sizeof(P), all.data());
      for (int q = 0; q < g_.n_; ++q)
        for (size_t i = 0; i < n; ++i) sum[i] += all[static_cast<size_t>(q) * n + i];
      std::copy(sum.begin(), sum.end(), data);
    }
    ThreadGroup& g_;
    int r_;
  };

 private:
  int n_;
  std::vector<const void*> posted_;
  std::barrier<> sync_;
};

}  // namespace

TEST_CASE("data-parallel: a sample draws the same numbers in whichever shard it is", "[data-parallel]") {
  Rng whole = Rng::with_sample_streams(42, 0, 5);
  Rng shard = Rng::with_sample_streams(42, 3, 2);  // samples 3 and 4
  REQUIRE(whole.sample_streams() == 5);
  for (int i = 0; i < 20; ++i) {
    CHECK(whole.sample(3).uniform() == shard.sample(0).uniform());
    CHECK(whole.sample(4).normal() == shard.sample(1).normal());
  }
  CHECK(Rng::with_sample_streams(42, 0, 2).sample(0).next_u64() != Rng::with_sample_streams(42, 0, 2).sample(1).next_u64());
  CHECK_THROWS_AS(whole.sample(5), std::out_of_range);
  // Without streams, sample() is the generator itself: code written against it draws exactly as before.
  Rng a(9), b(9);
  CHECK(&a.sample(3) == &a);
  CHECK(a.sample(7).uniform() == b.uniform());

  // A dropout mask: samples 3-4 of a batch of 5 padded to T = 3, and the same samples alone padded to T = 5:
  // the first 3 rows of each sample are the same mask, and so is the next mask drawn.
  Dropout<float> drop(0.5);
  const Matrix<float> x = Matrix<float>::Ones(15, 4), xs = Matrix<float>::Ones(10, 4);
  Rng w = Rng::with_sample_streams(5, 0, 5), s = Rng::with_sample_streams(5, 3, 2);
  for (int call = 0; call < 2; ++call) {
    const Matrix<float> yw = drop.forward(x, w), ys = drop.forward(xs, s);
    CHECK(yw.middleRows(9, 3) == ys.topRows(3));
    CHECK(yw.middleRows(12, 3) == ys.middleRows(5, 3));
    CHECK(yw.topRows(3) != yw.middleRows(3, 3));  // different samples, different masks
  }
  Rng bad = Rng::with_sample_streams(5, 0, 4);
  CHECK_THROWS_WITH(drop.forward(x, bad), Catch::Contains("do not split into 4 samples"));
}

TEST_CASE("data-parallel: shards' losses and gradients add up to the whole batch's", "[data-parallel]") {
  Rng rng(3);
  const Padding whole(5, {5, 3, 4, 1});
  Matrix<double> pred(20, 6), target(20, 6);
  for (Index i = 0; i < pred.size(); ++i) {
    pred.data()[i] = rng.normal();
    target.data()[i] = rng.normal();
  }
  zero_padding(pred, whole);
  zero_padding(target, whole);
  const Loss<double> full = masked_mse_loss(pred, target, whole);
  // Shards [0, 1) and [1, 4), each padded to its own longest.
  Padding a(5, {5}), b(4, {3, 4, 1});
  a.whole = b.whole = whole.lengths;
  Matrix<double> pb = Matrix<double>::Zero(12, 6), tb = Matrix<double>::Zero(12, 6);
  for (Index s = 0; s < 3; ++s) {
    pb.middleRows(s * 4, 4) = pred.middleRows((s + 1) * 5, 4);
    tb.middleRows(s * 4, 4) = target.middleRows((s + 1) * 5, 4);
  }
  const Loss<double> la = masked_mse_loss(Matrix<double>(pred.topRows(5)), Matrix<double>(target.topRows(5)), a);
  const Loss<double> lb = masked_mse_loss(pb, tb, b);
  CHECK(la.value + lb.value == Approx(full.value).epsilon(1e-14));
  CHECK((la.grad - full.grad.topRows(5)).cwiseAbs().maxCoeff() < 1e-15);
  for (Index s = 0; s < 3; ++s) CHECK((lb.grad.middleRows(s * 4, 4) - full.grad.middleRows((s + 1) * 5, 4)).cwiseAbs().maxCoeff() < 1e-15);

  // The kinematic loss (its derivative terms count len - k per sample) on real features.
  const fcm::test::RealClips& d = real_data();
  const KinematicLoss<double> kin(KinematicLossConfig{}, d.norm);
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(small_config()), &d.norm);
  const std::vector<size_t> idx = {0, 1, 2, 3};
  const data::Batch all = batcher.make(idx, 0, 0);
  const data::Batch s0 = batcher.make({0}, 0, 0, 0), s1 = batcher.make({1, 2, 3}, 0, 0, 1);
  CHECK(s0.crops[0].offset == all.crops[0].offset);  // per-sample streams: the same crops
  CHECK(s1.crops[2].offset == all.crops[3].offset);
  CHECK(batcher.crop_lengths(idx, 0, 0) == all.padding.lengths);
  Padding p0 = s0.padding, p1 = s1.padding;
  p0.whole = p1.whole = all.padding.lengths;
  Matrix<double> noise_all = all.motion.cast<double>();
  const auto perturb = [](Matrix<double> m) {
    for (Index i = 0; i < m.size(); ++i) m.data()[i] += 0.05 * std::sin(0.37 * static_cast<double>(i));
    return m;
  };
  const Matrix<double> yhat = perturb(noise_all);
  const auto k_all = kin(yhat, noise_all, all.padding);
  // The shards' rows of the whole batch's prediction.
  const auto rows_of = [&](const data::Batch& sh, const Matrix<double>& src, size_t first) {
    Matrix<double> out = Matrix<double>::Zero(sh.padding.rows(), src.cols());
    for (Index b = 0; b < sh.padding.batch; ++b)
      out.middleRows(b * sh.padding.time, sh.padding.length(b)) =
          src.middleRows((static_cast<Index>(first) + b) * all.padding.time, sh.padding.length(b));
    return out;
  };
  const auto k0 = kin(rows_of(s0, yhat, 0), rows_of(s0, noise_all, 0), p0);
  const auto k1 = kin(rows_of(s1, yhat, 1), rows_of(s1, noise_all, 1), p1);
  CHECK(k0.total + k1.total == Approx(k_all.total).epsilon(1e-12));
  CHECK(k0.terms.vel + k1.terms.vel == Approx(k_all.terms.vel).epsilon(1e-12));
  CHECK(k0.terms.jerk + k1.terms.jerk == Approx(k_all.terms.jerk).epsilon(1e-12));
  const Matrix<double> g1 = rows_of(s1, k_all.grad, 1);
  CHECK((k1.grad - g1).cwiseAbs().maxCoeff() <= 1e-12 * k_all.grad.cwiseAbs().maxCoeff());
}

TEST_CASE("data-parallel: merged codebook contexts are the whole batch's", "[data-parallel]") {
  MultiScaleRvqConfig qc;
  qc.codebook_size = 16;
  qc.code_dim = 3;
  qc.scales = {4, 2, 1};
  MultiScaleRvq<double> q(qc);
  Rng rng(1);
  Matrix<double> cb(16, 3);
  for (Index i = 0; i < cb.size(); ++i) cb.data()[i] = rng.normal();
  q.set_codebook(cb);
  const Padding whole(8, {8, 5, 7});
  Matrix<double> z(24, 3);
  for (Index i = 0; i < z.size(); ++i) z.data()[i] = rng.normal();
  zero_padding(z, whole);
  MultiScaleRvq<double>::Context cw, c0, c1;
  q.forward(z, whole, nullptr, &cw);
  q.forward(Matrix<double>(z.topRows(8)), Padding(8, {8}), nullptr, &c0);
  q.forward(Matrix<double>(z.bottomRows(16)), Padding(8, {5, 7}), nullptr, &c1);
  const auto merged = q.merge_contexts({c0, c1});
  CHECK(merged.ids == cw.ids);
  CHECK((merged.vectors - cw.vectors).cwiseAbs().maxCoeff() < 1e-12);
  CHECK(q.usage_of(merged.ids).perplexity == Approx(q.forward(z, whole).perplexity).epsilon(1e-12));
}

TEMPLATE_TEST_CASE("data-parallel: micro-batches train as the whole batch does", "[data-parallel][real]",
                   HybridRepr<float>, TokenOnlyRepr<float>, LatentOnlyRepr<float>) {
  using R = TestType;
  TrainConfig cfg = small_config();
  const int steps = 24;  // 4 epochs of 7 clips in batches of 6 (and 1: one shard of 2 or 3 is then empty)
  const Run<R> whole = train_run<R>(cfg, steps, 1);
  for (int m : {2, 3}) {
    INFO(m << " micro-batches");
    const Run<R> split = train_run<R>(cfg, steps, m);
    double worst_loss = 0;
    for (int s = 0; s < steps; ++s) {
      const StepLosses &a = whole.records[static_cast<size_t>(s)].losses, &b = split.records[static_cast<size_t>(s)].losses;
      worst_loss = std::max(worst_loss, std::abs(a.total - b.total) / std::abs(a.total));
      CHECK(b.dis_weight == a.dis_weight);
      CHECK(b.usage == a.usage);  // the merged codes are the whole batch's, so the same codes are used
    }
    const auto [worst, where] = largest_difference(whole.params, split.params);
    // Measured 2026-12-25: losses within 3.2e-6 relative, parameters within 2e-5 of their tensor's largest
    // value over 24 steps (float sums in another order, through Adam's division by sqrt(v)); bounds 30x / 50x.
    WARN("largest relative loss difference " << worst_loss << ", parameter difference " << worst << " in " << where);
    CHECK(worst_loss < 1e-4);
    CHECK(worst < 1e-3);
  }
  // One process: the Allreduce reduction adds the shards in the same order as Ordered.
  const Run<R> ordered = train_run<R>(cfg, 6, 2), allreduce = train_run<R>(cfg, 6, 2, GradientReduction::Allreduce);
  CHECK(largest_difference(ordered.params, allreduce.params).first == 0.0);
}

TEST_CASE("data-parallel: ranks that hold different parameters stop at the checkpoint, nothing written",
          "[data-parallel][real]") {
  const fcm::test::RealClips& d = real_data();
  TrainConfig cfg = small_config();
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(cfg), &d.norm);
  const KinematicLoss<float> loss(cfg.loss.stage1, d.norm);
  const fs::path dir = fs::temp_directory_path() / ("fcm-digest-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  const Run<HybridRepr<float>> micro = train_run<HybridRepr<float>>(cfg, 4, 2);
  for (const bool perturb : {false, true}) {
    INFO((perturb ? "rank 1's parameters changed" : "the same parameters"));
    ThreadGroup group(2);
    std::vector<std::string> errors(2);
    std::vector<std::map<std::string, Matrix<float>>> params(2);
    std::vector<std::thread> ranks;
    for (int r = 0; r < 2; ++r)
      ranks.emplace_back([&, r] {
        ThreadGroup::Rank comm(group, r);
        Autoencoder<HybridRepr<float>> model(cfg.model);
        initialize<float>(model, cfg.seed);
        Trainer<HybridRepr<float>, data::BandaiDataset> trainer(cfg, 1, model, batcher, loss);
        trainer.set_data_parallel(&comm);
        try {
          for (int s = 0; s < 4; ++s) trainer.train_step();
          params[static_cast<size_t>(r)] = snapshot(model);
          if (perturb && r == 1) named_parameters<float>(model)[3].second->value(0, 0) += 1e-3f;
          trainer.save(dir / (perturb ? "bad" : "good"));
        } catch (const RankError& e) {
          errors[static_cast<size_t>(r)] = e.what();
        }
      });
    for (auto& t : ranks) t.join();
    // Two ranks as threads compute what one process with 2 micro-batches computes, bit for bit.
    for (const auto& [name, v] : params[0]) {
      INFO(name);
      CHECK(params[1].at(name) == v);
      CHECK(micro.params.at(name) == v);
    }
    if (perturb) {
      for (const std::string& e : errors) CHECK_THAT(e, Catch::Contains("the ranks hold different parameters") &&
                                                          Catch::Contains("the checkpoint was not written"));
      CHECK_FALSE(fs::exists(dir / "bad" / "model.safetensors"));
    } else {
      CHECK(errors[0].empty());
      CHECK(errors[1].empty());
      CHECK(fs::exists(dir / "good" / "model.safetensors"));
    }
  }
  fs::remove_all(dir);
}
