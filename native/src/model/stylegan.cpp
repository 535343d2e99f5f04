// StyleGAN2 networks of Perm (stylegan.h). Forward order and backward in reverse, PERM_REFERENCE §4.1.
#include "perm/model/stylegan.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <tuple>

#include "perm/nn/init.h"
#include "perm/nn/ops.h"

namespace perm::model {

using nn::Act;
using nn::NamedBuffer;
using nn::NamedParameter;
using nn::Rng;
using nn::Shape;

namespace {

bool is_pow2(int v) { return v > 0 && (v & (v - 1)) == 0; }
int log2i(int v) {
  int l = 0;
  while ((1 << l) < v) ++l;
  return l;
}
void add_param(std::vector<NamedParameter>& out, const std::string& prefix, const char* name, Parameter& p) {
  p.name = prefix + name;
  out.push_back({p.name, &p});
}

// ws [N,num_ws,w_dim] -> copy of ws[:, i] as [N,w_dim].
Tensor w_at(const Tensor& ws, int i) {
  const int64_t n = ws.dim(0), k = ws.dim(1), d = ws.dim(2);
  Tensor w({n, d});
  for (int64_t b = 0; b < n; ++b)
    for (int64_t j = 0; j < d; ++j) w[b * d + j] = ws[(b * k + i) * d + j];
  return w;
}
// gws[:, i] += g
void add_w_at(Tensor& gws, int i, const Tensor& g) {
  const int64_t n = gws.dim(0), k = gws.dim(1), d = gws.dim(2);
  for (int64_t b = 0; b < n; ++b)
    for (int64_t j = 0; j < d; ++j) gws[(b * k + i) * d + j] += g[b * d + j];
}

// [N,C,H,W] <-> [N*H*W, C] (channels last, per-texel rows).
Tensor to_rows(const Tensor& x) {
  const int64_t n = x.dim(0), c = x.dim(1), hw = x.dim(2) * x.dim(3);
  Tensor r({n * hw, c});
  const float* xp = x.data();
  float* rp = r.data();
  // Blocks of 64 pixels: reads stay sequential per channel, writes stay within a few cache lines.
  const int64_t blocks = (hw + 63) / 64;
#pragma omp parallel for collapse(2) schedule(static) if (n * c * hw > 65536)
  for (int64_t b = 0; b < n; ++b)
    for (int64_t blk = 0; blk < blocks; ++blk) {
      const int64_t p0 = blk * 64, p1 = std::min(hw, p0 + 64);
      for (int64_t ch = 0; ch < c; ++ch)
        for (int64_t p = p0; p < p1; ++p) rp[(b * hw + p) * c + ch] = xp[(b * c + ch) * hw + p];
    }
  return r;
}
Tensor from_rows(const Tensor& r, int64_t n, int64_t h, int64_t w) {
  const int64_t c = r.dim(1), hw = h * w;
  Tensor x({n, c, h, w});
  const float* rp = r.data();
  float* xp = x.data();
  const int64_t blocks = (hw + 63) / 64;
#pragma omp parallel for collapse(2) schedule(static) if (n * c * hw > 65536)
  for (int64_t b = 0; b < n; ++b)
    for (int64_t blk = 0; blk < blocks; ++blk) {
      const int64_t p0 = blk * 64, p1 = std::min(hw, p0 + 64);
      for (int64_t ch = 0; ch < c; ++ch)
        for (int64_t p = p0; p < p1; ++p) xp[(b * c + ch) * hw + p] = rp[(b * hw + p) * c + ch];
    }
  return x;
}

inline float sigmoidf(float x) {
  return x >= 0 ? 1.f / (1.f + std::exp(-x)) : std::exp(x) / (1.f + std::exp(x));
}

}  // namespace

// ---- config ------------------------------------------------------------------------------------------------
int StyleGanConfig::channels_at(int res) const { return std::min(channel_base / res, channel_max); }
int StyleGanConfig::num_ws() const { return 2 * log2i(img_resolution) - 2; }

void StyleGanConfig::validate(const std::string& what) const {
  auto fail = [&](const std::string& field, const std::string& expected, long long got) {
    throw std::invalid_argument(what + ": field '" + field + "': expected " + expected + ", got " +
                                std::to_string(got));
  };
  if (!is_pow2(img_resolution) || img_resolution < 4 || img_resolution > 4096)
    fail("img_resolution", "a power of two in [4, 4096]", img_resolution);
  if (img_channels <= 0 || img_channels > 4096) fail("img_channels", "in [1, 4096]", img_channels);
  if (w_dim <= 0 || w_dim > 65536) fail("w_dim", "in [1, 65536]", w_dim);
  if (mapping_layers < 0 || mapping_layers > 64) fail("mapping_layers", "in [0, 64]", mapping_layers);
  if (mapping_layers > 0 && (z_dim <= 0 || z_dim > 65536)) fail("z_dim", "in [1, 65536]", z_dim);
  if (!(mapping_lr_mul > 0.f) || !std::isfinite(mapping_lr_mul))
    throw std::invalid_argument(what + ": field 'mapping_lr_mul': expected a finite value > 0");
  if (channel_max <= 0 || channel_max > 65536) fail("channel_max", "in [1, 65536]", channel_max);
  if (channel_base < img_resolution || channel_base > (1 << 26))
    fail("channel_base", "in [img_resolution, 2^26] (so that every block has >= 1 channel)", channel_base);
  if (decoder_hidden <= 0 || decoder_hidden > 65536) fail("decoder_hidden", "in [1, 65536]", decoder_hidden);
}

StyleGanConfig paper_guide_config() { return StyleGanConfig{}; }

StyleGanConfig paper_residual_config() {
  StyleGanConfig c;
  c.mapping_layers = 0;
  c.img_resolution = 256;
  c.img_channels = 54;
  return c;
}

int64_t count_parameters(const std::vector<NamedParameter>& params) {
  int64_t n = 0;
  for (const auto& p : params) n += p.param->value.numel();
  return n;
}

// ---- Network base ------------------------------------------------------------------------------------------
std::vector<NamedParameter> Network::parameters(const std::string& prefix) {
  std::vector<NamedParameter> out;
  collect_parameters(prefix, out);
  return out;
}
std::vector<NamedBuffer> Network::buffers(const std::string& prefix) {
  std::vector<NamedBuffer> out;
  collect_buffers(prefix, out);
  return out;
}
void Network::zero_grad() {
  for (auto& p : parameters()) p.param->zero_grad();
}

// ---- affine ------------------------------------------------------------------------------------------------
Affine::Affine(int w_dim, int channels_, AffineKind kind_)
    : fc(w_dim, kind_ == AffineKind::StyleSplit ? 3 * channels_ : channels_, Act::Linear, 1.f, 1.f),
      kind(kind_), channels(channels_) {}

void Affine::init(Rng& rng) { fc.init(rng); }

Tensor Affine::forward(const Tensor& w) {
  Tensor m = fc.forward(w);
  if (kind == AffineKind::Classic) return m;
  m_ = nn::saved(m);
  const int64_t n = m.dim(0), c = channels;
  Tensor s({n, c});
  for (int64_t b = 0; b < n; ++b)
    for (int64_t i = 0; i < c; ++i) {
      const float* r = m.data() + b * 3 * c;
      s[b * c + i] = r[i] * r[c + i] + r[2 * c + i];
    }
  return s;
}

Tensor Affine::backward(const Tensor& gs) {
  if (kind == AffineKind::Classic) return fc.backward(gs);
  nn::expect_saved(m_, "Affine");
  const int64_t n = m_.dim(0), c = channels;
  gs.expect_shape({n, c}, "Affine grad_styles");
  Tensor gm({n, 3 * c});
  for (int64_t b = 0; b < n; ++b)
    for (int64_t i = 0; i < c; ++i) {
      const float* r = m_.data() + b * 3 * c;
      float g = gs[b * c + i];
      gm[b * 3 * c + i] = g * r[c + i];
      gm[b * 3 * c + c + i] = g * r[i];
      gm[b * 3 * c + 2 * c + i] = g;
    }
  return fc.backward(gm);
}

void Affine::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  fc.collect_parameters(kind == AffineKind::StyleSplit ? prefix + "proj." : prefix, out);
}

