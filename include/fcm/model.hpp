// The library's front door: a trained run directory as one object that turns text into motion.
//
//   fcm::PaperOrbit model = fcm::PaperOrbit::load("models/flowcomotion-small");
//   fcm::Generated g = model.generate("a person walks forward, then turns left", 120, /*seed=*/7);
//   // g.joints [120, 66] SMPL-22 metres at 20 fps, g.features [120, 263] HumanML3D features
//
// Pipeline (docs/generate.md):
//   text   -> WordTextEncoder -> features [B*L, text_dim]                                      "text"
//   z0 [B*n, z_dim] ~ N(0, I), n = floor(T / 4) -> Generator (flow ODE with CFG, or diffusion)   "sampling"
//   -> FlowHead::denormalize_latent -> Autoencoder::decode -> Normalizer::denormalize
//   -> features [T, 263] -> motion::recover_from_ric -> joints [T, 66]                          "decoding"
// One joint frame per feature frame (recover_from_ric); the decoder returns exactly T frames for
// floor(T / 4) latent frames, so any T in [min_frames(), max_frames()] is generated as asked.
//
// Model<R, Block, Generator>: R the representation (HybridRepr<float> = the paper's, LatentOnlyRepr /
// TokenOnlyRepr = Table 3's ablation rows, ConcatHybridRepr the coupling's), Block the flow block
// (OrbitBlock / NovaBlock), Generator the sampler (FlowMatching<Euler<float>> = the paper's 40 Euler steps,
// FlowMatching<Heun/Midpoint/RK4<float>>, or Diffusion<float>, Table 4's baseline). Any types of the
// slots' contracts work, a user's own included: a run records each one's fcm::run::component_name, which
// load() checks. The three must agree on the scalar. AnyModel picks among the library's types at run time
// from the run directory and a solver name (the CLI's way).
//
// Seeds. Sample b's z0 is drawn from fcm::Rng(seed_b) on its own latent rows, row by row, exactly what
// FlowMatching::sample draws for a batch of one. So a request gives the same motion alone or inside any
// batch, up to float rounding: a padded batch runs the same operations on longer rows, and GEMM blocking
// may order a sum differently (tests/model_test.cpp bounds the difference). The flow ODE has no other
// randomness. Diffusion's DDPM / DDIM eta > 0 also draws step noise for the whole batch from one stream
// seeded by all the batch's seeds, so there a batch is not the same as its requests one by one.
// Same seed, inputs, options and thread count: bit-identical output.
//
// Threads. Every const member (generate, generate_batch, coverage, generation_bytes, the const accessors)
// may be called from any number of threads at once on one Model or AnyModel: a call keeps its workspaces
// to itself and only reads the weights (the pinned packed copy included), and the thread pool a model with
// set_threads(k > 1) uses serialises the calls that reach it. Concurrent calls give exactly the bytes of the
// same calls one by one (tests/model_test.cpp, also under ThreadSanitizer: docs/reliability.md). The
// non-const members (set_threads, set_precision, the writable head(), autoencoder(), representation()) change what those
// calls read: call them only while no other thread uses the model, as for any standard container.
// Errors: a motion with a NaN or inf (extreme weights can overflow) is a NumericalError, never returned;
// a batch whose buffers would not fit in the available memory is a ConfigError before anything is allocated.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/cpu.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/memory.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/flow/blocks.hpp"
#include "fcm/flow/concepts.hpp"
#include "fcm/flow/diffusion.hpp"
#include "fcm/flow/flow_matching.hpp"
#include "fcm/flow/solver.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/io/safetensors.hpp"
#include "fcm/motion/edit.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/foot_contact.hpp"
#include "fcm/motion/stitch.hpp"
#include "fcm/repr/concepts.hpp"
#include "fcm/repr/representation.hpp"
#include "fcm/repr/vae.hpp"
#include "fcm/run/autoencoder.hpp"
#include "fcm/run/config.hpp"
#include "fcm/run/directory.hpp"
#include "fcm/run/flow_head.hpp"
#include "fcm/run/components.hpp"
#include "fcm/text/vocabulary.hpp"
#include "fcm/text/word_encoder.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <concepts>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

struct GenerateOptions {
  int steps = 0;                    // solver (or denoising) steps; 0: the run's flow.sample_steps
  std::optional<double> cfg_scale;  // guidance scale s >= 0 (1 = conditional only); unset: the run's flow.cfg_scale
  std::function<void(int done, int total)> progress;  // after every solver step (e.g. a progress bar)
  // The foot clean-up of the joints (motion/foot_contact.hpp; on by default, feet.enabled = false for the
  // decoder's joints as they are). Generated::features stay the decoder's either way.
  motion::FootCleanupOptions feet;
};

struct GenerateRequest {
  std::string text;
  Index frames = 0;  // motion frames at 20 fps
  std::uint64_t seed = 0;
};

// Wall-clock seconds of each phase of the call that produced a motion (a batch shares one set).
struct GenerationTimes {
  double text = 0, sampling = 0, decoding = 0;
  double total() const { return text + sampling + decoding; }
};

struct Generated {
  std::string caption;
  Index frames = 0;
  std::uint64_t seed = 0;
  Matrix<double> features;  // [T, 263] HumanML3D features (not normalised)
  Matrix<double> joints;    // [T, 66] SMPL-22 joint positions, metres, Y up, facing +Z at frame 0, 20 fps
  GenerationTimes seconds;
  std::vector<std::string> unknown_words;  // words of the caption the text encoder read as <unk> (if it reports them)
};

// How Model::continue_motion joins the new frames onto the prefix (motion::continue_after).
struct ContinueOptions {
  Index blend_frames = 8;        // frames over which the rest of the difference at the seam fades out
  std::optional<double> ground;  // the height the prefix stands on (m); unset: its lowest joint over all its
                                 // frames, HumanML3D's floor (generate_sequence passes 0, the model's own)
};

// How Model::inbetween makes its motion pass through the keyframes (motion::reach_keyframes).
struct InbetweenOptions {
  Index blend_frames = 8;        // frames on either side of a key over which the pose difference fades out
  bool hold_latent = true;       // hold the latent rows of keys of >= kMinPrefixFrames frames while sampling (false: the warp alone)
  std::optional<double> ground;  // the height the keys stand on (m); unset: their lowest joint
};

// One part of a long motion (Model::generate_sequence): what it shows and for how many frames (20 fps).
struct MotionSegment {
  std::string text;
  Index frames = 0;
};

// The shortest prefix Model::continue_motion takes: 9 joint frames give 8 feature frames, two latent frames, of
// which the first is held (the one next to the seam is regenerated: the encoder saw the clip's end there).
inline constexpr Index kMinPrefixFrames = 9;

