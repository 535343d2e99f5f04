// Stateless neural-network operators: forward functions and their backward (vector-Jacobian products).
//
// All tensors are float32 NCHW (x: [N,C,H,W]) unless stated. A backward function takes the gradient of
// the loss w.r.t. the op's output (same shape as the output) and returns / accumulates gradients w.r.t.
// the inputs. Kernels are OpenMP-parallel over fixed work tiles (independent of the thread count), so the
// results are bitwise the same with any number of threads. Shapes are validated (std::invalid_argument).
#pragma once

#include <utility>

#include "perm/nn/tensor.h"

namespace perm::nn {

// ---- convolution (cross-correlation, as torch.nn.functional.conv2d) -----------------------------------
// x [N,Cin,H,W], weight [Cout,Cin,k,k] (square k), bias [Cout] or empty; stride >= 1, pad >= 0.
// Output [N,Cout,Ho,Wo], Ho = (H + 2 pad - k)/stride + 1. im2col in tiles + Eigen GEMM.
Tensor conv2d(const Tensor& x, const Tensor& weight, const Tensor& bias, int stride, int pad);
// Gradients of conv2d. gx is returned (shape of x); grad_weight [Cout,Cin,k,k] and grad_bias [Cout] are
// ADDED to (pass empty tensors to skip them).
Tensor conv2d_backward(const Tensor& gy, const Tensor& x, const Tensor& weight, int stride, int pad,
                       Tensor* grad_weight, Tensor* grad_bias);
// Transposed convolution as torch conv_transpose2d(x, w, stride, padding 0) with w given as
// weight [Cout,Cin,k,k] (i.e. torch's [Cin,Cout,k,k] = weight.transpose(0,1), StyleGAN2's up path):
// out[o, s*y+ky, s*x+kx] += x[i,y,x] * weight[o,i,ky,kx]. Output [N,Cout,(H-1)s+k,(W-1)s+k].
Tensor conv_transpose2d(const Tensor& x, const Tensor& weight, int stride);
Tensor conv_transpose2d_backward(const Tensor& gy, const Tensor& x, const Tensor& weight, int stride,
                                 Tensor* grad_weight);

// ---- FIR resampling (StyleGAN2 upfirdn2d) -------------------------------------------------------------
// Zero-insert (up-1 zeros after each sample), pad (px0 left, px1 right, py0 top, py1 bottom; negative
// crops), TRUE convolution with filter f [fh,fw] times gain, keep every down-th sample.
struct FirPad {
  int x0 = 0, x1 = 0, y0 = 0, y1 = 0;
};
Tensor upfirdn2d(const Tensor& x, const Tensor& f, int up, int down, FirPad pad, float gain);
Tensor upfirdn2d_backward(const Tensor& gy, const Shape& x_shape, const Tensor& f, int up, int down,
                          FirPad pad, float gain);
// The [1,3,3,1] filter as a normalised outer product: [4,4], sums to 1 (/64).
Tensor fir_filter_1331();
// Exact 2x upsampling of the StyleGAN2 skip path: upfirdn2d(up 2, pad 2/1 on each axis, gain 4, f1331).
Tensor upsample2d(const Tensor& x);
Tensor upsample2d_backward(const Tensor& gy, const Shape& x_shape);

// ---- resizing and texture sampling --------------------------------------------------------------------
// Bilinear resize to [N,C,oh,ow] as torch F.interpolate(mode='bilinear'). align_corners false: PyTorch's
// half-pixel map src = (dst + 0.5) * in/out - 0.5 clamped below at 0; true: src = dst * (in-1)/(out-1).
Tensor resize_bilinear(const Tensor& x, int oh, int ow, bool align_corners);
Tensor resize_bilinear_backward(const Tensor& gy, const Shape& x_shape, bool align_corners);

// Sample texture [N,C,H,W] at uv [N,P,2] (u = column axis, v = row axis, both in [0,1], align_corners
// true: texel centres at u*(W-1), v*(H-1); outside the texture reads zeros, as grid_sample). Output
// [N,P,C] (point-major, ready for a per-strand decode GEMM).
Tensor sample_nearest(const Tensor& texture, const Tensor& uv);  // round half to even, like torch
Tensor sample_nearest_backward(const Tensor& gy, const Shape& texture_shape, const Tensor& uv);
Tensor sample_bilinear(const Tensor& texture, const Tensor& uv);
// Returns the texture gradient; the uv gradient [N,P,2] (per unit u, v) is written to *grad_uv if given.
Tensor sample_bilinear_backward(const Tensor& gy, const Tensor& texture, const Tensor& uv,
                                Tensor* grad_uv);

// ---- pooling -------------------------------------------------------------------------------------------
// Max pool k x k, stride k (floor). `argmax` receives the flat input index of each output (for backward).
Tensor max_pool2d(const Tensor& x, int k, std::vector<int64_t>* argmax);
Tensor max_pool2d_backward(const Tensor& gy, const Shape& x_shape, const std::vector<int64_t>& argmax);
// Adaptive average pool to [N,C,oh,ow] with PyTorch's bins [floor(i H/oh), ceil((i+1) H/oh)); when oh
// divides H these are plain block means (avg_pool k = H/oh).
Tensor adaptive_avg_pool2d(const Tensor& x, int oh, int ow);
Tensor adaptive_avg_pool2d_backward(const Tensor& gy, const Shape& x_shape);

// ---- channel plumbing ----------------------------------------------------------------------------------
// Concatenate along dim 1 ([N,Ca,...] + [N,Cb,...] -> [N,Ca+Cb,...]; other dims equal).
Tensor concat_channels(const Tensor& a, const Tensor& b);
std::pair<Tensor, Tensor> concat_channels_backward(const Tensor& gy, int64_t ca);
Tensor add(const Tensor& a, const Tensor& b);  // same shape
// Slice channels [c0, c1) of dim 1 (copy).
Tensor slice_channels(const Tensor& x, int64_t c0, int64_t c1);

// ---- StyleGAN2 helpers ---------------------------------------------------------------------------------
// z [N,F] -> z * (mean(z^2 over F) + eps)^(-1/2)
Tensor normalize_2nd_moment(const Tensor& z, float eps = 1e-8f);
Tensor normalize_2nd_moment_backward(const Tensor& gy, const Tensor& z, float eps = 1e-8f);
// Minibatch standard deviation (StyleGAN2, num_channels 1): G = min(group, N) must divide N; sample n
// belongs to group n % (N/G). Appends one channel = mean over (C,H,W) of sqrt(var over the group + 1e-8).
// x [N,C,H,W] -> [N,C+1,H,W].
Tensor minibatch_stddev(const Tensor& x, int group);
Tensor minibatch_stddev_backward(const Tensor& gy, const Tensor& x, int group);

}  // namespace perm::nn
