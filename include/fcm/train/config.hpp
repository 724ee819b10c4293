// The configuration of representation training (stages 1 and 2, paper §3.5 and appendix E.1-E.2) as a JSON
// file. Every key is optional (the defaults are the paper's where it gives them); an unknown key anywhere is
// an error naming it with its full path ("model.d_modle"), so a typo never silently trains the default.
//
// {
//   "representation": "hybrid" | "latent" | "token",       Table 3's rows (hybrid = the paper's model)
//   "seed": 0,
//   "model": { "d_model", "layers", "heads", "mlp_hidden", "dropout", "max_latent_len",
//              "token_dim", "latent_dim", "codebook_size", "scales": [8,4,2,1] },
//   "loss":  { "commit": 0.01, "kl": 1e-4, "distill": 0,
//              "stage1": { "rec", "fk", "vel", "acc", "jerk", "global" },   default KinematicLossConfig::stage1()
//              "stage2": { ... } },                                         default KinematicLossConfig::stage2()
//   "optim": { "lr", "min_lr", "weight_decay", "beta1", "beta2", "eps", "warmup_steps", "steps", "clip" },
//   "data":  { "batch_size", "max_length", "bucket_width", "feat_bias", "max_clips" },
//   "log":   { "every", "checkpoint_every" }
// }
//
// "distill" (the multi-view distillation weight lambda_dis) is accepted but must be 0: the trainer does not
// run the distillation branch yet (fcm/repr/distill.hpp exists; wiring its teacher/student views into the
// step is future work), and a non-zero weight is refused rather than ignored.
#pragma once

#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/repr/kinematic_loss.hpp"

#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <fstream>
#include <set>
#include <stdexcept>
#include <string>
#include <vector>

