// Stage 3 (the flow head on a frozen representation): configuration, loss going down on real Bandai-Namco
// clips with gradients reaching the text encoder, the held-out loss, latent statistics, bit-exact resume.
#include <catch2/catch.hpp>

#include "fcm/data/bandai.hpp"
#include "fcm/train/config.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/model.hpp"
#include "fcm/train/flow_stage.hpp"
#include "support/paths.hpp"
#include "support/temp_dir.hpp"
#include "support/tiny_config.hpp"

#include <filesystem>
#include <memory>
#include <sstream>

#include <unistd.h>

namespace fs = std::filesystem;
using namespace fcm;
using namespace fcm::train;

// A text encoder of one's own: the word encoder's features, frozen (no parameters, an empty backward), as a
// pretrained encoder kept fixed would be; its files in stage3/ are its vocabulary and its own weights.
struct FrozenWords {
  using Scalar = float;
  struct Context {};
  explicit FrozenWords(text::WordTextEncoder<float> e) : enc(std::move(e)) {}
  text::TextFeatures<float> encode(const std::vector<std::string>& c) const { return enc.encode(c); }
  text::TextFeatures<float> forward(const std::vector<std::string>& c, Rng*, Context*) const { return enc.encode(c); }
  void backward(const Context&, const Matrix<float>&) {}
  Index dim() const { return enc.dim(); }
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
  static FrozenWords from_run(const fs::path& dir, const run::FlowStageConfig& f) {
    FrozenWords w(text::WordTextEncoder<float>(text::Vocabulary::load(dir / "vocabulary.json"), run::word_encoder_config(f)));
    load_module<float>(dir / "frozen_text.safetensors", w.enc);
    return w;
  }
  void save_files(const fs::path& dir) const {
    enc.vocabulary().save(dir / "vocabulary.json");
    save_module<float>(dir / "frozen_text.safetensors", const_cast<text::WordTextEncoder<float>&>(enc));
  }
  text::WordTextEncoder<float> enc;
};
template <>
struct fcm::run::component_name<FrozenWords> {
  static constexpr std::string_view value = "frozen_words";
};

namespace {

TrainConfig tiny_flow_config() {
  TrainConfig c = test::tiny_three_stage_config();
  c.flow.max_len = 64;
  c.flow.optim.lr = 2e-3;
  c.flow.optim.warmup_steps = 5;
  c.flow.optim.steps = 150;
  c.flow.batch_size = 4;
  c.flow.max_length = 48;
  c.flow.eval_every = 50;
  c.flow.eval_batches = 2;
  c.log.every = 1;
  return c;
}

const char* kTrain[] = {"dataset-1_walk_normal_001", "dataset-1_walk-back_normal_001", "dataset-1_run_normal_001",
                        "dataset-1_bow_normal_001", "dataset-1_kick_normal_001", "dataset-1_bye_normal_001"};
const char* kHeldout[] = {"dataset-1_walk_normal_002", "dataset-1_walk_active_002"};

struct FlowData {
  motion::Normalizer norm;
  std::unique_ptr<data::BandaiDataset> train, heldout;
};

const FlowData& flow_data() {
  static const FlowData d = [] {
    const fs::path dir = fcm::test::data_dir() / "bandai" / "dataset-1" / "data";
    const auto clips = [&](const auto& names) {
      std::vector<data::BandaiClip> out;
      for (const char* c : names) out.push_back(data::parse_bandai_name(dir / (std::string(c) + ".bvh")));
      return out;
    };
    const fs::path h = fcm::test::data_dir() / "humanml3d";
    FlowData r{motion::Normalizer::load(h / "Mean.npy", h / "Std.npy").with_feature_bias(5.0), nullptr, nullptr};
    r.train = std::make_unique<data::BandaiDataset>(clips(kTrain), bandai_clip_features);
    r.heldout = std::make_unique<data::BandaiDataset>(clips(kHeldout), bandai_clip_features);
    return r;
  }();
  return d;
}

data::BatchConfig batch_config(const TrainConfig& c, std::uint64_t seed) {
  data::BatchConfig b;
  b.batch_size = c.flow.batch_size;
  b.crop.max_length = c.flow.max_length;
  b.seed = seed;
  return b;
}

using Head = FlowHead<OrbitBlock<float>>;

std::map<std::string, Matrix<float>> snapshot(Head& h) {
  std::map<std::string, Matrix<float>> out;
  for_each_parameter<float>(h, [&](const std::string& n, Parameter<float>& p) { out[n] = p.value; });
  return out;
}

// A frozen representation (randomly initialised: its latents are a fixed target all the same) and the head.
struct Setup {
  TrainConfig cfg = tiny_flow_config();
  Autoencoder<HybridRepr<float>> rep{cfg.model};
  data::Batcher<data::BandaiDataset> train{*flow_data().train, batch_config(cfg, 1), &flow_data().norm};
  data::Batcher<data::BandaiDataset> heldout{*flow_data().heldout, batch_config(cfg, 2), &flow_data().norm};
  text::Vocabulary vocab = build_vocabulary(all_captions(*flow_data().train, 16), cfg.flow);
  std::pair<RowVector<double>, RowVector<double>> stats;
  Setup() {
    initialize<float>(rep, 11);
    stats = latent_statistics<float>(frozen_encoder(rep), cfg.model.z_dim(), train);
  }
  std::unique_ptr<Head> head(std::uint64_t seed = 3) {
    auto h = std::make_unique<Head>(vocab, cfg.flow, cfg.model.z_dim());
    initialize<float>(*h, seed);
    h->set_latent_statistics(stats.first, stats.second);
    return h;
  }
};

}  // namespace

