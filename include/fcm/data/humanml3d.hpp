// The HumanML3D dataset in its folder format, and the batcher shared by every motion-text dataset.
//
// Layout of a HumanML3D root (ml-anchors §2.6):
//   new_joint_vecs/<id>.npy   (T, 263) float features at 20 fps
//   texts/<id>.txt            one caption per line: caption#word/POS word/POS ...#start#end
//   train.txt, val.txt, test.txt, ...   ids, one per line
//   Mean.npy, Std.npy          (263,) statistics; normalisation is (x - Mean) / Std (fcm::motion::Normalizer)
//
// Loading follows momask-codes' data/t2m_dataset.py (Text2MotionDataset / Text2MotionDatasetEval):
//   * a file is kept when min_length <= T < max_length (40 and 200; KIT-ML uses 24);
//   * a caption line whose [start, end] (seconds) is 0.0#0.0 describes the whole clip; NaN reads as 0;
//   * any other line is its own entry, cut to frames [int(start*20), int(end*20)) (clamped to T, as a
//     Python slice is) and kept when its own length passes the same filter;
//   * the whole clip is an entry only if it has at least one whole-clip line.
// So the filter applies to each entry's length after cutting. Like the original, a file whose full length
// fails the filter is dropped with all its segments (HumanML3DConfig::filter_full_clip; the clips are
// 2-10 s, so this rarely matters). Where the original assigns a segment a random name ("B_000021"), a
// segment here is "<id>#<line>" (1-based line of its text file): deterministic and traceable.
//
// Differences from the original, on purpose: a malformed file raises fcm::FormatError naming the file
// and line (the original silently skips the whole motion with `except: pass`); blank lines in a text
// file are ignored (the original would skip the whole file); a duplicate id in a split file is an error.
// HumanML3DConfig::strict = false restores "skip and go on", recording each message in skipped().
//
// Crop and padding (getitem of the same file): each time a sample is drawn, its length is rounded down to
// a multiple of unit_length 4 ("single", p = 2/3) or to one unit less ("double", p = 1/3), then a window of
// that length starts at a uniform offset in [0, len - m_len]. With T < 200 this never exceeds 196 =
// max_motion_length; a longer source (other filters, other datasets) is cut to 196. The original pads every
// sample to 196 zero frames; the batcher here pads to the longest sample of the batch and says which rows
// are real with an fcm::Padding (BatchConfig::pad_to_max restores the fixed 196). The random streams are
// fcm::Rng's, so the draws follow the same distribution, not Python's exact numbers.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/motion/features.hpp"

#include <range/v3/range/conversion.hpp>
#include <range/v3/view/chunk.hpp>
#include <range/v3/view/filter.hpp>
#include <range/v3/view/transform.hpp>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <set>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::data {

inline constexpr Index kHumanML3DDim = 263;
static_assert(kHumanML3DDim == motion::kFeatureDim, "the folder format stores the motion representation");
inline constexpr double kHumanML3DFps = 20.0;

// One spaCy token as HumanML3D stores it: "walk/VERB".
struct Token {
  std::string word;
  std::string pos;
  std::string str() const { return word + "/" + pos; }
  bool operator==(const Token&) const = default;
};

struct Caption {
  std::string text;
  std::vector<Token> tokens;  // empty where no tagging exists (generated captions)
};

// One parsed line of a texts/<id>.txt file.
struct CaptionLine {
  Caption caption;
  double start = 0.0;  // seconds; 0 and 0 = the whole clip
  double end = 0.0;
  bool whole_clip() const { return start == 0.0 && end == 0.0; }
};

