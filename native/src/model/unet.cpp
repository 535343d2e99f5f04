// U-Net blocks and the hybrid super-resolution upsampler (PERM_REFERENCE §4.4).
#include "perm/model/unet.h"

#include <algorithm>
#include <array>
#include <stdexcept>
#include <string>

#include "perm/nn/init.h"
#include "perm/nn/ops.h"
#include "model/model_detail.h"

namespace perm::model {

using nn::NamedBuffer;
using nn::NamedParameter;
using nn::Tensor;

namespace {

using detail::check_positive;

void collect_bn(nn::BatchNorm2d& bn, const std::string& p, std::vector<NamedParameter>& out) {
  bn.collect_parameters(p, out);
}

}  // namespace

// ---- DoubleConv -----------------------------------------------------------------------------------------

DoubleConv::DoubleConv(int in, int out, int mid)
    : conv0_(in, mid < 0 ? out : mid, 3, 1, 1, false),
      conv1_(mid < 0 ? out : mid, out, 3, 1, 1, false),
      bn0_(mid < 0 ? out : mid),
      bn1_(out),
      relu0_(nn::Act::ReLU, 1.f),
      relu1_(nn::Act::ReLU, 1.f) {}

void DoubleConv::init(nn::Rng& rng) {
  conv0_.init_kaiming_uniform(rng);
  conv1_.init_kaiming_uniform(rng);
}

Tensor DoubleConv::forward(const Tensor& x) {
  Tensor y = relu0_.forward(bn0_.forward(conv0_.forward(x)));
  return relu1_.forward(bn1_.forward(conv1_.forward(y)));
}

Tensor DoubleConv::backward(const Tensor& gy) {
  Tensor g = conv1_.backward(bn1_.backward(relu1_.backward(gy)));
  return conv0_.backward(bn0_.backward(relu0_.backward(g)));
}

void DoubleConv::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  const std::string p = prefix + "double_conv.";
  conv0_.collect_parameters(p + "0.", out);
  collect_bn(bn0_, p + "1.", out);
  conv1_.collect_parameters(p + "3.", out);
  collect_bn(bn1_, p + "4.", out);
}

void DoubleConv::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  const std::string p = prefix + "double_conv.";
  bn0_.collect_buffers(p + "1.", out);
  bn1_.collect_buffers(p + "4.", out);
}

void DoubleConv::set_training(bool on) {
  training_ = on;
  bn0_.set_training(on);
  bn1_.set_training(on);
}

// ---- Down / Up ------------------------------------------------------------------------------------------

Down::Down(int in, int out) : pool(2), conv(in, out) {}

Tensor Down::forward(const Tensor& x) {
  if (x.ndim() != 4 || x.dim(2) % 2 != 0 || x.dim(3) % 2 != 0)
    throw std::invalid_argument("UNet Down input: expected [N,C,H,W] with even H and W, got " +
                                nn::shape_str(x.shape()));
  return conv.forward(pool.forward(x));
}
Tensor Down::backward(const Tensor& gy) { return pool.backward(conv.backward(gy)); }
void Down::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  conv.collect_parameters(prefix + "maxpool_conv.1.", out);
}
void Down::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  conv.collect_buffers(prefix + "maxpool_conv.1.", out);
}
void Down::set_training(bool on) {
  training_ = on;
  conv.set_training(on);
}

Up::Up(int in, int out) : conv(in, out, in / 2) {}

Tensor Up::forward(const Tensor& coarse, const Tensor& skip) {
  coarse.expect_ndim(4, "UNet Up coarse input");
  skip.expect_shape({coarse.dim(0), -1, 2 * coarse.dim(2), 2 * coarse.dim(3)}, "UNet Up skip input");
  coarse_shape_ = coarse.shape();
  skip_channels_ = skip.dim(1);
  Tensor up = nn::resize_bilinear(coarse, int(2 * coarse.dim(2)), int(2 * coarse.dim(3)), false);
  return conv.forward(nn::concat_channels(skip, up));  // order [skip, upsampled]
}

