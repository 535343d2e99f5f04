// Layers (layers.h).
#include "perm/nn/layers.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "conv_core.h"
#include "../cpu/parallel_gemm.h"
#include "perm/nn/init.h"

namespace perm::nn {

using cpu::parallel_sgemm;

namespace {
void add_param(std::vector<NamedParameter>& out, const std::string& prefix, const char* name, Parameter& p) {
  p.name = prefix + name;
  out.push_back({p.name, &p});
}
inline float sigmoidf(float x) {
  return x >= 0 ? 1.f / (1.f + std::exp(-x)) : std::exp(x) / (1.f + std::exp(x));
}
void check_positive(int v, const char* what) {
  if (v <= 0) throw std::invalid_argument(std::string(what) + " must be > 0, got " + std::to_string(v));
}
}  // namespace

// ---- activations -----------------------------------------------------------------------------------------
float default_gain(Act a) { return (a == Act::ReLU || a == Act::LReLU) ? std::sqrt(2.f) : 1.f; }

Act parse_act(const std::string& n) {
  if (n == "linear") return Act::Linear;
  if (n == "relu") return Act::ReLU;
  if (n == "lrelu") return Act::LReLU;
  if (n == "sigmoid") return Act::Sigmoid;
  if (n == "softplus") return Act::Softplus;
  throw std::invalid_argument("activation: unknown name '" + n +
                              "' (expected linear, relu, lrelu, sigmoid or softplus)");
}

Tensor activate(const Tensor& x, Act a, float gain, float slope) {
  Tensor y(x.shape());
  const int64_t n = x.numel();
  const float* xp = x.data();
  float* yp = y.data();
  if (a == Act::Softplus) {
    // The PCA decoder head runs softplus on every texel × hidden unit, where libm's scalar log1p(exp(v)) took
    // ~10 % of the full M: the dispatched kernel runs Eigen's vectorised exp and log1p (same within 2 ulp).
    const auto softplus = cpu::kernels().softplus;
    constexpr int64_t kChunk = 8192;  // fixed chunks: the same floats for any thread count
    const int64_t chunks = (n + kChunk - 1) / kChunk;
#pragma omp parallel for schedule(static) if (n > 65536)
    for (int64_t c = 0; c < chunks; ++c) softplus(xp + c * kChunk, yp + c * kChunk, std::min(kChunk, n - c * kChunk), gain);
    return y;
  }
#pragma omp parallel for schedule(static) if (n > 65536)
  for (int64_t i = 0; i < n; ++i) {
    float v = xp[i], r;
    switch (a) {
      case Act::Linear: r = v; break;
      case Act::ReLU: r = v > 0 ? v : 0.f; break;
      case Act::LReLU: r = v > 0 ? v : v * slope; break;
      case Act::Sigmoid: r = sigmoidf(v); break;
      default: r = v > 20.f ? v : std::log1p(std::exp(v)); break;
    }
    yp[i] = r * gain;
  }
  return y;
}

Tensor activate_backward(const Tensor& gy, const Tensor& x, Act a, float gain, float slope) {
  if (gy.numel() != x.numel())
    throw std::invalid_argument("activate_backward: grad " + shape_str(gy.shape()) + " vs input " +
                                shape_str(x.shape()));
  Tensor gx(x.shape());
  const int64_t n = x.numel();
  const float* xp = x.data();
  const float* gp = gy.data();
  float* op = gx.data();
#pragma omp parallel for schedule(static) if (n > 65536)
  for (int64_t i = 0; i < n; ++i) {
    float v = xp[i], d;
    switch (a) {
      case Act::Linear: d = 1.f; break;
      case Act::ReLU: d = v > 0 ? 1.f : 0.f; break;
      case Act::LReLU: d = v > 0 ? 1.f : slope; break;
      case Act::Sigmoid: { float s = sigmoidf(v); d = s * (1 - s); } break;
      default: d = v > 20.f ? 1.f : sigmoidf(v); break;
    }
    op[i] = gp[i] * d * gain;
  }
  return gx;
}

Activation::Activation(Act a, float gain, float slope)
    : act_(a), gain_(gain < 0 ? default_gain(a) : gain), slope_(slope) {}
Tensor Activation::forward(const Tensor& x) {
  x_ = saved(x);
  return activate(x, act_, gain_, slope_);
}
Tensor Activation::backward(const Tensor& gy) {
  expect_saved(x_, "Activation");
  return activate_backward(gy, x_, act_, gain_, slope_);
}

// ---- fully connected -------------------------------------------------------------------------------------
FullyConnected::FullyConnected(int in, int out, Act act, float lr_mul_, float bias_init, bool bias_, float gain)
    : weight({std::max(out, 0), std::max(in, 0)}), in_features(in), out_features(out), lr_mul(lr_mul_),
      act_(act), gain_(gain < 0 ? default_gain(act) : gain), bias_init_(bias_init), has_bias_(bias_) {
  check_positive(in, "FullyConnected in_features");
  check_positive(out, "FullyConnected out_features");
  if (has_bias_) {
    bias = Parameter({out});
    bias.value.fill(bias_init);
  }
}

void FullyConnected::init(Rng& rng) {
  init_normal(weight.value, rng, 1.f / lr_mul);
  if (has_bias_) bias.value.fill(bias_init_);
}

Tensor FullyConnected::forward(const Tensor& x) {
  x.expect_shape({-1, in_features}, "FullyConnected input");
  x_ = saved(x);
  const int64_t n = x.dim(0);
  const float wg = lr_mul / std::sqrt(float(in_features));
  Tensor y({n, out_features});
  // y [n, out] = x [n, in] * W^T * wg, W [out, in]
  parallel_sgemm(false, true, n, out_features, in_features, wg, x.data(), in_features, weight.value.data(),
                 in_features, y.data(), out_features, false);
  if (has_bias_)
    for (int64_t i = 0; i < n; ++i)
      for (int o = 0; o < out_features; ++o) y[i * out_features + o] += bias.value[o] * lr_mul;
  pre_ = saved(y);
  if (act_ == Act::Linear && gain_ == 1.f) return y;
  return activate(y, act_, gain_);
}

Tensor FullyConnected::backward(const Tensor& gy) {
  expect_saved(x_, "FullyConnected");
  gy.expect_shape({x_.dim(0), out_features}, "FullyConnected grad_out");
  Tensor g = (act_ == Act::Linear && gain_ == 1.f) ? gy : activate_backward(gy, pre_, act_, gain_);
  const int64_t n = x_.dim(0);
  const float wg = lr_mul / std::sqrt(float(in_features));
  Tensor gx({n, in_features});
  // gx [n, in] = g [n, out] * W * wg;  gW [out, in] += g^T * x * wg
  parallel_sgemm(false, false, n, in_features, out_features, wg, g.data(), out_features, weight.value.data(),
                 in_features, gx.data(), in_features, false);
  if (!param_grads_enabled()) return gx;
  parallel_sgemm(true, false, out_features, in_features, n, wg, g.data(), out_features, x_.data(), in_features,
                 weight.grad_buffer().data(), in_features, true);
  if (has_bias_) {
    Tensor& gb = bias.grad_buffer();
    for (int o = 0; o < out_features; ++o) {
      double s = 0;
      for (int64_t i = 0; i < n; ++i) s += g[i * out_features + o];
      gb[o] += float(s) * lr_mul;
    }
  }
  return gx;
}

void FullyConnected::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  add_param(out, prefix, "weight", weight);
  if (has_bias_) add_param(out, prefix, "bias", bias);
}

