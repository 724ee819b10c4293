// Writes a HumanML3D-format folder (the layout humanml3d.hpp reads) from BVH clips with captions:
//   new_joint_vecs/<id>.npy   (T, 263) float32, the training path's features (clip_features.hpp: BVH -> 20 fps
//                             SMPL-22 joints -> HumanML3D's processing with the clip's first pose as skeleton)
//   new_joints/<id>.npy       (T, 22, 3) float32, recover_from_ric of those features (as HumanML3D saves them)
//   texts/<id>.txt            caption#word/POS ...#start#end, one line per caption; 0.0#0.0 = the whole clip;
//                             tokens from fcm::text::humanml3d_tokens (a rule tagger, not spaCy: pos_tagger.hpp)
//   Mean.npy, Std.npy         (263,) float32 over every frame of the train split's clips; the std post-processed
//                             like HumanML3D's cal_mean_variance (each feature group's std = the group's mean
//                             std, floored at 1e-3; PrepareConfig::group_std = false keeps per-dimension stds)
//   train.txt, val.txt, test.txt, all.txt   ids, sorted
// Every file goes through a temporary file and a rename (fcm/io/atomic_file.hpp); the bytes depend only on
// the input (the clips are processed in id order). Clips whose features are shorter than min_frames (40 =
// HumanML3DDataset's min_length), longer than max_frames (0: no limit) or without captions are not written;
// the report counts each reason, and counts the written clips that HumanML3DDataset's default filter
// (length < 200) will drop. Files of an earlier run in `out` that this run does not write are left alone.
//
// Two presets build the clip list:
//   bandai_prepare_clips    a Bandai-Namco root (dataset-N/data/*.bvh), the split of bandai.hpp (train/test;
//                           val.txt repeats the test clips, as the corpus has no validation takes), `variants`
//                           generated captions per clip (captions.hpp, duplicates removed)
//   generic_prepare_clips   a folder of BVH files and a captions JSON file (format below); the split is the
//                           entry's "split" or, without one, fnv1a(name) mod 20: 0 val, 1-3 test, else train
// Captions JSON: an object mapping the clip name (the BVH file's stem) to either a list of captions or an
// object {"captions": [...], "split": "train" | "val" | "test"}; a caption is a string (the whole clip) or
// {"text": "...", "start": s, "end": e} in seconds (both 0, or absent, for the whole clip). A name without a
// BVH file is an error; a BVH file without an entry is filtered ("no captions").
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/data/bandai.hpp"
#include "fcm/data/captions.hpp"
#include "fcm/data/clip_features.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/text/pos_tagger.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <map>
#include <set>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::data {

struct CaptionSpec {
  std::string text;
  double start = 0.0;  // seconds; 0 and 0: the whole clip
  double end = 0.0;
};

struct PrepareClip {
  std::string id;                   // output file stem; no '/', '\\', '#' or whitespace
  std::filesystem::path bvh;
  std::vector<CaptionSpec> captions;
  std::vector<std::string> splits;  // "train", "val", "test" (a clip may be listed in several)
};

struct PrepareConfig {
  Index min_frames = 40;   // clips with fewer feature frames are filtered
  Index max_frames = 0;    // > 0: clips with more are filtered
  bool group_std = true;   // HumanML3D's per-group std (module comment)
  // BVH -> features [T, 263]; empty: bvh_clip_features with the bandai joint map.
  std::function<Matrix<float>(const std::filesystem::path&)> features;
};

struct PrepareReport {
  size_t written = 0;
  size_t too_short = 0, too_long = 0, no_captions = 0;
  size_t over_loader_limit = 0;  // written, but >= 200 frames: HumanML3DDataset's default filter drops them
  std::map<std::string, size_t> split_sizes;
  std::vector<std::string> filtered;  // "<id>: <reason>", in id order
  size_t filtered_count() const { return too_short + too_long + no_captions; }
};

