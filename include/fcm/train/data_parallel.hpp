// Data-parallel training (docs/distributed.md): the process group a TrainLoop runs in, and what the loop
// exchanges through it. The core stays free of MPI: Communicator is an interface, SingleProcess its one
// in-process implementation, and fcm/train/mpi.hpp (the optional fcm::mpi CMake component) the MPI one.
//
// A step's global batch of B samples is split into S = ranks x micro_batches shards, shard g holding samples
// [g B / S, (g + 1) B / S) of the batch in order; rank r computes shards r * micro_batches .. (r + 1) *
// micro_batches - 1. Each shard's losses divide by the whole batch's counts (Padding::whole), so the shards'
// gradients add up to the whole batch's; every random draw of a sample comes from its own stream (Rng::
// with_sample_streams, seeded by the sample's index in the batch), so a sample sees the same crop, views,
// dropout and condition dropout in whichever shard it is.
//
// GradientReduction::Ordered (the default) gathers every shard's gradient and adds them in shard order on
// every rank: the result depends only on S, not on how the shards are spread over ranks, so 2 ranks give
// bit for bit what 1 process with micro_batches = 2 gives, and a run resumed with another rank count (same S)
// continues bit-exactly. It receives S x the gradient per rank; Allreduce (MPI_Allreduce on each rank's
// sum) receives ~2x, at the price of an order the MPI library chooses.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <exception>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

namespace fcm::inline FCM_ABI::train {

// Another rank of a data-parallel run failed (its message is quoted), or the ranks disagree: raised on every
// rank that did not fail itself, so the whole group stops at the same step.
struct RankError : Error {
  using Error::Error;
};

// What a training loop needs of its process group. Every call is collective: all ranks make it, in the same
// order, with the same sizes.
class Communicator {
 public:
  virtual ~Communicator() = default;
  virtual int rank() const = 0;
  virtual int size() const = 0;
  // Every rank's `bytes` bytes from `in`, in rank order, into `out` (size() * bytes bytes).
  virtual void allgather(const void* in, std::size_t bytes, void* out) = 0;
  // Elementwise sum over the ranks, in place, in an order the implementation chooses.
  virtual void allreduce_sum(float* data, std::size_t n) = 0;
  virtual void allreduce_sum(double* data, std::size_t n) = 0;
  virtual std::string describe() const = 0;
};

// One process: the collectives are copies.
class SingleProcess final : public Communicator {
 public:
  int rank() const override { return 0; }
  int size() const override { return 1; }
  void allgather(const void* in, std::size_t bytes, void* out) override {
    if (bytes > 0) std::memcpy(out, in, bytes);
  }
  void allreduce_sum(float*, std::size_t) override {}
  void allreduce_sum(double*, std::size_t) override {}
  std::string describe() const override { return "single process"; }
};

enum class GradientReduction {
  Ordered,    // gather, add in shard order: bit-identical for any ranks x micro_batches with the same product
  Allreduce,  // MPI_Allreduce of each rank's sum: less traffic, the library's order
};

struct DataParallelConfig {
  int micro_batches = 1;                          // shards per rank (gradient accumulation)
  GradientReduction reduction = GradientReduction::Ordered;
  std::size_t bucket_bytes = std::size_t{4} << 20;  // gradients travel in buckets of at most this many bytes
};

// The time a step spent in each part, for the benchmarks and docs/distributed.md's model.
struct StepTimes {
  double compute = 0;  // batches, forward and backward of this rank's shards
  double reduce = 0;   // the gradient buckets' collectives and sums
  double other = 0;    // status, records and shard states
};

// Bytes in, bytes out: the shard states (codebook contexts, teacher logits) and statuses ranks exchange.
class ByteWriter {
 public:
  template <class P>
  void put(const P& v) {
    static_assert(std::is_trivially_copyable_v<P>);
    const auto* p = reinterpret_cast<const char*>(&v);
    bytes_.insert(bytes_.end(), p, p + sizeof(P));
  }
  template <class P>
  void put_vector(const std::vector<P>& v) {
    static_assert(std::is_trivially_copyable_v<P>);
    put<std::uint64_t>(v.size());
    const auto* p = reinterpret_cast<const char*>(v.data());
    bytes_.insert(bytes_.end(), p, p + v.size() * sizeof(P));
  }
  void put_string(const std::string& s) { put_vector(std::vector<char>(s.begin(), s.end())); }
  template <class T>
  void put_matrix(const Matrix<T>& m) {
    put<std::int64_t>(m.rows());
    put<std::int64_t>(m.cols());
    const auto* p = reinterpret_cast<const char*>(m.data());
    bytes_.insert(bytes_.end(), p, p + static_cast<std::size_t>(m.size()) * sizeof(T));
  }
  void put_padding(const Padding& pad) {
    put<std::int64_t>(pad.time);
    put_vector(pad.lengths);
  }
  std::vector<char>& bytes() { return bytes_; }

