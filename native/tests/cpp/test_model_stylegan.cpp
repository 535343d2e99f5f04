// model/stylegan: paper parameter counts and names, small networks against naive loop references (incl. the
// up-sampling conv and the w-index sharing), central-difference gradients, truncation, determinism.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <functional>
#include <map>
#include <set>
#include <stdexcept>

#include "perm/model/stylegan.h"
#include "test_nn_util.h"

using namespace perm::model;
using perm::nn::NamedBuffer;
using perm::nn::NamedParameter;
using perm::nn::Rng;
using perm::nn::Shape;
using perm::nn::Tensor;
using nn_test::check_grad;
using nn_test::naive_conv;
using nn_test::randn;

namespace {

int64_t count_with_prefix(const std::vector<NamedParameter>& ps, const std::string& prefix) {
  int64_t n = 0;
  for (const auto& p : ps)
    if (p.name.rfind(prefix, 0) == 0) n += p.param->value.numel();
  return n;
}

std::map<std::string, Shape> param_shapes(Network& net) {
  std::map<std::string, Shape> m;
  for (auto& p : net.parameters()) {
    EXPECT_EQ(m.count(p.name), 0u) << "duplicate parameter name " << p.name;
    m[p.name] = p.param->value.shape();
  }
  return m;
}
std::map<std::string, Shape> buffer_shapes(Network& net) {
  std::map<std::string, Shape> m;
  for (auto& b : net.buffers()) {
    EXPECT_EQ(m.count(b.name), 0u) << "duplicate buffer name " << b.name;
    m[b.name] = b.buffer->shape();
  }
  return m;
}

void expect_entry(const std::map<std::string, Shape>& m, const std::string& name, const Shape& s) {
  auto it = m.find(name);
  ASSERT_NE(it, m.end()) << "missing state-dict entry " << name;
  EXPECT_EQ(it->second, s) << name << ": shape " << perm::nn::shape_str(it->second) << ", expected "
                           << perm::nn::shape_str(s);
}

// ---- naive references (loops, independent of the nn kernels) -------------------------------------------

float lrelu2(float v) { return (v >= 0 ? v : 0.2f * v) * std::sqrt(2.f); }

// y = x (W * lr_mul / sqrt(in))^T + b * lr_mul; x [N,in].
Tensor naive_fc(const Tensor& x, const perm::nn::FullyConnected& fc) {
  int N = int(x.dim(0)), I = fc.in_features, O = fc.out_features;
  Tensor y({N, O});
  for (int n = 0; n < N; ++n)
    for (int o = 0; o < O; ++o) {
      double acc = double(fc.bias.value[o]) * fc.lr_mul;
      for (int i = 0; i < I; ++i)
        acc += double(x[n * I + i]) * fc.weight.value[o * I + i] * fc.lr_mul / std::sqrt(double(I));
      y[n * O + o] = float(acc);
    }
  return y;
}

Tensor naive_style(const Affine& a, const Tensor& w) {
  Tensor m = naive_fc(w, a.fc);
  if (a.kind == AffineKind::Classic) return m;
  int N = int(w.dim(0)), C = a.channels;
  Tensor s({N, C});
  for (int n = 0; n < N; ++n)
    for (int c = 0; c < C; ++c) s[n * C + c] = m[n * 3 * C + c] * m[n * 3 * C + C + c] + m[n * 3 * C + 2 * C + c];
  return s;
}

// Per-sample modulated (and optionally demodulated) weight [O,I,k,k].
Tensor mod_weight(const Tensor& weight, const Tensor& s, int n, float gain, bool demod) {
  int O = int(weight.dim(0)), I = int(weight.dim(1)), kk = int(weight.dim(2) * weight.dim(3));
  Tensor w(weight.shape());
  for (int o = 0; o < O; ++o) {
    double ss = 0;
    for (int i = 0; i < I; ++i)
      for (int t = 0; t < kk; ++t) {
        double v = double(weight[(o * I + i) * kk + t]) * gain * s.at({n, i});
        w[(o * I + i) * kk + t] = float(v);
        ss += v * v;
      }
    if (demod)
      for (int t = 0; t < I * kk; ++t) w[o * I * kk + t] = float(w[o * I * kk + t] / std::sqrt(ss + 1e-8));
  }
  return w;
}

// The generic up path: zero-insert x2, pad (p0 before, p1 after), then TRUE convolution with f (gain
// applied) -> [1,C,H',W'].
Tensor zero_insert_pad_fir(const Tensor& x, int p0, int p1, float gain) {
  const float f1[4] = {1, 3, 3, 1};
  int C = int(x.dim(1)), H = int(x.dim(2)), W = int(x.dim(3));
  int Hp = 2 * H + p0 + p1, Wp = 2 * W + p0 + p1;
  Tensor z = Tensor::zeros({1, C, Hp, Wp});
  for (int c = 0; c < C; ++c)
    for (int y = 0; y < H; ++y)
      for (int xx = 0; xx < W; ++xx) z.at({0, c, p0 + 2 * y, p0 + 2 * xx}) = x.at({0, c, y, xx});
  int Ho = Hp - 3, Wo = Wp - 3;
  Tensor out({1, C, Ho, Wo});
  for (int c = 0; c < C; ++c)
    for (int y = 0; y < Ho; ++y)
      for (int xx = 0; xx < Wo; ++xx) {
        double acc = 0;
        for (int ky = 0; ky < 4; ++ky)
          for (int kx = 0; kx < 4; ++kx)  // true convolution: flipped taps (symmetric anyway)
            acc += double(f1[3 - ky] * f1[3 - kx] / 64.f) * z.at({0, c, y + ky, xx + kx});
        out.at({0, c, y, xx}) = float(acc * gain);
      }
  return out;
}

// Valid TRUE convolution of x [1,I,H,W] with w [O,I,k,k].
Tensor true_conv_valid(const Tensor& x, const Tensor& w) {
  int O = int(w.dim(0)), k = int(w.dim(2));
  Tensor wf(w.shape());
  for (int o = 0; o < O; ++o)
    for (int i = 0; i < int(w.dim(1)); ++i)
      for (int ky = 0; ky < k; ++ky)
        for (int kx = 0; kx < k; ++kx) wf.at({o, i, ky, kx}) = w.at({o, i, k - 1 - ky, k - 1 - kx});
  return naive_conv(x, wf, Tensor(), 1, 0);
}

// One sample of a SynthesisLayer / ToRGBLayer, from its parameters; x [1,Cin,H,W], s = styles of all samples.
Tensor naive_synthesis_layer(const SynthesisLayer& L, const Tensor& x, const Tensor& s, int n) {
  Tensor w = mod_weight(L.conv.weight.value, s, n, 1.f, true);
  Tensor y = L.conv.up == 2 ? true_conv_valid(zero_insert_pad_fir(x, 3, 2, 4.f), w) : naive_conv(x, w, Tensor(), 1, 1);
  int C = int(y.dim(1)), H = int(y.dim(2)), W = int(y.dim(3));
  float ns = L.noise.noise_strength.value[0];
  for (int c = 0; c < C; ++c)
    for (int i = 0; i < H; ++i)
      for (int j = 0; j < W; ++j) {
        float v = y.at({0, c, i, j}) + L.noise.noise_const.at({i, j}) * ns + L.act.bias.value[c];
        y.at({0, c, i, j}) = lrelu2(v);
      }
  return y;
}
Tensor naive_torgb(const ToRGBLayer& L, const Tensor& x, const Tensor& s, int n) {
  int cin = int(x.dim(1));
  Tensor w = mod_weight(L.conv.weight.value, s, n, 1.f / std::sqrt(float(cin)), false);
  Tensor y = naive_conv(x, w, L.act.bias.value, 1, 0);
  return y;
}
Tensor naive_add(const Tensor& a, const Tensor& b) {
  Tensor y(a.shape());
  for (int64_t i = 0; i < a.numel(); ++i) y[i] = a[i] + b[i];
  return y;
}

Tensor ws_at(const Tensor& ws, int i) {
  int N = int(ws.dim(0)), D = int(ws.dim(2));
  Tensor w({N, D});
  for (int n = 0; n < N; ++n)
    for (int j = 0; j < D; ++j) w[n * D + j] = ws.at({n, i, j});
  return w;
}

// Synthesis by the rule of §4.1, hard-coded: b4 uses w0 (conv1), w1 (torgb); the k-th block above (k >= 1)
// uses w(2k-1) (conv0), w(2k) (conv1), w(2k+1) (torgb).
Tensor naive_synthesis(const SynthesisNetwork& net, const Tensor& ws) {
  int N = int(ws.dim(0)), R = net.img_resolution, Ci = net.img_channels;
  Tensor out({N, Ci, R, R});
  for (int n = 0; n < N; ++n) {
    Tensor x, img;
    for (size_t k = 0; k < net.blocks.size(); ++k) {
      const SynthesisBlock& B = *net.blocks[k];
      if (k == 0) {
        x = Tensor({1, B.out_channels, 4, 4});
        std::memcpy(x.data(), B.const_.value.data(), sizeof(float) * x.numel());
        x = naive_synthesis_layer(B.conv1, x, naive_style(B.conv1.affine, ws_at(ws, 0)), n);
        img = naive_torgb(B.torgb, x, naive_style(B.torgb.affine, ws_at(ws, 1)), n);
      } else {
        int i0 = 2 * int(k) - 1;
        x = naive_synthesis_layer(*B.conv0, x, naive_style(B.conv0->affine, ws_at(ws, i0)), n);
        x = naive_synthesis_layer(B.conv1, x, naive_style(B.conv1.affine, ws_at(ws, i0 + 1)), n);
        Tensor y = naive_torgb(B.torgb, x, naive_style(B.torgb.affine, ws_at(ws, i0 + 2)), n);
        img = naive_add(zero_insert_pad_fir(img, 2, 1, 4.f), y);  // upsample2d(img) + torgb(x)
      }
    }
    std::memcpy(out.data() + int64_t(n) * img.numel(), img.data(), sizeof(float) * img.numel());
  }
  return out;
}

// Per texel: softplus(FC0 f) -> FC2 -> [mask logit, coeffs].
TextureOutput naive_head(const PCADecoderHead& h, const Tensor& f) {
  int N = int(f.dim(0)), C = int(f.dim(1)), H = int(f.dim(2)), W = int(f.dim(3));
  TextureOutput o{Tensor({N, C, H, W}), Tensor({N, 1, H, W})};
  for (int n = 0; n < N; ++n)
    for (int i = 0; i < H; ++i)
      for (int j = 0; j < W; ++j) {
        Tensor x({1, C});
        for (int c = 0; c < C; ++c) x[c] = f.at({n, c, i, j});
        Tensor hid = naive_fc(x, h.fc0);
        for (int64_t t = 0; t < hid.numel(); ++t) {
          float v = hid[t];
          hid[t] = v > 20.f ? v : float(std::log1p(std::exp(double(v))));
        }
        Tensor y = naive_fc(hid, h.fc2);
        o.mask.at({n, 0, i, j}) = float(1.0 / (1.0 + std::exp(-double(y[0]))) * 1.002 - 0.001);
        for (int c = 0; c < C; ++c) o.image.at({n, c, i, j}) = y[1 + c];
      }
  return o;
}

// A tiny config: b4 (6 ch), b8 (6 ch), b16 (4 ch), 3 feature channels.
StyleGanConfig tiny_stylegan_config(int res = 16, AffineKind kind = AffineKind::StyleSplit) {
  StyleGanConfig c;
  c.z_dim = 4;
  c.w_dim = 5;
  c.mapping_layers = 2;
  c.img_resolution = res;
  c.img_channels = 3;
  c.channel_base = 64;
  c.channel_max = 6;
  c.affine = kind;
  c.decoder_hidden = 6;
  return c;
}

// Perturb biases and noise strengths (which start at 0, or 1 for the affines) by N(0, scale^2) so every
// term of the forward pass is exercised. (Replacing the affine bias 1 would put the styles near 0, where
// the demodulated conv, homogeneous of degree 0 in s, is extremely curved.)
void randomise_all(Network& net, Rng& rng, float scale = 0.3f) {
  for (auto& p : net.parameters())
    if (p.name.find("bias") != std::string::npos || p.name.find("noise_strength") != std::string::npos) {
      Tensor d = randn(p.param->value.shape(), rng, scale);
      p.param->value.add_(d);
    }
}

Tensor concat_out(const TextureOutput& o) {
  Tensor y({o.image.numel() + o.mask.numel()});
  std::memcpy(y.data(), o.image.data(), sizeof(float) * o.image.numel());
  std::memcpy(y.data() + o.image.numel(), o.mask.data(), sizeof(float) * o.mask.numel());
  return y;
}

}  // namespace