std::pair<Tensor, Tensor> Up::backward(const Tensor& gy) {
  Tensor g = conv.backward(gy);
  auto [gskip, gup] = nn::concat_channels_backward(g, skip_channels_);
  return {nn::resize_bilinear_backward(gup, coarse_shape_, false), gskip};
}

void Up::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  conv.collect_parameters(prefix + "conv.", out);
}
void Up::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  conv.collect_buffers(prefix + "conv.", out);
}

// ---- UNet -----------------------------------------------------------------------------------------------

namespace {
const UNetConfig& checked(const UNetConfig& c) {
  check_positive(c.in_channels, "UNetConfig in_channels");
  check_positive(c.out_channels, "UNetConfig out_channels");
  check_positive(c.base_channels, "UNetConfig base_channels");
  return c;
}
}  // namespace

UNet::UNet(const UNetConfig& cfg_in)
    : inc(checked(cfg_in).in_channels, cfg_in.base_channels),
      down1(cfg_in.base_channels, 2 * cfg_in.base_channels),
      down2(2 * cfg_in.base_channels, 4 * cfg_in.base_channels),
      down3(4 * cfg_in.base_channels, 8 * cfg_in.base_channels),
      down4(8 * cfg_in.base_channels, 8 * cfg_in.base_channels),  // 16 base / 2 (bilinear)
      up1(16 * cfg_in.base_channels, 4 * cfg_in.base_channels),
      up2(8 * cfg_in.base_channels, 2 * cfg_in.base_channels),
      up3(4 * cfg_in.base_channels, cfg_in.base_channels),
      up4(2 * cfg_in.base_channels, cfg_in.base_channels),
      outc(cfg_in.base_channels, cfg_in.out_channels, 1, 1, 0, true),
      cfg_(cfg_in) {}

void UNet::init(nn::Rng& rng) {
  inc.init(rng);
  for (Down* d : {&down1, &down2, &down3, &down4}) d->conv.init(rng);
  for (Up* u : {&up1, &up2, &up3, &up4}) u->conv.init(rng);
  outc.init_kaiming_uniform(rng);
}

Tensor UNet::forward(const Tensor& x) {
  x.expect_shape({-1, cfg_.in_channels, -1, -1}, "UNet input");
  if (x.dim(2) % 16 != 0 || x.dim(3) % 16 != 0 || x.dim(2) == 0 || x.dim(3) == 0)
    throw std::invalid_argument("UNet input: expected H and W positive multiples of 16, got " +
                                nn::shape_str(x.shape()));
  x_shape_ = x.shape();
  Tensor x1 = inc.forward(x);
  Tensor x2 = down1.forward(x1);
  Tensor x3 = down2.forward(x2);
  Tensor x4 = down3.forward(x3);
  Tensor x5 = down4.forward(x4);
  Tensor y = up1.forward(x5, x4);
  y = up2.forward(y, x3);
  y = up3.forward(y, x2);
  y = up4.forward(y, x1);
  return outc.forward(y);
}

Tensor UNet::backward(const Tensor& gy) {
  Tensor g = outc.backward(gy);
  auto [g3, gs1] = up4.backward(g);
  auto [g2, gs2] = up3.backward(g3);
  auto [g1, gs3] = up2.backward(g2);
  auto [g5, gs4] = up1.backward(g1);
  Tensor g4 = down4.backward(g5);
  g4.add_(gs4);
  Tensor gx3 = down3.backward(g4);
  gx3.add_(gs3);
  Tensor gx2 = down2.backward(gx3);
  gx2.add_(gs2);
  Tensor gx1 = down1.backward(gx2);
  gx1.add_(gs1);
  return inc.backward(gx1);
}

void UNet::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  inc.collect_parameters(prefix + "inc.", out);
  down1.collect_parameters(prefix + "down1.", out);
  down2.collect_parameters(prefix + "down2.", out);
  down3.collect_parameters(prefix + "down3.", out);
  down4.collect_parameters(prefix + "down4.", out);
  up1.collect_parameters(prefix + "up1.", out);
  up2.collect_parameters(prefix + "up2.", out);
  up3.collect_parameters(prefix + "up3.", out);
  up4.collect_parameters(prefix + "up4.", out);
  outc.collect_parameters(prefix + "outc.conv.", out);
}