// ---- conv2d ------------------------------------------------------------------------------------------------
Conv2d::Conv2d(int in, int out, int k, int stride_, int pad_, bool bias_, float weight_gain_)
    : in_channels(in), out_channels(out), kernel(k), stride(stride_), pad(pad_ < 0 ? k / 2 : pad_),
      weight_gain(weight_gain_), has_bias_(bias_) {
  check_positive(in, "Conv2d in_channels");
  check_positive(out, "Conv2d out_channels");
  check_positive(k, "Conv2d kernel");
  check_positive(stride_, "Conv2d stride");
  weight = Parameter({out, in, k, k});
  if (has_bias_) bias = Parameter({out});
}

void Conv2d::init_kaiming_uniform(Rng& rng) {
  int64_t fan_in = int64_t(in_channels) * kernel * kernel;
  init_torch_default(weight.value, rng, fan_in);
  if (has_bias_) init_torch_default(bias.value, rng, fan_in);
}

void Conv2d::init_normal(Rng& rng) {
  nn::init_normal(weight.value, rng, 1.f);
  if (has_bias_) bias.value.zero();
}

Tensor Conv2d::forward(const Tensor& x) {
  x_ = saved(x);
  Tensor w_eff = weight.value;
  if (weight_gain != 1.f) {
    w_eff = weight.value.clone();
    w_eff.mul_(weight_gain);
  }
  w_eff_ = saved(w_eff);
  return conv2d(x, w_eff, has_bias_ ? bias.value : Tensor(), stride, pad);
}