namespace model_detail {

// How Model builds its generator for a call: the run's "flow" section with the call's steps and guidance,
// through run::generator_factory (fcm/run/flow_head.hpp), which a generator of your own also goes through.
template <class G>
struct GeneratorTraits {
  static_assert(run::check_generator_from_run<G>());
  using Scalar = typename G::Scalar;
  static G make(run::FlowStageConfig f, int steps, double cfg_scale) {
    f.sample_steps = steps;
    f.cfg_scale = cfg_scale;
    return run::generator_factory<G>::make(f);
  }
  static std::string name() {
    if constexpr (requires { G::SolverType::name; })
      return std::string("flow matching, ") + G::SolverType::name;
    else
      return std::string(run::name_of<G>());
  }
};

// One 64-bit value from several seeds (splitmix64 steps), for the batch-wide diffusion noise stream.
inline std::uint64_t mix_seeds(const std::vector<GenerateRequest>& req) {
  std::uint64_t h = 0x9e3779b97f4a7c15ULL;
  for (const auto& r : req) {
    h ^= r.seed + 0x9e3779b97f4a7c15ULL + (h << 6) + (h >> 2);
    h = (h ^ (h >> 30)) * 0xbf58476d1ce4e5b9ULL;
    h = (h ^ (h >> 27)) * 0x94d049bb133111ebULL;
    h ^= h >> 31;
  }
  return h;
}

inline double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace model_detail

template <class R, class Block, class Generator,
          class Text = text::WordTextEncoder<typename detail::scalar_or<R, float>::type>>
class Model {
  static_assert(check_generator<Generator>());
  static_assert(Representation<R, typename detail::scalar_or<R, float>::type>,
                "fcm::Model: R must satisfy fcm::Representation (fcm/repr/concepts.hpp): Config, Context, forward "
                "-> {z, commit, kl}, out_dim(), backward, update_codebook and visit_parameters, e.g. "
                "fcm::Hybrid<YourQuantizer, GaussianBranch<float>, ResidualMlpCoupling<float>>");
  using Traits = model_detail::GeneratorTraits<Generator>;

 public:
  using Scalar = typename R::Scalar;
  using Repr = R;
  using BlockType = Block;
  using GeneratorType = Generator;
  using TextEncoder = Text;
  using Head = run::FlowHead<Block, Text>;
  using Request = GenerateRequest;
  using Options = GenerateOptions;
  static_assert(std::is_same_v<Scalar, typename Block::Scalar> && std::is_same_v<Scalar, typename Traits::Scalar>,
                "fcm::Model: the representation, the block and the generator must use the same scalar");

  // A run directory written by `flowcomotion train` (stages 1, optionally 2, and 3; its layout is
  // fcm/run/directory.hpp's), using stage 2's autoencoder when there is one.
  // Throws IoError for a missing directory or file; FormatError / ConfigError (from the readers) for a
  // corrupt one or one that does not match its directory's SHA256SUMS (run::verify_run_checksums);
  // ConfigError when the run's representation, block or training objective is not this type's. Every
  // message names the file.
  static Model load(const std::filesystem::path& dir) {
    run::require_directory(dir);
    run::verify_run_checksums(dir);
    // Named references, not a structured binding: the lambdas below capture them (clang < 16 cannot capture a binding).
    const run::RunConfigs configs = run::load_configs(dir);
    const run::TrainConfig &recorded = configs.recorded, &cfg = configs.stage3;
    const std::string repr_name(run::name_of<R>()), block_name(run::name_of<Block>()),
        objective_name(run::name_of<Generator>());
    if (recorded.representation != repr_name)
      throw ConfigError("model directory '" + dir.string() + "': config.json records representation '" +
                        recorded.representation + "', this model type is '" + repr_name + "'");
    if (run::to_json(recorded)["model"] != run::to_json(cfg)["model"] || cfg.representation != repr_name)
      throw FormatError("model directory '" + dir.string() + "': stage3/config.json records another representation "
                        "model than config.json (stage 3 was trained on a different run)");
    if (recorded.data.feat_bias != cfg.data.feat_bias)
      throw FormatError("model directory '" + dir.string() + "': stage3/config.json has data.feat_bias " +
                        std::to_string(cfg.data.feat_bias) + ", config.json " + std::to_string(recorded.data.feat_bias) +
                        " (stage 3's latents came from differently normalised features)");
    if (cfg.flow.block != block_name)
      throw ConfigError("model directory '" + dir.string() + "': stage3/config.json records flow.block '" +
                        cfg.flow.block + "', this model type is '" + block_name + "'");
    if (cfg.flow.objective != objective_name)
      throw ConfigError("model directory '" + dir.string() + "': stage3/config.json records flow.objective '" +
                        cfg.flow.objective + "', this model type samples with " + Traits::name() + " ('" +
                        objective_name + "')");

    const int ae_stage = run::autoencoder_stage(dir);
    const std::string ae_file = run::stage_file(ae_stage, run::kModelFile);
    const std::string head_file = run::stage_file(3, run::kModelFile);
    run::require_file(dir, ae_file, "neither stage2/ nor stage1/ holds a trained representation");
    run::require_file(dir, run::kMeanFile);
    run::require_file(dir, run::kStdFile);
    if constexpr (std::is_same_v<Text, text::WordTextEncoder<Scalar>>) run::require_file(dir, run::stage_file(3, run::kVocabularyFile));
    run::require_file(dir, head_file, "stage 3 has not been trained: flowcomotion train --stage 3");

    Model m;
    m.dir_ = dir;
    m.cfg_ = cfg;
    m.ae_file_ = dir / ae_file;
    m.ae_stage_ = ae_stage;
    m.norm_ = std::make_unique<motion::Normalizer>(run::load_normalizer(dir, recorded.data.feat_bias));
    m.ae_ = std::make_unique<run::Autoencoder<R>>(cfg.model);
    load_module<Scalar>(m.ae_file_, *m.ae_);
    m.head_ = std::make_unique<Head>(run::text_encoder_files<Text>::load(dir / run::stage_dir(3), cfg.flow), cfg.flow,
                                     cfg.model.z_dim());
    // The head's metadata records the components it was trained with: each must be this type's.
    const auto check_metadata = [&](const std::map<std::string, std::string>& meta) {
      const auto block = meta.find("block");
      if (block != meta.end() && block->second != cfg.flow.block)
        throw FormatError("checkpoint '" + (dir / head_file).string() + "': metadata block '" + block->second +
                          "' differs from stage3/config.json's flow.block '" + cfg.flow.block + "'");
      // Heads trained before the text encoder was recorded all used the word encoder.
      const auto text_meta = meta.find("text_encoder");
      const std::string trained_text(text_meta == meta.end() ? run::name_of<text::WordTextEncoder<Scalar>>() : text_meta->second);
      const std::string text_name(run::name_of<Text>());
      if (trained_text != text_name)
        throw ConfigError("model directory '" + dir.string() + "': stage3/model.safetensors was trained with text encoder '" +
                          trained_text + "', this model type's is '" + text_name + "'");
      // Heads trained before the objective was recorded were all flow matching.
      const auto obj = meta.find("objective");
      const std::string objective(obj == meta.end() ? run::name_of<FlowMatching<Euler<Scalar>>>() : obj->second);
      if (objective != objective_name)
        throw ConfigError("model directory '" + dir.string() + "': stage3/model.safetensors was trained with " +
                          objective + ", this model type samples with " + Traits::name() +
                          " (its metadata \"objective\" must be \"" + objective_name + "\")");
    };
    std::map<std::string, std::string> meta;
    try {
      meta = load_module<Scalar>(dir / head_file, *m.head_);
    } catch (const FormatError&) {
      // A head of another composition has other tensors; its metadata says which, when it records it.
      check_metadata(read_safetensors(dir / head_file).metadata);
      throw;
    }
    check_metadata(meta);
    m.head_->network().pin_weights();  // loaded for inference: one packed copy for every sample
    return m;
  }