void UNet::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  inc.collect_buffers(prefix + "inc.", out);
  down1.collect_buffers(prefix + "down1.", out);
  down2.collect_buffers(prefix + "down2.", out);
  down3.collect_buffers(prefix + "down3.", out);
  down4.collect_buffers(prefix + "down4.", out);
  up1.collect_buffers(prefix + "up1.", out);
  up2.collect_buffers(prefix + "up2.", out);
  up3.collect_buffers(prefix + "up3.", out);
  up4.collect_buffers(prefix + "up4.", out);
}

void UNet::set_training(bool on) {
  training_ = on;
  inc.set_training(on);
  for (Down* d : {&down1, &down2, &down3, &down4}) d->set_training(on);
  for (Up* u : {&up1, &up2, &up3, &up4}) u->set_training(on);
}

int64_t UNet::num_trainable() {
  int64_t n = 0;
  for (auto& p : parameters()) n += p.param->value.numel();
  return n;
}

// ---- knn_index ------------------------------------------------------------------------------------------

std::vector<int64_t> build_knn_index(int gr, int r, int k) {
  check_positive(gr, "build_knn_index guide_resolution");
  check_positive(r, "build_knn_index resolution");
  check_positive(k, "build_knn_index k");
  if (gr > r)
    throw std::invalid_argument("build_knn_index: guide_resolution " + std::to_string(gr) +
                                " must not exceed resolution " + std::to_string(r));
  if (int64_t(gr) * gr < k)
    throw std::invalid_argument("build_knn_index: k = " + std::to_string(k) + " exceeds the " +
                                std::to_string(int64_t(gr) * gr) + " guide texels");
  // Guide grid positions in texel units of the r-grid (nearest downsampling picks floor(i r / gr)).
  std::vector<int64_t> pos(static_cast<size_t>(gr));
  for (int i = 0; i < gr; ++i) pos[size_t(i)] = int64_t(i) * r / gr;
  // The k nearest guides in 2-D lie in the k nearest rows × the k nearest columns (by (|d|, index)): a
  // guide outside them has k guides in its own column (or row) that beat it in (distance, index).
  const int kk = std::min(k, gr);
  auto nearest_1d = [&](int64_t x, std::vector<int>& sel) {
    sel.clear();
    // pos is increasing: start at the closest and grow outward, preferring the lower index on ties.
    int hi = int(std::lower_bound(pos.begin(), pos.end(), x) - pos.begin());
    int lo = hi - 1;
    while (int(sel.size()) < kk) {
      if (lo < 0) { sel.push_back(hi++); continue; }
      if (hi >= gr) { sel.push_back(lo--); continue; }
      if (x - pos[size_t(lo)] <= pos[size_t(hi)] - x) sel.push_back(lo--);
      else sel.push_back(hi++);
    }
  };
  std::vector<int64_t> knn(size_t(r) * r * k);
#pragma omp parallel
  {
    std::vector<int> rows, cols;
    std::vector<std::pair<int64_t, int64_t>> cand;  // (squared distance, guide index)
#pragma omp for schedule(static)
    for (int h = 0; h < r; ++h) {
      nearest_1d(h, rows);
      for (int w = 0; w < r; ++w) {
        nearest_1d(w, cols);
        cand.clear();
        for (int a : rows)
          for (int b : cols) {
            int64_t dy = h - pos[size_t(a)], dx = w - pos[size_t(b)];
            cand.push_back({dy * dy + dx * dx, int64_t(a) * gr + b});
          }
        std::partial_sort(cand.begin(), cand.begin() + k, cand.end());
        int64_t* dst = knn.data() + (int64_t(h) * r + w) * k;
        for (int j = 0; j < k; ++j) dst[j] = cand[size_t(j)].second;
      }
    }
  }
  return knn;
}

// ---- blend ----------------------------------------------------------------------------------------------

