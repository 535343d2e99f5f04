// VAE encoder (Bottleneck_IR_SE stack + FC to μ / logvar) of the residual texture, PERM_REFERENCE §4.5.
#include "perm/model/encoder.h"

#include <cmath>
#include <stdexcept>
#include <string>

#include "perm/nn/ops.h"
#include "model/model_detail.h"

namespace perm::model {

using nn::NamedBuffer;
using nn::NamedParameter;
using nn::Tensor;

namespace {
using detail::check_positive;
}  // namespace

// ---- Subsample2 -----------------------------------------------------------------------------------------

Tensor Subsample2::forward(const Tensor& x) {
  x.expect_ndim(4, "Subsample2 input");
  x_shape_ = x.shape();
  const int64_t N = x.dim(0), C = x.dim(1), H = x.dim(2), W = x.dim(3), Ho = (H + 1) / 2, Wo = (W + 1) / 2;
  Tensor y({N, C, Ho, Wo});
  for (int64_t p = 0; p < N * C; ++p)
    for (int64_t i = 0; i < Ho; ++i)
      for (int64_t j = 0; j < Wo; ++j) y[(p * Ho + i) * Wo + j] = x[(p * H + 2 * i) * W + 2 * j];
  return y;
}

Tensor Subsample2::backward(const Tensor& gy) {
  const int64_t N = x_shape_[0], C = x_shape_[1], H = x_shape_[2], W = x_shape_[3], Ho = (H + 1) / 2,
                Wo = (W + 1) / 2;
  gy.expect_shape({N, C, Ho, Wo}, "Subsample2 grad_out");
  Tensor gx = Tensor::zeros(x_shape_);
  for (int64_t p = 0; p < N * C; ++p)
    for (int64_t i = 0; i < Ho; ++i)
      for (int64_t j = 0; j < Wo; ++j) gx[(p * H + 2 * i) * W + 2 * j] = gy[(p * Ho + i) * Wo + j];
  return gx;
}

// ---- Bottleneck_IR_SE -----------------------------------------------------------------------------------

BottleneckIRSE::BottleneckIRSE(int in, int out, int se_reduction) {
  check_positive(in, "BottleneckIRSE in_channels");
  check_positive(out, "BottleneckIRSE out_channels");
  conv.emplace<nn::BatchNorm2d>("0", in);
  convs_.push_back(&conv.emplace<nn::Conv2d>("1", in, out, 3, 1, 1, false));
  conv.emplace<nn::PReLU>("2", out);
  convs_.push_back(&conv.emplace<nn::Conv2d>("3", out, out, 3, 2, 1, false));
  conv.emplace<nn::BatchNorm2d>("4", out);
  se_ = &conv.emplace<nn::SqueezeExcitation>("5", out, se_reduction);
  if (in == out) {
    shortcut.emplace<Subsample2>("0");
  } else {
    convs_.push_back(&shortcut.emplace<nn::Conv2d>("0", in, out, 1, 2, 0, false));
    shortcut.emplace<nn::BatchNorm2d>("1", out);
  }
}

void BottleneckIRSE::init(nn::Rng& rng) {
  for (nn::Conv2d* c : convs_) c->init_kaiming_uniform(rng);
  se_->init_kaiming_uniform(rng);
}

Tensor BottleneckIRSE::forward(const Tensor& x) {
  Tensor y = conv.forward(x);
  return y.add_(shortcut.forward(x));  // y is a fresh tensor owned here
}

Tensor BottleneckIRSE::backward(const Tensor& gy) {
  Tensor gx = conv.backward(gy);
  return gx.add_(shortcut.backward(gy));
}

void BottleneckIRSE::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  shortcut.collect_parameters(prefix + "shortcut.", out);
  conv.collect_parameters(prefix + "conv.", out);
}
void BottleneckIRSE::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  shortcut.collect_buffers(prefix + "shortcut.", out);
  conv.collect_buffers(prefix + "conv.", out);
}
void BottleneckIRSE::set_training(bool on) {
  training_ = on;
  conv.set_training(on);
  shortcut.set_training(on);
}

// ---- Encoder --------------------------------------------------------------------------------------------

namespace {
const EncoderConfig& checked(const EncoderConfig& c) {
  check_positive(c.in_channels, "EncoderConfig in_channels");
  check_positive(c.embed_channels, "EncoderConfig embed_channels");
  check_positive(c.pool, "EncoderConfig pool");
  check_positive(c.w_dim, "EncoderConfig w_dim");
  check_positive(c.se_reduction, "EncoderConfig se_reduction");
  if (c.channels.empty()) throw std::invalid_argument("EncoderConfig channels: expected at least one block");
  for (int ch : c.channels) check_positive(ch, "EncoderConfig channels entry");
  if (!(c.fc_lr_mul > 0.f) || !std::isfinite(c.fc_lr_mul))
    throw std::invalid_argument("EncoderConfig fc_lr_mul: expected a positive finite number");
  return c;
}
}  // namespace

