// The packed-panel kernels behind Linear::forward_columns on the sampling path: y = x W^T + b for a weight
// re-laid once into 32-column panels (PackedWeight), one kernel per GemmKernel (core/cpu.hpp).
//
// Why the code is the same in every translation unit: each kernel is a function with a GCC/Clang target
// attribute ([[gnu::target("avx512f")]] and so on), so its instructions are those of its attribute, not of
// the translation unit's -m flags. A portable (-march=x86-64) unit and a -march=native unit compile
// identical kernel bodies, and the choice between them is made at run time (gemm_kernel()), so no
// instruction the CPU lacks is ever reached. (The ABI namespace still tells such units apart, because Eigen's
// own code does depend on the flags: core/abi.hpp.)
//
// Layouts (out a multiple of 32; panel p holds output columns [32p, 32p + 32)):
//   fp32 (avx2, avx512)  panels[p][k][j]        = W[32p + j][k]                         [out/32][in][32]
//   bf16 (avx512_bf16)   bf16[p][kp][j][e]      = bf16(W[32p + j][2kp + e]), 0 past in  [out/32][ceil(in/2)][32][2]
// The bf16 layout puts the two k of one VDPBF16PS lane side by side: lane j of a 512-bit load is column j's
// pair (k, k+1), and the activation pair (x[k], x[k+1]) is broadcast to every lane.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/cpu.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

