// The configuration of representation training (stages 1 and 2, paper §3.5 and appendix E.1-E.2) as a JSON
// file. Every key is optional (the defaults are the paper's where it gives them); an unknown key anywhere is
// an error naming it with its full path ("model.d_modle"), so a typo never silently trains the default.
//
// {
//   "representation": "hybrid" | "latent" | "token" | "concat",   Table 3's rows (hybrid = the paper's model),
//                     concat the parameter-free coupling; any name of fcm::run::component_name (components.hpp)
//   "seed": 0,
//   "model": { "d_model", "layers", "heads", "mlp_hidden", "dropout", "max_latent_len",
//              "token_dim", "latent_dim", "codebook_size", "scales": [8,4,2,1] },
//   "loss":  { "commit": 0.01, "kl": 1e-4, "distill": 0.02,       lambda_dis, the schedule's peak (E.1)
//              "stage1": { "rec", "fk", "vel", "acc", "jerk", "global" },   default KinematicLossConfig::stage1()
//              "stage2": { ... } },                                         default KinematicLossConfig::stage2()
//   "optim": { "lr", "min_lr", "weight_decay", "beta1", "beta2", "eps", "warmup_steps", "steps", "clip" },
//   "data":  { "batch_size", "max_length", "bucket_width", "feat_bias", "max_clips" },
//   "log":   { "every", "checkpoint_every" },
//   "distill": { "warmup_steps", "hold_steps", "decay_steps", "local_views", "crop_min", "crop_max",
//                "warp_min", "warp_max", "noise_std", "mask_fraction", "prototypes", "head_hidden",
//                "head_bottleneck", "teacher_temp", "student_temp", "center_momentum", "teacher_momentum" },
//   "flow":  { "block": "orbit" | "nova", "d_model", "depth", "heads", "mlp_ratio", "max_len", "dropout",
//              "text": { "dim", "layers", "heads", "max_tokens", "min_count", "dropout", "unk_dropout" },
//              "p_uncond", "time": "uniform" | "logit_normal", "logit_mean", "logit_std",
//              "optim": { as above, for stage 3 }, "batch_size", "max_length", "eval_every", "eval_batches",
//              "sample_steps", "solver": "euler" | "heun" | "midpoint" | "rk4", "cfg_scale",
//              "objective": "flow_matching" | "diffusion",                    Table 4's generation heads
//              "diffusion": { "train_steps", "schedule": "linear" | "cosine", "beta_start", "beta_end",
//                             "cosine_offset", "max_beta", "prediction": "epsilon" | "v",
//                             "sampler": "ddpm" | "ddim", "eta" } }                            stage 3
// }
//
// Multi-view distillation (train/distiller.hpp) runs in stage 1 when loss.distill > 0 and the representation
// has a latent branch (hybrid, latent); the token representation has none, so it trains without it.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/flow/solver.hpp"
#include "fcm/repr/kinematic_loss.hpp"
#include "fcm/run/components.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <limits>
#include <string>
#include <tuple>
#include <type_traits>
#include <vector>

namespace fcm::inline FCM_ABI::run {

struct ModelConfig {
  Index d_model = 256;       // encoder / decoder width (§4 "256 dimension latent")
  Index layers = 6;          // "The VAE has 6 layers"
  Index heads = 4;
  Index mlp_hidden = 1024;
  double dropout = 0.1;
  Index max_latent_len = 256;
  Index token_dim = 64;      // 64 + 192 = 256 (§4); the single-branch rows use token_dim + latent_dim
  Index latent_dim = 192;
  Index codebook_size = 1024;
  std::vector<Index> scales = {8, 4, 2, 1};

