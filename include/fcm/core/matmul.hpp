// The matrix products of training (and of every forward that is not the sampler's pinned path): Linear's and
// Conv1d's y = x W^T + b, dx = dy W and dW += dy^T x, through the packed-panel tiles of core/packed_gemm.hpp with
// the right operand packed on the fly, the left one staged in L2-sized blocks (read by columns for dy^T, so
// nothing is ever transposed), and split between threads by output columns.
//
// Why not Eigen's product: Eigen 3.4's general kernel reaches ~120-140 GFLOP/s here, the 14x32 AVX-512 tile
// ~190 (docs/benchmarks.md), and without OpenMP Eigen's product runs on one thread. Packing costs k x n reads
// per product against 2 m k n flops, so it pays from a few dozen rows (kMinPackedRows).
//
// Results do not depend on the thread count: a thread owns whole 32-column panels of C and sums each element
// over k in the same order whatever the split, so a run is bit-identical at 1, 2 or 8 threads (tested).
// They do differ from Eigen's product in the last bits (another summation order), as the sampler's do.
//
// The packed operand and the staged blocks live in buffers of the calling thread that only grow (up to k x n
// floats of the largest product: 25 MB for the flow head's MLP at batch 64).
//
// The thread count is process-wide, like torch.set_num_threads: set_compute_threads (core/parallel.hpp). A
// product called inside a ForkJoin range runs on the calling thread (core/parallel.hpp, nesting).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/cpu.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/gemm.hpp"
#include "fcm/core/packed_gemm.hpp"
#include "fcm/core/parallel.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <string>
#include <type_traits>
#include <vector>