namespace detail {

inline std::string_view trim(std::string_view s) {
  const auto ws = [](char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\n' || c == '\f' || c == '\v'; };
  while (!s.empty() && ws(s.front())) s.remove_prefix(1);
  while (!s.empty() && ws(s.back())) s.remove_suffix(1);
  return s;
}

// Lines of a text file without their terminators (\n or \r\n); a UTF-8 byte order mark is dropped.
inline std::vector<std::string_view> split_lines(std::string_view text) {
  if (text.substr(0, 3) == "\xEF\xBB\xBF") text.remove_prefix(3);
  std::vector<std::string_view> lines;
  while (!text.empty()) {
    const size_t nl = text.find('\n');
    std::string_view line = text.substr(0, nl);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    lines.push_back(line);
    if (nl == std::string_view::npos) break;
    text.remove_prefix(nl + 1);
  }
  return lines;
}

inline std::vector<std::string_view> split_on(std::string_view s, char sep) {
  std::vector<std::string_view> out;
  for (;;) {
    const size_t p = s.find(sep);
    out.push_back(s.substr(0, p));
    if (p == std::string_view::npos) return out;
    s.remove_prefix(p + 1);
  }
}

// Python's float() for the time fields, with NaN read as 0 like the original loader.
inline double parse_seconds(std::string_view field, const std::string& where, const char* name) {
  std::string_view s = trim(field);
  if (!s.empty() && s.front() == '+') s.remove_prefix(1);
  double v = 0.0;
  const auto [ptr, ec] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (s.empty() || ec != std::errc() || ptr != s.data() + s.size())
    throw FormatError(where + ": field '" + name + "' is '" + std::string(field) + "', expected a number of seconds");
  if (std::isnan(v)) return 0.0;
  if (!std::isfinite(v) || v < 0.0)
    throw FormatError(where + ": field '" + name + "' is " + std::string(field) + ", expected a finite time >= 0 seconds");
  return v;
}

inline std::string line_where(const std::filesystem::path& file, size_t line) {
  return "'" + file.string() + "' line " + std::to_string(line);
}

}  // namespace detail

// "w1/POS1 w2/POS2 ..." -> tokens; each must be exactly one non-empty word and one non-empty tag.
inline std::vector<Token> parse_tokens(std::string_view field, const std::string& where) {
  std::vector<Token> out;
  for (std::string_view piece : detail::split_on(detail::trim(field), ' ')) {
    if (piece.empty()) continue;  // runs of spaces
    const size_t slash = piece.find('/');
    if (slash == std::string_view::npos || slash == 0 || slash + 1 == piece.size() || piece.find('/', slash + 1) != std::string_view::npos)
      throw FormatError(where + ": token '" + std::string(piece) + "' is not of the form word/POS");
    out.push_back({std::string(piece.substr(0, slash)), std::string(piece.substr(slash + 1))});
  }
  return out;
}

// One line `caption#tokens#start#end`; `where` names file and line in messages.
inline CaptionLine parse_caption_line(std::string_view line, const std::string& where) {
  const auto fields = detail::split_on(line, '#');
  if (fields.size() != 4)
    throw FormatError(where + ": expected 4 fields 'caption#word/POS ...#start#end' separated by '#', got " + std::to_string(fields.size()));
  CaptionLine out;
  out.caption.text = std::string(detail::trim(fields[0]));
  if (out.caption.text.empty()) throw FormatError(where + ": the caption (field 1) is empty");
  out.caption.tokens = parse_tokens(fields[1], where);
  out.start = detail::parse_seconds(fields[2], where, "start");
  out.end = detail::parse_seconds(fields[3], where, "end");
  return out;
}

// Every non-blank line of a text file with its 1-based line number. A file without captions is an error.
// parse_caption_text: the same from the file's text; `path` names it in messages.
inline std::vector<std::pair<size_t, CaptionLine>> parse_caption_text(std::string_view text, const std::filesystem::path& path) {
  std::vector<std::pair<size_t, CaptionLine>> out;
  const auto lines = detail::split_lines(text);
  for (size_t i = 0; i < lines.size(); ++i) {
    if (detail::trim(lines[i]).empty()) continue;
    out.emplace_back(i + 1, parse_caption_line(lines[i], detail::line_where(path, i + 1)));
  }
  if (out.empty()) throw FormatError("text file '" + path.string() + "' has no caption lines");
  return out;
}

inline std::vector<std::pair<size_t, CaptionLine>> read_caption_file(const std::filesystem::path& path) {
  return parse_caption_text(read_file_bytes(path), path);
}

// The ids of a split file with their 1-based line numbers; blank lines are ignored, a duplicate is an error.
// parse_split_text: the same from the file's text; `path` names it in messages.
inline std::vector<std::pair<size_t, std::string>> parse_split_text(std::string_view text, const std::filesystem::path& path) {
  std::vector<std::pair<size_t, std::string>> out;
  std::set<std::string, std::less<>> seen;
  const auto lines = detail::split_lines(text);
  for (size_t i = 0; i < lines.size(); ++i) {
    const std::string_view id = detail::trim(lines[i]);
    if (id.empty()) continue;
    if (id.find_first_of("/\\") != std::string_view::npos)
      throw FormatError("split file " + detail::line_where(path, i + 1) + ": id '" + std::string(id) + "' must not contain a path separator");
    if (!seen.emplace(id).second)
      throw FormatError("split file " + detail::line_where(path, i + 1) + ": id '" + std::string(id) + "' is listed twice");
    out.emplace_back(i + 1, std::string(id));
  }
  return out;
}

inline std::vector<std::pair<size_t, std::string>> read_split_file(const std::filesystem::path& path) {
  return parse_split_text(read_file_bytes(path), path);
}

// A uniformly random permutation of 0..n-1 (Fisher-Yates on fcm::Rng, identical on every platform).
inline std::vector<size_t> shuffled_indices(size_t n, Rng& rng) {
  std::vector<size_t> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = i;
  for (size_t i = n; i > 1; --i) std::swap(v[i - 1], v[static_cast<size_t>(rng.below(i))]);
  return v;
}

struct HumanML3DConfig {
  std::string motion_dir = "new_joint_vecs";
  std::string text_dir = "texts";
  Index dim = kHumanML3DDim;
  double fps = kHumanML3DFps;
  Index min_length = 40;          // keep min_length <= length < max_length
  Index max_length = 200;
  bool filter_full_clip = true;   // a file whose own length fails the filter loses its segments too
  bool lazy = false;              // read the features from disk on each motion() call instead of keeping them
  bool strict = true;             // false: skip bad files, recording why in skipped()
};

// A whole clip or a segment cut from it; several captions may describe it.
struct MotionEntry {
  std::string id;       // "<file id>" or, for a segment, "<file id>#<line>"
  std::string file_id;
  std::vector<Caption> captions;
  Index begin = 0;      // frames [begin, end) of the file's motion
  Index end = 0;
  size_t file = 0;      // index of the source file inside the dataset
  Index length() const { return end - begin; }
  bool segment() const { return id != file_id; }
};

class HumanML3DDataset {
 public:
  // root/<split>.txt lists the ids to load, e.g. split = "train".
  HumanML3DDataset(const std::filesystem::path& root, std::string_view split, HumanML3DConfig cfg = {})
      : root_(root), cfg_(std::move(cfg)) {
    if (cfg_.dim <= 0 || cfg_.fps <= 0.0 || cfg_.min_length < 1 || cfg_.max_length <= cfg_.min_length)
      throw ConfigError("HumanML3DDataset: need dim > 0, fps > 0 and 1 <= min_length < max_length");
    const std::filesystem::path split_path = root_ / (std::string(split) + ".txt");
    if (!std::filesystem::is_regular_file(split_path))
      throw IoError("HumanML3DDataset: split file '" + split_path.string() + "' does not exist");
    for (const auto& [line, id] : read_split_file(split_path)) {
      try {
        load_file(split_path, line, id);
      } catch (const FormatError& e) {
        if (cfg_.strict) throw;
        skipped_.push_back(e.what());
      } catch (const IoError& e) {
        if (cfg_.strict) throw;
        skipped_.push_back(e.what());
      }
    }
  }

