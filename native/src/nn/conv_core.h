// Private conv kernels on raw NCHW buffers: im2col in tiles + serial Eigen GEMM per tile (or, forward, the
// kernel set's direct convolution over bands of output rows), tiles spread over OpenMP threads. Tiles depend
// only on the shapes (never on the thread count), and every output element is summed in a fixed order, so
// results are bitwise identical with any number of threads.
#pragma once

#include <cstdint>

namespace perm::nn::detail {

// Below this much work (elements touched, or multiply-adds / 8) a parallel region costs more than it
// saves, especially on a loaded machine: run serially. Depends only on shapes, so results do not change.
inline bool worth_threads(int64_t work) { return work >= (int64_t(1) << 15); }

// Pixels per tile of the convolutions' GEMMs for a K-deep column buffer over P pixels (geometry only).
int64_t pixel_chunk(int64_t K, int64_t P);

// A convolution from an image [Cin,H,W] to [Cout,Ho,Wo] with a k x k kernel, stride, zero padding.
struct ConvGeom {
  int cin = 0, h = 0, w = 0;
  int cout = 0, ho = 0, wo = 0;
  int k = 1, stride = 1, pad = 0;
  int64_t K() const { return int64_t(cin) * k * k; }    // GEMM inner size
  int64_t P() const { return int64_t(ho) * wo; }        // output pixels
  int64_t in_plane() const { return int64_t(h) * w; }
  static ConvGeom make(int cin, int h, int w, int cout, int k, int stride, int pad);
};

// Whether the kernels read the input straight into the GEMM (1x1, stride 1, no padding: no columns, so no
// in_scale).
inline bool conv_is_pointwise(const ConvGeom& g) { return g.k == 1 && g.stride == 1 && g.pad == 0; }

// y[n] = Wm * im2col(x[n]); Wm [Cout, K] row-major; x [N,Cin,H,W]; y [N,Cout,Ho,Wo] (overwritten).
// in_scale [N,Cin] (optional, not for 1x1 stride-1 unpadded convs): x[n,c] * in_scale[n,c] is what the columns
// hold, the same floats as scaling x first (the modulated conv's x * s without an image-sized copy).
void conv_forward(const ConvGeom& g, int n, const float* x, const float* wm, float* y,
                  const float* in_scale = nullptr);
// Whether conv_forward runs the kernel set's direct convolution (cpu::DirectConv: stride 1, k <= 7, output rows
// at least one vector wide, not 1x1 unpadded) rather than im2col + GEMM. The two sum in other orders.
bool conv_runs_direct(const ConvGeom& g);
// Whether conv_forward runs the bfloat16 direct convolution instead: the direct path, grad mode off,
// bf16_convolutions_enabled() on this thread and the CPU's AVX512-BF16 kernels available.
bool conv_runs_bf16(const ConvGeom& g);
// Input-channel blocks the direct convolution sums over in turn (1: all at once; 0: not direct). For tests.
int conv_direct_channel_blocks(const ConvGeom& g);
// conv_forward through im2col + GEMM always (the path where the direct one does not apply; tests compare them).
void conv_forward_columns(const ConvGeom& g, int n, const float* x, const float* wm, float* y,
                          const float* in_scale = nullptr);
// gx[n] = col2im(Wm^T * gy[n]) (overwritten). Stride 1 with pad <= k - 1 is the stride-1 convolution of gy with
// the flipped, transposed kernel at pad k - 1 - pad (conv_adjoint_geom); where that runs direct, it does.
void conv_backward_data(const ConvGeom& g, int n, const float* gy, const float* wm, float* gx);
// The adjoint of a stride-1 convolution as a convolution: from gy [Cout,Ho,Wo] to gx [Cin,H,W], pad k - 1 - pad.
ConvGeom conv_adjoint_geom(const ConvGeom& g);
// Whether conv_backward_data runs the direct convolution on the adjoint (stride 1, pad <= k - 1, adjoint direct).
bool conv_backward_runs_direct(const ConvGeom& g);
// conv_backward_data through GEMM + col2im always (tests compare the two paths).
void conv_backward_data_columns(const ConvGeom& g, int n, const float* gy, const float* wm, float* gx);
// gwm += sum_n gy[n] * im2col(x[n])^T  (gwm [Cout, K]). Where the forward runs direct and the kernel set has
// DirectConvWeight, without columns (sums in another order than the GEMM's).
void conv_backward_weight(const ConvGeom& g, int n, const float* x, const float* gy, float* gwm);
// Whether conv_backward_weight runs the kernel set's direct weight gradient (direct forward, channels <= 64,
// output rows >= 64 wide).
bool conv_weight_runs_direct(const ConvGeom& g);
// conv_backward_weight through im2col + GEMM always (tests compare the two paths).
void conv_backward_weight_columns(const ConvGeom& g, int n, const float* x, const float* gy, float* gwm);

}  // namespace perm::nn::detail
