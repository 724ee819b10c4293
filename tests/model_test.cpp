// fcm::Model / fcm::AnyModel on a tiny run directory built here without the CLI (randomly initialised
// stages written with the library's own savers), and the kinematic prompt checks on real Bandai-Namco clips.
#include <catch2/catch.hpp>

#include "fcm/eval/metrics.hpp"
#include "fcm/eval/prompts.hpp"
#include "fcm/io/checksums.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/model.hpp"
#include "fcm/train/flow_head.hpp"
#include "fcm/train/trainer.hpp"
#include "support/paths.hpp"
#include "support/temp_dir.hpp"
#include "support/tiny_config.hpp"

#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <memory>
#include <string>
#include <thread>
#include <vector>

namespace fs = std::filesystem;
using namespace fcm;
using namespace fcm::train;

// A representation and a solver of "a user's own", outside the library: the representation reuses the
// hybrid's machinery under its own name; the solver is Euler under another name. Model takes both through
// their contracts and the component_name trait, without any edit of the library.
struct UserRepr : HybridRepr<float> {
  using Hybrid::Hybrid;
};
struct UserEuler : Euler<float> {
  static constexpr const char* name = "user_euler";
};
template <>
struct fcm::run::component_name<UserRepr> {
  static constexpr std::string_view value = "user_repr";
};

namespace {

TrainConfig tiny_config() {
  TrainConfig c = test::tiny_three_stage_config();
  c.flow.max_len = 24;  // with max_latent_len 32: at most 4 * 24 = 96 frames
  c.flow.sample_steps = 6;
  return c;
}

const std::vector<std::string> kCaptions = {"a person walks forward, then turns left", "a person waves their right hand",
                                            "someone walks backward", "a person waves both hands"};

// A complete run directory: config.json, Mean/Std, stage1 (and optionally stage2) autoencoder, stage3 head.
// The head's weights are perturbed away from their zero-initialised final layer so that text and time
// change the velocity (a freshly initialised head outputs v = 0 and every prompt would give z(1) = z(0)).
template <class R = HybridRepr<float>, class Block = OrbitBlock<float>>
void write_run(const fs::path& dir, const TrainConfig& cfg, bool stage2 = false,
               const std::map<std::string, std::string>& extra_meta = {}) {
  fs::create_directories(dir / "stage1");
  fs::create_directories(dir / "stage3");
  write_file_atomically(dir / "config.json", to_json(cfg).dump(2) + "\n");
  write_file_atomically(dir / "stage3" / "config.json", to_json(cfg).dump(2) + "\n");
  const fs::path h = fcm::test::data_dir() / "humanml3d";
  const motion::Normalizer n = motion::Normalizer::load(h / "Mean.npy", h / "Std.npy");
  save_npy(dir / "Mean.npy", n.mean().cast<float>().eval(), {motion::kFeatureDim});
  save_npy(dir / "Std.npy", n.stddev().cast<float>().eval(), {motion::kFeatureDim});
  Autoencoder<R> ae(cfg.model);
  initialize<float>(ae, 11);
  save_module<float>(dir / "stage1" / "model.safetensors", ae);
  if (stage2) {
    fs::create_directories(dir / "stage2");
    initialize<float>(ae, 12);
    save_module<float>(dir / "stage2" / "model.safetensors", ae);
  }
  const text::Vocabulary vocab = build_vocabulary(kCaptions, cfg.flow);
  FlowHead<Block> head(vocab, cfg.flow, cfg.model.z_dim());
  initialize<float>(head, 3);
  Rng rng(99);
  for_each_parameter<float>(head, [&](const std::string&, Parameter<float>& p) {
    if (!p.trainable) return;
    for (Index i = 0; i < p.value.size(); ++i) p.value.data()[i] += static_cast<float>(0.1 * rng.normal());
  });
  RowVector<double> mean(cfg.model.z_dim()), sd(cfg.model.z_dim());
  for (Index d = 0; d < mean.size(); ++d) {
    mean(d) = 0.05 * static_cast<double>(d % 3);
    sd(d) = 0.5 + 0.1 * static_cast<double>(d % 4);
  }
  head.set_latent_statistics(mean, sd);
  vocab.save(dir / "stage3" / "vocabulary.json");
  ModuleSaveOptions mo;
  mo.metadata = {{"step", "1"}, {"stage", "3"}, {"block", cfg.flow.block}};
  for (const auto& [k, v] : extra_meta) mo.metadata[k] = v;
  save_module<float>(dir / "stage3" / "model.safetensors", head, mo);
}

struct Run {
  fcm::test::TempDir tmp{"fcm-model"};
  fs::path dir = tmp / "run";
  Run() { write_run(dir, tiny_config()); }
};

const Run& shared_run() {
  static const Run r;
  return r;
}

bool all_finite(const Matrix<double>& m) { return m.allFinite(); }

std::string message_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "(no exception)";
}

}  // namespace

TEST_CASE("Model loads a run directory and generates motions of the asked length", "[model]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);
  CHECK(m.min_frames() == 4);
  CHECK(m.max_frames() == 96);
  CHECK(m.autoencoder_stage() == 1);
  CHECK(m.config().flow.sample_steps == 6);
  CHECK(m.normalizer().stddev()(0) < motion::Normalizer::load(shared_run().dir / "Mean.npy", shared_run().dir / "Std.npy").stddev()(0));
  for (Index T : {Index(4), Index(7), Index(37), Index(96)}) {
    const Generated g = m.generate("a person walks forward, then turns left", T, 1);
    REQUIRE(g.features.rows() == T);
    REQUIRE(g.features.cols() == 263);
    REQUIRE(g.joints.rows() == T);
    REQUIRE(g.joints.cols() == 66);
    CHECK(all_finite(g.features));
    CHECK(all_finite(g.joints));
    CHECK(g.caption == "a person walks forward, then turns left");
    CHECK(g.seconds.text >= 0);
    CHECK(g.seconds.sampling > 0);
    CHECK(g.seconds.decoding > 0);
    // The joints are the features' recovery (one joint frame per feature frame, facing +Z at frame 0), with
    // the foot clean-up: but for the knees, ankles and toes, moved only vertically, all by the same amount.
    const Matrix<double> raw = motion::recover_from_ric(g.features);
    const double dy = g.joints(0, 1) - raw(0, 1);
    for (int k : {0, 1, 2, 3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21}) {
      CHECK(g.joints.col(3 * k) == raw.col(3 * k));
      CHECK(g.joints.col(3 * k + 2) == raw.col(3 * k + 2));
      CHECK(((g.joints.col(3 * k + 1) - raw.col(3 * k + 1)).array() - dy).abs().maxCoeff() < 1e-12);
    }
    GenerateOptions as_decoded;
    as_decoded.feet.enabled = false;
    const Generated d = m.generate("a person walks forward, then turns left", T, 1, as_decoded);
    CHECK(d.features == g.features);
    CHECK(d.joints == raw);
  }
}

