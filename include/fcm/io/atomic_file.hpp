// File primitives shared by every fcm reader and writer: reading a whole file, and the atomic writer through
// which every file fcm produces is written.
//
// A checkpoint that is overwritten in place and interrupted (crash, full disk, Ctrl-C) destroys the only
// copy of a model. So a writer goes to `<dest>.tmp.<pid>.<n>` in the destination's directory (rename is only
// atomic within one file system), flushes and fsyncs it, and renames it over the destination on commit();
// on any failure, or when destroyed without commit, the temporary file is removed. Readers therefore see
// either the old file or the complete new one, never a half-written one. POSIX only.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cmath>
#include <cerrno>
#include <cstddef>
#include <cstring>
#include <filesystem>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI {

namespace detail {

inline std::string errno_text(int err) { return std::string(std::strerror(err)); }

[[noreturn]] inline void throw_io(const std::string& what, const std::filesystem::path& path, int err) {
  throw IoError(what + " '" + path.string() + "': " + errno_text(err));
}

// Small helpers for the readers' messages and checks.
inline std::string dims_string(const std::vector<std::ptrdiff_t>& shape) {
  std::string s = "[";
  for (size_t i = 0; i < shape.size(); ++i) s += (i ? ", " : "") + std::to_string(shape[i]);
  return s + "]";
}
inline std::ptrdiff_t shape_numel(const std::vector<std::ptrdiff_t>& shape) {
  std::ptrdiff_t n = 1;
  for (std::ptrdiff_t d : shape) n *= d;
  return n;
}
// The N-d index "[i, j, k]" of a row-major flat index.
inline std::string index_string(std::ptrdiff_t flat, const std::vector<std::ptrdiff_t>& shape) {
  std::vector<std::ptrdiff_t> idx(shape.size());
  for (size_t i = shape.size(); i-- > 0;) {
    if (shape[i] > 0) {
      idx[i] = flat % shape[i];
      flat /= shape[i];
    }
  }
  return dims_string(idx);
}
// Flat index of the first NaN or +-inf, or -1.
template <class T>
std::ptrdiff_t first_nonfinite(const T* p, std::ptrdiff_t n) {
  for (std::ptrdiff_t i = 0; i < n; ++i)
    if (!std::isfinite(p[i])) return i;
  return -1;
}
inline std::string nonfinite_name(double v) { return std::isnan(v) ? "nan" : v > 0 ? "inf" : "-inf"; }

}  // namespace detail

// The whole file as bytes. Throws IoError when it cannot be opened or read (or is a directory).
inline std::string read_file_bytes(const std::filesystem::path& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) detail::throw_io("cannot open", path, errno);
  struct FdCloser {
    int fd;
    ~FdCloser() { ::close(fd); }
  } closer{fd};
  struct stat st {};
  if (::fstat(fd, &st) != 0) detail::throw_io("cannot stat", path, errno);
  if (S_ISDIR(st.st_mode)) detail::throw_io("cannot read", path, EISDIR);
  std::string out;
  if (st.st_size > 0) out.reserve(static_cast<size_t>(st.st_size));
  char buf[1 << 16];
  for (;;) {
    const ssize_t n = ::read(fd, buf, sizeof buf);
    if (n < 0) {
      if (errno == EINTR) continue;
      detail::throw_io("cannot read", path, errno);
    }
    if (n == 0) break;
    out.append(buf, static_cast<size_t>(n));
  }
  return out;
}

// Writes a file atomically: write() any number of times, then commit(). Destroying the object without a
// successful commit() (an exception on the way, or an explicit abandon) removes the temporary file and
// leaves the destination untouched. Not copyable or movable: it owns a file descriptor and a path.
class AtomicFile {
 public:
  explicit AtomicFile(std::filesystem::path dest) : dest_(std::move(dest)) {
    static std::atomic<unsigned long> counter{0};  // distinct names for concurrent writers in one process
    tmp_ = dest_;
    tmp_ += ".tmp." + std::to_string(static_cast<long>(::getpid())) + "." + std::to_string(counter++);
    fd_ = ::open(tmp_.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0666);
    if (fd_ < 0) detail::throw_io("cannot create temporary file", tmp_, errno);
  }
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;
  ~AtomicFile() { abandon(); }

  void write(const void* data, size_t size) {
    if (fd_ < 0) throw std::logic_error("AtomicFile::write: '" + dest_.string() + "' is already committed or abandoned");
    const char* p = static_cast<const char*>(data);
    while (size > 0) {
      const ssize_t n = ::write(fd_, p, size);
      if (n < 0) {
        if (errno == EINTR) continue;
        fail("cannot write temporary file", errno);
      }
      p += n;
      size -= static_cast<size_t>(n);
    }
  }
  void write(std::string_view bytes) { write(bytes.data(), bytes.size()); }

  // Makes the new contents durable and visible under the destination name, replacing any old file.
  void commit() {
    if (fd_ < 0) throw std::logic_error("AtomicFile::commit: '" + dest_.string() + "' is already committed or abandoned");
    if (::fsync(fd_) != 0) fail("cannot fsync temporary file", errno);
    const int fd = fd_;
    fd_ = -1;
    if (::close(fd) != 0) fail("cannot close temporary file", errno);
    if (::rename(tmp_.c_str(), dest_.c_str()) != 0) {
      const int err = errno;
      ::unlink(tmp_.c_str());
      removed_ = true;
      throw IoError("cannot rename '" + tmp_.string() + "' to '" + dest_.string() + "': " + detail::errno_text(err));
    }
    committed_ = true;
    // The rename itself is durable only once the directory is synced; best effort (not every file system
    // allows fsync on a directory), the data is already safe.
    const std::filesystem::path dir = dest_.has_parent_path() ? dest_.parent_path() : std::filesystem::path(".");
    const int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
    if (dfd >= 0) {
      (void)::fsync(dfd);
      ::close(dfd);
    }
  }

  // Drops the temporary file; the destination keeps its old contents (or stays absent).
  void abandon() noexcept {
    if (fd_ >= 0) {
      ::close(fd_);
      fd_ = -1;
    }
    if (!committed_ && !removed_) {
      ::unlink(tmp_.c_str());
      removed_ = true;
    }
  }

  const std::filesystem::path& destination() const { return dest_; }
  const std::filesystem::path& temp_path() const { return tmp_; }
  bool committed() const { return committed_; }

 private:
  [[noreturn]] void fail(const std::string& what, int err) {
    abandon();
    detail::throw_io(what + " for", dest_, err);
  }

  std::filesystem::path dest_;
  std::filesystem::path tmp_;
  int fd_ = -1;
  bool committed_ = false;
  bool removed_ = false;
};

// The whole file in one go, atomically.
inline void write_file_atomically(const std::filesystem::path& dest, std::string_view bytes) {
  AtomicFile f(dest);
  f.write(bytes);
  f.commit();
}

}  // namespace fcm
