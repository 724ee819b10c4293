// Small, platform-independent hashes for the data pipeline: cache keys, caption seeds, per-batch seeds.
//
// std::hash is implementation-defined (and may be salted), so nothing persisted or seeded may use it. FNV-1a
// (64-bit) hashes bytes; splitmix64's finaliser mixes several integers into one seed. Neither is a
// cryptographic hash: collisions are only made unlikely (2^-64 per pair), which is all a cache key and a
// seed need.
#pragma once

#include "fcm/core/abi.hpp"

#include <cstdint>
#include <string_view>

namespace fcm::inline FCM_ABI::data {

// splitmix64's output function: a bijection on 64 bits with full avalanche.
constexpr std::uint64_t mix64(std::uint64_t x) {
  x += 0x9e3779b97f4a7c15ULL;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ULL;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebULL;
  return x ^ (x >> 31);
}

// One seed from several values; the order matters (seed_of(a, b) != seed_of(b, a) in general).
template <class... U>
constexpr std::uint64_t seed_of(std::uint64_t first, U... rest) {
  std::uint64_t h = mix64(first);
  ((h = mix64(h ^ static_cast<std::uint64_t>(rest))), ...);
  return h;
}

// Streaming FNV-1a over bytes. Fields are framed by length (add(string) writes the size first), so
// ("ab", "c") and ("a", "bc") hash differently.
class Fnv1a {
 public:
  Fnv1a& bytes(const void* data, std::size_t n) {
    const auto* p = static_cast<const unsigned char*>(data);
    for (std::size_t i = 0; i < n; ++i) {
      h_ ^= p[i];
      h_ *= 0x100000001b3ULL;
    }
    return *this;
  }
  Fnv1a& u64(std::uint64_t v) {
    unsigned char b[8];
    for (int i = 0; i < 8; ++i) b[i] = static_cast<unsigned char>(v >> (8 * i));  // little-endian everywhere
    return bytes(b, 8);
  }
  Fnv1a& str(std::string_view s) {
    u64(s.size());
    return bytes(s.data(), s.size());
  }
  std::uint64_t value() const { return h_; }

 private:
  std::uint64_t h_ = 0xcbf29ce484222325ULL;
};

inline std::uint64_t fnv1a(std::string_view s) { return Fnv1a().bytes(s.data(), s.size()).value(); }

}  // namespace fcm::data
