// Stateless operators (ops.h): conv wrappers, FIR resampling, resize, texture sampling, pooling, plumbing,
// StyleGAN2 helpers. Plane-wise kernels are OpenMP-parallel over (n, c) planes, each plane summed by one
// thread in a fixed order (deterministic for any thread count).
#include "perm/nn/ops.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

#include "conv_core.h"

namespace perm::nn {

namespace {
void check4(const Tensor& t, const char* what) { t.expect_ndim(4, what); }
int64_t planes(const Tensor& t) { return t.dim(0) * t.dim(1); }
}  // namespace

// ---- convolution ----------------------------------------------------------------------------------------
namespace {
detail::ConvGeom conv_geom(const Tensor& x, const Tensor& w, int stride, int pad, const char* what) {
  check4(x, what);
  w.expect_ndim(4, std::string(what) + " weight");
  if (w.dim(1) != x.dim(1) || w.dim(2) != w.dim(3))
    throw std::invalid_argument(std::string(what) + ": weight " + shape_str(w.shape()) +
                                " does not fit input " + shape_str(x.shape()) +
                                " (expected [Cout," + std::to_string(x.dim(1)) + ",k,k])");
  return detail::ConvGeom::make(int(x.dim(1)), int(x.dim(2)), int(x.dim(3)), int(w.dim(0)), int(w.dim(2)),
                                stride, pad);
}
}  // namespace

Tensor conv2d(const Tensor& x, const Tensor& weight, const Tensor& bias, int stride, int pad) {
  auto g = conv_geom(x, weight, stride, pad, "conv2d");
  int n = int(x.dim(0));
  Tensor y({n, g.cout, g.ho, g.wo});
  detail::conv_forward(g, n, x.data(), weight.data(), y.data());
  if (!bias.empty()) {
    bias.expect_shape({g.cout}, "conv2d bias");
    const int64_t P = g.P();
#pragma omp parallel for schedule(static) if (detail::worth_threads(y.numel()))
    for (int64_t pl = 0; pl < int64_t(n) * g.cout; ++pl) {
      float b = bias[pl % g.cout];
      float* yp = y.data() + pl * P;
      for (int64_t i = 0; i < P; ++i) yp[i] += b;
    }
  }
  return y;
}

Tensor conv2d_backward(const Tensor& gy, const Tensor& x, const Tensor& weight, int stride, int pad,
                       Tensor* grad_weight, Tensor* grad_bias) {
  auto g = conv_geom(x, weight, stride, pad, "conv2d_backward");
  int n = int(x.dim(0));
  gy.expect_shape({n, g.cout, g.ho, g.wo}, "conv2d_backward grad_out");
  Tensor gx(x.shape());
  detail::conv_backward_data(g, n, gy.data(), weight.data(), gx.data());
  if (grad_weight && !grad_weight->empty()) {
    grad_weight->expect_shape(weight.shape(), "conv2d_backward grad_weight");
    detail::conv_backward_weight(g, n, x.data(), gy.data(), grad_weight->data());
  }
  if (grad_bias && !grad_bias->empty()) {
    grad_bias->expect_shape({g.cout}, "conv2d_backward grad_bias");
    const int64_t P = g.P();
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel()))
    for (int o = 0; o < g.cout; ++o) {
      double s = 0;
      for (int b = 0; b < n; ++b) {
        const float* p = gy.data() + (int64_t(b) * g.cout + o) * P;
        for (int64_t i = 0; i < P; ++i) s += p[i];
      }
      (*grad_bias)[o] += float(s);
    }
  }
  return gx;
}

namespace {
// weight [Co,Ci,k,k] -> the matrix of the adjoint conv, [Ci, Co*k*k].
Tensor tconv_matrix(const Tensor& w) {
  int64_t co = w.dim(0), ci = w.dim(1), kk = w.dim(2) * w.dim(3);
  Tensor m({ci, co * kk});
  for (int64_t i = 0; i < ci; ++i)  // sequential writes; reads are kk-long contiguous runs
    for (int64_t o = 0; o < co; ++o)
      for (int64_t t = 0; t < kk; ++t) m[(i * co + o) * kk + t] = w[(o * ci + i) * kk + t];
  return m;
}
detail::ConvGeom tconv_geom(const Tensor& x, const Tensor& w, int stride, const char* what) {
  check4(x, what);
  w.expect_ndim(4, std::string(what) + " weight");
  if (w.dim(1) != x.dim(1) || w.dim(2) != w.dim(3))
    throw std::invalid_argument(std::string(what) + ": weight " + shape_str(w.shape()) +
                                " does not fit input " + shape_str(x.shape()));
  if (stride < 1) throw std::invalid_argument(std::string(what) + ": stride must be >= 1");
  int k = int(w.dim(2));
  int hz = int((x.dim(2) - 1) * stride + k), wz = int((x.dim(3) - 1) * stride + k);
  // The adjoint view: a conv from the big image (Co channels) down to x (Ci channels).
  auto g = detail::ConvGeom::make(int(w.dim(0)), hz, wz, int(x.dim(1)), k, stride, 0);
  if (g.ho != x.dim(2) || g.wo != x.dim(3)) throw std::logic_error("tconv geometry");
  return g;
}
}  // namespace