Tensor Conv2d::backward(const Tensor& gy) {
  expect_saved(x_, "Conv2d");
  if (!param_grads_enabled()) return conv2d_backward(gy, x_, w_eff_, stride, pad, nullptr, nullptr);
  Tensor gw = Tensor::zeros(weight.value.shape());
  Tensor gx = conv2d_backward(gy, x_, w_eff_, stride, pad, &gw, has_bias_ ? &bias.grad_buffer() : nullptr);
  weight.grad_buffer().add_(gw, weight_gain);
  return gx;
}

void Conv2d::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  add_param(out, prefix, "weight", weight);
  if (has_bias_) add_param(out, prefix, "bias", bias);
}

// ---- modulated conv ----------------------------------------------------------------------------------------
namespace {
// weight * gain in one pass into a pooled tensor (the same floats as clone() then mul_()), by rows of kk taps
// ([Cout*Cin, kk]); with w2, also each row's sum of squares W2[o,i] = sum_k wg[o,i,k]^2 (in double) in that pass.
Tensor scaled_weight(const Tensor& w, float gain, int64_t kk, Tensor* w2) {
  Tensor out(w.shape());
  const float* src = w.data();
  float* dst = out.data();
  float* sq = w2 ? w2->data() : nullptr;
  const int64_t rows = w.numel() / kk;
#pragma omp parallel for schedule(static) if (detail::worth_threads(w.numel()))
  for (int64_t r = 0; r < rows; ++r) {
    double s = 0;
    for (int64_t t = r * kk; t < (r + 1) * kk; ++t) {
      dst[t] = src[t] * gain;
      s += double(dst[t]) * dst[t];
    }
    if (sq) sq[r] = float(s);
  }
  return out;
}
}  // namespace

ModulatedConv2d::ModulatedConv2d(int in, int out, int k, bool demod, int up_, float weight_gain_)
    : in_channels(in), out_channels(out), kernel(k), up(up_), demodulate(demod), weight_gain(weight_gain_) {
  check_positive(in, "ModulatedConv2d in_channels");
  check_positive(out, "ModulatedConv2d out_channels");
  if (k <= 0 || k % 2 == 0) throw std::invalid_argument("ModulatedConv2d: kernel must be odd, got " + std::to_string(k));
  if (up != 1 && !(up == 2 && k == 3))
    throw std::invalid_argument("ModulatedConv2d: up must be 1, or 2 with a 3x3 kernel (got up " +
                                std::to_string(up) + ", k " + std::to_string(k) + ")");
  weight = Parameter({out, in, k, k});
  fir_ = fir_filter_1331();
}

void ModulatedConv2d::init(Rng& rng) { init_normal(weight.value, rng, 1.f); }

void ModulatedConv2d::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  add_param(out, prefix, "weight", weight);
}