 private:
  std::vector<char> bytes_;
};

class ByteReader {
 public:
  explicit ByteReader(const std::vector<char>& bytes) : bytes_(bytes) {}
  template <class P>
  P get() {
    P v;
    need(sizeof(P));
    std::memcpy(&v, bytes_.data() + at_, sizeof(P));
    at_ += sizeof(P);
    return v;
  }
  template <class P>
  std::vector<P> get_vector() {
    const auto n = static_cast<std::size_t>(get<std::uint64_t>());
    need(n * sizeof(P));
    std::vector<P> v(n);
    if (n > 0) std::memcpy(v.data(), bytes_.data() + at_, n * sizeof(P));
    at_ += n * sizeof(P);
    return v;
  }
  std::string get_string() {
    const std::vector<char> c = get_vector<char>();
    return std::string(c.begin(), c.end());
  }
  template <class T>
  Matrix<T> get_matrix() {
    const auto rows = get<std::int64_t>(), cols = get<std::int64_t>();
    if (rows < 0 || cols < 0) throw FormatError("data-parallel message: a matrix of negative shape");
    Matrix<T> m(rows, cols);
    const std::size_t n = static_cast<std::size_t>(rows * cols) * sizeof(T);
    need(n);
    if (n > 0) std::memcpy(m.data(), bytes_.data() + at_, n);
    at_ += n;
    return m;
  }
  Padding get_padding() {
    const auto time = get<std::int64_t>();
    return Padding(time, get_vector<Index>());
  }
  bool done() const { return at_ == bytes_.size(); }

