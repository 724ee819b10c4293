// Token features computed outside the library (e.g. T5-base, 768-d, the paper's encoder), loaded from a
// directory of .npy files keyed by caption (DESIGN §3 "Text encoders" (b)). No parameters: a frozen encoder.
//
// On-disk layout (docs/text.md has a Python writer):
//   <dir>/index.json   {"format": "fcm-text-features", "version": 1, "dim": E,
//                       "entries": [{"caption": "...", "file": "000000.npy"}, {..., "length": 7}, ...]}
//   <dir>/<file>       [L, E] float32 or float64: the caption's token features, one row per token.
// "file" is relative to <dir> (no absolute path, no ".."). "length" is optional: when given, only the first
// `length` rows are the caption's tokens (a file saved at a padded length, with a tokenizer's attention mask
// summed into the length); without it all L rows are. Every caption needs at least one token.
//
// Captions are keyed by their exact bytes (no case folding or trimming): the features were computed from
// exactly that string. Every file is read and checked when the store is opened, so a missing file, a wrong
// width or a NaN stops the run at start-up, not hours into training.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/text/concepts.hpp"

#include <nlohmann/json.hpp>

#include <cstdio>
#include <filesystem>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::text {

inline constexpr const char* precomputed_format_name = "fcm-text-features";
inline constexpr int precomputed_format_version = 1;

template <class T>
class PrecomputedFeatures {
 public:
  using Scalar = T;
  struct Context {};  // nothing to remember: no gradient flows into stored features

  PrecomputedFeatures() = default;

  // Opens the store in `dir`; expected_dim > 0 also requires the features to have that width (the flow
  // head's text_dim). Throws IoError when a file cannot be read, FormatError naming the file and field when
  // the index or a feature file is malformed, ShapeError when the width is not expected_dim.
  explicit PrecomputedFeatures(const std::filesystem::path& dir, Index expected_dim = 0) : dir_(dir) {
    const std::filesystem::path index_path = dir / "index.json";
    const std::string where = "text features '" + index_path.string() + "': ";
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(read_file_bytes(index_path));
    } catch (const nlohmann::json::exception& e) {
      throw FormatError(where + "not valid JSON: " + e.what());
    }
    auto fail = [&](const std::string& what) { throw FormatError(where + what); };
    if (!j.is_object()) fail("the top level must be a JSON object");
    for (auto it = j.begin(); it != j.end(); ++it)
      if (it.key() != "format" && it.key() != "version" && it.key() != "dim" && it.key() != "entries")
        fail("unknown field '" + it.key() + "' (expected format, version, dim, entries)");
    if (!j.contains("format") || !j["format"].is_string() || j["format"].get<std::string>() != precomputed_format_name)
      fail(std::string("field 'format' must be \"") + precomputed_format_name + "\"");
    if (!j.contains("version") || !j["version"].is_number_integer() || j["version"].get<long long>() != precomputed_format_version)
      fail("field 'version' must be " + std::to_string(precomputed_format_version));
    if (!j.contains("dim") || !j["dim"].is_number_integer() || j["dim"].get<long long>() < 1)
      fail("field 'dim' must be a positive integer");
    dim_ = j["dim"].get<Index>();
    if (expected_dim > 0 && dim_ != expected_dim)
      throw ShapeError(where + "features are " + std::to_string(dim_) + "-d (field 'dim'), expected " +
                       std::to_string(expected_dim) + "-d (the text encoder width the model was built with)");
    if (!j.contains("entries") || !j["entries"].is_array()) fail("field 'entries' must be an array");

