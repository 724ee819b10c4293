// The Bandai-Namco-Research-Motiondataset corpora (dataset-1: 17 contents x 15 styles, mostly one take;
// dataset-2: 10 contents x 7 styles, many takes): clip names, a deterministic train/test split, and a
// dataset that pairs processed features with generated captions for the Batcher (humanml3d.hpp).
//
// File names are `<dataset>_<content>_<style>_<take>.<ext>`, e.g. dataset-2_walk-turn-left_normal_001.bvh;
// labels use '-' inside and '_' between fields. Captions come from captions.hpp; features from any
// callable path -> [T, D] matrix (the BVH pipeline, usually through a FeatureCache).
//
// The split (bandai_split), per (dataset, content) group of clips:
//   1. a clip whose take is a multiple of test_take_every (8) is test: in dataset-2 every 8th take of each
//      content x style (the shared subset, takes 001-008, tests take 008 = 1/8 of it), all styles included;
//   2. a group that rule 1 leaves without a test clip (all of dataset-1, where most content x style pairs
//      have a single take 001) gives exactly one clip to test: among those with the highest take, the one
//      at position fnv1a("<dataset>_<content>") mod count in style order, so held-out styles vary across
//      contents (e.g. walk: one style's take 002, its take 001 stays in train; bow: one style unseen);
//   3. a group never goes to test whole: if rule 1 took every clip, the smallest (take, style) goes back;
//   4. a group of one clip (dataset-1: kick, respond, dance-short; dance-long has no BVH) is train only,
//      since no split can put one clip in both sets.
// So every content with two or more clips is in train and in test. The split depends only on the set of
// clip names (not on their order), and adding takes to a group can change only that group's rule-2 pick.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/data/captions.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"

#include <range/v3/range/conversion.hpp>
#include <range/v3/view/cache1.hpp>
#include <range/v3/view/filter.hpp>
#include <range/v3/view/transform.hpp>

#include <algorithm>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <map>
#include <set>
#include <string>
#include <string_view>
#include <tuple>
#include <vector>