 private:
  void need(std::size_t n) const {
    if (at_ + n > bytes_.size())
      throw FormatError("data-parallel message: " + std::to_string(bytes_.size()) + " bytes end before the " +
                        std::to_string(at_ + n) + " its fields need");
  }
  const std::vector<char>& bytes_;
  std::size_t at_ = 0;
};

// Every rank's message, in rank order (their sizes may differ).
inline std::vector<std::vector<char>> allgather_bytes(Communicator& comm, const std::vector<char>& mine) {
  const auto n = static_cast<std::size_t>(comm.size());
  const std::uint64_t my_size = mine.size();
  std::vector<std::uint64_t> sizes(n);
  comm.allgather(&my_size, sizeof(my_size), sizes.data());
  const std::uint64_t most = *std::max_element(sizes.begin(), sizes.end());
  std::vector<char> padded(static_cast<std::size_t>(most), 0);
  std::copy(mine.begin(), mine.end(), padded.begin());
  std::vector<char> all(static_cast<std::size_t>(most) * n);
  comm.allgather(padded.data(), padded.size(), all.data());
  std::vector<std::vector<char>> out(n);
  for (std::size_t r = 0; r < n; ++r) {
    const auto* base = all.data() + r * static_cast<std::size_t>(most);
    out[r].assign(base, base + sizes[r]);
  }
  return out;
}

// The sum over every shard of the group of `local` (this rank's shards, in order, each the same length: the
// flattened gradients), identical on every rank. Bucket by bucket of dp.bucket_bytes: Ordered gathers every
// shard's bucket and adds them in shard order (shard 0 + shard 1 + ...); Allreduce adds this rank's shards,
// then MPI_Allreduce.
template <class T>
std::vector<T> reduce_shards(Communicator& comm, const std::vector<std::vector<T>>& local, const DataParallelConfig& dp) {
  const std::size_t m = local.size(), n = m > 0 ? local[0].size() : 0, shards = m * static_cast<std::size_t>(comm.size());
  const std::size_t per = std::max<std::size_t>(1, dp.bucket_bytes / sizeof(T));
  std::vector<T> sum(n), send, recv;
  for (std::size_t o = 0; o < n; o += per) {
    const std::size_t len = std::min(per, n - o);
    T* out = sum.data() + o;
    if (dp.reduction == GradientReduction::Ordered) {
      send.resize(m * len);
      for (std::size_t i = 0; i < m; ++i) std::copy_n(local[i].data() + o, len, send.data() + i * len);
      recv.resize(shards * len);
      comm.allgather(send.data(), m * len * sizeof(T), recv.data());
      std::copy_n(recv.data(), len, out);
      for (std::size_t g = 1; g < shards; ++g)
        for (std::size_t j = 0; j < len; ++j) out[j] += recv[g * len + j];
    } else {
      std::copy_n(local[0].data() + o, len, out);
      for (std::size_t i = 1; i < m; ++i)
        for (std::size_t j = 0; j < len; ++j) out[j] += local[i][o + j];
      comm.allreduce_sum(out, len);
    }
  }
  return sum;
}

// Every rank learns whether any rank failed while `doing` something (error non-empty on that rank; failure
// its exception): if one did, the whole group stops here. Rank 0 rethrows its own exception if it failed,
// every other rank throws a RankError naming the first failed rank, so a tool that prints only rank 0's
// RankErrors prints one message.
// Raises rank r's failure (its message `error`) on this rank, as agree() does for the first failed rank.
[[noreturn]] inline void raise_rank_failure(const Communicator& comm, std::size_t r, const std::string& error,
                                            const std::exception_ptr& failure, const std::string& doing) {
  if (failure && comm.rank() == 0) std::rethrow_exception(failure);
  throw RankError("rank " + std::to_string(r) + " of " + std::to_string(comm.size()) + " failed " + doing + ": " + error);
}

inline void agree(Communicator& comm, const std::string& error, const std::exception_ptr& failure,
                  const std::string& doing) {
  ByteWriter w;
  w.put_string(error);
  const auto all = allgather_bytes(comm, w.bytes());
  for (std::size_t r = 0; r < all.size(); ++r) {
    ByteReader rd(all[r]);
    const std::string e = rd.get_string();
    if (!e.empty()) raise_rank_failure(comm, r, e, failure, doing);
  }
}

// A 64-bit digest of every parameter's name and values (trainable or not), to check that all ranks hold
// the same model. Not cryptographic: it catches divergence, not tampering.
template <class T, class M>
std::uint64_t parameter_digest(M& module) {
  std::uint64_t h = 0x6a09e667f3bcc908ULL;
  const auto mix = [&h](std::uint64_t w) {
    h ^= w + 0x9E3779B97F4A7C15ULL + (h << 6) + (h >> 2);
    h *= 0xff51afd7ed558ccdULL;
    h ^= h >> 33;
  };
  for_each_parameter<T>(module, [&](const std::string& name, Parameter<T>& p) {
    for (char c : name) mix(static_cast<unsigned char>(c));
    mix(static_cast<std::uint64_t>(p.value.rows()));
    mix(static_cast<std::uint64_t>(p.value.cols()));
    const auto* bytes = reinterpret_cast<const unsigned char*>(p.value.data());
    const std::size_t n = static_cast<std::size_t>(p.value.size()) * sizeof(T);
    std::size_t i = 0;
    for (; i + 8 <= n; i += 8) {
      std::uint64_t w;
      std::memcpy(&w, bytes + i, 8);
      mix(w);
    }
    for (; i < n; ++i) mix(bytes[i]);
  });
  return h;
}

}  // namespace fcm::train