// ---- synthesis layer / torgb -------------------------------------------------------------------------------
SynthesisLayer::SynthesisLayer(int w_dim, int cin, int cout, int res, int up, AffineKind kind)
    : affine(w_dim, cin, kind), conv(cin, cout, 3, true, up), noise(res, res), act(cout, Act::LReLU),
      resample_filter(nn::fir_filter_1331()) {}

void SynthesisLayer::init(Rng& rng) {
  affine.init(rng);
  conv.init(rng);
  noise.init(rng);
}

Tensor SynthesisLayer::forward(const Tensor& x, const Tensor& w) {
  Tensor s = affine.forward(w);
  return act.forward(noise.forward(conv.forward(x, s)));
}

std::pair<Tensor, Tensor> SynthesisLayer::backward(const Tensor& gy) {
  auto [gx, gs] = conv.backward(noise.backward(act.backward(gy)));
  return {gx, affine.backward(gs)};
}

void SynthesisLayer::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  affine.collect_parameters(prefix + "affine.", out);
  conv.collect_parameters(prefix, out);   // "weight"
  act.collect_parameters(prefix, out);    // "bias"
  noise.collect_parameters(prefix, out);  // "noise_strength"
}
void SynthesisLayer::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  out.push_back({prefix + "resample_filter", &resample_filter});
  noise.collect_buffers(prefix, out);  // "noise_const"
}

