// The configuration of representation training (stages 1 and 2, paper §3.5 and appendix E.1-E.2) as a JSON
// file. Every key is optional (the defaults are the paper's where it gives them); an unknown key anywhere is
// an error naming it with its full path ("model.d_modle"), so a typo never silently trains the default.
//
// {
//   "representation": "hybrid" | "latent" | "token",       Table 3's rows (hybrid = the paper's model)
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
//              "sample_steps", "solver": "euler" | "heun" | "midpoint" | "rk4", "cfg_scale" }     stage 3
// }
//
// Multi-view distillation (train/distiller.hpp) runs in stage 1 when loss.distill > 0 and the representation
// has a latent branch (hybrid, latent); the token representation has none, so it trains without it.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/repr/kinematic_loss.hpp"

#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <fstream>
#include <set>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::train {

enum class RepresentationKind { Hybrid, Latent, Token };

inline std::string to_string(RepresentationKind k) {
  return k == RepresentationKind::Hybrid ? "hybrid" : k == RepresentationKind::Latent ? "latent" : "token";
}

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

enum class FlowBlockKind { Orbit, Nova };

inline std::string to_string(FlowBlockKind k) { return k == FlowBlockKind::Orbit ? "orbit" : "nova"; }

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
struct FlowStageConfig {
  FlowBlockKind block = FlowBlockKind::Orbit;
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
};