Tensor ModulatedConv2d::forward(const Tensor& x, const Tensor& styles) {
  x.expect_shape({-1, in_channels, -1, -1}, "ModulatedConv2d input");
  const int64_t n = x.dim(0), hw = x.dim(2) * x.dim(3), kk = int64_t(kernel) * kernel;
  styles.expect_shape({n, in_channels}, "ModulatedConv2d styles");
  x_ = saved(x);
  s_ = saved(styles);
  Tensor w2 = demodulate ? Tensor({out_channels, in_channels}) : Tensor();
  const Tensor wg = scaled_weight(weight.value, weight_gain, kk, demodulate ? &w2 : nullptr);
  const auto geom = detail::ConvGeom::make(in_channels, int(x.dim(2)), int(x.dim(3)), out_channels, kernel, 1,
                                           kernel / 2);
  Tensor z;
  if (up == 1 && !grad_enabled() && !detail::conv_is_pointwise(geom)) {
    // Inference: the modulation x * s goes into the conv's columns (the same floats), no image-sized u.
    z = Tensor({n, out_channels, geom.ho, geom.wo});
    detail::conv_forward(geom, int(n), x.data(), wg.data(), z.data(), styles.data());
    u_ = Tensor();
  } else {
    // u = x * s (input-channel modulation)
    Tensor u(x.shape());
#pragma omp parallel for schedule(static) if (detail::worth_threads(x.numel()))
    for (int64_t pl = 0; pl < n * in_channels; ++pl) {
      float s = styles[pl];
      for (int64_t i = 0; i < hw; ++i) u[pl * hw + i] = x[pl * hw + i] * s;
    }
    if (up == 1) {
      z = conv2d(u, wg, Tensor(), 1, kernel / 2);
    } else {
      Tensor t = conv_transpose2d(u, wg, 2);
      z = upfirdn2d(t, fir_, 1, 1, {1, 1, 1, 1}, 4.f);
    }
    u_ = saved(u);
    u = Tensor();  // inference: its storage goes back to the pool before y is allocated
  }
  z_ = saved(z);
  if (!demodulate) {
    w2_ = d_ = Tensor();
    return z;
  }
  // d[n,o] = (sum_i W2[o,i] s[n,i]^2 + 1e-8)^(-1/2), W2 from scaled_weight above
  Tensor d({n, out_channels});
#pragma omp parallel for collapse(2) schedule(static) if (detail::worth_threads(n * out_channels * in_channels))
  for (int64_t b = 0; b < n; ++b)
    for (int o = 0; o < out_channels; ++o) {
      double s = 0;
      for (int i = 0; i < in_channels; ++i) {
        double st = styles[b * in_channels + i];
        s += w2[int64_t(o) * in_channels + i] * st * st;
      }
      d[b * out_channels + o] = float(1.0 / std::sqrt(s + 1e-8));
    }
  w2_ = saved(w2);
  d_ = saved(d);
  // Inference keeps no z for backward: scale it in place instead of a second image-sized tensor.
  Tensor y = grad_enabled() ? Tensor(z.shape()) : z;
  const int64_t ohw = z.dim(2) * z.dim(3);
#pragma omp parallel for schedule(static) if (detail::worth_threads(z.numel()))
  for (int64_t pl = 0; pl < n * out_channels; ++pl) {
    float dv = d[pl];
    for (int64_t i = 0; i < ohw; ++i) y[pl * ohw + i] = z[pl * ohw + i] * dv;
  }
  return y;
}

std::pair<Tensor, Tensor> ModulatedConv2d::backward(const Tensor& gy) {
  expect_saved(z_, "ModulatedConv2d");
  gy.expect_shape(z_.shape(), "ModulatedConv2d grad_out");
  const int64_t n = x_.dim(0), hw = x_.dim(2) * x_.dim(3), ohw = z_.dim(2) * z_.dim(3);
  const int64_t kk = int64_t(kernel) * kernel;
  const Tensor wg = scaled_weight(weight.value, weight_gain, kk, nullptr);
  Tensor gz = gy, gd;
  if (demodulate) {
    gz = Tensor(gy.shape());
    gd = Tensor({n, out_channels});
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel()))
    for (int64_t pl = 0; pl < n * out_channels; ++pl) {
      float d = d_[pl];
      double s = 0;
      for (int64_t i = 0; i < ohw; ++i) {
        gz[pl * ohw + i] = gy[pl * ohw + i] * d;
        s += double(gy[pl * ohw + i]) * z_[pl * ohw + i];
      }
      gd[pl] = float(s);
    }
  }
  const bool pgrads = param_grads_enabled();
  Tensor gwg = pgrads ? Tensor::zeros(weight.value.shape()) : Tensor();
  Tensor gu;
  if (up == 1) {
    gu = conv2d_backward(gz, u_, wg, 1, kernel / 2, pgrads ? &gwg : nullptr, nullptr);
  } else {
    Shape ts{n, out_channels, 2 * x_.dim(2) + 1, 2 * x_.dim(3) + 1};
    Tensor gt = upfirdn2d_backward(gz, ts, fir_, 1, 1, {1, 1, 1, 1}, 4.f);
    gu = conv_transpose2d_backward(gt, u_, wg, 2, pgrads ? &gwg : nullptr);
  }
  Tensor gx(x_.shape()), gs({n, in_channels});