TEST_CASE("Model generation is deterministic in the seed and depends on seed and text", "[model]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);
  const Generated a = m.generate("a person waves their right hand", 40, 7);
  const Generated b = m.generate("a person waves their right hand", 40, 7);
  const Generated c = m.generate("a person waves their right hand", 40, 8);
  const Generated d = m.generate("someone walks backward", 40, 7);
  CHECK(a.features == b.features);
  CHECK(a.joints == b.joints);
  CHECK((a.features - c.features).cwiseAbs().maxCoeff() > 1e-3);
  CHECK((a.features - d.features).cwiseAbs().maxCoeff() > 1e-4);
  // Options: more steps, another guidance scale and the progress callback.
  std::vector<std::pair<int, int>> calls;
  GenerateOptions o;
  o.steps = 3;
  o.cfg_scale = 1.0;
  o.progress = [&](int done, int total) { calls.emplace_back(done, total); };
  const Generated e = m.generate("a person waves their right hand", 40, 7, o);
  REQUIRE(calls.size() == 3);
  CHECK(calls.front() == std::make_pair(1, 3));
  CHECK(calls.back() == std::make_pair(3, 3));
  CHECK((a.features - e.features).cwiseAbs().maxCoeff() > 1e-4);
}

TEST_CASE("Model pins the flow weights at load and unpins them when the head is handed out for writing", "[model]") {
  PaperOrbit m = PaperOrbit::load(shared_run().dir);
  const PaperOrbit& cm = m;
  REQUIRE(cm.head().network().weights_pinned());
  const Generated a = m.generate("a person waves their right hand", 40, 7);
  auto& net = m.head().network();  // writable access
  CHECK_FALSE(net.weights_pinned());
  const Generated b = m.generate("a person waves their right hand", 40, 7);
  CHECK(a.features == b.features);  // the same weights, packed per sample now
  // A change through the writable head is seen by the next sample (nothing stale is kept).
  bool changed = false;
  for (auto& [name, p] : fcm::named_parameters<float>(net))
    if (name == "final.proj.bias") {
      p->value.array() += 0.5f;  // shifts every velocity, hence z(1)
      changed = true;
    }
  REQUIRE(changed);
  const Generated c = m.generate("a person waves their right hand", 40, 7);
  CHECK((a.features - c.features).cwiseAbs().maxCoeff() > 1e-4);
}

TEST_CASE("Model batch generation matches one-by-one generation with the same seeds", "[model]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);
  const std::vector<GenerateRequest> req = {{"a person walks forward, then turns left", 40, 3},
                                            {"a person waves both hands", 17, 4},
                                            {"someone walks backward", 64, 3}};
  const std::vector<Generated> batch = m.generate_batch(req);
  REQUIRE(batch.size() == 3);
  for (size_t i = 0; i < req.size(); ++i) {
    const Generated one = m.generate(req[i].text, req[i].frames, req[i].seed);
    REQUIRE(batch[i].features.rows() == req[i].frames);
    CHECK(batch[i].seed == req[i].seed);
    const double scale = one.features.cwiseAbs().maxCoeff();
    CHECK((batch[i].features - one.features).cwiseAbs().maxCoeff() <= 1e-4 * scale);
    CHECK((batch[i].joints - one.joints).cwiseAbs().maxCoeff() <= 1e-4 * std::max(1.0, one.joints.cwiseAbs().maxCoeff()));
  }
  // The same seed with different texts still gives different motions in one batch.
  CHECK((batch[0].features.topRows(17) - batch[2].features.topRows(17)).cwiseAbs().maxCoeff() > 1e-4);
}

TEST_CASE("Model rejects empty text and lengths outside its range, naming value and range", "[model]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);
  CHECK_THROWS_AS(m.generate("", 40, 0), fcm::ConfigError);
  CHECK_THAT(message_of([&] { m.generate("", 40, 0); }), Catch::Contains("text is empty"));
  CHECK_THAT(message_of([&] { m.generate("!!", 40, 0); }), Catch::Contains("has no word"));
  CHECK_THROWS_AS(m.generate("a person walks", 3, 0), fcm::ConfigError);
  CHECK_THAT(message_of([&] { m.generate("a person walks", 3, 0); }), Catch::Contains("frames = 3") && Catch::Contains("[4, 96]"));
  CHECK_THAT(message_of([&] { m.generate("a person walks", 97, 0); }), Catch::Contains("frames = 97") && Catch::Contains("[4, 96]"));
  CHECK_THROWS_AS(m.generate_batch({}), fcm::ConfigError);
  GenerateOptions o;
  o.steps = -2;
  CHECK_THAT(message_of([&] { m.generate("a person walks", 40, 0, o); }), Catch::Contains("steps"));
  o.steps = 0;
  o.cfg_scale = -1.0;
  CHECK_THAT(message_of([&] { m.generate("a person walks", 40, 0, o); }), Catch::Contains("cfg_scale"));
  // An unseen word is <unk>, not an error.
  CHECK(m.generate("a person moonwalks", 20, 0).features.rows() == 20);
}