namespace fcm::inline FCM_ABI::data {

struct BandaiClip {
  std::filesystem::path path;
  std::string stem;     // "dataset-2_walk-turn-left_normal_001"
  std::string dataset;  // "dataset-2"
  std::string content;  // "walk-turn-left"
  std::string style;    // "normal"
  int take = 0;         // 1
};

namespace detail {

inline bool is_label(std::string_view s) {
  if (s.empty() || s.front() == '-' || s.back() == '-') return false;
  return std::all_of(s.begin(), s.end(), [](char c) { return (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '-'; });
}

[[noreturn]] inline void bandai_name_error(const std::filesystem::path& file, const std::string& why) {
  throw FormatError("Bandai clip name '" + file.filename().string() + "': " + why +
                              " (expected <dataset>_<content>_<style>_<take>, e.g. dataset-2_walk-turn-left_normal_001.bvh)");
}

}  // namespace detail

// Throws FormatError naming the file and the expected form.
inline BandaiClip parse_bandai_name(const std::filesystem::path& file) {
  BandaiClip c;
  c.path = file;
  c.stem = file.stem().string();
  const auto parts = detail::split_on(c.stem, '_');
  if (parts.size() != 4) detail::bandai_name_error(file, "has " + std::to_string(parts.size()) + " '_'-separated fields, expected 4");
  const std::string_view ds = parts[0], take = parts[3];
  if (ds.substr(0, 8) != "dataset-" || ds.size() == 8 ||
      !std::all_of(ds.begin() + 8, ds.end(), [](char ch) { return ch >= '0' && ch <= '9'; }))
    detail::bandai_name_error(file, "dataset field '" + std::string(ds) + "' is not dataset-<number>");
  if (!detail::is_label(parts[1])) detail::bandai_name_error(file, "content label '" + std::string(parts[1]) + "' is not lower-case words joined by '-'");
  if (!detail::is_label(parts[2])) detail::bandai_name_error(file, "style label '" + std::string(parts[2]) + "' is not lower-case words joined by '-'");
  if (take.empty() || take.size() > 6 || !std::all_of(take.begin(), take.end(), [](char ch) { return ch >= '0' && ch <= '9'; }))
    detail::bandai_name_error(file, "take '" + std::string(take) + "' is not a number");
  c.dataset = std::string(ds);
  c.content = std::string(parts[1]);
  c.style = std::string(parts[2]);
  c.take = std::stoi(std::string(take));
  if (c.take < 1) detail::bandai_name_error(file, "take must be >= 1");
  return c;
}

// The clips of one data directory (files ending in `ext`), sorted by name.
inline std::vector<BandaiClip> list_bandai_clips(const std::filesystem::path& data_dir, const std::string& ext = ".bvh") {
  namespace rv = ranges::views;
  if (!std::filesystem::is_directory(data_dir)) throw IoError("Bandai: data directory '" + data_dir.string() + "' does not exist");
  std::vector<std::filesystem::path> files;
  for (const auto& e : std::filesystem::directory_iterator(data_dir)) files.push_back(e.path());
  std::sort(files.begin(), files.end());
  return files | rv::filter([&](const std::filesystem::path& p) { return p.extension() == ext && std::filesystem::is_regular_file(p); }) |
         rv::transform([](const std::filesystem::path& p) { return parse_bandai_name(p); }) | ranges::to<std::vector<BandaiClip>>();
}

// Every clip under a Bandai root laid out as root/dataset-N/data/ (the layout of scripts/fetch-data.sh).
inline std::vector<BandaiClip> list_bandai_corpus(const std::filesystem::path& root, const std::string& ext = ".bvh") {
  if (!std::filesystem::is_directory(root)) throw IoError("Bandai: root directory '" + root.string() + "' does not exist");
  std::vector<std::filesystem::path> dirs;
  for (const auto& e : std::filesystem::directory_iterator(root))
    if (e.is_directory() && e.path().filename().string().rfind("dataset-", 0) == 0 && std::filesystem::is_directory(e.path() / "data"))
      dirs.push_back(e.path() / "data");
  if (dirs.empty()) throw IoError("Bandai: no dataset-*/data directory under '" + root.string() + "'");
  std::sort(dirs.begin(), dirs.end());
  std::vector<BandaiClip> all;
  for (const auto& d : dirs) {
    auto clips = list_bandai_clips(d, ext);
    all.insert(all.end(), clips.begin(), clips.end());
  }
  return all;
}

enum class Split { train, test };

struct BandaiSplitConfig {
  int test_take_every = 8;
};

// The split of each clip, in the order given (rules in the module comment).
inline std::vector<Split> bandai_split(const std::vector<BandaiClip>& clips, const BandaiSplitConfig& cfg = {}) {
  if (cfg.test_take_every < 1) throw ConfigError("bandai_split: test_take_every must be >= 1");
  std::vector<Split> out(clips.size(), Split::train);
  std::map<std::string, std::vector<size_t>> groups;
  std::set<std::string> stems;
  for (size_t i = 0; i < clips.size(); ++i) {
    if (!stems.insert(clips[i].stem).second) throw ConfigError("bandai_split: clip '" + clips[i].stem + "' is listed twice");
    groups[clips[i].dataset + "_" + clips[i].content].push_back(i);
  }
  for (auto& [key, members] : groups) {
    if (members.size() < 2) continue;
    // A fixed order independent of the input order: (take, style).
    std::sort(members.begin(), members.end(), [&](size_t a, size_t b) {
      return std::tie(clips[a].take, clips[a].style) < std::tie(clips[b].take, clips[b].style);
    });
    size_t n_test = 0;
    for (size_t i : members)
      if (clips[i].take % cfg.test_take_every == 0) {
        out[i] = Split::test;
        ++n_test;
      }
    if (n_test == members.size()) out[members.front()] = Split::train;
    if (n_test == 0) {
      const int top = clips[members.back()].take;
      std::vector<size_t> candidates;
      for (size_t i : members)
        if (clips[i].take == top) candidates.push_back(i);
      out[candidates[static_cast<size_t>(fnv1a(key) % candidates.size())]] = Split::test;
    }
  }
  return out;
}

inline std::vector<BandaiClip> bandai_subset(const std::vector<BandaiClip>& clips, Split which, const BandaiSplitConfig& cfg = {}) {
  const std::vector<Split> s = bandai_split(clips, cfg);
  std::vector<BandaiClip> out;
  for (size_t i = 0; i < clips.size(); ++i)
    if (s[i] == which) out.push_back(clips[i]);
  return out;
}

struct BandaiDatasetConfig {
  std::uint64_t caption_seed = 0;
  std::uint64_t caption_variants = 16;  // each draw picks one of this many captions of the clip
  Index min_length = 1;                 // clips whose features have fewer frames are dropped
};

// Clips with their features (computed once, eagerly) and generated captions; a Batcher source.
class BandaiDataset {
 public:
  using Features = std::function<Matrix<float>(const std::filesystem::path&)>;