namespace fcm::inline FCM_ABI {

namespace detail {

// Fewer rows than this: Eigen's product (packing the operand would cost more than the product gains).
constexpr Index kMinPackedRows = 16;

// How an operand is stored, both row-major with a row stride: as is (A [m, k], B [k, n]) or transposed
// (A^T [k, m]: dy for the weight gradient dy^T x; B^T [n, k]: a Linear weight for x W^T).
enum class Layout { as_is, transposed };

// Panels [p0, p1) of B in the fp32 packed layout: panel[p][kk][j] = B[kk][32p + j].
inline void pack_b_panels(const float* b, Index ldb, Layout layout, Index k, Index p0, Index p1, float* panels) {
  constexpr Index W = kPanelWidth;
  for (Index p = p0; p < p1; ++p) {
    float* dst = panels + p * k * W;
    if (layout == Layout::as_is) {
      for (Index kk = 0; kk < k; ++kk) std::copy(b + kk * ldb + p * W, b + kk * ldb + p * W + W, dst + kk * W);
    } else {
      for (Index j = 0; j < W; ++j) {
        const float* row = b + (p * W + j) * ldb;
        for (Index kk = 0; kk < k; ++kk) dst[kk * W + j] = row[kk];
      }
    }
  }
}

// Rows [m0, m0 + mm) x columns [k0, k0 + kc) of A into buf, contiguous, so that the tiles read rows 1-2 KiB
// apart (never the 4 KiB apart that alias in L1) and the block stays in L2 across the panels. Returns the
// staged block's row stride: by rows (as_is: buf[i*kc + kk]) or by columns (transposed: buf[kk*mm + i], each
// a contiguous piece of a row of A^T, so no transpose is ever made).
inline Index stage_block(const float* a, Index lda, Layout layout, Index m0, Index mm, Index k0, Index kc,
                         float* buf) {
  if (layout == Layout::as_is) {
    for (Index i = 0; i < mm; ++i) std::copy(a + (m0 + i) * lda + k0, a + (m0 + i) * lda + k0 + kc, buf + i * kc);
    return kc;
  }
  for (Index kk = 0; kk < kc; ++kk) std::copy(a + (k0 + kk) * lda + m0, a + (k0 + kk) * lda + m0 + mm, buf + kk * mm);
  return mm;
}

// Rows per block of A: 24 tiles of 14 rows, ~340 KB of a 256-wide k-block, inside a 1 MB L2.
constexpr Index kRowBlock = 14 * 24;

#if defined(__x86_64__) && defined(__GNUC__)
#pragma GCC diagnostic push
#if !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"  // GCC 12's `__Y = __Y` in the intrinsics: packed_gemm.hpp
#endif

// C[:, 32p0 .. 32p1) (+)= A [m, k] B (+ bias) from B's packed panels; abuf: this thread's staging buffer.
template <bool ByColumns>
[[gnu::target("avx512f"), gnu::noinline]] inline void panels_product_avx512(const float* a, Index lda, Index m,
                                                                            Index k, const float* panels, Index p0,
                                                                            Index p1, const float* bias, float* c,
                                                                            Index ldc, bool accumulate,
                                                                            std::vector<float>& abuf) {
  constexpr Index W = kPanelWidth;
  constexpr Layout layout = ByColumns ? Layout::transposed : Layout::as_is;
  const Index kc_max = k_block(k);
  if (abuf.size() < static_cast<size_t>(kRowBlock * kc_max)) abuf.resize(static_cast<size_t>(kRowBlock * kc_max));
  for (Index k0 = 0; k0 < k; k0 += kc_max) {
    const Index kc = std::min(kc_max, k - k0);
    const bool acc = accumulate || k0 > 0;
    for (Index m0 = 0; m0 < m; m0 += kRowBlock) {
      const Index mm = std::min(kRowBlock, m - m0);
      const Index lds = stage_block(a, lda, layout, m0, mm, k0, kc, abuf.data());
      // Row i of the staged block: i * lds by rows, i by columns.
      const auto row = [&](Index i) { return abuf.data() + (ByColumns ? i : i * lds); };
      for (Index p = p0; p < p1; ++p) {
        const float* panel = panels + p * k * W + k0 * W;
        const float* init = bias ? bias + p * W : nullptr;
        float* cp = c + m0 * ldc + p * W;
        Index i = 0;
        for (; i + 14 <= mm; i += 14) gemm_tile_avx512<14, ByColumns>(row(i), lds, panel, kc, cp + i * ldc, ldc, init, acc);
        for (; i + 7 <= mm; i += 7) gemm_tile_avx512<7, ByColumns>(row(i), lds, panel, kc, cp + i * ldc, ldc, init, acc);
        for (; i + 2 <= mm; i += 2) gemm_tile_avx512<2, ByColumns>(row(i), lds, panel, kc, cp + i * ldc, ldc, init, acc);
        for (; i < mm; ++i) gemm_tile_avx512<1, ByColumns>(row(i), lds, panel, kc, cp + i * ldc, ldc, init, acc);
      }
    }
  }
}

template <bool ByColumns>
[[gnu::target("avx2,fma"), gnu::noinline]] inline void panels_product_avx2(const float* a, Index lda, Index m,
                                                                           Index k, const float* panels, Index p0,
                                                                           Index p1, const float* bias, float* c,
                                                                           Index ldc, bool accumulate,
                                                                           std::vector<float>& abuf) {
  constexpr Index W = kPanelWidth;
  constexpr Layout layout = ByColumns ? Layout::transposed : Layout::as_is;
  const Index kc_max = k_block(k);
  if (abuf.size() < static_cast<size_t>(kRowBlock * kc_max)) abuf.resize(static_cast<size_t>(kRowBlock * kc_max));
  for (Index k0 = 0; k0 < k; k0 += kc_max) {
    const Index kc = std::min(kc_max, k - k0);
    const bool acc = accumulate || k0 > 0;
    for (Index m0 = 0; m0 < m; m0 += kRowBlock) {
      const Index mm = std::min(kRowBlock, m - m0);
      const Index lds = stage_block(a, lda, layout, m0, mm, k0, kc, abuf.data());
      const auto row = [&](Index i) { return abuf.data() + (ByColumns ? i : i * lds); };
      for (Index p = p0; p < p1; ++p)
        for (Index half = 0; half < W; half += 16) {
          const float* panel = panels + p * k * W + k0 * W + half;
          const float* init = bias ? bias + p * W + half : nullptr;
          float* cp = c + m0 * ldc + p * W + half;
          Index i = 0;
          for (; i + 6 <= mm; i += 6) gemm_tile_avx2<6, ByColumns>(row(i), lds, panel, kc, cp + i * ldc, ldc, init, acc);
          for (; i + 3 <= mm; i += 3) gemm_tile_avx2<3, ByColumns>(row(i), lds, panel, kc, cp + i * ldc, ldc, init, acc);
          for (; i < mm; ++i) gemm_tile_avx2<1, ByColumns>(row(i), lds, panel, kc, cp + i * ldc, ldc, init, acc);
        }
    }
  }
}

#pragma GCC diagnostic pop
#endif  // x86-64 with GCC or Clang

// Columns [c0, c0 + nc) of C (+)= A B (+ bias), through Eigen's product (sequential: the caller splits).
// A transposed operand, row-major, reads as the column-major matrix itself.
template <class T>
void eigen_columns(const T* a, Index lda, Layout a_layout, Index m, Index k, const T* b, Index ldb, Layout b_layout,
                   const T* bias, T* c, Index ldc, bool accumulate, Index c0, Index nc) {
  if (nc <= 0 || m <= 0) return;
  if (!accumulate)
    for (Index i = 0; i < m; ++i)
      for (Index j = 0; j < nc; ++j) c[i * ldc + c0 + j] = bias ? bias[c0 + j] : T(0);
  if (k <= 0) return;
  constexpr int Row = Eigen::RowMajor, Col = Eigen::ColMajor;
  const bool at = a_layout == Layout::transposed, bt = b_layout == Layout::transposed;
  const T* bc = bt ? b + c0 * ldb : b + c0;
  if (!at && !bt) gemm_accumulate<Row, Row>(m, nc, k, a, lda, bc, ldb, c + c0, ldc, T(1));
  if (!at && bt) gemm_accumulate<Row, Col>(m, nc, k, a, lda, bc, ldb, c + c0, ldc, T(1));
  if (at && !bt) gemm_accumulate<Col, Row>(m, nc, k, a, lda, bc, ldb, c + c0, ldc, T(1));
  if (at && bt) gemm_accumulate<Col, Col>(m, nc, k, a, lda, bc, ldb, c + c0, ldc, T(1));
}

}  // namespace detail

// C [m, n] (row stride ldc) = A [m, k] B + bias (bias [n] or nullptr), or C += A B when accumulate (bias
// ignored). A and B row-major with row strides lda, ldb, each as is or transposed (detail::Layout). No
// operand may alias C. kernel: this process's choice by default (core/cpu.hpp; avx512_bf16 computes with the
// fp32 AVX-512 tiles: training stays fp32); eigen, or T double, is Eigen's product.
template <class T>
void matmul(const T* a, Index lda, detail::Layout a_layout, Index m, Index k, const T* b, Index ldb,
            detail::Layout b_layout, Index n, const T* bias, T* c, Index ldc, bool accumulate,
            GemmKernel kernel = gemm_kernel()) {
  if (m <= 0 || n <= 0) return;
  if (!kernel_supported(kernel))
    throw ConfigError(std::string("matmul: this CPU cannot run the ") + kernel_name(kernel) + " kernel");
  const ForkJoin par(compute_threads());
  constexpr Index W = detail::kPanelWidth;
  if constexpr (std::is_same_v<T, float>) {
#if defined(__x86_64__) && defined(__GNUC__)
    const bool packed = kernel != GemmKernel::eigen && m >= detail::kMinPackedRows && n >= W && k > 0;
    if (packed) {
      const Index np = n / W;
      thread_local std::vector<float> panels;  // the calling thread's; the split's threads write disjoint panels
      if (panels.size() < static_cast<size_t>(np * W * k)) panels.resize(static_cast<size_t>(np * W * k));
      float* pb = panels.data();
      const bool by_columns = a_layout == detail::Layout::transposed;
      par.split(np, [&](Index p0, Index p1, int) {
        thread_local std::vector<float> abuf;
        detail::pack_b_panels(b, ldb, b_layout, k, p0, p1, pb);
        if (kernel == GemmKernel::avx2) {
          if (by_columns)
            detail::panels_product_avx2<true>(a, lda, m, k, pb, p0, p1, bias, c, ldc, accumulate, abuf);
          else
            detail::panels_product_avx2<false>(a, lda, m, k, pb, p0, p1, bias, c, ldc, accumulate, abuf);
        } else if (by_columns) {  // avx512, and avx512_bf16's CPU: training stays fp32
          detail::panels_product_avx512<true>(a, lda, m, k, pb, p0, p1, bias, c, ldc, accumulate, abuf);
        } else {
          detail::panels_product_avx512<false>(a, lda, m, k, pb, p0, p1, bias, c, ldc, accumulate, abuf);
        }
      });
      detail::eigen_columns(a, lda, a_layout, m, k, b, ldb, b_layout, bias, c, ldc, accumulate, np * W, n - np * W);
      return;
    }
#endif
  }
  (void)kernel;
  // Eigen's product on column chunks of a fixed width, split between the threads: Eigen's blocking (so the
  // order of a column's sum) follows the product's shape, and a chunk's shape never depends on the split.
  constexpr Index kChunk = 8 * W;
  const Index chunks = (n + kChunk - 1) / kChunk;
  par.split(chunks, [&](Index q0, Index q1, int) {
    for (Index q = q0; q < q1; ++q)
      detail::eigen_columns(a, lda, a_layout, m, k, b, ldb, b_layout, bias, c, ldc, accumulate, q * kChunk,
                            std::min(n, (q + 1) * kChunk) - q * kChunk);
  });
}

}  // namespace fcm::inline FCM_ABI