TEST_CASE("Model names the prompt words its vocabulary lacks and refuses a prompt without a known one", "[model]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);
  const std::string known = "a person waves their right hand";
  REQUIRE(m.coverage(known).has_value());
  CHECK(m.coverage(known)->unknown.empty());
  CHECK(m.generate(known, 40, 7).unknown_words.empty());
  // Unknown words are listed once each, in order of first appearance.
  const Generated g = m.generate("a person zorbles waves their right hand zorbles quixotically", 40, 7);
  CHECK(g.unknown_words == std::vector<std::string>{"zorbles", "quixotically"});
  const text::WordCoverage c = *m.coverage("a person zorbles waves their right hand zorbles quixotically");
  CHECK(c.read == 9);
  CHECK(c.known == 6);
  // Only unknown words: refused, naming them and the vocabulary file.
  CHECK_THROWS_AS(m.generate("zorbles quixotically", 40, 7), ConfigError);
  CHECK_THAT(message_of([&] { m.generate("zorbles quixotically", 40, 7); }),
             Catch::Contains("'zorbles', 'quixotically' are not in its vocabulary") && Catch::Contains("vocabulary.json"));
  // In a batch, the refusal names the prompt at fault and nothing is generated.
  CHECK_THAT(message_of([&] { m.generate_batch({{known, 40, 1}, {"zorbles", 40, 2}}); }),
             Catch::Contains("'zorbles' is not in its vocabulary"));
  // AnyModel reports the same.
  const AnyModel any = AnyModel::load(shared_run().dir);
  REQUIRE(any.coverage("zorbles").has_value());
  CHECK(any.coverage("zorbles")->knows_nothing());
}

TEST_CASE("Model load reports a missing or corrupt run directory by the file at fault", "[model]") {
  fcm::test::TempDir tmp("fcm-model-bad");
  CHECK_THROWS_AS(PaperOrbit::load(tmp / "nothing"), IoError);
  CHECK_THAT(message_of([&] { PaperOrbit::load(tmp / "nothing"); }), Catch::Contains("not a directory"));
  CHECK_THAT(message_of([&] { PaperOrbit::load(tmp.path); }), Catch::Contains("no config.json"));

  const TrainConfig cfg = tiny_config();
  const auto fresh = [&](const std::string& name) {
    const fs::path d = tmp / name;
    write_run(d, cfg);
    return d;
  };
  fs::path d = fresh("no-stage3-model");
  fs::remove(d / "stage3" / "model.safetensors");
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("no stage3/model.safetensors"));
  d = fresh("no-stage3");
  fs::remove_all(d / "stage3");
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("no stage3/config.json"));
  d = fresh("no-mean");
  fs::remove(d / "Mean.npy");
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("no Mean.npy"));
  d = fresh("no-stage1");
  fs::remove_all(d / "stage1");
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("no stage1/model.safetensors"));
  d = fresh("bad-vocab");
  write_file_atomically(d / "stage3" / "vocabulary.json", "{not json");
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("vocabulary.json"));
  d = fresh("bad-config");
  write_file_atomically(d / "config.json", "{\"model\": {\"d_modle\": 3}}");
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("config.json") && Catch::Contains("d_modle"));
  d = fresh("truncated-head");
  {
    const std::string bytes = read_file_bytes(d / "stage3" / "model.safetensors");
    write_file_atomically(d / "stage3" / "model.safetensors", bytes.substr(0, bytes.size() / 2));
  }
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("stage3/model.safetensors"));
  d = fresh("other-model");
  {
    TrainConfig other = cfg;
    other.model.latent_dim = 16;
    write_file_atomically(d / "stage3" / "config.json", to_json(other).dump(2));
  }
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("stage3/config.json"));

  // The wrong type for the directory: representation, block, objective.
  const fs::path ok = shared_run().dir;
  CHECK_THROWS_AS(LatentOnlyOrbit::load(ok), fcm::ConfigError);
  CHECK_THAT(message_of([&] { LatentOnlyOrbit::load(ok); }), Catch::Contains("'hybrid'") && Catch::Contains("'latent'"));
  CHECK_THAT(message_of([&] { PaperNova::load(ok); }), Catch::Contains("'orbit'") && Catch::Contains("'nova'"));
  CHECK_THAT(message_of([&] { DiffusionOrbit::load(ok); }), Catch::Contains("objective"));
}

TEST_CASE("Model prefers stage 2 and loads Nova, token-only and diffusion runs through their types", "[model]") {
  fcm::test::TempDir tmp("fcm-model-variants");
  TrainConfig cfg = tiny_config();
  write_run(tmp / "s2", cfg, true);
  const PaperOrbit s2 = PaperOrbit::load(tmp / "s2");
  CHECK(s2.autoencoder_stage() == 2);
  CHECK(s2.autoencoder_file().filename() == "model.safetensors");
  CHECK(s2.autoencoder_file().parent_path().filename() == "stage2");

  cfg.flow.block = "nova";
  write_run<HybridRepr<float>, NovaBlock<float>>(tmp / "nova", cfg);
  CHECK(PaperNova::load(tmp / "nova").generate("a person walks", 12, 1).joints.rows() == 12);

  TrainConfig tok = tiny_config();
  tok.representation = "token";
  write_run<TokenOnlyRepr<float>>(tmp / "token", tok);
  CHECK(TokenOnlyOrbit::load(tmp / "token").generate("a person walks", 12, 1).joints.allFinite());

  TrainConfig dif = tiny_config();
  dif.flow.objective = "diffusion";
  dif.flow.sample_steps = 20;
  write_run(tmp / "diffusion", dif, false, {{"objective", "diffusion"}});
  const DiffusionOrbit dm = DiffusionOrbit::load(tmp / "diffusion");
  const Generated g1 = dm.generate("a person walks", 16, 2), g2 = dm.generate("a person walks", 16, 2);
  CHECK(g1.features.allFinite());
  CHECK(g1.features == g2.features);
  CHECK_THROWS_AS(PaperOrbit::load(tmp / "diffusion"), fcm::ConfigError);
}

TEST_CASE("Model takes the concat coupling, a user's own representation and solver, and names both sides of a mismatch",
          "[model]") {
  fcm::test::TempDir tmp("fcm-model-open");
  TrainConfig concat = tiny_config();
  concat.representation = "concat";
  write_run<ConcatHybridRepr<float>>(tmp / "concat", concat);
  CHECK(ConcatOrbit::load(tmp / "concat").generate("a person walks", 12, 1).joints.allFinite());
  CHECK_THROWS_WITH(PaperOrbit::load(tmp / "concat"), Catch::Contains("'concat'") && Catch::Contains("'hybrid'"));
  CHECK_THAT(AnyModel::load(tmp / "concat").description(), Catch::Contains("concat representation"));

  TrainConfig user = tiny_config();
  user.representation = "user_repr";
  write_run<UserRepr>(tmp / "user", user);
  using UserModel = Model<UserRepr, OrbitBlock<float>, FlowMatching<UserEuler>>;
  const UserModel um = UserModel::load(tmp / "user");
  CHECK(UserModel::generator_name() == "flow matching, user_euler");
  // The user's types compute what the library's do on the same weights.
  const PaperOrbit as_hybrid = [&] {
    fs::copy(tmp / "user", tmp / "as-hybrid", fs::copy_options::recursive);
    for (const char* f : {"config.json", "stage3/config.json"})
      write_file_atomically(tmp / "as-hybrid" / f, to_json(tiny_config()).dump(2) + "\n");
    return PaperOrbit::load(tmp / "as-hybrid");
  }();
  CHECK(um.generate("a person walks", 16, 3).features == as_hybrid.generate("a person walks", 16, 3).features);
  CHECK_THROWS_WITH(PaperOrbit::load(tmp / "user"), Catch::Contains("'user_repr'") && Catch::Contains("'hybrid'"));
  CHECK_THROWS_WITH(AnyModel::load(tmp / "user"),
                    Catch::Contains("representation 'user_repr'") && Catch::Contains("hybrid, latent, token or concat"));
  CHECK_THROWS_WITH(UserModel::load(tmp / "concat"), Catch::Contains("'concat'") && Catch::Contains("'user_repr'"));
}

