// Representation training (stages 1 and 2): config parsing, loss going down on real Bandai-Namco clips,
// stage 2's freezing, and bit-exact resume from a checkpoint.
#include <catch2/catch.hpp>

#include "fcm/data/bandai.hpp"
#include "fcm/train/config.hpp"
#include "fcm/testing/gradcheck.hpp"
#include "fcm/train/trainer.hpp"
#include "support/bandai_clips.hpp"
#include "support/paths.hpp"

#include <filesystem>
#include <memory>
#include <sstream>

#include <unistd.h>

namespace fs = std::filesystem;
using namespace fcm;
using namespace fcm::train;

namespace {

TrainConfig tiny_config() {
  TrainConfig c;
  c.seed = 7;
  c.model.d_model = 16;
  c.model.layers = 1;
  c.model.heads = 2;
  c.model.mlp_hidden = 32;
  c.model.dropout = 0.1;
  c.model.max_latent_len = 32;
  c.model.token_dim = 8;
  c.model.latent_dim = 8;
  c.model.codebook_size = 32;
  c.model.scales = {4, 2, 1};
  c.optim.lr = 2e-3;
  c.optim.warmup_steps = 10;
  c.optim.steps = 300;
  c.data.batch_size = 4;
  c.data.max_length = 64;
  c.log.every = 1;
  return c;
}

const char* kClips[] = {"dataset-1_bow_active_001", "dataset-1_walk_normal_002", "dataset-1_run_normal_001",
                        "dataset-1_byebye_angry_001", "dataset-1_dash_normal_001"};

// A handful of real clips, imported once for the whole file.
const fcm::test::RealClips& real_data() {
  static const fcm::test::RealClips d = fcm::test::load_real_clips({std::begin(kClips), std::end(kClips)});
  return d;
}

using fcm::test::batch_config;

template <class R>
std::map<std::string, Matrix<float>> snapshot(Autoencoder<R>& m) {
  std::map<std::string, Matrix<float>> out;
  for_each_parameter<float>(m, [&](const std::string& n, Parameter<float>& p) { out[n] = p.value; });
  return out;
}

}  // namespace

TEST_CASE("train config: paper defaults, strict keys, round trip", "[train][config]") {
  const TrainConfig d = parse_config_text("{}");
  CHECK(d.representation == "hybrid");
  CHECK(d.model.d_model == 256);
  CHECK(d.model.layers == 6);
  CHECK(d.model.z_dim() == 256);
  CHECK(d.model.codebook_size == 1024);
  CHECK(d.model.scales == std::vector<Index>{8, 4, 2, 1});
  CHECK(d.loss.commit == 0.01);
  CHECK(d.loss.stage1.fk == 0.5);
  CHECK(d.loss.stage2.vel == 0.2);
  CHECK(d.loss.stage2.acc == 0.05);
  CHECK(d.loss.stage2.jerk == 0.01);
  CHECK(d.loss.stage2.fk == 0.1);
  CHECK(d.loss.distill == 0.02);
  CHECK(d.distill.local_views == 4);
  CHECK(d.distill.crop_min == 0.3);
  CHECK(d.distill.crop_max == 0.7);
  CHECK(d.distill.teacher_temp == 0.04);
  CHECK(d.distill.student_temp == 0.07);

  CHECK_THROWS_WITH(parse_config_text(R"({"model": {"d_modle": 16}})"), Catch::Contains("unknown key 'model.d_modle'"));
  CHECK_THROWS_WITH(parse_config_text(R"({"lr": 1})"), Catch::Contains("unknown key 'lr'"));
  CHECK_THROWS_WITH(parse_config_text(R"({"loss": {"stage2": {"jerks": 1}}})"),
                    Catch::Contains("unknown key 'loss.stage2.jerks'"));
  CHECK_THROWS_WITH(parse_config_text(R"({"loss": {"distill": -1}})"), Catch::Contains("loss.distill"));
  CHECK_THROWS_WITH(parse_config_text(R"({"distill": {"crop_min": 0.8}})"), Catch::Contains("crop_min"));
  CHECK_THROWS_WITH(parse_config_text(R"({"distill": {"views": 3}})"), Catch::Contains("unknown key 'distill.views'"));
  CHECK_THROWS_WITH(parse_config_text(R"({"model": {"layers": "six"}})"), Catch::Contains("model.layers"));
  // Component names are open (components.hpp): any well-formed name parses; a malformed one is named.
  CHECK(parse_config_text(R"({"representation": "both"})").representation == "both");
  CHECK_THROWS_WITH(parse_config_text(R"({"representation": "Hybrid Orbit"})"), Catch::Contains("representation 'Hybrid Orbit'"));
  CHECK_THROWS_WITH(parse_config_text(R"({"representation": 3})"), Catch::Contains("representation"));
  CHECK_THROWS_WITH(parse_config_text("{"), Catch::Contains("not valid JSON"));

  const TrainConfig t = tiny_config();
  const TrainConfig back = parse_config(to_json(t));
  CHECK(to_json(back) == to_json(t));
  CHECK(back.model.scales == t.model.scales);

  const fs::path file = fs::path(FCM_TEST_FIXTURES_DIR) / ".." / ".." / ".." / "configs" / "tiny.json";
  const TrainConfig tiny = load_config(file);
  CHECK(tiny.model.d_model == 16);
}