  // What the prompt loses to the text encoder's vocabulary, for encoders that can tell (a `coverage(caption)`
  // member, as WordTextEncoder's); std::nullopt for the others. generate refuses a prompt without a known word.
  std::optional<text::WordCoverage> coverage(std::string_view caption) const {
    if constexpr (requires(const Text& t) { { t.coverage(caption) } -> std::same_as<text::WordCoverage>; })
      return head_->text_encoder().coverage(caption);
    else
      return std::nullopt;
  }

  // The motion lengths this model can generate, in frames: [4, 4 * min(model.max_latent_len, flow.max_len)].
  Index min_frames() const { return kVaeMinFrames; }
  Index max_frames() const { return kVaeDownsample * std::min(cfg_.model.max_latent_len, cfg_.flow.max_len); }

  Generated generate(const std::string& text, Index frames, std::uint64_t seed, const Options& opt = {}) const {
    return std::move(generate_batch({Request{text, frames, seed}}, opt).front());
  }

  // All requests as one padded batch (text, sampling and decoding each run once for the whole batch).
  std::vector<Generated> generate_batch(const std::vector<Request>& requests, const Options& opt = {}) const {
    if (requests.empty()) throw ConfigError("Model::generate_batch: no requests");
    for (const Request& r : requests) check_request(r);
    Generator gen = make_generator(opt, "Model::generate");
    check_memory(static_cast<Index>(requests.size()),
                 std::max_element(requests.begin(), requests.end(), [](const Request& x, const Request& y) {
                   return x.frames < y.frames;
                 })->frames);

    const Index B = static_cast<Index>(requests.size());
    std::vector<std::string> captions;
    std::vector<Index> lengths;
    std::vector<std::vector<std::string>> unknown(requests.size());
    for (size_t b = 0; b < requests.size(); ++b) {
      captions.push_back(requests[b].text);
      lengths.push_back(requests[b].frames);
      unknown[b] = unknown_words(requests[b].text, "Model::generate");
    }
    GenerationTimes times;
    auto t0 = std::chrono::steady_clock::now();
    const text::TextFeatures<Scalar> txt = head_->text_encoder().encode(captions);
    times.text = model_detail::seconds_since(t0);

    t0 = std::chrono::steady_clock::now();
    const Padding frames(*std::max_element(lengths.begin(), lengths.end()), lengths);
    const Padding lat = vae_latent_padding(frames);
    const Index D = head_->latent_dim();
    Matrix<Scalar> z = Matrix<Scalar>::Zero(lat.rows(), D);
    for (Index b = 0; b < B; ++b) draw_start(z, lat, b, requests[static_cast<size_t>(b)].seed);
    Rng step_noise(model_detail::mix_seeds(requests));
    const auto on_step = [&](const SampleStep<Scalar>& s) {
      if (opt.progress) opt.progress(s.step, s.steps);
    };
    z = gen.sample_from(head_->network(), txt.features, txt.pad, lat, std::move(z), &step_noise, on_step);
    times.sampling = model_detail::seconds_since(t0);

    t0 = std::chrono::steady_clock::now();
    const Matrix<Scalar> y = ae_->decode(head_->denormalize_latent(z, lat), frames);
    std::vector<Generated> out(static_cast<size_t>(B));
    for (Index b = 0; b < B; ++b) {
      Generated& g = out[static_cast<size_t>(b)];
      const Request& r = requests[static_cast<size_t>(b)];
      g.caption = r.text;
      g.frames = r.frames;
      g.seed = r.seed;
      g.unknown_words = std::move(unknown[static_cast<size_t>(b)]);
      g.features = y.middleRows(b * frames.time, r.frames).template cast<double>();
      norm_->denormalize(g.features);
      // Weights that are finite but extreme can overflow on the way: such a motion is an error, never output.
      const Index bad = detail::first_nonfinite(g.features.data(), g.features.size());
      if (bad >= 0)
        throw NumericalError("Model::generate: the motion for \"" + r.text + "\" (seed " + std::to_string(r.seed) +
                             ") has a non-finite value (" + detail::nonfinite_name(g.features.data()[bad]) + ") at frame " +
                             std::to_string(bad / g.features.cols()) + ", feature " + std::to_string(bad % g.features.cols()) +
                             " (the model's weights or the sampling settings make it overflow)");
      g.joints = motion::recover_from_ric(g.features);
      if (opt.feet.enabled) g.joints = motion::clean_feet(g.joints, motion::contact_channels(g.features), 0.0, opt.feet);
      if (detail::first_nonfinite(g.joints.data(), g.joints.size()) >= 0)
        throw NumericalError("Model::generate: the joints recovered for \"" + r.text + "\" (seed " + std::to_string(r.seed) +
                             ") have a non-finite value (the model's weights or the sampling settings make it overflow)");
    }
    times.decoding = model_detail::seconds_since(t0);
    for (Generated& g : out) g.seconds = times;
    return out;
  }

  // ---- control (docs/control.md) ------------------------------------------------------------------------
  // `prefix` joints [P, 66] (SMPL-22, metres, Y up, 20 fps) followed by `frames` new frames that follow
  // `text`: joints [P + frames, 66] whose rows [0, P) are `prefix` bit for bit. The model sees at most its
  // window: the last C = min(P, max_frames() - frames) prefix frames (C >= kMinPrefixFrames) are encoded by
  // the autoencoder and held on the latent path while the rest of the window is generated
  // (FlowMatching::sample_known); the decoded window is joined onto the prefix at its last frame
  // (motion::continue_after, as `join` says). Needs a flow-matching head; features of the result
  // are the decoded window's (C + frames rows: the model's version of the prefix tail, then the new frames).
  Generated continue_motion(const Matrix<double>& prefix, const std::string& text, Index frames, std::uint64_t seed,
                            const Options& opt = {}, const ContinueOptions& join = {}) const {
    const char* who = "Model::continue_motion";
    if (prefix.cols() != motion::kJointsDim)
      throw ShapeError(std::string(who) + ": prefix must be joints [P, 66], got " + shape_of(prefix));
    if (detail::first_nonfinite(prefix.data(), prefix.size()) >= 0)
      throw ConfigError(std::string(who) + ": the prefix has a non-finite joint coordinate");
    if (frames < 1) throw ConfigError(std::string(who) + ": frames must be >= 1, got " + std::to_string(frames));
    const Index P = prefix.rows();
    if (frames > max_frames() - kMinPrefixFrames)
      throw ConfigError(std::string(who) + ": " + std::to_string(frames) + " new frames leave no room in the "
                        "model's window of " + std::to_string(max_frames()) + " frames for the " +
                        std::to_string(kMinPrefixFrames) + " prefix frames it needs to see (at most " +
                        std::to_string(max_frames() - kMinPrefixFrames) + " new frames per call)");
    if (P < kMinPrefixFrames)
      throw ConfigError(std::string(who) + ": the prefix has " + std::to_string(P) + " frames, at least " +
                        std::to_string(kMinPrefixFrames) + " are needed (" + seconds(kMinPrefixFrames) + " s at 20 fps)");
    const Index C = std::min(P, max_frames() - frames), W = C + frames;
    // The prefix tail as the model's latent, all its rows but the one at the seam (the encoder saw the clip's
    // end there).
    const Matrix<double> context = prefix.bottomRows(C);
    Generated g = sample_window(who, text, W, seed, opt, [&](KnownLatent<Scalar>& known, const Padding& lat) {
      const Matrix<Scalar> z_known = encode_clip(context);
      const Index held = std::min(static_cast<Index>(z_known.rows()), lat.length(0)) - 1;
      for (Index r = 0; r < held; ++r) {
        known.value.row(r) = z_known.row(r);
        known.rows[static_cast<size_t>(r)] = 1;
      }
    });
    const auto t0 = std::chrono::steady_clock::now();
    g.frames = P + frames;
    const double ground = join.ground ? *join.ground : motion::floor_height(prefix);
    Matrix<double> decoded = motion::recover_from_ric(g.features);
    const Matrix<double> contacts = motion::contact_channels(g.features);
    // The floor shift before the join (which stands the window on the prefix's ground), the locks after it,
    // on the new frames only (a planting that runs across the seam stays where the prefix has the toe).
    if (opt.feet.enabled) motion::align_floor(decoded, contacts, 0.0, opt.feet);
    Matrix<double> stitched = motion::continue_after(context, decoded, join.blend_frames, ground);
    if (opt.feet.enabled) stitched = motion::lock_feet(stitched, contacts, ground, opt.feet, C);
    g.joints.resize(P + frames, motion::kJointsDim);
    g.joints.topRows(P) = prefix;
    g.joints.bottomRows(frames) = stitched.bottomRows(frames);
    check_joints_finite(g, who);
    g.seconds.decoding += model_detail::seconds_since(t0);
    return g;
  }

