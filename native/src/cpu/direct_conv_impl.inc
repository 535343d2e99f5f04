// The direct (implicit-GEMM) forward convolution of kernels.h, for the vector units of one kernel set
// (included by kernels_impl.inc inside its namespace). No columns: 2 x L output pixels (two segments of L
// pixels of one row each) times a block of output channels are accumulated in registers, each weight broadcast
// against the L input pixels its tap reads from the caller's zero-padded band. Each output element is one FMA
// chain over k = (c, ky, kx) in order, from 0, so the result does not depend on how the caller cuts the bands.
#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>

#if defined(__AVX512F__)
// 32 zmm registers: 12 rows x 2 vectors of accumulators, 2 input vectors, 1 broadcast weight.
struct Simd {
  static constexpr int lanes = 16, rows = 12;
  using V = __m512;
  using M = __mmask16;
  static M mask(int lo, int hi) {  // lanes lo <= j < hi
    return hi <= lo ? M(0) : M(((1u << (hi - lo)) - 1u) << lo);
  }
  static V zero() { return _mm512_setzero_ps(); }
  static V set1(float a) { return _mm512_set1_ps(a); }
  static V load(const float* p) { return _mm512_loadu_ps(p); }
  static V load(M m, const float* p) { return _mm512_maskz_loadu_ps(m, p); }
  static V fmadd(V a, V b, V c) { return _mm512_fmadd_ps(a, b, c); }
  static void store(M m, float* p, V v) { _mm512_mask_storeu_ps(p, m, v); }
};
#else
// 16 ymm registers: 6 rows x 2 vectors of accumulators, 2 input vectors, 1 broadcast weight.
struct Simd {
  static constexpr int lanes = 8, rows = 6;
  using V = __m256;
  using M = __m256i;
  static M mask(int lo, int hi) {
    const __m256i j = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    return _mm256_and_si256(_mm256_cmpgt_epi32(j, _mm256_set1_epi32(lo - 1)), _mm256_cmpgt_epi32(_mm256_set1_epi32(hi), j));
  }
  static V zero() { return _mm256_setzero_ps(); }
  static V set1(float a) { return _mm256_set1_ps(a); }
  static V load(const float* p) { return _mm256_loadu_ps(p); }
  static V load(M m, const float* p) { return _mm256_maskload_ps(p, m); }
  static V fmadd(V a, V b, V c) { return _mm256_fmadd_ps(a, b, c); }
  static void store(M m, float* p, V v) { _mm256_maskstore_ps(p, m, v); }
};
#endif

inline int imin(int a, int b) { return a < b ? a : b; }

constexpr int kDirectMaxTaps = kDirectConvMaxK * kDirectConvMaxK;

// Rows [co0, co0 + MR) of two output segments (L pixels of one row each) starting at input offsets in0 / in1:
// acc[i][q] = sum over (c, t) of wp[c * taps + t][i] * xs[c, in_q + tap[t] ...].
template <int MR>
inline void direct_rows(const DirectConv& d, const int64_t* tap, int64_t in0, int64_t in1, float* out0,
                        float* out1, Simd::M mask0, Simd::M mask1, int co0) {
  const int taps = d.k * d.k;
  const int64_t K = int64_t(d.cin) * taps;
  Simd::V acc[MR][2];
  if (d.accumulate) {
    for (int i = 0; i < MR; ++i) {
      acc[i][0] = Simd::load(mask0, out0 + int64_t(co0 + i) * d.y_channel);
      acc[i][1] = out1 ? Simd::load(mask1, out1 + int64_t(co0 + i) * d.y_channel) : Simd::zero();
    }
  } else {
    for (int i = 0; i < MR; ++i) acc[i][0] = acc[i][1] = Simd::zero();
  }
  const float* a = d.wp + int64_t(co0) * K + int64_t(d.c0) * taps * MR;  // [K][MR] from k = c0 * taps
  const float* xc = d.xs;
  for (int c = d.c0; c < d.c1; ++c, xc += d.xs_channel) {
    for (int t = 0; t < taps; ++t, a += MR) {
      const Simd::V b0 = Simd::load(xc + in0 + tap[t]), b1 = Simd::load(xc + in1 + tap[t]);
#pragma GCC unroll 12
      for (int i = 0; i < MR; ++i) {
        const Simd::V w = Simd::set1(a[i]);
        acc[i][0] = Simd::fmadd(w, b0, acc[i][0]);
        acc[i][1] = Simd::fmadd(w, b1, acc[i][1]);
      }
    }
  }
  for (int i = 0; i < MR; ++i) {
    Simd::store(mask0, out0 + int64_t(co0 + i) * d.y_channel, acc[i][0]);
    if (out1) Simd::store(mask1, out1 + int64_t(co0 + i) * d.y_channel, acc[i][1]);
  }
}