// ---- paper configurations ----------------------------------------------------------------------------------

TEST(ModelSGPaper, GuideGeneratorParameterCountsAndNames) {
  StyleGanConfig cfg = paper_guide_config();
  EXPECT_EQ(cfg.num_ws(), 8);
  GuideGenerator g(cfg);
  EXPECT_EQ(g.synthesis.num_ws, 8);
  auto ps = g.parameters();
  EXPECT_EQ(count_parameters(ps), 26267066);
  EXPECT_EQ(count_with_prefix(ps, "backbone.mapping."), 1050624);
  EXPECT_EQ(count_with_prefix(ps, "backbone.synthesis."), 25215023);
  EXPECT_EQ(count_with_prefix(ps, "decoder."), 1419);

  auto m = param_shapes(g);
  expect_entry(m, "backbone.mapping.fc0.weight", {512, 512});
  expect_entry(m, "backbone.mapping.fc3.bias", {512});
  expect_entry(m, "backbone.synthesis.b4.const", {512, 4, 4});
  expect_entry(m, "backbone.synthesis.b4.conv1.affine.proj.weight", {1536, 512});
  expect_entry(m, "backbone.synthesis.b4.conv1.affine.proj.bias", {1536});
  expect_entry(m, "backbone.synthesis.b4.conv1.weight", {512, 512, 3, 3});
  expect_entry(m, "backbone.synthesis.b4.conv1.bias", {512});
  expect_entry(m, "backbone.synthesis.b4.conv1.noise_strength", {});
  expect_entry(m, "backbone.synthesis.b32.conv0.weight", {512, 512, 3, 3});
  expect_entry(m, "backbone.synthesis.b16.torgb.affine.proj.weight", {1536, 512});
  expect_entry(m, "backbone.synthesis.b16.torgb.weight", {10, 512, 1, 1});
  expect_entry(m, "backbone.synthesis.b32.torgb.bias", {10});
  expect_entry(m, "decoder.net.0.weight", {64, 10});
  expect_entry(m, "decoder.net.0.bias", {64});
  expect_entry(m, "decoder.net.2.weight", {11, 64});
  expect_entry(m, "decoder.net.2.bias", {11});
  EXPECT_EQ(m.count("backbone.synthesis.b4.conv0.weight"), 0u) << "b4 has no conv0";

  auto b = buffer_shapes(g);
  expect_entry(b, "backbone.mapping.w_avg", {512});
  expect_entry(b, "backbone.synthesis.b4.resample_filter", {4, 4});
  expect_entry(b, "backbone.synthesis.b4.conv1.noise_const", {4, 4});
  expect_entry(b, "backbone.synthesis.b4.conv1.resample_filter", {4, 4});
  expect_entry(b, "backbone.synthesis.b32.conv0.noise_const", {32, 32});
  expect_entry(b, "backbone.synthesis.b32.resample_filter", {4, 4});
}

