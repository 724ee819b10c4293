// A matrix product for the inference hot paths that allocates nothing once it has seen its sizes.
//
// Eigen's `dst.noalias() = a * b` packs its operands into buffers that it takes from the heap whenever they
// exceed EIGEN_STACK_ALLOCATION_LIMIT (128 KB): at d 512 that is every Linear product of the flow head, on
// every solver step. gemm_accumulate runs the same Eigen kernel (GeneralMatrixMatrix.h: packing + gebp,
// sequential, so the caller's thread split stays the only parallelism) with packing buffers owned by the
// calling thread that only ever grow. Raising EIGEN_STACK_ALLOCATION_LIMIT instead would change Eigen's
// inline functions in one translation unit and not in another (docs/decisions.md, the ODR note).
//
// This uses Eigen's internal level-3 interface, which is not a public API: it is used only for the Eigen
// versions it was checked with (3.3 through 3.4.x, Debian's is 3.4.0). Any other version takes
// gemm_accumulate_public, the same product through Eigen's public API, which is correct but allocates its
// packing buffers like any Eigen product. Both are checked against Eigen's operator* in
// tests/flow_perf_path_test.cpp.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"

#include <Eigen/Core>

#include <cstddef>
#include <vector>

namespace fcm::inline FCM_ABI::detail {

// C [m, n] (row-major, row stride ldc) += alpha * A B through Eigen's public API (see gemm_accumulate).
template <int AOrder, int BOrder, class T>
void gemm_accumulate_public(Index m, Index n, Index k, const T* a, Index lda, const T* b, Index ldb, T* c,
                            Index ldc, T alpha) {
  if (m == 0 || n == 0 || k == 0) return;
  using Stride = Eigen::OuterStride<>;
  constexpr int Dyn = Eigen::Dynamic;
  const Eigen::Map<const Eigen::Matrix<T, Dyn, Dyn, AOrder>, 0, Stride> am(a, m, k, Stride(lda));
  const Eigen::Map<const Eigen::Matrix<T, Dyn, Dyn, BOrder>, 0, Stride> bm(b, k, n, Stride(ldb));
  Eigen::Map<Eigen::Matrix<T, Dyn, Dyn, Eigen::RowMajor>, 0, Stride> cm(c, m, n, Stride(ldc));
  cm.noalias() += alpha * (am * bm);
}

#if EIGEN_VERSION_AT_LEAST(3, 3, 0) && !EIGEN_VERSION_AT_LEAST(3, 4, 90)
template <class T>
class OwnedGemmBlocking : public Eigen::internal::level3_blocking<T, T> {
 public:
  OwnedGemmBlocking(T* a, T* b, Index mc, Index nc, Index kc) {
    this->m_blockA = a;
    this->m_blockB = b;
    this->m_mc = mc;
    this->m_nc = nc;
    this->m_kc = kc;
  }
};

// C [m, n] (row-major, row stride ldc) += alpha * A B with A [m, k] and B [k, n] read through a pointer and a
// stride in the given storage orders (Eigen::RowMajor / Eigen::ColMajor): element (i, p) of a row-major A is
// a[i * lda + p], of a column-major A a[p * lda + i].
template <int AOrder, int BOrder, class T>
void gemm_accumulate(Index m, Index n, Index k, const T* a, Index lda, const T* b, Index ldb, T* c, Index ldc,
                     T alpha) {
  if (m == 0 || n == 0 || k == 0) return;
  // Eigen runs a row-major product as the transposed column-major one: its "rows" are our n, "cols" our m.
  Index kc = k, mc = n, nc = m;
  Eigen::internal::computeProductBlockingSizes<T, T, 1>(kc, mc, nc, Index(1));
  using Buffer = std::vector<T, Eigen::aligned_allocator<T>>;
  thread_local Buffer pack_a, pack_b;
  const auto need_a = static_cast<std::size_t>(kc * mc), need_b = static_cast<std::size_t>(kc * nc);
  if (pack_a.size() < need_a) pack_a.resize(need_a);
  if (pack_b.size() < need_b) pack_b.resize(need_b);
  OwnedGemmBlocking<T> blocking(pack_a.data(), pack_b.data(), mc, nc, kc);
  Eigen::internal::general_matrix_matrix_product<Index, T, AOrder, false, T, BOrder, false, Eigen::RowMajor,
                                                 1>::run(m, n, k, a, lda, b, ldb, c, 1, ldc, alpha, blocking,
                                                         nullptr);
}
#else
template <int AOrder, int BOrder, class T>
void gemm_accumulate(Index m, Index n, Index k, const T* a, Index lda, const T* b, Index ldb, T* c, Index ldc,
                     T alpha) {
  gemm_accumulate_public<AOrder, BOrder>(m, n, k, a, lda, b, ldb, c, ldc, alpha);
}
#endif

}  // namespace fcm::detail
