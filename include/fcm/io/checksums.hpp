// Checksummed directories and the multi-file commit that makes a training checkpoint survive a kill anywhere.
//
// SHA256SUMS: one line "<64 hex digits>  <file name>" per file of the directory it sits in, sorted by name,
// exactly what `sha256sum` writes, so a user checks a model with `cd DIR && sha256sum -c SHA256SUMS`.
// verify_checksums() is what loaders call: every file they are about to read must be listed and match.
//
// A checkpoint is several files (model, optimizer, ...) that must change together. StagedFiles writes the new
// generation into DIR/checkpoint.next/ and commits it in two moves:
//   1. SHA256SUMS of DIR is replaced atomically by one listing the staged files (and the kept ones, files of DIR
//      the caller wrote once, such as stage 3's config.json). This rename is the commit point.
//   2. Each staged file is renamed into DIR, then checkpoint.next/ is removed.
// recover_staged_files(DIR), which every save and load runs first, finishes or undoes an interrupted commit:
// when every file left in checkpoint.next/ matches its SHA256SUMS line the commit happened and the renames are
// completed (roll forward); otherwise it never happened, the directory still holds the previous generation
// intact, and checkpoint.next/ is deleted. Killed at any instant, DIR is therefore one whole generation or the
// other, and SHA256SUMS says which. POSIX only (rename within one file system).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/sha256.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <string_view>
#include <system_error>
#include <vector>

namespace fcm::inline FCM_ABI {

inline constexpr const char* kChecksumFile = "SHA256SUMS";
inline constexpr const char* kStagingDir = "checkpoint.next";

// File name (relative to the directory, '/'-separated) -> lower-case hex SHA-256.
using Checksums = std::map<std::string, std::string>;

namespace detail {

inline bool valid_checksum_name(std::string_view n) {
  if (n.empty() || n.front() == '/' || n.find('\n') != std::string_view::npos || n.find('\\') != std::string_view::npos)
    return false;
  size_t b = 0;
  while (b <= n.size()) {  // no empty, "." or ".." component: a manifest names files inside its directory
    const size_t e = std::min(n.find('/', b), n.size());
    const std::string_view part = n.substr(b, e - b);
    if (part.empty() || part == "." || part == "..") return false;
    b = e + 1;
  }
  return true;
}

inline void sync_directory(const std::filesystem::path& dir) {
  const int fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd >= 0) {
    (void)::fsync(fd);  // best effort, as in AtomicFile::commit
    ::close(fd);
  }
}

inline void rename_or_throw(const std::filesystem::path& from, const std::filesystem::path& to) {
  if (::rename(from.c_str(), to.c_str()) != 0)
    throw IoError("cannot rename '" + from.string() + "' to '" + to.string() + "': " + errno_text(errno));
}

// Temporary files an AtomicFile killed before commit leaves behind: "<name>.tmp.<pid>.<n>".
inline bool is_atomic_temp(const std::string& name) {
  const size_t t = name.rfind(".tmp.");
  if (t == std::string::npos || t == 0) return false;
  const std::string rest = name.substr(t + 5);
  const size_t dot = rest.find('.');
  if (dot == std::string::npos || dot == 0 || dot + 1 == rest.size()) return false;
  const auto digits = [](std::string_view s) { return std::all_of(s.begin(), s.end(), [](char c) { return c >= '0' && c <= '9'; }); };
  return digits(std::string_view(rest).substr(0, dot)) && digits(std::string_view(rest).substr(dot + 1));
}

}  // namespace detail

// The manifest's text: sorted lines "<hex>  <name>\n".
inline std::string format_checksums(const Checksums& sums) {
  std::string out;
  for (const auto& [name, hex] : sums) out += hex + "  " + name + "\n";
  return out;
}

// Parses a manifest; `source` names it in messages. Accepts sha256sum's binary marker ("<hex> *<name>").
inline Checksums parse_checksums(std::string_view text, const std::string& source) {
  Checksums out;
  size_t line_no = 0, b = 0;
  while (b < text.size()) {
    const size_t e = std::min(text.find('\n', b), text.size());
    std::string_view line = text.substr(b, e - b);
    b = e + 1;
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    if (line.empty()) continue;
    const std::string where = source + " line " + std::to_string(line_no);
    if (line.size() < 67 || (line[64] != ' ') || (line[65] != ' ' && line[65] != '*'))
      throw FormatError(where + ": expected '<64 hex digits>  <file name>' (sha256sum's format)");
    std::string hex(line.substr(0, 64));
    for (char& c : hex) {
      if (!std::isxdigit(static_cast<unsigned char>(c)))
        throw FormatError(where + ": the checksum has a character that is not a hex digit");
      c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
    }
    const std::string name(line.substr(66));
    if (!detail::valid_checksum_name(name))
      throw FormatError(where + ": file name '" + name + "' is not a relative path inside the directory");
    if (!out.emplace(name, std::move(hex)).second) throw FormatError(where + ": file '" + name + "' is listed twice");
  }
  return out;
}

// DIR/SHA256SUMS, or std::nullopt when the directory has none.
inline std::optional<Checksums> read_checksums(const std::filesystem::path& dir) {
  const std::filesystem::path file = dir / kChecksumFile;
  std::error_code ec;
  if (!std::filesystem::exists(file, ec)) return std::nullopt;
  return parse_checksums(read_file_bytes(file), "checksum file '" + file.string() + "'");
}