Tensor conv_transpose2d(const Tensor& x, const Tensor& weight, int stride) {
  auto g = tconv_geom(x, weight, stride, "conv_transpose2d");
  int n = int(x.dim(0));
  Tensor m = tconv_matrix(weight);
  Tensor y({n, g.cin, g.h, g.w});
  detail::conv_backward_data(g, n, x.data(), m.data(), y.data());
  return y;
}

Tensor conv_transpose2d_backward(const Tensor& gy, const Tensor& x, const Tensor& weight, int stride,
                                 Tensor* grad_weight) {
  auto g = tconv_geom(x, weight, stride, "conv_transpose2d_backward");
  int n = int(x.dim(0));
  gy.expect_shape({n, g.cin, g.h, g.w}, "conv_transpose2d_backward grad_out");
  Tensor m = tconv_matrix(weight);
  Tensor gx(x.shape());
  detail::conv_forward(g, n, gy.data(), m.data(), gx.data());
  if (grad_weight && !grad_weight->empty()) {
    grad_weight->expect_shape(weight.shape(), "conv_transpose2d_backward grad_weight");
    Tensor gm = Tensor::zeros(m.shape());
    detail::conv_backward_weight(g, n, gy.data(), x.data(), gm.data());
    int64_t co = weight.dim(0), ci = weight.dim(1), kk = weight.dim(2) * weight.dim(3);
    for (int64_t o = 0; o < co; ++o)
      for (int64_t i = 0; i < ci; ++i)
        for (int64_t t = 0; t < kk; ++t) (*grad_weight)[(o * ci + i) * kk + t] += gm[i * co * kk + o * kk + t];
  }
  return gx;
}

// ---- upfirdn2d --------------------------------------------------------------------------------------------
namespace {
struct FirGeom {
  int h, w, ho, wo, fh, fw, up, down;
  FirPad pad;
};
FirGeom fir_geom(const Shape& xs, const Tensor& f, int up, int down, FirPad pad) {
  if (xs.size() != 4) throw std::invalid_argument("upfirdn2d: expected a 4-d input, got " + shape_str(xs));
  f.expect_ndim(2, "upfirdn2d filter");
  if (up < 1 || down < 1) throw std::invalid_argument("upfirdn2d: up and down must be >= 1");
  FirGeom g{int(xs[2]), int(xs[3]), 0, 0, int(f.dim(0)), int(f.dim(1)), up, down, pad};
  int64_t hp = int64_t(g.h) * up + pad.y0 + pad.y1, wp = int64_t(g.w) * up + pad.x0 + pad.x1;
  if (g.fh < 1 || g.fw < 1 || hp < g.fh || wp < g.fw)
    throw std::invalid_argument("upfirdn2d: filter " + shape_str(f.shape()) + " larger than the padded input " +
                                std::to_string(hp) + "x" + std::to_string(wp));
  g.ho = int((hp - g.fh) / down + 1);
  g.wo = int((wp - g.fw) / down + 1);
  return g;
}
// Visit the taps of output (oy,ox): fn(iy, ix, filter weight) for every nonzero input contribution.
template <class Fn>
inline void fir_taps(const FirGeom& g, const float* f, int oy, int ox, Fn&& fn) {
  for (int a = 0; a < g.fh; ++a) {
    int Y = oy * g.down + a - g.pad.y0;
    if (Y < 0 || Y >= g.h * g.up || Y % g.up) continue;
    int iy = Y / g.up;
    for (int b = 0; b < g.fw; ++b) {
      int X = ox * g.down + b - g.pad.x0;
      if (X < 0 || X >= g.w * g.up || X % g.up) continue;
      fn(iy, X / g.up, f[(g.fh - 1 - a) * g.fw + (g.fw - 1 - b)]);  // true convolution: flipped filter
    }
  }
}
}  // namespace

