// The guide discriminator (stylegan.h; PERM_REFERENCE §4.3): StyleGAN2 ResNet discriminator, 11 inputs.
#include <cmath>
#include <stdexcept>

#include "perm/model/stylegan.h"
#include "perm/nn/init.h"
#include "perm/nn/ops.h"

namespace perm::model {

using nn::Act;
using nn::NamedBuffer;
using nn::NamedParameter;
using nn::Rng;

namespace {
// conv2d_resample's padding for down = 2 with the 4-tap filter: the conv padding k/2 plus
// (fw - down + 1)/2 before and (fw - down)/2 after, i.e. +1 on each side.
nn::FirPad down_pad(int k) {
  const int p = k / 2 + 1;
  return {p, p, p, p};
}
const float kResGain = 0.70710678f;  // sqrt(0.5)
}  // namespace

// ---- Conv2dLayer ---------------------------------------------------------------------------------------------
Conv2dLayer::Conv2dLayer(int in, int out, int k, Act act_, int down_, bool bias)
    : conv(in, out, k, (down_ == 2 && k > 1) ? 2 : 1, down_ == 2 ? 0 : k / 2, bias,
           1.f / std::sqrt(float(in) * float(k) * float(k))),
      act(act_), down(down_), resample_filter(nn::fir_filter_1331()) {
  if (down != 1 && down != 2)
    throw std::invalid_argument("Conv2dLayer: down must be 1 or 2, got " + std::to_string(down));
}

void Conv2dLayer::init(Rng& rng) { conv.init_normal(rng); }

Tensor Conv2dLayer::forward(const Tensor& x, float gain) {
  x.expect_shape({-1, conv.in_channels, -1, -1}, "Conv2dLayer input");
  x_shape_ = x.shape();
  gain_ = nn::default_gain(act) * gain;
  Tensor t = x;
  if (down == 2) t = nn::upfirdn2d(x, resample_filter, 1, conv.kernel == 1 ? 2 : 1, down_pad(conv.kernel), 1.f);
  Tensor z = conv.forward(t);
  z_ = nn::saved(z);
  return nn::activate(z, act, gain_);
}

Tensor Conv2dLayer::backward(const Tensor& gy) {
  nn::expect_saved(z_, "Conv2dLayer");
  Tensor g = conv.backward(nn::activate_backward(gy, z_, act, gain_));
  if (down == 2)
    g = nn::upfirdn2d_backward(g, x_shape_, resample_filter, 1, conv.kernel == 1 ? 2 : 1, down_pad(conv.kernel), 1.f);
  return g;
}

void Conv2dLayer::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  conv.collect_parameters(prefix, out);
}
void Conv2dLayer::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  out.push_back({prefix + "resample_filter", &resample_filter});
}

// ---- DiscriminatorBlock ----------------------------------------------------------------------------------------
DiscriminatorBlock::DiscriminatorBlock(int in, int tmp, int out, int img_channels, int res)
    : resolution(res), conv0(tmp, tmp, 3, Act::LReLU), conv1(tmp, out, 3, Act::LReLU, 2),
      skip(tmp, out, 1, Act::Linear, 2, false), resample_filter(nn::fir_filter_1331()) {
  if (in == 0) fromrgb = std::make_unique<Conv2dLayer>(img_channels, tmp, 1, Act::LReLU);
  else if (in != tmp)
    throw std::invalid_argument("DiscriminatorBlock: in_channels must equal tmp_channels (StyleGAN2)");
}

void DiscriminatorBlock::init(Rng& rng) {
  if (fromrgb) fromrgb->init(rng);
  conv0.init(rng);
  conv1.init(rng);
  skip.init(rng);
}

Tensor DiscriminatorBlock::forward(const Tensor& x_in) {
  Tensor x = fromrgb ? fromrgb->forward(x_in) : x_in;
  Tensor y = skip.forward(x, kResGain);
  x = conv1.forward(conv0.forward(x), kResGain);
  return nn::add(x, y);
}

Tensor DiscriminatorBlock::backward(const Tensor& gy) {
  Tensor gx = conv0.backward(conv1.backward(gy));
  gx.add_(skip.backward(gy));
  return fromrgb ? fromrgb->backward(gx) : gx;
}

void DiscriminatorBlock::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  if (fromrgb) fromrgb->collect_parameters(prefix + "fromrgb.", out);
  conv0.collect_parameters(prefix + "conv0.", out);
  conv1.collect_parameters(prefix + "conv1.", out);
  skip.collect_parameters(prefix + "skip.", out);
}
void DiscriminatorBlock::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  out.push_back({prefix + "resample_filter", &resample_filter});
  if (fromrgb) fromrgb->collect_buffers(prefix + "fromrgb.", out);
  conv0.collect_buffers(prefix + "conv0.", out);
  conv1.collect_buffers(prefix + "conv1.", out);
  skip.collect_buffers(prefix + "skip.", out);
}

