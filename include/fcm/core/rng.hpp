// A seeded random source whose streams are identical on every platform and standard library.
//
// std::normal_distribution and friends are implementation-defined, so checkpoints, initialisations and
// dropout masks would differ between libstdc++ and libc++. Only std::mt19937_64's raw output is specified
// by the standard; the transforms below are ours.
//
// Per-sample streams (with_sample_streams): a training step's generator may carry one stream per sample of
// its batch, seeded from (step seed, the sample's index in the whole batch). Every draw that belongs to one
// sample (a crop, a view, a flow time, noise rows) comes from sample(b), and padded matrices (dropout masks,
// reparameterisation noise) are filled counter-based from one key per sample (sample_keys, keyed_uniform),
// so a sample draws the same numbers whether the batch is processed whole or split into shards padded to
// their own lengths (fcm/train/data_parallel.hpp). The generator's own stream is for draws of the whole step
// (the codebook's restarts), which every process makes identically. Without streams, sample() is the
// generator itself and the consumers draw sequentially, exactly as before.
#pragma once

#include "fcm/core/abi.hpp"

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI {

// Counter-based draws (splitmix64 of key and index): value `index` of the sequence keyed `key`, computed
// alone, so a filler may skip indices (padded rows) without shifting the others.
inline std::uint64_t keyed_bits(std::uint64_t key, std::uint64_t index) {
  std::uint64_t z = key ^ (index * 0x9E3779B97F4A7C15ULL + 0x632BE59BD9B4E019ULL);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}
inline double keyed_uniform(std::uint64_t key, std::uint64_t index) {
  return static_cast<double>(keyed_bits(key, index) >> 11) * (1.0 / 9007199254740992.0);
}
// Standard normal by Box-Muller from the uniforms 2 index and 2 index + 1.
inline double keyed_normal(std::uint64_t key, std::uint64_t index) {
  double u1 = keyed_uniform(key, 2 * index);
  if (u1 <= 0.0) u1 = 1.0 / 9007199254740992.0;
  const double u2 = keyed_uniform(key, 2 * index + 1);
  return std::sqrt(-2.0 * std::log(u1)) * std::cos(6.283185307179586 * u2);
}

class Rng {
 public:
  explicit Rng(std::uint64_t seed = 0) : engine_(seed) {}

  // Seeded `seed`, with streams for samples first .. first + count - 1 of a batch.
  static Rng with_sample_streams(std::uint64_t seed, std::uint64_t first, std::size_t count) {
    Rng r(seed);
    r.samples_.reserve(count);
    for (std::size_t b = 0; b < count; ++b) r.samples_.emplace_back(stream_seed(seed, first + b));
    return r;
  }

  std::size_t sample_streams() const { return samples_.size(); }

  // The stream of local sample b (this generator when it has no streams).
  Rng& sample(std::ptrdiff_t b) {
    if (samples_.empty()) return *this;
    if (b < 0 || static_cast<std::size_t>(b) >= samples_.size())
      throw std::out_of_range("Rng::sample: sample " + std::to_string(b) + " outside the " +
                              std::to_string(samples_.size()) + " streams");
    return samples_[static_cast<std::size_t>(b)];
  }

  // Rows per sample of a matrix of `rows` rows that stacks the samples' rows equally ([B*T, D], T = rows / B).
  std::ptrdiff_t rows_per_sample(std::ptrdiff_t rows) const {
    const auto n = static_cast<std::ptrdiff_t>(samples_.size());
    if (n == 0 || rows % n != 0)
      throw std::invalid_argument("Rng::rows_per_sample: " + std::to_string(rows) + " rows do not split into " +
                                  std::to_string(n) + " samples of equal length");
    return rows / n;
  }

  // f(r, c, key, index) for every element of a row-major [rows, cols] matrix that stacks the samples' rows
  // equally: key is row r's sample key (one fresh sample_keys() per call) and index = (row within the sample)
  // * cols + c, the counter of keyed_uniform / keyed_normal. Needs per-sample streams.
  template <class F>
  void for_each_keyed(std::ptrdiff_t rows, std::ptrdiff_t cols, F&& f) {
    const std::ptrdiff_t per = rows_per_sample(rows);
    const std::vector<std::uint64_t> keys = sample_keys();
    for (std::ptrdiff_t r = 0; r < rows; ++r) {
      const std::uint64_t key = keys[static_cast<std::size_t>(r / per)];
      const auto base = static_cast<std::uint64_t>((r % per) * cols);
      for (std::ptrdiff_t c = 0; c < cols; ++c) f(r, c, key, base + static_cast<std::uint64_t>(c));
    }
  }

  // One key per sample stream (one draw from each), for the counter-based draws below. A padded [B*T, D]
  // matrix filled by keyed_uniform(key_b, t * D + d) holds the same values in sample b's first rows whatever
  // T is, and the next draw from stream b does not depend on T either: a shard, padded to its own longest
  // sample, gets the values the whole batch gets.
  std::vector<std::uint64_t> sample_keys() {
    std::vector<std::uint64_t> keys;
    keys.reserve(samples_.size());
    for (Rng& r : samples_) keys.push_back(r.next_u64());
    return keys;
  }

  // Uniform in [0, 1) with 53 random bits.
  double uniform() { return static_cast<double>(engine_() >> 11) * (1.0 / 9007199254740992.0); }
  double uniform(double lo, double hi) { return lo + (hi - lo) * uniform(); }

  // Standard normal by Box-Muller; the second value of each pair is kept for the next call.
  double normal() {
    if (has_spare_) {
      has_spare_ = false;
      return spare_;
    }
    double u1 = uniform();
    while (u1 <= 0.0) u1 = uniform();
    const double u2 = uniform();
    const double r = std::sqrt(-2.0 * std::log(u1));
    const double theta = 6.283185307179586 * u2;
    spare_ = r * std::sin(theta);
    has_spare_ = true;
    return r * std::cos(theta);
  }
  double normal(double mean, double stddev) { return mean + stddev * normal(); }

  // Uniform integer in [0, n).
  std::uint64_t below(std::uint64_t n) { return n == 0 ? 0 : static_cast<std::uint64_t>(uniform() * static_cast<double>(n)) % n; }

  std::uint64_t next_u64() { return engine_(); }

  // The full state, for bit-exact resume.
  const std::mt19937_64& engine() const { return engine_; }
  std::mt19937_64& engine() { return engine_; }

 private:
  // splitmix64 of the pair, so neighbouring samples' seeds differ in every bit.
  static std::uint64_t stream_seed(std::uint64_t seed, std::uint64_t index) { return keyed_bits(seed, index); }

  std::mt19937_64 engine_;
  std::vector<Rng> samples_;
  double spare_ = 0.0;
  bool has_spare_ = false;
};

}  // namespace fcm
