// An on-disk cache of processed features (BVH -> joints -> features is seconds per clip; training reads
// each clip every epoch).
//
// The processing itself is a callable, so the cache knows nothing of BVH or skeletons. An entry is valid
// exactly as long as everything that determines its contents is unchanged, so the key hashes
//   * the source: its bytes (SourceIdentity::content, the default: robust to copies and touches), or its
//     canonical path, size and modification time (SourceIdentity::size_mtime: no read, but a rewrite
//     within the file system's time resolution that keeps the size goes unnoticed);
//   * the preset (e.g. the skeleton mapping) and the processing parameters, as canonical text;
//   * a code version that whoever changes the processing code bumps, and the cache's own format version.
// Changing any of them gives a new key, so a stale entry is never read (it is left on disk; delete the
// directory to reclaim space). Entries are `<dir>/<source stem>.<16 hex digits>.npy`, written with
// fcm::save_npy, which is atomic: a crash leaves the old state or the complete entry, and concurrent
// writers of the same key write the same bytes. An entry that cannot be read back (hand-edited,
// truncated by something else) is recomputed and replaced.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/npy.hpp"

#include <cstdint>
#include <filesystem>
#include <functional>
#include <string>
#include <system_error>
#include <utility>

namespace fcm::inline FCM_ABI::data {

// Bump when the entry layout or the key derivation changes.
inline constexpr std::uint64_t kFeatureCacheFormat = 1;

enum class SourceIdentity { content, size_mtime };

struct FeatureCacheConfig {
  std::filesystem::path dir;
  std::string preset;        // e.g. the skeleton-mapping preset's name
  std::string parameters;    // canonical text of every processing parameter, e.g. "fps=20;feet_thre=0.002"
  std::string code_version;  // the processing code's version constant
  SourceIdentity identity = SourceIdentity::content;
};

class FeatureCache {
 public:
  using Processor = std::function<Matrix<float>(const std::filesystem::path&)>;

  struct Stats {
    size_t hits = 0;
    size_t misses = 0;
    size_t rebuilt = 0;  // unreadable entries recomputed (counted in misses too)
  };

  FeatureCache(FeatureCacheConfig cfg, Processor process) : cfg_(std::move(cfg)), process_(std::move(process)) {
    if (cfg_.dir.empty()) throw ConfigError("FeatureCache: the cache directory is empty");
    if (!process_) throw ConfigError("FeatureCache: no processing function");
    std::error_code ec;
    std::filesystem::create_directories(cfg_.dir, ec);
    if (ec) throw IoError("FeatureCache: cannot create directory '" + cfg_.dir.string() + "': " + ec.message());
  }

  const FeatureCacheConfig& config() const { return cfg_; }
  const Stats& stats() const { return stats_; }

  std::uint64_t key(const std::filesystem::path& source) const {
    Fnv1a h;
    h.str("fcm.feature_cache").u64(kFeatureCacheFormat).str(cfg_.code_version).str(cfg_.preset).str(cfg_.parameters);
    h.u64(static_cast<std::uint64_t>(cfg_.identity));
    if (cfg_.identity == SourceIdentity::content) {
      h.str(read_file_bytes(source));
    } else {
      std::error_code ec;
      const std::filesystem::path canon = std::filesystem::weakly_canonical(source, ec);
      if (ec) throw IoError("FeatureCache: cannot resolve '" + source.string() + "': " + ec.message());
      const auto size = std::filesystem::file_size(source, ec);
      if (ec) throw IoError("FeatureCache: cannot stat '" + source.string() + "': " + ec.message());
      const auto mtime = std::filesystem::last_write_time(source, ec);
      if (ec) throw IoError("FeatureCache: cannot stat '" + source.string() + "': " + ec.message());
      h.str(canon.string()).u64(static_cast<std::uint64_t>(size));
      h.u64(static_cast<std::uint64_t>(mtime.time_since_epoch().count()));
    }
    return h.value();
  }

  std::filesystem::path entry_path(const std::filesystem::path& source) const {
    static constexpr char hex[] = "0123456789abcdef";
    std::uint64_t k = key(source);
    std::string digits(16, '0');
    for (int i = 15; i >= 0; --i, k >>= 4) digits[static_cast<size_t>(i)] = hex[k & 0xF];
    return cfg_.dir / (source.stem().string() + "." + digits + ".npy");
  }

  bool contains(const std::filesystem::path& source) const { return std::filesystem::is_regular_file(entry_path(source)); }

  // The features of `source`: read from the cache, or computed, stored and returned.
  Matrix<float> get(const std::filesystem::path& source) {
    const std::filesystem::path entry = entry_path(source);
    bool rebuilt = false;
    if (std::filesystem::is_regular_file(entry)) {
      try {
        NpyMatrix<float> m = load_npy_matrix<float>(entry);
        if (m.shape.size() == 2) {
          ++stats_.hits;
          return std::move(m.matrix);
        }
      } catch (const FormatError&) {
      }
      rebuilt = true;
    }
    Matrix<float> features = process_(source);
    const Index bad = fcm::detail::first_nonfinite(features.data(), features.size());
    if (bad >= 0)
      throw FormatError("FeatureCache: processing '" + source.string() + "' produced a non-finite value at row " +
                        std::to_string(bad / features.cols()) + ", column " + std::to_string(bad % features.cols()));
    save_npy(entry, features);
    ++stats_.misses;
    if (rebuilt) ++stats_.rebuilt;
    return features;
  }

  // A callable view of get(), for code that takes a std::function of a path (the cache must outlive it).
  Processor as_processor() {
    return [this](const std::filesystem::path& p) { return get(p); };
  }

 private:
  FeatureCacheConfig cfg_;
  Processor process_;
  Stats stats_;
};

}  // namespace fcm::data