namespace prepare_detail {

inline void check_id(const std::string& id, const std::string& where) {
  if (id.empty() || id.find_first_of("/\\# \t\r\n") != std::string::npos)
    throw FormatError(where + ": clip id '" + id + "' must be non-empty without '/', '\\', '#' or whitespace");
}

// Seconds as Python's str(float) writes them for the usual values: "0.0", "1.5", "12.25".
inline std::string seconds_text(double v) {
  char buf[64];
  const auto r = std::to_chars(buf, buf + sizeof buf, v);
  std::string s(buf, r.ptr);
  if (s.find_first_of(".eEn") == std::string::npos) s += ".0";
  return s;
}

inline std::string caption_line(const CaptionSpec& c, const std::string& where) {
  std::string text(detail::trim(c.text));
  if (text.empty()) throw FormatError(where + ": the caption text is empty");
  if (text.find_first_of("#\r\n") != std::string::npos)
    throw FormatError(where + ": caption '" + text + "' contains '#' or a line break, which the texts/<id>.txt format cannot hold");
  if (!std::isfinite(c.start) || !std::isfinite(c.end) || c.start < 0 || c.end < 0)
    throw FormatError(where + ": start and end must be finite times >= 0 seconds");
  if (!(c.start == 0.0 && c.end == 0.0) && !(c.end > c.start))
    throw FormatError(where + ": end (" + seconds_text(c.end) + " s) must be after start (" + seconds_text(c.start) + " s)");
  std::string tokens;
  for (const auto& [w, pos] : text::humanml3d_tokens(text)) tokens += (tokens.empty() ? "" : " ") + w + "/" + pos;
  return text + "#" + tokens + "#" + seconds_text(c.start) + "#" + seconds_text(c.end);
}

inline std::string ids_text(const std::vector<std::string>& ids) {
  std::string s;
  for (const auto& id : ids) s += id + "\n";
  return s;
}

}  // namespace prepare_detail