  size_t size() const { return entries_.size(); }
  Index dim() const { return cfg_.dim; }
  const HumanML3DConfig& config() const { return cfg_; }
  const std::vector<MotionEntry>& entries() const { return entries_; }
  const MotionEntry& entry(size_t i) const { return entries_.at(i); }
  const std::string& id(size_t i) const { return entry(i).id; }
  Index length(size_t i) const { return entry(i).length(); }
  // Messages of the files skipped with strict = false.
  const std::vector<std::string>& skipped() const { return skipped_; }
  // The number of source files that contributed at least one entry.
  size_t file_count() const { return files_.size(); }

  // The raw (unnormalised) features of entry i: [length, dim].
  Matrix<float> motion(size_t i) const {
    const MotionEntry& e = entry(i);
    const File& f = files_[e.file];
    if (!cfg_.lazy) return f.frames.middleRows(e.begin, e.length());
    const Matrix<float> all = load_motion(f.path);
    if (all.rows() != f.rows)
      throw FormatError("motion file '" + f.path.string() + "' changed since the dataset was loaded: " + std::to_string(all.rows()) +
                        " frames, was " + std::to_string(f.rows));
    return all.middleRows(e.begin, e.length());
  }

  // One of the entry's captions, uniformly (the original's random.choice).
  const Caption& pick_caption(size_t i, Rng& rng) const {
    const auto& c = entry(i).captions;
    return c[static_cast<size_t>(rng.below(c.size()))];
  }