#pragma omp parallel for schedule(static) if (detail::worth_threads(x_.numel()))
  for (int64_t pl = 0; pl < n * in_channels; ++pl) {
    float s = s_[pl];
    double acc = 0;
    for (int64_t i = 0; i < hw; ++i) {
      gx[pl * hw + i] = gu[pl * hw + i] * s;
      acc += double(gu[pl * hw + i]) * x_[pl * hw + i];
    }
    gs[pl] = float(acc);
  }
  if (demodulate) {
    // q = dL/dd * dd/d(sum) ... : dd/ds_i = -d^3 W2[o,i] s_i, dd/dwg[o,i,k] = -d^3 wg[o,i,k] s_i^2
    Tensor q({n, out_channels});
    for (int64_t pl = 0; pl < n * out_channels; ++pl) {
      double d = d_[pl];
      q[pl] = float(-gd[pl] * d * d * d);
    }
    for (int64_t b = 0; b < n; ++b)
      for (int i = 0; i < in_channels; ++i) {
        double acc = 0;
        for (int o = 0; o < out_channels; ++o)
          acc += double(q[b * out_channels + o]) * w2_[int64_t(o) * in_channels + i];
        gs[b * in_channels + i] += float(acc * s_[b * in_channels + i]);
      }
    if (!pgrads) return {gx, gs};
#pragma omp parallel for schedule(static) if (detail::worth_threads(weight.value.numel() * n))
    for (int64_t oi = 0; oi < int64_t(out_channels) * in_channels; ++oi) {
      int64_t o = oi / in_channels, i = oi % in_channels;
      double acc = 0;
      for (int64_t b = 0; b < n; ++b) {
        double st = s_[b * in_channels + i];
        acc += double(q[b * out_channels + o]) * st * st;
      }
      for (int64_t t = 0; t < kk; ++t) gwg[oi * kk + t] += float(acc * wg[oi * kk + t]);
    }
  }
  if (pgrads) weight.grad_buffer().add_(gwg, weight_gain);
  return {gx, gs};
}

// ---- noise, bias_act, prelu ------------------------------------------------------------------------------
NoiseConst::NoiseConst(int h, int w) : noise_strength(Shape{}), noise_const(Tensor::zeros({h, w})) {
  check_positive(h, "NoiseConst height");
  check_positive(w, "NoiseConst width");
}
void NoiseConst::init(Rng& rng) { rng.fill_normal(noise_const); }
Tensor NoiseConst::forward(const Tensor& x) {
  x.expect_shape({-1, -1, noise_const.dim(0), noise_const.dim(1)}, "NoiseConst input");
  Tensor y = x.clone();
  const int64_t hw = noise_const.numel(), np = x.dim(0) * x.dim(1);
  const float s = noise_strength.value[0];
  for (int64_t pl = 0; pl < np; ++pl)
    for (int64_t i = 0; i < hw; ++i) y[pl * hw + i] += noise_const[i] * s;
  return y;
}
Tensor NoiseConst::backward(const Tensor& gy) {
  if (!param_grads_enabled()) return gy;
  const int64_t hw = noise_const.numel(), np = gy.numel() / hw;
  double acc = 0;
  for (int64_t pl = 0; pl < np; ++pl)
    for (int64_t i = 0; i < hw; ++i) acc += double(gy[pl * hw + i]) * noise_const[i];
  noise_strength.grad_buffer()[0] += float(acc);
  return gy;
}
void NoiseConst::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  add_param(out, prefix, "noise_strength", noise_strength);
}
void NoiseConst::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  out.push_back({prefix + "noise_const", &noise_const});
}

namespace {
int64_t inner_size(const Tensor& x, int64_t c, const char* what) {
  if (x.ndim() < 2 || x.dim(1) != c)
    throw std::invalid_argument(std::string(what) + ": expected [N," + std::to_string(c) + ",...], got " +
                                shape_str(x.shape()));
  return x.numel() / (x.dim(0) * c);
}
}  // namespace

BiasAct::BiasAct(int channels, Act act, float gain, float lr_mul)
    : bias({std::max(channels, 0)}), act_(act), gain_(gain < 0 ? default_gain(act) : gain), lr_mul_(lr_mul) {
  check_positive(channels, "BiasAct channels");
}
Tensor BiasAct::forward(const Tensor& x) {
  const int64_t c = bias.value.numel(), inner = inner_size(x, c, "BiasAct input"), np = x.dim(0) * c;
  Tensor pre(x.shape());
#pragma omp parallel for schedule(static) if (detail::worth_threads(x.numel()))
  for (int64_t pl = 0; pl < np; ++pl) {
    float b = bias.value[pl % c] * lr_mul_;
    for (int64_t i = 0; i < inner; ++i) pre[pl * inner + i] = x[pl * inner + i] + b;
  }
  pre_ = saved(pre);
  return activate(pre, act_, gain_);
}
Tensor BiasAct::backward(const Tensor& gy) {
  expect_saved(pre_, "BiasAct");
  Tensor g = activate_backward(gy, pre_, act_, gain_);
  if (!param_grads_enabled()) return g;
  const int64_t c = bias.value.numel(), inner = g.numel() / (g.dim(0) * c);
  Tensor& gb = bias.grad_buffer();
  for (int64_t ch = 0; ch < c; ++ch) {
    double s = 0;
    for (int64_t b = 0; b < g.dim(0); ++b)
      for (int64_t i = 0; i < inner; ++i) s += g[(b * c + ch) * inner + i];
    gb[ch] += float(s) * lr_mul_;
  }
  return g;
}
void BiasAct::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  add_param(out, prefix, "bias", bias);
}