TEST_CASE("AnyModel loads a diffusion run with its own sampler and refuses an ODE solver for it", "[model]") {
  fcm::test::TempDir tmp("fcm-model-any-diffusion");
  TrainConfig dif = tiny_config();
  dif.flow.objective = "diffusion";
  dif.flow.sample_steps = 10;
  dif.flow.diffusion.sampler = DiffusionSampler::Ddim;
  write_run(tmp / "d", dif, false, {{"objective", "diffusion"}});
  const AnyModel any = AnyModel::load(tmp / "d");
  CHECK(any.solver() == "ddim");
  CHECK_THAT(any.description(), Catch::Contains("diffusion"));
  CHECK(any.generate("a person walks", 16, 4).features == DiffusionOrbit::load(tmp / "d").generate("a person walks", 16, 4).features);
  CHECK_THROWS_WITH(AnyModel::load(tmp / "d", "heun"), Catch::Contains("'heun'") && Catch::Contains("diffusion"));
  // A flow-matching run's head is refused by the diffusion type, by the config's objective.
  CHECK_THROWS_WITH(DiffusionOrbit::load(shared_run().dir),
                    Catch::Contains("flow.objective 'flow_matching'") && Catch::Contains("'diffusion'"));
}

TEST_CASE("AnyModel picks the type from the run and the solver name", "[model]") {
  const fs::path dir = shared_run().dir;
  const AnyModel any = AnyModel::load(dir);
  CHECK(any.solver() == "euler");
  CHECK_THAT(any.description(), Catch::Contains("hybrid") && Catch::Contains("orbit") && Catch::Contains("euler"));
  const PaperOrbit typed = PaperOrbit::load(dir);
  CHECK(any.generate("a person waves both hands", 30, 5).features == typed.generate("a person waves both hands", 30, 5).features);
  const AnyModel rk4 = AnyModel::load(dir, "rk4");
  const OrbitRK4 typed_rk4 = OrbitRK4::load(dir);
  CHECK(rk4.generate("a person waves both hands", 30, 5).features == typed_rk4.generate("a person waves both hands", 30, 5).features);
  CHECK((rk4.generate("a person waves both hands", 30, 5).features - typed.generate("a person waves both hands", 30, 5).features)
            .cwiseAbs()
            .maxCoeff() > 1e-6);
  CHECK(AnyModel::load(dir, "heun").max_frames() == 96);
  CHECK_THAT(message_of([&] { AnyModel::load(dir, "leapfrog"); }), Catch::Contains("solver 'leapfrog'"));
  CHECK_THROWS_AS(AnyModel::load(dir / "missing"), IoError);
}

TEST_CASE("Model thread count changes nothing but speed", "[model]") {
  PaperOrbit m = PaperOrbit::load(shared_run().dir);
  const Generated one = m.generate("a person walks forward, then turns left", 60, 9);
  m.set_threads(2);
  CHECK(m.threads() == 2);
  const Generated a = m.generate("a person walks forward, then turns left", 60, 9);
  const Generated b = m.generate("a person walks forward, then turns left", 60, 9);
  CHECK(a.features == b.features);
  CHECK((a.features - one.features).cwiseAbs().maxCoeff() <= 1e-4 * one.features.cwiseAbs().maxCoeff());
}

TEST_CASE("Model refuses a batch whose buffers exceed the available memory, before allocating", "[model][limits]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);
  const std::uint64_t one = m.generation_bytes(1, 96);
  CHECK(one > 96 * (263 + 66) * sizeof(double));  // at least the results themselves
  const std::uint64_t memo = m.head().network().step_memo_limit();
  CHECK(m.generation_bytes(1000, 96) - memo == 1000 * (one - memo));
  CHECK(m.generation_bytes(1, 48) < one);
  CHECK(m.generation_bytes(Index(1) << 62, 96) == std::numeric_limits<std::uint64_t>::max());  // saturates
  const auto available = fcm::available_memory_bytes();
  REQUIRE(available.has_value());  // Linux: /proc/meminfo
  CHECK(*available > 0);
  const Index too_many = static_cast<Index>(*available / (one - memo) + 1);
  CHECK_THROWS_AS(m.check_memory(too_many, 96), fcm::ConfigError);
  CHECK_THAT(message_of([&] { m.check_memory(too_many, 96); }),
             Catch::Contains(std::to_string(too_many) + " motions of 96 frames need about") && Catch::Contains("smaller batches"));
  CHECK_NOTHROW(m.check_memory(1, 96));
}

TEST_CASE("Model generate called from 4 threads at once gives the bytes of the calls one by one", "[model][threads]") {
  const std::vector<GenerateRequest> req = {{"a person walks forward, then turns left", 60, 1},
                                            {"a person waves both hands", 33, 2},
                                            {"someone walks backward", 96, 3},
                                            {"a person waves their right hand", 12, 4}};
  for (const int model_threads : {1, 2}) {
    PaperOrbit m = PaperOrbit::load(shared_run().dir);
    m.set_threads(model_threads);  // 2: the callers also share the worker pool (core/parallel.hpp)
    const PaperOrbit& cm = m;      // generate is const: what the threads are allowed to call together
    std::vector<Generated> serial;
    for (const auto& r : req) serial.push_back(cm.generate(r.text, r.frames, r.seed));
    const std::vector<Generated> serial_batch = cm.generate_batch(req);
    std::vector<Generated> par(req.size());
    std::vector<std::vector<Generated>> par_batch(req.size());
    std::vector<std::thread> threads;
    for (size_t i = 0; i < req.size(); ++i)
      threads.emplace_back([&, i] {
        for (int rep = 0; rep < 3; ++rep) {  // overlapping calls, not one after another
          par[i] = cm.generate(req[i].text, req[i].frames, req[i].seed);
          par_batch[i] = cm.generate_batch(req);
        }
      });
    for (auto& t : threads) t.join();
    for (size_t i = 0; i < req.size(); ++i) {
      INFO("model threads " << model_threads << ", request " << i);
      CHECK(par[i].features == serial[i].features);
      CHECK(par[i].joints == serial[i].joints);
      for (size_t k = 0; k < req.size(); ++k) CHECK(par_batch[i][k].features == serial_batch[k].features);
    }
  }
}