TEST(ModelSGPaper, ResidualDecoderParameterCountsAndNames) {
  StyleGanConfig cfg = paper_residual_config();
  EXPECT_EQ(cfg.num_ws(), 14);
  ResidualDecoder r(cfg);
  EXPECT_EQ(r.synthesis.num_ws, 14);
  auto ps = r.parameters();
  EXPECT_EQ(count_with_prefix(ps, "backbone."), 37013895);
  EXPECT_EQ(count_with_prefix(ps, "decoder."), 7095);
  EXPECT_EQ(count_parameters(ps), 37013895 + 7095);

  auto m = param_shapes(r);
  expect_entry(m, "backbone.b4.const", {512, 4, 4});
  expect_entry(m, "backbone.b64.conv1.weight", {512, 512, 3, 3});
  expect_entry(m, "backbone.b128.conv0.affine.proj.weight", {1536, 512});
  expect_entry(m, "backbone.b128.conv0.weight", {256, 512, 3, 3});
  expect_entry(m, "backbone.b128.conv1.affine.proj.weight", {768, 512});
  expect_entry(m, "backbone.b128.conv1.weight", {256, 256, 3, 3});
  expect_entry(m, "backbone.b256.conv0.affine.proj.weight", {768, 512});
  expect_entry(m, "backbone.b256.conv0.weight", {128, 256, 3, 3});
  expect_entry(m, "backbone.b256.conv1.affine.proj.weight", {384, 512});
  expect_entry(m, "backbone.b256.torgb.affine.proj.weight", {384, 512});
  expect_entry(m, "backbone.b256.torgb.weight", {54, 128, 1, 1});
  expect_entry(m, "backbone.b256.torgb.bias", {54});
  expect_entry(m, "decoder.net.0.weight", {64, 54});
  expect_entry(m, "decoder.net.2.weight", {55, 64});
  auto b = buffer_shapes(r);
  expect_entry(b, "backbone.b256.conv1.noise_const", {256, 256});
  expect_entry(b, "mean", {1, 54, 1, 1});
  expect_entry(b, "std", {1, 54, 1, 1});
}