namespace fcm::train {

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
  double distill = 0.0;   // must be 0 for now (module comment)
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

struct TrainConfig {
  RepresentationKind representation = RepresentationKind::Hybrid;
  std::uint64_t seed = 0;
  ModelConfig model;
  LossConfig loss;
  OptimConfig optim;
  DataConfig data;
  LogConfig log;
};

namespace detail {

inline void reject_unknown(const nlohmann::json& j, const std::string& path, const std::set<std::string>& known) {
  if (!j.is_object()) throw std::invalid_argument("config: '" + (path.empty() ? std::string("<root>") : path) + "' must be an object");
  for (auto it = j.begin(); it != j.end(); ++it)
    if (!known.count(it.key()))
      throw std::invalid_argument("config: unknown key '" + path + (path.empty() ? "" : ".") + it.key() + "'");
}

template <class V>
void read_key(const nlohmann::json& j, const std::string& path, const char* key, V& out) {
  if (!j.contains(key)) return;
  try {
    out = j.at(key).get<V>();
  } catch (const nlohmann::json::exception&) {
    throw std::invalid_argument("config: '" + path + (path.empty() ? "" : ".") + key + "' has the wrong type (" +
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

inline nlohmann::json kinematic_json(const KinematicLossConfig& k) {
  return {{"rec", k.rec}, {"fk", k.fk}, {"vel", k.vel}, {"acc", k.acc}, {"jerk", k.jerk}, {"global", k.global}};
}

}  // namespace detail

inline void validate(const TrainConfig& c) {
  const auto need = [](bool ok, const std::string& what) {
    if (!ok) throw std::invalid_argument("config: " + what);
  };
  need(c.model.d_model > 0 && c.model.layers > 0 && c.model.heads > 0 && c.model.mlp_hidden > 0,
       "model.d_model, layers, heads and mlp_hidden must be positive");
  need(c.model.d_model % c.model.heads == 0, "model.d_model must be a multiple of model.heads");
  need(c.model.dropout >= 0 && c.model.dropout < 1, "model.dropout must be in [0, 1)");
  need(c.model.token_dim > 0 && c.model.latent_dim > 0, "model.token_dim and latent_dim must be positive");
  need(c.model.codebook_size > 0 && !c.model.scales.empty(), "model.codebook_size must be positive and scales non-empty");
  need(c.loss.commit >= 0 && c.loss.kl >= 0, "loss.commit and loss.kl must be >= 0");
  need(c.loss.distill == 0.0, "loss.distill must be 0: distillation is not wired into the trainer yet");
  need(c.optim.lr >= 0 && c.optim.min_lr >= 0 && c.optim.clip >= 0, "optim.lr, min_lr and clip must be >= 0");
  need(c.optim.steps > 0 && c.optim.warmup_steps >= 0 && c.optim.warmup_steps <= c.optim.steps,
       "optim needs steps > 0 and 0 <= warmup_steps <= steps");
  need(c.data.batch_size > 0 && c.data.max_length >= 4, "data.batch_size must be positive and data.max_length >= 4");
  need(c.data.feat_bias > 0 && c.data.bucket_width >= 0 && c.data.max_clips >= 0,
       "data.feat_bias must be > 0, bucket_width and max_clips >= 0");
  need(c.log.every > 0 && c.log.checkpoint_every >= 0, "log.every must be positive and checkpoint_every >= 0");
}

inline TrainConfig parse_config(const nlohmann::json& j) {
  using detail::read_key;
  TrainConfig c;
  detail::reject_unknown(j, "", {"representation", "seed", "model", "loss", "optim", "data", "log"});
  if (j.contains("representation")) {
    std::string r;
    read_key(j, "", "representation", r);
    if (r == "hybrid") c.representation = RepresentationKind::Hybrid;
    else if (r == "latent") c.representation = RepresentationKind::Latent;
    else if (r == "token") c.representation = RepresentationKind::Token;
    else throw std::invalid_argument("config: representation '" + r + "' (expected hybrid, latent or token)");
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
  if (j.contains("optim")) {
    const auto& o = j.at("optim");
    detail::reject_unknown(o, "optim", {"lr", "min_lr", "weight_decay", "beta1", "beta2", "eps", "warmup_steps", "steps", "clip"});
    read_key(o, "optim", "lr", c.optim.lr);
    read_key(o, "optim", "min_lr", c.optim.min_lr);
    read_key(o, "optim", "weight_decay", c.optim.weight_decay);
    read_key(o, "optim", "beta1", c.optim.beta1);
    read_key(o, "optim", "beta2", c.optim.beta2);
    read_key(o, "optim", "eps", c.optim.eps);
    read_key(o, "optim", "warmup_steps", c.optim.warmup_steps);
    read_key(o, "optim", "steps", c.optim.steps);
    read_key(o, "optim", "clip", c.optim.clip);
  }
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
  validate(c);
  return c;
}

inline TrainConfig parse_config_text(const std::string& text, const std::string& source = "<text>") {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::parse_error& e) {
    throw std::invalid_argument("config " + source + ": not valid JSON: " + e.what());
  }
  try {
    return parse_config(j);
  } catch (const std::invalid_argument& e) {
    std::string what = e.what();
    if (what.rfind("config: ", 0) == 0) what.erase(0, 8);
    throw std::invalid_argument(source + ": " + what);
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
      {"optim",
       {{"lr", c.optim.lr}, {"min_lr", c.optim.min_lr}, {"weight_decay", c.optim.weight_decay},
        {"beta1", c.optim.beta1}, {"beta2", c.optim.beta2}, {"eps", c.optim.eps},
        {"warmup_steps", c.optim.warmup_steps}, {"steps", c.optim.steps}, {"clip", c.optim.clip}}},
      {"data",
       {{"batch_size", c.data.batch_size}, {"max_length", c.data.max_length}, {"bucket_width", c.data.bucket_width},
        {"feat_bias", c.data.feat_bias}, {"max_clips", c.data.max_clips}}},
      {"log", {{"every", c.log.every}, {"checkpoint_every", c.log.checkpoint_every}}},
  };
}

}  // namespace fcm::train