TEST_CASE("train stage 1 hybrid reduces the loss on real Bandai clips", "[train][real]") {
  const fcm::test::RealClips& d = real_data();
  REQUIRE(d.dataset->size() == std::size(kClips));
  const TrainConfig cfg = tiny_config();
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(cfg), &d.norm);
  const KinematicLoss<float> loss(cfg.loss.stage1, d.norm);
  Autoencoder<HybridRepr<float>> model(cfg.model);
  initialize<float>(model, cfg.seed);
  Trainer<HybridRepr<float>, data::BandaiDataset> tr(cfg, 1, model, batcher, loss);
  std::ostringstream csv;
  tr.set_log(&csv);
  double first = 0, last = 0, first_rec = 0, last_rec = 0;
  const int n = 300, w = 25;
  for (int s = 0; s < n; ++s) {
    const StepRecord r = tr.train_step();
    REQUIRE(std::isfinite(r.losses.total));
    if (s < w) first += r.losses.total / w, first_rec += r.losses.rec / w;
    if (s >= n - w) last += r.losses.total / w, last_rec += r.losses.rec / w;
  }
  INFO("mean loss of the first " << w << " steps " << first << ", of the last " << last << "; rec " << first_rec
                                 << " -> " << last_rec);
  CHECK(last < 0.6 * first);
  CHECK(last_rec < 0.6 * first_rec);
  CHECK(tr.step() == n);
  // The log: header and one row per step, with every column.
  std::istringstream in(csv.str());
  std::string line;
  std::getline(in, line);
  CHECK(line == csv_header());
  int rows = 0;
  while (std::getline(in, line)) {
    ++rows;
    CHECK(std::count(line.begin(), line.end(), ',') == 16);
  }
  CHECK(rows == n);
}

TEST_CASE("train stage 2 fine-tunes only the decoder", "[train][real]") {
  const fcm::test::RealClips& d = real_data();
  TrainConfig cfg = tiny_config();
  cfg.optim.steps = 5;
  cfg.optim.warmup_steps = 1;
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(cfg), &d.norm);
  const KinematicLoss<float> loss(cfg.loss.stage2, d.norm);
  Autoencoder<HybridRepr<float>> model(cfg.model);
  initialize<float>(model, cfg.seed);
  const auto before = snapshot(model);
  Trainer<HybridRepr<float>, data::BandaiDataset> tr(cfg, 2, model, batcher, loss);
  double vel = 0;
  for (int s = 0; s < 5; ++s) vel += tr.train_step().losses.vel;
  CHECK(vel > 0);  // the stage 2 terms are evaluated
  const auto after = snapshot(model);
  int decoder_changed = 0;
  for (const auto& [name, v] : before) {
    if (name.rfind("decoder.", 0) == 0) {
      decoder_changed += (after.at(name) != v) ? 1 : 0;
    } else {
      INFO(name);
      CHECK(after.at(name) == v);  // encoder and representation (incl. codebook state) untouched
    }
  }
  CHECK(decoder_changed > 0);
  for (const auto& [name, st] : tr.optimizer().state()) CHECK(name.rfind("decoder.", 0) == 0);
}

