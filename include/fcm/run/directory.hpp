// The layout of a run directory, what `flowcomotion train` writes and fcm/model.hpp reads:
//   config.json          the configuration stages 1 and 2 trained with (stage 1 writes it)
//   Mean.npy, Std.npy    the feature statistics (before the configuration's feature bias)
//   stage1/, stage2/     model.safetensors: the autoencoder after stage 1 / after stage 2's decoder tuning
//   stage3/              config.json (the configuration stage 3 trained with), vocabulary.json, model.safetensors
//   SHA256SUMS           in the run directory and in each stage's: the checksums of its files (io/checksums.hpp)
// The file names are spelled here only; the messages of a missing file name the directory and the file.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/io/checksums.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/run/config.hpp"

#include <filesystem>
#include <string>
#include <system_error>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::run {

inline constexpr const char* kConfigFile = "config.json";
inline constexpr const char* kMeanFile = "Mean.npy";
inline constexpr const char* kStdFile = "Std.npy";
inline constexpr const char* kModelFile = "model.safetensors";
inline constexpr const char* kVocabularyFile = "vocabulary.json";

// A stage's directory or file relative to the run directory: "stage3", "stage3/config.json".
inline std::string stage_dir(int stage) { return "stage" + std::to_string(stage); }
inline std::string stage_file(int stage, const char* name) { return stage_dir(stage) + "/" + name; }

inline void require_directory(const std::filesystem::path& dir) {
  std::error_code ec;
  if (!std::filesystem::is_directory(dir, ec)) throw IoError("model directory '" + dir.string() + "': not a directory");
}

// dir / name must be a file; the message names both.
inline void require_file(const std::filesystem::path& dir, const std::string& name, const std::string& hint = "") {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(dir / name, ec))
    throw IoError("model directory '" + dir.string() + "': no " + name + (hint.empty() ? "" : " (" + hint + ")"));
}

// The stage whose autoencoder a trained run uses: 2 (the tuned decoder) when stage 2 ran, else 1.
inline int autoencoder_stage(const std::filesystem::path& dir) {
  std::error_code ec;
  return std::filesystem::is_regular_file(dir / stage_file(2, kModelFile), ec) ? 2 : 1;
}

// The feature normaliser every stage of the run saw: Mean.npy / Std.npy with the configuration's bias.
inline motion::Normalizer load_normalizer(const std::filesystem::path& dir, double feat_bias) {
  return motion::Normalizer::load(dir / kMeanFile, dir / kStdFile).with_feature_bias(feat_bias);
}

// Verifies the files a model is loaded from against the SHA256SUMS of their directories (fcm/io/checksums.hpp):
// the run's config.json, Mean.npy and Std.npy, the autoencoder stage's model.safetensors, stage 3's config.json,
// model.safetensors and (when present) vocabulary.json. A listed file that differs is a FormatError naming it.
// Not checked: a directory without SHA256SUMS (assembled by hand, or written before training wrote checksums),
// and a file its SHA256SUMS does not list (a config.json written by a user's own training loop beside the
// checkpoint TrainLoop committed), except the checkpoint's model.safetensors, which must be listed. Costs one read of those files (0.13 s for models/flowcomotion-small on this machine).
inline void verify_run_checksums(const std::filesystem::path& dir) {
  const std::string who = "model directory '" + dir.string() + "'";
  std::error_code ec;
  const auto interrupted = [&](int stage) {
    if (std::filesystem::exists(dir / stage_dir(stage) / kStagingDir, ec))
      throw FormatError(who + ": " + stage_file(stage, kStagingDir) + " is the checkpoint of an interrupted save: "
                        "`flowcomotion train --stage " + std::to_string(stage) + " --resume` completes or drops it");
  };
  verify_checksums(dir, {kConfigFile, kMeanFile, kStdFile}, who, UnlistedFiles::skip);
  const int ae = autoencoder_stage(dir);
  interrupted(ae);
  interrupted(3);
  verify_checksums(dir / stage_dir(ae), {kModelFile}, who);
  verify_checksums(dir / stage_dir(3), {kModelFile}, who);
  std::vector<std::string> s3 = {kConfigFile};
  if (std::filesystem::is_regular_file(dir / stage_file(3, kVocabularyFile), ec)) s3.push_back(kVocabularyFile);
  verify_checksums(dir / stage_dir(3), s3, who, UnlistedFiles::skip);
}

struct RunConfigs {
  TrainConfig recorded;  // config.json: the representation and its feature normalisation
  TrainConfig stage3;    // stage3/config.json: its "flow" section built the head
};

// Both configurations of a run whose stage 3 was trained.
inline RunConfigs load_configs(const std::filesystem::path& dir) {
  require_directory(dir);
  require_file(dir, kConfigFile, "not a run directory written by flowcomotion train");
  TrainConfig recorded = load_config(dir / kConfigFile);
  require_file(dir, stage_file(3, kConfigFile), "stage 3 has not been trained: flowcomotion train --stage 3");
  return {std::move(recorded), load_config(dir / stage_file(3, kConfigFile))};
}

}  // namespace fcm::run
