// The learned part of stage 3 and of generation, without the training machinery: the text encoder, the
// velocity network and the latent statistics (FlowHead), and the configuration mappings from the "flow"
// section of a TrainConfig. Stage 3's trainer (train/flow_stage.hpp) trains it; fcm/model.hpp loads it.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/flow/diffusion.hpp"
#include "fcm/flow/flow_matching.hpp"
#include "fcm/flow/transformer.hpp"
#include "fcm/run/config.hpp"
#include "fcm/run/directory.hpp"
#include "fcm/text/concepts.hpp"
#include "fcm/text/vocabulary.hpp"
#include "fcm/text/word_encoder.hpp"

#include <concepts>
#include <filesystem>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::run {

inline text::WordTextEncoderConfig word_encoder_config(const FlowStageConfig& f) {
  text::WordTextEncoderConfig t;
  t.dim = f.text.dim;
  t.layers = f.text.layers;
  t.heads = f.text.heads;
  t.max_len = f.text.max_tokens;
  t.dropout = f.text.dropout;
  t.unk_dropout = f.text.unk_dropout;
  return t;
}

inline FlowTransformerConfig flow_transformer_config(const FlowStageConfig& f, Index latent_dim) {
  FlowTransformerConfig c;
  c.latent_dim = latent_dim;
  c.d_model = f.d_model;
  c.depth = f.depth;
  c.heads = f.heads;
  c.mlp_ratio = f.mlp_ratio;
  c.dropout = f.dropout;
  c.text_dim = f.text.dim;
  c.max_len = f.max_len;
  return c;
}

// The sampling and guidance settings both generators' configs share: steps, guidance scale (1 = off) and
// the training-time condition dropout.
template <class GeneratorConfig>
void set_guidance(GeneratorConfig& c, const FlowStageConfig& f) {
  c.steps = static_cast<int>(f.sample_steps);
  c.cfg_scale = f.cfg_scale;
  c.cfg = f.cfg_scale != 1.0;
  c.p_uncond = f.p_uncond;
}

inline FlowMatchingConfig flow_matching_config(const FlowStageConfig& f) {
  FlowMatchingConfig m;
  set_guidance(m, f);
  if (f.time == "logit_normal") m.time = LogitNormalTime{f.logit_mean, f.logit_std};
  else m.time = UniformTime{};
  return m;
}

// Table 4's diffusion head with the run's schedule and prediction; steps and guidance as flow_matching_config.
inline DiffusionConfig diffusion_config(const FlowStageConfig& f) {
  const DiffusionStageConfig& d = f.diffusion;
  DiffusionConfig c;
  c.train_steps = static_cast<int>(d.train_steps);
  c.schedule = d.schedule;
  c.beta_start = d.beta_start;
  c.beta_end = d.beta_end;
  c.cosine_offset = d.cosine_offset;
  c.max_beta = d.max_beta;
  c.prediction = d.prediction;
  c.sampler = d.sampler;
  c.eta = d.eta;
  set_guidance(c, f);
  return c;
}

// How stage 3's trainer and fcm::Model build a generator G from a run's "flow" section (its sample_steps
// and cfg_scale already set to the call's). The library's generators are specialised here; a generator of
// your own provides `static G from_run(const fcm::run::FlowStageConfig&)` or specialises this.
template <class G>
struct generator_factory {
  static G make(const FlowStageConfig& f)
    requires requires { { G::from_run(f) } -> std::same_as<G>; }
  {
    return G::from_run(f);
  }
};
template <class S>
struct generator_factory<FlowMatching<S>> {
  static FlowMatching<S> make(const FlowStageConfig& f) { return FlowMatching<S>(flow_matching_config(f)); }
};
template <class T>
struct generator_factory<Diffusion<T>> {
  static Diffusion<T> make(const FlowStageConfig& f) { return Diffusion<T>(diffusion_config(f)); }
};

template <class G>
concept GeneratorFromRun = requires(const FlowStageConfig& f) {
  { generator_factory<G>::make(f) } -> std::same_as<G>;
};

// static_assert(check_generator_from_run<G>()) where a generator is built from a run (the trainer, Model).
template <class G>
constexpr bool check_generator_from_run() {
  static_assert(GeneratorFromRun<G>,
                "the generator needs `static G from_run(const fcm::run::FlowStageConfig&)` or a specialisation "
                "of fcm::run::generator_factory<G> (fcm/run/flow_head.hpp)");
  return true;
}

// The text encoder's vocabulary from training captions, with the stage's token limits.
inline text::Vocabulary build_vocabulary(const std::vector<std::string>& captions, const FlowStageConfig& f) {
  text::VocabularyConfig vc;
  vc.min_count = f.text.min_count;
  vc.max_tokens = f.text.max_tokens;
  return text::Vocabulary::build(captions, vc);
}