namespace {
inline int floor_div(int n, int d) { return n >= 0 ? n / d : -((-n + d - 1) / d); }

// Fast path for down == 1 (every StyleGAN2 use), polyphase: the definition zero-inserts the input (up - 1 zeros
// between samples), pads it and convolves, so each output sums c_ab * plane[oy + a][ox + b] over all taps, most of
// them zeros when up > 1. Here output column ox = j * up + q (phase q) reads, for tap b, input column
// j + (q + b - pad.x0) / up when q + b - pad.x0 is a multiple of up, and nothing otherwise; rows likewise. The
// nonzero taps are added in the definition's order (a outer, b inner, from 0), and skipping a zero tap adds
// nothing (y + c * 0 = y), so the floats are those of the zero-inserted convolution, in 1 / up² of its work.
void fir_plane_forward(const FirGeom& g, const float* f, float gain, const float* xp, float* yp,
                       std::vector<float>& buf) {
  const int up = g.up;
  const int jn = (g.wo + up - 1) / up;  // outputs per phase, at most
  buf.assign(size_t(jn), 0.f);
  for (int oy = 0; oy < g.ho; ++oy) {
    float* yr = yp + int64_t(oy) * g.wo;
    for (int q = 0; q < up && q < g.wo; ++q) {
      const int nj = (g.wo - q + up - 1) / up;  // outputs ox = q, q + up, ... < wo
      float* acc = buf.data();
      std::fill(acc, acc + nj, 0.f);
      for (int a = 0; a < g.fh; ++a) {
        const int Y = oy + a - g.pad.y0;  // row of the zero-inserted, unpadded plane
        if (Y < 0 || Y % up || Y / up >= g.h) continue;
        const float* xr = xp + int64_t(Y / up) * g.w;
        for (int b = 0; b < g.fw; ++b) {
          const int X0 = q + b - g.pad.x0;  // column of output j = 0 in the zero-inserted plane
          if (((X0 % up) + up) % up) continue;
          const int s = floor_div(X0, up);  // input column = j + s
          const int j0 = std::max(0, -s), j1 = std::min(nj, g.w - s);
          const float c = f[(g.fh - 1 - a) * g.fw + (g.fw - 1 - b)] * gain;
          for (int j = j0; j < j1; ++j) acc[j] += c * xr[j + s];
        }
      }
      for (int j = 0; j < nj; ++j) yr[q + j * up] = acc[j];
    }
  }
}

// The adjoint, down == 1, as a gather: the definition scatters c_ab * gy[oy][ox] into the zero-inserted, padded
// plane at (oy + a, ox + b) (oy outer, then a, b, ox) and keeps its samples at (iy * up + pad.y0, ix * up +
// pad.x0). Each kept sample is thus the sum over oy ascending, then b ascending, of c_ab * gy[oy][X - b]; here
// it is summed in that order directly, so the floats are the same, and no plane up² times gx's size is filled.
// gy's rows are split into their up column phases first (phase r holds columns r, r + up, ...), so that the
// columns X - b of consecutive ix are consecutive in one phase.
void fir_plane_backward(const FirGeom& g, const float* f, float gain, const float* gyp, float* gxp,
                        std::vector<float>& buf) {
  const int up = g.up, pn = (g.wo + up - 1) / up;
  buf.resize(size_t(g.ho) * up * pn);
  for (int oy = 0; oy < g.ho; ++oy)
    for (int r = 0; r < up; ++r) {
      float* ph = buf.data() + (size_t(oy) * up + r) * pn;
      for (int j = 0; j * up + r < g.wo; ++j) ph[j] = gyp[int64_t(oy) * g.wo + j * up + r];
    }
  for (int iy = 0; iy < g.h; ++iy) {
    float* gr = gxp + int64_t(iy) * g.w;
    std::fill(gr, gr + g.w, 0.f);
    const int Y = iy * up + g.pad.y0;
    for (int oy = std::max(0, Y - g.fh + 1); oy <= std::min(g.ho - 1, Y); ++oy) {
      const int a = Y - oy;
      for (int b = 0; b < g.fw; ++b) {
        const float c = f[(g.fh - 1 - a) * g.fw + (g.fw - 1 - b)] * gain;
        const int d = g.pad.x0 - b, s = floor_div(d, up), r = d - s * up;  // column X - b = (ix + s) * up + r
        const int nr = (g.wo - r + up - 1) / up;                            // columns in phase r
        const float* ph = buf.data() + (size_t(oy) * up + r) * pn;
        const int j0 = std::max(0, -s), j1 = std::min(g.w, nr - s);
        for (int ix = j0; ix < j1; ++ix) gr[ix] += c * ph[ix + s];
      }
    }
  }
}
}  // namespace

Tensor upfirdn2d(const Tensor& x, const Tensor& f, int up, int down, FirPad pad, float gain) {
  auto g = fir_geom(x.shape(), f, up, down, pad);
  Tensor y({x.dim(0), x.dim(1), g.ho, g.wo});
  const int64_t np = planes(x);
  if (down == 1) {
#pragma omp parallel if (detail::worth_threads(y.numel() * g.fh * g.fw))
    {
      std::vector<float> buf;
#pragma omp for schedule(static)
      for (int64_t pl = 0; pl < np; ++pl)
        fir_plane_forward(g, f.data(), gain, x.data() + pl * g.h * g.w, y.data() + pl * int64_t(g.ho) * g.wo, buf);
    }
    return y;
  }
#pragma omp parallel for schedule(static) if (detail::worth_threads(y.numel() * g.fh * g.fw))
  for (int64_t pl = 0; pl < np; ++pl) {
    const float* xp = x.data() + pl * g.h * g.w;
    float* yp = y.data() + pl * int64_t(g.ho) * g.wo;
    for (int oy = 0; oy < g.ho; ++oy)
      for (int ox = 0; ox < g.wo; ++ox) {
        float s = 0.f;
        fir_taps(g, f.data(), oy, ox, [&](int iy, int ix, float fw) { s += xp[iy * g.w + ix] * fw; });
        yp[oy * g.wo + ox] = s * gain;
      }
  }
  return y;
}