  Index z_dim() const { return token_dim + latent_dim; }
};

struct LossConfig {
  double commit = 0.01;   // 0.01 commit (E.1)
  double kl = 1e-4;       // "a small KL": MLD's LAMBDA_KL
  double distill = 0.02;  // lambda_dis: the peak of the warmup -> hold -> decay schedule (E.1)
  KinematicLossConfig stage1 = KinematicLossConfig::stage1();
  KinematicLossConfig stage2 = KinematicLossConfig::stage2();
};

// The paper does not give the VAE's optimiser settings; these are MoMask's (lr 2e-4, AdamW, clip 1).
struct OptimConfig {
  double lr = 2e-4;
  double min_lr = 0.0;
  double weight_decay = 0.0;
  double beta1 = 0.9;
  double beta2 = 0.99;
  double eps = 1e-8;
  std::int64_t warmup_steps = 2000;
  std::int64_t steps = 100000;  // total optimiser steps of the stage (the cosine's length)
  double clip = 1.0;            // global gradient-norm clip; 0 disables
};

struct DataConfig {
  Index batch_size = 64;
  Index max_length = 196;   // frames per crop (HumanML3D's max_motion_length)
  Index bucket_width = 0;
  double feat_bias = 5.0;   // Normalizer::with_feature_bias (T2M / MoMask)
  Index max_clips = 0;      // 0: every training clip; > 0: the first max_clips (smoke runs)
};

struct LogConfig {
  std::int64_t every = 10;              // CSV row and progress line every this many steps
  std::int64_t checkpoint_every = 1000; // 0: only at the end
};

// Multi-view distillation (appendix E.1; DINO's values where the paper gives none). The schedule's step counts
// are ours: the paper gives its shape only.
struct DistillConfig {
  std::int64_t warmup_steps = 2000;
  std::int64_t hold_steps = 20000;
  std::int64_t decay_steps = 10000;
  Index local_views = 4;        // "two global views and four local views"
  double crop_min = 0.3, crop_max = 0.7;
  double warp_min = 0.8, warp_max = 1.25;
  double noise_std = 0.05;
  double mask_fraction = 0.2;
  Index prototypes = 1024;      // projection heads' output K
  Index head_hidden = 256;
  Index head_bottleneck = 64;
  double teacher_temp = 0.04, student_temp = 0.07;  // E.1
  double center_momentum = 0.9;                     // DINO
  double teacher_momentum = 0.996;                  // DINO's base; cosine to 1 over the stage
};

// The learned word-level text encoder of stage 3 (text/word_encoder.hpp); its width is the flow head's
// text_dim.
struct TextModelConfig {
  Index dim = 256;
  Index layers = 2;
  Index heads = 4;
  Index max_tokens = 32;  // per caption, <bos> included
  Index min_count = 1;    // vocabulary: words seen fewer times map to <unk>
  double dropout = 0.1;
  double unk_dropout = 0.05;  // word dropout to <unk> in training, so <unk> is a trained vector
};

// Stage 3 (§3.5, appendix E.3-E.4): the flow head on the frozen representation. Sizes are the paper's
// (15 blocks, width 512, 8 heads, dropout 0.1); the optimiser is DiT's / MLD's (AdamW, lr 1e-4), as the
// paper gives none.
// Table 4's diffusion head (flow/diffusion.hpp's DiffusionConfig; steps and guidance are the flow section's
// sample_steps and cfg_scale). Used when flow.objective is "diffusion": training draws its pairs and the
// sampler denoises with the same schedule and prediction.
struct DiffusionStageConfig {
  Index train_steps = 1000;
  BetaSchedule schedule = BetaSchedule::Linear;
  double beta_start = 1e-4, beta_end = 0.02;        // linear
  double cosine_offset = 0.008, max_beta = 0.999;   // cosine
  Prediction prediction = Prediction::Epsilon;
  DiffusionSampler sampler = DiffusionSampler::Ddpm;
  double eta = 0.0;                                 // DDIM only
};

struct FlowStageConfig {
  std::string block = "orbit";  // component_name of the flow block: "orbit" | "nova" | a user's
  Index d_model = 512;
  Index depth = 15;
  Index heads = 8;
  Index mlp_ratio = 4;
  Index max_len = 1024;  // latent positions
  double dropout = 0.1;
  TextModelConfig text;
  double p_uncond = 0.1;       // condition dropout (zeroed text features) for classifier-free guidance
  std::string time = "uniform";  // or "logit_normal"
  double logit_mean = 0.0, logit_std = 1.0;
  OptimConfig optim = [] {
    OptimConfig o;
    o.lr = 1e-4;
    o.warmup_steps = 1000;
    o.steps = 100000;
    return o;
  }();
  Index batch_size = 64;
  Index max_length = 196;         // frames per crop
  std::int64_t eval_every = 500;  // held-out flow loss every this many steps (0: never)
  Index eval_batches = 8;
  Index sample_steps = 40;        // defaults for generation (appendix F: L = 40, s = 2)
  std::string solver = "euler";
  double cfg_scale = 2.0;
  std::string objective = "flow_matching";  // component_name of the generator the head is trained for
  DiffusionStageConfig diffusion;
};

struct TrainConfig {
  std::string representation = "hybrid";  // component_name of the representation
  std::uint64_t seed = 0;
  ModelConfig model;
  LossConfig loss;
  OptimConfig optim;
  DataConfig data;
  LogConfig log;
  DistillConfig distill;
  FlowStageConfig flow;
};

namespace detail {

template <class S, class M>
struct Key {
  const char* name;
  M S::*member;
};
template <class S, class M>
Key(const char*, M S::*) -> Key<S, M>;

// Each section's keys, written once: the unknown-key check, the reader and the writer all walk these
// tables. The reader goes in table order, so of two bad values the earlier one is reported.
inline auto json_keys(const KinematicLossConfig&) {
  using K = KinematicLossConfig;
  return std::tuple{Key{"rec", &K::rec}, Key{"fk", &K::fk}, Key{"vel", &K::vel}, Key{"acc", &K::acc},
                    Key{"jerk", &K::jerk}, Key{"global", &K::global}};
}
inline auto json_keys(const ModelConfig&) {
  using M = ModelConfig;
  return std::tuple{Key{"d_model", &M::d_model}, Key{"layers", &M::layers}, Key{"heads", &M::heads},
                    Key{"mlp_hidden", &M::mlp_hidden}, Key{"dropout", &M::dropout},
                    Key{"max_latent_len", &M::max_latent_len}, Key{"token_dim", &M::token_dim},
                    Key{"latent_dim", &M::latent_dim}, Key{"codebook_size", &M::codebook_size},
                    Key{"scales", &M::scales}};
}
inline auto json_keys(const LossConfig&) {
  using L = LossConfig;
  return std::tuple{Key{"commit", &L::commit}, Key{"kl", &L::kl}, Key{"distill", &L::distill},
                    Key{"stage1", &L::stage1}, Key{"stage2", &L::stage2}};
}
inline auto json_keys(const OptimConfig&) {
  using O = OptimConfig;
  return std::tuple{Key{"lr", &O::lr}, Key{"min_lr", &O::min_lr}, Key{"weight_decay", &O::weight_decay},
                    Key{"beta1", &O::beta1}, Key{"beta2", &O::beta2}, Key{"eps", &O::eps},
                    Key{"warmup_steps", &O::warmup_steps}, Key{"steps", &O::steps}, Key{"clip", &O::clip}};
}
inline auto json_keys(const DataConfig&) {
  using D = DataConfig;
  return std::tuple{Key{"batch_size", &D::batch_size}, Key{"max_length", &D::max_length},
                    Key{"bucket_width", &D::bucket_width}, Key{"feat_bias", &D::feat_bias},
                    Key{"max_clips", &D::max_clips}};
}
inline auto json_keys(const LogConfig&) {
  return std::tuple{Key{"every", &LogConfig::every}, Key{"checkpoint_every", &LogConfig::checkpoint_every}};
}
inline auto json_keys(const DistillConfig&) {
  using D = DistillConfig;
  return std::tuple{Key{"warmup_steps", &D::warmup_steps}, Key{"hold_steps", &D::hold_steps},
                    Key{"decay_steps", &D::decay_steps}, Key{"local_views", &D::local_views},
                    Key{"crop_min", &D::crop_min}, Key{"crop_max", &D::crop_max}, Key{"warp_min", &D::warp_min},
                    Key{"warp_max", &D::warp_max}, Key{"noise_std", &D::noise_std},
                    Key{"mask_fraction", &D::mask_fraction}, Key{"prototypes", &D::prototypes},
                    Key{"head_hidden", &D::head_hidden}, Key{"head_bottleneck", &D::head_bottleneck},
                    Key{"teacher_temp", &D::teacher_temp}, Key{"student_temp", &D::student_temp},
                    Key{"center_momentum", &D::center_momentum}, Key{"teacher_momentum", &D::teacher_momentum}};
}
inline auto json_keys(const TextModelConfig&) {
  using X = TextModelConfig;
  return std::tuple{Key{"dim", &X::dim}, Key{"layers", &X::layers}, Key{"heads", &X::heads},
                    Key{"max_tokens", &X::max_tokens}, Key{"min_count", &X::min_count}, Key{"dropout", &X::dropout},
                    Key{"unk_dropout", &X::unk_dropout}};
}
inline auto json_keys(const DiffusionStageConfig&) {
  using D = DiffusionStageConfig;
  return std::tuple{Key{"train_steps", &D::train_steps}, Key{"schedule", &D::schedule},
                    Key{"beta_start", &D::beta_start}, Key{"beta_end", &D::beta_end},
                    Key{"cosine_offset", &D::cosine_offset}, Key{"max_beta", &D::max_beta},
                    Key{"prediction", &D::prediction}, Key{"sampler", &D::sampler}, Key{"eta", &D::eta}};
}
inline auto json_keys(const FlowStageConfig&) {
  using F = FlowStageConfig;
  return std::tuple{Key{"block", &F::block}, Key{"d_model", &F::d_model}, Key{"depth", &F::depth},
                    Key{"heads", &F::heads}, Key{"mlp_ratio", &F::mlp_ratio}, Key{"max_len", &F::max_len},
                    Key{"dropout", &F::dropout}, Key{"text", &F::text}, Key{"p_uncond", &F::p_uncond},
                    Key{"time", &F::time}, Key{"logit_mean", &F::logit_mean}, Key{"logit_std", &F::logit_std},
                    Key{"optim", &F::optim}, Key{"batch_size", &F::batch_size}, Key{"max_length", &F::max_length},
                    Key{"eval_every", &F::eval_every}, Key{"eval_batches", &F::eval_batches},
                    Key{"sample_steps", &F::sample_steps}, Key{"solver", &F::solver}, Key{"cfg_scale", &F::cfg_scale},
                    Key{"objective", &F::objective}, Key{"diffusion", &F::diffusion}};
}
inline auto json_keys(const TrainConfig&) {
  using C = TrainConfig;
  return std::tuple{Key{"representation", &C::representation}, Key{"seed", &C::seed}, Key{"model", &C::model},
                    Key{"loss", &C::loss}, Key{"optim", &C::optim}, Key{"data", &C::data}, Key{"log", &C::log},
                    Key{"distill", &C::distill}, Key{"flow", &C::flow}};
}

template <class V>
concept Section = requires(const V& v) { json_keys(v); };

inline std::string key_path(const std::string& path, const std::string& key) {
  return path.empty() ? key : path + "." + key;
}

template <Section S>
void read_section(const nlohmann::json& j, const std::string& path, S& s);

template <class V>
concept IntegerList = requires { typename V::value_type; } && std::is_same_v<V, std::vector<typename V::value_type>> &&
                      std::is_integral_v<typename V::value_type> && !std::is_same_v<typename V::value_type, bool>;

// A whole number in I's range (a float such as 1e90 would otherwise be cast to I: undefined behaviour).
template <class I>
I json_integer(const nlohmann::json& v, const std::string& where) {
  const auto bad = [&](const std::string& why) -> I { throw ConfigError("config: '" + where + "' = " + v.dump() + " " + why); };
  if (!v.is_number()) throw ConfigError("config: '" + where + "' has the wrong type (" + std::string(v.type_name()) + "), expected an integer");
  if (v.is_number_unsigned()) {
    const auto x = v.get<std::uint64_t>();
    return x > static_cast<std::uint64_t>(std::numeric_limits<I>::max()) ? bad("is out of range") : static_cast<I>(x);
  }
  if (v.is_number_integer()) {
    const auto x = v.get<std::int64_t>();
    if (x < 0 && std::is_unsigned_v<I>) return bad("must be >= 0");
    if constexpr (std::is_signed_v<I>)
      if (x < static_cast<std::int64_t>(std::numeric_limits<I>::min()) || x > static_cast<std::int64_t>(std::numeric_limits<I>::max()))
        return bad("is out of range");
    return static_cast<I>(x);
  }
  const double x = v.get<double>();
  if (!(x == std::floor(x))) return bad("must be a whole number");
  if (!(x >= static_cast<double>(std::numeric_limits<I>::min()) && x < std::ldexp(1.0, std::numeric_limits<I>::digits)))
    return bad("is out of range");
  return static_cast<I>(x);
}

// j[key] into out when j has the key (a section recursively, a kind by its name); a missing key keeps out.
template <class V>
void read_key(const nlohmann::json& j, const std::string& path, const char* key, V& out) {
  if (!j.contains(key)) return;
  if constexpr (Section<V>) {
    read_section(j.at(key), key_path(path, key), out);
  } else if constexpr (NamedKind<V>) {
    std::string name;
    read_key(j, path, key, name);
    const std::optional<V> kind = kind_from_name<V>(name);
    if (!kind) throw ConfigError("config: " + key_path(path, key) + " '" + name + "' (expected " + kind_names_text<V>() + ")");
    out = *kind;
  } else if constexpr (std::is_integral_v<V> && !std::is_same_v<V, bool>) {
    out = json_integer<V>(j.at(key), key_path(path, key));
  } else if constexpr (IntegerList<V>) {
    const nlohmann::json& v = j.at(key);
    if (!v.is_array()) throw ConfigError("config: '" + key_path(path, key) + "' has the wrong type (" + v.type_name() + "), expected a list of integers");
    V list;
    for (size_t i = 0; i < v.size(); ++i)
      list.push_back(json_integer<typename V::value_type>(v[i], key_path(path, key) + "[" + std::to_string(i) + "]"));
    out = std::move(list);
  } else {
    try {
      out = j.at(key).get<V>();
    } catch (const nlohmann::json::exception&) {
      throw ConfigError("config: '" + key_path(path, key) + "' has the wrong type (" + j.at(key).type_name() + ")");
    }
  }
}

// Unknown keys first, so a typo is reported rather than a value that only looks wrong without it.
template <Section S>
void read_section(const nlohmann::json& j, const std::string& path, S& s) {
  if (!j.is_object()) throw ConfigError("config: '" + (path.empty() ? std::string("<root>") : path) + "' must be an object");
  const auto keys = json_keys(s);
  for (auto it = j.begin(); it != j.end(); ++it)
    if (!std::apply([&](const auto&... k) { return ((it.key() == k.name) || ...); }, keys))
      throw ConfigError("config: unknown key '" + key_path(path, it.key()) + "'");
  std::apply([&](const auto&... k) { (read_key(j, path, k.name, s.*k.member), ...); }, keys);
}

template <class V>
nlohmann::json to_json_value(const V& v) {
  if constexpr (Section<V>) {
    nlohmann::json j = nlohmann::json::object();
    std::apply([&](const auto&... k) { ((j[k.name] = to_json_value(v.*k.member)), ...); }, json_keys(v));
    return j;
  } else if constexpr (NamedKind<V>) {
    return to_string(v);
  } else {
    return v;
  }
}

}  // namespace detail

// The checks that span keys; a key's type is checked as it is read. Messages name every key involved.
inline void validate(const TrainConfig& c) {
  const auto need = [](bool ok, const std::string& what) {
    if (!ok) throw ConfigError("config: " + what);
  };
  const auto need_optim = [&](const OptimConfig& o, const std::string& path) {
    need(o.lr >= 0 && o.min_lr >= 0 && o.clip >= 0, path + ".lr, min_lr and clip must be >= 0");
    need(o.steps > 0 && o.warmup_steps >= 0 && o.warmup_steps <= o.steps,
         path + " needs steps > 0 and 0 <= warmup_steps <= steps");
  };
  need(c.model.d_model > 0 && c.model.layers > 0 && c.model.heads > 0 && c.model.mlp_hidden > 0,
       "model.d_model, layers, heads and mlp_hidden must be positive");
  need(c.model.d_model % c.model.heads == 0, "model.d_model must be a multiple of model.heads");
  need(c.model.dropout >= 0 && c.model.dropout < 1, "model.dropout must be in [0, 1)");
  need(c.model.token_dim > 0 && c.model.latent_dim > 0, "model.token_dim and latent_dim must be positive");
  need(c.model.codebook_size > 0 && !c.model.scales.empty(), "model.codebook_size must be positive and scales non-empty");
  need(c.loss.commit >= 0 && c.loss.kl >= 0, "loss.commit and loss.kl must be >= 0");
  need(c.loss.distill >= 0, "loss.distill must be >= 0");
  const DistillConfig& d = c.distill;
  need(d.warmup_steps >= 0 && d.hold_steps >= 0 && d.decay_steps >= 0,
       "distill.warmup_steps, hold_steps and decay_steps must be >= 0");
  need(d.local_views >= 0, "distill.local_views must be >= 0");
  need(d.crop_min > 0 && d.crop_min <= d.crop_max && d.crop_max <= 1, "distill needs 0 < crop_min <= crop_max <= 1");
  need(d.warp_min > 0 && d.warp_min <= d.warp_max, "distill needs 0 < warp_min <= warp_max");
  need(d.noise_std >= 0 && d.mask_fraction >= 0 && d.mask_fraction < 1,
       "distill.noise_std must be >= 0 and mask_fraction in [0, 1)");
  need(d.prototypes > 0 && d.head_hidden > 0 && d.head_bottleneck > 0,
       "distill.prototypes, head_hidden and head_bottleneck must be positive");
  need(d.teacher_temp > 0 && d.student_temp > 0, "distill.teacher_temp and student_temp must be positive");
  need(d.center_momentum >= 0 && d.center_momentum <= 1 && d.teacher_momentum >= 0 && d.teacher_momentum <= 1,
       "distill.center_momentum and teacher_momentum must be in [0, 1]");
  need_optim(c.optim, "optim");
  need(c.data.batch_size > 0 && c.data.max_length >= 4, "data.batch_size must be positive and data.max_length >= 4");
  need(c.data.feat_bias > 0 && c.data.bucket_width >= 0 && c.data.max_clips >= 0,
       "data.feat_bias must be > 0, bucket_width and max_clips >= 0");
  need(c.log.every > 0 && c.log.checkpoint_every >= 0, "log.every must be positive and checkpoint_every >= 0");
  const FlowStageConfig& f = c.flow;
  need(f.d_model > 0 && f.depth > 0 && f.heads > 0 && f.mlp_ratio > 0 && f.max_len > 0,
       "flow.d_model, depth, heads, mlp_ratio and max_len must be positive");
  need(f.d_model % f.heads == 0, "flow.d_model must be a multiple of flow.heads");
  need(f.dropout >= 0 && f.dropout < 1, "flow.dropout must be in [0, 1)");
  need(f.text.dim > 0 && f.text.layers > 0 && f.text.heads > 0 && f.text.dim % f.text.heads == 0,
       "flow.text.dim, layers and heads must be positive, dim a multiple of heads");
  need(f.text.max_tokens >= 2 && f.text.min_count >= 1, "flow.text.max_tokens must be >= 2 and min_count >= 1");
  need(f.text.dropout >= 0 && f.text.dropout < 1 && f.text.unk_dropout >= 0 && f.text.unk_dropout < 1,
       "flow.text.dropout and unk_dropout must be in [0, 1)");
  need(f.p_uncond >= 0 && f.p_uncond <= 1, "flow.p_uncond must be in [0, 1]");
  need(f.time == "uniform" || f.time == "logit_normal", "flow.time must be \"uniform\" or \"logit_normal\"");
  need(f.logit_std > 0, "flow.logit_std must be positive");
  need_optim(f.optim, "flow.optim");
  need(f.batch_size > 0 && f.max_length >= 4, "flow.batch_size must be positive and flow.max_length >= 4");
  need(f.eval_every >= 0 && f.eval_batches > 0, "flow.eval_every must be >= 0 and eval_batches positive");
  need(f.sample_steps > 0 && f.cfg_scale >= 0, "flow.sample_steps must be positive and cfg_scale >= 0");
  need(std::find(kSolverNames.begin(), kSolverNames.end(), f.solver) != kSolverNames.end(),
       "flow.solver must be " + solver_names_text());
  const auto is_name = [](const std::string& n) {
    return !n.empty() && std::all_of(n.begin(), n.end(), [](char ch) {
      return (ch >= 'a' && ch <= 'z') || (ch >= '0' && ch <= '9') || ch == '_';
    });
  };
  need(is_name(c.representation), "representation '" + c.representation +
                                      "' must be a component name of lower-case letters, digits and '_' (hybrid, latent, token, concat or a user's)");
  need(is_name(f.block), "flow.block '" + f.block + "' must be a component name of lower-case letters, digits and '_' (orbit, nova or a user's)");
  need(is_name(f.objective), "flow.objective '" + f.objective + "' must be a component name (flow_matching, diffusion or a user's)");
  const DiffusionStageConfig& df = f.diffusion;
  need(df.train_steps >= 2, "flow.diffusion.train_steps must be >= 2");
  need(df.beta_start > 0 && df.beta_start <= df.beta_end && df.beta_end < 1,
       "flow.diffusion needs 0 < beta_start <= beta_end < 1");
  need(df.cosine_offset > 0 && df.max_beta > 0 && df.max_beta < 1,
       "flow.diffusion needs cosine_offset > 0 and 0 < max_beta < 1");
  need(df.eta >= 0 && df.eta <= 1, "flow.diffusion.eta must be in [0, 1]");
  need(f.objective != "diffusion" || f.sample_steps <= df.train_steps,
       "flow.sample_steps must be <= flow.diffusion.train_steps when flow.objective is \"diffusion\"");
}

inline TrainConfig parse_config(const nlohmann::json& j) {
  TrainConfig c;
  detail::read_section(j, "", c);
  validate(c);
  return c;
}

inline TrainConfig parse_config_text(const std::string& text, const std::string& source = "<text>") {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    throw ConfigError("config " + source + ": not valid JSON: " + e.what());
  }
  try {
    return parse_config(j);
  } catch (const Error& e) {
    std::string what = e.what();
    if (what.rfind("config: ", 0) == 0) what.erase(0, 8);
    throw ConfigError(source + ": " + what);
  }
}

inline TrainConfig load_config(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw IoError("config '" + path.string() + "': cannot open");
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  return parse_config_text(text, "config '" + path.string() + "'");
}

// Every field, so a run directory records exactly what it trained with (parse_config(to_json(c)) == c).
inline nlohmann::json to_json(const TrainConfig& c) { return detail::to_json_value(c); }

}  // namespace fcm::run