  // A motion of `frames` frames (at most one window) that follows `text` and passes through the keyframes:
  // poses or stretches of joints at given frames, in the user's world; the result's rows of each key are the
  // key's joints bit for bit (docs/control.md). The latent rows of a stretch of at least kMinPrefixFrames frames
  // are held while sampling (its own encoding, but the rows where it meets generated frames); poses are not
  // held. Then the decoded motion is turned, moved and blended onto the keys (motion::reach_keyframes), and the
  // feet cleaned (the keys kept).
  Generated inbetween(const std::vector<motion::KeySpan>& keys, const std::string& text, Index frames, std::uint64_t seed,
                      const Options& opt = {}, const InbetweenOptions& ib = {}) const {
    const char* who = "Model::inbetween";
    check_request(Request{text, frames, seed});
    motion::check_keyframes(keys, frames, who);
    if (ib.blend_frames < 0) throw ConfigError(std::string(who) + ": blend_frames must be >= 0, got " + std::to_string(ib.blend_frames));
    Generated g = sample_window(who, text, frames, seed, opt, [&](KnownLatent<Scalar>& known, const Padding& lat) {
      if (!ib.hold_latent) return;
      for (const motion::KeySpan& key : keys) {
        // A pose (or a stretch too short to encode) is not held: the encoding of the pose held still made the
        // model stop there (at a pose at frame 0, 1.5-3x the largest velocity change of a walk; docs/control.md).
        const Index n = key.joints.rows();
        if (n < kMinPrefixFrames) continue;
        const Matrix<Scalar> zk = encode_clip(key.joints);
        const Index L = zk.rows();
        // Latent row i covers the key's frames [4i, 4i + 4); not the rows at a seam with generated frames.
        const Index first = key.frame > 0 ? 1 : 0, last = key.frame + n < frames ? L - 2 : L - 1;
        for (Index i = first; i <= last; ++i) {
          const Index row = (key.frame + kVaeDownsample * i + kVaeDownsample / 2) / kVaeDownsample;
          if (row < 0 || row >= lat.length(0)) continue;
          known.value.row(row) = zk.row(i);
          known.rows[static_cast<size_t>(row)] = 1;
        }
      }
    });
    const auto t0 = std::chrono::steady_clock::now();
    g.frames = frames;
    double ground = std::numeric_limits<double>::infinity();
    if (ib.ground)
      ground = *ib.ground;
    else
      for (const motion::KeySpan& key : keys) ground = std::min(ground, motion::floor_height(key.joints));
    Matrix<double> decoded = motion::recover_from_ric(g.features);
    const Matrix<double> contacts = motion::contact_channels(g.features);
    if (opt.feet.enabled) motion::align_floor(decoded, contacts, 0.0, opt.feet);
    g.joints = motion::reach_keyframes(decoded, keys, ib.blend_frames, ground);
    if (opt.feet.enabled) {
      std::vector<bool> keep(static_cast<size_t>(frames), false);
      for (const motion::KeySpan& key : keys) std::fill_n(keep.begin() + static_cast<std::ptrdiff_t>(key.frame), key.joints.rows(), true);
      g.joints = motion::lock_feet(g.joints, contacts, ground, opt.feet, keep);
    }
    check_joints_finite(g, who);
    g.seconds.decoding += model_detail::seconds_since(t0);
    return g;
  }