Tensor upfirdn2d_backward(const Tensor& gy, const Shape& x_shape, const Tensor& f, int up, int down,
                          FirPad pad, float gain) {
  auto g = fir_geom(x_shape, f, up, down, pad);
  gy.expect_shape({x_shape[0], x_shape[1], g.ho, g.wo}, "upfirdn2d_backward grad_out");
  Tensor gx = Tensor::zeros(x_shape);
  const int64_t np = x_shape[0] * x_shape[1];
  if (down == 1) {
#pragma omp parallel if (detail::worth_threads(gy.numel() * g.fh * g.fw))
    {
      std::vector<float> buf;
#pragma omp for schedule(static)
      for (int64_t pl = 0; pl < np; ++pl)
        fir_plane_backward(g, f.data(), gain, gy.data() + pl * int64_t(g.ho) * g.wo, gx.data() + pl * g.h * g.w,
                           buf);
    }
    return gx;
  }
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel() * g.fh * g.fw))
  for (int64_t pl = 0; pl < np; ++pl) {
    float* xp = gx.data() + pl * g.h * g.w;
    const float* yp = gy.data() + pl * int64_t(g.ho) * g.wo;
    for (int oy = 0; oy < g.ho; ++oy)
      for (int ox = 0; ox < g.wo; ++ox) {
        float v = yp[oy * g.wo + ox] * gain;
        fir_taps(g, f.data(), oy, ox, [&](int iy, int ix, float fw) { xp[iy * g.w + ix] += v * fw; });
      }
  }
  return gx;
}

Tensor fir_filter_1331() {
  const float k[4] = {1, 3, 3, 1};
  Tensor f({4, 4});
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) f[i * 4 + j] = k[i] * k[j] / 64.f;
  return f;
}

Tensor upsample2d(const Tensor& x) { return upfirdn2d(x, fir_filter_1331(), 2, 1, {2, 1, 2, 1}, 4.f); }
Tensor upsample2d_backward(const Tensor& gy, const Shape& x_shape) {
  return upfirdn2d_backward(gy, x_shape, fir_filter_1331(), 2, 1, {2, 1, 2, 1}, 4.f);
}

// ---- bilinear resize --------------------------------------------------------------------------------------
namespace {
struct Lerp {
  int i0, i1;
  float l;  // weight of i1
};
std::vector<Lerp> lerp_table(int in, int out, bool align_corners) {
  std::vector<Lerp> t(out);
  float scale = align_corners ? (out > 1 ? float(in - 1) / float(out - 1) : 0.f) : float(in) / float(out);
  for (int d = 0; d < out; ++d) {
    float src = align_corners ? d * scale : std::max(0.f, (d + 0.5f) * scale - 0.5f);
    int i0 = std::min(int(src), in - 1);
    int i1 = i0 + (i0 < in - 1 ? 1 : 0);
    t[d] = {i0, i1, src - float(i0)};
  }
  return t;
}
void check_resize(const Shape& xs, int oh, int ow) {
  if (xs.size() != 4 || xs[2] < 1 || xs[3] < 1)
    throw std::invalid_argument("resize_bilinear: expected a non-empty [N,C,H,W] input, got " + shape_str(xs));
  if (oh < 1 || ow < 1)
    throw std::invalid_argument("resize_bilinear: output size must be >= 1, got " + std::to_string(oh) + "x" +
                                std::to_string(ow));
}
}  // namespace

Tensor resize_bilinear(const Tensor& x, int oh, int ow, bool align_corners) {
  check_resize(x.shape(), oh, ow);
  int h = int(x.dim(2)), w = int(x.dim(3));
  auto ty = lerp_table(h, oh, align_corners), tx = lerp_table(w, ow, align_corners);
  Tensor y({x.dim(0), x.dim(1), oh, ow});
  const int64_t np = planes(x);
#pragma omp parallel for schedule(static) if (detail::worth_threads(y.numel()))
  for (int64_t pl = 0; pl < np; ++pl) {
    const float* xp = x.data() + pl * h * w;
    float* yp = y.data() + pl * int64_t(oh) * ow;
    for (int oy = 0; oy < oh; ++oy) {
      const Lerp& a = ty[oy];
      const float* r0 = xp + int64_t(a.i0) * w;
      const float* r1 = xp + int64_t(a.i1) * w;
      for (int ox = 0; ox < ow; ++ox) {
        const Lerp& b = tx[ox];
        float top = r0[b.i0] + (r0[b.i1] - r0[b.i0]) * b.l;
        float bot = r1[b.i0] + (r1[b.i1] - r1[b.i0]) * b.l;
        yp[int64_t(oy) * ow + ox] = top + (bot - top) * a.l;
      }
    }
  }
  return y;
}

Tensor resize_bilinear_backward(const Tensor& gy, const Shape& x_shape, bool align_corners) {
  gy.expect_ndim(4, "resize_bilinear_backward grad_out");
  int oh = int(gy.dim(2)), ow = int(gy.dim(3));
  check_resize(x_shape, oh, ow);
  gy.expect_shape({x_shape[0], x_shape[1], oh, ow}, "resize_bilinear_backward grad_out");
  int h = int(x_shape[2]), w = int(x_shape[3]);
  auto ty = lerp_table(h, oh, align_corners), tx = lerp_table(w, ow, align_corners);
  Tensor gx = Tensor::zeros(x_shape);
  const int64_t np = x_shape[0] * x_shape[1];
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel()))
  for (int64_t pl = 0; pl < np; ++pl) {
    float* xp = gx.data() + pl * h * w;
    const float* yp = gy.data() + pl * int64_t(oh) * ow;
    for (int oy = 0; oy < oh; ++oy) {
      const Lerp& a = ty[oy];
      float* r0 = xp + int64_t(a.i0) * w;
      float* r1 = xp + int64_t(a.i1) * w;
      for (int ox = 0; ox < ow; ++ox) {
        const Lerp& b = tx[ox];
        float g = yp[int64_t(oy) * ow + ox];
        float gt = g * (1.f - a.l), gb = g * a.l;
        r0[b.i0] += gt * (1.f - b.l);
        r0[b.i1] += gt * b.l;
        r1[b.i0] += gb * (1.f - b.l);
        r1[b.i1] += gb * b.l;
      }
    }
  }
  return gx;
}