TEST_CASE("Model load verifies SHA256SUMS and names the file that does not match", "[model][checksums]") {
  fcm::test::TempDir tmp("fcm-model-sums");
  const fs::path d = tmp / "run";
  write_run(d, tiny_config());
  fcm::write_checksums(d, {"config.json", "Mean.npy", "Std.npy"});
  fcm::write_checksums(d / "stage1", {"model.safetensors"});
  fcm::write_checksums(d / "stage3", {"config.json", "model.safetensors", "vocabulary.json"});
  const Generated a = PaperOrbit::load(d).generate("a person walks forward", 20, 5);
  CHECK(a.features == PaperOrbit::load(shared_run().dir).generate("a person walks forward", 20, 5).features);

  // One flipped bit of the head: refused before any weight is read, naming the file (load_module alone
  // would accept it, the value being finite).
  std::string bytes = read_file_bytes(d / "stage3" / "model.safetensors");
  bytes[bytes.size() - 2] = static_cast<char>(bytes[bytes.size() - 2] ^ 0x10);
  write_file_atomically(d / "stage3" / "model.safetensors", bytes);
  CHECK_THROWS_AS(PaperOrbit::load(d), fcm::FormatError);
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }),
             Catch::Contains("stage3/model.safetensors does not match its checksum in") && Catch::Contains("SHA256SUMS"));
  CHECK_THAT(message_of([&] { AnyModel::load(d); }), Catch::Contains("stage3/model.safetensors does not match"));
  fcm::write_checksums(d / "stage3", {"config.json", "model.safetensors", "vocabulary.json"});
  CHECK_NOTHROW(PaperOrbit::load(d));
  // The run's statistics are covered too.
  const std::string std_bytes = read_file_bytes(d / "Std.npy");
  write_file_atomically(d / "Std.npy", read_file_bytes(d / "Mean.npy"));
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("Std.npy does not match"));
  write_file_atomically(d / "Std.npy", std_bytes);
  // A file the manifest does not list (a config.json a user's own loop wrote beside TrainLoop's checkpoint) is
  // not checked; the checkpoint's weights must be listed.
  fcm::write_checksums(d / "stage3", {"model.safetensors"});
  CHECK_NOTHROW(PaperOrbit::load(d));
  fcm::write_checksums(d / "stage3", {"config.json", "vocabulary.json"});
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }), Catch::Contains("stage3/model.safetensors is not listed in"));
  // A checkpoint whose save was interrupted is named, with the command that finishes it.
  fcm::write_checksums(d / "stage3", {"config.json", "model.safetensors", "vocabulary.json"});
  fs::create_directories(d / "stage3" / fcm::kStagingDir);
  CHECK_THAT(message_of([&] { PaperOrbit::load(d); }),
             Catch::Contains("stage3/checkpoint.next") && Catch::Contains("--stage 3 --resume"));
}

// ---------------------------------------------------------------------------------------------------------
// Kinematic prompt checks on real clips.

namespace {

struct Clip {
  std::string name;
  Matrix<double> joints;
};

// Joints exactly as a generated motion arrives: BVH -> features (the training pipeline) -> recover_from_ric.
Clip load_clip(int dataset, const std::string& name) {
  const fs::path p = fcm::test::data_dir() / "bandai" / ("dataset-" + std::to_string(dataset)) / "data" / (name + ".bvh");
  return {name, motion::recover_from_ric(bandai_clip_features(p).cast<double>().eval())};
}

const std::vector<std::string> kStyles2 = {"active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful"};

// Takes whose motion goes the other way from their label, by their root paths (the clip walks +Z, then
// towards -X, i.e. to the character's right, in "walk-turn-left_masculine_006"); right_masculine_006 turns
// 260 deg to the LEFT, ending where a 100 deg right turn would. Not counted; asserted below as what they are.
const std::map<std::string, std::string> kMislabelled = {{"dataset-2_walk-turn-left_masculine_006", "right"},
                                                         {"dataset-2_walk-turn-left_masculine_007", "right"},
                                                         {"dataset-2_walk-turn-right_masculine_006", "left"},
                                                         {"dataset-2_walk-turn-right_masculine_007", "left"}};

// joints with x -> -x and every left joint swapped with its right twin: the mirror image of the motion.
Matrix<double> mirrored(const Matrix<double>& j) {
  static const int twin[22] = {0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20};
  Matrix<double> out(j.rows(), j.cols());
  for (int k = 0; k < 22; ++k) {
    out.col(3 * k) = -j.col(3 * twin[k]);
    out.col(3 * k + 1) = j.col(3 * twin[k] + 1);
    out.col(3 * k + 2) = j.col(3 * twin[k] + 2);
  }
  return out;
}

}  // namespace

TEST_CASE("turn check classifies every real Bandai walk-turn clip by its side", "[eval][prompts]") {
  using eval::classify_turn;
  int checked = 0;
  for (const std::string side : {"left", "right"})
    for (const std::string& style : kStyles2)
      for (int take = 1; take <= 8; ++take) {
        const std::string name = "dataset-2_walk-turn-" + side + "_" + style + "_00" + std::to_string(take);
        const Clip c = load_clip(2, name);
        const eval::Classification r = classify_turn(c.joints);
        const auto wrong = kMislabelled.find(name);
        INFO(name << ": dominant yaw change " << r.value << " rad");
        if (wrong != kMislabelled.end()) {
          CHECK(r.label == wrong->second);
          continue;
        }
        CHECK(r.label == side);
        CHECK(std::abs(r.value) > 1.4);  // ~80 deg or more: far from the 45 deg threshold
        // Mirroring the motion mirrors the turn.
        CHECK(classify_turn(mirrored(c.joints)).label == (side == "left" ? "right" : "left"));
        ++checked;
      }
  CHECK(checked == 108);
  // Straight walks do not turn.
  for (const std::string& style : kStyles2) {
    const Clip c = load_clip(2, "dataset-2_walk_" + style + "_001");
    INFO(c.name);
    CHECK(classify_turn(c.joints).label == "none");
  }
}