struct TrainConfig {
  RepresentationKind representation = RepresentationKind::Hybrid;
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

inline void reject_unknown(const nlohmann::json& j, const std::string& path, const std::set<std::string>& known) {
  if (!j.is_object()) throw ConfigError("config: '" + (path.empty() ? std::string("<root>") : path) + "' must be an object");
  for (auto it = j.begin(); it != j.end(); ++it)
    if (!known.count(it.key()))
      throw ConfigError("config: unknown key '" + path + (path.empty() ? "" : ".") + it.key() + "'");
}

template <class V>
void read_key(const nlohmann::json& j, const std::string& path, const char* key, V& out) {
  if (!j.contains(key)) return;
  try {
    out = j.at(key).get<V>();
  } catch (const nlohmann::json::exception&) {
    throw ConfigError("config: '" + path + (path.empty() ? "" : ".") + key + "' has the wrong type (" +
                                j.at(key).type_name() + ")");
  }
}

inline void read_kinematic(const nlohmann::json& j, const std::string& path, KinematicLossConfig& k) {
  reject_unknown(j, path, {"rec", "fk", "vel", "acc", "jerk", "global"});
  read_key(j, path, "rec", k.rec);
  read_key(j, path, "fk", k.fk);
  read_key(j, path, "vel", k.vel);
  read_key(j, path, "acc", k.acc);
  read_key(j, path, "jerk", k.jerk);
  read_key(j, path, "global", k.global);
}

inline void read_optim(const nlohmann::json& o, const std::string& path, OptimConfig& c) {
  reject_unknown(o, path, {"lr", "min_lr", "weight_decay", "beta1", "beta2", "eps", "warmup_steps", "steps", "clip"});
  read_key(o, path, "lr", c.lr);
  read_key(o, path, "min_lr", c.min_lr);
  read_key(o, path, "weight_decay", c.weight_decay);
  read_key(o, path, "beta1", c.beta1);
  read_key(o, path, "beta2", c.beta2);
  read_key(o, path, "eps", c.eps);
  read_key(o, path, "warmup_steps", c.warmup_steps);
  read_key(o, path, "steps", c.steps);
  read_key(o, path, "clip", c.clip);
}

inline nlohmann::json optim_json(const OptimConfig& c) {
  return {{"lr", c.lr}, {"min_lr", c.min_lr}, {"weight_decay", c.weight_decay}, {"beta1", c.beta1},
          {"beta2", c.beta2}, {"eps", c.eps}, {"warmup_steps", c.warmup_steps}, {"steps", c.steps}, {"clip", c.clip}};
}

inline void read_flow(const nlohmann::json& f, FlowStageConfig& c) {
  reject_unknown(f, "flow", {"block", "d_model", "depth", "heads", "mlp_ratio", "max_len", "dropout", "text",
                             "p_uncond", "time", "logit_mean", "logit_std", "optim", "batch_size", "max_length",
                             "eval_every", "eval_batches", "sample_steps", "solver", "cfg_scale"});
  if (f.contains("block")) {
    std::string b;
    read_key(f, "flow", "block", b);
    if (b == "orbit") c.block = FlowBlockKind::Orbit;
    else if (b == "nova") c.block = FlowBlockKind::Nova;
    else throw ConfigError("config: flow.block '" + b + "' (expected orbit or nova)");
  }
  read_key(f, "flow", "d_model", c.d_model);
  read_key(f, "flow", "depth", c.depth);
  read_key(f, "flow", "heads", c.heads);
  read_key(f, "flow", "mlp_ratio", c.mlp_ratio);
  read_key(f, "flow", "max_len", c.max_len);
  read_key(f, "flow", "dropout", c.dropout);
  if (f.contains("text")) {
    const auto& t = f.at("text");
    reject_unknown(t, "flow.text", {"dim", "layers", "heads", "max_tokens", "min_count", "dropout", "unk_dropout"});
    read_key(t, "flow.text", "dim", c.text.dim);
    read_key(t, "flow.text", "layers", c.text.layers);
    read_key(t, "flow.text", "heads", c.text.heads);
    read_key(t, "flow.text", "max_tokens", c.text.max_tokens);
    read_key(t, "flow.text", "min_count", c.text.min_count);
    read_key(t, "flow.text", "dropout", c.text.dropout);
    read_key(t, "flow.text", "unk_dropout", c.text.unk_dropout);
  }
  read_key(f, "flow", "p_uncond", c.p_uncond);
  read_key(f, "flow", "time", c.time);
  read_key(f, "flow", "logit_mean", c.logit_mean);
  read_key(f, "flow", "logit_std", c.logit_std);
  if (f.contains("optim")) read_optim(f.at("optim"), "flow.optim", c.optim);
  read_key(f, "flow", "batch_size", c.batch_size);
  read_key(f, "flow", "max_length", c.max_length);
  read_key(f, "flow", "eval_every", c.eval_every);
  read_key(f, "flow", "eval_batches", c.eval_batches);
  read_key(f, "flow", "sample_steps", c.sample_steps);
  read_key(f, "flow", "solver", c.solver);
  read_key(f, "flow", "cfg_scale", c.cfg_scale);
}

inline nlohmann::json flow_json(const FlowStageConfig& c) {
  return {{"block", to_string(c.block)}, {"d_model", c.d_model}, {"depth", c.depth}, {"heads", c.heads},
          {"mlp_ratio", c.mlp_ratio}, {"max_len", c.max_len}, {"dropout", c.dropout},
          {"text",
           {{"dim", c.text.dim}, {"layers", c.text.layers}, {"heads", c.text.heads},
            {"max_tokens", c.text.max_tokens}, {"min_count", c.text.min_count}, {"dropout", c.text.dropout},
            {"unk_dropout", c.text.unk_dropout}}},
          {"p_uncond", c.p_uncond}, {"time", c.time}, {"logit_mean", c.logit_mean}, {"logit_std", c.logit_std},
          {"optim", optim_json(c.optim)}, {"batch_size", c.batch_size}, {"max_length", c.max_length},
          {"eval_every", c.eval_every}, {"eval_batches", c.eval_batches}, {"sample_steps", c.sample_steps},
          {"solver", c.solver}, {"cfg_scale", c.cfg_scale}};
}

inline nlohmann::json kinematic_json(const KinematicLossConfig& k) {
  return {{"rec", k.rec}, {"fk", k.fk}, {"vel", k.vel}, {"acc", k.acc}, {"jerk", k.jerk}, {"global", k.global}};
}

}  // namespace detail