TEMPLATE_TEST_CASE("train resume from a checkpoint is bit-exact", "[train][resume]", HybridRepr<float>,
                   TokenOnlyRepr<float>, LatentOnlyRepr<float>) {
  using R = TestType;
  const fcm::test::RealClips& d = real_data();
  TrainConfig cfg = tiny_config();
  cfg.optim.steps = 16;
  cfg.optim.warmup_steps = 4;
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(cfg), &d.norm);
  const KinematicLoss<float> loss(cfg.loss.stage1, d.norm);
  const int n = 16;  // more than one epoch (5 clips / 4 per batch = 2 batches)

  Autoencoder<R> a(cfg.model);
  initialize<float>(a, cfg.seed);
  Trainer<R, data::BandaiDataset> ta(cfg, 1, a, batcher, loss);
  for (int s = 0; s < n; ++s) ta.train_step();

  const fs::path dir = fs::temp_directory_path() / ("fcm-train-resume-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  {
    Autoencoder<R> b(cfg.model);
    initialize<float>(b, cfg.seed);
    Trainer<R, data::BandaiDataset> tb(cfg, 1, b, batcher, loss);
    for (int s = 0; s < n / 2; ++s) tb.train_step();
    tb.save(dir);
  }
  Autoencoder<R> c(cfg.model);
  initialize<float>(c, cfg.seed + 99);  // different start: everything must come from the checkpoint
  Trainer<R, data::BandaiDataset> tc(cfg, 1, c, batcher, loss);
  tc.load(dir);
  CHECK(tc.step() == n / 2);
  for (int s = n / 2; s < n; ++s) tc.train_step();

  const auto pa = snapshot(a), pc = snapshot(c);
  REQUIRE(pa.size() == pc.size());
  for (const auto& [name, v] : pa) {
    INFO(name);
    CHECK(pc.at(name) == v);
  }
  REQUIRE(ta.optimizer().state().size() == tc.optimizer().state().size());
  for (const auto& [name, st] : ta.optimizer().state()) {
    INFO(name);
    const auto& other = tc.optimizer().state().at(name);
    CHECK(other.step == st.step);
    CHECK(other.exp_avg == st.exp_avg);
    CHECK(other.exp_avg_sq == st.exp_avg_sq);
  }

  SECTION("a checkpoint of another stage or a mismatched pair is refused") {
    Autoencoder<R> e(cfg.model);
    const KinematicLoss<float> loss2(cfg.loss.stage2, d.norm);
    Trainer<R, data::BandaiDataset> te(cfg, 2, e, batcher, loss2);
    CHECK_THROWS_WITH(te.load(dir), Catch::Contains("stage 1"));
    tc.save(dir / "later");
    fs::copy_file(dir / "later" / "model.safetensors", dir / "model.safetensors", fs::copy_options::overwrite_existing);
    Autoencoder<R> f(cfg.model);
    Trainer<R, data::BandaiDataset> tf(cfg, 1, f, batcher, loss);
    // SHA256SUMS catches the swapped file first; without it (a checkpoint of an older version) the steps recorded
    // in the files still do.
    CHECK_THROWS_WITH(tf.load(dir), Catch::Contains("model.safetensors does not match its checksum"));
    fs::remove(dir / fcm::kChecksumFile);
    CHECK_THROWS_WITH(tf.load(dir), Catch::Contains("interrupted save"));
  }
  fs::remove_all(dir);
}

TEST_CASE("train stops at the first non-finite loss before the update, naming step and loss", "[train][numerics]") {
  const fcm::test::RealClips& d = real_data();
  TrainConfig cfg = tiny_config();
  cfg.optim.lr = 1e30;  // one AdamW step moves every parameter by ~1e30: the next forward overflows float
  cfg.optim.min_lr = 0;
  cfg.optim.warmup_steps = 0;
  cfg.optim.clip = 0;
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(cfg), &d.norm);
  const KinematicLoss<float> loss(cfg.loss.stage1, d.norm);
  Autoencoder<HybridRepr<float>> m(cfg.model);
  initialize<float>(m, cfg.seed);
  Trainer<HybridRepr<float>, data::BandaiDataset> t(cfg, 1, m, batcher, loss);
  t.train_step();
  const auto before = snapshot(m);
  const auto adam_before = t.optimizer().state();
  std::string message;
  try {
    for (int s = 0; s < 3; ++s) t.train_step();
  } catch (const fcm::NumericalError& e) {
    message = e.what();
  }
  CHECK_THAT(message, Catch::Contains("stage 1 step 2: the loss '") && Catch::Contains("stopped before the update"));
  CHECK(t.step() == 1);
  for (const auto& [name, v] : snapshot(m)) {
    INFO(name);
    CHECK(before.at(name) == v);  // no half step: the parameters of the last good step
  }
  for (const auto& [name, st] : t.optimizer().state()) CHECK(adam_before.at(name).exp_avg == st.exp_avg);
}