// ---- texture sampling -------------------------------------------------------------------------------------
namespace {
void check_sample(const Tensor& tex, const Tensor& uv, const char* what) {
  check4(tex, what);
  uv.expect_ndim(3, std::string(what) + " uv");
  uv.expect_shape({tex.dim(0), -1, 2}, std::string(what) + " uv");
}
// Nearest texel index (row-major in the plane) or -1 outside.
inline int64_t nearest_index(float u, float v, int h, int w) {
  if (!std::isfinite(u) || !std::isfinite(v)) return -1;
  float fx = std::nearbyint(u * float(w - 1)), fy = std::nearbyint(v * float(h - 1));
  if (fx < 0.f || fy < 0.f || fx > float(w - 1) || fy > float(h - 1)) return -1;
  return int64_t(fy) * w + int64_t(fx);
}
struct Bilin {
  int64_t idx[4];  // -1 = outside (reads zero)
  float wt[4];     // (x0,y0) (x1,y0) (x0,y1) (x1,y1)
  float lx, ly;
};
inline Bilin bilinear_taps(float u, float v, int h, int w) {
  Bilin b;
  float x = u * float(w - 1), y = v * float(h - 1);
  if (!std::isfinite(x) || !std::isfinite(y) || std::fabs(x) > 1e7f || std::fabs(y) > 1e7f) {
    for (int k = 0; k < 4; ++k) b.idx[k] = -1, b.wt[k] = 0.f;
    b.lx = b.ly = 0.f;
    return b;
  }
  float x0f = std::floor(x), y0f = std::floor(y);
  int x0 = int(x0f), y0 = int(y0f);
  b.lx = x - x0f, b.ly = y - y0f;
  const int xs[4] = {x0, x0 + 1, x0, x0 + 1}, ys[4] = {y0, y0, y0 + 1, y0 + 1};
  const float ws[4] = {(1 - b.lx) * (1 - b.ly), b.lx * (1 - b.ly), (1 - b.lx) * b.ly, b.lx * b.ly};
  for (int k = 0; k < 4; ++k) {
    bool in = xs[k] >= 0 && xs[k] < w && ys[k] >= 0 && ys[k] < h;
    b.idx[k] = in ? int64_t(ys[k]) * w + xs[k] : -1;
    b.wt[k] = ws[k];
  }
  return b;
}
}  // namespace

Tensor sample_nearest(const Tensor& tex, const Tensor& uv) {
  check_sample(tex, uv, "sample_nearest");
  const int64_t n = tex.dim(0), c = tex.dim(1), p = uv.dim(1);
  const int h = int(tex.dim(2)), w = int(tex.dim(3));
  Tensor out({n, p, c});
#pragma omp parallel for schedule(static) if (detail::worth_threads(out.numel()))
  for (int64_t t = 0; t < n * p; ++t) {
    int64_t b = t / p;
    int64_t idx = nearest_index(uv[2 * t], uv[2 * t + 1], h, w);
    float* o = out.data() + t * c;
    const float* tp = tex.data() + b * c * h * w;
    for (int64_t ch = 0; ch < c; ++ch) o[ch] = idx < 0 ? 0.f : tp[ch * h * w + idx];
  }
  return out;
}

Tensor sample_nearest_backward(const Tensor& gy, const Shape& tex_shape, const Tensor& uv) {
  if (tex_shape.size() != 4) throw std::invalid_argument("sample_nearest_backward: texture must be 4-d");
  const int64_t n = tex_shape[0], c = tex_shape[1], p = uv.dim(1);
  const int h = int(tex_shape[2]), w = int(tex_shape[3]);
  uv.expect_shape({n, -1, 2}, "sample_nearest_backward uv");
  gy.expect_shape({n, p, c}, "sample_nearest_backward grad_out");
  Tensor g = Tensor::zeros(tex_shape);
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel()))
  for (int64_t pl = 0; pl < n * c; ++pl) {  // one texture plane per task: no races, fixed order
    int64_t b = pl / c, ch = pl % c;
    float* gp = g.data() + pl * h * w;
    for (int64_t i = 0; i < p; ++i) {
      int64_t t = b * p + i;
      int64_t idx = nearest_index(uv[2 * t], uv[2 * t + 1], h, w);
      if (idx >= 0) gp[idx] += gy[t * c + ch];
    }
  }
  return g;
}

Tensor sample_bilinear(const Tensor& tex, const Tensor& uv) {
  check_sample(tex, uv, "sample_bilinear");
  const int64_t n = tex.dim(0), c = tex.dim(1), p = uv.dim(1);
  const int h = int(tex.dim(2)), w = int(tex.dim(3));
  Tensor out({n, p, c});
#pragma omp parallel for schedule(static) if (detail::worth_threads(out.numel()))
  for (int64_t t = 0; t < n * p; ++t) {
    int64_t b = t / p;
    Bilin q = bilinear_taps(uv[2 * t], uv[2 * t + 1], h, w);
    float* o = out.data() + t * c;
    const float* tp = tex.data() + b * c * h * w;
    for (int64_t ch = 0; ch < c; ++ch) {
      const float* pl = tp + ch * h * w;
      float s = 0.f;
      for (int k = 0; k < 4; ++k)
        if (q.idx[k] >= 0) s += q.wt[k] * pl[q.idx[k]];
      o[ch] = s;
    }
  }
  return out;
}