TEST(ModelSGPaper, ClassicAffineNamesAndSizes) {
  StyleGanConfig c = tiny_stylegan_config(8, AffineKind::Classic);
  GuideGenerator g(c);
  auto m = param_shapes(g);
  expect_entry(m, "backbone.synthesis.b4.conv1.affine.weight", {6, 5});
  expect_entry(m, "backbone.synthesis.b4.conv1.affine.bias", {6});
  expect_entry(m, "backbone.synthesis.b8.torgb.affine.weight", {6, 5});
  EXPECT_EQ(m.count("backbone.synthesis.b4.conv1.affine.proj.weight"), 0u);
  // bias_init 1 for both variants (styles start at 1 / m1*m2+m3 = 2).
  EXPECT_EQ(g.synthesis.blocks[0]->conv1.affine.fc.bias.value[0], 1.f);
}

TEST(ModelSGPaper, ConfigValidation) {
  StyleGanConfig c = tiny_stylegan_config();
  c.img_resolution = 24;
  EXPECT_THROW(GuideGenerator{c}, std::invalid_argument);
  c = tiny_stylegan_config();
  c.channel_base = 0;
  EXPECT_THROW(ResidualDecoder{c}, std::invalid_argument);
  c = tiny_stylegan_config();
  c.img_channels = -1;
  try {
    GuideGenerator g(c);
    FAIL() << "negative img_channels accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("img_channels"), std::string::npos) << e.what();
  }
  GuideGenerator g(tiny_stylegan_config());
  EXPECT_THROW(g.synthesize(Tensor::zeros({1, 5, 5})), std::invalid_argument);  // needs 6 ws
  EXPECT_THROW(g.map(Tensor::zeros({1, 5})), std::invalid_argument);            // z_dim 4
}

// ---- small networks against naive references ---------------------------------------------------------------

TEST(ModelSGSynthesis, MatchesNaiveReference) {
  for (AffineKind kind : {AffineKind::StyleSplit, AffineKind::Classic}) {
    StyleGanConfig c = tiny_stylegan_config(16, kind);
    GuideGenerator g(c);
    Rng rng(3);
    g.init(rng);
    randomise_all(g, rng);
    ASSERT_EQ(g.synthesis.num_ws, 6);
    Tensor ws = randn({2, 6, 5}, rng);
    Tensor img = g.synthesis.forward(ws);
    Tensor ref = naive_synthesis(g.synthesis, ws);
    ASSERT_TRUE(img.same_shape(ref));
    double amax = 0;
    for (int64_t i = 0; i < ref.numel(); ++i) amax = std::max(amax, double(std::fabs(ref[i])));
    EXPECT_LE(img.max_abs_diff(ref), 1e-4 * std::max(1.0, amax)) << "affine kind " << int(kind);

    TextureOutput o = g.decoder.forward(img);
    TextureOutput oref = naive_head(g.decoder, ref);
    EXPECT_LE(o.image.max_abs_diff(oref.image), 1e-4 * std::max(1.0, amax));
    EXPECT_LE(o.mask.max_abs_diff(oref.mask), 1e-5);
    TextureOutput full = g.synthesize(ws);
    EXPECT_EQ(full.image.max_abs_diff(o.image), 0.f);
  }
}