// The whole distillation objective of one stage-1 step, differentiated by forward_backward, against central
// differences: the kinematic, KL and commitment weights are 0 so the objective is lambda_dis * dis alone, and
// dropout is 0 so a step is a deterministic function of the parameters and the step's seed.
TEST_CASE("train distillation gradients match finite differences in double", "[train][distill][gradcheck]") {
  using R = LatentOnlyRepr<double>;
  TrainConfig cfg = tiny_config();
  cfg.model.dropout = 0.0;
  cfg.loss.kl = 0.0;
  cfg.loss.commit = 0.0;
  cfg.loss.distill = 0.5;
  cfg.distill.warmup_steps = 0;
  cfg.distill.prototypes = 16;
  cfg.distill.head_hidden = 12;
  cfg.distill.head_bottleneck = 6;
  cfg.distill.local_views = 2;
  KinematicLossConfig none;
  none.rec = 0.0;
  none.fk = 0.0;
  const KinematicLoss<double> kin(none, real_data().norm);

  Autoencoder<R> model(cfg.model);
  initialize<double>(model, 3);
  auto& mu_head = model.representation().latent().mu_head();
  Distiller<double> distill(model.encoder().config(), mu_head.config().out, cfg.distill, cfg.loss.distill,
                            cfg.optim.steps);
  initialize<double>(distill, 4);
  distill.start_teacher_from(model.encoder(), mu_head);
  // A teacher that differs from the student (as after some EMA steps), so the loss is not at a fixed point.
  for_each_parameter<double>(distill, [](const std::string& n, Parameter<double>& p) {
    if (n.rfind("teacher_", 0) == 0) p.value.array() += 0.05 * p.value.array().sin();
  });
  // DINO's init (std 0.02) leaves the bottleneck of so small a head with a norm ~1e-3, where the L2
  // normalisation makes central differences ill-conditioned; at a norm ~1 they are exact to ~1e-9.
  for_each_parameter<double>(distill, [](const std::string& n, Parameter<double>& p) {
    if (n.rfind("student_head.mlp", 0) == 0) p.value *= 10.0;
  });

  const Padding pad(24, std::vector<Index>{24, 17});
  Matrix<double> x = fcm::testing::random_matrix(2 * 24, motion::kFeatureDim, 11, 0.7);
  zero_padding(x, pad);
  const std::int64_t step = 5;
  // The analytic gradients, into the model and a copy of the distiller (whose centre the step updates: the
  // finite differences below must all see the centre before the step).
  Distiller<double> with_grads = distill;
  {
    Rng rng(99);
    Autoencoder<R>::Context ctx;
    zero_grad<double>(model);
    zero_grad<double>(with_grads);
    const StepLosses s = model.forward_backward(x, pad, kin, cfg.loss, &rng, ctx, &with_grads, step);
    REQUIRE(s.dis_weight == 0.5);
    REQUIRE(s.dis > 0.0);
    CHECK(s.total == Approx(0.5 * s.dis).epsilon(1e-12));
  }

  // Student parameters: the encoder, the mu head (in the model) and the student projection head.
  auto model_params = named_parameters<double>(model);
  auto head_params = named_parameters<double>(with_grads);
  auto distill_params = named_parameters<double>(distill);
  Rng pick(5);
  int checked = 0, nonzero = 0;
  double worst = 0;
  const auto loss_at = [&]() {
    Autoencoder<R> m2 = model;
    Distiller<double> d2 = distill;
    Rng rng(99);
    Autoencoder<R>::Context ctx;
    return m2.forward_backward(x, pad, kin, cfg.loss, &rng, ctx, &d2, step).total;
  };
  const auto probe = [&](Parameter<double>& p, double analytic, Index i, const std::string& name) {
    const double keep = p.value.data()[i];
    const double h = 1e-6;
    p.value.data()[i] = keep + h;
    const double up = loss_at();
    p.value.data()[i] = keep - h;
    const double down = loss_at();
    p.value.data()[i] = keep;
    const double numeric = (up - down) / (2 * h);
    const double err = std::abs(numeric - analytic);
    worst = std::max(worst, err);
    INFO(name << "[" << i << "]: analytic " << analytic << " numeric " << numeric);
    CHECK(err <= 1e-8 + 1e-5 * std::max(std::abs(analytic), std::abs(numeric)));
    ++checked;
    nonzero += std::abs(analytic) > 1e-9 ? 1 : 0;
  };
  for (auto& [name, p] : model_params) {
    const bool student = name.rfind("encoder.", 0) == 0 || name.rfind("repr.latent.mu.", 0) == 0;
    if (!student) {
      INFO(name);
      CHECK(p->grad.cwiseAbs().maxCoeff() == 0.0);  // logvar head and decoder: not in this objective
      continue;
    }
    for (int k = 0; k < 2; ++k) {
      const Index i = static_cast<Index>(pick.below(static_cast<std::uint64_t>(p->value.size())));
      probe(*p, p->grad.data()[i], i, name);
    }
  }
  for (size_t j = 0; j < head_params.size(); ++j) {
    const std::string& name = head_params[j].first;
    Parameter<double>& g = *head_params[j].second;
    if (name.rfind("student_head.", 0) != 0) {
      INFO(name);
      CHECK(g.grad.cwiseAbs().maxCoeff() == 0.0);  // the teacher and the centre get no gradient
      continue;
    }
    for (int k = 0; k < 2; ++k) {
      const Index i = static_cast<Index>(pick.below(static_cast<std::uint64_t>(g.value.size())));
      probe(*distill_params[j].second, g.grad.data()[i], i, name);
    }
  }
  INFO("checked " << checked << " parameters, worst abs error " << worst);
  CHECK(checked > 40);
  CHECK(nonzero > checked / 2);
}