ToRGBLayer::ToRGBLayer(int w_dim, int cin, int cimg, AffineKind kind)
    : affine(w_dim, cin, kind), conv(cin, cimg, 1, false, 1, 1.f / std::sqrt(float(cin))),
      act(cimg, Act::Linear) {}

void ToRGBLayer::init(Rng& rng) {
  affine.init(rng);
  conv.init(rng);
}

Tensor ToRGBLayer::forward(const Tensor& x, const Tensor& w) {
  return act.forward(conv.forward(x, affine.forward(w)));
}

std::pair<Tensor, Tensor> ToRGBLayer::backward(const Tensor& gy) {
  auto [gx, gs] = conv.backward(act.backward(gy));
  return {gx, affine.backward(gs)};
}

void ToRGBLayer::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  affine.collect_parameters(prefix + "affine.", out);
  conv.collect_parameters(prefix, out);
  act.collect_parameters(prefix, out);
}

// ---- synthesis block -------------------------------------------------------------------------------------
SynthesisBlock::SynthesisBlock(int w_dim, int cin, int cout, int cimg, int res, AffineKind kind)
    : resolution(res), in_channels(cin), out_channels(cout),
      conv1(w_dim, cout, cout, res, 1, kind), torgb(w_dim, cout, cimg, kind),
      resample_filter(nn::fir_filter_1331()) {
  if (cin == 0) {
    if (res != 4) throw std::invalid_argument("SynthesisBlock: only the 4x4 block starts from a constant");
    const_ = Parameter({cout, 4, 4});
  } else {
    conv0 = std::make_unique<SynthesisLayer>(w_dim, cin, cout, res, 2, kind);
  }
}

void SynthesisBlock::init(Rng& rng) {
  if (!conv0) nn::init_normal(const_.value, rng, 1.f);
  if (conv0) conv0->init(rng);
  conv1.init(rng);
  torgb.init(rng);
}

std::pair<Tensor, Tensor> SynthesisBlock::forward(const Tensor& x_in, const Tensor& img_in,
                                                  const std::vector<Tensor>& ws) {
  if (int(ws.size()) != num_conv() + 1)
    throw std::invalid_argument("SynthesisBlock b" + std::to_string(resolution) + ": expected " +
                                std::to_string(num_conv() + 1) + " ws, got " + std::to_string(ws.size()));
  n_ = ws[0].dim(0);
  Tensor x;
  size_t wi = 0;
  if (!conv0) {
    const int64_t cs = const_.value.numel();
    x = Tensor({n_, out_channels, 4, 4});
    for (int64_t b = 0; b < n_; ++b)
      for (int64_t i = 0; i < cs; ++i) x[b * cs + i] = const_.value[i];
  } else {
    x_in.expect_shape({n_, in_channels, resolution / 2, resolution / 2}, "SynthesisBlock b" +
                      std::to_string(resolution) + " input x");
    x = conv0->forward(x_in, ws[wi++]);
  }
  x = conv1.forward(x, ws[wi++]);
  Tensor y = torgb.forward(x, ws[wi]);
  if (!conv0) return {x, y};
  img_in_shape_ = img_in.shape();
  return {x, nn::add(nn::upsample2d(img_in), y)};
}

