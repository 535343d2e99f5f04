// im2col + GEMM convolution kernels (see conv_core.h for the determinism contract).
#include "conv_core.h"

#ifdef _OPENMP  // the fuzzers build without OpenMP
#include <omp.h>
#endif

#include <algorithm>
#include <stdexcept>
#include <string>
#include <vector>

#include "../cpu/kernels.h"
#include "perm/nn/module.h"

namespace perm::nn::detail {

namespace {

inline int64_t ceil_div(int64_t a, int64_t b) { return a >= 0 ? (a + b - 1) / b : -((-a) / b); }


// Input-channel block for the backward kernels (parallel over channel blocks).
int channel_block(int cin) { return std::clamp(cin / 8, 1, 32); }

// The calling thread's scratch buffers, one per use, at least n floats, 64-byte aligned (whole-vector rows load
// without crossing cache lines), kept between calls. Every user writes all it reads (im2col writes the padding
// zeros; the backward GEMM overwrites), so they are never cleared: a fresh zeroed vector per call cost ~4 % of the
// compact full M in memset. Per thread, since G -> F and D may run convolutions on two threads at once; per use,
// since one convolution holds several at a time (a direct backward packs weights while holding its flipped
// kernel).
enum class Scratch {
  columns,           // im2col columns (~2 MB: see pixel_chunk), or a direct kernel's padded input band
  packed_weights,    // the direct convolution's packed weights (the threads of the caller's region fill it)
  adjoint_weights,   // the data gradient's turned kernel
  weight_grad_band,  // the direct weight gradient's band of the output gradient
  count
};
float* thread_scratch(Scratch use, size_t n) {
  thread_local std::vector<float> bufs[size_t(Scratch::count)];
  std::vector<float>& b = bufs[size_t(use)];
  if (b.size() < n + 16) b.resize(n + 16);
  const uintptr_t p = reinterpret_cast<uintptr_t>(b.data());
  return b.data() + ((64 - p % 64) % 64) / sizeof(float);
}
float* column_scratch(size_t n) { return thread_scratch(Scratch::columns, n); }

// Visit, for channel c, kernel tap (ky,kx) and output pixels [p0,p1), the runs of output pixels of one
// output row: fn(dst_offset, iy_valid, src_row, j_lo, j_hi, run, ix0) where output pixel j of the run
// reads input column ix0 + j*stride (valid for j in [j_lo,j_hi)).
template <class Fn>
inline void for_runs(const ConvGeom& g, int ky, int kx, int64_t p0, int64_t p1, Fn&& fn) {
  const int s = g.stride;
  int64_t p = p0;
  while (p < p1) {
    int oy = int(p / g.wo), ox = int(p % g.wo);
    int run = int(std::min<int64_t>(g.wo - ox, p1 - p));
    int iy = oy * s - g.pad + ky;
    int ix0 = ox * s - g.pad + kx;
    bool row_ok = iy >= 0 && iy < g.h;
    int j_lo = 0, j_hi = 0;
    if (row_ok) {
      j_lo = int(std::clamp<int64_t>(ceil_div(-ix0, s), 0, run));
      j_hi = int(std::clamp<int64_t>(ceil_div(int64_t(g.w) - ix0, s), 0, run));
      if (j_hi < j_lo) j_hi = j_lo;
    }
    fn(p - p0, row_ok, iy, j_lo, j_hi, run, ix0);
    p += run;
  }
}

// col [(c-c0)*k*k + ky*k + kx, p-p0] = x[c, iy, ix] (0 outside); times scale[c] when scale is given.
void im2col(const ConvGeom& g, const float* x, int c0, int c1, int64_t p0, int64_t p1, float* col,
            const float* scale = nullptr) {
  const int64_t L = p1 - p0;
  const int s = g.stride;
  for (int c = c0; c < c1; ++c) {
    const float* xp = x + int64_t(c) * g.in_plane();
    const float sc = scale ? scale[c] : 1.f;
    for (int ky = 0; ky < g.k; ++ky)
      for (int kx = 0; kx < g.k; ++kx) {
        float* dst = col + (int64_t(c - c0) * g.k * g.k + ky * g.k + kx) * L;
        for_runs(g, ky, kx, p0, p1, [&](int64_t off, bool row_ok, int iy, int j_lo, int j_hi, int run, int ix0) {
          float* d = dst + off;
          if (!row_ok) {
            std::fill(d, d + run, 0.f);
            return;
          }
          const float* src = xp + int64_t(iy) * g.w + ix0;
          std::fill(d, d + j_lo, 0.f);
          // x * 1.f is x, bit for bit (NaN, inf and -0 included): one loop serves both.
          if (s == 1)
            for (int j = j_lo; j < j_hi; ++j) d[j] = src[j] * sc;
          else
            for (int j = j_lo; j < j_hi; ++j) d[j] = src[int64_t(j) * s] * sc;
          std::fill(d + j_hi, d + run, 0.f);
        });
      }
  }
}

// Adjoint of im2col: x[c, iy, ix] += col[...]. Taps are visited in a fixed order.
void col2im(const ConvGeom& g, const float* col, int c0, int c1, int64_t p0, int64_t p1, float* x) {
  const int64_t L = p1 - p0;
  const int s = g.stride;
  for (int c = c0; c < c1; ++c) {
    float* xp = x + int64_t(c) * g.in_plane();
    for (int ky = 0; ky < g.k; ++ky)
      for (int kx = 0; kx < g.k; ++kx) {
        const float* srcc = col + (int64_t(c - c0) * g.k * g.k + ky * g.k + kx) * L;
        for_runs(g, ky, kx, p0, p1, [&](int64_t off, bool row_ok, int iy, int j_lo, int j_hi, int, int ix0) {
          if (!row_ok) return;
          const float* sv = srcc + off;
          float* d = xp + int64_t(iy) * g.w + ix0;
          if (s == 1)
            for (int j = j_lo; j < j_hi; ++j) d[j] += sv[j];
          else
            for (int j = j_lo; j < j_hi; ++j) d[int64_t(j) * s] += sv[j];
        });
      }
  }
}

}  // namespace

// Pixel chunk of a tile: keeps a K x chunk column buffer around 2 MB (cache-friendly) but >= 128 wide
// so the GEMM stays efficient. Small images (one sample: the compact networks' 8²-64² layers) are cut into
// an even number of >= 64-wide chunks, at least 4, so two threads share them evenly. The chunking depends on
// the geometry only, never on the thread count (the floats must not either).
int64_t pixel_chunk(int64_t K, int64_t P) {
  int64_t c = (int64_t(1) << 19) / std::max<int64_t>(K, 1);
  c = std::max<int64_t>(128, c / 64 * 64);
  int64_t chunks = (P + c - 1) / c;
  if (chunks < 4) chunks = 4;
  if (chunks % 2) ++chunks;
  c = std::min(c, std::max<int64_t>(64, (P + chunks - 1) / chunks + 63) / 64 * 64);
  return std::min(c, P);
}

ConvGeom ConvGeom::make(int cin, int h, int w, int cout, int k, int stride, int pad) {
  if (cin <= 0 || cout <= 0 || h <= 0 || w <= 0 || k <= 0 || stride <= 0 || pad < 0)
    throw std::invalid_argument("conv: invalid geometry (channels " + std::to_string(cin) + "->" +
                                std::to_string(cout) + ", size " + std::to_string(h) + "x" +
                                std::to_string(w) + ", k " + std::to_string(k) + ", stride " +
                                std::to_string(stride) + ", pad " + std::to_string(pad) + ")");
  ConvGeom g;
  g.cin = cin, g.h = h, g.w = w, g.cout = cout, g.k = k, g.stride = stride, g.pad = pad;
  int64_t ho = (int64_t(h) + 2 * pad - k), wo = (int64_t(w) + 2 * pad - k);
  if (ho < 0 || wo < 0)
    throw std::invalid_argument("conv: kernel " + std::to_string(k) + " larger than the padded input " +
                                std::to_string(h) + "x" + std::to_string(w));
  g.ho = int(ho / stride + 1);
  g.wo = int(wo / stride + 1);
  return g;
}

bool conv_runs_direct(const ConvGeom& g) {
  const cpu::KernelTable& kt = cpu::kernels();
  return kt.direct_conv && g.stride == 1 && !conv_is_pointwise(g) && g.k <= cpu::kDirectConvMaxK &&
         g.wo >= kt.direct_conv_lanes;
}

namespace {

// W [cout, K] into the kernel's blocks of `rows` output channels, each [K][r] (cpu::DirectConv).
void pack_direct_weights(const ConvGeom& g, const float* wm, int rows, int64_t block, float* wp) {
  const int64_t K = g.K(), co0 = block * rows;
  const int r = int(std::min<int64_t>(rows, g.cout - co0));
  const float* src = wm + co0 * K;
  float* dst = wp + co0 * K;
  for (int64_t k = 0; k < K; ++k)
    for (int i = 0; i < r; ++i) dst[k * r + i] = src[int64_t(i) * K + k];
}

// The zero-padded input band of output rows [oy0, oy0 + rows), channels [c0, c1): xs[c - c0, r, j] =
// x[c, oy0 - pad + r, j - pad] (* scale[c]), 0 outside the image, for r < rows + k - 1 and j < row (the kernel's
// lanes past wo read zeros).
void pad_band(const ConvGeom& g, const float* x, const float* scale, int oy0, int rows, int c0, int c1, int64_t row,
              int64_t channel, float* xs) {
  const int in_rows = rows + g.k - 1;
  for (int c = c0; c < c1; ++c) {
    const float* xp = x + int64_t(c) * g.in_plane();
    const float sc = scale ? scale[c] : 1.f;  // x * 1.f is x, bit for bit
    for (int r = 0; r < in_rows; ++r) {
      float* d = xs + int64_t(c - c0) * channel + int64_t(r) * row;
      const int iy = oy0 - g.pad + r;
      if (iy < 0 || iy >= g.h) {
        std::fill(d, d + row, 0.f);
        continue;
      }
      const float* src = xp + int64_t(iy) * g.w;
      std::fill(d, d + g.pad, 0.f);
      for (int j = 0; j < g.w; ++j) d[g.pad + j] = src[j] * sc;
      std::fill(d + g.pad + g.w, d + row, 0.f);
    }
  }
}

// How conv_forward_direct cuts one sample (from the geometry only; the floats do not depend on it).
struct DirectPlan {
  int64_t row = 0, channel = 0;  // the padded band's row and channel strides (floats)
  int band = 1;                  // output rows per tile
  int cblock = 1;                // input channels per kernel call
};

// row_multiple: the row stride rounded up to a multiple of it after the band is chosen (the direct weight
// gradient's whole-cache-line rows; the band and channel blocks stay those of the forward plan).
DirectPlan direct_plan(const ConvGeom& g, int lanes, int row_multiple = 1) {
  constexpr int64_t kBandBytes = int64_t(1) << 19;  // ~512 KB of padded input per kernel call: L2-resident
  DirectPlan p;
  // Every lane of a row's last segment inside the row; the channel stride is padded by 16 floats so that
  // channels do not fall on the same cache sets (a 256² plane is 2^18 bytes).
  p.row = (g.wo + lanes - 1) / lanes * lanes + g.k - 1;
  const int most = std::max(1, (g.ho + 3) / 4);  // at least 4 tiles per sample for the threads
  const int64_t all_rows = kBandBytes / (int64_t(g.cin) * p.row * int64_t(sizeof(float))) - (g.k - 1);
  if (all_rows >= std::min(4, most)) {
    // All channels in one call: the band is read once per block of output channels.
    p.band = int(std::min<int64_t>(all_rows, most));
    p.cblock = g.cin;
  } else {
    // Wide layers: blocks of input channels over taller bands, so that each block of packed weights serves
    // more pixels; the sums go on in y from block to block.
    p.band = std::min(8, most);
    p.cblock = int(std::clamp<int64_t>(kBandBytes / (int64_t(p.band + g.k - 1) * p.row * int64_t(sizeof(float))), 1,
                                       g.cin));
  }
  p.row = (p.row + row_multiple - 1) / row_multiple * row_multiple;
  p.channel = int64_t(p.band + g.k - 1) * p.row + 16;
  return p;
}

void conv_forward_direct(const ConvGeom& g, int n, const float* x, const float* wm, float* y, const float* in_scale) {
  const cpu::KernelTable& kt = cpu::kernels();
  const int64_t K = g.K(), P = g.P();
  const int rows = kt.direct_conv_rows;
  const int64_t blocks = (g.cout + rows - 1) / rows;
  const DirectPlan plan = direct_plan(g, kt.direct_conv_lanes);
  const int64_t bands = (g.ho + plan.band - 1) / plan.band, tiles = int64_t(n) * bands;
  float* wp = thread_scratch(Scratch::packed_weights, size_t(g.cout) * size_t(K));
#pragma omp parallel if (worth_threads(int64_t(n) * P * K * g.cout / 8))
  {
    float* xs = column_scratch(size_t(plan.cblock) * size_t(plan.channel));
#pragma omp for schedule(static)
    for (int64_t b = 0; b < blocks; ++b) pack_direct_weights(g, wm, rows, b, wp);
#pragma omp for schedule(static)
    for (int64_t t = 0; t < tiles; ++t) {
      const int64_t b = t / bands;
      const int oy0 = int((t % bands) * plan.band), r = std::min(g.ho - oy0, plan.band);
      const float* xb = x + b * g.cin * g.in_plane();
      for (int c0 = 0; c0 < g.cin; c0 += plan.cblock) {
        const int c1 = std::min(g.cin, c0 + plan.cblock);
        pad_band(g, xb, in_scale ? in_scale + b * g.cin : nullptr, oy0, r, c0, c1, plan.row, plan.channel, xs);
        const cpu::DirectConv d{g.cin, g.cout, g.k, r, g.wo, c0, c1, c0 > 0, xs, plan.row, plan.channel, wp,
                                y + b * g.cout * P + int64_t(oy0) * g.wo, P};
        kt.direct_conv(d);
      }
    }
  }
}

// The bfloat16 twin of conv_forward_direct (cpu::Bf16KernelTable): the same plan over channel pairs (a pair is
// one 32-bit word per pixel, so a band of pairs has the size of a float32 band of as many channels).
void conv_forward_direct_bf16(const cpu::Bf16KernelTable& bk, const ConvGeom& g, int n, const float* x,
                              const float* wm, float* y, const float* in_scale) {
  const int pairs = (g.cin + 1) / 2, taps = g.k * g.k;
  const int64_t P = g.P(), Kp = int64_t(pairs) * taps;
  const int64_t blocks = (g.cout + bk.rows - 1) / bk.rows;
  ConvGeom gp = g;
  gp.cin = pairs;
  const DirectPlan plan = direct_plan(gp, bk.lanes);
  const int64_t bands = (g.ho + plan.band - 1) / plan.band, tiles = int64_t(n) * bands;
  static_assert(sizeof(float) == sizeof(uint32_t));
  auto* wp = reinterpret_cast<uint32_t*>(thread_scratch(Scratch::packed_weights, size_t(g.cout) * size_t(Kp)));
#pragma omp parallel if (worth_threads(int64_t(n) * P * g.K() * g.cout / 8))
  {
    auto* xs = reinterpret_cast<uint32_t*>(column_scratch(size_t(plan.cblock) * size_t(plan.channel)));
#pragma omp for schedule(static)
    for (int64_t b = 0; b < blocks; ++b) bk.pack_weights(wm, g.cout, g.cin, g.k, b, wp);
#pragma omp for schedule(static)
    for (int64_t t = 0; t < tiles; ++t) {
      const int64_t b = t / bands;
      const int oy0 = int((t % bands) * plan.band), r = std::min(g.ho - oy0, plan.band);
      for (int p0 = 0; p0 < pairs; p0 += plan.cblock) {
        const int p1 = std::min(pairs, p0 + plan.cblock);
        bk.pad_band(cpu::Bf16Band{x + b * g.cin * g.in_plane(), in_scale ? in_scale + b * g.cin : nullptr, g.cin, g.h,
                                  g.w, g.k, g.pad, oy0, r, p0, p1, plan.row, plan.channel, xs});
        bk.direct_conv(cpu::DirectConvBf16{g.cin, g.cout, g.k, r, g.wo, p0, p1, p0 > 0, xs, plan.row, plan.channel,
                                           wp, y + b * g.cout * P + int64_t(oy0) * g.wo, P});
      }
    }
  }
}

}  // namespace

bool conv_runs_bf16(const ConvGeom& g) {
  return bf16_convolutions_enabled() && !grad_enabled() && cpu::bf16_kernels() && conv_runs_direct(g);
}

int conv_direct_channel_blocks(const ConvGeom& g) {
  if (!conv_runs_direct(g)) return 0;
  const int cb = direct_plan(g, cpu::kernels().direct_conv_lanes).cblock;
  return (g.cin + cb - 1) / cb;
}

void conv_forward(const ConvGeom& g, int n, const float* x, const float* wm, float* y, const float* in_scale) {
  if (conv_runs_bf16(g))
    conv_forward_direct_bf16(*cpu::bf16_kernels(), g, n, x, wm, y, in_scale);
  else if (conv_runs_direct(g))
    conv_forward_direct(g, n, x, wm, y, in_scale);
  else
    conv_forward_columns(g, n, x, wm, y, in_scale);
}

void conv_forward_columns(const ConvGeom& g, int n, const float* x, const float* wm, float* y,
                          const float* in_scale) {
  const int64_t K = g.K(), P = g.P(), chunk = pixel_chunk(K, P);
  const int64_t nchunks = (P + chunk - 1) / chunk, tiles = int64_t(n) * nchunks;
  const bool pw = conv_is_pointwise(g);
  if (pw && in_scale) throw std::logic_error("conv_forward: in_scale needs columns (a 1x1 conv reads x directly)");
  const auto sgemm = cpu::kernels().sgemm;
#pragma omp parallel if (worth_threads(int64_t(n) * P * K * g.cout / 8))
  {
    float* col = pw ? nullptr : column_scratch(size_t(K * chunk));
#pragma omp for schedule(static)
    for (int64_t t = 0; t < tiles; ++t) {
      int64_t b = t / nchunks, p0 = (t % nchunks) * chunk, p1 = std::min(P, p0 + chunk), L = p1 - p0;
      const float* xb = x + b * g.cin * g.in_plane();
      float* yb = y + b * g.cout * P + p0;  // Y [cout, L], row stride P
      if (pw) {  // Y = W [cout, K] * X [K, L] (stride P)
        sgemm(false, false, g.cout, L, K, 1.f, wm, K, xb + p0, P, yb, P, false);
      } else {  // Y = W * columns [K, L]
        im2col(g, xb, 0, g.cin, p0, p1, col, in_scale ? in_scale + b * g.cin : nullptr);
        sgemm(false, false, g.cout, L, K, 1.f, wm, K, col, L, yb, P, false);
      }
    }
  }
}

ConvGeom conv_adjoint_geom(const ConvGeom& g) {
  if (g.stride != 1 || g.pad > g.k - 1) throw std::logic_error("conv_adjoint_geom: stride 1 and pad <= k - 1 only");
  return ConvGeom::make(g.cout, g.ho, g.wo, g.cin, g.k, 1, g.k - 1 - g.pad);
}

bool conv_backward_runs_direct(const ConvGeom& g) {
  return g.stride == 1 && g.pad <= g.k - 1 && !conv_is_pointwise(g) && conv_runs_direct(conv_adjoint_geom(g));
}

void conv_backward_data(const ConvGeom& g, int n, const float* gy, const float* wm, float* gx) {
  if (!conv_backward_runs_direct(g)) {
    conv_backward_data_columns(g, n, gy, wm, gx);
    return;
  }
  // gx[ci, y, x] = sum_{co, ky, kx} gy[co, y + pad - ky, x + pad - kx] W[co, ci, ky, kx]: a convolution of gy at
  // pad k - 1 - pad with Wa[ci, co, t'] = W[co, ci, kk - 1 - t] (t = ky k + kx, the kernel turned by 180°).
  const ConvGeom a = conv_adjoint_geom(g);
  const int64_t kk = int64_t(g.k) * g.k, K = g.K(), Ka = a.K();
  float* wa = thread_scratch(Scratch::adjoint_weights, size_t(g.cin) * size_t(Ka));
#pragma omp parallel for schedule(static) if (worth_threads(int64_t(g.cin) * Ka))
  for (int ci = 0; ci < g.cin; ++ci)
    for (int co = 0; co < g.cout; ++co) {
      const float* src = wm + int64_t(co) * K + int64_t(ci) * kk;
      float* dst = wa + int64_t(ci) * Ka + int64_t(co) * kk;
      for (int64_t t = 0; t < kk; ++t) dst[kk - 1 - t] = src[t];
    }
  conv_forward_direct(a, n, gy, wa, gx, nullptr);
}

void conv_backward_data_columns(const ConvGeom& g, int n, const float* gy, const float* wm, float* gx) {
  const int64_t K = g.K(), P = g.P(), kk = int64_t(g.k) * g.k;
  const int cb = channel_block(g.cin);
  const int64_t nblocks = (g.cin + cb - 1) / cb, tiles = int64_t(n) * nblocks;
  const int64_t chunk = pixel_chunk(cb * kk, P);
  const bool pw = conv_is_pointwise(g);
  const auto sgemm = cpu::kernels().sgemm;
#pragma omp parallel if (worth_threads(int64_t(n) * P * K * g.cout / 8))
  {
    float* col = pw ? nullptr : column_scratch(size_t(cb * kk * chunk));
#pragma omp for schedule(static)
    for (int64_t t = 0; t < tiles; ++t) {
      int64_t b = t / nblocks;
      int c0 = int((t % nblocks) * cb), c1 = std::min(g.cin, c0 + cb);
      int64_t rows = (c1 - c0) * kk;
      float* gxb = gx + b * g.cin * g.in_plane();
      std::fill(gxb + c0 * g.in_plane(), gxb + c1 * g.in_plane(), 0.f);
      const float* wt = wm + c0 * kk;  // Wt [cout, rows] (stride K): the columns of this channel block
      for (int64_t p0 = 0; p0 < P; p0 += chunk) {
        int64_t p1 = std::min(P, p0 + chunk), L = p1 - p0;
        const float* gb = gy + b * g.cout * P + p0;  // G [cout, L], stride P
        if (pw) {  // X [rows, L] (stride P) = Wt^T * G
          sgemm(true, false, rows, L, g.cout, 1.f, wt, K, gb, P, gxb + c0 * P + p0, P, false);
        } else {  // columns [rows, L] = Wt^T * G, then scattered back
          sgemm(true, false, rows, L, g.cout, 1.f, wt, K, gb, P, col, L, false);
          col2im(g, col, c0, c1, p0, p1, gxb);
        }
      }
    }
  }
}

// Where the direct weight gradient beats im2col + GEMM (perm_bench_nn BM_Conv3x3BackwardWeight, AVX-512, batch 4:
// 16 x 256² 2.2x, 32 x 128² 1.7x, 64 x 64² 1.2x; 128 x 256² even; 512 x 32² 0.5x, its bands' reductions cost
// more than their sums): few channels on wide rows.
bool conv_weight_runs_direct(const ConvGeom& g) {
  return conv_runs_direct(g) && cpu::kernels().direct_conv_weight && std::max(g.cin, g.cout) <= 64 && g.wo >= 64;
}

namespace {
// gwm += the weight gradient through the kernel set's DirectConvWeight: the bands of conv_forward_direct's plan,
// each thread a fixed range of output channels (it pads every band itself), the bands and channel blocks in
// order. Each element's sum is the same whatever the ranges, so the bits do not depend on the thread count.
void conv_backward_weight_direct(const ConvGeom& g, int n, const float* x, const float* gy, float* gwm) {
  const cpu::KernelTable& kt = cpu::kernels();
  const int64_t P = g.P();
  const int lanes = kt.direct_conv_lanes;
  const DirectPlan plan = direct_plan(g, lanes, 16);  // rows of whole cache lines
  const int bands = (g.ho + plan.band - 1) / plan.band;
#pragma omp parallel if (worth_threads(int64_t(n) * P * g.K() * g.cout / 8))
  {
#ifdef _OPENMP
    const int nt = omp_get_num_threads(), t = omp_get_thread_num();
#else
    const int nt = 1, t = 0;
#endif
    // Output-channel ranges in multiples of 4 (any ranges give the same floats).
    const int units = (g.cout + 3) / 4;
    const int co0 = std::min(g.cout, units * t / nt * 4), co1 = std::min(g.cout, units * (t + 1) / nt * 4);
    if (co0 < co1) {
      float* xs = column_scratch(size_t(plan.cblock) * size_t(plan.channel));
      // This thread's gradient band: rows padded with zeros to whole vectors, the channel stride off the power
      // of two (P-strided planes put every channel on the same cache sets).
      const int64_t grow = (g.wo + lanes - 1) / lanes * lanes, gch = int64_t(plan.band) * grow + 16;
      float* gb = thread_scratch(Scratch::weight_grad_band, size_t(co1 - co0) * size_t(gch));
      for (int b = 0; b < n; ++b)
        for (int band = 0; band < bands; ++band) {
          const int oy0 = band * plan.band, r = std::min(g.ho - oy0, plan.band);
          for (int co = co0; co < co1; ++co)
            for (int i = 0; i < r; ++i) {
              const float* src = gy + (int64_t(b) * g.cout + co) * P + int64_t(oy0 + i) * g.wo;
              float* dst = gb + int64_t(co - co0) * gch + int64_t(i) * grow;
              std::copy(src, src + g.wo, dst);
              std::fill(dst + g.wo, dst + grow, 0.f);
            }
          for (int c0 = 0; c0 < g.cin; c0 += plan.cblock) {
            const int c1 = std::min(g.cin, c0 + plan.cblock);
            pad_band(g, x + int64_t(b) * g.cin * g.in_plane(), nullptr, oy0, r, c0, c1, plan.row, plan.channel, xs);
            const cpu::DirectConvWeight d{g.cin, g.k,     r,          g.wo,
                                          co0,   co1,     c0,         c1,
                                          xs,    plan.row, plan.channel,
                                          gb - int64_t(co0) * gch, grow, gch, gwm};
            kt.direct_conv_weight(d);
          }
        }
    }
  }
}
}  // namespace

void conv_backward_weight(const ConvGeom& g, int n, const float* x, const float* gy, float* gwm) {
  if (conv_weight_runs_direct(g)) {
    conv_backward_weight_direct(g, n, x, gy, gwm);
    return;
  }
  conv_backward_weight_columns(g, n, x, gy, gwm);
}

void conv_backward_weight_columns(const ConvGeom& g, int n, const float* x, const float* gy, float* gwm) {
  const int64_t K = g.K(), P = g.P(), kk = int64_t(g.k) * g.k;
  const int cb = channel_block(g.cin);
  const int64_t nblocks = (g.cin + cb - 1) / cb;
  const int64_t chunk = pixel_chunk(cb * kk, P);
  const bool pw = conv_is_pointwise(g);
  const auto sgemm = cpu::kernels().sgemm;
#pragma omp parallel if (worth_threads(int64_t(n) * P * K * g.cout / 8))
  {
    float* col = pw ? nullptr : column_scratch(size_t(cb * kk * chunk));
#pragma omp for schedule(static)
    for (int64_t t = 0; t < nblocks; ++t) {
      int c0 = int(t * cb), c1 = std::min(g.cin, c0 + cb);
      int64_t rows = (c1 - c0) * kk;
      float* gw = gwm + c0 * kk;  // GW [cout, rows] (stride K)
      for (int b = 0; b < n; ++b) {
        const float* xb = x + int64_t(b) * g.cin * g.in_plane();
        for (int64_t p0 = 0; p0 < P; p0 += chunk) {
          int64_t p1 = std::min(P, p0 + chunk), L = p1 - p0;
          const float* gb = gy + int64_t(b) * g.cout * P + p0;  // G [cout, L], stride P
          if (pw) {  // GW += G * X^T, X [rows, L] (stride P)
            sgemm(false, true, g.cout, rows, L, 1.f, gb, P, xb + c0 * P + p0, P, gw, K, true);
          } else {  // GW += G * columns^T
            im2col(g, xb, c0, c1, p0, p1, col);
            sgemm(false, true, g.cout, rows, L, 1.f, gb, P, col, L, gw, K, true);
          }
        }
      }
    }
  }
}

}  // namespace perm::nn::detail

namespace perm::nn {
bool bf16_convolutions_available() { return cpu::bf16_kernels() != nullptr; }
}  // namespace perm::nn
