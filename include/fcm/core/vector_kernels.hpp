// The sampling path's non-GEMM hot spots with the same run-time kernel choice as the packed products
// (core/cpu.hpp, core/packed_gemm.hpp): one attention head (scores, softmax, the mix of values) and the tanh
// GELU of the MLP. Without them a portable build runs these through Eigen's SSE2 code: at the paper's size
// they were 17% of a block there against 9% in a -march=native build (docs/benchmarks.md).
//
// Each function takes the GemmKernel of the network's packed weights: avx512 (also for avx512_bf16, whose
// bf16 is for the weight products only) and avx2 run the code below; eigen is the caller's own path. Like the
// packed kernels they carry GCC/Clang target attributes, so they are the same code under any -m flags.
//
// exp is Cephes' single-precision polynomial (the one Eigen's pexp uses): |error| <= 2 ulp on [-87, 88].
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/cpu.hpp"
#include "fcm/core/tensor.hpp"

#include <algorithm>
#include <cmath>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

namespace fcm::inline FCM_ABI::detail {

// Whether attend_head_kernel runs for this kernel and head width (else the caller uses Eigen's path):
// 16 floats per zmm, 8 per ymm, at most 16 accumulators.
inline bool attention_kernel_fits(GemmKernel k, Index head_dim) {
  if (k == GemmKernel::avx512 || k == GemmKernel::avx512_bf16) return head_dim % 16 == 0 && head_dim <= 256;
  if (k == GemmKernel::avx2) return head_dim % 8 == 0 && head_dim <= 128;
  return false;
}

#if defined(__x86_64__) && defined(__GNUC__)

// GCC 12's AVX-512 intrinsics pass `__m512 __Y = __Y` (an undefined vector) as the merge source of their
// unmasked forms, which -Wmaybe-uninitialized reports wherever they are inlined: a false positive.
#pragma GCC diagnostic push
#if !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#pragma GCC diagnostic ignored "-Wuninitialized"

constexpr float kExpHi = 88.3762626647949f, kExpLo = -88.3762626647949f, kLog2e = 1.44269504088896341f;
constexpr float kExpC1 = 0.693359375f, kExpC2 = -2.12194440e-4f;
constexpr float kExpP[6] = {1.9875691500e-4f, 1.3981999507e-3f, 8.3334519073e-3f,
                            4.1665795894e-2f, 1.6666665459e-1f, 5.0000001201e-1f};
constexpr float kGeluC = 0.7978845608028654f;  // sqrt(2 / pi)

[[gnu::target("avx512f")]] inline __m512 exp_avx512(__m512 x) {
  x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(kExpLo)), _mm512_set1_ps(kExpHi));
  // The masked form with an explicit source: GCC's unmasked one passes an undefined vector, which warns.
  const __m512 t = _mm512_fmadd_ps(x, _mm512_set1_ps(kLog2e), _mm512_set1_ps(0.5f));
  const __m512 fx = _mm512_mask_roundscale_ps(t, __mmask16(0xffff), t, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
  x = _mm512_fnmadd_ps(fx, _mm512_set1_ps(kExpC1), x);
  x = _mm512_fnmadd_ps(fx, _mm512_set1_ps(kExpC2), x);
  const __m512 z = _mm512_mul_ps(x, x);
  __m512 y = _mm512_set1_ps(kExpP[0]);
  for (int i = 1; i < 6; ++i) y = _mm512_fmadd_ps(y, x, _mm512_set1_ps(kExpP[i]));
  y = _mm512_add_ps(_mm512_fmadd_ps(y, z, x), _mm512_set1_ps(1.0f));
  const __m512i e = _mm512_slli_epi32(_mm512_add_epi32(_mm512_cvtps_epi32(fx), _mm512_set1_epi32(127)), 23);
  return _mm512_mul_ps(y, _mm512_castsi512_ps(e));
}