namespace fcm::inline FCM_ABI {

// A Linear weight re-laid for one packed kernel (the layouts above). kernel == eigen: nothing packed (a
// double weight, out not a multiple of 32, no kernel on this CPU), and forward_columns uses Eigen's product.
// A copy of the weights, so only valid until they change (like MultiHeadAttention::KvCache).
template <class T>
struct PackedWeight {
  std::vector<T> panels;            // fp32 kernels
  std::vector<std::uint16_t> bf16;  // the bf16 kernel
  Index in = 0, out = 0;
  GemmKernel kernel = GemmKernel::eigen;
  bool empty() const { return kernel == GemmKernel::eigen; }
  std::size_t bytes() const { return panels.size() * sizeof(T) + bf16.size() * sizeof(std::uint16_t); }
};

namespace detail {

constexpr Index kPanelWidth = 32;

// float -> bfloat16 bits, rounded to nearest even (a NaN stays a NaN), as VCVTNE2PS2BF16 rounds.
inline std::uint16_t to_bf16(float f) {
  std::uint32_t u = 0;
  std::memcpy(&u, &f, sizeof u);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<std::uint16_t>((u >> 16) | 0x40u);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<std::uint16_t>(u >> 16);
}

inline float from_bf16(std::uint16_t b) {
  const std::uint32_t u = static_cast<std::uint32_t>(b) << 16;
  float f = 0;
  std::memcpy(&f, &u, sizeof f);
  return f;
}

#if defined(__x86_64__) && defined(__GNUC__)

// GCC 12's AVX-512 intrinsics pass `__m512 __Y = __Y` (an undefined vector) as the merge source of their
// unmasked forms, which -Wmaybe-uninitialized reports wherever they are inlined: a false positive.
#pragma GCC diagnostic push
#if !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#pragma GCC diagnostic ignored "-Wuninitialized"

// ---- AVX-512F, fp32 --------------------------------------------------------------------------------------
// y[r, 0..32) = (accumulate ? y : init) + sum_k x[r*ldx + k] p[k*32 + 0..32), r < R. init = bias or nullptr.
// R x 2 registers of accumulators, one broadcast of x and two loads of p per k: for R = 14, 28 of the 32
// zmm registers; Eigen's general kernel reached ~120 GFLOP/s at the flow head's shapes, this ~190.
// XByColumns: x is stored by columns instead, element (r, k) at x[k*ldx + r] (core/matmul.hpp's dy^T x).
template <int R, bool XByColumns = false>
[[gnu::target("avx512f")]] inline void gemm_tile_avx512(const float* x, Index ldx, const float* p, Index kc,
                                                        float* y, Index ldy, const float* init, bool accumulate) {
  __m512 acc[R][2];
  for (int r = 0; r < R; ++r) {
    if (accumulate) {
      acc[r][0] = _mm512_loadu_ps(y + r * ldy);
      acc[r][1] = _mm512_loadu_ps(y + r * ldy + 16);
    } else if (init) {
      acc[r][0] = _mm512_loadu_ps(init);
      acc[r][1] = _mm512_loadu_ps(init + 16);
    } else {
      acc[r][0] = acc[r][1] = _mm512_setzero_ps();
    }
  }
  for (Index k = 0; k < kc; ++k) {
    const __m512 b0 = _mm512_loadu_ps(p + k * 32), b1 = _mm512_loadu_ps(p + k * 32 + 16);
#pragma GCC unroll 14
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(XByColumns ? x[k * ldx + r] : x[r * ldx + k]);
      acc[r][0] = _mm512_fmadd_ps(a, b0, acc[r][0]);
      acc[r][1] = _mm512_fmadd_ps(a, b1, acc[r][1]);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(y + r * ldy, acc[r][0]);
    _mm512_storeu_ps(y + r * ldy + 16, acc[r][1]);
  }
}

// ---- AVX2 + FMA, fp32 ------------------------------------------------------------------------------------
// Half a panel: y[r, 0..16) over p's columns [0, 16) (p already offset to the half; the panel row stride
// stays 32). 16 ymm registers: R = 6 rows x 2 accumulators, two loads of p and one broadcast. XByColumns: as
// for gemm_tile_avx512.
template <int R, bool XByColumns = false>
[[gnu::target("avx2,fma")]] inline void gemm_tile_avx2(const float* x, Index ldx, const float* p, Index kc, float* y,
                                                       Index ldy, const float* init, bool accumulate) {
  __m256 acc[R][2];
  for (int r = 0; r < R; ++r) {
    if (accumulate) {
      acc[r][0] = _mm256_loadu_ps(y + r * ldy);
      acc[r][1] = _mm256_loadu_ps(y + r * ldy + 8);
    } else if (init) {
      acc[r][0] = _mm256_loadu_ps(init);
      acc[r][1] = _mm256_loadu_ps(init + 8);
    } else {
      acc[r][0] = acc[r][1] = _mm256_setzero_ps();
    }
  }
  for (Index k = 0; k < kc; ++k) {
    const __m256 b0 = _mm256_loadu_ps(p + k * 32), b1 = _mm256_loadu_ps(p + k * 32 + 8);
#pragma GCC unroll 6
    for (int r = 0; r < R; ++r) {
      const __m256 a = _mm256_set1_ps(XByColumns ? x[k * ldx + r] : x[r * ldx + k]);
      acc[r][0] = _mm256_fmadd_ps(a, b0, acc[r][0]);
      acc[r][1] = _mm256_fmadd_ps(a, b1, acc[r][1]);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm256_storeu_ps(y + r * ldy, acc[r][0]);
    _mm256_storeu_ps(y + r * ldy + 8, acc[r][1]);
  }
}

// ---- AVX-512 BF16 ----------------------------------------------------------------------------------------
// out[j] = bf16(x[2j]) | bf16(x[2j + 1]) << 16 for j < ceil(n / 2), x[n] taken as 0 when n is odd.
[[gnu::target("avx512f,avx512bf16")]] inline void to_bf16_pairs(const float* x, Index n, std::uint32_t* out) {
  Index i = 0;
  for (; i + 32 <= n; i += 32) {
    const __m512bh b = _mm512_cvtne2ps_pbh(_mm512_loadu_ps(x + i + 16), _mm512_loadu_ps(x + i));
    _mm512_storeu_si512(out + i / 2, (__m512i)b);
  }
  if (i < n) {
    const Index left = n - i;  // 1..31
    const auto lanes = [](Index c) { return static_cast<__mmask16>(c >= 16 ? 0xffff : (1u << c) - 1u); };
    const __m512 lo = _mm512_maskz_loadu_ps(lanes(left), x + i);
    const __m512 hi = _mm512_maskz_loadu_ps(lanes(left > 16 ? left - 16 : 0), x + i + 16);
    const __m512bh b = _mm512_cvtne2ps_pbh(hi, lo);
    _mm512_mask_storeu_epi32(out + i / 2, lanes((left + 1) / 2), (__m512i)b);
  }
}

// y[r, 0..32) = (accumulate ? y : init) + sum_kp (x pair kp of row r) . (panel pair kp of each column), with
// xb[r*ldxb + kp] the row's bf16 pairs and p the panel at its first pair (64 bf16 per pair row).
template <int R>
[[gnu::target("avx512f,avx512bf16")]] inline void gemm_tile_bf16(const std::uint32_t* xb, Index ldxb,
                                                                 const std::uint16_t* p, Index kpc, float* y,
                                                                 Index ldy, const float* init, bool accumulate) {
  __m512 acc[R][2];
  for (int r = 0; r < R; ++r) {
    if (accumulate) {
      acc[r][0] = _mm512_loadu_ps(y + r * ldy);
      acc[r][1] = _mm512_loadu_ps(y + r * ldy + 16);
    } else if (init) {
      acc[r][0] = _mm512_loadu_ps(init);
      acc[r][1] = _mm512_loadu_ps(init + 16);
    } else {
      acc[r][0] = acc[r][1] = _mm512_setzero_ps();
    }
  }
  for (Index kp = 0; kp < kpc; ++kp) {
    const __m512bh b0 = (__m512bh)_mm512_loadu_si512(p + kp * 64);
    const __m512bh b1 = (__m512bh)_mm512_loadu_si512(p + kp * 64 + 32);
#pragma GCC unroll 14
    for (int r = 0; r < R; ++r) {
      const __m512bh a = (__m512bh)_mm512_set1_epi32(static_cast<int>(xb[r * ldxb + kp]));
      acc[r][0] = _mm512_dpbf16_ps(acc[r][0], a, b0);
      acc[r][1] = _mm512_dpbf16_ps(acc[r][1], a, b1);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm512_storeu_ps(y + r * ldy, acc[r][0]);
    _mm512_storeu_ps(y + r * ldy + 16, acc[r][1]);
  }
}

// ---- drivers: columns [c0, c0 + nc) (multiples of 32) of y [m, out] (row stride ldy) = x [m, k] W^T + b ----
// Rows of x 4 KiB apart share L1 sets; 14 of them thrash the 12-way L1, so such x is copied per k-block
// into a buffer of row stride kc. k-blocks of 256 keep the panel slice and the x rows in L1/L2 for k > 512.
// The buffers are the calling thread's and only grow: no allocation once a size has been seen.
inline Index k_block(Index k) { return k <= 512 ? k : 256; }

[[gnu::target("avx512f")]] inline void packed_gemm_avx512(const float* x, Index ldx, Index m, Index k,
                                                          const PackedWeight<float>& w, const float* bias, float* y,
                                                          Index ldy, Index c0, Index nc) {
  const Index kc_max = k_block(k);
  const bool copy_x = (ldx % 1024) == 0;
  thread_local std::vector<float> xbuf;
  if (copy_x && xbuf.size() < static_cast<size_t>(m * kc_max)) xbuf.resize(static_cast<size_t>(m * kc_max));
  for (Index k0 = 0; k0 < k; k0 += kc_max) {
    const Index kc = std::min(kc_max, k - k0);
    const float* xs = x + k0;
    Index lds = ldx;
    if (copy_x) {
      for (Index i = 0; i < m; ++i) std::copy(x + i * ldx + k0, x + i * ldx + k0 + kc, xbuf.data() + i * kc);
      xs = xbuf.data();
      lds = kc;
    }
    for (Index c = c0; c < c0 + nc; c += kPanelWidth) {
      const float* panel = w.panels.data() + (c / kPanelWidth) * k * kPanelWidth + k0 * kPanelWidth;
      const float* init = bias ? bias + c : nullptr;
      const bool acc = k0 > 0;
      Index i = 0;
      for (; i + 14 <= m; i += 14) gemm_tile_avx512<14>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
      for (; i + 7 <= m; i += 7) gemm_tile_avx512<7>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
      for (; i + 2 <= m; i += 2) gemm_tile_avx512<2>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
      for (; i < m; ++i) gemm_tile_avx512<1>(xs + i * lds, lds, panel, kc, y + i * ldy + c, ldy, init, acc);
    }
  }
}

[[gnu::target("avx2,fma")]] inline void packed_gemm_avx2(const float* x, Index ldx, Index m, Index k,
                                                         const PackedWeight<float>& w, const float* bias, float* y,
                                                         Index ldy, Index c0, Index nc) {
  const Index kc_max = k_block(k);
  const bool copy_x = (ldx % 1024) == 0;
  thread_local std::vector<float> xbuf;
  if (copy_x && xbuf.size() < static_cast<size_t>(m * kc_max)) xbuf.resize(static_cast<size_t>(m * kc_max));
  for (Index k0 = 0; k0 < k; k0 += kc_max) {
    const Index kc = std::min(kc_max, k - k0);
    const float* xs = x + k0;
    Index lds = ldx;
    if (copy_x) {
      for (Index i = 0; i < m; ++i) std::copy(x + i * ldx + k0, x + i * ldx + k0 + kc, xbuf.data() + i * kc);
      xs = xbuf.data();
      lds = kc;
    }
    for (Index c = c0; c < c0 + nc; c += kPanelWidth)
      for (Index half = 0; half < kPanelWidth; half += 16) {
        const float* panel = w.panels.data() + (c / kPanelWidth) * k * kPanelWidth + k0 * kPanelWidth + half;
        const float* init = bias ? bias + c + half : nullptr;
        float* yc = y + c + half;
        const bool acc = k0 > 0;
        Index i = 0;
        for (; i + 6 <= m; i += 6) gemm_tile_avx2<6>(xs + i * lds, lds, panel, kc, yc + i * ldy, ldy, init, acc);
        for (; i + 3 <= m; i += 3) gemm_tile_avx2<3>(xs + i * lds, lds, panel, kc, yc + i * ldy, ldy, init, acc);
        for (; i < m; ++i) gemm_tile_avx2<1>(xs + i * lds, lds, panel, kc, yc + i * ldy, ldy, init, acc);
      }
  }
}

// x is rounded to bf16 pairs per k-block (always copied, so the 4 KiB aliasing of x rows cannot arise).
[[gnu::target("avx512f,avx512bf16")]] inline void packed_gemm_bf16(const float* x, Index ldx, Index m, Index k,
                                                                   const PackedWeight<float>& w, const float* bias,
                                                                   float* y, Index ldy, Index c0, Index nc) {
  const Index kc_max = k_block(k);  // even when k > 512, so only the last block can have an odd length
  const Index pairs = (k + 1) / 2, pairs_max = (kc_max + 1) / 2;
  thread_local std::vector<std::uint32_t> xb;
  if (xb.size() < static_cast<size_t>(m * pairs_max)) xb.resize(static_cast<size_t>(m * pairs_max));
  for (Index k0 = 0; k0 < k; k0 += kc_max) {
    const Index kc = std::min(kc_max, k - k0), kpc = (kc + 1) / 2;
    for (Index i = 0; i < m; ++i) to_bf16_pairs(x + i * ldx + k0, kc, xb.data() + i * kpc);
    for (Index c = c0; c < c0 + nc; c += kPanelWidth) {
      const std::uint16_t* panel = w.bf16.data() + ((c / kPanelWidth) * pairs + k0 / 2) * 2 * kPanelWidth;
      const float* init = bias ? bias + c : nullptr;
      const bool acc = k0 > 0;
      const std::uint32_t* xs = xb.data();
      Index i = 0;
      for (; i + 14 <= m; i += 14) gemm_tile_bf16<14>(xs + i * kpc, kpc, panel, kpc, y + i * ldy + c, ldy, init, acc);
      for (; i + 7 <= m; i += 7) gemm_tile_bf16<7>(xs + i * kpc, kpc, panel, kpc, y + i * ldy + c, ldy, init, acc);
      for (; i + 2 <= m; i += 2) gemm_tile_bf16<2>(xs + i * kpc, kpc, panel, kpc, y + i * ldy + c, ldy, init, acc);
      for (; i < m; ++i) gemm_tile_bf16<1>(xs + i * kpc, kpc, panel, kpc, y + i * ldy + c, ldy, init, acc);
    }
  }
}

#pragma GCC diagnostic pop

#endif  // x86-64 with GCC or Clang

// Columns [c0, c0 + nc) of y [m, w.out] (row stride ldy) = x [m, w.in] (row stride ldx) W^T + bias, by w's
// kernel. The caller checks the shapes (Linear::forward_columns) and that c0, nc are multiples of 32.
inline void packed_gemm(const float* x, Index ldx, Index m, const PackedWeight<float>& w, const float* bias,
                        float* y, Index ldy, Index c0, Index nc) {
#if defined(__x86_64__) && defined(__GNUC__)
  switch (w.kernel) {
    case GemmKernel::avx512: packed_gemm_avx512(x, ldx, m, w.in, w, bias, y, ldy, c0, nc); return;
    case GemmKernel::avx2: packed_gemm_avx2(x, ldx, m, w.in, w, bias, y, ldy, c0, nc); return;
    case GemmKernel::avx512_bf16: packed_gemm_bf16(x, ldx, m, w.in, w, bias, y, ldy, c0, nc); return;
    case GemmKernel::eigen: break;
  }
#else
  (void)x, (void)ldx, (void)m, (void)bias, (void)y, (void)ldy, (void)c0, (void)nc;
#endif
  throw std::logic_error(std::string("fcm::detail::packed_gemm: no packed kernel for ") + kernel_name(w.kernel));
}

}  // namespace detail

// W [out, in] (row-major, PyTorch's Linear layout) in the layout of `kernel`. Nothing is packed (kernel
// eigen) for double, for out not a multiple of 32, or for kernel eigen; a kernel this CPU cannot run is a
// ConfigError (running it would be an illegal instruction).
template <class T>
PackedWeight<T> pack_weight(const T* w, Index out, Index in, GemmKernel kernel) {
  PackedWeight<T> p;
  if (kernel == GemmKernel::eigen) return p;
  if (!kernel_supported(kernel))
    throw ConfigError(std::string("pack_weight: this CPU cannot run the ") + kernel_name(kernel) + " kernel");
  if constexpr (std::is_same_v<T, float>) {
    constexpr Index W = detail::kPanelWidth;
    if (out % W != 0 || in <= 0) return p;
    p.in = in;
    p.out = out;
    p.kernel = kernel;
    if (kernel == GemmKernel::avx512_bf16) {
      const Index pairs = (in + 1) / 2;
      p.bf16.assign(static_cast<size_t>(out / W * pairs * 2 * W), 0);
      for (Index panel = 0; panel < out / W; ++panel)
        for (Index j = 0; j < W; ++j) {
          const T* row = w + (panel * W + j) * in;
          std::uint16_t* dst = p.bf16.data() + panel * pairs * 2 * W + 2 * j;
          for (Index k = 0; k < in; ++k) dst[(k / 2) * 2 * W + (k % 2)] = detail::to_bf16(row[k]);
        }
    } else {
      p.panels.resize(static_cast<size_t>(out * in));
      for (Index panel = 0; panel < out / W; ++panel)
        for (Index j = 0; j < W; ++j) {
          const T* row = w + (panel * W + j) * in;
          T* dst = p.panels.data() + panel * in * W + j;
          for (Index k = 0; k < in; ++k) dst[k * W] = row[k];
        }
    }
  }
  return p;
}

}  // namespace fcm::inline FCM_ABI