TEST_CASE("hand check tells left, right and both-hand waves and raises apart on real clips", "[eval][prompts]") {
  using eval::classify_hand;
  for (const std::string motion : {"wave", "raise-up"})
    for (const std::string side : {"left", "right", "both"})
      for (const std::string& style : kStyles2)
        for (int take : {1, 5}) {
          const std::string name = "dataset-2_" + motion + "-" + side + (side == "both" ? "-hands" : "-hand") + "_" + style +
                                   "_00" + std::to_string(take);
          const Clip c = load_clip(2, name);
          const eval::WristTravel w = eval::wrist_travel(c.joints);
          INFO(name << ": wrist travel left " << w.left << " m, right " << w.right << " m");
          CHECK(classify_hand(c.joints).label == side);
          const std::string mirror = side == "both" ? "both" : side == "left" ? "right" : "left";
          CHECK(classify_hand(mirrored(c.joints)).label == mirror);
        }
}

TEST_CASE("direction check tells real walks forward from walks backward", "[eval][prompts]") {
  const std::vector<std::string> styles1 = {"active", "angry", "childish", "chimpira", "feminine", "giant",
                                            "happy", "masculinity", "musical", "normal", "not-confident", "old",
                                            "proud", "sad", "tired"};
  int n = 0;
  for (const std::string& style : styles1)
    for (const std::string& what : {std::string("walk"), std::string("walk-back")}) {
      const fs::path p = fcm::test::data_dir() / "bandai" / "dataset-1" / "data" / ("dataset-1_" + what + "_" + style + "_001.bvh");
      if (!fs::exists(p)) continue;
      const Clip c = load_clip(1, "dataset-1_" + what + "_" + style + "_001");
      const eval::Classification r = eval::classify_direction(c.joints);
      INFO(c.name << ": forward travel " << r.value << " m");
      CHECK(r.label == (what == "walk" ? "forward" : "backward"));
      CHECK(eval::classify_direction(mirrored(c.joints)).label == r.label);  // a mirror walks the same way
      ++n;
    }
  CHECK(n >= 28);
  // A standing wave goes nowhere.
  CHECK(eval::classify_direction(load_clip(2, "dataset-2_wave-left-hand_normal_001").joints).label == "none");
}

TEST_CASE("foot skating of real clips: walking slides in a tenth to a quarter of its steps, standing in none", "[eval][skating]") {
  // eval::foot_skating_ratio (eval/metrics.hpp; its definition is tested in eval_metrics_test.cpp) on real
  // clips through the feature pipeline, the floor at y = 0 as recover_from_ric places them.
  for (const char* name : {"dataset-1_walk_normal_001", "dataset-1_walk_normal_002", "dataset-1_walk_active_001",
                           "dataset-1_walk_active_002"}) {
    INFO(name);
    const double r = eval::foot_skating_ratio(load_clip(1, name).joints);
    CHECK(r >= 0.08);
    CHECK(r <= 0.25);
  }
  for (const char* name : {"dataset-1_bow_normal_001", "dataset-1_bye_normal_001"}) {
    INFO(name);
    CHECK(eval::foot_skating_ratio(load_clip(1, name).joints) <= 0.02);
  }
}

TEST_CASE("prompt suite evaluation scores a generator per attribute", "[eval][prompts]") {
  // A "generator" that returns a real clip of the prompt's class: 100% on every attribute.
  const std::map<std::string, std::string> clip_of = {
      {"turn:left", "dataset-2_walk-turn-left_normal_001"},       {"turn:right", "dataset-2_walk-turn-right_normal_001"},
      {"hand:left", "dataset-2_wave-left-hand_normal_001"},       {"hand:right", "dataset-2_wave-right-hand_normal_001"},
      {"hand:both", "dataset-2_wave-both-hands_normal_001"},      {"direction:forward", "dataset-1_walk_normal_001"},
      {"direction:backward", "dataset-1_walk-back_normal_001"}};
  std::map<std::string, Matrix<double>> cache;
  const auto real = [&](const eval::PromptCase& c, const std::vector<std::uint64_t>& seeds) {
    const std::string name = clip_of.at(eval::to_string(c.attribute) + ":" + c.expected);
    if (!cache.count(name)) cache[name] = load_clip(name[8] == '1' ? 1 : 2, name).joints;
    return std::vector<Matrix<double>>(seeds.size(), cache[name]);
  };
  eval::PromptEvalOptions opt;
  opt.seeds = 2;
  const eval::PromptSuite suite = eval::default_prompt_suite();
  const eval::PromptReport rep = eval::evaluate_prompt_suite(real, suite, opt);
  REQUIRE(rep.attributes.size() == 3);
  CHECK(rep.total() == static_cast<Index>(2 * suite.size()));
  for (const auto& a : rep.attributes) {
    INFO(eval::to_string(a.attribute));
    CHECK(a.accuracy() == 1.0);
  }
  // The same clips mirrored: every turn and one-hand case flips, "both" and directions stay.
  const auto flipped = [&](const eval::PromptCase& c, const std::vector<std::uint64_t>& s) {
    auto v = real(c, s);
    for (auto& j : v) j = mirrored(j);
    return v;
  };
  const eval::PromptReport m = eval::evaluate_prompt_suite(flipped, suite, opt);
  CHECK(m.attributes[0].accuracy() == 0.0);             // turn
  CHECK(m.attributes[1].accuracy() == Approx(2.0 / 6));  // hand: only "both"
  CHECK(m.attributes[2].accuracy() == 1.0);             // direction

  // A model runs through the same evaluator (a random one: only the bookkeeping is checked).
  const PaperOrbit model = PaperOrbit::load(shared_run().dir);
  eval::PromptSuite small = {{"a person walks forward, then turns left", eval::PromptAttribute::Turn, "left", 40},
                             {"a person waves both hands", eval::PromptAttribute::Hand, "both", 40}};
  const eval::PromptReport r = eval::evaluate_prompts(model, small, opt);
  CHECK(r.total() == 4);
  CHECK(r.outcomes[1].seed == 1);
  CHECK_THROWS_AS(eval::evaluate_prompt_suite(real, {{"x", eval::PromptAttribute::Hand, "up", 40}}, opt), fcm::ConfigError);
}