Tensor sample_bilinear_backward(const Tensor& gy, const Tensor& tex, const Tensor& uv, Tensor* grad_uv) {
  check_sample(tex, uv, "sample_bilinear_backward");
  const int64_t n = tex.dim(0), c = tex.dim(1), p = uv.dim(1);
  const int h = int(tex.dim(2)), w = int(tex.dim(3));
  gy.expect_shape({n, p, c}, "sample_bilinear_backward grad_out");
  Tensor g = Tensor::zeros(tex.shape());
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel()))
  for (int64_t pl = 0; pl < n * c; ++pl) {
    int64_t b = pl / c, ch = pl % c;
    float* gp = g.data() + pl * h * w;
    for (int64_t i = 0; i < p; ++i) {
      int64_t t = b * p + i;
      Bilin q = bilinear_taps(uv[2 * t], uv[2 * t + 1], h, w);
      float gv = gy[t * c + ch];
      for (int k = 0; k < 4; ++k)
        if (q.idx[k] >= 0) gp[q.idx[k]] += q.wt[k] * gv;
    }
  }
  if (grad_uv) {
    *grad_uv = Tensor::zeros(uv.shape());
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel()))
    for (int64_t t = 0; t < n * p; ++t) {
      int64_t b = t / p;
      Bilin q = bilinear_taps(uv[2 * t], uv[2 * t + 1], h, w);
      const float* tp = tex.data() + b * c * h * w;
      double gx = 0, gyv = 0;
      for (int64_t ch = 0; ch < c; ++ch) {
        const float* pl = tp + ch * h * w;
        float v[4];
        for (int k = 0; k < 4; ++k) v[k] = q.idx[k] >= 0 ? pl[q.idx[k]] : 0.f;
        float go = gy[t * c + ch];
        gx += go * ((v[1] - v[0]) * (1 - q.ly) + (v[3] - v[2]) * q.ly);
        gyv += go * ((v[2] - v[0]) * (1 - q.lx) + (v[3] - v[1]) * q.lx);
      }
      (*grad_uv)[2 * t] = float(gx * (w - 1));
      (*grad_uv)[2 * t + 1] = float(gyv * (h - 1));
    }
  }
  return g;
}

// ---- pooling ------------------------------------------------------------------------------------------------
Tensor max_pool2d(const Tensor& x, int k, std::vector<int64_t>* argmax) {
  check4(x, "max_pool2d");
  if (k < 1 || x.dim(2) < k || x.dim(3) < k)
    throw std::invalid_argument("max_pool2d: kernel " + std::to_string(k) + " does not fit input " +
                                shape_str(x.shape()));
  const int h = int(x.dim(2)), w = int(x.dim(3)), oh = h / k, ow = w / k;
  Tensor y({x.dim(0), x.dim(1), oh, ow});
  if (argmax) argmax->assign(size_t(y.numel()), 0);
  const int64_t np = planes(x);
#pragma omp parallel for schedule(static) if (detail::worth_threads(x.numel()))
  for (int64_t pl = 0; pl < np; ++pl) {
    const float* xp = x.data() + pl * h * w;
    for (int oy = 0; oy < oh; ++oy)
      for (int ox = 0; ox < ow; ++ox) {
        int64_t best = int64_t(oy * k) * w + ox * k;
        for (int a = 0; a < k; ++a)
          for (int b = 0; b < k; ++b) {
            int64_t i = int64_t(oy * k + a) * w + ox * k + b;
            if (xp[i] > xp[best] || std::isnan(xp[i])) best = i;  // first maximum, as torch
          }
        int64_t o = pl * oh * ow + int64_t(oy) * ow + ox;
        y[o] = xp[best];
        if (argmax) (*argmax)[o] = pl * h * w + best;
      }
  }
  return y;
}

Tensor max_pool2d_backward(const Tensor& gy, const Shape& x_shape, const std::vector<int64_t>& argmax) {
  if (int64_t(argmax.size()) != gy.numel())
    throw std::invalid_argument("max_pool2d_backward: argmax does not match grad_out " + shape_str(gy.shape()));
  Tensor gx = Tensor::zeros(x_shape);
  // Windows do not overlap (stride = kernel): every input gets at most one contribution.
  for (int64_t o = 0; o < gy.numel(); ++o) gx[argmax[o]] += gy[o];
  return gx;
}

namespace {
inline int bin_start(int i, int in, int out) { return int((int64_t(i) * in) / out); }
inline int bin_end(int i, int in, int out) { return int((int64_t(i + 1) * in + out - 1) / out); }
}  // namespace