TEST_CASE("train stage 1 distillation: logged, scheduled, teacher follows the student", "[train][distill][real]") {
  const fcm::test::RealClips& d = real_data();
  TrainConfig cfg = tiny_config();
  cfg.optim.steps = 12;
  cfg.optim.warmup_steps = 2;
  cfg.distill.warmup_steps = 4;
  cfg.distill.hold_steps = 4;
  cfg.distill.decay_steps = 2;
  cfg.distill.prototypes = 64;
  const data::Batcher<data::BandaiDataset> batcher(*d.dataset, batch_config(cfg), &d.norm);
  const KinematicLoss<float> loss(cfg.loss.stage1, d.norm);

  Autoencoder<HybridRepr<float>> model(cfg.model);
  initialize<float>(model, cfg.seed);
  Trainer<HybridRepr<float>, data::BandaiDataset> tr(cfg, 1, model, batcher, loss);
  REQUIRE(tr.distiller() != nullptr);
  const auto teacher_at = [&](const std::string& which) {
    for (auto& [n, p] : named_parameters<float>(*tr.distiller()))
      if (n == which) return Matrix<float>(p->value);
    FAIL("no parameter " << which);
    return Matrix<float>();
  };
  const std::string probe = "teacher_encoder.input_proj.weight";
  CHECK(teacher_at(probe) == named_parameters<float>(model.encoder())[0].second->value);  // starts as the student
  std::vector<double> weights, values;
  for (int s = 0; s < 12; ++s) {
    const StepRecord r = tr.train_step();
    weights.push_back(r.losses.dis_weight);
    values.push_back(r.losses.dis);
    REQUIRE(std::isfinite(r.losses.total));
  }
  // warmup 0 -> 0.02 over 4 steps, hold 4, decay over 2, then 0; the loss is computed exactly when weighted.
  const std::vector<double> expect = {0, 0.005, 0.01, 0.015, 0.02, 0.02, 0.02, 0.02, 0.02, 0.01, 0, 0};
  for (size_t s = 0; s < expect.size(); ++s) {
    INFO("step " << s);
    CHECK(weights[s] == Approx(expect[s]).margin(1e-12));
    CHECK((values[s] > 0) == (expect[s] > 0));
  }
  // The teacher moved (EMA of a moving student) but is not the student.
  const Matrix<float> t = teacher_at(probe);
  const Matrix<float>& st = named_parameters<float>(model.encoder())[0].second->value;
  CHECK(t != st);
  CHECK(tr.distiller()->center().cwiseAbs().maxCoeff() > 0);  // the centre was updated

  SECTION("no distiller for the token representation, for stage 2, or with weight 0") {
    Autoencoder<TokenOnlyRepr<float>> tok(cfg.model);
    Trainer<TokenOnlyRepr<float>, data::BandaiDataset> tt(cfg, 1, tok, batcher, loss);
    CHECK(tt.distiller() == nullptr);
    CHECK(tt.train_step().losses.dis_weight == 0.0);
    Autoencoder<HybridRepr<float>> m2(cfg.model);
    Trainer<HybridRepr<float>, data::BandaiDataset> t2(cfg, 2, m2, batcher, loss);
    CHECK(t2.distiller() == nullptr);
    TrainConfig off = cfg;
    off.loss.distill = 0;
    Autoencoder<HybridRepr<float>> m3(cfg.model);
    Trainer<HybridRepr<float>, data::BandaiDataset> t3(off, 1, m3, batcher, loss);
    CHECK(t3.distiller() == nullptr);
  }
}