// ---- GuideDiscriminator --------------------------------------------------------------------------------------
void DiscriminatorConfig::validate(const std::string& what) const {
  auto fail = [&](const std::string& field, const std::string& expected, long long got) {
    throw std::invalid_argument(what + ": field '" + field + "': expected " + expected + ", got " +
                                std::to_string(got));
  };
  if (img_resolution < 8 || img_resolution > 4096 || (img_resolution & (img_resolution - 1)) != 0)
    fail("img_resolution", "a power of two in [8, 4096]", img_resolution);
  if (texture_channels <= 0 || texture_channels > 4096) fail("texture_channels", "in [1, 4096]", texture_channels);
  if (channel_max <= 0 || channel_max > 65536) fail("channel_max", "in [1, 65536]", channel_max);
  if (channel_base < img_resolution || channel_base > (1 << 26))
    fail("channel_base", "in [img_resolution, 2^26]", channel_base);
  if (mbstd_group <= 0 || mbstd_group > 1024) fail("mbstd_group", "in [1, 1024]", mbstd_group);
}

DiscriminatorConfig paper_discriminator_config() { return DiscriminatorConfig{}; }

namespace {
const DiscriminatorConfig& checked(const DiscriminatorConfig& c) {
  c.validate("GuideDiscriminator config");
  return c;
}
}  // namespace

GuideDiscriminator::GuideDiscriminator(const DiscriminatorConfig& cfg)
    : config(checked(cfg)), mbstd(cfg.mbstd_group) {
  for (int r = cfg.img_resolution; r >= 8; r /= 2) {
    const int in = r == cfg.img_resolution ? 0 : cfg.channels_at(r);
    blocks.push_back(std::make_unique<DiscriminatorBlock>(in, cfg.channels_at(r), cfg.channels_at(r / 2),
                                                          cfg.texture_channels + 1, r));
  }
  const int c4 = cfg.channels_at(4);
  conv = std::make_unique<Conv2dLayer>(c4 + 1, c4, 3, Act::LReLU);
  fc = std::make_unique<nn::FullyConnected>(c4 * 16, c4, Act::LReLU);
  out = std::make_unique<nn::FullyConnected>(c4, 1, Act::Linear);
}

void GuideDiscriminator::init(Rng& rng) {
  for (auto& b : blocks) b->init(rng);
  conv->init(rng);
  fc->init(rng);
  out->init(rng);
}

Tensor GuideDiscriminator::forward(const Tensor& texture, const Tensor& mask) {
  const int R = config.img_resolution;
  texture.expect_shape({-1, config.texture_channels, R, R}, "GuideDiscriminator texture");
  mask.expect_shape({texture.dim(0), 1, R, R}, "GuideDiscriminator mask");
  Tensor m(mask.shape());
  for (int64_t i = 0; i < m.numel(); ++i) m[i] = mask[i] * 2.f - 1.f;
  Tensor x = nn::concat_channels(texture, m);
  for (auto& b : blocks) x = b->forward(x);
  x = conv->forward(mbstd.forward(x));
  conv_out_shape_ = x.shape();
  return out->forward(fc->forward(x.flatten()));
}

std::pair<Tensor, Tensor> GuideDiscriminator::backward(const Tensor& grad_logits) {
  if (conv_out_shape_.empty()) throw std::runtime_error("GuideDiscriminator::backward: call forward first");
  Tensor g = fc->backward(out->backward(grad_logits)).reshape(conv_out_shape_);
  g = mbstd.backward(conv->backward(g));
  for (size_t b = blocks.size(); b-- > 0;) g = blocks[b]->backward(g);
  auto [gt, gm] = nn::concat_channels_backward(g, config.texture_channels);
  gm.mul_(2.f);
  return {gt, gm};
}

void GuideDiscriminator::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out_) {
  for (auto& b : blocks) b->collect_parameters(prefix + "b" + std::to_string(b->resolution) + ".", out_);
  conv->collect_parameters(prefix + "b4.conv.", out_);
  fc->collect_parameters(prefix + "b4.fc.", out_);
  out->collect_parameters(prefix + "b4.out.", out_);
}
void GuideDiscriminator::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out_) {
  for (auto& b : blocks) b->collect_buffers(prefix + "b" + std::to_string(b->resolution) + ".", out_);
  conv->collect_buffers(prefix + "b4.conv.", out_);
}

}  // namespace perm::model
