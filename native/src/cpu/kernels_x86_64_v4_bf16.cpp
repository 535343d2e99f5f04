// The bfloat16 direct convolution of kernels.h (Bf16KernelTable), compiled with -march=x86-64-v4 -mavx512bf16
// and used only where the CPU has AVX512-BF16 (dispatch.cpp). Each output element is one chain of
// vdpbf16ps over (channel pair, tap) in order, from 0: two bf16 products per float32 lane and step, summed in
// float32. The inputs and weights are rounded to bfloat16 (round to nearest even) as they are packed.
// No Eigen and no std:: templates here (cmake/check_kernel_symbols.cmake).
#include <immintrin.h>

#include "kernels.h"

namespace perm::cpu::x86_64_v4_bf16 {
namespace {

constexpr int kLanes = 16, kRows = 12;  // 12 rows x 2 vectors of accumulators, 2 inputs, 1 broadcast weight
constexpr int kMaxTaps = kDirectConvMaxK * kDirectConvMaxK;

inline int imin(int a, int b) { return a < b ? a : b; }

// float32 -> bfloat16 bits, round to nearest even (finite inputs; a NaN stays a NaN).
inline uint32_t bf16_bits(float f) {
  uint32_t u;
  __builtin_memcpy(&u, &f, 4);
  if ((u & 0x7f800000u) == 0x7f800000u && (u & 0x007fffffu)) return (u >> 16) | 0x40u;
  return (u + 0x7fffu + ((u >> 16) & 1u)) >> 16;
}
inline uint32_t pair_bits(float lo, float hi) { return bf16_bits(lo) | (bf16_bits(hi) << 16); }

void pack_weights(const float* w, int cout, int cin, int k, int64_t block, uint32_t* wp) {
  const int taps = k * k, pairs = (cin + 1) / 2;
  const int64_t K = int64_t(cin) * taps, Kp = int64_t(pairs) * taps, co0 = block * kRows;
  const int r = imin(kRows, int(cout - co0));
  uint32_t* dst = wp + co0 * Kp;
  for (int p = 0; p < pairs; ++p)
    for (int t = 0; t < taps; ++t)
      for (int i = 0; i < r; ++i) {
        const float* row = w + (co0 + i) * K;
        const float lo = row[int64_t(2 * p) * taps + t];
        const float hi = 2 * p + 1 < cin ? row[int64_t(2 * p + 1) * taps + t] : 0.f;
        dst[(int64_t(p) * taps + t) * r + i] = pair_bits(lo, hi);
      }
}

void pad_band(const Bf16Band& b) {
  const int in_rows = b.rows + b.k - 1;
  const __m512 zero = _mm512_setzero_ps();
  for (int p = b.p0; p < b.p1; ++p) {
    const int c_lo = 2 * p, c_hi = 2 * p + 1;
    const float* x0 = b.x + int64_t(c_lo) * b.h * b.w;
    const float* x1 = c_hi < b.cin ? b.x + int64_t(c_hi) * b.h * b.w : nullptr;
    const float s0 = b.scale ? b.scale[c_lo] : 1.f, s1 = x1 && b.scale ? b.scale[c_hi] : 1.f;
    const __m512 v0 = _mm512_set1_ps(s0), v1 = _mm512_set1_ps(s1);
    for (int r = 0; r < in_rows; ++r) {
      uint32_t* d = b.xs + int64_t(p - b.p0) * b.channel + int64_t(r) * b.row;
      const int iy = b.oy0 - b.pad + r;
      if (iy < 0 || iy >= b.h) {
        for (int64_t j = 0; j < b.row; ++j) d[j] = 0;
        continue;
      }
      for (int j = 0; j < b.pad; ++j) d[j] = 0;
      const float* a0 = x0 + int64_t(iy) * b.w;
      const float* a1 = x1 ? x1 + int64_t(iy) * b.w : nullptr;
      int j = 0;
      for (; j + kLanes <= b.w; j += kLanes) {
        const __m512 lo = _mm512_mul_ps(_mm512_loadu_ps(a0 + j), v0);
        const __m512 hi = a1 ? _mm512_mul_ps(_mm512_loadu_ps(a1 + j), v1) : zero;
        // cvtne2ps_pbh(a, b): b's 16 values in the low 256 bits, a's in the high; unpack interleaves them
        // into (lo, hi) pairs per 32-bit lane.
        const __m512i packed = (__m512i)_mm512_cvtne2ps_pbh(hi, lo);
        const __m256i l16 = _mm512_castsi512_si256(packed), h16 = _mm512_extracti64x4_epi64(packed, 1);
        const __m512i l32 = _mm512_cvtepu16_epi32(l16), h32 = _mm512_cvtepu16_epi32(h16);
        _mm512_storeu_si512(d + b.pad + j, _mm512_or_si512(l32, _mm512_slli_epi32(h32, 16)));
      }
      for (; j < b.w; ++j) d[b.pad + j] = pair_bits(a0[j] * s0, a1 ? a1[j] * s1 : 0.f);
      for (int64_t q = b.pad + b.w; q < b.row; ++q) d[q] = 0;
    }
  }
}

template <int MR>
inline void conv_rows(const DirectConvBf16& d, const int64_t* tap, int64_t in0, int64_t in1, float* out0,
                      float* out1, __mmask16 mask0, __mmask16 mask1, int co0) {
  const int taps = d.k * d.k;
  const int64_t Kp = int64_t((d.cin + 1) / 2) * taps;
  __m512 acc[MR][2];
  if (d.accumulate) {
    for (int i = 0; i < MR; ++i) {
      acc[i][0] = _mm512_maskz_loadu_ps(mask0, out0 + int64_t(co0 + i) * d.y_channel);
      acc[i][1] = out1 ? _mm512_maskz_loadu_ps(mask1, out1 + int64_t(co0 + i) * d.y_channel) : _mm512_setzero_ps();
    }
  } else {
    for (int i = 0; i < MR; ++i) acc[i][0] = acc[i][1] = _mm512_setzero_ps();
  }
  const uint32_t* a = d.wp + int64_t(co0) * Kp + int64_t(d.p0) * taps * MR;  // [pairs][taps][MR]
  const uint32_t* xp = d.xs;
  for (int p = d.p0; p < d.p1; ++p, xp += d.xs_channel) {
    for (int t = 0; t < taps; ++t, a += MR) {
      const __m512bh b0 = (__m512bh)_mm512_loadu_si512(xp + in0 + tap[t]);
      const __m512bh b1 = (__m512bh)_mm512_loadu_si512(xp + in1 + tap[t]);
#pragma GCC unroll 12
      for (int i = 0; i < MR; ++i) {
        const __m512bh w = (__m512bh)_mm512_set1_epi32(int(a[i]));
        acc[i][0] = _mm512_dpbf16_ps(acc[i][0], w, b0);
        acc[i][1] = _mm512_dpbf16_ps(acc[i][1], w, b1);
      }
    }
  }
  for (int i = 0; i < MR; ++i) {
    _mm512_mask_storeu_ps(out0 + int64_t(co0 + i) * d.y_channel, mask0, acc[i][0]);
    if (out1) _mm512_mask_storeu_ps(out1 + int64_t(co0 + i) * d.y_channel, mask1, acc[i][1]);
  }
}

inline void conv_block(const DirectConvBf16& d, const int64_t* tap, int64_t in0, int64_t in1, float* out0,
                       float* out1, __mmask16 mask0, __mmask16 mask1, int co0, int mr) {
  switch (mr) {  // the last block may be narrower than kRows
#define PERM_BF16_CASE(R) \
  case R:                 \
    conv_rows<R>(d, tap, in0, in1, out0, out1, mask0, mask1, co0); \
    break;
    PERM_BF16_CASE(1) PERM_BF16_CASE(2) PERM_BF16_CASE(3) PERM_BF16_CASE(4) PERM_BF16_CASE(5) PERM_BF16_CASE(6)
    PERM_BF16_CASE(7) PERM_BF16_CASE(8) PERM_BF16_CASE(9) PERM_BF16_CASE(10) PERM_BF16_CASE(11) PERM_BF16_CASE(12)
#undef PERM_BF16_CASE
    default:
      break;
  }
}

inline __mmask16 lanes_below(int n) { return n >= kLanes ? __mmask16(0xffff) : __mmask16((1u << n) - 1u); }

void direct_conv(const DirectConvBf16& d) {
  const int per_row = (d.wo + kLanes - 1) / kLanes;
  int64_t tap[kMaxTaps];
  for (int ky = 0; ky < d.k; ++ky)
    for (int kx = 0; kx < d.k; ++kx) tap[ky * d.k + kx] = int64_t(ky) * d.xs_row + kx;
  const int64_t segments = int64_t(d.rows) * per_row;
  for (int co0 = 0; co0 < d.cout; co0 += kRows) {
    const int mr = imin(kRows, d.cout - co0);
    for (int64_t s0 = 0; s0 < segments; s0 += 2) {
      int64_t in[2] = {0, 0};
      float* out[2] = {nullptr, nullptr};
      __mmask16 mask[2] = {0, 0};
      for (int q = 0; q < 2 && s0 + q < segments; ++q) {
        const int r = int((s0 + q) / per_row), ox0 = int((s0 + q) % per_row) * kLanes;
        in[q] = int64_t(r) * d.xs_row + ox0;
        out[q] = d.y + int64_t(r) * d.wo + ox0;
        mask[q] = lanes_below(d.wo - ox0);
      }
      conv_block(d, tap, in[0], out[1] ? in[1] : in[0], out[0], out[1], mask[0], mask[1], co0, mr);
    }
  }
}

}  // namespace

extern const Bf16KernelTable bf16_table;
const Bf16KernelTable bf16_table = {"x86-64-v4 + AVX512-BF16", &pack_weights, &pad_band, &direct_conv, kRows, kLanes};

}  // namespace perm::cpu::x86_64_v4_bf16