// Switch off every affine but one (weight 0: its style no longer depends on w); then perturbing ws[i]
// changes the image iff i is the w index of that layer.
TEST(ModelSGSynthesis, WIndexSharing) {
  SynthesisNetwork net(5, 16, 3, 64, 6);
  Rng rng(11);
  net.init(rng);
  ASSERT_EQ(net.num_ws, 6);
  struct Probe {
    Affine* affine;
    int w_index;
    std::string what;
  };
  std::vector<Probe> probes;
  probes.push_back({&net.blocks[0]->conv1.affine, 0, "b4.conv1"});
  probes.push_back({&net.blocks[0]->torgb.affine, 1, "b4.torgb"});
  probes.push_back({&net.blocks[1]->conv0->affine, 1, "b8.conv0"});
  probes.push_back({&net.blocks[1]->conv1.affine, 2, "b8.conv1"});
  probes.push_back({&net.blocks[1]->torgb.affine, 3, "b8.torgb"});
  probes.push_back({&net.blocks[2]->conv0->affine, 3, "b16.conv0"});
  probes.push_back({&net.blocks[2]->conv1.affine, 4, "b16.conv1"});
  probes.push_back({&net.blocks[2]->torgb.affine, 5, "b16.torgb"});
  std::vector<Tensor> saved;
  for (auto& p : probes) saved.push_back(p.affine->fc.weight.value.clone());
  Tensor ws = randn({1, 6, 5}, rng);
  for (size_t l = 0; l < probes.size(); ++l) {
    for (size_t o = 0; o < probes.size(); ++o)
      if (o == l) probes[o].affine->fc.weight.value = saved[o].clone();
      else probes[o].affine->fc.weight.value.zero();
    Tensor base = net.forward(ws).clone();
    for (int i = 0; i < 6; ++i) {
      Tensor w2 = ws.clone();
      for (int j = 0; j < 5; ++j) w2.at({0, i, j}) += 0.5f;
      float diff = net.forward(w2).max_abs_diff(base);
      if (i == probes[l].w_index) EXPECT_GT(diff, 1e-4f) << probes[l].what << " does not react to ws[" << i << "]";
      else EXPECT_EQ(diff, 0.f) << "ws[" << i << "] leaks into the output with only " << probes[l].what << " live";
    }
  }
  for (size_t o = 0; o < probes.size(); ++o) probes[o].affine->fc.weight.value = saved[o];
  EXPECT_EQ(net.w_index(0), 0);
  EXPECT_EQ(net.w_index(1), 1);
  EXPECT_EQ(net.w_index(2), 3);
}

// ---- gradients ---------------------------------------------------------------------------------------------

// Gradient check by directional derivatives: along v = g/|g| (must give |g|) and two random unit
// directions (must give <g,v>), each within 5% of |g|. Per-element central differences of these tiny
// float32 networks are unreliable: large steps cross lrelu kinks, small ones drown in rounding; a
// direction uses the whole gradient. A correct gradient agrees at one of four steps, a wrong one at none.
void check_grad_steps(const std::function<Tensor()>& fwd, Tensor& t, const Tensor& g, const Tensor& w,
                      const std::string& what, Rng& rng, double tol = 5e-2) {
  ASSERT_EQ(t.numel(), g.numel()) << what;
  const double gnorm = std::sqrt(nn_test::dot(g, g));
  ASSERT_GT(gnorm, 0.0) << what << ": gradient is exactly zero";
  for (int d = 0; d < 3; ++d) {
    Tensor v = d == 0 ? g.clone() : randn(t.shape(), rng);
    v.mul_(float(1.0 / std::sqrt(nn_test::dot(v, v))));
    const double expect = nn_test::dot(v, g);
    double best = 1e30, best_n = 0;
    const Tensor keep = t.clone();
    for (double eps : {1e-2, 3e-3, 1e-3, 3e-4}) {
      t.add_(v, float(eps));
      double lp = nn_test::dot(w, fwd());
      std::memcpy(t.data(), keep.data(), sizeof(float) * t.numel());
      t.add_(v, float(-eps));
      double lm = nn_test::dot(w, fwd());
      std::memcpy(t.data(), keep.data(), sizeof(float) * t.numel());
      double num = (lp - lm) / (2 * eps), err = std::fabs(num - expect) / gnorm;
      if (err < best) best = err, best_n = num;
    }
    EXPECT_LE(best, tol) << what << (d == 0 ? " along the gradient" : " along a random direction")
                         << ": analytic " << expect << " vs central difference " << best_n << " (|g| " << gnorm << ")";
  }
}