TEST_CASE("flow config: paper defaults for stage 3, strict keys, round trip", "[train][flow][config]") {
  const TrainConfig d = parse_config_text("{}");
  CHECK(d.flow.block == "orbit");
  CHECK(d.flow.objective == "flow_matching");
  CHECK(d.flow.depth == 15);
  CHECK(d.flow.d_model == 512);
  CHECK(d.flow.heads == 8);
  CHECK(d.flow.dropout == 0.1);
  CHECK(d.flow.max_len == 1024);
  CHECK(d.flow.sample_steps == 40);
  CHECK(d.flow.cfg_scale == 2.0);
  CHECK(d.flow.p_uncond == 0.1);
  const TrainConfig n = parse_config_text(R"({"flow": {"block": "nova", "text": {"dim": 64, "heads": 4}}})");
  CHECK(n.flow.block == "nova");
  CHECK(n.flow.text.dim == 64);
  CHECK(parse_config(to_json(n)).flow.block == "nova");
  CHECK(to_json(parse_config(to_json(tiny_flow_config()))) == to_json(tiny_flow_config()));
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"blocks": 3}})"), Catch::Contains("unknown key 'flow.blocks'"));
  // Component names are open (a user's block has its own): any name parses, and the library's runtime
  // dispatch names the value and its choices.
  CHECK(parse_config_text(R"({"flow": {"block": "comet"}})").flow.block == "comet");
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"block": "Comet!"}})"), Catch::Contains("flow.block 'Comet!'"));
  CHECK_THROWS_WITH(fcm::run::visit_block<float>("comet", [](auto) {}),
                    Catch::Contains("flow.block 'comet'") && Catch::Contains("orbit or nova"));
  CHECK_THROWS_WITH(fcm::run::visit_representation<float>("hybird", [](auto) {}),
                    Catch::Contains("representation 'hybird'") && Catch::Contains("hybrid, latent, token or concat"));
  const TrainConfig dcfg = parse_config_text(
      R"({"flow": {"objective": "diffusion", "sample_steps": 50, "diffusion": {"schedule": "cosine", "prediction": "v", "sampler": "ddim"}}})");
  CHECK(dcfg.flow.diffusion.schedule == fcm::BetaSchedule::Cosine);
  CHECK(dcfg.flow.diffusion.prediction == fcm::Prediction::Velocity);
  CHECK(dcfg.flow.diffusion.sampler == fcm::DiffusionSampler::Ddim);
  CHECK(to_json(parse_config(to_json(dcfg))) == to_json(dcfg));
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"diffusion": {"prediction": "x0"}}})"),
                    Catch::Contains("flow.diffusion.prediction 'x0'") && Catch::Contains("epsilon or v"));
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"objective": "diffusion", "sample_steps": 2000}})"),
                    Catch::Contains("flow.diffusion.train_steps"));
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"text": {"dims": 3}}})"), Catch::Contains("flow.text.dims"));
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"solver": "rk5"}})"), Catch::Contains("flow.solver"));
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"d_model": 30, "heads": 8}})"), Catch::Contains("flow.d_model"));
  CHECK_THROWS_WITH(parse_config_text(R"({"flow": {"optim": {"steps": 0}}})"), Catch::Contains("flow.optim"));
}