// Writes the folder (module comment); throws naming the clip and file on bad input.
inline PrepareReport write_humanml3d_folder(std::vector<PrepareClip> clips, const std::filesystem::path& out, const PrepareConfig& cfg = {}) {
  namespace fs = std::filesystem;
  if (cfg.min_frames < 1 || cfg.max_frames < 0 || (cfg.max_frames > 0 && cfg.max_frames < cfg.min_frames))
    throw ConfigError("write_humanml3d_folder: need min_frames >= 1 and max_frames = 0 or >= min_frames");
  std::sort(clips.begin(), clips.end(), [](const PrepareClip& a, const PrepareClip& b) { return a.id < b.id; });
  static const std::set<std::string> known_splits = {"train", "val", "test"};
  for (size_t i = 0; i < clips.size(); ++i) {
    prepare_detail::check_id(clips[i].id, "clip '" + clips[i].bvh.string() + "'");
    if (i > 0 && clips[i].id == clips[i - 1].id)
      throw FormatError("clip id '" + clips[i].id + "' is given twice ('" + clips[i - 1].bvh.string() + "', '" + clips[i].bvh.string() + "')");
    for (const auto& s : clips[i].splits)
      if (!known_splits.count(s)) throw FormatError("clip '" + clips[i].id + "': split '" + s + "', expected train, val or test");
  }
  const auto features = cfg.features ? cfg.features : [](const fs::path& p) { return bvh_clip_features(p, motion::bandai_joint_map()); };

  for (const char* d : {"new_joint_vecs", "new_joints", "texts"}) fs::create_directories(out / d);
  PrepareReport rep;
  std::map<std::string, std::vector<std::string>> split_ids;
  std::vector<std::string> all_ids;
  FeatureStatistics stats(motion::kFeatureDim);
  for (const PrepareClip& c : clips) {
    if (c.captions.empty()) {
      ++rep.no_captions;
      rep.filtered.push_back(c.id + ": no captions");
      continue;
    }
    // Captions first: a bad caption fails before any work on the clip.
    std::string text;
    for (size_t k = 0; k < c.captions.size(); ++k)
      text += prepare_detail::caption_line(c.captions[k], "clip '" + c.id + "' caption " + std::to_string(k + 1)) + "\n";
    const Matrix<float> f = features(c.bvh);
    if (f.cols() != motion::kFeatureDim)
      throw ShapeError("clip '" + c.id + "' ('" + c.bvh.string() + "'): features have " + std::to_string(f.cols()) + " columns, expected 263");
    if (f.rows() < cfg.min_frames) {
      ++rep.too_short;
      rep.filtered.push_back(c.id + ": too short (" + std::to_string(f.rows()) + " < " + std::to_string(cfg.min_frames) + " frames)");
      continue;
    }
    if (cfg.max_frames > 0 && f.rows() > cfg.max_frames) {
      ++rep.too_long;
      rep.filtered.push_back(c.id + ": too long (" + std::to_string(f.rows()) + " > " + std::to_string(cfg.max_frames) + " frames)");
      continue;
    }
    const Matrix<float> joints = motion::recover_from_ric(f);
    save_npy(out / "new_joint_vecs" / (c.id + ".npy"), f, {f.rows(), motion::kFeatureDim});
    save_npy(out / "new_joints" / (c.id + ".npy"), joints, {joints.rows(), motion::kNumJoints, 3});
    write_file_atomically(out / "texts" / (c.id + ".txt"), text);
    if (f.rows() >= 200) ++rep.over_loader_limit;
    all_ids.push_back(c.id);
    for (const auto& s : c.splits) split_ids[s].push_back(c.id);
    if (std::find(c.splits.begin(), c.splits.end(), "train") != c.splits.end()) stats.add(f);
    ++rep.written;
  }
  if (stats.frames() <= 0) throw FormatError("write_humanml3d_folder: no clip of the train split was written, so Mean.npy / Std.npy cannot be computed");
  const RowVector<double> mean = stats.mean();
  RowVector<double> sd = stats.stddev();
  if (cfg.group_std) sd = humanml3d_group_std(sd);
  else
    for (Index d = 0; d < sd.cols(); ++d) sd(d) = std::max(sd(d), 1e-3);
  save_npy(out / "Mean.npy", mean.cast<float>(), {motion::kFeatureDim});
  save_npy(out / "Std.npy", sd.cast<float>(), {motion::kFeatureDim});
  for (const char* s : {"train", "val", "test"}) {
    write_file_atomically(out / (std::string(s) + ".txt"), prepare_detail::ids_text(split_ids[s]));
    rep.split_sizes[s] = split_ids[s].size();
  }
  write_file_atomically(out / "all.txt", prepare_detail::ids_text(all_ids));
  return rep;
}

// The Bandai preset: every clip of the root (at most max_clips, in name order, the split decided on the whole
// corpus), `variants` distinct generated captions each.
inline std::vector<PrepareClip> bandai_prepare_clips(const std::filesystem::path& root, std::uint64_t variants = 3, size_t max_clips = 0,
                                                     std::uint64_t caption_seed = 0) {
  if (variants < 1) throw ConfigError("bandai_prepare_clips: variants must be >= 1");
  const std::vector<BandaiClip> corpus = list_bandai_corpus(root);
  const std::vector<Split> split = bandai_split(corpus);
  const CaptionGenerator gen(caption_seed);
  std::vector<PrepareClip> out;
  for (size_t i = 0; i < corpus.size() && (max_clips == 0 || out.size() < max_clips); ++i) {
    const BandaiClip& c = corpus[i];
    PrepareClip p{c.stem, c.path, {}, split[i] == Split::test ? std::vector<std::string>{"test", "val"} : std::vector<std::string>{"train"}};
    std::set<std::string> seen;
    for (std::uint64_t v = 0; v < variants; ++v) {
      std::string t = gen(c.stem, c.content, c.style, v);
      if (seen.insert(t).second) p.captions.push_back({std::move(t), 0.0, 0.0});
    }
    out.push_back(std::move(p));
  }
  return out;
}