  // Entry indices in a seeded random order.
  std::vector<size_t> shuffled(std::uint64_t seed) const {
    Rng rng(seed);
    return shuffled_indices(size(), rng);
  }

 private:
  struct File {
    std::string id;
    std::filesystem::path path;
    Index rows = 0;
    Matrix<float> frames;  // empty when lazy
  };

  bool in_range(Index len) const { return len >= cfg_.min_length && len < cfg_.max_length; }

  Matrix<float> load_motion(const std::filesystem::path& p) const {
    NpyMatrix<float> m = load_npy_matrix<float>(p);
    check_shape(p, m.shape);
    return std::move(m.matrix);
  }
  void check_shape(const std::filesystem::path& p, const std::vector<Index>& shape) const {
    if (shape.size() != 2 || shape[1] != cfg_.dim)
      throw FormatError("motion file '" + p.string() + "': shape " + fcm::detail::dims_string(shape) + ", expected [T, " +
                        std::to_string(cfg_.dim) + "]");
  }

  void load_file(const std::filesystem::path& split_path, size_t split_line, const std::string& id) {
    const std::string listed = "id '" + id + "' (split file " + detail::line_where(split_path, split_line) + ")";
    File f{id, root_ / cfg_.motion_dir / (id + ".npy"), 0, {}};
    const std::filesystem::path text_path = root_ / cfg_.text_dir / (id + ".txt");
    if (!std::filesystem::is_regular_file(f.path))
      throw FormatError(listed + ": motion file '" + f.path.string() + "' does not exist");
    if (!std::filesystem::is_regular_file(text_path))
      throw FormatError(listed + ": text file '" + text_path.string() + "' does not exist");

    if (cfg_.lazy) {
      const NpyHeader h = read_npy_header(f.path);
      check_shape(f.path, h.shape);
      f.rows = h.shape[0];
    } else {
      f.frames = load_motion(f.path);
      f.rows = f.frames.rows();
    }
    if (cfg_.filter_full_clip && !in_range(f.rows)) return;

    const auto lines = read_caption_file(text_path);
    MotionEntry whole{id, id, {}, 0, f.rows, files_.size()};
    std::vector<MotionEntry> candidates;
    for (const auto& [line, cl] : lines) {
      if (cl.whole_clip()) {
        whole.captions.push_back(cl.caption);
        continue;
      }
      // int(t * fps) truncates like Python's int(); the slice end is clamped to the clip.
      const auto frame = [&](double t) { return static_cast<Index>(std::min(t * cfg_.fps, static_cast<double>(f.rows))); };
      const Index b = frame(cl.start), e = frame(cl.end);
      candidates.push_back({id + "#" + std::to_string(line), id, {cl.caption}, b, std::max(b, e), files_.size()});
    }
    if (!whole.captions.empty()) candidates.insert(candidates.begin(), std::move(whole));

    auto kept = candidates | ranges::views::filter([&](const MotionEntry& m) { return in_range(m.length()); }) |
                ranges::to<std::vector<MotionEntry>>();
    if (kept.empty()) return;
    for (auto& m : kept) entries_.push_back(std::move(m));
    files_.push_back(std::move(f));
  }