std::pair<Tensor, Tensor> SynthesisBlock::backward(const Tensor& gx_out, const Tensor& gimg,
                                                   std::vector<Tensor>& gws) {
  gws.assign(num_conv() + 1, Tensor());
  auto [gxt, gwt] = torgb.backward(gimg);
  gws[num_conv()] = gwt;
  Tensor gx = gxt;
  if (!gx_out.empty()) gx.add_(gx_out);
  auto [gx1, gw1] = conv1.backward(gx);
  gws[num_conv() - 1] = gw1;
  if (!conv0) {
    if (!nn::param_grads_enabled()) return {Tensor(), Tensor()};
    const int64_t cs = const_.value.numel();
    Tensor& gc = const_.grad_buffer();
    for (int64_t b = 0; b < n_; ++b)
      for (int64_t i = 0; i < cs; ++i) gc[i] += gx1[b * cs + i];
    return {Tensor(), Tensor()};
  }
  auto [gx0, gw0] = conv0->backward(gx1);
  gws[0] = gw0;
  return {gx0, nn::upsample2d_backward(gimg, img_in_shape_)};
}

void SynthesisBlock::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  if (!conv0) add_param(out, prefix, "const", const_);
  if (conv0) conv0->collect_parameters(prefix + "conv0.", out);
  conv1.collect_parameters(prefix + "conv1.", out);
  torgb.collect_parameters(prefix + "torgb.", out);
}
void SynthesisBlock::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  out.push_back({prefix + "resample_filter", &resample_filter});
  if (conv0) conv0->collect_buffers(prefix + "conv0.", out);
  conv1.collect_buffers(prefix + "conv1.", out);
}

// ---- mapping ------------------------------------------------------------------------------------------------
MappingNetwork::MappingNetwork(int z_dim_, int w_dim_, int num_ws_, int num_layers, float lr_mul)
    : z_dim(z_dim_), w_dim(w_dim_), num_ws(num_ws_), w_avg(Tensor::zeros({std::max(w_dim_, 0)})) {
  if (num_layers <= 0) throw std::invalid_argument("MappingNetwork: num_layers must be > 0");
  if (num_ws <= 0) throw std::invalid_argument("MappingNetwork: num_ws must be > 0");
  fc.reserve(num_layers);
  for (int i = 0; i < num_layers; ++i) fc.emplace_back(i == 0 ? z_dim : w_dim, w_dim, Act::LReLU, lr_mul);
}

void MappingNetwork::init(Rng& rng) {
  for (auto& f : fc) f.init(rng);
}

Tensor MappingNetwork::forward(const Tensor& z, float psi, int cutoff) {
  z.expect_shape({-1, z_dim}, "MappingNetwork z");
  if (!std::isfinite(psi)) throw std::invalid_argument("MappingNetwork: truncation psi must be finite");
  z_ = z;
  psi_ = psi;
  cutoff_ = (cutoff < 0 || cutoff > num_ws) ? num_ws : cutoff;
  Tensor x = nn::normalize_2nd_moment(z);
  for (auto& f : fc) x = f.forward(x);
  w_ = x;
  const int64_t n = z.dim(0);
  Tensor ws({n, num_ws, w_dim});
  for (int64_t b = 0; b < n; ++b)
    for (int i = 0; i < num_ws; ++i)
      for (int j = 0; j < w_dim; ++j) {
        float v = x[b * w_dim + j];
        if (i < cutoff_) v = w_avg[j] + psi_ * (v - w_avg[j]);
        ws[(b * num_ws + i) * w_dim + j] = v;
      }
  return ws;
}