inline void direct_block(const DirectConv& d, const int64_t* tap, int64_t in0, int64_t in1, float* out0,
                         float* out1, Simd::M mask0, Simd::M mask1, int co0, int mr) {
  switch (mr) {  // the last block may be narrower than Simd::rows
#define PERM_DIRECT_CASE(R)                                                                   \
  case R:                                                                                     \
    if constexpr (R <= Simd::rows) direct_rows<R>(d, tap, in0, in1, out0, out1, mask0, mask1, co0); \
    break;
    PERM_DIRECT_CASE(1) PERM_DIRECT_CASE(2) PERM_DIRECT_CASE(3) PERM_DIRECT_CASE(4) PERM_DIRECT_CASE(5)
    PERM_DIRECT_CASE(6) PERM_DIRECT_CASE(7) PERM_DIRECT_CASE(8) PERM_DIRECT_CASE(9) PERM_DIRECT_CASE(10)
    PERM_DIRECT_CASE(11) PERM_DIRECT_CASE(12)
#undef PERM_DIRECT_CASE
    default:
      break;
  }
}

// Output-channel blocks outside, segment pairs inside: one block's packed weights (rows x K) stay in cache
// while the band is read once per block.
void direct_conv(const DirectConv& d) {
  const int L = Simd::lanes, per_row = (d.wo + L - 1) / L;
  int64_t tap[kDirectMaxTaps];
  for (int ky = 0; ky < d.k; ++ky)
    for (int kx = 0; kx < d.k; ++kx) tap[ky * d.k + kx] = int64_t(ky) * d.xs_row + kx;
  const int64_t segments = int64_t(d.rows) * per_row;
  for (int co0 = 0; co0 < d.cout; co0 += Simd::rows) {
    const int mr = imin(Simd::rows, d.cout - co0);
    for (int64_t s0 = 0; s0 < segments; s0 += 2) {
      int64_t in[2] = {0, 0};
      float* out[2] = {nullptr, nullptr};
      Simd::M mask[2] = {Simd::mask(0, 0), Simd::mask(0, 0)};
      for (int q = 0; q < 2 && s0 + q < segments; ++q) {
        const int r = int((s0 + q) / per_row), ox0 = int((s0 + q) % per_row) * L;
        in[q] = int64_t(r) * d.xs_row + ox0;
        out[q] = d.y + int64_t(r) * d.wo + ox0;
        mask[q] = Simd::mask(0, imin(L, d.wo - ox0));
      }
      direct_block(d, tap, in[0], out[1] ? in[1] : in[0], out[0], out[1], mask[0], mask[1], co0, mr);
    }
  }
}

// ---- weight gradient (DirectConvWeight) ----
// Accumulators are vectors over pixel lanes: acc[i][kx] for R output channels x the K taps of one kernel row ky,
// reduced once per band. Registers: R * K accumulators, K input vectors, 1 gradient vector.
inline float hsum256(__m256 v) {
  __m128 a = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  a = _mm_add_ps(a, _mm_movehl_ps(a, a));
  a = _mm_add_ss(a, _mm_movehdup_ps(a));
  return _mm_cvtss_f32(a);
}
#if defined(__AVX512F__)
constexpr int kWeightRegs = 32;
inline float hsum(Simd::V v) {  // (GCC 12's _mm512_reduce_add_ps warns of an uninitialised register)
  const __m256 hi = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1));
  return hsum256(_mm256_add_ps(_mm512_castps512_ps256(v), hi));
}
#else
constexpr int kWeightRegs = 16;
inline float hsum(Simd::V v) { return hsum256(v); }
#endif
constexpr int weight_rows_for(int K) {
  const int r = (kWeightRegs - 4 - K) / K;  // 3 spare: the compiler then keeps the gradient vector in a register
  return r < 1 ? 1 : (r > 12 ? 12 : r);
}