    const auto& entries = j["entries"];
    for (size_t i = 0; i < entries.size(); ++i) {
      const std::string at = "entries[" + std::to_string(i) + "]";
      const auto& e = entries[i];
      if (!e.is_object()) fail("field '" + at + "' must be an object");
      for (auto it = e.begin(); it != e.end(); ++it)
        if (it.key() != "caption" && it.key() != "file" && it.key() != "length")
          fail("unknown field '" + at + "." + it.key() + "' (expected caption, file, length)");
      if (!e.contains("caption") || !e["caption"].is_string()) fail("field '" + at + ".caption' must be a string");
      if (!e.contains("file") || !e["file"].is_string()) fail("field '" + at + ".file' must be a string");
      const std::string caption = e["caption"].get<std::string>();
      const std::filesystem::path file = e["file"].get<std::string>();
      if (file.empty() || file.is_absolute() || !file.has_filename())
        fail("field '" + at + ".file' must be a file name relative to the store, got '" + file.string() + "'");
      for (const auto& part : file)
        if (part == "..") fail("field '" + at + ".file' must not leave the store ('..'), got '" + file.string() + "'");
      if (features_.count(caption)) fail("field '" + at + ".caption' repeats the caption '" + caption + "'");

      const std::filesystem::path path = dir / file;
      NpyMatrix<T> m = load_npy_matrix<T>(path);
      if (m.shape.size() != 2 || m.shape[1] != dim_)
        throw FormatError("text features '" + path.string() + "' (" + at + ", caption '" + caption + "'): shape " +
                          fcm::detail::dims_string(m.shape) + ", expected [tokens, " + std::to_string(dim_) + "] (field 'dim')");
      Index length = m.shape[0];
      if (e.contains("length")) {
        if (!e["length"].is_number_integer() || e["length"].get<long long>() < 1 || e["length"].get<long long>() > m.shape[0])
          fail("field '" + at + ".length' must be an integer in [1, " + std::to_string(m.shape[0]) + "] (the rows of '" +
               file.string() + "')");
        length = e["length"].get<Index>();
      }
      if (length < 1)
        throw FormatError("text features '" + path.string() + "' (" + at + ", caption '" + caption +
                          "'): no token (a caption needs at least one)");
      features_.emplace(caption, Matrix<T>(m.matrix.topRows(length)));
    }
  }

  Index dim() const { return dim_; }
  size_t size() const { return features_.size(); }
  bool contains(const std::string& caption) const { return features_.count(caption) != 0; }
  const std::filesystem::path& directory() const { return dir_; }

  // [tokens, dim] of one caption; std::out_of_range naming the caption and the store when it is not there.
  const Matrix<T>& features_of(const std::string& caption) const {
    const auto it = features_.find(caption);
    if (it == features_.end())
      throw std::out_of_range("text features: caption '" + caption + "' is not in the store '" + dir_.string() + "' (" +
                              std::to_string(features_.size()) +
                              " captions; keys are exact, so case, spaces and punctuation must match)");
    return it->second;
  }

  // features [B*L, dim] with L the longest caption's token count, padded rows 0.
  TextFeatures<T> encode(const std::vector<std::string>& captions) const {
    if (captions.empty()) throw ShapeError("PrecomputedFeatures.encode: no captions");
    std::vector<const Matrix<T>*> per;
    std::vector<Index> lengths;
    Index time = 0;
    for (const auto& c : captions) {
      per.push_back(&features_of(c));
      lengths.push_back(per.back()->rows());
      time = std::max(time, lengths.back());
    }
    TextFeatures<T> out{Matrix<T>::Zero(static_cast<Index>(captions.size()) * time, dim_), Padding(time, std::move(lengths))};
    for (size_t b = 0; b < per.size(); ++b) out.features.middleRows(static_cast<Index>(b) * time, per[b]->rows()) = *per[b];
    return out;
  }

  // The training interface of a learned encoder, so a trainer handles both alike: forward ignores the rng,
  // backward has nothing to update.
  TextFeatures<T> forward(const std::vector<std::string>& captions, Rng* = nullptr, Context* = nullptr) const {
    return encode(captions);
  }
  void backward(const Context&, const Matrix<T>&) {}

  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}

 private:
  std::filesystem::path dir_;
  Index dim_ = 0;
  std::map<std::string, Matrix<T>> features_;
};

// Writes a store PrecomputedFeatures reads: features[i] [L_i, E] (L_i >= 1, one E for all) as float32 file
// "NNNNNN.npy" for captions[i]. Feature files first and index.json last, each atomically, so a reader never
// sees an index naming a file that is not complete. Creates `dir` if needed.
template <class Derived>
void write_precomputed_features(const std::filesystem::path& dir, const std::vector<std::string>& captions,
                                const std::vector<Derived>& features) {
  if (captions.size() != features.size())
    throw ShapeError("write_precomputed_features: " + std::to_string(captions.size()) + " captions but " +
                     std::to_string(features.size()) + " feature matrices");
  if (captions.empty()) throw ShapeError("write_precomputed_features: no captions");
  std::filesystem::create_directories(dir);
  const Index dim = features[0].cols();
  nlohmann::json entries = nlohmann::json::array();
  std::map<std::string, size_t> seen;
  for (size_t i = 0; i < captions.size(); ++i) {
    if (features[i].rows() < 1 || features[i].cols() != dim || dim < 1)
      throw ShapeError("write_precomputed_features: features[" + std::to_string(i) + "] has shape " + shape_of(features[i]) +
                       ", expected [tokens >= 1, " + std::to_string(dim) + "]");
    if (!seen.emplace(captions[i], i).second)
      throw ShapeError("write_precomputed_features: caption '" + captions[i] + "' appears twice (entries " +
                       std::to_string(seen[captions[i]]) + " and " + std::to_string(i) + ")");
    char name[32];
    std::snprintf(name, sizeof name, "%06zu.npy", i);
    const Matrix<float> f = features[i].template cast<float>();
    save_npy(dir / name, f);
    entries.push_back({{"caption", captions[i]}, {"file", name}});
  }
  const nlohmann::json index = {{"format", precomputed_format_name}, {"version", precomputed_format_version}, {"dim", dim},
                                {"entries", entries}};
  write_file_atomically(dir / "index.json", index.dump(1) + "\n");
}

}  // namespace fcm::text