TEST_CASE("Model continues a real clip: its frames unchanged, the new ones joined on at its last frame", "[model][control]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);  // window: 96 frames
  const Matrix<double> walk = load_clip(1, "dataset-1_walk_normal_001").joints;
  REQUIRE(walk.rows() > 120);
  for (const Index P : {Index(9), Index(40), walk.rows()}) {  // shortest, inside the window, longer than it
    INFO("prefix of " << P << " frames");
    const Matrix<double> prefix = walk.topRows(P);
    const Generated g = m.continue_motion(prefix, "a person turns left", 30, 3);
    REQUIRE(g.joints.rows() == P + 30);
    CHECK(g.frames == P + 30);
    CHECK(g.joints.topRows(P) == prefix);  // bit for bit
    CHECK(g.joints.allFinite());
    // Decoded window: the last min(P, 96 - 30) prefix frames and the 30 new ones.
    CHECK(g.features.rows() == std::min<Index>(P, 66) + 30);
    // Joined on: the velocity change into the first new frame (max over joints and axes) is within the clip's
    // own largest one, even from this tiny model (measured 0.01-0.02 against 0.08 m/frame^2; the bundled
    // model's: tests/cli/control_test.py).
    const auto accel = [](const Matrix<double>& j, Index t) {
      return (j.row(t) - 2 * j.row(t - 1) + j.row(t - 2)).cwiseAbs().maxCoeff();
    };
    double clip_accel = 0;
    for (Index t = 2; t < walk.rows(); ++t) clip_accel = std::max(clip_accel, accel(walk, t));
    CHECK(accel(g.joints, P) <= clip_accel);
    // Same call, same bits; another seed, another continuation.
    CHECK(m.continue_motion(prefix, "a person turns left", 30, 3).joints == g.joints);
    CHECK((m.continue_motion(prefix, "a person turns left", 30, 4).joints - g.joints).cwiseAbs().maxCoeff() > 1e-4);
  }
  CHECK_THROWS_WITH(m.continue_motion(walk.topRows(8), "a person walks", 30, 0),
                    Catch::Contains("the prefix has 8 frames, at least 9 are needed"));
  CHECK_THROWS_WITH(m.continue_motion(walk, "a person walks", 88, 0),
                    Catch::Contains("88 new frames leave no room") && Catch::Contains("at most 87 new frames"));
  CHECK_THROWS_WITH(m.continue_motion(walk.leftCols(63), "a person walks", 30, 0), Catch::Contains("prefix must be joints [P, 66]"));
  CHECK_THROWS_WITH(m.continue_motion(walk, "", 30, 0), Catch::Contains("text is empty"));
  // Through AnyModel, the same bits as the typed model.
  CHECK(AnyModel::load(shared_run().dir).continue_motion(walk.topRows(40), "a person turns left", 30, 3).joints ==
        m.continue_motion(walk.topRows(40), "a person turns left", 30, 3).joints);
}

TEST_CASE("Model in-betweens keyframes of a real clip: the keys' frames unchanged, the motion between them continuous",
          "[model][control][inbetween]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);  // window: 96 frames
  const Matrix<double> walk = load_clip(1, "dataset-1_walk_normal_001").joints;
  // A pose at frame 0, a 24-frame stretch at 40 (its latent rows held) and a pose at 89, all from the real walk
  // (its frames 0, 60-83 and 120: the walk is faster than this timing asks, the model must fill in).
  const std::vector<motion::KeySpan> keys = {{0, walk.topRows(1)}, {40, walk.middleRows(60, 24)}, {89, walk.middleRows(120, 1)}};
  const auto accel = [](const Matrix<double>& j, Index t) { return (j.row(t) - 2 * j.row(t - 1) + j.row(t - 2)).cwiseAbs().maxCoeff(); };
  double clip_accel = 0;
  for (Index t = 2; t < walk.rows(); ++t) clip_accel = std::max(clip_accel, accel(walk, t));
  for (const bool hold : {true, false}) {
    INFO("hold_latent " << hold);
    InbetweenOptions ib;
    ib.hold_latent = hold;
    const Generated g = m.inbetween(keys, "a person walks forward", 96, 5, {}, ib);
    GenerateOptions decoded_feet;
    decoded_feet.feet.enabled = false;
    const Generated raw = m.inbetween(keys, "a person walks forward", 96, 5, decoded_feet, ib);
    REQUIRE(g.joints.rows() == 96);
    CHECK(g.features.rows() == 96);
    CHECK(g.joints.allFinite());
    for (const motion::KeySpan& k : keys) CHECK(g.joints.middleRows(k.frame, k.joints.rows()) == k.joints);  // bit for bit
    // Continuous into and out of every key: no frame-to-frame velocity change above 1.5x the real walk's own
    // largest (measured 1.1x) before the foot clean-up, whose locks (this tiny model's contact channels say
    // "planted" all the time) add their own (docs/control.md); after it, the keys are still the keys.
    for (const motion::KeySpan& k : keys) CHECK(raw.joints.middleRows(k.frame, k.joints.rows()) == k.joints);
    double worst = 0;
    Index at = 0;
    for (Index t = 2; t < 96; ++t)
      if (accel(raw.joints, t) > worst) worst = accel(raw.joints, t), at = t;
    INFO("largest velocity change " << worst << " m/frame^2 at frame " << at << ", the walk's " << clip_accel);
    CHECK(worst <= 1.5 * clip_accel);
    CHECK(m.inbetween(keys, "a person walks forward", 96, 5, {}, ib).joints == g.joints);
  }
  CHECK((m.inbetween(keys, "a person walks forward", 96, 5).joints - m.inbetween(keys, "a person walks forward", 96, 5, {}, {8, false, {}}).joints)
            .cwiseAbs()
            .maxCoeff() > 1e-4);  // holding the keys' latent rows changes what the model makes
  CHECK_THROWS_WITH(m.inbetween({{0, walk.topRows(1)}, {0, walk.topRows(1)}}, "a person walks", 96, 0),
                    Catch::Contains("keyframe 1 (at frame 0) overlaps keyframe 0"));
  CHECK_THROWS_WITH(m.inbetween({{90, walk.topRows(7)}}, "a person walks", 96, 0),
                    Catch::Contains("keyframe 0 (at frame 90) with 7 frames does not fit in the motion's 96 frames"));
  CHECK_THROWS_WITH(m.inbetween({}, "a person walks", 96, 0), Catch::Contains("no keyframes"));
  CHECK_THROWS_WITH(m.inbetween(keys, "a person walks", 97, 0), Catch::Contains("outside the model's range [4, 96]"));
  CHECK(AnyModel::load(shared_run().dir).inbetween(keys, "a person turns left", 96, 3).joints ==
        m.inbetween(keys, "a person turns left", 96, 3).joints);
}