namespace prepare_detail {

inline std::string hash_split(std::string_view name) {
  const std::uint64_t h = fnv1a(name) % 20;
  return h == 0 ? "val" : h <= 3 ? "test" : "train";
}

inline double json_seconds(const nlohmann::json& v, const std::string& where, const char* field) {
  if (!v.is_number()) throw FormatError(where + ": field '" + field + "' must be a number of seconds, got " + v.dump());
  const double s = v.get<double>();
  if (!std::isfinite(s) || s < 0) throw FormatError(where + ": field '" + field + "' = " + v.dump() + ", expected a finite time >= 0 seconds");
  return s;
}

}  // namespace prepare_detail

// One clip's entry of a captions JSON file: its captions and the split it names ("" when it names none).
struct CaptionJsonEntry {
  std::vector<CaptionSpec> captions;
  std::string split;
};

// The captions JSON file of the generic preset (module comment) from its bytes; `file` names it in messages
// ("captions file 'x.json'"). Clip names are not checked against any folder here.
inline std::map<std::string, CaptionJsonEntry> parse_caption_json(std::string_view bytes, const std::string& file) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(bytes);
  } catch (const nlohmann::json::parse_error& e) {
    // The byte offset as a line and column.
    const size_t at = std::min(static_cast<size_t>(e.byte), bytes.size());
    const size_t line = 1 + static_cast<size_t>(std::count(bytes.begin(), bytes.begin() + static_cast<std::ptrdiff_t>(at > 0 ? at - 1 : 0), '\n'));
    throw FormatError(file + " line " + std::to_string(line) + ": not valid JSON (" + e.what() + ")");
  } catch (const nlohmann::json::exception& e) {  // out_of_range: a number beyond double's range
    throw FormatError(file + ": not valid JSON (" + e.what() + ")");
  }
  if (!j.is_object()) throw FormatError(file + ": expected an object mapping clip names to captions");
  std::map<std::string, CaptionJsonEntry> out;
  for (const auto& [name, entry] : j.items()) {
    const std::string where = file + ": clip '" + name + "'";
    const nlohmann::json* list = &entry;
    CaptionJsonEntry e;
    if (entry.is_object()) {
      for (const auto& [k, v] : entry.items())
        if (k != "captions" && k != "split") throw FormatError(where + ": unknown field '" + k + "' (expected 'captions' and 'split')");
      if (!entry.contains("captions")) throw FormatError(where + ": field 'captions' is missing");
      list = &entry["captions"];
      if (entry.contains("split")) {
        if (!entry["split"].is_string()) throw FormatError(where + ": field 'split' must be \"train\", \"val\" or \"test\"");
        e.split = entry["split"].get<std::string>();
        if (e.split != "train" && e.split != "val" && e.split != "test")
          throw FormatError(where + ": field 'split' is '" + e.split + "', expected train, val or test");
      }
    }
    if (!list->is_array()) throw FormatError(where + ": expected a list of captions (or an object with 'captions')");
    for (size_t k = 0; k < list->size(); ++k) {
      const nlohmann::json& c = (*list)[k];
      const std::string cw = where + " caption " + std::to_string(k + 1);
      CaptionSpec spec;
      if (c.is_string()) {
        spec.text = c.get<std::string>();
      } else if (c.is_object()) {
        for (const auto& [key, v] : c.items())
          if (key != "text" && key != "start" && key != "end") throw FormatError(cw + ": unknown field '" + key + "' (expected text, start, end)");
        if (!c.contains("text") || !c["text"].is_string()) throw FormatError(cw + ": field 'text' must be a string");
        spec.text = c["text"].get<std::string>();
        if (c.contains("start")) spec.start = prepare_detail::json_seconds(c["start"], cw, "start");
        if (c.contains("end")) spec.end = prepare_detail::json_seconds(c["end"], cw, "end");
      } else {
        throw FormatError(cw + ": expected a string or {\"text\", \"start\", \"end\"}, got " + c.dump());
      }
      e.captions.push_back(std::move(spec));
    }
    out.emplace(name, std::move(e));
  }
  return out;
}