  // `motion` joints [T, 66] (the user's, SMPL-22, metres, Y up, 20 fps) with the joints in `joints` over frames
  // [first, last] regenerated to follow `text` (docs/control.md "Editing part of a motion"); every other frame,
  // and every joint that is not edited (nor hangs from an edited one), is `motion`'s bit for bit. The model sees
  // a window of the clip around the edit (at most max_frames()); the latent rows of the window outside the edit
  // (less one row of margin each side) are held, the rest generated; the regenerated joints are put onto the
  // clip by motion::transfer_joints (the clip's bone lengths, the generated bone directions in the clip's
  // facing), and a leg edited whole gets the foot clean-up. Features: the decoded window's.
  Generated edit(const Matrix<double>& motion, Index first, Index last, const motion::JointMask& joints, const std::string& text,
                 std::uint64_t seed, const Options& opt = {}, Index blend_frames = 8) const {
    const char* who = "Model::edit";
    if (motion.cols() != motion::kJointsDim) throw ShapeError(std::string(who) + ": motion must be joints [T, 66], got " + shape_of(motion));
    if (!motion.allFinite()) throw ConfigError(std::string(who) + ": the motion has a non-finite joint coordinate");
    const Index T = motion.rows();
    if (T < kMinPrefixFrames)
      throw ConfigError(std::string(who) + ": the motion has " + std::to_string(T) + " frames, at least " +
                        std::to_string(kMinPrefixFrames) + " are needed");
    if (first < 0 || last < first || last >= T)
      throw ConfigError(std::string(who) + ": the edit [" + std::to_string(first) + ", " + std::to_string(last) +
                        "] is not inside the motion's frames [0, " + std::to_string(T - 1) + "]");
    if (std::none_of(joints.begin(), joints.end(), [](bool b) { return b; })) throw ConfigError(std::string(who) + ": no joint to edit");
    if (joints[0]) throw ConfigError(std::string(who) + ": the pelvis (joint 0) cannot be edited");
    const Index n = last - first + 1, W = std::min(T, max_frames());
    if (n > W)
      throw ConfigError(std::string(who) + ": the edit has " + std::to_string(n) + " frames, more than the model's window of " +
                        std::to_string(max_frames()) + " (" + seconds(max_frames()) + " s)");
    const Index w0 = std::clamp<Index>(first - (W - n) / 2, 0, T - W);
    const Matrix<double> clip = motion.middleRows(w0, W);
    // The clip's latent rows outside the edit, less one row of margin each side, are held.
    Generated g = sample_window(who, text, W, seed, opt, [&](KnownLatent<Scalar>& known, const Padding& lat) {
      const Matrix<Scalar> zk = encode_clip(clip);
      for (Index i = 0; i < std::min<Index>(zk.rows(), lat.length(0)); ++i) {
        const Index from = w0 + kVaeDownsample * i, to = from + kVaeDownsample - 1;  // the row's frames
        if (to < first - kVaeDownsample || from > last + kVaeDownsample) {
          known.value.row(i) = zk.row(i);
          known.rows[static_cast<size_t>(i)] = 1;
        }
      }
    });
    const auto t0 = std::chrono::steady_clock::now();
    g.frames = T;
    Matrix<double> part = motion::transfer_joints(clip, motion::recover_from_ric(g.features), first - w0, last - w0, joints, blend_frames);
    // A leg edited whole (hip, knee, ankle and toe) gets its feet locked; the kept frames stay.
    motion::FootCleanupOptions feet = opt.feet;
    feet.legs = {joints[1] && joints[4] && joints[7] && joints[10], joints[2] && joints[5] && joints[8] && joints[11]};
    if (feet.enabled && (feet.legs[0] || feet.legs[1])) {
      std::vector<bool> keep(static_cast<size_t>(W), true);
      std::fill_n(keep.begin() + static_cast<std::ptrdiff_t>(first - w0), n, false);
      part = motion::lock_feet(part, motion::contact_channels(g.features), motion::floor_height(motion), feet, keep);
    }
    g.joints = motion;
    g.joints.middleRows(first, n) = part.middleRows(first - w0, n);
    check_joints_finite(g, who);
    g.seconds.decoding += model_detail::seconds_since(t0);
    return g;
  }

  // One motion of several prompts, as long as wanted (docs/control.md): segment 0 is generated, every later
  // piece continues the motion so far (continue_motion: the window's tail of what exists is held, the rest is
  // generated, so each transition is the model's, not a cut). A segment longer than half the window is made
  // in pieces of at most half the window, each continuing the last, so that the model always sees at least
  // half a window of context. Joints [sum of frames, 66], segment i on its own rows, in order; features: each
  // frame's decoded features from the call that generated it. Piece k (counted over all segments) uses seed
  // + k. Time and memory are one window per piece: linear in the total length, without limit.
  Generated generate_sequence(const std::vector<MotionSegment>& segments, std::uint64_t seed, const Options& opt = {},
                              Index blend_frames = 8) const {
    if (segments.empty()) throw ConfigError("Model::generate_sequence: no segments");
    for (size_t i = 0; i < segments.size(); ++i) {
      if (segments[i].frames < 1)
        throw ConfigError("Model::generate_sequence: segment " + std::to_string(i) + " (\"" + segments[i].text +
                          "\") has " + std::to_string(segments[i].frames) + " frames, expected >= 1");
      if (segments[i].text.empty() || text::tokenize_caption(segments[i].text).empty())
        throw ConfigError("Model::generate_sequence: segment " + std::to_string(i) + " has no text (expected a caption "
                          "such as \"a person walks forward\")");
    }
    if (segments.front().frames < kMinPrefixFrames)
      throw ConfigError("Model::generate_sequence: segment 0 has " + std::to_string(segments.front().frames) +
                        " frames; the first needs at least " + std::to_string(kMinPrefixFrames) +
                        " for the next ones to continue it");
    const Index piece = std::max<Index>(1, max_frames() / 2);
    Index total = 0;
    for (const MotionSegment& g : segments) total += g.frames;
    Generated out;
    out.caption = segments.front().text;
    for (size_t i = 1; i < segments.size(); ++i) out.caption += " / " + segments[i].text;
    out.frames = total;
    out.seed = seed;
    out.joints.resize(total, motion::kJointsDim);
    out.features.resize(total, motion::kFeatureDim);
    Index done = 0;
    std::uint64_t k = 0;
    const auto add_times = [&](const GenerationTimes& t) {
      out.seconds.text += t.text;
      out.seconds.sampling += t.sampling;
      out.seconds.decoding += t.decoding;
    };
    for (const MotionSegment& g : segments) {
      for (Index left = g.frames; left > 0;) {
        const Index n = done == 0 ? std::min(left, max_frames()) : std::min(left, piece);
        Generated part;
        if (done == 0) {
          part = generate(g.text, n, seed + k++, opt);
        } else {
          // Only the tail the window can hold is handed on: the cost of a piece does not grow with the motion.
          const Index tail = std::min(done, max_frames());
          // Every piece is in the model's frame, standing on y = 0: so is what it continues (not re-measured
          // from the motion so far, whose feet dip below the floor at times: a long motion would sink).
          part = continue_motion(out.joints.middleRows(done - tail, tail), g.text, n, seed + k++, opt,
                                 ContinueOptions{blend_frames, 0.0});
        }
        out.joints.middleRows(done, n) = part.joints.bottomRows(n);
        out.features.middleRows(done, n) = part.features.bottomRows(n);
        for (const std::string& w : part.unknown_words)
          if (std::find(out.unknown_words.begin(), out.unknown_words.end(), w) == out.unknown_words.end())
            out.unknown_words.push_back(w);
        add_times(part.seconds);
        done += n;
        left -= n;
      }
    }
    return out;
  }

  // The memory generate_batch needs beyond the loaded model for `batch` motions of `frames` frames: per
  // sample, the larger of the sampling phase (one flow block's working set for the guided and unguided rows,
  // and every block's text keys and values) and the decoding phase (the decoder's frame-rate buffers and the
  // results, features and joints in double); plus the flow network's step-memo allowance (its
  // step_memo_limit()). It errs high: for models/flowcomotion-small at 256 frames, 1.34 MB per sample
  // against 1.01 MB of measured peak resident memory per sample (docs/reliability.md). generate_batch
  // refuses a batch whose estimate exceeds available_memory_bytes() (fcm/core/memory.hpp), before
  // allocating any of it.
  std::uint64_t generation_bytes(Index batch, Index frames) const {
    const auto u = [](Index v) { return static_cast<std::uint64_t>(std::max<Index>(v, 0)); };
    const std::uint64_t S = sizeof(Scalar), n = u((frames + kVaeDownsample - 1) / kVaeDownsample), T = u(frames);
    const std::uint64_t d = u(cfg_.flow.d_model), heads = u(cfg_.flow.heads), L = u(cfg_.flow.text.max_tokens);
    const std::uint64_t flow_rows = 2;  // classifier-free guidance runs every sample twice
    const std::uint64_t sampling =
        flow_rows * S * (n * d * (4 + u(cfg_.flow.mlp_ratio)) + heads * n * (n + L) + u(cfg_.flow.depth) * 2 * L * d);
    const std::uint64_t decoding = T * (motion::kFeatureDim + 66) * sizeof(double) + T * motion::kFeatureDim * S +
                                   T * u(cfg_.model.d_model) * 2 * S;
    const std::uint64_t per_sample = std::max(sampling, decoding);
    const std::uint64_t b = u(batch), memo = head_->network().step_memo_limit();
    constexpr std::uint64_t kMax = std::numeric_limits<std::uint64_t>::max();
    return per_sample > 0 && b > (kMax - memo) / per_sample ? kMax : b * per_sample + memo;
  }