namespace {
void check_blend(const Tensor& guide, const Tensor& weight, const std::vector<int64_t>& knn) {
  guide.expect_ndim(4, "knn_blend guide");
  weight.expect_ndim(4, "knn_blend weight");
  if (weight.dim(0) != guide.dim(0) || weight.dim(2) != weight.dim(3))
    throw std::invalid_argument("knn_blend weight: expected [N,k,r,r] with N = " +
                                std::to_string(guide.dim(0)) + ", got " + nn::shape_str(weight.shape()));
  const int64_t hw = weight.dim(2) * weight.dim(3);
  if (int64_t(knn.size()) != hw * weight.dim(1))
    throw std::invalid_argument("knn_blend knn_index: expected " + std::to_string(hw * weight.dim(1)) +
                                " entries, got " + std::to_string(knn.size()));
  const int64_t ghw = guide.dim(2) * guide.dim(3);
  for (int64_t v : knn)
    if (v < 0 || v >= ghw)
      throw std::invalid_argument("knn_blend knn_index: entry " + std::to_string(v) +
                                  " outside the guide texels [0, " + std::to_string(ghw) + ")");
}
}  // namespace

Tensor knn_blend(const Tensor& guide, const Tensor& weight, const Tensor& residual,
                 const std::vector<int64_t>& knn) {
  check_blend(guide, weight, knn);
  residual.expect_shape({guide.dim(0), guide.dim(1), weight.dim(2), weight.dim(3)}, "knn_blend residual");
  const int64_t N = guide.dim(0), C = guide.dim(1), K = weight.dim(1), hw = weight.dim(2) * weight.dim(3),
                ghw = guide.dim(2) * guide.dim(3);
  Tensor y(residual.shape());
#pragma omp parallel for collapse(2) schedule(static) if (N * C * hw * K > 32768)
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c) {
      const float* g = guide.data() + (n * C + c) * ghw;
      const float* wt = weight.data() + n * K * hw;
      const float* res = residual.data() + (n * C + c) * hw;
      float* out = y.data() + (n * C + c) * hw;
      for (int64_t t = 0; t < hw; ++t) {
        float acc = res[t];
        for (int64_t j = 0; j < K; ++j) acc += g[knn[size_t(t * K + j)]] * wt[j * hw + t];
        out[t] = acc;
      }
    }
  return y;
}

std::pair<Tensor, Tensor> knn_blend_backward(const Tensor& gy, const Tensor& guide, const Tensor& weight,
                                             const std::vector<int64_t>& knn) {
  check_blend(guide, weight, knn);
  gy.expect_shape({guide.dim(0), guide.dim(1), weight.dim(2), weight.dim(3)}, "knn_blend grad_out");
  const int64_t N = guide.dim(0), C = guide.dim(1), K = weight.dim(1), hw = weight.dim(2) * weight.dim(3),
                ghw = guide.dim(2) * guide.dim(3);
  Tensor gguide = Tensor::zeros(guide.shape()), gweight(weight.shape());
  const bool par = N * C * hw * K > 32768;
  // Guide gradient: a scatter; each (n, c) plane is owned by one thread, texels run in order (deterministic).
#pragma omp parallel for collapse(2) schedule(static) if (par)
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c) {
      const float* g = gy.data() + (n * C + c) * hw;
      const float* wt = weight.data() + n * K * hw;
      float* gg = gguide.data() + (n * C + c) * ghw;
      for (int64_t t = 0; t < hw; ++t)
        for (int64_t j = 0; j < K; ++j) gg[knn[size_t(t * K + j)]] += g[t] * wt[j * hw + t];
    }
  // Weight gradient: gw[n,j,t] = Σ_c guide[n,c,knn[t K + j]] gy[n,c,t].
#pragma omp parallel for collapse(2) schedule(static) if (par)
  for (int64_t n = 0; n < N; ++n)
    for (int64_t j = 0; j < K; ++j) {
      float* gw = gweight.data() + (n * K + j) * hw;
      for (int64_t t = 0; t < hw; ++t) {
        const int64_t src = knn[size_t(t * K + j)];
        float acc = 0.f;
        for (int64_t c = 0; c < C; ++c) acc += guide[(n * C + c) * ghw + src] * gy[(n * C + c) * hw + t];
        gw[t] = acc;
      }
    }
  return {gguide, gweight};
}