  std::filesystem::path root_;
  HumanML3DConfig cfg_;
  std::vector<File> files_;
  std::vector<MotionEntry> entries_;
  std::vector<std::string> skipped_;
};

// The T2M evaluator's text input: ['sos/OTHER'] + tokens (cropped to max_text_len) + ['eos/OTHER'],
// padded with 'unk/OTHER' to max_text_len + 2; sent_len counts sos and eos.
struct EvaluatorText {
  std::vector<Token> tokens;
  Index sent_len = 0;
};

inline EvaluatorText evaluator_tokens(const std::vector<Token>& tokens, Index max_text_len = 20) {
  if (max_text_len < 1) throw ConfigError("evaluator_tokens: max_text_len must be >= 1");
  EvaluatorText out;
  out.tokens.push_back({"sos", "OTHER"});
  const size_t n = std::min(tokens.size(), static_cast<size_t>(max_text_len));
  out.tokens.insert(out.tokens.end(), tokens.begin(), tokens.begin() + static_cast<std::ptrdiff_t>(n));
  out.tokens.push_back({"eos", "OTHER"});
  out.sent_len = static_cast<Index>(out.tokens.size());
  out.tokens.resize(static_cast<size_t>(max_text_len + 2), Token{"unk", "OTHER"});
  return out;
}

// ---------------------------------------------------------------------------------------------------
// Cropping and batching, for any source with
//   size_t size() const;  Index dim() const;  Index length(size_t) const;
//   Matrix<float> motion(size_t) const;         // [length(i), dim()] raw features
//   Caption-like pick_caption(size_t, Rng&) const;  const std::string& / std::string id(size_t) const;

struct CropConfig {
  Index unit_length = 4;    // lengths are multiples of this (the VAE's temporal downsampling)
  Index max_length = 196;   // max_motion_length
  bool random = true;       // false: the first frames, length rounded down to the unit ("single"), offset 0
};

struct Crop {
  Index offset = 0;
  Index length = 0;
};

// The original's policy (module comment). A source shorter than one unit is taken whole.
inline Crop choose_crop(Index length, const CropConfig& cfg, Rng& rng) {
  if (length < 0 || cfg.unit_length < 1 || cfg.max_length < 1) throw ConfigError("choose_crop: need length >= 0, unit_length >= 1, max_length >= 1");
  const Index unit = cfg.unit_length;
  bool twice = false;
  if (cfg.random && unit < 10) twice = rng.below(3) == 2;  // np.random.choice(['single', 'single', 'double'])
  Index m = (length / unit - (twice ? 1 : 0)) * unit;
  if (m <= 0) m = (length / unit) * unit;
  if (m <= 0) m = length;
  const Index cap = cfg.max_length >= unit ? (cfg.max_length / unit) * unit : cfg.max_length;
  m = std::min(m, cap);
  Crop c;
  c.length = m;
  c.offset = cfg.random ? static_cast<Index>(rng.below(static_cast<std::uint64_t>(length - m + 1))) : 0;  // random.randint is inclusive
  return c;
}

struct BatchConfig {
  Index batch_size = 64;
  Index bucket_width = 0;     // frames; > 0 groups samples of similar length into the same batches
  bool drop_last = false;     // drop batches smaller than batch_size
  bool pad_to_max = false;    // T = crop.max_length (the original's fixed 196) instead of the batch's longest
  CropConfig crop;
  std::uint64_t seed = 0;
};

struct Batch {
  Matrix<float> motion;               // [B*T, dim]: sample b in rows b*T .. b*T + length(b) - 1; padding rows are 0
  Padding padding;
  std::vector<std::string> captions;
  std::vector<std::vector<Token>> tokens;
  std::vector<std::string> ids;
  std::vector<size_t> indices;        // into the source
  std::vector<Crop> crops;            // frames of the source entry each sample holds
};

template <class Source>
class Batcher {
 public:
  // The source (and the normalizer, if given) must outlive the batcher. The normalizer is the
  // representation's (fcm::motion::Normalizer, e.g. load(Mean.npy, Std.npy).with_feature_bias(5)).
  Batcher(const Source& source, BatchConfig cfg, const motion::Normalizer* normalizer = nullptr)
      : src_(source), cfg_(std::move(cfg)), norm_(normalizer) {
    if (cfg_.batch_size < 1) throw ConfigError("Batcher: batch_size must be >= 1");
    if (cfg_.bucket_width < 0) throw ConfigError("Batcher: bucket_width must be >= 0");
    if (norm_ && norm_->dim() != src_.dim())
      throw ShapeError("Batcher: normalizer has " + std::to_string(norm_->dim()) + " dimensions, the source " + std::to_string(src_.dim()));
  }