  // ConfigError when generation_bytes(batch, frames) exceeds the memory available to the process (nothing is
  // allocated); generate_batch calls it, and a caller about to build `batch` requests can call it first.
  void check_memory(Index batch, Index frames) const {
    const std::optional<std::uint64_t> available = available_memory_bytes();
    if (!available) return;
    const std::uint64_t need = generation_bytes(batch, frames);
    if (need > *available)
      throw ConfigError("Model::generate: " + std::to_string(batch) + " motions of " + std::to_string(frames) +
                        " frames need about " + bytes_text(need) + " for sampling and decoding, more than the " +
                        bytes_text(*available) + " this process has available: generate them in smaller batches");
  }

  // Threads each velocity evaluation is split between (the flow network's runtime setting; 1 by default).
  // Results are bit-identical for a given thread count.
  void set_threads(int threads) { head_->network().set_threads(threads); }
  int threads() const { return head_->network().threads(); }

  // The arithmetic of the flow head's weight products while sampling (FlowTransformer::set_precision): fp32
  // by default; bf16 on CPUs with AVX-512 BF16 (else a ConfigError), ~1.7x faster at the paper's size,
  // with the speed and the differences from fp32 measured in docs/benchmarks.md. Re-packs the pinned weights.
  void set_precision(Precision p) { head_->network().set_precision(p); }
  Precision precision() const { return head_->network().precision(); }
  // The matrix-product kernel sampling runs on (core/cpu.hpp: chosen from the CPU and FCM_ISA).
  GemmKernel kernel() const { return head_->network().sampling_kernel(); }

  // ---- the stages, for research ---------------------------------------------------------------------
  const run::TrainConfig& config() const { return cfg_; }  // stage 3's (its "flow" section is the head's)
  const std::filesystem::path& directory() const { return dir_; }
  const std::filesystem::path& autoencoder_file() const { return ae_file_; }
  int autoencoder_stage() const { return ae_stage_; }  // 2, or 1 when the run has no stage 2
  const run::Autoencoder<R>& autoencoder() const { return *ae_; }
  run::Autoencoder<R>& autoencoder() { return *ae_; }
  R& representation() { return ae_->representation(); }
  const Head& head() const { return *head_; }
  // Writable access drops the network's pinned packed weights (FlowTransformer::pin_weights), so sampling
  // packs the current weights again; call head().network().pin_weights() once they are final.
  Head& head() {
    head_->network().unpin_weights();
    return *head_;
  }
  const motion::Normalizer& normalizer() const { return *norm_; }  // the feature bias applied
  static std::string generator_name() { return Traits::name(); }

 private:
  Model() = default;

  // The generator of one call: the run's "flow" section with the call's steps and guidance scale, both checked;
  // `who` names the caller in the errors.
  Generator make_generator(const Options& opt, const char* who) const {
    const int steps = opt.steps == 0 ? static_cast<int>(cfg_.flow.sample_steps) : opt.steps;
    if (steps < 1)
      throw ConfigError(std::string(who) + ": steps must be >= 1 (0 = the run's " +
                        std::to_string(cfg_.flow.sample_steps) + "), got " + std::to_string(opt.steps));
    const double scale = opt.cfg_scale.value_or(cfg_.flow.cfg_scale);
    if (!(std::isfinite(scale) && scale >= 0))
      throw ConfigError(std::string(who) + ": cfg_scale must be finite and >= 0, got " + std::to_string(scale));
    return Traits::make(cfg_.flow, steps, scale);
  }

  // The words of `text` the text encoder reads as <unk> (none for encoders that cannot tell); a ConfigError
  // from `who` when it knows none of them.
  std::vector<std::string> unknown_words(const std::string& text, const char* who) const {
    const auto c = coverage(text);
    if (!c) return {};
    if (c->knows_nothing()) throw ConfigError(std::string(who) + ": " + text::no_known_word_message(text, *c));
    return c->unknown;
  }

  // Sample b's starting noise z0 on its valid latent rows, from Rng(seed) row by row: what FlowMatching::sample
  // draws for a batch of one, so a request gives the same motion alone or in a batch (rows stay as they were
  // elsewhere).
  // joints [n >= 2, 66] -> the clip on the flow head's latent scale [floor(floor((n - 1) / 2) / 2), D]: its
  // features with its own first frame as the skeleton (no retargeting, as `reconstruct` does), normalised,
  // encoded.
  Matrix<Scalar> encode_clip(const Matrix<double>& joints) const {
    Matrix<double> pose0(motion::kNumJoints, 3);
    for (int j = 0; j < motion::kNumJoints; ++j) pose0.row(j) = joints.row(0).segment(3 * j, 3);
    Matrix<double> feats = motion::joints_to_features(joints, pose0);  // [n - 1, 263]
    norm_->normalize(feats);
    const Padding frames(feats.rows(), {feats.rows()});
    return head_->normalize_latent(ae_->encode(feats.template cast<Scalar>(), frames), vae_latent_padding(frames));
  }
  // The sampling that continue_motion, inbetween and edit share: one window of W frames for `text` from
  // `seed`, the latent rows that hold(known, lat) sets held on the path (FlowMatching::sample_known), decoded
  // and denormalised into g.features; caption, seed, unknown words and the phases' times are filled in.
  template <class Hold>
  Generated sample_window(const char* who, const std::string& text, Index W, std::uint64_t seed, const Options& opt,
                          const Hold& hold) const {
    using Network = decltype(std::declval<const Head&>().network());
    if constexpr (!requires(Generator& g, Network net, const Matrix<Scalar>& m, const Padding& p,
                            const KnownLatent<Scalar>& k) { g.sample_known(net, m, p, p, Matrix<Scalar>(m), k); }) {
      throw ConfigError(std::string(who) + ": needs a generator that samples with known latent rows "
                        "(FlowMatching::sample_known); this model samples with " + Traits::name());
    } else {
      check_request(Request{text, W, seed});
      check_memory(1, W);
      Generator gen = make_generator(opt, who);
      Generated g;
      g.caption = text;
      g.seed = seed;
      g.unknown_words = unknown_words(text, who);
      auto t0 = std::chrono::steady_clock::now();
      const text::TextFeatures<Scalar> txt = head_->text_encoder().encode({text});
      g.seconds.text = model_detail::seconds_since(t0);

      t0 = std::chrono::steady_clock::now();
      const Padding window(W, {W});
      const Padding lat = vae_latent_padding(window);
      const Index D = head_->latent_dim();
      Matrix<Scalar> z = Matrix<Scalar>::Zero(lat.rows(), D);
      draw_start(z, lat, 0, seed);
      KnownLatent<Scalar> known{Matrix<Scalar>::Zero(lat.rows(), D), std::vector<std::uint8_t>(static_cast<size_t>(lat.rows()), 0)};
      hold(known, lat);
      const auto on_step = [&](const SampleStep<Scalar>& st) {
        if (opt.progress) opt.progress(st.step, st.steps);
      };
      z = gen.sample_known(head_->network(), txt.features, txt.pad, lat, std::move(z), known, on_step);
      g.seconds.sampling = model_detail::seconds_since(t0);

      t0 = std::chrono::steady_clock::now();
      g.features = ae_->decode(head_->denormalize_latent(z, lat), window).template cast<double>();
      norm_->denormalize(g.features);
      if (detail::first_nonfinite(g.features.data(), g.features.size()) >= 0)
        throw NumericalError(std::string(who) + ": the motion for \"" + text + "\" (seed " + std::to_string(seed) +
                             ") has a non-finite value (the model's weights or the sampling settings make it overflow)");
      g.seconds.decoding = model_detail::seconds_since(t0);
      return g;
    }
  }
  static void check_joints_finite(const Generated& g, const char* who) {
    if (detail::first_nonfinite(g.joints.data(), g.joints.size()) >= 0)
      throw NumericalError(std::string(who) + ": the joints for \"" + g.caption + "\" (seed " + std::to_string(g.seed) +
                           ") have a non-finite value");
  }
  static void draw_start(Matrix<Scalar>& z, const Padding& lat, Index b, std::uint64_t seed) {
    Rng rng(seed);
    for (Index r = b * lat.time; r < b * lat.time + lat.length(b); ++r)
      for (Index d = 0; d < z.cols(); ++d) z(r, d) = static_cast<Scalar>(rng.normal());
  }