PReLU::PReLU(int channels) : weight({std::max(channels, 0)}) {
  check_positive(channels, "PReLU channels");
  weight.value.fill(0.25f);
}
Tensor PReLU::forward(const Tensor& x) {
  const int64_t c = weight.value.numel(), inner = inner_size(x, c, "PReLU input"), np = x.dim(0) * c;
  x_ = saved(x);
  Tensor y(x.shape());
  for (int64_t pl = 0; pl < np; ++pl) {
    float a = weight.value[pl % c];
    for (int64_t i = 0; i < inner; ++i) {
      float v = x[pl * inner + i];
      y[pl * inner + i] = v > 0 ? v : a * v;
    }
  }
  return y;
}
Tensor PReLU::backward(const Tensor& gy) {
  expect_saved(x_, "PReLU");
  const int64_t c = weight.value.numel(), inner = x_.numel() / (x_.dim(0) * c), np = x_.dim(0) * c;
  gy.expect_shape(x_.shape(), "PReLU grad_out");
  Tensor gx(x_.shape());
  std::vector<double> ga(size_t(c), 0.0);
  for (int64_t pl = 0; pl < np; ++pl) {
    float a = weight.value[pl % c];
    for (int64_t i = 0; i < inner; ++i) {
      float v = x_[pl * inner + i], g = gy[pl * inner + i];
      gx[pl * inner + i] = v > 0 ? g : a * g;
      if (v <= 0) ga[size_t(pl % c)] += double(g) * v;
    }
  }
  if (param_grads_enabled()) {
    Tensor& gw = weight.grad_buffer();
    for (int64_t ch = 0; ch < c; ++ch) gw[ch] += float(ga[size_t(ch)]);
  }
  return gx;
}
void PReLU::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  add_param(out, prefix, "weight", weight);
}

// ---- batch norm ------------------------------------------------------------------------------------------
BatchNorm2d::BatchNorm2d(int channels, float eps, float momentum)
    : weight({std::max(channels, 0)}), bias({std::max(channels, 0)}), running_mean(Tensor::zeros({channels})),
      running_var(Tensor::full({channels}, 1.f)), num_batches_tracked(Tensor::zeros({})), eps_(eps),
      momentum_(momentum) {
  check_positive(channels, "BatchNorm2d channels");
  weight.value.fill(1.f);
}

Tensor BatchNorm2d::forward(const Tensor& x) {
  const int64_t c = weight.value.numel();
  x.expect_shape({-1, c, -1, -1}, "BatchNorm2d input");
  const int64_t n = x.dim(0), hw = x.dim(2) * x.dim(3), cnt = n * hw;
  cached_training_ = training_;
  Tensor inv_std({c}), mean({c});
  if (training_) {
    if (cnt < 2)
      throw std::invalid_argument("BatchNorm2d: training needs more than one value per channel, got input " +
                                  shape_str(x.shape()));
#pragma omp parallel for schedule(static) if (detail::worth_threads(x.numel()))
    for (int64_t ch = 0; ch < c; ++ch) {
      double s = 0, s2 = 0;
      for (int64_t b = 0; b < n; ++b)
        for (int64_t i = 0; i < hw; ++i) s += x[(b * c + ch) * hw + i];
      double mu = s / double(cnt);
      for (int64_t b = 0; b < n; ++b)
        for (int64_t i = 0; i < hw; ++i) {
          double d = x[(b * c + ch) * hw + i] - mu;
          s2 += d * d;
        }
      double var = s2 / double(cnt);
      mean[ch] = float(mu);
      inv_std[ch] = float(1.0 / std::sqrt(var + eps_));
      running_mean[ch] = float((1.0 - momentum_) * running_mean[ch] + momentum_ * mu);
      running_var[ch] = float((1.0 - momentum_) * running_var[ch] + momentum_ * s2 / double(cnt - 1));
    }
    num_batches_tracked[0] += 1.f;
  } else {
    for (int64_t ch = 0; ch < c; ++ch) {
      mean[ch] = running_mean[ch];
      inv_std[ch] = float(1.0 / std::sqrt(double(running_var[ch]) + eps_));
    }
  }
  const bool keep = grad_enabled();
  inv_std_ = saved(inv_std);
  xhat_ = keep ? Tensor(x.shape()) : Tensor();
  float* xhat = keep ? xhat_.data() : nullptr;
  Tensor y(x.shape());
#pragma omp parallel for schedule(static) if (detail::worth_threads(x.numel()))
  for (int64_t pl = 0; pl < n * c; ++pl) {
    int64_t ch = pl % c;
    float mu = mean[ch], is = inv_std[ch], g = weight.value[ch], b = bias.value[ch];
    for (int64_t i = 0; i < hw; ++i) {
      float h = (x[pl * hw + i] - mu) * is;
      if (xhat) xhat[pl * hw + i] = h;
      y[pl * hw + i] = h * g + b;
    }
  }
  return y;
}