Encoder::Encoder(const EncoderConfig& cfg)
    : pool(nn::AvgPool2d::adaptive(checked(cfg).pool, cfg.pool)),
      fc(cfg.channels.back() * cfg.pool * cfg.pool, 2 * cfg.w_dim, nn::Act::Linear, cfg.fc_lr_mul),
      w_avg(Tensor::zeros({cfg.w_dim})),
      cfg_(cfg) {
  embed_conv_ = &embed.emplace<nn::Conv2d>("0", cfg.in_channels, cfg.embed_channels, 3, 1, 1, false);
  embed.emplace<nn::BatchNorm2d>("1", cfg.embed_channels);
  embed.emplace<nn::PReLU>("2", cfg.embed_channels);
  int c = cfg.embed_channels;
  for (int out : cfg.channels) {
    body.push_back(std::make_unique<BottleneckIRSE>(c, out, cfg.se_reduction));
    c = out;
  }
}

void Encoder::init(nn::Rng& rng) {
  embed_conv_->init_kaiming_uniform(rng);
  for (auto& b : body) b->init(rng);
  fc.init(rng);
}

EncoderOutput Encoder::forward(const Tensor& x, const Tensor& eps) {
  x.expect_shape({-1, cfg_.in_channels, -1, -1}, "Encoder input");
  const int64_t N = x.dim(0), D = cfg_.w_dim;
  if (!eps.empty()) eps.expect_shape({N, D}, "Encoder eps");
  Tensor h = embed.forward(x);
  for (auto& b : body) h = b->forward(h);
  h = pool.forward(h);
  pooled_shape_ = h.shape();
  Tensor out = fc.forward(h.flatten());  // [N, 2D], (C,H,W) flatten order
  EncoderOutput r{Tensor({N, D}), Tensor({N, D}), Tensor({N, D})};
  for (int64_t n = 0; n < N; ++n)
    for (int64_t d = 0; d < D; ++d) {
      const float mu = out[n * 2 * D + d], lv = out[n * 2 * D + D + d];
      r.mu[n * D + d] = mu;
      r.logvar[n * D + d] = lv;
      r.w[n * D + d] = eps.empty() ? mu : mu + eps[n * D + d] * std::exp(0.5f * lv);
    }
  eps_ = eps;
  logvar_ = r.logvar;
  return r;
}

Tensor Encoder::backward(const Tensor& grad_w, const Tensor& grad_mu, const Tensor& grad_logvar) {
  if (logvar_.empty()) throw std::logic_error("Encoder::backward called before forward");
  const int64_t N = logvar_.dim(0), D = cfg_.w_dim;
  for (const Tensor* g : {&grad_w, &grad_mu, &grad_logvar})
    if (!g->empty()) g->expect_shape({N, D}, "Encoder output gradient");
  Tensor gout = Tensor::zeros({N, 2 * D});
  for (int64_t n = 0; n < N; ++n)
    for (int64_t d = 0; d < D; ++d) {
      const int64_t i = n * D + d;
      float gmu = grad_mu.empty() ? 0.f : grad_mu[i];
      float glv = grad_logvar.empty() ? 0.f : grad_logvar[i];
      if (!grad_w.empty()) {
        gmu += grad_w[i];
        if (!eps_.empty()) glv += grad_w[i] * eps_[i] * 0.5f * std::exp(0.5f * logvar_[i]);
      }
      gout[n * 2 * D + d] = gmu;
      gout[n * 2 * D + D + d] = glv;
    }
  Tensor g = pool.backward(fc.backward(gout).reshape(pooled_shape_));
  for (auto it = body.rbegin(); it != body.rend(); ++it) g = (*it)->backward(g);
  return embed.backward(g);
}

std::vector<NamedParameter> Encoder::parameters(const std::string& prefix) {
  std::vector<NamedParameter> out;
  embed.collect_parameters(prefix + "embed.", out);
  for (size_t i = 0; i < body.size(); ++i) body[i]->collect_parameters(prefix + "conv" + std::to_string(i) + ".", out);
  fc.collect_parameters(prefix + "fc.", out);
  return out;
}

