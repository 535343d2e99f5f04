// Private: the hot numeric kernels, compiled once per instruction set (kernels_<isa>.cpp) and chosen at run
// time from the CPU (dispatch.cpp). Everything else in the library is built for the baseline (x86-64-v2), so
// a module built here runs on any x86-64 CPU of the last fifteen years, and the GEMMs still use AVX2+FMA or
// AVX-512 where the CPU has them.
//
// The kernels are serial: callers split the work over OpenMP threads in fixed tiles (determinism: the same
// kernel set gives the same bits for any thread count).
#pragma once

#include <cstdint>

namespace perm::cpu {

// Row-major single-precision GEMM:  C = alpha * op(A) * op(B)  (+ C when accumulate).
//   op(A) is M by K: A stored M by K (lda >= K), or K by M when trans_a (lda >= M).
//   op(B) is K by N: B stored K by N (ldb >= N), or N by K when trans_b (ldb >= K).
//   C is M by N with row stride ldc >= N; it must not alias A or B.
using SgemmFn = void (*)(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, float alpha,
                         const float* A, int64_t lda, const float* B, int64_t ldb, float* C, int64_t ldc,
                         bool accumulate);

// y[i] = gain * softplus(x[i]) = gain * (max(x, 0) + log1p(exp(-|x|))), n elements (x may equal y).
using SoftplusFn = void (*)(const float* x, float* y, int64_t n, float gain);

// Direct forward convolution of one band of output rows of one sample, stride 1, over input channels [c0, c1),
// from an input band the caller has zero-padded: y[co, r, ox] (+)= sum over c in [c0, c1), ky, kx of
// W[co, c, ky, kx] * xs[c - c0, r + ky, ox + kx] for r < rows, ox < wo (+= when accumulate, else =). xs holds
// rows + k - 1 rows per channel, each at least direct_conv_lanes * ceil(wo / lanes) + k - 1 floats (the lanes
// past wo read finite values and are not stored). wp holds all of W packed in blocks of `direct_conv_rows` output
// channels (the last block may have fewer): block co0 is W[co0 .. co0 + r, :] stored [K][r] at wp + co0 * K,
// K = cin * k * k. Each output element is one FMA chain over k from 0 (continued from y when accumulating: the
// same floats), so the result does not depend on how the caller cuts the rows into bands or the channels into
// blocks.
constexpr int kDirectConvMaxK = 7;
struct DirectConv {
  int cin, cout, k;
  int rows, wo;
  int c0, c1;          // input channels of this call
  bool accumulate;     // continue the sums already in y (channels before c0)
  const float* xs;     // padded input band of channels [c0, c1)
  int64_t xs_row, xs_channel;  // its row and channel strides (floats)
  const float* wp;     // packed weights (above)
  float* y;            // the band's first output row of channel 0
  int64_t y_channel;   // output channel stride (floats); rows are wo apart
};
using DirectConvFn = void (*)(const DirectConv& d);

// Direct weight gradient of a stride-1 convolution over one band of output rows of one sample:
// gw[co, c, ky, kx] += sum over r < rows, ox < wo of gy[co, r, ox] * xs[c - c0, r + ky, ox + kx] for co in
// [co0, co1), c in [c0, c1); xs is a band as DirectConv reads it; gy a band of the gradient with rows of
// gy_row >= lanes * ceil(wo / lanes) floats, zero past wo; gw [cout, cin * k * k] row-major. Per element one float is added per call: the band's sum,
// FMA chains over the band's pixels in a fixed order (lanes, then rows), so the result does not depend on how
// the caller splits the output channels; it depends on the bands.
struct DirectConvWeight {
  int cin, k;
  int rows, wo;
  int co0, co1;        // output channels of this call
  int c0, c1;          // input channels of this call (of the band)
  const float* xs;     // padded input band of channels [c0, c1)
  int64_t xs_row, xs_channel;
  const float* gy;     // the band's first row of output channel 0
  int64_t gy_row, gy_channel;  // its row and channel strides (floats)
  float* gw;
};
using DirectConvWeightFn = void (*)(const DirectConvWeight& d);

struct KernelTable {
  const char* isa;  // "x86-64-v4" (AVX-512), "x86-64-v3" (AVX2+FMA), "x86-64-v2" (SSE4.2) or "generic"
  SgemmFn sgemm;
  SoftplusFn softplus;
  DirectConvFn direct_conv;  // null where the set has none (SSE4.2, generic): convolutions use im2col + sgemm
  int direct_conv_rows;      // output channels per packed weight block
  int direct_conv_lanes;     // output pixels per vector: rows narrower than this are left to im2col
  DirectConvWeightFn direct_conv_weight;  // null with direct_conv
};

// bfloat16 direct convolution (kernels_x86_64_v4_bf16.cpp, CPUs with AVX512-BF16): the same bands and blocks
// as DirectConv, but over pairs of input channels, each pair's two values rounded to bfloat16 (to nearest even)
// and held in one 32-bit word (channel 2p in the low half, 2p + 1 in the high half; a missing last channel is 0).
// Sums in float32, one chain over (pair, tap) in order per output element: the result does not depend on the
// bands either. Relative error ~2^-9 per product: for inference where measured to be harmless.
struct Bf16Band {        // pad_band: the zero-padded band of output rows [oy0, oy0 + rows), pairs [p0, p1)
  const float* x;        // one sample [cin, h, w]
  const float* scale;    // per input channel (the modulation x * s) or null
  int cin, h, w, k, pad;
  int oy0, rows, p0, p1;
  int64_t row, channel;  // the band's row and pair strides (32-bit words); row >= lanes * ceil(wo / lanes) + k - 1
  uint32_t* xs;
};
struct DirectConvBf16 {
  int cin, cout, k;
  int rows, wo;
  int p0, p1;          // input channel pairs of this call
  bool accumulate;     // continue the sums already in y (pairs before p0)
  const uint32_t* xs;  // padded band of pairs [p0, p1) (pad_band)
  int64_t xs_row, xs_channel;
  const uint32_t* wp;  // packed weights: block co0 of `rows` output channels is [pairs][taps][r] at wp + co0 * Kp
  float* y;
  int64_t y_channel;
};
struct Bf16KernelTable {
  const char* isa;
  // W [cout, cin * k * k] float32 into block `block` of the packed layout above (Kp = ceil(cin / 2) * k * k).
  void (*pack_weights)(const float* w, int cout, int cin, int k, int64_t block, uint32_t* wp);
  void (*pad_band)(const Bf16Band& b);
  void (*direct_conv)(const DirectConvBf16& d);
  int rows, lanes;
};
// The bfloat16 kernels when the CPU (and OS) has AVX512-BF16 and the AVX-512 set is the one in use; else null.
const Bf16KernelTable* bf16_kernels();

// The table in use: the best one the CPU (and its operating system) supports, or the one PERM_ISA names
// (x86-64-v2 / v3 / v4 / generic; a set the CPU cannot run is refused with an error on first use).
const KernelTable& kernels();

}  // namespace perm::cpu