Tensor BatchNorm2d::backward(const Tensor& gy) {
  expect_saved(xhat_, "BatchNorm2d");
  gy.expect_shape(xhat_.shape(), "BatchNorm2d grad_out");
  const bool pgrads = param_grads_enabled();
  float* gw = pgrads ? weight.grad_buffer().data() : nullptr;
  float* gb = pgrads ? bias.grad_buffer().data() : nullptr;
  const int64_t c = weight.value.numel(), n = gy.dim(0), hw = gy.dim(2) * gy.dim(3), cnt = n * hw;
  Tensor gx(gy.shape());
#pragma omp parallel for schedule(static) if (detail::worth_threads(gy.numel()))
  for (int64_t ch = 0; ch < c; ++ch) {
    double sg = 0, sgx = 0;
    for (int64_t b = 0; b < n; ++b)
      for (int64_t i = 0; i < hw; ++i) {
        int64_t j = (b * c + ch) * hw + i;
        sg += gy[j];
        sgx += double(gy[j]) * xhat_[j];
      }
    if (pgrads) {
      gw[ch] += float(sgx);
      gb[ch] += float(sg);
    }
    float k = weight.value[ch] * inv_std_[ch];
    for (int64_t b = 0; b < n; ++b)
      for (int64_t i = 0; i < hw; ++i) {
        int64_t j = (b * c + ch) * hw + i;
        gx[j] = cached_training_
                    ? float(k * (gy[j] - sg / double(cnt) - xhat_[j] * sgx / double(cnt)))
                    : k * gy[j];
      }
  }
  return gx;
}

void BatchNorm2d::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  add_param(out, prefix, "weight", weight);
  add_param(out, prefix, "bias", bias);
}
void BatchNorm2d::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  out.push_back({prefix + "running_mean", &running_mean});
  out.push_back({prefix + "running_var", &running_var});
  out.push_back({prefix + "num_batches_tracked", &num_batches_tracked});
}

// ---- pools, SE, resampling, shape modules -----------------------------------------------------------------
Tensor MaxPool2d::forward(const Tensor& x) {
  x_shape_ = x.shape();
  if (!grad_enabled()) {
    std::vector<int64_t>().swap(argmax_);  // inference: no argmax kept (8 bytes per output)
    return max_pool2d(x, k_, nullptr);
  }
  return max_pool2d(x, k_, &argmax_);
}
Tensor MaxPool2d::backward(const Tensor& gy) { return max_pool2d_backward(gy, x_shape_, argmax_); }

Tensor AvgPool2d::forward(const Tensor& x) {
  x.expect_ndim(4, "AvgPool2d input");
  x_shape_ = x.shape();
  if (a_ > 0) return adaptive_avg_pool2d(x, a_, b_);
  int k = -a_;
  if (x.dim(2) % k || x.dim(3) % k)
    throw std::invalid_argument("AvgPool2d: kernel " + std::to_string(k) + " must divide the input size " +
                                shape_str(x.shape()));
  return adaptive_avg_pool2d(x, int(x.dim(2) / k), int(x.dim(3) / k));
}
Tensor AvgPool2d::backward(const Tensor& gy) { return adaptive_avg_pool2d_backward(gy, x_shape_); }