Tensor MappingNetwork::backward(const Tensor& gws) {
  const int64_t n = w_.dim(0);
  gws.expect_shape({n, num_ws, w_dim}, "MappingNetwork grad_ws");
  Tensor g = Tensor::zeros({n, w_dim});
  for (int64_t b = 0; b < n; ++b)
    for (int i = 0; i < num_ws; ++i) {
      const float f = i < cutoff_ ? psi_ : 1.f;
      for (int j = 0; j < w_dim; ++j) g[b * w_dim + j] += f * gws[(b * num_ws + i) * w_dim + j];
    }
  for (size_t l = fc.size(); l-- > 0;) g = fc[l].backward(g);
  return nn::normalize_2nd_moment_backward(g, z_);
}

void MappingNetwork::update_w_avg(float beta) {
  if (w_.empty()) throw std::runtime_error("MappingNetwork::update_w_avg: call forward first");
  const int64_t n = w_.dim(0);
  for (int j = 0; j < w_dim; ++j) {
    double m = 0;
    for (int64_t b = 0; b < n; ++b) m += w_[b * w_dim + j];
    m /= double(n);
    w_avg[j] = float(m + beta * (w_avg[j] - m));  // torch lerp(mean, w_avg, beta)
  }
}

void MappingNetwork::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  for (size_t i = 0; i < fc.size(); ++i) fc[i].collect_parameters(prefix + "fc" + std::to_string(i) + ".", out);
}
void MappingNetwork::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  out.push_back({prefix + "w_avg", &w_avg});
}

// ---- synthesis network -----------------------------------------------------------------------------------
SynthesisNetwork::SynthesisNetwork(int w_dim_, int res, int cimg, int channel_base, int channel_max,
                                   AffineKind kind)
    : w_dim(w_dim_), img_resolution(res), img_channels(cimg) {
  StyleGanConfig c;
  c.mapping_layers = 0;
  c.w_dim = w_dim_;
  c.img_resolution = res;
  c.img_channels = cimg;
  c.channel_base = channel_base;
  c.channel_max = channel_max;
  c.validate("SynthesisNetwork");
  int wi = 0, cin = 0;
  for (int r = 4; r <= res; r *= 2) {
    const int cout = c.channels_at(r);
    blocks.push_back(std::make_unique<SynthesisBlock>(w_dim, cin, cout, cimg, r, kind));
    w_index_.push_back(wi);
    wi += blocks.back()->num_conv();  // torgb shares its w with the next block's conv0
    cin = cout;
  }
  num_ws = wi + 1;  // + the last block's torgb
}

void SynthesisNetwork::init(Rng& rng) {
  for (auto& b : blocks) b->init(rng);
}

Tensor SynthesisNetwork::forward(const Tensor& ws) {
  ws.expect_shape({-1, num_ws, w_dim}, "SynthesisNetwork ws");
  ws_shape_ = ws.shape();
  Tensor x, img;
  for (size_t b = 0; b < blocks.size(); ++b) {
    std::vector<Tensor> w;
    for (int k = 0; k <= blocks[b]->num_conv(); ++k) w.push_back(w_at(ws, w_index_[b] + k));
    std::tie(x, img) = blocks[b]->forward(x, img, w);
  }
  return img;
}

Tensor SynthesisNetwork::backward(const Tensor& gimg_out) {
  if (ws_shape_.empty()) throw std::runtime_error("SynthesisNetwork::backward: call forward first");
  gimg_out.expect_shape({ws_shape_[0], img_channels, img_resolution, img_resolution},
                        "SynthesisNetwork grad_img");
  Tensor gws = Tensor::zeros(ws_shape_);
  Tensor gx, gimg = gimg_out;
  std::vector<Tensor> gw;
  for (size_t b = blocks.size(); b-- > 0;) {
    std::tie(gx, gimg) = blocks[b]->backward(gx, gimg, gw);
    for (size_t k = 0; k < gw.size(); ++k) add_w_at(gws, w_index_[b] + int(k), gw[k]);
  }
  return gws;
}

