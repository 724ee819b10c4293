// How much memory this process may still take, so that a request whose buffers cannot fit (a huge batch, a
// corrupt length) is refused with a message before anything is allocated, instead of ending in the OOM killer.
#pragma once

#include "fcm/core/abi.hpp"

#include <sys/resource.h>

#include <algorithm>
#include <cstdint>
#include <fstream>
#include <optional>
#include <string>

namespace fcm::inline FCM_ABI {

namespace detail {

inline std::optional<std::uint64_t> read_cgroup_number(const char* file) {
  std::ifstream in(file);
  std::string s;
  if (!(in >> s) || s == "max") return std::nullopt;
  try {
    return static_cast<std::uint64_t>(std::stoull(s));
  } catch (...) {
    return std::nullopt;
  }
}

// /proc/self/status's "<key>: <n> kB" in bytes.
inline std::optional<std::uint64_t> own_status_bytes(const std::string& key) {
  std::ifstream in("/proc/self/status");
  std::string k, unit;
  std::uint64_t kb = 0;
  while (in >> k) {
    if (k == key + ":" && in >> kb >> unit) return kb * 1024;
    in.ignore(1 << 20, '\n');
  }
  return std::nullopt;
}

}  // namespace detail

// The memory available to this process in bytes: /proc/meminfo's MemAvailable, lowered to what the cgroup's
// limit leaves (v2 memory.max, v1 memory.limit_in_bytes) and to what the process's own limits leave
// (RLIMIT_DATA minus VmData, RLIMIT_AS minus VmSize: `ulimit -d` / `ulimit -v`). std::nullopt where none can be
// read (not Linux): then nothing is refused on this ground.
inline std::optional<std::uint64_t> available_memory_bytes() {
  std::optional<std::uint64_t> out;
  std::ifstream meminfo("/proc/meminfo");
  std::string key;
  std::uint64_t kb = 0;
  std::string unit;
  while (meminfo >> key >> kb >> unit)
    if (key == "MemAvailable:") {
      out = kb * 1024;
      break;
    }
  const auto limited = [&](const char* limit_file, const char* usage_file) {
    const auto limit = detail::read_cgroup_number(limit_file), usage = detail::read_cgroup_number(usage_file);
    if (!limit || *limit >= (std::uint64_t(1) << 60)) return;  // "max", or v1's "no limit" sentinel
    const std::uint64_t left = usage && *usage < *limit ? *limit - *usage : 0;
    out = out ? std::min(*out, left) : left;
  };
  limited("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current");
  limited("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes");
  const auto rlimited = [&](int resource, const char* usage_key) {
    struct rlimit rl {};
    if (::getrlimit(resource, &rl) != 0 || rl.rlim_cur == RLIM_INFINITY) return;
    const auto used = detail::own_status_bytes(usage_key);
    const std::uint64_t limit = static_cast<std::uint64_t>(rl.rlim_cur);
    const std::uint64_t left = used && *used < limit ? limit - *used : 0;
    out = out ? std::min(*out, left) : left;
  };
  rlimited(RLIMIT_DATA, "VmData");
  rlimited(RLIMIT_AS, "VmSize");
  return out;
}

// "3.4 GiB", "512 MiB": a byte count for messages.
inline std::string bytes_text(std::uint64_t bytes) {
  const double gib = static_cast<double>(bytes) / double(1u << 30);
  std::string s;
  if (gib >= 1.0) {
    s = std::to_string(gib);
    return s.substr(0, s.find('.') + 2) + " GiB";
  }
  return std::to_string(bytes >> 20) + " MiB";
}

}  // namespace fcm