SqueezeExcitation::SqueezeExcitation(int channels, int reduction)
    : fc1(channels, std::max(1, channels / std::max(reduction, 1)), 1, 1, 0, false),
      fc2(std::max(1, channels / std::max(reduction, 1)), channels, 1, 1, 0, false) {
  if (reduction <= 0) throw std::invalid_argument("SqueezeExcitation: reduction must be > 0");
}
void SqueezeExcitation::init_kaiming_uniform(Rng& rng) {
  fc1.init_kaiming_uniform(rng);
  fc2.init_kaiming_uniform(rng);
}
Tensor SqueezeExcitation::forward(const Tensor& x) {
  x.expect_shape({-1, fc1.in_channels, -1, -1}, "SqueezeExcitation input");
  x_ = saved(x);
  Tensor pooled = adaptive_avg_pool2d(x, 1, 1);
  Tensor h = fc1.forward(pooled);
  Tensor e = fc2.forward(activate(h, Act::ReLU, 1.f));
  Tensor s = activate(e, Act::Sigmoid, 1.f);
  h_ = saved(h);
  s_ = saved(s);
  Tensor y(x.shape());
  const int64_t hw = x.dim(2) * x.dim(3);
  for (int64_t pl = 0; pl < x.dim(0) * x.dim(1); ++pl)
    for (int64_t i = 0; i < hw; ++i) y[pl * hw + i] = x[pl * hw + i] * s[pl];
  return y;
}
Tensor SqueezeExcitation::backward(const Tensor& gy) {
  expect_saved(x_, "SqueezeExcitation");
  gy.expect_shape(x_.shape(), "SqueezeExcitation grad_out");
  const int64_t hw = x_.dim(2) * x_.dim(3), np = x_.dim(0) * x_.dim(1);
  Tensor ge(s_.shape());
  for (int64_t pl = 0; pl < np; ++pl) {
    double acc = 0;
    for (int64_t i = 0; i < hw; ++i) acc += double(gy[pl * hw + i]) * x_[pl * hw + i];
    float s = s_[pl];
    ge[pl] = float(acc) * s * (1.f - s);
  }
  Tensor gh = activate_backward(fc2.backward(ge), h_, Act::ReLU, 1.f);
  Tensor gpool = fc1.backward(gh);
  Tensor gx(x_.shape());
  for (int64_t pl = 0; pl < np; ++pl) {
    float s = s_[pl], gp = gpool[pl] / float(hw);
    for (int64_t i = 0; i < hw; ++i) gx[pl * hw + i] = gy[pl * hw + i] * s + gp;
  }
  return gx;
}
void SqueezeExcitation::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  fc1.collect_parameters(prefix + "fc1.", out);
  fc2.collect_parameters(prefix + "fc2.", out);
}

Tensor ResizeBilinear::forward(const Tensor& x) {
  x_shape_ = x.shape();
  return resize_bilinear(x, oh_, ow_, ac_);
}
Tensor ResizeBilinear::backward(const Tensor& gy) { return resize_bilinear_backward(gy, x_shape_, ac_); }

Tensor Upsample2d::forward(const Tensor& x) {
  x_shape_ = x.shape();
  return upsample2d(x);
}
Tensor Upsample2d::backward(const Tensor& gy) { return upsample2d_backward(gy, x_shape_); }

Tensor Flatten::forward(const Tensor& x) {
  x_shape_ = x.shape();
  return x.flatten();
}
Tensor Flatten::backward(const Tensor& gy) { return gy.reshape(x_shape_); }

Tensor Reshape::forward(const Tensor& x) {
  x_shape_ = x.shape();
  return x.reshape(shape_);
}
Tensor Reshape::backward(const Tensor& gy) { return gy.reshape(x_shape_); }

Tensor Normalize2ndMoment::forward(const Tensor& x) {
  x_ = saved(x);
  return normalize_2nd_moment(x);
}
Tensor Normalize2ndMoment::backward(const Tensor& gy) {
  expect_saved(x_, "Normalize2ndMoment");
  return normalize_2nd_moment_backward(gy, x_);
}

Tensor MinibatchStd::forward(const Tensor& x) {
  x_ = saved(x);
  return minibatch_stddev(x, group_);
}
Tensor MinibatchStd::backward(const Tensor& gy) {
  expect_saved(x_, "MinibatchStd");
  return minibatch_stddev_backward(gy, x_, group_);
}

}  // namespace perm::nn