TEST_CASE("stage 3 latent statistics normalise the targets to unit scale", "[train][flow]") {
  Setup s;
  const auto& [mean, sd] = s.stats;
  REQUIRE(mean.cols() == s.cfg.model.z_dim());
  CHECK((sd.array() > 0).all());
  auto h = s.head();
  // Over the same pass the normalised latents have mean ~0 and std ~1 per dimension.
  const auto plan = s.train.plan(0);
  RowVector<double> sum = RowVector<double>::Zero(mean.cols()), sq = sum;
  double n = 0;
  for (size_t k = 0; k < plan.size(); ++k) {
    const data::Batch b = s.train.make(plan[k], 0, k);
    const Padding lat = vae_latent_padding(b.padding);
    const Matrix<double> z = h->normalize_latent(s.rep.encode(b.motion, b.padding), lat).cast<double>();
    for (Index r = 0; r < z.rows(); ++r)
      if (lat.valid(r)) sum += z.row(r), sq += z.row(r).array().square().matrix(), n += 1;
    // and denormalize_latent inverts it on the valid rows
    const Matrix<float> back = h->denormalize_latent(z.cast<float>(), lat);
    Matrix<float> want = s.rep.encode(b.motion, b.padding);
    zero_padding(want, lat);
    CHECK((back - want).cwiseAbs().maxCoeff() < 1e-4f);
  }
  CHECK((sum / n).cwiseAbs().maxCoeff() < 1e-4);
  // Unit variance where the latent varies; a constant dimension (here the token part: an untrained
  // quantiser's codebook is still empty, so z_q = 0) keeps the floored std and normalises to 0.
  int varying = 0;
  for (Index d = 0; d < sd.cols(); ++d) {
    INFO("dimension " << d << " std " << sd(d));
    if (sd(d) > 1e-3) {
      ++varying;
      CHECK(std::abs(sq(d) / n - 1.0) < 1e-3);
    } else {
      CHECK(sq(d) / n < 1e-6);
    }
  }
  CHECK(varying >= s.cfg.model.latent_dim);
}

TEST_CASE("stage 3 reduces the flow loss on real clips and trains the text encoder", "[train][flow][real]") {
  Setup s;
  auto head = s.head();
  const auto before = snapshot(*head);
  FlowTrainer<OrbitBlock<float>, data::BandaiDataset> tr(s.cfg, frozen_encoder(s.rep), *head, s.train, &s.heldout);
  std::ostringstream csv;
  tr.set_log(&csv);
  const double heldout0 = tr.heldout_loss();
  CHECK(tr.heldout_loss() == heldout0);  // the same noise and times at every evaluation
  double first = 0, last = 0;
  const int n = 150, w = 25;
  std::vector<double> heldouts;
  for (int k = 0; k < n; ++k) {
    const FlowStepRecord r = tr.train_step();
    REQUIRE(std::isfinite(r.loss));
    if (k < w) first += r.loss / w;
    if (k >= n - w) last += r.loss / w;
    if (!std::isnan(r.heldout)) heldouts.push_back(r.heldout);
  }
  INFO("train loss " << first << " -> " << last << ", held-out " << heldout0 << " -> " << heldouts.back());
  CHECK(last < 0.8 * first);
  REQUIRE(heldouts.size() == 3);  // steps 50, 100, 150
  CHECK(heldouts.back() < heldout0);
  const auto after = snapshot(*head);
  int text_changed = 0, flow_changed = 0;
  for (const auto& [name, v] : before) {
    const bool changed = after.at(name) != v;
    if (name.rfind("text.", 0) == 0) text_changed += changed;
    else if (name.rfind("flow.", 0) == 0) flow_changed += changed;
    else {
      INFO(name);
      CHECK_FALSE(changed);  // the latent statistics are fixed
    }
  }
  CHECK(text_changed > 5);
  CHECK(flow_changed > 20);
  std::istringstream in(csv.str());
  std::string line;
  std::getline(in, line);
  CHECK(line == flow_csv_header());
}