// How a head's text encoder is rebuilt from a run directory's stage3/ before its weights are loaded, and
// which files stage 3 writes for it there. The library's word encoder keeps its vocabulary in
// vocabulary.json; a text encoder of one's own provides `static Text from_run(const std::filesystem::path&
// stage3_dir, const FlowStageConfig&)` and `void save_files(const std::filesystem::path& stage3_dir) const`,
// or specialises this.
template <class Text>
struct text_encoder_files {
  static Text load(const std::filesystem::path& stage_dir, const FlowStageConfig& f)
    requires requires { { Text::from_run(stage_dir, f) } -> std::same_as<Text>; }
  {
    return Text::from_run(stage_dir, f);
  }
  static void save(const Text& text, const std::filesystem::path& stage_dir)
    requires requires { text.save_files(stage_dir); }
  {
    text.save_files(stage_dir);
  }
};
template <class T>
struct text_encoder_files<text::WordTextEncoder<T>> {
  static text::WordTextEncoder<T> load(const std::filesystem::path& stage_dir, const FlowStageConfig& f) {
    return text::WordTextEncoder<T>(text::Vocabulary::load(stage_dir / kVocabularyFile), word_encoder_config(f));
  }
  static void save(const text::WordTextEncoder<T>& text, const std::filesystem::path& stage_dir) {
    text.vocabulary().save(stage_dir / kVocabularyFile);
  }
};

// The learned part of stage 3: the text encoder, the velocity network and the latent statistics.
// Text: any fcm::text::TrainableTextEncoder whose dim() is the flow's text.dim (the paper's learned word
// encoder by default; a frozen one of one's own has an empty backward and no parameters).
template <class Block, class Text = text::WordTextEncoder<typename FlowTransformer<Block>::Scalar>>
class FlowHead {
  static_assert(text::check_trainable_text_encoder<Text>());

 public:
  using Network = FlowTransformer<Block>;
  using T = typename Network::Scalar;
  using Scalar = T;
  using TextEncoder = Text;
  static_assert(std::is_same_v<typename Text::Scalar, T>, "fcm::run::FlowHead: the text encoder's Scalar must be the flow block's");

  // The paper's learned word encoder over `vocab`, sized by f.text.
  FlowHead(text::Vocabulary vocab, const FlowStageConfig& f, Index latent_dim)
    requires std::is_same_v<Text, text::WordTextEncoder<T>>
      : FlowHead(Text(std::move(vocab), word_encoder_config(f)), f, latent_dim) {}

  // Any text encoder; its dim() must be f.text.dim, the width the flow network's text input is built for.
  FlowHead(Text text, const FlowStageConfig& f, Index latent_dim)
      : cfg_(f),
        text_(std::move(text)),
        net_(flow_transformer_config(f, latent_dim)),
        mean_("latent_mean", {1, latent_dim}, Init::zeros()),
        std_("latent_std", {1, latent_dim}, Init::ones()) {
    if (text_.dim() != f.text.dim)
      throw ShapeError("FlowHead: the text encoder's dim() is " + std::to_string(text_.dim()) +
                       ", the flow's text.dim " + std::to_string(f.text.dim) + " (they must agree)");
    mean_.trainable = false;
    std_.trainable = false;
    std_.value.setOnes();
  }

  const FlowStageConfig& config() const { return cfg_; }
  Index latent_dim() const { return mean_.value.cols(); }
  const Text& text_encoder() const { return text_; }
  Text& text_encoder() { return text_; }
  const Network& network() const { return net_; }
  Network& network() { return net_; }

  void set_latent_statistics(const RowVector<double>& mean, const RowVector<double>& stddev) {
    require_shape("FlowHead latent mean", mean.rows(), mean.cols(), 1, latent_dim());
    require_shape("FlowHead latent std", stddev.rows(), stddev.cols(), 1, latent_dim());
    if (!(stddev.array() > 0).all()) throw ShapeError("FlowHead: every latent std must be > 0");
    mean_.value = mean.cast<T>();
    std_.value = stddev.cast<T>();
  }
  // z [B*n, latent_dim] in the representation's units <-> the flow's unit-scale space; padded rows stay 0.
  Matrix<T> normalize_latent(const Matrix<T>& z, const Padding& pad) const {
    Matrix<T> out = ((z.rowwise() - mean_.value.row(0)).array().rowwise() / std_.value.row(0).array()).matrix();
    zero_padding(out, pad);
    return out;
  }
  Matrix<T> denormalize_latent(const Matrix<T>& z, const Padding& pad) const {
    Matrix<T> out = ((z.array().rowwise() * std_.value.row(0).array()).rowwise() + mean_.value.row(0).array()).matrix();
    zero_padding(out, pad);
    return out;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    text_.visit_parameters(f, prefix + "text.");
    net_.visit_parameters(f, prefix + "flow.");
    f(prefix + mean_.name, mean_);
    f(prefix + std_.name, std_);
  }

 private:
  FlowStageConfig cfg_;
  Text text_;
  Network net_;
  Parameter<T> mean_, std_;
};

}  // namespace fcm::run