Tensor adaptive_avg_pool2d(const Tensor& x, int oh, int ow) {
  check4(x, "adaptive_avg_pool2d");
  if (oh < 1 || ow < 1 || x.dim(2) < 1 || x.dim(3) < 1)
    throw std::invalid_argument("adaptive_avg_pool2d: output " + std::to_string(oh) + "x" + std::to_string(ow) +
                                " for input " + shape_str(x.shape()));
  const int h = int(x.dim(2)), w = int(x.dim(3));
  Tensor y({x.dim(0), x.dim(1), oh, ow});
  const int64_t np = planes(x);
#pragma omp parallel for schedule(static) if (detail::worth_threads(x.numel()))
  for (int64_t pl = 0; pl < np; ++pl) {
    const float* xp = x.data() + pl * h * w;
    for (int oy = 0; oy < oh; ++oy)
      for (int ox = 0; ox < ow; ++ox) {
        int y0 = bin_start(oy, h, oh), y1 = bin_end(oy, h, oh), x0 = bin_start(ox, w, ow), x1 = bin_end(ox, w, ow);
        double s = 0;
        for (int a = y0; a < y1; ++a)
          for (int b = x0; b < x1; ++b) s += xp[int64_t(a) * w + b];
        y[pl * oh * ow + int64_t(oy) * ow + ox] = float(s / double((y1 - y0) * (x1 - x0)));
      }
  }
  return y;
}

Tensor adaptive_avg_pool2d_backward(const Tensor& gy, const Shape& x_shape) {
  gy.expect_ndim(4, "adaptive_avg_pool2d_backward grad_out");
  if (x_shape.size() != 4) throw std::invalid_argument("adaptive_avg_pool2d_backward: input must be 4-d");
  gy.expect_shape({x_shape[0], x_shape[1], -1, -1}, "adaptive_avg_pool2d_backward grad_out");
  const int h = int(x_shape[2]), w = int(x_shape[3]), oh = int(gy.dim(2)), ow = int(gy.dim(3));
  Tensor gx = Tensor::zeros(x_shape);
  const int64_t np = x_shape[0] * x_shape[1];
#pragma omp parallel for schedule(static) if (detail::worth_threads(gx.numel()))
  for (int64_t pl = 0; pl < np; ++pl) {
    float* xp = gx.data() + pl * h * w;
    for (int oy = 0; oy < oh; ++oy)
      for (int ox = 0; ox < ow; ++ox) {
        int y0 = bin_start(oy, h, oh), y1 = bin_end(oy, h, oh), x0 = bin_start(ox, w, ow), x1 = bin_end(ox, w, ow);
        float g = gy[pl * oh * ow + int64_t(oy) * ow + ox] / float((y1 - y0) * (x1 - x0));
        for (int a = y0; a < y1; ++a)
          for (int b = x0; b < x1; ++b) xp[int64_t(a) * w + b] += g;
      }
  }
  return gx;
}

// ---- plumbing -----------------------------------------------------------------------------------------------
Tensor concat_channels(const Tensor& a, const Tensor& b) {
  if (a.ndim() < 2 || a.ndim() != b.ndim() || a.dim(0) != b.dim(0))
    throw std::invalid_argument("concat_channels: shapes " + shape_str(a.shape()) + " and " + shape_str(b.shape()) +
                                " differ outside dim 1");
  int64_t inner = 1;
  for (int i = 2; i < a.ndim(); ++i) {
    if (a.dim(i) != b.dim(i))
      throw std::invalid_argument("concat_channels: shapes " + shape_str(a.shape()) + " and " +
                                  shape_str(b.shape()) + " differ outside dim 1");
    inner *= a.dim(i);
  }
  Shape s = a.shape();
  s[1] = a.dim(1) + b.dim(1);
  Tensor y(s);
  const int64_t na = a.dim(1) * inner, nb = b.dim(1) * inner;
  for (int64_t n = 0; n < a.dim(0); ++n) {
    std::copy(a.data() + n * na, a.data() + (n + 1) * na, y.data() + n * (na + nb));
    std::copy(b.data() + n * nb, b.data() + (n + 1) * nb, y.data() + n * (na + nb) + na);
  }
  return y;
}

std::pair<Tensor, Tensor> concat_channels_backward(const Tensor& gy, int64_t ca) {
  if (gy.ndim() < 2 || ca < 0 || ca > gy.dim(1))
    throw std::invalid_argument("concat_channels_backward: split " + std::to_string(ca) + " of " +
                                shape_str(gy.shape()));
  return {slice_channels(gy, 0, ca), slice_channels(gy, ca, gy.dim(1))};
}

Tensor slice_channels(const Tensor& x, int64_t c0, int64_t c1) {
  if (x.ndim() < 2 || c0 < 0 || c1 < c0 || c1 > x.dim(1))
    throw std::invalid_argument("slice_channels: [" + std::to_string(c0) + "," + std::to_string(c1) + ") of " +
                                shape_str(x.shape()));
  int64_t inner = x.dim(1) ? x.numel() / (x.dim(0) * x.dim(1)) : 0;
  Shape s = x.shape();
  s[1] = c1 - c0;
  Tensor y(s);
  for (int64_t n = 0; n < x.dim(0); ++n)
    std::copy(x.data() + (n * x.dim(1) + c0) * inner, x.data() + (n * x.dim(1) + c1) * inner,
              y.data() + n * (c1 - c0) * inner);
  return y;
}