[[gnu::target("avx2,fma")]] inline __m256 exp_avx2(__m256 x) {
  x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(kExpLo)), _mm256_set1_ps(kExpHi));
  const __m256 fx = _mm256_floor_ps(_mm256_fmadd_ps(x, _mm256_set1_ps(kLog2e), _mm256_set1_ps(0.5f)));
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(kExpC1), x);
  x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(kExpC2), x);
  const __m256 z = _mm256_mul_ps(x, x);
  __m256 y = _mm256_set1_ps(kExpP[0]);
  for (int i = 1; i < 6; ++i) y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(kExpP[i]));
  y = _mm256_add_ps(_mm256_fmadd_ps(y, z, x), _mm256_set1_ps(1.0f));
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(fx), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(e));
}

// ---- tanh GELU: x sigmoid(2 sqrt(2/pi) (x + 0.044715 x^3)) = 0.5 x (1 + tanh(...)), in place ------------------
[[gnu::target("avx512f")]] inline void gelu_tanh_lanes_avx512(float* p, __mmask16 m) {
  const __m512 v = _mm512_maskz_loadu_ps(m, p);
  const __m512 u = _mm512_mul_ps(_mm512_set1_ps(-2.0f * kGeluC),
                                 _mm512_fmadd_ps(_mm512_mul_ps(_mm512_set1_ps(0.044715f), v), _mm512_mul_ps(v, v), v));
  _mm512_mask_storeu_ps(p, m, _mm512_div_ps(v, _mm512_add_ps(_mm512_set1_ps(1.0f), exp_avx512(u))));
}

[[gnu::target("avx512f")]] inline void gelu_tanh_avx512(float* x, Index n) {
  Index i = 0;
  for (; i + 16 <= n; i += 16) gelu_tanh_lanes_avx512(x + i, 0xffff);
  if (i < n) gelu_tanh_lanes_avx512(x + i, static_cast<__mmask16>((1u << (n - i)) - 1u));
}

[[gnu::target("avx2,fma")]] inline void gelu_tanh_avx2(float* x, Index n) {
  Index i = 0;
  for (; i + 8 <= n; i += 8) {
    const __m256 v = _mm256_loadu_ps(x + i);
    const __m256 u = _mm256_mul_ps(_mm256_set1_ps(-2.0f * kGeluC),
                                   _mm256_fmadd_ps(_mm256_mul_ps(_mm256_set1_ps(0.044715f), v), _mm256_mul_ps(v, v), v));
    _mm256_storeu_ps(x + i, _mm256_div_ps(v, _mm256_add_ps(_mm256_set1_ps(1.0f), exp_avx2(u))));
  }
  for (; i < n; ++i) x[i] = x[i] / (1.0f + std::exp(-2.0f * kGeluC * (x[i] + 0.044715f * x[i] * x[i] * x[i])));
}

// ---- one attention head ------------------------------------------------------------------------------------
// o[q0 + i, col .. col + hd) = softmax_j(scale q_i . k_j) v_j over i < lq, j < lk, where q_i, k_j, v_j are the
// head's columns [col, col + hd) of rows q0 + i / k0 + j (row strides ldq, ldk, ldv, ldo). K is transposed
// into kt [hd][lkp] (lkp: lk rounded up to the vector width, zero past lk) so that the scores of one query
// are whole-vector FMAs; the scores rows of a block of query rows live in s [R][lkp].
template <int W>
struct AttentionScratch {
  std::vector<float> kt, s;
  Index lkp = 0;
  void size(Index hd, Index lk) {
    lkp = (lk + W - 1) / W * W;
    if (kt.size() < static_cast<size_t>(hd * lkp)) kt.resize(static_cast<size_t>(hd * lkp));
    if (s.size() < static_cast<size_t>(4 * lkp)) s.resize(static_cast<size_t>(4 * lkp));  // R <= 4 rows
  }
  void transpose(const float* k, Index ldk, Index k0, Index lk, Index col, Index hd) {
    for (Index j = 0; j < lk; ++j) {
      const float* row = k + (k0 + j) * ldk + col;
      for (Index d = 0; d < hd; ++d) kt[static_cast<size_t>(d * lkp + j)] = row[d];
    }
    for (Index d = 0; d < hd; ++d)
      for (Index j = lk; j < lkp; ++j) kt[static_cast<size_t>(d * lkp + j)] = 0.0f;
  }
};