// gw rows [co, co + R), input channel c, kernel row ky, over the whole band.
template <int K, int R>
inline void weight_block(const DirectConvWeight& d, int co, int c, int ky) {
  constexpr int L = Simd::lanes;
  Simd::V acc[R][K];
  for (int i = 0; i < R; ++i)
    for (int kx = 0; kx < K; ++kx) acc[i][kx] = Simd::zero();
  const float* xc = d.xs + int64_t(c - d.c0) * d.xs_channel + int64_t(ky) * d.xs_row;
  const float* g0 = d.gy + int64_t(co) * d.gy_channel;
  for (int r = 0; r < d.rows; ++r) {
    const float* xr = xc + int64_t(r) * d.xs_row;
    const float* gr = g0 + int64_t(r) * d.gy_row;
    for (int ox = 0; ox < d.wo; ox += L) {  // gradient lanes past wo are 0: their products vanish
      Simd::V xv[K];
#pragma GCC unroll 7
      for (int kx = 0; kx < K; ++kx) xv[kx] = Simd::load(xr + ox + kx);
#pragma GCC unroll 12
      for (int i = 0; i < R; ++i) {
        const Simd::V gv = Simd::load(gr + int64_t(i) * d.gy_channel + ox);
#pragma GCC unroll 7
        for (int kx = 0; kx < K; ++kx) acc[i][kx] = Simd::fmadd(gv, xv[kx], acc[i][kx]);
      }
    }
  }
  const int64_t Kw = int64_t(d.cin) * d.k * d.k;
  for (int i = 0; i < R; ++i) {
    float* w = d.gw + int64_t(co + i) * Kw + (int64_t(c) * d.k + ky) * d.k;
    for (int kx = 0; kx < K; ++kx) w[kx] += hsum(acc[i][kx]);
  }
}

// A block of n <= R rows (the last block of a call may be narrower).
template <int K, int R>
inline void weight_block_n(const DirectConvWeight& d, int co, int c, int ky, int n) {
  if constexpr (R > 1) {
    if (n < R) return weight_block_n<K, R - 1>(d, co, c, ky, n);
  }
  weight_block<K, R>(d, co, c, ky);
}

template <int K>
void weight_k(const DirectConvWeight& d) {
  constexpr int R = weight_rows_for(K);
  for (int co = d.co0; co < d.co1; co += R) {
    const int n = imin(R, d.co1 - co);
    for (int c = d.c0; c < d.c1; ++c)
      for (int ky = 0; ky < K; ++ky) weight_block_n<K, R>(d, co, c, ky, n);
  }
}

void direct_conv_weight(const DirectConvWeight& d) {
  switch (d.k) {
    case 1: return weight_k<1>(d);
    case 2: return weight_k<2>(d);
    case 3: return weight_k<3>(d);
    case 4: return weight_k<4>(d);
    case 5: return weight_k<5>(d);
    case 6: return weight_k<6>(d);
    case 7: return weight_k<7>(d);
    default: return;  // k > kDirectConvMaxK never reaches a direct kernel
  }
}
static_assert(kDirectConvMaxK == 7, "direct_conv_weight's switch covers k = 1 .. 7");

constexpr DirectConvFn kDirectConv = &direct_conv;
constexpr DirectConvWeightFn kDirectConvWeight = &direct_conv_weight;
constexpr int kDirectConvRows = Simd::rows, kDirectConvLanes = Simd::lanes;
#else
constexpr DirectConvFn kDirectConv = nullptr;  // SSE4.2 and generic: the im2col path
constexpr DirectConvWeightFn kDirectConvWeight = nullptr;
constexpr int kDirectConvRows = 0, kDirectConvLanes = 0;
#endif