// ---- Upsampler ------------------------------------------------------------------------------------------

namespace {
UNetConfig unet_config(const UpsamplerConfig& c) {
  check_positive(c.guide_channels, "UpsamplerConfig guide_channels");
  check_positive(c.guide_resolution, "UpsamplerConfig guide_resolution");
  check_positive(c.resolution, "UpsamplerConfig resolution");
  check_positive(c.knn, "UpsamplerConfig knn");
  check_positive(c.base_channels, "UpsamplerConfig base_channels");
  if (c.resolution % 16 != 0)
    throw std::invalid_argument("UpsamplerConfig resolution: expected a multiple of 16, got " +
                                std::to_string(c.resolution));
  return UNetConfig{c.guide_channels + 1, c.knn + c.guide_channels, c.base_channels};
}
}  // namespace

Upsampler::Upsampler(const UpsamplerConfig& cfg)
    : backbone(unet_config(cfg)), cfg_(cfg), knn_(build_knn_index(cfg.guide_resolution, cfg.resolution, cfg.knn)) {}

void Upsampler::init(nn::Rng& rng) { backbone.init(rng); }

Tensor Upsampler::forward(const Tensor& guide, const Tensor& mask) {
  const int g = cfg_.guide_resolution, r = cfg_.resolution;
  guide.expect_shape({-1, cfg_.guide_channels, g, g}, "Upsampler guide texture");
  mask.expect_shape({guide.dim(0), 1, g, g}, "Upsampler mask");
  Tensor m(mask.shape());
  for (int64_t i = 0; i < m.numel(); ++i) m[i] = mask[i] * 2.f - 1.f;
  Tensor x = nn::concat_channels(guide, m);
  x_shape_ = x.shape();
  Tensor out = backbone.forward(nn::resize_bilinear(x, r, r, false));
  weight_ = nn::slice_channels(out, 0, cfg_.knn);  // raw: no softmax (§9.2)
  residual_ = nn::slice_channels(out, cfg_.knn, cfg_.knn + cfg_.guide_channels);
  guide_ = guide;
  return knn_blend(guide, weight_, residual_, knn_);
}

Tensor Upsampler::backward(const Tensor& gy, Tensor* grad_mask) {
  if (guide_.empty()) throw std::logic_error("Upsampler::backward called before forward");
  auto [gguide, gweight] = knn_blend_backward(gy, guide_, weight_, knn_);
  Tensor gx = nn::resize_bilinear_backward(backbone.backward(nn::concat_channels(gweight, gy)), x_shape_, false);
  auto [gg_net, gm] = nn::concat_channels_backward(gx, cfg_.guide_channels);
  gguide.add_(gg_net);
  if (grad_mask) *grad_mask = gm.mul_(2.f);
  return gguide;
}

std::vector<NamedParameter> Upsampler::parameters() { return backbone.parameters("backbone."); }
std::vector<NamedBuffer> Upsampler::buffers() { return backbone.buffers("backbone."); }
void Upsampler::zero_grad() { backbone.zero_grad(); }

void Upsampler::set_knn_index(std::vector<int64_t> knn, const std::string& what) {
  const int64_t want = int64_t(cfg_.resolution) * cfg_.resolution * cfg_.knn,
                ghw = int64_t(cfg_.guide_resolution) * cfg_.guide_resolution;
  if (int64_t(knn.size()) != want)
    throw std::invalid_argument(what + ": expected " + std::to_string(want) + " entries (" +
                                std::to_string(cfg_.resolution) + "^2 x " + std::to_string(cfg_.knn) +
                                "), got " + std::to_string(knn.size()));
  for (size_t i = 0; i < knn.size(); ++i)
    if (knn[i] < 0 || knn[i] >= ghw)
      throw std::invalid_argument(what + ": entry " + std::to_string(i) + " = " + std::to_string(knn[i]) +
                                  " is not a guide texel index in [0, " + std::to_string(ghw) + ")");
  knn_ = std::move(knn);
}

}  // namespace perm::model