// The generic preset (module comment). BVH files are source/*.bvh (not recursive), read with `map`
// through PrepareConfig::features by the caller.
inline std::vector<PrepareClip> generic_prepare_clips(const std::filesystem::path& source, const std::filesystem::path& captions_json,
                                                      size_t max_clips = 0) {
  namespace fs = std::filesystem;
  if (!fs::is_directory(source)) throw IoError("generic dataset: source directory '" + source.string() + "' does not exist");
  if (!fs::is_regular_file(captions_json)) throw IoError("generic dataset: captions file '" + captions_json.string() + "' does not exist");
  const std::string file = "captions file '" + captions_json.string() + "'";
  const std::map<std::string, CaptionJsonEntry> entries = parse_caption_json(read_file_bytes(captions_json), file);

  std::map<std::string, fs::path> bvhs;
  for (const auto& e : fs::directory_iterator(source))
    if (e.is_regular_file() && e.path().extension() == ".bvh") bvhs.emplace(e.path().stem().string(), e.path());
  for (const auto& [name, entry] : entries)
    if (!bvhs.count(name)) throw FormatError(file + ": clip '" + name + "' has no BVH file '" + (source / (name + ".bvh")).string() + "'");

  std::vector<PrepareClip> out;
  for (const auto& [name, path] : bvhs) {
    if (max_clips > 0 && out.size() >= max_clips) break;
    PrepareClip p{name, path, {}, {}};
    prepare_detail::check_id(name, file + ": BVH file '" + path.string() + "'");
    const auto it = entries.find(name);
    if (it == entries.end()) {
      p.splits = {prepare_detail::hash_split(name)};
      out.push_back(std::move(p));  // no captions: counted as filtered by the writer
      continue;
    }
    p.captions = it->second.captions;
    p.splits = {it->second.split.empty() ? prepare_detail::hash_split(name) : it->second.split};
    out.push_back(std::move(p));
  }
  return out;
}

// A HumanML3D-format root (what the training and evaluation commands accept besides a Bandai root): it holds
// new_joint_vecs/ or train.txt (both are needed to load it; with one of them the loader's error names the other).
inline bool is_humanml3d_root(const std::filesystem::path& root) {
  return std::filesystem::is_directory(root / "new_joint_vecs") || std::filesystem::is_regular_file(root / "train.txt");
}

// Before loading a split: every listed motion file that exists has shape [T, dim], else FormatError naming the
// file and the split file's line (HumanML3DDataset itself names the motion file only). Reads headers only.
inline void check_humanml3d_split_widths(const std::filesystem::path& root, std::string_view split, const HumanML3DConfig& cfg = {}) {
  const std::filesystem::path split_path = root / (std::string(split) + ".txt");
  if (!std::filesystem::is_regular_file(split_path))
    throw IoError("HumanML3DDataset: split file '" + split_path.string() + "' does not exist");
  for (const auto& [line, id] : read_split_file(split_path)) {
    const std::filesystem::path p = root / cfg.motion_dir / (id + ".npy");
    if (!std::filesystem::is_regular_file(p)) continue;  // the loader reports it, with the line
    const NpyHeader h = read_npy_header(p);
    if (h.shape.size() != 2 || h.shape[1] != cfg.dim)
      throw FormatError("id '" + id + "' (split file " + detail::line_where(split_path, line) + "): motion file '" + p.string() +
                        "' has shape " + fcm::detail::dims_string(h.shape) + ", expected [T, " + std::to_string(cfg.dim) + "]");
  }
}

}  // namespace fcm::data