// The pieces work on R query rows at once with their vector counts as template arguments: R independent
// accumulator chains hide the FMA latency (one row alone was latency-bound), and an accumulator array indexed
// by compile-time counts stays in registers (indexed by a run-time count it lives on the stack).
// s[r][c*16 ..] = scale * q_r . kt[:, c*16 ..] for NC vectors from chunk c0 (s rows lkp apart).
template <int R, int NC>
[[gnu::target("avx512f")]] inline void scores_avx512(const float* q, Index ldq, const float* kt, Index lkp, Index hd,
                                                     Index c0, float scale, float* s) {
  __m512 acc[R][NC];
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < NC; ++c) acc[r][c] = _mm512_setzero_ps();
  for (Index d = 0; d < hd; ++d) {
    const float* kd = kt + d * lkp + c0 * 16;
    __m512 b[NC];
    for (int c = 0; c < NC; ++c) b[c] = _mm512_loadu_ps(kd + c * 16);
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(q[r * ldq + d]);
      for (int c = 0; c < NC; ++c) acc[r][c] = _mm512_fmadd_ps(a, b[c], acc[r][c]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < NC; ++c)
      _mm512_storeu_ps(s + r * lkp + (c0 + c) * 16, _mm512_mul_ps(acc[r][c], _mm512_set1_ps(scale)));
}