inline void validate(const TrainConfig& c) {
  const auto need = [](bool ok, const std::string& what) {
    if (!ok) throw ConfigError("config: " + what);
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
  need(c.optim.lr >= 0 && c.optim.min_lr >= 0 && c.optim.clip >= 0, "optim.lr, min_lr and clip must be >= 0");
  need(c.optim.steps > 0 && c.optim.warmup_steps >= 0 && c.optim.warmup_steps <= c.optim.steps,
       "optim needs steps > 0 and 0 <= warmup_steps <= steps");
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
  need(f.optim.lr >= 0 && f.optim.min_lr >= 0 && f.optim.clip >= 0, "flow.optim.lr, min_lr and clip must be >= 0");
  need(f.optim.steps > 0 && f.optim.warmup_steps >= 0 && f.optim.warmup_steps <= f.optim.steps,
       "flow.optim needs steps > 0 and 0 <= warmup_steps <= steps");
  need(f.batch_size > 0 && f.max_length >= 4, "flow.batch_size must be positive and flow.max_length >= 4");
  need(f.eval_every >= 0 && f.eval_batches > 0, "flow.eval_every must be >= 0 and eval_batches positive");
  need(f.sample_steps > 0 && f.cfg_scale >= 0, "flow.sample_steps must be positive and cfg_scale >= 0");
  need(f.solver == "euler" || f.solver == "heun" || f.solver == "midpoint" || f.solver == "rk4",
       "flow.solver must be euler, heun, midpoint or rk4");
}

inline TrainConfig parse_config(const nlohmann::json& j) {
  using detail::read_key;
  TrainConfig c;
  detail::reject_unknown(j, "", {"representation", "seed", "model", "loss", "optim", "data", "log", "distill", "flow"});
  if (j.contains("representation")) {
    std::string r;
    read_key(j, "", "representation", r);
    if (r == "hybrid") c.representation = RepresentationKind::Hybrid;
    else if (r == "latent") c.representation = RepresentationKind::Latent;
    else if (r == "token") c.representation = RepresentationKind::Token;
    else throw ConfigError("config: representation '" + r + "' (expected hybrid, latent or token)");
  }
  read_key(j, "", "seed", c.seed);
  if (j.contains("model")) {
    const auto& m = j.at("model");
    detail::reject_unknown(m, "model", {"d_model", "layers", "heads", "mlp_hidden", "dropout", "max_latent_len",
                                        "token_dim", "latent_dim", "codebook_size", "scales"});
    read_key(m, "model", "d_model", c.model.d_model);
    read_key(m, "model", "layers", c.model.layers);
    read_key(m, "model", "heads", c.model.heads);
    read_key(m, "model", "mlp_hidden", c.model.mlp_hidden);
    read_key(m, "model", "dropout", c.model.dropout);
    read_key(m, "model", "max_latent_len", c.model.max_latent_len);
    read_key(m, "model", "token_dim", c.model.token_dim);
    read_key(m, "model", "latent_dim", c.model.latent_dim);
    read_key(m, "model", "codebook_size", c.model.codebook_size);
    read_key(m, "model", "scales", c.model.scales);
  }
  if (j.contains("loss")) {
    const auto& l = j.at("loss");
    detail::reject_unknown(l, "loss", {"commit", "kl", "distill", "stage1", "stage2"});
    read_key(l, "loss", "commit", c.loss.commit);
    read_key(l, "loss", "kl", c.loss.kl);
    read_key(l, "loss", "distill", c.loss.distill);
    if (l.contains("stage1")) detail::read_kinematic(l.at("stage1"), "loss.stage1", c.loss.stage1);
    if (l.contains("stage2")) detail::read_kinematic(l.at("stage2"), "loss.stage2", c.loss.stage2);
  }
  if (j.contains("optim")) detail::read_optim(j.at("optim"), "optim", c.optim);
  if (j.contains("data")) {
    const auto& d = j.at("data");
    detail::reject_unknown(d, "data", {"batch_size", "max_length", "bucket_width", "feat_bias", "max_clips"});
    read_key(d, "data", "batch_size", c.data.batch_size);
    read_key(d, "data", "max_length", c.data.max_length);
    read_key(d, "data", "bucket_width", c.data.bucket_width);
    read_key(d, "data", "feat_bias", c.data.feat_bias);
    read_key(d, "data", "max_clips", c.data.max_clips);
  }
  if (j.contains("log")) {
    const auto& g = j.at("log");
    detail::reject_unknown(g, "log", {"every", "checkpoint_every"});
    read_key(g, "log", "every", c.log.every);
    read_key(g, "log", "checkpoint_every", c.log.checkpoint_every);
  }
  if (j.contains("distill")) {
    const auto& d = j.at("distill");
    detail::reject_unknown(d, "distill", {"warmup_steps", "hold_steps", "decay_steps", "local_views", "crop_min",
                                          "crop_max", "warp_min", "warp_max", "noise_std", "mask_fraction",
                                          "prototypes", "head_hidden", "head_bottleneck", "teacher_temp",
                                          "student_temp", "center_momentum", "teacher_momentum"});
    auto& o = c.distill;
    read_key(d, "distill", "warmup_steps", o.warmup_steps);
    read_key(d, "distill", "hold_steps", o.hold_steps);
    read_key(d, "distill", "decay_steps", o.decay_steps);
    read_key(d, "distill", "local_views", o.local_views);
    read_key(d, "distill", "crop_min", o.crop_min);
    read_key(d, "distill", "crop_max", o.crop_max);
    read_key(d, "distill", "warp_min", o.warp_min);
    read_key(d, "distill", "warp_max", o.warp_max);
    read_key(d, "distill", "noise_std", o.noise_std);
    read_key(d, "distill", "mask_fraction", o.mask_fraction);
    read_key(d, "distill", "prototypes", o.prototypes);
    read_key(d, "distill", "head_hidden", o.head_hidden);
    read_key(d, "distill", "head_bottleneck", o.head_bottleneck);
    read_key(d, "distill", "teacher_temp", o.teacher_temp);
    read_key(d, "distill", "student_temp", o.student_temp);
    read_key(d, "distill", "center_momentum", o.center_momentum);
    read_key(d, "distill", "teacher_momentum", o.teacher_momentum);
  }
  if (j.contains("flow")) detail::read_flow(j.at("flow"), c.flow);
  validate(c);
  return c;
}

inline TrainConfig parse_config_text(const std::string& text, const std::string& source = "<text>") {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::parse_error& e) {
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
inline nlohmann::json to_json(const TrainConfig& c) {
  return {
      {"representation", to_string(c.representation)},
      {"seed", c.seed},
      {"model",
       {{"d_model", c.model.d_model}, {"layers", c.model.layers}, {"heads", c.model.heads},
        {"mlp_hidden", c.model.mlp_hidden}, {"dropout", c.model.dropout}, {"max_latent_len", c.model.max_latent_len},
        {"token_dim", c.model.token_dim}, {"latent_dim", c.model.latent_dim},
        {"codebook_size", c.model.codebook_size}, {"scales", c.model.scales}}},
      {"loss",
       {{"commit", c.loss.commit}, {"kl", c.loss.kl}, {"distill", c.loss.distill},
        {"stage1", detail::kinematic_json(c.loss.stage1)}, {"stage2", detail::kinematic_json(c.loss.stage2)}}},
      {"optim", detail::optim_json(c.optim)},
      {"data",
       {{"batch_size", c.data.batch_size}, {"max_length", c.data.max_length}, {"bucket_width", c.data.bucket_width},
        {"feat_bias", c.data.feat_bias}, {"max_clips", c.data.max_clips}}},
      {"log", {{"every", c.log.every}, {"checkpoint_every", c.log.checkpoint_every}}},
      {"distill",
       {{"warmup_steps", c.distill.warmup_steps}, {"hold_steps", c.distill.hold_steps},
        {"decay_steps", c.distill.decay_steps}, {"local_views", c.distill.local_views},
        {"crop_min", c.distill.crop_min}, {"crop_max", c.distill.crop_max}, {"warp_min", c.distill.warp_min},
        {"warp_max", c.distill.warp_max}, {"noise_std", c.distill.noise_std},
        {"mask_fraction", c.distill.mask_fraction}, {"prototypes", c.distill.prototypes},
        {"head_hidden", c.distill.head_hidden}, {"head_bottleneck", c.distill.head_bottleneck},
        {"teacher_temp", c.distill.teacher_temp}, {"student_temp", c.distill.student_temp},
        {"center_momentum", c.distill.center_momentum}, {"teacher_momentum", c.distill.teacher_momentum}}},
      {"flow", detail::flow_json(c.flow)},
  };
}

}  // namespace fcm::train