  Batcher(const Source&&, BatchConfig, const motion::Normalizer* = nullptr) = delete;  // would dangle

  const BatchConfig& config() const { return cfg_; }

  // Which bucket sample i goes to (0 without bucketing): its length, capped at the crop limit, / width.
  Index bucket_of(size_t i) const {
    if (cfg_.bucket_width == 0) return 0;
    return std::min(src_.length(i), cfg_.crop.max_length) / cfg_.bucket_width;
  }

  // The batches of one epoch, as source indices: a seeded shuffle, split by bucket, chunked, and the
  // batches themselves shuffled so that buckets interleave. Every index appears exactly once (unless
  // drop_last drops a short batch). Depends only on (seed, epoch, source lengths).
  std::vector<std::vector<size_t>> plan(std::uint64_t epoch) const {
    namespace rv = ranges::views;
    Rng rng(seed_of(cfg_.seed, 0x706c616eULL, epoch));
    const std::vector<size_t> order = shuffled_indices(src_.size(), rng);
    const auto chunk_size = static_cast<std::ptrdiff_t>(cfg_.batch_size);
    std::vector<std::vector<size_t>> batches;
    const auto add_chunks = [&](auto&& range) {
      for (auto&& c : range | rv::chunk(chunk_size)) batches.push_back(c | ranges::to<std::vector<size_t>>());
    };
    if (cfg_.bucket_width == 0) {
      add_chunks(order);
    } else {
      const std::set<Index> buckets = order | rv::transform([&](size_t i) { return bucket_of(i); }) | ranges::to<std::set<Index>>();
      for (Index b : buckets) add_chunks(order | rv::filter([&, b](size_t i) { return bucket_of(i) == b; }));
    }
    if (cfg_.drop_last)
      batches.erase(std::remove_if(batches.begin(), batches.end(),
                                   [&](const auto& v) { return static_cast<Index>(v.size()) < cfg_.batch_size; }),
                    batches.end());
    if (cfg_.bucket_width > 0) {
      const std::vector<size_t> perm = shuffled_indices(batches.size(), rng);
      std::vector<std::vector<size_t>> shuffled;
      shuffled.reserve(batches.size());
      for (size_t k : perm) shuffled.push_back(std::move(batches[k]));
      batches = std::move(shuffled);
    }
    return batches;
  }