Tensor add(const Tensor& a, const Tensor& b) {
  if (!a.same_shape(b))
    throw std::invalid_argument("add: shapes " + shape_str(a.shape()) + " and " + shape_str(b.shape()) + " differ");
  Tensor y = a.clone();
  y.add_(b);
  return y;
}

// ---- StyleGAN2 helpers ----------------------------------------------------------------------------------------
Tensor normalize_2nd_moment(const Tensor& z, float eps) {
  z.expect_ndim(2, "normalize_2nd_moment");
  const int64_t n = z.dim(0), f = z.dim(1);
  Tensor y(z.shape());
  for (int64_t i = 0; i < n; ++i) {
    const float* zi = z.data() + i * f;
    double s = 0;
    for (int64_t j = 0; j < f; ++j) s += double(zi[j]) * zi[j];
    float r = float(1.0 / std::sqrt(s / double(f) + eps));
    for (int64_t j = 0; j < f; ++j) y[i * f + j] = zi[j] * r;
  }
  return y;
}

Tensor normalize_2nd_moment_backward(const Tensor& gy, const Tensor& z, float eps) {
  z.expect_ndim(2, "normalize_2nd_moment_backward");
  gy.expect_shape(z.shape(), "normalize_2nd_moment_backward grad_out");
  const int64_t n = z.dim(0), f = z.dim(1);
  Tensor gz(z.shape());
  for (int64_t i = 0; i < n; ++i) {
    const float* zi = z.data() + i * f;
    const float* gi = gy.data() + i * f;
    double s = 0, d = 0;
    for (int64_t j = 0; j < f; ++j) s += double(zi[j]) * zi[j], d += double(gi[j]) * zi[j];
    double r = 1.0 / std::sqrt(s / double(f) + eps);
    double k = r * r * r * d / double(f);
    for (int64_t j = 0; j < f; ++j) gz[i * f + j] = float(r * gi[j] - k * zi[j]);
  }
  return gz;
}

namespace {
int mbstd_groups(const Tensor& x, int group) {
  check4(x, "minibatch_stddev");
  if (group < 1) throw std::invalid_argument("minibatch_stddev: group size must be >= 1");
  int n = int(x.dim(0));
  int g = std::min(group, n);
  if (g < 1 || n % g)
    throw std::invalid_argument("minibatch_stddev: batch " + std::to_string(n) + " is not divisible by group " +
                                std::to_string(g));
  return g;
}
}  // namespace

Tensor minibatch_stddev(const Tensor& x, int group) {
  const int g = mbstd_groups(x, group);
  const int64_t n = x.dim(0), c = x.dim(1), hw = x.dim(2) * x.dim(3), chw = c * hw, m = n / g;
  std::vector<double> stat(size_t(m), 0.0);
  for (int64_t j = 0; j < m; ++j) {
    double acc = 0;
    for (int64_t e = 0; e < chw; ++e) {
      double mu = 0;
      for (int k = 0; k < g; ++k) mu += x[(k * m + j) * chw + e];
      mu /= g;
      double var = 0;
      for (int k = 0; k < g; ++k) {
        double d = x[(k * m + j) * chw + e] - mu;
        var += d * d;
      }
      acc += std::sqrt(var / g + 1e-8);
    }
    stat[size_t(j)] = acc / double(chw);
  }
  Tensor y({n, c + 1, x.dim(2), x.dim(3)});
  for (int64_t i = 0; i < n; ++i) {
    std::copy(x.data() + i * chw, x.data() + (i + 1) * chw, y.data() + i * (chw + hw));
    std::fill(y.data() + i * (chw + hw) + chw, y.data() + (i + 1) * (chw + hw), float(stat[size_t(i % m)]));
  }
  return y;
}

Tensor minibatch_stddev_backward(const Tensor& gy, const Tensor& x, int group) {
  const int g = mbstd_groups(x, group);
  const int64_t n = x.dim(0), c = x.dim(1), hw = x.dim(2) * x.dim(3), chw = c * hw, m = n / g;
  gy.expect_shape({n, c + 1, x.dim(2), x.dim(3)}, "minibatch_stddev_backward grad_out");
  Tensor gx(x.shape());
  std::vector<double> gstat(size_t(m), 0.0);
  for (int64_t i = 0; i < n; ++i) {
    std::copy(gy.data() + i * (chw + hw), gy.data() + i * (chw + hw) + chw, gx.data() + i * chw);
    for (int64_t e = 0; e < hw; ++e) gstat[size_t(i % m)] += gy[i * (chw + hw) + chw + e];
  }
  for (int64_t j = 0; j < m; ++j)
    for (int64_t e = 0; e < chw; ++e) {
      double mu = 0;
      for (int k = 0; k < g; ++k) mu += x[(k * m + j) * chw + e];
      mu /= g;
      double var = 0;
      for (int k = 0; k < g; ++k) {
        double d = x[(k * m + j) * chw + e] - mu;
        var += d * d;
      }
      double sd = std::sqrt(var / g + 1e-8);
      double coef = gstat[size_t(j)] / (double(chw) * g * sd);
      for (int k = 0; k < g; ++k) {
        int64_t idx = (k * m + j) * chw + e;
        gx[idx] += float(coef * (x[idx] - mu));
      }
    }
  return gx;
}

}  // namespace perm::nn