std::vector<NamedBuffer> Encoder::buffers(const std::string& prefix) {
  std::vector<NamedBuffer> out;
  embed.collect_buffers(prefix + "embed.", out);
  for (size_t i = 0; i < body.size(); ++i) body[i]->collect_buffers(prefix + "conv" + std::to_string(i) + ".", out);
  out.push_back({prefix + "w_avg", &w_avg});
  return out;
}

void Encoder::set_training(bool on) {
  embed.set_training(on);
  for (auto& b : body) b->set_training(on);
}

void Encoder::zero_grad() {
  for (auto& p : parameters()) p.param->zero_grad();
}

int64_t Encoder::num_trainable() {
  int64_t n = 0;
  for (auto& p : parameters()) n += p.param->value.numel();
  return n;
}

void Encoder::update_w_avg(const Tensor& mu, float beta) {
  mu.expect_shape({-1, cfg_.w_dim}, "Encoder::update_w_avg mu");
  if (mu.dim(0) == 0) throw std::invalid_argument("Encoder::update_w_avg mu: expected at least one row");
  const int64_t N = mu.dim(0), D = cfg_.w_dim;
  for (int64_t d = 0; d < D; ++d) {
    double m = 0;
    for (int64_t n = 0; n < N; ++n) m += mu[n * D + d];
    w_avg[d] = float(beta * w_avg[d] + (1.0 - beta) * (m / double(N)));
  }
}

// ---- input normalisation and KL -------------------------------------------------------------------------

namespace {
void check_stats(const Tensor& t, int64_t c, const char* what) {
  if (t.numel() != c)
    throw std::invalid_argument(std::string("encoder_input ") + what + ": expected " + std::to_string(c) +
                                " values ([C] or [1,C,1,1]), got shape " + nn::shape_str(t.shape()));
}
}  // namespace

Tensor encoder_input(const Tensor& residual, const Tensor& mask, const Tensor& mean, const Tensor& std) {
  residual.expect_ndim(4, "encoder_input residual");
  const int64_t N = residual.dim(0), C = residual.dim(1), hw = residual.dim(2) * residual.dim(3);
  mask.expect_shape({N, 1, residual.dim(2), residual.dim(3)}, "encoder_input mask");
  check_stats(mean, C, "mean");
  check_stats(std, C, "std");
  for (int64_t c = 0; c < C; ++c)
    if (!(std[c] > 0.f) || !std::isfinite(std[c]))
      throw std::invalid_argument("encoder_input std: entry " + std::to_string(c) + " must be positive and finite");
  Tensor x({N, C + 1, residual.dim(2), residual.dim(3)});
  for (int64_t n = 0; n < N; ++n) {
    for (int64_t c = 0; c < C; ++c) {
      const float m = mean[c], inv = 1.f / std[c];
      const float* src = residual.data() + (n * C + c) * hw;
      float* dst = x.data() + (n * (C + 1) + c) * hw;
      for (int64_t i = 0; i < hw; ++i) dst[i] = (src[i] - m) * inv;
    }
    const float* ms = mask.data() + n * hw;
    float* dst = x.data() + (n * (C + 1) + C) * hw;
    for (int64_t i = 0; i < hw; ++i) dst[i] = ms[i] * 2.f - 1.f;
  }
  return x;
}

Tensor encoder_input_backward(const Tensor& g, const Tensor& std) {
  g.expect_ndim(4, "encoder_input_backward grad");
  const int64_t N = g.dim(0), C = g.dim(1) - 1, hw = g.dim(2) * g.dim(3);
  check_stats(std, C, "std");
  Tensor gr({N, C, g.dim(2), g.dim(3)});
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c) {
      const float inv = 1.f / std[c];
      const float* src = g.data() + (n * (C + 1) + c) * hw;
      float* dst = gr.data() + (n * C + c) * hw;
      for (int64_t i = 0; i < hw; ++i) dst[i] = src[i] * inv;
    }
  return gr;
}

KlDivergence kl_divergence(const Tensor& mu, const Tensor& logvar) {
  mu.expect_ndim(2, "kl_divergence mu");
  logvar.expect_shape(mu.shape(), "kl_divergence logvar");
  const int64_t N = mu.dim(0);
  if (N == 0) throw std::invalid_argument("kl_divergence: expected at least one sample");
  KlDivergence r{0.0, Tensor(mu.shape()), Tensor(mu.shape())};
  double s = 0;
  for (int64_t i = 0; i < mu.numel(); ++i) {
    const double m = mu[i], lv = logvar[i], e = std::exp(lv);
    s += 1.0 + lv - m * m - e;
    r.grad_mu[i] = float(m / double(N));
    r.grad_logvar[i] = float((e - 1.0) / (2.0 * double(N)));
  }
  r.value = -0.5 * s / double(N);
  return r;
}

}  // namespace perm::model
