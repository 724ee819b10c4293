// Tensor conventions shared by every module (docs/conventions.md).
//
// A tensor is a row-major Eigen matrix. A batch of B sequences padded to length T is one matrix of
// B*T rows: row b*T + t holds position t of sample b. Which rows are real is told by a `Padding`.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"

#include <Eigen/Core>

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI {

using Index = Eigen::Index;

template <class T>
using Matrix = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <class T>
using RowVector = Eigen::Matrix<T, 1, Eigen::Dynamic, Eigen::RowMajor>;

// Appends instead of chaining operator+ on temporaries, which trips GCC 12's -Wrestrict false positive.
inline std::string shape_string(Index rows, Index cols) {
  std::string s = "[";
  s += std::to_string(rows);
  s += ", ";
  s += std::to_string(cols);
  s += "]";
  return s;
}

template <class Derived>
std::string shape_of(const Eigen::EigenBase<Derived>& m) {
  return shape_string(m.rows(), m.cols());
}

// `what` is a view so that a check that passes builds no string (the sampler's loop allocates nothing).
inline void require_shape(std::string_view what, Index rows, Index cols, Index want_rows, Index want_cols) {
  if ((want_rows >= 0 && rows != want_rows) || (want_cols >= 0 && cols != want_cols))
    throw ShapeError(std::string(what) + ": expected shape " + shape_string(want_rows, want_cols) +
                     " (-1 = any), got " + shape_string(rows, cols));
}

// Which rows of a [B*T, D] batch are real: sample b occupies rows b*T .. b*T + lengths[b] - 1; the rest
// is padding. A Padding with every length equal to T means "no padding".
//
// Data-parallel training splits a batch into shards (fcm/train/data_parallel.hpp): a shard's Padding then
// carries the lengths of the WHOLE batch in `whole`, and every mean a loss takes divides by the whole batch's
// count (counted_rows, counted_lengths, counted_batch) instead of the shard's. Each shard's loss is then its
// part of the whole batch's sum, so the shards' gradients add up to the whole batch's gradient.
struct Padding {
  Index batch = 0;
  Index time = 0;
  std::vector<Index> lengths;
  std::vector<Index> whole;  // empty: this padding is the whole batch

  Padding() = default;
  // B samples of full length T (no padding). A named factory, not a constructor: Padding(3, {3}) must mean
  // "T = 3, one sample of length 3", and a (batch, time) constructor would silently win that overload.
  static Padding full(Index batch_, Index time_) {
    return Padding(time_, std::vector<Index>(static_cast<size_t>(batch_), time_));
  }
  Padding(Index time_, std::vector<Index> lengths_)
      : batch(static_cast<Index>(lengths_.size())), time(time_), lengths(std::move(lengths_)) {
    for (Index l : lengths)
      if (l < 0 || l > time) throw ShapeError("Padding: length " + std::to_string(l) + " outside [0, " + std::to_string(time) + "]");
  }

  Index rows() const { return batch * time; }
  Index length(Index b) const { return lengths[static_cast<size_t>(b)]; }
  bool valid(Index row) const { return time > 0 && row % time < length(row / time); }
  Index valid_rows() const {
    Index n = 0;
    for (Index l : lengths) n += l;
    return n;
  }

  // What means divide by: the whole batch's valid rows, lengths and samples (this padding's own when it
  // is not a shard).
  const std::vector<Index>& counted_lengths() const { return whole.empty() ? lengths : whole; }
  Index counted_rows() const {
    Index n = 0;
    for (Index l : counted_lengths()) n += l;
    return n;
  }
  Index counted_batch() const { return static_cast<Index>(counted_lengths().size()); }
  void check_rows(std::string_view what, Index rows_) const {
    if (rows_ != rows())
      throw ShapeError(std::string(what) + ": a batch of " + std::to_string(batch) + " x " + std::to_string(time) +
                       " needs " + std::to_string(rows()) + " rows, got " + std::to_string(rows_));
  }
};

// Zeroes the padded rows in place; used to keep padding exactly zero through every layer that needs it.
template <class T>
void zero_padding(Matrix<T>& x, const Padding& pad) {
  pad.check_rows("zero_padding", x.rows());
  for (Index b = 0; b < pad.batch; ++b)
    for (Index t = pad.length(b); t < pad.time; ++t) x.row(b * pad.time + t).setZero();
}

}  // namespace fcm