void check_generator_gradients(AffineKind kind) {
  GuideGenerator g(tiny_stylegan_config(8, kind));
  Rng rng(5);
  g.init(rng);
  randomise_all(g, rng);
  Tensor ws = randn({2, 4, 5}, rng);
  auto fwd = [&] { return concat_out(g.synthesize(ws)); };
  Tensor y = fwd();
  Tensor r = randn(y.shape(), rng);
  Tensor gi({2, 3, 8, 8}), gm({2, 1, 8, 8});
  std::memcpy(gi.data(), r.data(), sizeof(float) * gi.numel());
  std::memcpy(gm.data(), r.data() + gi.numel(), sizeof(float) * gm.numel());
  g.zero_grad();
  g.synthesize(ws);
  Tensor gws = g.synthesize_backward(gi, gm);
  check_grad_steps(fwd, ws, gws, r, "d/d ws", rng);
  const std::set<std::string> sample = {
      "backbone.synthesis.b4.const",
      "backbone.synthesis.b4.conv1.weight",
      "backbone.synthesis.b4.conv1.noise_strength",
      "backbone.synthesis.b4.torgb.bias",
      "backbone.synthesis.b8.conv0.weight",
      "backbone.synthesis.b8.conv0.bias",
      "backbone.synthesis.b8.conv0.noise_strength",
      "backbone.synthesis.b8.conv1.affine.proj.weight",
      "backbone.synthesis.b8.conv1.affine.weight",
      "backbone.synthesis.b8.torgb.weight",
      "backbone.synthesis.b8.torgb.affine.proj.bias",
      "backbone.synthesis.b8.torgb.affine.bias",
      "decoder.net.0.weight",
      "decoder.net.2.bias",
  };
  int checked = 0;
  for (auto& p : g.parameters())
    if (sample.count(p.name)) {
      Tensor analytic = p.param->grad.clone();
      check_grad_steps(fwd, p.param->value, analytic, r, p.name, rng);
      ++checked;
    }
  EXPECT_EQ(checked, 12);  // 10 common + 2 of the affine variant
}

TEST(ModelSGGrad, SynthesisAndHeadStyleSplit) { check_generator_gradients(AffineKind::StyleSplit); }
TEST(ModelSGGrad, SynthesisAndHeadClassic) { check_generator_gradients(AffineKind::Classic); }

TEST(ModelSGGrad, ResidualDecoderDenormalisation) {
  StyleGanConfig c = tiny_stylegan_config(8);
  c.mapping_layers = 0;
  ResidualDecoder d(c);
  Rng rng(8);
  d.init(rng);
  randomise_all(d, rng);
  Tensor ws = randn({1, 4, 5}, rng);
  Tensor raw = d.synthesize(ws).image.clone();  // mean 0, std 1
  rng.fill_normal(d.mean);
  rng.fill_uniform(d.std_dev, 0.5f, 2.f);
  TextureOutput o = d.synthesize(ws);
  for (int ch = 0; ch < 3; ++ch)
    for (int i = 0; i < 64; ++i)
      EXPECT_NEAR(o.image[ch * 64 + i], raw[ch * 64 + i] * d.std_dev[ch] + d.mean[ch], 1e-5);
  auto fwd = [&] { return d.synthesize(ws).image; };
  Tensor r = randn(o.image.shape(), rng);
  d.zero_grad();
  d.synthesize(ws);
  Tensor gws = d.synthesize_backward(r, Tensor());
  check_grad_steps(fwd, ws, gws, r, "residual d/d ws", rng);
}

TEST(ModelSGMapping, ForwardTruncationAndGradient) {
  MappingNetwork m(4, 5, 3, 2, 0.01f);
  Rng rng(21);
  m.init(rng);
  for (auto& f : m.fc) rng.fill_normal(f.bias.value, 0.f, 30.f);  // bias * lr_mul 0.01 ~ 0.3
  rng.fill_normal(m.w_avg);
  Tensor z = randn({2, 4}, rng);
  // naive: normalize, FC+lrelu*sqrt2 twice
  Tensor x({2, 4});
  for (int n = 0; n < 2; ++n) {
    double ms = 0;
    for (int j = 0; j < 4; ++j) ms += double(z[n * 4 + j]) * z[n * 4 + j];
    for (int j = 0; j < 4; ++j) x[n * 4 + j] = float(z[n * 4 + j] / std::sqrt(ms / 4 + 1e-8));
  }
  for (auto& f : m.fc) {
    x = naive_fc(x, f);
    for (int64_t i = 0; i < x.numel(); ++i) x[i] = lrelu2(x[i]);
  }
  Tensor ws = m.forward(z);
  for (int n = 0; n < 2; ++n)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 5; ++j) EXPECT_NEAR(ws.at({n, i, j}), x[n * 5 + j], 1e-5);
  Tensor wt = m.forward(z, 0.7f, 2);
  for (int n = 0; n < 2; ++n)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 5; ++j) {
        float w = x[n * 5 + j], a = m.w_avg[j];
        EXPECT_NEAR(wt.at({n, i, j}), i < 2 ? a + 0.7f * (w - a) : w, 1e-5) << "ws " << i;
      }

  auto fwd = [&] { return m.forward(z, 0.7f, 2); };
  Tensor r = randn({2, 3, 5}, rng);
  m.zero_grad();
  fwd();
  Tensor gz = m.backward(r);
  check_grad(fwd, z, gz, r, "mapping d/d z", 1e-2, 2e-2);
  Tensor gw = m.fc[0].weight.grad.clone();
  check_grad(fwd, m.fc[0].weight.value, gw, r, "mapping fc0.weight", 1.0, 2e-2);  // stored weight / lr_mul scale
}