// o_r[0 .. VC*16) = inv[r] * sum_j s[r][j] v_j.
template <int R, int VC>
[[gnu::target("avx512f")]] inline void mix_avx512(const float* s, Index lkp, const float* v, Index ldv, Index lk,
                                                  const float* inv, float* o, Index ldo) {
  __m512 acc[R][VC];
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < VC; ++c) acc[r][c] = _mm512_setzero_ps();
  for (Index j = 0; j < lk; ++j) {
    const float* vj = v + j * ldv;
    __m512 b[VC];
    for (int c = 0; c < VC; ++c) b[c] = _mm512_loadu_ps(vj + c * 16);
    for (int r = 0; r < R; ++r) {
      const __m512 p = _mm512_set1_ps(s[r * lkp + j]);
      for (int c = 0; c < VC; ++c) acc[r][c] = _mm512_fmadd_ps(p, b[c], acc[r][c]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < VC; ++c) _mm512_storeu_ps(o + r * ldo + c * 16, _mm512_mul_ps(acc[r][c], _mm512_set1_ps(inv[r])));
}

// Horizontal max / sum through memory (GCC's reduce intrinsics pass undefined vectors, which warn); once per row.
[[gnu::target("avx512f")]] inline float hmax_avx512(__m512 v) {
  alignas(64) float lanes[16];
  _mm512_store_ps(lanes, v);
  return *std::max_element(lanes, lanes + 16);
}
[[gnu::target("avx512f")]] inline float hsum_avx512(__m512 v) {
  alignas(64) float lanes[16];
  _mm512_store_ps(lanes, v);
  float s = 0.0f;
  for (float x : lanes) s += x;
  return s;
}

// s row (lkp floats) <- softmax over its first lk entries, padded lanes 0; returns 1 / the sum of exps.
[[gnu::target("avx512f")]] inline float softmax_row_avx512(float* s, Index lkp, Index lk) {
  const Index chunks = lkp / 16;
  const __mmask16 tail = static_cast<__mmask16>(lk % 16 == 0 ? 0xffff : (1u << (lk % 16)) - 1u);
  __m512 mx = _mm512_set1_ps(-INFINITY);
  for (Index c = 0; c < chunks; ++c)
    mx = _mm512_mask_max_ps(mx, c + 1 == chunks ? tail : __mmask16(0xffff), mx, _mm512_loadu_ps(s + c * 16));
  const __m512 m = _mm512_set1_ps(hmax_avx512(mx));
  __m512 sum = _mm512_setzero_ps();
  for (Index c = 0; c < chunks; ++c) {
    const __mmask16 live = c + 1 == chunks ? tail : __mmask16(0xffff);
    const __m512 e = _mm512_maskz_mov_ps(live, exp_avx512(_mm512_sub_ps(_mm512_loadu_ps(s + c * 16), m)));
    _mm512_storeu_ps(s + c * 16, e);
    sum = _mm512_add_ps(sum, e);
  }
  return 1.0f / hsum_avx512(sum);
}

template <int R, int VC>
[[gnu::target("avx512f")]] inline void attend_block_avx512(const float* q, Index ldq, const float* v, Index ldv, Index lk,
                                                           Index hd, float scale, float* o, Index ldo, const float* kt,
                                                           Index lkp, float* s) {
  const Index chunks = lkp / 16;
  Index c0 = 0;
  for (; c0 + 4 <= chunks; c0 += 4) scores_avx512<R, 4>(q, ldq, kt, lkp, hd, c0, scale, s);
  for (; c0 < chunks; ++c0) scores_avx512<R, 1>(q, ldq, kt, lkp, hd, c0, scale, s);
  float inv[R];
  for (int r = 0; r < R; ++r) inv[r] = softmax_row_avx512(s + r * lkp, lkp, lk);
  mix_avx512<R, VC>(s, lkp, v, ldv, lk, inv, o, ldo);
}

// Rows by blocks of R (R x VC accumulators in the mix, at most 16 of the 32 zmm registers), then one by one.
template <int VC>
[[gnu::target("avx512f")]] inline void attend_rows_avx512(const float* q, Index ldq, Index lq, const float* v,
                                                          Index ldv, Index lk, Index hd, float scale, float* o,
                                                          Index ldo, const float* kt, Index lkp, float* s) {
  constexpr int R = VC <= 4 ? 4 : VC <= 8 ? 2 : 1;
  Index i = 0;
  for (; i + R <= lq; i += R)
    attend_block_avx512<R, VC>(q + i * ldq, ldq, v, ldv, lk, hd, scale, o + i * ldo, ldo, kt, lkp, s);
  for (; i < lq; ++i) attend_block_avx512<1, VC>(q + i * ldq, ldq, v, ldv, lk, hd, scale, o + i * ldo, ldo, kt, lkp, s);
}

[[gnu::target("avx512f")]] inline void attend_head_avx512(const float* q, Index ldq, Index q0, Index lq, const float* k,
                                                          Index ldk, const float* v, Index ldv, Index k0, Index lk,
                                                          Index col, Index hd, float scale, float* o, Index ldo) {
  thread_local AttentionScratch<16> sc;
  sc.size(hd, lk);
  sc.transpose(k, ldk, k0, lk, col, hd);
  const float* qh = q + q0 * ldq + col;
  const float* vh = v + k0 * ldv + col;
  float* oh = o + q0 * ldo + col;
  const float* kt = sc.kt.data();
  float* s = sc.s.data();
  switch (hd / 16) {  // attention_kernel_fits: 1 .. 16 vectors
#define FCM_DETAIL_ATTEND(n) \
  case n: attend_rows_avx512<n>(qh, ldq, lq, vh, ldv, lk, hd, scale, oh, ldo, kt, sc.lkp, s); break;
    FCM_DETAIL_ATTEND(1) FCM_DETAIL_ATTEND(2) FCM_DETAIL_ATTEND(3) FCM_DETAIL_ATTEND(4) FCM_DETAIL_ATTEND(5)
    FCM_DETAIL_ATTEND(6) FCM_DETAIL_ATTEND(7) FCM_DETAIL_ATTEND(8) FCM_DETAIL_ATTEND(9) FCM_DETAIL_ATTEND(10)
    FCM_DETAIL_ATTEND(11) FCM_DETAIL_ATTEND(12) FCM_DETAIL_ATTEND(13) FCM_DETAIL_ATTEND(14) FCM_DETAIL_ATTEND(15)
    FCM_DETAIL_ATTEND(16)
#undef FCM_DETAIL_ATTEND
    default: break;
  }
}

[[gnu::target("avx2,fma")]] inline float hmax_avx2(__m256 v) {
  __m128 m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  m = _mm_max_ps(m, _mm_movehl_ps(m, m));
  m = _mm_max_ss(m, _mm_shuffle_ps(m, m, 1));
  return _mm_cvtss_f32(m);
}

[[gnu::target("avx2,fma")]] inline float hsum_avx2(__m256 v) {
  __m128 m = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  m = _mm_add_ps(m, _mm_movehl_ps(m, m));
  m = _mm_add_ss(m, _mm_shuffle_ps(m, m, 1));
  return _mm_cvtss_f32(m);
}

template <int R, int NC>
[[gnu::target("avx2,fma")]] inline void scores_avx2(const float* q, Index ldq, const float* kt, Index lkp, Index hd,
                                                    Index c0, float scale, float* s) {
  __m256 acc[R][NC];
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < NC; ++c) acc[r][c] = _mm256_setzero_ps();
  for (Index d = 0; d < hd; ++d) {
    const float* kd = kt + d * lkp + c0 * 8;
    __m256 b[NC];
    for (int c = 0; c < NC; ++c) b[c] = _mm256_loadu_ps(kd + c * 8);
    for (int r = 0; r < R; ++r) {
      const __m256 a = _mm256_set1_ps(q[r * ldq + d]);
      for (int c = 0; c < NC; ++c) acc[r][c] = _mm256_fmadd_ps(a, b[c], acc[r][c]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < NC; ++c)
      _mm256_storeu_ps(s + r * lkp + (c0 + c) * 8, _mm256_mul_ps(acc[r][c], _mm256_set1_ps(scale)));
}

template <int R, int VC>
[[gnu::target("avx2,fma")]] inline void mix_avx2(const float* s, Index lkp, const float* v, Index ldv, Index lk,
                                                 const float* inv, float* o, Index ldo) {
  __m256 acc[R][VC];
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < VC; ++c) acc[r][c] = _mm256_setzero_ps();
  for (Index j = 0; j < lk; ++j) {
    const float* vj = v + j * ldv;
    for (int r = 0; r < R; ++r) {
      const __m256 p = _mm256_set1_ps(s[r * lkp + j]);
      for (int c = 0; c < VC; ++c) acc[r][c] = _mm256_fmadd_ps(p, _mm256_loadu_ps(vj + c * 8), acc[r][c]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < VC; ++c) _mm256_storeu_ps(o + r * ldo + c * 8, _mm256_mul_ps(acc[r][c], _mm256_set1_ps(inv[r])));
}

[[gnu::target("avx2,fma")]] inline float softmax_row_avx2(float* s, Index lkp, Index lk) {
  const Index chunks = lkp / 8;
  // The padded lanes of the last score vector: -inf before the max, 0 after the exp.
  alignas(32) float lane_live[8];
  for (Index l = 0; l < 8; ++l) lane_live[l] = (lk % 8 == 0 || l < lk % 8) ? 1.0f : 0.0f;
  const __m256 live_last = _mm256_cmp_ps(_mm256_load_ps(lane_live), _mm256_setzero_ps(), _CMP_NEQ_OQ);
  __m256 mx = _mm256_set1_ps(-INFINITY);
  for (Index c = 0; c < chunks; ++c) {
    __m256 x = _mm256_loadu_ps(s + c * 8);
    if (c + 1 == chunks) x = _mm256_blendv_ps(_mm256_set1_ps(-INFINITY), x, live_last);
    mx = _mm256_max_ps(mx, x);
  }
  const __m256 m = _mm256_set1_ps(hmax_avx2(mx));
  __m256 sum = _mm256_setzero_ps();
  for (Index c = 0; c < chunks; ++c) {
    __m256 e = exp_avx2(_mm256_sub_ps(_mm256_loadu_ps(s + c * 8), m));
    if (c + 1 == chunks) e = _mm256_and_ps(e, live_last);
    _mm256_storeu_ps(s + c * 8, e);
    sum = _mm256_add_ps(sum, e);
  }
  return 1.0f / hsum_avx2(sum);
}

// 16 ymm registers: the scores of R rows take R x 4 accumulators; the mix takes R x VC, so with more than 4
// vectors per head (R x VC > 8) it runs row by row.
template <int R, int VC>
[[gnu::target("avx2,fma")]] inline void attend_block_avx2(const float* q, Index ldq, const float* v, Index ldv, Index lk,
                                                          Index hd, float scale, float* o, Index ldo, const float* kt,
                                                          Index lkp, float* s) {
  const Index chunks = lkp / 8;
  Index c0 = 0;
  for (; c0 + 4 <= chunks; c0 += 4) scores_avx2<R, 4>(q, ldq, kt, lkp, hd, c0, scale, s);
  for (; c0 < chunks; ++c0) scores_avx2<R, 1>(q, ldq, kt, lkp, hd, c0, scale, s);
  float inv[R];
  for (int r = 0; r < R; ++r) inv[r] = softmax_row_avx2(s + r * lkp, lkp, lk);
  if constexpr (R * VC <= 8) {
    mix_avx2<R, VC>(s, lkp, v, ldv, lk, inv, o, ldo);
  } else {
    for (int r = 0; r < R; ++r) mix_avx2<1, VC>(s + r * lkp, lkp, v, ldv, lk, inv + r, o + r * ldo, ldo);
  }
}

template <int VC>
[[gnu::target("avx2,fma")]] inline void attend_rows_avx2(const float* q, Index ldq, Index lq, const float* v, Index ldv,
                                                         Index lk, Index hd, float scale, float* o, Index ldo,
                                                         const float* kt, Index lkp, float* s) {
  constexpr int R = 2;
  Index i = 0;
  for (; i + R <= lq; i += R)
    attend_block_avx2<R, VC>(q + i * ldq, ldq, v, ldv, lk, hd, scale, o + i * ldo, ldo, kt, lkp, s);
  for (; i < lq; ++i) attend_block_avx2<1, VC>(q + i * ldq, ldq, v, ldv, lk, hd, scale, o + i * ldo, ldo, kt, lkp, s);
}

[[gnu::target("avx2,fma")]] inline void attend_head_avx2(const float* q, Index ldq, Index q0, Index lq, const float* k,
                                                         Index ldk, const float* v, Index ldv, Index k0, Index lk,
                                                         Index col, Index hd, float scale, float* o, Index ldo) {
  thread_local AttentionScratch<8> sc;
  sc.size(hd, lk);
  sc.transpose(k, ldk, k0, lk, col, hd);
  const float* qh = q + q0 * ldq + col;
  const float* vh = v + k0 * ldv + col;
  float* oh = o + q0 * ldo + col;
  const float* kt = sc.kt.data();
  float* s = sc.s.data();
  switch (hd / 8) {  // attention_kernel_fits: 1 .. 16 vectors
#define FCM_DETAIL_ATTEND(n) \
  case n: attend_rows_avx2<n>(qh, ldq, lq, vh, ldv, lk, hd, scale, oh, ldo, kt, sc.lkp, s); break;
    FCM_DETAIL_ATTEND(1) FCM_DETAIL_ATTEND(2) FCM_DETAIL_ATTEND(3) FCM_DETAIL_ATTEND(4) FCM_DETAIL_ATTEND(5)
    FCM_DETAIL_ATTEND(6) FCM_DETAIL_ATTEND(7) FCM_DETAIL_ATTEND(8) FCM_DETAIL_ATTEND(9) FCM_DETAIL_ATTEND(10)
    FCM_DETAIL_ATTEND(11) FCM_DETAIL_ATTEND(12) FCM_DETAIL_ATTEND(13) FCM_DETAIL_ATTEND(14) FCM_DETAIL_ATTEND(15)
    FCM_DETAIL_ATTEND(16)
#undef FCM_DETAIL_ATTEND
    default: break;
  }
}

#pragma GCC diagnostic pop

#endif  // x86-64 with GCC or Clang

// out[i] = exp(in[i]), i < n, by kernel (the exp the kernels below use; tests check its accuracy); false:
// not run (kernel eigen or no x86 kernels).
inline bool exp_kernel(GemmKernel kernel, const float* in, float* out, Index n);

#if defined(__x86_64__) && defined(__GNUC__)
[[gnu::target("avx512f")]] inline void exp_avx512_n(const float* in, float* out, Index n) {
  Index i = 0;
  for (; i + 16 <= n; i += 16) _mm512_storeu_ps(out + i, exp_avx512(_mm512_loadu_ps(in + i)));
  if (i < n) {
    const auto m = static_cast<__mmask16>((1u << (n - i)) - 1u);
    _mm512_mask_storeu_ps(out + i, m, exp_avx512(_mm512_maskz_loadu_ps(m, in + i)));
  }
}
[[gnu::target("avx2,fma")]] inline void exp_avx2_n(const float* in, float* out, Index n) {
  Index i = 0;
  for (; i + 8 <= n; i += 8) _mm256_storeu_ps(out + i, exp_avx2(_mm256_loadu_ps(in + i)));
  alignas(32) float tail[8] = {};
  if (i < n) {
    std::copy(in + i, in + n, tail);
    _mm256_store_ps(tail, exp_avx2(_mm256_load_ps(tail)));
    std::copy(tail, tail + (n - i), out + i);
  }
}
#endif

inline bool exp_kernel(GemmKernel kernel, const float* in, float* out, Index n) {
#if defined(__x86_64__) && defined(__GNUC__)
  if (kernel == GemmKernel::avx512 || kernel == GemmKernel::avx512_bf16) {
    exp_avx512_n(in, out, n);
    return true;
  }
  if (kernel == GemmKernel::avx2) {
    exp_avx2_n(in, out, n);
    return true;
  }
#else
  (void)kernel, (void)in, (void)out, (void)n;
#endif
  return false;
}

// rows x cols of a row-major block (row stride ld) <- tanh GELU, by kernel; false: not run (kernel eigen or no
// x86 kernels), the caller applies its own.
inline bool gelu_tanh_rows(GemmKernel kernel, float* x, Index rows, Index cols, Index ld) {
#if defined(__x86_64__) && defined(__GNUC__)
  if (kernel == GemmKernel::avx512 || kernel == GemmKernel::avx512_bf16) {
    for (Index r = 0; r < rows; ++r) gelu_tanh_avx512(x + r * ld, cols);
    return true;
  }
  if (kernel == GemmKernel::avx2) {
    for (Index r = 0; r < rows; ++r) gelu_tanh_avx2(x + r * ld, cols);
    return true;
  }
#else
  (void)kernel, (void)x, (void)rows, (void)cols, (void)ld;
#endif
  return false;
}

// One head by kernel (see attend_head_avx512); false: not run (attention_kernel_fits says no).
inline bool attend_head_kernel(GemmKernel kernel, const float* q, Index ldq, Index q0, Index lq, const float* k,
                               Index ldk, const float* v, Index ldv, Index k0, Index lk, Index col, Index hd,
                               float scale, float* o, Index ldo) {
  if (!attention_kernel_fits(kernel, hd) || lq == 0 || lk == 0) return false;
#if defined(__x86_64__) && defined(__GNUC__)
  if (kernel == GemmKernel::avx2)
    attend_head_avx2(q, ldq, q0, lq, k, ldk, v, ldv, k0, lk, col, hd, scale, o, ldo);
  else
    attend_head_avx512(q, ldq, q0, lq, k, ldk, v, ldv, k0, lk, col, hd, scale, o, ldo);
  return true;
#else
  (void)q, (void)ldq, (void)q0, (void)k, (void)ldk, (void)v, (void)ldv, (void)k0, (void)col, (void)scale, (void)o, (void)ldo;
  return false;
#endif
}

}  // namespace fcm::inline FCM_ABI::detail
