// Real Bandai-Namco clips for the training tests: the named dataset-1 clips imported once per test file, the
// HumanML3D statistics as the normaliser, and a Batcher config from a TrainConfig.
#pragma once

#include "fcm/data/bandai.hpp"
#include "fcm/train/trainer.hpp"
#include "paths.hpp"

#include <filesystem>
#include <memory>
#include <string>
#include <vector>

namespace fcm::test {

struct RealClips {
  motion::Normalizer norm;
  std::unique_ptr<data::BandaiDataset> dataset;
};

inline RealClips load_real_clips(const std::vector<std::string>& names) {
  const std::filesystem::path dir = data_dir() / "bandai" / "dataset-1" / "data";
  std::vector<data::BandaiClip> clips;
  for (const std::string& c : names) clips.push_back(data::parse_bandai_name(dir / (c + ".bvh")));
  const std::filesystem::path h = data_dir() / "humanml3d";
  RealClips r{motion::Normalizer::load(h / "Mean.npy", h / "Std.npy").with_feature_bias(5.0), nullptr};
  r.dataset = std::make_unique<data::BandaiDataset>(clips, train::bandai_clip_features);
  return r;
}

inline data::BatchConfig batch_config(const train::TrainConfig& c) {
  data::BatchConfig b;
  b.batch_size = c.data.batch_size;
  b.crop.max_length = c.data.max_length;
  b.seed = c.seed;
  return b;
}

}  // namespace fcm::test