void SynthesisNetwork::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  for (auto& b : blocks) b->collect_parameters(prefix + "b" + std::to_string(b->resolution) + ".", out);
}
void SynthesisNetwork::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  for (auto& b : blocks) b->collect_buffers(prefix + "b" + std::to_string(b->resolution) + ".", out);
}

// ---- PCA decoder head --------------------------------------------------------------------------------------
PCADecoderHead::PCADecoderHead(int c, int hidden)
    : channels(c), fc0(c, hidden, Act::Linear, 1.f), fc2(hidden, c + 1, Act::Linear, 1.f) {}

void PCADecoderHead::init(Rng& rng) {
  fc0.init(rng);
  fc2.init(rng);
}

TextureOutput PCADecoderHead::forward(const Tensor& f) {
  f.expect_shape({-1, channels, -1, -1}, "PCADecoderHead features");
  shape_ = f.shape();
  Tensor h = fc0.forward(to_rows(f));
  h_ = nn::saved(h);
  Tensor o = from_rows(fc2.forward(nn::activate(h, Act::Softplus, 1.f)), f.dim(0), f.dim(2), f.dim(3));
  h = Tensor();  // inference: back to the pool
  const int64_t n = f.dim(0), hw = f.dim(2) * f.dim(3), c = channels;
  TextureOutput out{Tensor({n, c, f.dim(2), f.dim(3)}), Tensor({n, 1, f.dim(2), f.dim(3)})};
  logit_ = nn::grad_enabled() ? Tensor({n, 1, f.dim(2), f.dim(3)}) : Tensor();
  float* logit = logit_.empty() ? nullptr : logit_.data();
  for (int64_t b = 0; b < n; ++b) {
    const float* ob = o.data() + b * (c + 1) * hw;
#pragma omp parallel for schedule(static) if (hw > 16384)
    for (int64_t p = 0; p < hw; ++p) {
      if (logit) logit[b * hw + p] = ob[p];
      out.mask[b * hw + p] = sigmoidf(ob[p]) * 1.002f - 0.001f;
    }
    std::copy(ob + hw, ob + (c + 1) * hw, out.image.data() + b * c * hw);
  }
  return out;
}

Tensor PCADecoderHead::backward(const Tensor& gimage, const Tensor& gmask) {
  if (shape_.empty()) throw std::runtime_error("PCADecoderHead::backward: call forward first");
  nn::expect_saved(h_, "PCADecoderHead");
  const int64_t n = shape_[0], h = shape_[2], w = shape_[3], hw = h * w, c = channels;
  if (!gimage.empty()) gimage.expect_shape({n, c, h, w}, "PCADecoderHead grad_image");
  if (!gmask.empty()) gmask.expect_shape({n, 1, h, w}, "PCADecoderHead grad_mask");
  Tensor go = Tensor::zeros({n, c + 1, h, w});
  for (int64_t b = 0; b < n; ++b) {
    float* gb = go.data() + b * (c + 1) * hw;
    if (!gmask.empty())
      for (int64_t p = 0; p < hw; ++p) {
        float s = sigmoidf(logit_[b * hw + p]);
        gb[p] = gmask[b * hw + p] * 1.002f * s * (1.f - s);
      }
    if (!gimage.empty()) std::copy(gimage.data() + b * c * hw, gimage.data() + (b + 1) * c * hw, gb + hw);
  }
  Tensor gh = fc2.backward(to_rows(go));
  Tensor gf = fc0.backward(nn::activate_backward(gh, h_, Act::Softplus, 1.f));
  return from_rows(gf, n, h, w);
}

void PCADecoderHead::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  fc0.collect_parameters(prefix + "net.0.", out);
  fc2.collect_parameters(prefix + "net.2.", out);
}

// ---- generators --------------------------------------------------------------------------------------------
namespace {
const StyleGanConfig& checked(const StyleGanConfig& c, const char* what) {
  c.validate(what);
  return c;
}
}  // namespace