TEST_CASE("Model edits part of a real clip: the frames and joints outside the edit unchanged", "[model][control][edit]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);  // window: 96 frames
  const Matrix<double> walk = load_clip(1, "dataset-1_walk_normal_001").joints;  // 129 frames
  REQUIRE(walk.rows() == 129);
  const motion::JointMask upper = motion::parse_joint_set("upper"), lower = motion::parse_joint_set("lower");
  for (const auto& [first, last] : {std::pair<Index, Index>{0, 20}, {50, 90}, {100, 128}}) {  // start, middle, end
    INFO("edit [" << first << ", " << last << "]");
    const Generated g = m.edit(walk, first, last, upper, "a person waves both hands", 2);
    REQUIRE(g.joints.rows() == walk.rows());
    CHECK(g.joints.topRows(first) == walk.topRows(first));  // bit for bit
    CHECK(g.joints.bottomRows(walk.rows() - last - 1) == walk.bottomRows(walk.rows() - last - 1));
    for (int j : {0, 1, 2, 4, 5, 7, 8, 10, 11}) CHECK(g.joints.middleCols(3 * j, 3) == walk.middleCols(3 * j, 3));
    CHECK((g.joints - walk).cwiseAbs().maxCoeff() > 1e-3);  // the edit did something
    CHECK(m.edit(walk, first, last, upper, "a person waves both hands", 2).joints == g.joints);
    // The legs, edited whole with the feet cleaned: the upper body and the frames outside stay.
    const Generated l = m.edit(walk, first, last, lower, "a person kicks", 2);
    CHECK(l.joints.topRows(first) == walk.topRows(first));
    for (int j : {0, 3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21}) CHECK(l.joints.middleCols(3 * j, 3) == walk.middleCols(3 * j, 3));
  }
  CHECK_THROWS_WITH(m.edit(walk, 100, 129, upper, "a person waves", 0), Catch::Contains("is not inside the motion's frames [0, 128]"));
  CHECK_THROWS_WITH(m.edit(walk, 0, 99, upper, "a person waves", 0), Catch::Contains("more than the model's window of 96"));
  CHECK_THROWS_WITH(m.edit(walk, 0, 20, motion::JointMask{}, "a person waves", 0), Catch::Contains("no joint to edit"));
  CHECK(AnyModel::load(shared_run().dir).edit(walk, 50, 90, upper, "a person waves", 1).joints ==
        m.edit(walk, 50, 90, upper, "a person waves", 1).joints);
}

TEST_CASE("Model makes one long motion of several prompts, each part continuing the last", "[model][control]") {
  const PaperOrbit m = PaperOrbit::load(shared_run().dir);  // window 96: pieces of at most 48 new frames
  const std::vector<MotionSegment> segments = {{"a person walks forward", 40}, {"a person turns left", 70},
                                               {"a person waves both hands", 130}};
  const Generated g = m.generate_sequence(segments, 11);
  REQUIRE(g.joints.rows() == 240);
  REQUIRE(g.features.rows() == 240);
  CHECK(g.frames == 240);
  CHECK(g.joints.allFinite());
  CHECK(g.caption == "a person walks forward / a person turns left / a person waves both hands");
  // The first segment is a generation of its own, seed as given.
  CHECK(g.joints.topRows(40) == m.generate("a person walks forward", 40, 11).joints);
  // The second is the first continued in pieces of at most 48 frames, 48 + 22 (seeds + 1, + 2); the third's
  // first piece continues the two (seed + 3). Joins: 40, 88, 110, 158, 206. Each piece stands on the model's
  // ground, y = 0, not on the lowest point of what it continues.
  const ContinueOptions own_ground{8, 0.0};
  CHECK(g.joints.topRows(88) == m.continue_motion(g.joints.topRows(40), "a person turns left", 48, 12, {}, own_ground).joints);
  CHECK(g.joints.topRows(110) == m.continue_motion(g.joints.topRows(88), "a person turns left", 22, 13, {}, own_ground).joints);
  CHECK(g.joints.topRows(158) ==
        m.continue_motion(g.joints.topRows(110), "a person waves both hands", 48, 14, {}, own_ground).joints);
  // Every join is continuous: at no join does the velocity change by more than the largest change inside a
  // piece.
  const auto accel = [&](Index t) { return (g.joints.row(t) - 2 * g.joints.row(t - 1) + g.joints.row(t - 2)).cwiseAbs().maxCoeff(); };
  double inside = 0;
  for (Index t = 2; t < 240; ++t)
    if (t != 40 && t != 88 && t != 110 && t != 158 && t != 206) inside = std::max(inside, accel(t));
  for (Index join : {Index(40), Index(88), Index(110), Index(158), Index(206)}) {
    INFO("join at frame " << join);
    CHECK(accel(join) <= inside);
  }
  CHECK(m.generate_sequence(segments, 11).joints == g.joints);
  CHECK(AnyModel::load(shared_run().dir).generate_sequence(segments, 11).joints == g.joints);
  CHECK_THROWS_WITH(m.generate_sequence({}, 0), Catch::Contains("no segments"));
  CHECK_THROWS_WITH(m.generate_sequence({{"a person walks", 8}, {"a person runs", 40}}, 0),
                    Catch::Contains("segment 0 has 8 frames; the first needs at least 9"));
  CHECK_THROWS_WITH(m.generate_sequence({{"a person walks", 40}, {"a person runs", 0}}, 0),
                    Catch::Contains("segment 1 (\"a person runs\") has 0 frames"));
  CHECK_THROWS_WITH(m.generate_sequence({{"a person walks", 40}, {"", 10}}, 0), Catch::Contains("segment 1 has no text"));
}