TEST(ModelSGMapping, UpdateWAvgIsLerpOfBatchMean) {
  MappingNetwork m(4, 5, 2, 1, 1.f);
  Rng rng(2);
  m.init(rng);
  rng.fill_normal(m.w_avg);
  Tensor before = m.w_avg.clone();
  Tensor ws = m.forward(randn({3, 4}, rng));
  m.update_w_avg(0.9f);
  for (int j = 0; j < 5; ++j) {
    double mean = (ws.at({0, 0, j}) + ws.at({1, 0, j}) + ws.at({2, 0, j})) / 3.0;
    EXPECT_NEAR(m.w_avg[j], mean + 0.9 * (before[j] - mean), 1e-5);
  }
}

// ---- determinism ----------------------------------------------------------------------------------------------

TEST(ModelSGDeterminism, SameSeedSameBits) {
  auto run = [](uint64_t seed, std::vector<float>& params, std::vector<float>& out) {
    GuideGenerator g(tiny_stylegan_config(16));
    Rng rng(seed);
    g.init(rng);
    for (auto& p : g.parameters()) params.insert(params.end(), p.param->value.begin(), p.param->value.end());
    for (auto& b : g.buffers()) params.insert(params.end(), b.buffer->begin(), b.buffer->end());
    Tensor z = randn({2, 4}, rng);
    TextureOutput o = g.synthesize(g.map(z, 0.8f));
    out.assign(o.image.begin(), o.image.end());
    out.insert(out.end(), o.mask.begin(), o.mask.end());
  };
  std::vector<float> p1, o1, p2, o2, p3, o3;
  run(42, p1, o1);
  run(42, p2, o2);
  run(43, p3, o3);
  ASSERT_EQ(p1.size(), p2.size());
  ASSERT_EQ(o1.size(), o2.size());
  EXPECT_EQ(std::memcmp(p1.data(), p2.data(), p1.size() * sizeof(float)), 0);
  EXPECT_EQ(std::memcmp(o1.data(), o2.data(), o1.size() * sizeof(float)), 0);
  EXPECT_NE(std::memcmp(o1.data(), o3.data(), o1.size() * sizeof(float)), 0);
}



// ---- guide discriminator -----------------------------------------------------------------------------------

namespace {

// Zero-pad p on every side, then (true) convolve with the 1331 filter and keep every down-th sample.
Tensor naive_fir(const Tensor& x, int p, int down) {
  const float f1[4] = {1, 3, 3, 1};
  int N = int(x.dim(0)), C = int(x.dim(1)), H = int(x.dim(2)), W = int(x.dim(3));
  int Hf = H + 2 * p - 3, Wf = W + 2 * p - 3;
  int Ho = (Hf - 1) / down + 1, Wo = (Wf - 1) / down + 1;
  Tensor y({N, C, Ho, Wo});
  for (int n = 0; n < N; ++n)
    for (int c = 0; c < C; ++c)
      for (int i = 0; i < Ho; ++i)
        for (int j = 0; j < Wo; ++j) {
          double acc = 0;
          for (int ky = 0; ky < 4; ++ky)
            for (int kx = 0; kx < 4; ++kx) {
              int iy = i * down + ky - p, ix = j * down + kx - p;
              if (iy >= 0 && iy < H && ix >= 0 && ix < W) acc += f1[ky] * f1[kx] / 64.0 * x.at({n, c, iy, ix});
            }
          y.at({n, c, i, j}) = float(acc);
        }
  return y;
}

Tensor naive_conv_layer(const Conv2dLayer& L, const Tensor& x, float gain) {
  const auto& cv = L.conv;
  Tensor w = cv.weight.value.clone();
  w.mul_(1.f / std::sqrt(float(cv.in_channels * cv.kernel * cv.kernel)));
  Tensor y;
  if (L.down == 1) y = naive_conv(x, w, cv.bias.value, 1, cv.kernel / 2);
  else if (cv.kernel == 1) y = naive_conv(naive_fir(x, 1, 2), w, cv.bias.value, 1, 0);
  else y = naive_conv(naive_fir(x, 2, 1), w, cv.bias.value, 2, 0);
  for (int64_t i = 0; i < y.numel(); ++i) y[i] = L.act == perm::nn::Act::LReLU ? lrelu2(y[i]) * gain : y[i] * gain;
  return y;
}

Tensor naive_discriminator(const GuideDiscriminator& D, const Tensor& tex, const Tensor& mask) {
  int N = int(tex.dim(0)), Ct = int(tex.dim(1)), R = int(tex.dim(2));
  Tensor x({N, Ct + 1, R, R});
  for (int n = 0; n < N; ++n)
    for (int c = 0; c <= Ct; ++c)
      for (int i = 0; i < R; ++i)
        for (int j = 0; j < R; ++j)
          x.at({n, c, i, j}) = c < Ct ? tex.at({n, c, i, j}) : mask.at({n, 0, i, j}) * 2.f - 1.f;
  const float g = std::sqrt(0.5f);
  for (auto& b : D.blocks) {
    if (b->fromrgb) x = naive_conv_layer(*b->fromrgb, x, 1.f);
    Tensor y = naive_conv_layer(b->skip, x, g);
    x = naive_add(naive_conv_layer(b->conv1, naive_conv_layer(b->conv0, x, 1.f), g), y);
  }
  // minibatch stddev: group G, sample n in group n % (N/G)
  int C = int(x.dim(1)), G = std::min(D.config.mbstd_group, N), M = N / G;
  Tensor xs({N, C + 1, 4, 4});
  for (int m = 0; m < M; ++m) {
    double acc = 0;
    for (int c = 0; c < C; ++c)
      for (int p = 0; p < 16; ++p) {
        double mu = 0, var = 0;
        for (int k = 0; k < G; ++k) mu += x[(int64_t(k * M + m) * C + c) * 16 + p];
        mu /= G;
        for (int k = 0; k < G; ++k) {
          double d = x[(int64_t(k * M + m) * C + c) * 16 + p] - mu;
          var += d * d;
        }
        acc += std::sqrt(var / G + 1e-8);
      }
    for (int k = 0; k < G; ++k) {
      int n = k * M + m;
      for (int c = 0; c < C; ++c)
        for (int p = 0; p < 16; ++p) xs[(int64_t(n) * (C + 1) + c) * 16 + p] = x[(int64_t(n) * C + c) * 16 + p];
      for (int p = 0; p < 16; ++p) xs[(int64_t(n) * (C + 1) + C) * 16 + p] = float(acc / (C * 16));
    }
  }
  Tensor h = naive_conv_layer(*D.conv, xs, 1.f).reshape({N, -1}).clone();
  h = naive_fc(h, *D.fc);
  for (int64_t i = 0; i < h.numel(); ++i) h[i] = lrelu2(h[i]);
  return naive_fc(h, *D.out);
}

DiscriminatorConfig tiny_disc(int res = 16) {
  DiscriminatorConfig c;
  c.img_resolution = res;
  c.texture_channels = 2;
  c.channel_base = 64;
  c.channel_max = 4;
  c.mbstd_group = 4;  // over 2 samples the stddev is |a-b|/2, a kink for central differences
  return c;
}

}  // namespace