  BandaiDataset(const std::vector<BandaiClip>& clips, const Features& features, BandaiDatasetConfig cfg = {})
      : cfg_(cfg), captions_(cfg.caption_seed) {
    namespace rv = ranges::views;
    if (!features) throw ConfigError("BandaiDataset: no feature function");
    if (cfg_.caption_variants < 1) throw ConfigError("BandaiDataset: caption_variants must be >= 1");
    for (const BandaiClip& c : clips) {
      if (!find_content_phrasing(c.content)) throw ConfigError("BandaiDataset: clip '" + c.stem + "': no phrasing for content '" + c.content + "'");
      if (!find_style_phrasing(c.style)) throw ConfigError("BandaiDataset: clip '" + c.stem + "': no phrasing for style '" + c.style + "'");
    }
    // cache1: filter reads each element twice, and the transform must run the processing once.
    auto loaded = clips | rv::transform([&](const BandaiClip& c) { return Item{c, features(c.path)}; }) | rv::cache1 |
                  rv::filter([&](const Item& it) { return it.frames.rows() >= cfg_.min_length; }) | ranges::to<std::vector<Item>>();
    for (Item& it : loaded) {
      if (dim_ < 0) dim_ = it.frames.cols();
      if (it.frames.cols() != dim_)
        throw ShapeError("BandaiDataset: features of '" + it.clip.stem + "' have " + std::to_string(it.frames.cols()) + " columns, expected " +
                         std::to_string(dim_));
    }
    dropped_ = clips.size() - loaded.size();
    items_ = std::move(loaded);
    if (dim_ < 0) dim_ = 0;
  }

  size_t size() const { return items_.size(); }
  Index dim() const { return dim_; }
  const BandaiClip& clip(size_t i) const { return items_.at(i).clip; }
  const std::string& id(size_t i) const { return clip(i).stem; }
  Index length(size_t i) const { return items_.at(i).frames.rows(); }
  Matrix<float> motion(size_t i) const { return items_.at(i).frames; }
  size_t dropped() const { return dropped_; }

  Caption caption(size_t i, std::uint64_t variant) const {
    const BandaiClip& c = clip(i);
    return Caption{captions_(c.stem, c.content, c.style, variant), {}};
  }
  Caption pick_caption(size_t i, Rng& rng) const { return caption(i, rng.below(cfg_.caption_variants)); }

 private:
  struct Item {
    BandaiClip clip;
    Matrix<float> frames;
  };
  BandaiDatasetConfig cfg_;
  CaptionGenerator captions_;
  std::vector<Item> items_;
  Index dim_ = -1;
  size_t dropped_ = 0;
};

}  // namespace fcm::data