TEST_CASE("stage 3 trains a diffusion head with the run's schedule and prediction, and records its objective",
          "[train][flow][diffusion]") {
  Setup s;
  s.cfg.flow.objective = "diffusion";
  s.cfg.flow.diffusion.schedule = BetaSchedule::Cosine;
  s.cfg.flow.diffusion.prediction = Prediction::Velocity;
  s.cfg.flow.sample_steps = 20;
  auto head = s.head();
  using DiffusionTrainer = FlowTrainer<OrbitBlock<float>, data::BandaiDataset, Diffusion<float>>;
  // The trainer's generator is the config's: a mismatch names both.
  TrainConfig fm = s.cfg;
  fm.flow.objective = "flow_matching";
  CHECK_THROWS_WITH(DiffusionTrainer(fm, frozen_encoder(s.rep), *head, s.train),
                    Catch::Contains("'flow_matching'") && Catch::Contains("'diffusion'"));
  DiffusionTrainer tr(s.cfg, frozen_encoder(s.rep), *head, s.train, &s.heldout);
  const double heldout0 = tr.heldout_loss();
  double first = 0, last = 0;
  const int n = 150, w = 25;
  for (int k = 0; k < n; ++k) {
    const FlowStepRecord r = tr.train_step();
    REQUIRE(std::isfinite(r.loss));
    if (k < w) first += r.loss / w;
    if (k >= n - w) last += r.loss / w;
  }
  const double heldout1 = tr.heldout_loss();
  INFO("train loss " << first << " -> " << last << ", held-out " << heldout0 << " -> " << heldout1);
  CHECK(last < 0.9 * first);
  CHECK(heldout1 < heldout0);
  // The held-out loss is the diffusion objective's: the flow-matching loss of the same head differs.
  TrainConfig as_flow = s.cfg;
  as_flow.flow.objective = "flow_matching";
  FlowTrainer<OrbitBlock<float>, data::BandaiDataset> flow_view(as_flow, frozen_encoder(s.rep), *head, s.train, &s.heldout);
  CHECK(std::abs(flow_view.heldout_loss() - heldout1) > 1e-3);

  const fs::path dir = fs::temp_directory_path() / ("fcm-flow-diffusion-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  tr.save(dir);
  Head loaded(s.vocab, s.cfg.flow, s.cfg.model.z_dim());
  const auto meta = load_module<float>(dir / "model.safetensors", loaded);
  CHECK(meta.at("objective") == "diffusion");
  CHECK(meta.at("block") == "orbit");
  fs::remove_all(dir);
}

TEST_CASE("stage 3 trains a head over a text encoder of one's own, and Model samples the run with it",
          "[train][flow][text]") {
  Setup s;
  text::WordTextEncoder<float> words(s.vocab, word_encoder_config(s.cfg.flow));
  initialize<float>(words, 8);
  using FrozenHead = FlowHead<OrbitBlock<float>, FrozenWords>;
  FrozenHead head(FrozenWords(words), s.cfg.flow, s.cfg.model.z_dim());
  initialize<float>(head, 3);  // visits the flow network only: the frozen encoder has no parameters
  head.set_latent_statistics(s.stats.first, s.stats.second);
  const text::TextFeatures<float> before = head.text_encoder().encode({"a person walks forward"});
  FlowTrainer<OrbitBlock<float>, data::BandaiDataset, FlowMatching<Euler<float>>, FrozenWords> tr(
      s.cfg, frozen_encoder(s.rep), head, s.train);
  double first = 0, last = 0;
  for (int k = 0; k < 60; ++k) {
    last = tr.train_step().loss;
    if (k == 0) first = last;
  }
  CHECK(last < first);
  CHECK(head.text_encoder().encode({"a person walks forward"}).features == before.features);  // frozen

  // A run directory: the representation, the head and the encoder's own files; Model loads it with the type.
  fcm::test::TempDir tmp("fcm-flow-text");
  const fs::path dir = tmp.path;
  write_file_atomically(dir / "config.json", to_json(s.cfg).dump(2) + "\n");
  const fs::path h = fcm::test::data_dir() / "humanml3d";
  for (const char* f : {"Mean.npy", "Std.npy"}) fs::copy_file(h / f, dir / f);
  fs::create_directories(dir / "stage1");
  save_module<float>(dir / "stage1" / "model.safetensors", s.rep);
  tr.save(dir / "stage3");
  write_file_atomically(dir / "stage3" / "config.json", to_json(s.cfg).dump(2) + "\n");
  CHECK(fs::exists(dir / "stage3" / "frozen_text.safetensors"));
  using FrozenModel = Model<HybridRepr<float>, OrbitBlock<float>, FlowMatching<Euler<float>>, FrozenWords>;
  const FrozenModel m = FrozenModel::load(dir);
  CHECK(m.head().text_encoder().encode({"a person walks forward"}).features == before.features);
  CHECK(m.generate("a person walks forward", 16, 1).joints.allFinite());
  // The paper's word-encoder model refuses the run, naming both encoders.
  CHECK_THROWS_WITH(PaperOrbit::load(dir), Catch::Contains("'frozen_words'") && Catch::Contains("'word'"));
  // The encoder's width must be the flow's text input.
  run::FlowStageConfig wide = s.cfg.flow;
  wide.text.dim += 8;
  CHECK_THROWS_WITH(FrozenHead(FrozenWords(words), wide, s.cfg.model.z_dim()), Catch::Contains("text.dim"));
}

TEST_CASE("stage 3 resume from a checkpoint is bit-exact", "[train][flow][resume]") {
  Setup s;
  s.cfg.flow.optim.steps = 10;
  s.cfg.flow.eval_every = 0;
  const int n = 10;
  auto a = s.head();
  FlowTrainer<OrbitBlock<float>, data::BandaiDataset> ta(s.cfg, frozen_encoder(s.rep), *a, s.train);
  for (int k = 0; k < n; ++k) ta.train_step();

  const fs::path dir = fs::temp_directory_path() / ("fcm-flow-resume-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  {
    auto b = s.head();
    FlowTrainer<OrbitBlock<float>, data::BandaiDataset> tb(s.cfg, frozen_encoder(s.rep), *b, s.train);
    for (int k = 0; k < n / 2; ++k) tb.train_step();
    tb.save(dir);
  }
  CHECK(text::Vocabulary::load(dir / "vocabulary.json") == s.vocab);
  auto c = s.head(99);  // a different start: everything must come from the checkpoint
  FlowTrainer<OrbitBlock<float>, data::BandaiDataset> tc(s.cfg, frozen_encoder(s.rep), *c, s.train);
  tc.load(dir);
  CHECK(tc.step() == n / 2);
  for (int k = n / 2; k < n; ++k) tc.train_step();
  const auto pa = snapshot(*a), pc = snapshot(*c);
  for (const auto& [name, v] : pa) {
    INFO(name);
    CHECK(pc.at(name) == v);
  }
  for (const auto& [name, st] : ta.optimizer().state()) {
    INFO(name);
    CHECK(tc.optimizer().state().at(name).exp_avg == st.exp_avg);
  }
  fs::remove_all(dir);
}