  void check_request(const Request& r) const {
    if (r.text.empty()) throw ConfigError("text is empty (expected a caption such as \"a person walks forward\")");
    if (text::tokenize_caption(r.text).empty())
      throw ConfigError("text '" + r.text + "' has no word (expected a caption such as \"a person walks forward\")");
    if (r.frames < min_frames() || r.frames > max_frames())
      throw ConfigError("frames = " + std::to_string(r.frames) + " is outside the model's range [" +
                                  std::to_string(min_frames()) + ", " + std::to_string(max_frames()) + "] (" +
                                  seconds(min_frames()) + " to " + seconds(max_frames()) + " s at 20 fps)");
  }
  static std::string seconds(Index frames) {
    std::string s = std::to_string(static_cast<double>(frames) / motion::kFps);
    s.erase(s.find_last_not_of('0') + 1);
    if (!s.empty() && s.back() == '.') s.pop_back();
    return s;
  }

  std::filesystem::path dir_, ae_file_;
  int ae_stage_ = 0;
  run::TrainConfig cfg_;
  std::unique_ptr<motion::Normalizer> norm_;
  std::unique_ptr<run::Autoencoder<R>> ae_;
  std::unique_ptr<Head> head_;
};

// ---- the variants, by name ---------------------------------------------------------------------------------
// Every choice of the paper's ablations is one of these aliases; fcm/variants.hpp lists them for the
// experiment harness. A run trained for one (config.json "representation", stage3/config.json "flow.block"
// and "flow.objective") loads as that alias with any solver of the same objective.
using PaperOrbit = Model<HybridRepr<float>, OrbitBlock<float>, FlowMatching<Euler<float>>>;  // the paper's sampler
using PaperNova = Model<HybridRepr<float>, NovaBlock<float>, FlowMatching<Euler<float>>>;
using LatentOnlyOrbit = Model<LatentOnlyRepr<float>, OrbitBlock<float>, FlowMatching<Euler<float>>>;  // Table 3
using TokenOnlyOrbit = Model<TokenOnlyRepr<float>, OrbitBlock<float>, FlowMatching<Euler<float>>>;    // Table 3
using ConcatOrbit = Model<ConcatHybridRepr<float>, OrbitBlock<float>, FlowMatching<Euler<float>>>;  // coupling
using OrbitHeun = Model<HybridRepr<float>, OrbitBlock<float>, FlowMatching<Heun<float>>>;
using OrbitMidpoint = Model<HybridRepr<float>, OrbitBlock<float>, FlowMatching<Midpoint<float>>>;
using OrbitRK4 = Model<HybridRepr<float>, OrbitBlock<float>, FlowMatching<RK4<float>>>;
// Table 4's diffusion rows: a head trained with flow.objective "diffusion" (its schedule, prediction and
// sampler are the run's flow.diffusion section).
using DiffusionOrbit = Model<HybridRepr<float>, OrbitBlock<float>, Diffusion<float>>;
using LatentOnlyDiffusionOrbit = Model<LatentOnlyRepr<float>, OrbitBlock<float>, Diffusion<float>>;

// ---- runtime choice ----------------------------------------------------------------------------------------
// The model type picked from the run directory (representation, block, objective) and a solver name,
// behind one interface: what a command-line tool needs. Only the library's own types (run::Builtin*); a
// run of a user's composition loads as its Model<R, Block, G>.
class AnyModel {
 public:
  using Request = GenerateRequest;
  using Options = GenerateOptions;

  static const std::vector<std::string>& solvers() {
    static const std::vector<std::string> s(kSolverNames.begin(), kSolverNames.end());
    return s;
  }

  // solver: one of kSolverNames (flow/solver.hpp), or "" for the run's flow.solver; a diffusion head
  // takes no solver (its sampler is the run's flow.diffusion.sampler). Representations: the run::TypeList of
  // representations to pick from, by default every one the library has (with BuiltinBlocks x the solvers and
  // diffusion: 40 model types). A template so that a program including this header without calling load()
  // does not instantiate them (they cost a consumer's build seconds even unused).
  template <class Representations = run::BuiltinRepresentations<float>>
  static AnyModel load(const std::filesystem::path& dir, const std::string& solver = "") {
    if (!solver.empty()) visit_solver<float>(solver, [](auto) {});  // a bad name is reported before any file
    const run::RunConfigs configs = run::load_configs(dir);
    return run::visit_named<Representations>(configs.recorded.representation, "representation", [&](auto repr) {
      return load_representation<typename decltype(repr)::type>(dir, solver, configs);
    });
  }