GuideGenerator::GuideGenerator(const StyleGanConfig& cfg)
    : config(checked(cfg, "GuideGenerator config")),
      mapping(cfg.z_dim, cfg.w_dim, cfg.num_ws(), cfg.mapping_layers, cfg.mapping_lr_mul),
      synthesis(cfg.w_dim, cfg.img_resolution, cfg.img_channels, cfg.channel_base, cfg.channel_max, cfg.affine),
      decoder(cfg.img_channels, cfg.decoder_hidden) {}

void GuideGenerator::init(Rng& rng) {
  mapping.init(rng);
  synthesis.init(rng);
  decoder.init(rng);
}

TextureOutput GuideGenerator::synthesize(const Tensor& ws) { return decoder.forward(synthesis.forward(ws)); }

Tensor GuideGenerator::synthesize_backward(const Tensor& gimage, const Tensor& gmask) {
  return synthesis.backward(decoder.backward(gimage, gmask));
}

void GuideGenerator::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  mapping.collect_parameters(prefix + "backbone.mapping.", out);
  synthesis.collect_parameters(prefix + "backbone.synthesis.", out);
  decoder.collect_parameters(prefix + "decoder.", out);
}
void GuideGenerator::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  mapping.collect_buffers(prefix + "backbone.mapping.", out);
  synthesis.collect_buffers(prefix + "backbone.synthesis.", out);
}

ResidualDecoder::ResidualDecoder(const StyleGanConfig& cfg)
    : config(checked(cfg, "ResidualDecoder config")),
      synthesis(cfg.w_dim, cfg.img_resolution, cfg.img_channels, cfg.channel_base, cfg.channel_max, cfg.affine),
      decoder(cfg.img_channels, cfg.decoder_hidden),
      mean(Tensor::zeros({1, cfg.img_channels, 1, 1})),
      std_dev(Tensor::full({1, cfg.img_channels, 1, 1}, 1.f)) {}

void ResidualDecoder::init(Rng& rng) {
  synthesis.init(rng);
  decoder.init(rng);
}

TextureOutput ResidualDecoder::synthesize(const Tensor& ws) {
  TextureOutput o = decoder.forward(synthesis.forward(ws));
  const int64_t n = o.image.dim(0), c = o.image.dim(1), hw = o.image.dim(2) * o.image.dim(3);
#pragma omp parallel for collapse(2) schedule(static) if (n * c * hw > 65536)
  for (int64_t b = 0; b < n; ++b)
    for (int64_t ch = 0; ch < c; ++ch) {
      float* p = o.image.data() + (b * c + ch) * hw;
      const float s = std_dev[ch], m = mean[ch];
      for (int64_t i = 0; i < hw; ++i) p[i] = p[i] * s + m;
    }
  return o;
}

Tensor ResidualDecoder::synthesize_backward(const Tensor& gimage, const Tensor& gmask) {
  Tensor g;
  if (!gimage.empty()) {
    g = gimage.clone();
    const int64_t n = g.dim(0), c = g.dim(1), hw = g.numel() / std::max<int64_t>(1, n * c);
    if (c != config.img_channels)
      throw std::invalid_argument("ResidualDecoder grad_image: expected " + std::to_string(config.img_channels) +
                                  " channels, got " + std::to_string(c));
    for (int64_t b = 0; b < n; ++b)
      for (int64_t ch = 0; ch < c; ++ch) {
        float* p = g.data() + (b * c + ch) * hw;
        for (int64_t i = 0; i < hw; ++i) p[i] *= std_dev[ch];
      }
  }
  return synthesis.backward(decoder.backward(g, gmask));
}

void ResidualDecoder::collect_parameters(const std::string& prefix, std::vector<NamedParameter>& out) {
  synthesis.collect_parameters(prefix + "backbone.", out);
  decoder.collect_parameters(prefix + "decoder.", out);
}
void ResidualDecoder::collect_buffers(const std::string& prefix, std::vector<NamedBuffer>& out) {
  synthesis.collect_buffers(prefix + "backbone.", out);
  out.push_back({prefix + "mean", &mean});
  out.push_back({prefix + "std", &std_dev});
}

}  // namespace perm::model