TEST(ModelSGDiscriminator, PaperParameterCountAndNames) {
  GuideDiscriminator D;
  // §4.3 layer by layer: b32 fromrgb 1x1 11->512; per block conv0 3x3, conv1 3x3 (+bias), skip 1x1 (no
  // bias); epilogue conv 3x3 513->512, fc 8192->512, out 512->1.
  const int64_t C = 512;
  int64_t block = (C * C * 9 + C) * 2 + C * C;
  int64_t expect = (11 * C + C) + 3 * block + (513 * C * 9 + C) + (8192 * C + C) + (C + 1);
  EXPECT_EQ(count_parameters(D.parameters()), expect);
  auto m = param_shapes(D);
  expect_entry(m, "b32.fromrgb.weight", {512, 11, 1, 1});
  expect_entry(m, "b32.conv1.weight", {512, 512, 3, 3});
  expect_entry(m, "b16.skip.weight", {512, 512, 1, 1});
  expect_entry(m, "b4.conv.weight", {512, 513, 3, 3});
  expect_entry(m, "b4.fc.weight", {512, 8192});
  expect_entry(m, "b4.out.weight", {1, 512});
  EXPECT_EQ(m.count("b16.fromrgb.weight"), 0u);
  EXPECT_EQ(m.count("b8.skip.bias"), 0u);
}

TEST(ModelSGDiscriminator, MatchesNaiveReferenceAndGradients) {
  GuideDiscriminator D(tiny_disc(16));
  ASSERT_EQ(D.blocks.size(), 2u);  // b16, b8
  Rng rng(9);
  D.init(rng);
  randomise_all(D, rng);
  Tensor tex = randn({4, 2, 16, 16}, rng), mask(Shape{4, 1, 16, 16});
  rng.fill_uniform(mask, 0.f, 1.f);
  Tensor y = D.forward(tex, mask);
  Tensor ref = naive_discriminator(D, tex, mask);
  ASSERT_TRUE(y.same_shape(ref)) << perm::nn::shape_str(y.shape());
  EXPECT_LE(y.max_abs_diff(ref), 1e-4f * std::max(1.f, float(std::fabs(ref[0]))));

  auto fwd = [&] { return D.forward(tex, mask); };
  Tensor r = randn({4, 1}, rng);
  D.zero_grad();
  fwd();
  auto [gt, gm] = D.backward(r);
  auto check_elems = [&](Tensor& t, const Tensor& analytic, const std::string& what) {
    check_grad_steps(fwd, t, analytic, r, what, rng);
  };
  check_elems(tex, gt, "D d/d texture");
  check_elems(mask, gm, "D d/d mask");
  const std::set<std::string> sample = {"b16.fromrgb.weight", "b16.conv1.weight", "b16.skip.weight",
                                        "b8.conv0.bias", "b4.conv.weight", "b4.fc.weight", "b4.out.bias"};
  int checked = 0;
  for (auto& p : D.parameters())
    if (sample.count(p.name)) {
      Tensor analytic = p.param->grad.clone();
      check_elems(p.param->value, analytic, "D " + p.name);
      ++checked;
    }
  EXPECT_EQ(checked, 7);
  EXPECT_THROW(D.forward(randn({6, 2, 16, 16}, rng), Tensor::zeros({6, 1, 16, 16})), std::invalid_argument)
      << "batch 6 is not a multiple of the mbstd group 4";
}