  Generated generate(const std::string& text, Index frames, std::uint64_t seed, const Options& opt = {}) const {
    return impl_->generate_batch({Request{text, frames, seed}}, opt).front();
  }
  std::vector<Generated> generate_batch(const std::vector<Request>& requests, const Options& opt = {}) const {
    return impl_->generate_batch(requests, opt);
  }
  // Model::generate_sequence of the loaded model.
  Generated generate_sequence(const std::vector<MotionSegment>& segments, std::uint64_t seed, const Options& opt = {},
                              Index blend_frames = 8) const {
    return impl_->generate_sequence(segments, seed, opt, blend_frames);
  }
  // Model::edit of the loaded model.
  Generated edit(const Matrix<double>& motion, Index first, Index last, const motion::JointMask& joints, const std::string& text,
                 std::uint64_t seed, const Options& opt = {}, Index blend_frames = 8) const {
    return impl_->edit(motion, first, last, joints, text, seed, opt, blend_frames);
  }
  // Model::inbetween of the loaded model.
  Generated inbetween(const std::vector<motion::KeySpan>& keys, const std::string& text, Index frames, std::uint64_t seed,
                      const Options& opt = {}, const InbetweenOptions& ib = {}) const {
    return impl_->inbetween(keys, text, frames, seed, opt, ib);
  }
  // Model::continue_motion of the loaded model.
  Generated continue_motion(const Matrix<double>& prefix, const std::string& text, Index frames, std::uint64_t seed,
                            const Options& opt = {}, const ContinueOptions& join = {}) const {
    return impl_->continue_motion(prefix, text, frames, seed, opt, join);
  }
  Index min_frames() const { return impl_->min_frames(); }
  Index max_frames() const { return impl_->max_frames(); }
  std::uint64_t generation_bytes(Index batch, Index frames) const { return impl_->generation_bytes(batch, frames); }
  void check_memory(Index batch, Index frames) const { impl_->check_memory(batch, frames); }
  const run::TrainConfig& config() const { return impl_->config(); }
  const std::string& solver() const { return solver_; }
  // "hybrid representation (stage 2), orbit block, flow matching, euler"
  std::string description() const { return impl_->description(); }
  void set_threads(int threads) { impl_->set_threads(threads); }
  void set_precision(Precision p) { impl_->set_precision(p); }
  Precision precision() const { return impl_->precision(); }
  GemmKernel kernel() const { return impl_->kernel(); }
  // Model::coverage of the loaded model (text::no_known_word_message words a refusal).
  std::optional<text::WordCoverage> coverage(std::string_view caption) const { return impl_->coverage(caption); }

 private:
  struct Concept {
    virtual ~Concept() = default;
    virtual std::vector<Generated> generate_batch(const std::vector<Request>&, const Options&) const = 0;
    virtual Generated continue_motion(const Matrix<double>&, const std::string&, Index, std::uint64_t, const Options&,
                                      const ContinueOptions&) const = 0;
    virtual Generated generate_sequence(const std::vector<MotionSegment>&, std::uint64_t, const Options&, Index) const = 0;
    virtual Generated inbetween(const std::vector<motion::KeySpan>&, const std::string&, Index, std::uint64_t, const Options&,
                                const InbetweenOptions&) const = 0;
    virtual Generated edit(const Matrix<double>&, Index, Index, const motion::JointMask&, const std::string&, std::uint64_t,
                           const Options&, Index) const = 0;
    virtual Index min_frames() const = 0;
    virtual Index max_frames() const = 0;
    virtual std::uint64_t generation_bytes(Index batch, Index frames) const = 0;
    virtual void check_memory(Index batch, Index frames) const = 0;
    virtual const run::TrainConfig& config() const = 0;
    virtual std::string description() const = 0;
    virtual void set_threads(int) = 0;
    virtual void set_precision(Precision) = 0;
    virtual Precision precision() const = 0;
    virtual GemmKernel kernel() const = 0;
    virtual std::optional<text::WordCoverage> coverage(std::string_view) const = 0;
  };
  template <class M>
  struct Impl final : Concept {
    explicit Impl(M m) : model(std::move(m)) {}
    std::vector<Generated> generate_batch(const std::vector<Request>& r, const Options& o) const override {
      return model.generate_batch(r, o);
    }
    Generated continue_motion(const Matrix<double>& prefix, const std::string& text, Index frames, std::uint64_t seed,
                              const Options& o, const ContinueOptions& join) const override {
      return model.continue_motion(prefix, text, frames, seed, o, join);
    }
    Generated generate_sequence(const std::vector<MotionSegment>& segments, std::uint64_t seed, const Options& o,
                                Index blend) const override {
      return model.generate_sequence(segments, seed, o, blend);
    }
    Generated inbetween(const std::vector<motion::KeySpan>& keys, const std::string& text, Index frames, std::uint64_t seed,
                        const Options& o, const InbetweenOptions& ib) const override {
      return model.inbetween(keys, text, frames, seed, o, ib);
    }
    Generated edit(const Matrix<double>& motion, Index first, Index last, const motion::JointMask& joints, const std::string& text,
                   std::uint64_t seed, const Options& o, Index blend) const override {
      return model.edit(motion, first, last, joints, text, seed, o, blend);
    }
    Index min_frames() const override { return model.min_frames(); }
    Index max_frames() const override { return model.max_frames(); }
    std::uint64_t generation_bytes(Index batch, Index frames) const override { return model.generation_bytes(batch, frames); }
    void check_memory(Index batch, Index frames) const override { model.check_memory(batch, frames); }
    const run::TrainConfig& config() const override { return model.config(); }
    std::string description() const override {
      return model.config().representation + " representation (stage " +
             std::to_string(model.autoencoder_stage()) + "), " + model.config().flow.block +
             " block, " + M::generator_name();
    }
    void set_threads(int t) override { model.set_threads(t); }
    void set_precision(Precision p) override { model.set_precision(p); }
    Precision precision() const override { return model.precision(); }
    GemmKernel kernel() const override { return model.kernel(); }
    std::optional<text::WordCoverage> coverage(std::string_view c) const override { return model.coverage(c); }
    M model;
  };

  // load() once the representation is known: R's 10 model types (every block, every solver and diffusion).
  template <class R>
  static AnyModel load_representation(const std::filesystem::path& dir, const std::string& solver,
                                      const run::RunConfigs& configs) {
    const run::TrainConfig& s3 = configs.stage3;
    AnyModel out;
    const std::string& objective = s3.flow.objective;
    if (objective == run::name_of<Diffusion<float>>()) {
      if (!solver.empty())
        throw ConfigError("model directory '" + dir.string() + "': solver '" + solver + "' given, but its head was "
                          "trained for diffusion, which samples with flow.diffusion.sampler ('" +
                          run::to_string(s3.flow.diffusion.sampler) + "'), not an ODE solver");
      out.solver_ = run::to_string(s3.flow.diffusion.sampler);
    } else if (objective == run::name_of<FlowMatching<Euler<float>>>()) {
      out.solver_ = solver.empty() ? s3.flow.solver : solver;
    } else {
      throw ConfigError("model directory '" + dir.string() + "': stage3/config.json records flow.objective '" +
                        objective + "', not one this program was built with (expected " +
                        choices_text(run::kObjectiveNames) + ")");
    }
    out.impl_ = run::visit_block<float>(s3.flow.block, [&](auto block) -> std::unique_ptr<Concept> {
      using B = typename decltype(block)::type;
      if (objective == run::name_of<Diffusion<float>>())
        return std::make_unique<Impl<Model<R, B, Diffusion<float>>>>(Model<R, B, Diffusion<float>>::load(dir));
      return visit_solver<float>(out.solver_, [&](auto solver_type) -> std::unique_ptr<Concept> {
        using M = Model<R, B, FlowMatching<typename decltype(solver_type)::type>>;
        return std::make_unique<Impl<M>>(M::load(dir));
      });
    });
    return out;
  }

  std::string solver_;
  std::unique_ptr<Concept> impl_;
};

}  // namespace fcm