  // Crops, normalises and pads the given samples; per sample j the rng's stream j (Rng::sample) draws the
  // crop, then the caption.
  Batch make(const std::vector<size_t>& indices, Rng& rng) const {
    if (indices.empty()) throw ConfigError("Batcher::make: no samples");
    Batch out;
    out.indices = indices;
    Index T = 0;
    for (size_t j = 0; j < indices.size(); ++j) {
      const size_t i = indices[j];
      if (i >= src_.size()) throw std::out_of_range("Batcher::make: index " + std::to_string(i) + " >= " + std::to_string(src_.size()));
      Rng& stream = rng.sample(static_cast<std::ptrdiff_t>(j));
      out.crops.push_back(choose_crop(src_.length(i), cfg_.crop, stream));
      const auto& cap = src_.pick_caption(i, stream);
      out.captions.push_back(cap.text);
      out.tokens.push_back(cap.tokens);
      out.ids.push_back(std::string(src_.id(i)));
      T = std::max(T, out.crops.back().length);
    }
    if (cfg_.pad_to_max) T = std::max(T, cfg_.crop.max_length);
    const Index B = static_cast<Index>(indices.size()), D = src_.dim();
    std::vector<Index> lengths;
    out.motion = Matrix<float>::Zero(B * T, D);
    for (Index b = 0; b < B; ++b) {
      const size_t i = indices[static_cast<size_t>(b)];
      const Crop& c = out.crops[static_cast<size_t>(b)];
      const Matrix<float> m = src_.motion(i);
      require_shape("Batcher: motion of sample '" + out.ids[static_cast<size_t>(b)] + "'", m.rows(), m.cols(), src_.length(i), D);
      auto rows = out.motion.middleRows(b * T, c.length);
      rows = m.middleRows(c.offset, c.length);
      if (norm_) norm_->normalize(rows);
      lengths.push_back(c.length);
    }
    out.padding = Padding(T, std::move(lengths));
    return out;
  }

  // Batch k of an epoch, each sample with its own seeded stream, so any batch can be rebuilt alone (resume).
  // first: the position of indices[0] in batch k when indices is one shard of it (data-parallel training):
  // a sample is cropped and captioned alike in whichever shard it is.
  Batch make(const std::vector<size_t>& indices, std::uint64_t epoch, size_t k, size_t first = 0) const {
    Rng rng = batch_streams(epoch, k, first, indices.size());
    return make(indices, rng);
  }

  // The crop lengths make(indices, epoch, k, first) gives, without reading any motion.
  std::vector<Index> crop_lengths(const std::vector<size_t>& indices, std::uint64_t epoch, size_t k,
                                  size_t first = 0) const {
    Rng rng = batch_streams(epoch, k, first, indices.size());
    std::vector<Index> out;
    out.reserve(indices.size());
    for (size_t j = 0; j < indices.size(); ++j) {
      if (indices[j] >= src_.size())
        throw std::out_of_range("Batcher::crop_lengths: index " + std::to_string(indices[j]) + " >= " + std::to_string(src_.size()));
      out.push_back(choose_crop(src_.length(indices[j]), cfg_.crop, rng.sample(static_cast<std::ptrdiff_t>(j))).length);
    }
    return out;
  }

  template <class F>
  void for_each_batch(std::uint64_t epoch, F&& f) const {
    const auto p = plan(epoch);
    for (size_t k = 0; k < p.size(); ++k) f(make(p[k], epoch, k));
  }

 private:
  Rng batch_streams(std::uint64_t epoch, size_t k, size_t first, size_t count) const {
    return Rng::with_sample_streams(seed_of(cfg_.seed, 0x62617463ULL, epoch, k), first, count);
  }

  const Source& src_;
  BatchConfig cfg_;
  const motion::Normalizer* norm_;
};

}  // namespace fcm::data