// Hashes the named files of dir and writes DIR/SHA256SUMS atomically (replacing any).
inline void write_checksums(const std::filesystem::path& dir, const std::vector<std::string>& names) {
  Checksums sums;
  for (const std::string& n : names) {
    if (!detail::valid_checksum_name(n)) throw ConfigError("write_checksums: '" + n + "' is not a relative file name");
    sums[n] = sha256_file(dir / n);
  }
  write_file_atomically(dir / kChecksumFile, format_checksums(sums));
}

// What verify_checksums does with a name SHA256SUMS does not list: refuse it, or leave it unchecked (a file the
// caller added after the checksums were written, such as a config.json a user's own training loop writes).
enum class UnlistedFiles { refuse, skip };

// When dir has a SHA256SUMS: each of `names` must match its line (a truncated, edited or swapped file is refused,
// naming it) and, with UnlistedFiles::refuse, be listed. `who` starts the message ("model directory 'm'"). No
// SHA256SUMS: nothing to check (a directory assembled by hand, or written before checksums existed). Returns
// whether it checked.
inline bool verify_checksums(const std::filesystem::path& dir, const std::vector<std::string>& names, const std::string& who,
                             UnlistedFiles unlisted = UnlistedFiles::refuse) {
  const std::optional<Checksums> sums = read_checksums(dir);
  if (!sums) return false;
  for (const std::string& n : names) {
    const auto it = sums->find(n);
    if (it == sums->end() && unlisted == UnlistedFiles::skip) continue;
    if (it == sums->end())
      throw FormatError(who + ": " + (dir / n).string() + " is not listed in " + (dir / kChecksumFile).string() +
                        " (the file was added after the checksums were written)");
    const std::string got = sha256_file(dir / n);
    if (got != it->second)
      throw FormatError(who + ": " + (dir / n).string() + " does not match its checksum in " + (dir / kChecksumFile).string() +
                        " (expected sha256 " + it->second + ", the file has " + got +
                        "): it was truncated, modified or replaced after it was written");
  }
  return true;
}

// Finishes or undoes an interrupted StagedFiles commit in dir (module comment) and removes the temporaries of
// writers killed before their commit. Returns true when it completed a commit (rolled forward).
inline bool recover_staged_files(const std::filesystem::path& dir) {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) return false;
  for (const auto& e : fs::directory_iterator(dir))
    if (e.is_regular_file() && detail::is_atomic_temp(e.path().filename().string())) fs::remove(e.path(), ec);
  const fs::path staging = dir / kStagingDir;
  if (!fs::is_directory(staging, ec)) return false;
  std::vector<std::string> staged;
  for (const auto& e : fs::directory_iterator(staging))
    if (e.is_regular_file() && !detail::is_atomic_temp(e.path().filename().string())) staged.push_back(e.path().filename().string());
  std::sort(staged.begin(), staged.end());
  const std::optional<Checksums> sums = read_checksums(dir);
  bool committed = sums.has_value() && !staged.empty();
  for (size_t i = 0; committed && i < staged.size(); ++i) {
    const auto it = sums->find(staged[i]);
    committed = it != sums->end() && sha256_file(staging / staged[i]) == it->second;
  }
  if (committed) {
    for (const std::string& n : staged) detail::rename_or_throw(staging / n, dir / n);
    detail::sync_directory(dir);
  }
  fs::remove_all(staging, ec);
  if (ec) throw IoError("cannot remove the interrupted checkpoint '" + staging.string() + "': " + ec.message());
  return committed;
}

// One generation of a directory's files, written into staging() and committed together (module comment).
// Destroyed without commit(): the staging directory is removed and dir keeps its previous generation.
class StagedFiles {
 public:
  explicit StagedFiles(std::filesystem::path dir) : dir_(std::move(dir)), staging_(dir_ / kStagingDir) {
    std::filesystem::create_directories(dir_);
    recover_staged_files(dir_);
    std::filesystem::create_directories(staging_);
  }
  StagedFiles(const StagedFiles&) = delete;
  StagedFiles& operator=(const StagedFiles&) = delete;
  ~StagedFiles() {
    if (!committed_) {
      std::error_code ec;
      std::filesystem::remove_all(staging_, ec);
    }
  }

  // Where the writers put the new generation's files, under their final names.
  const std::filesystem::path& staging() const { return staging_; }

  // kept: files already in dir (written once by the caller) that the new SHA256SUMS covers as they are.
  // Every regular file of staging() is committed.
  void commit(const std::vector<std::string>& kept = {}) {
    namespace fs = std::filesystem;
    Checksums sums;
    std::vector<std::string> staged;
    for (const auto& e : fs::directory_iterator(staging_)) {
      if (!e.is_regular_file()) continue;
      const std::string n = e.path().filename().string();
      staged.push_back(n);
      sums[n] = sha256_file(e.path());
    }
    for (const std::string& n : kept) {
      if (sums.count(n)) throw ConfigError("StagedFiles::commit: '" + n + "' is both staged and kept");
      sums[n] = sha256_file(dir_ / n);
    }
    if (staged.empty()) throw ConfigError("StagedFiles::commit: nothing was written into '" + staging_.string() + "'");
    detail::sync_directory(staging_);
    write_file_atomically(dir_ / kChecksumFile, format_checksums(sums));  // the commit point
    committed_ = true;
    for (const std::string& n : staged) detail::rename_or_throw(staging_ / n, dir_ / n);
    detail::sync_directory(dir_);
    std::error_code ec;
    fs::remove(staging_, ec);
  }

 private:
  std::filesystem::path dir_, staging_;
  bool committed_ = false;
};

}  // namespace fcm
