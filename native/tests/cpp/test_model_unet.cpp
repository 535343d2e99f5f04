// model: U-Net upsampler and VAE encoder. Paper parameter counts and names, blocks against naive loops
// written here, the knn blend and the knn_index builder against brute force, gradients against central
// differences, determinism across thread counts.
#include <gtest/gtest.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

#include "perm/model/encoder.h"
#include "perm/model/unet.h"
#include "test_nn_util.h"

using namespace perm::nn;
using namespace perm::model;
using nn_test::check_grad;
using nn_test::naive_conv;
using nn_test::randn;

namespace {

std::map<std::string, Shape> shapes_of(const std::vector<NamedParameter>& ps) {
  std::map<std::string, Shape> m;
  for (auto& p : ps) m[p.name] = p.param->value.shape();
  return m;
}
std::map<std::string, Shape> shapes_of(const std::vector<NamedBuffer>& bs) {
  std::map<std::string, Shape> m;
  for (auto& b : bs) m[b.name] = b.buffer->shape();
  return m;
}

// Random BN affine parameters and running statistics, so eval mode is not the identity.
void randomize_bn(BatchNorm2d& bn, Rng& rng) {
  for (int64_t c = 0; c < bn.weight.value.numel(); ++c) {
    bn.weight.value[c] = 0.5f + rng.uniform();
    bn.bias.value[c] = 0.4f * (rng.uniform() - 0.5f);
    bn.running_mean[c] = 0.2f * (rng.uniform() - 0.5f);
    bn.running_var[c] = 0.5f + rng.uniform();
  }
}
// Randomises the running statistics of every BN of a module (through its named buffers).
void randomize_all_bn(std::vector<NamedBuffer> bs, Rng& rng) {
  for (auto& b : bs) {
    const std::string& n = b.name;
    if (n.size() > 12 && n.compare(n.size() - 12, 12, "running_mean") == 0)
      for (auto& v : *b.buffer) v = 0.2f * (rng.uniform() - 0.5f);
    if (n.size() > 11 && n.compare(n.size() - 11, 11, "running_var") == 0)
      for (auto& v : *b.buffer) v = 0.5f + rng.uniform();
  }
}

// Gradient checks: shift every BN output up by `shift` (bias += shift) so almost all ReLUs after a BN are
// active. A central difference across a ReLU kink is wrong by that unit's share, and in a 2-channel net
// every perturbation crosses some; the kinks themselves are covered by the nn tests and the
// train-mode check below.
void shift_bn_bias(std::vector<NamedParameter> ps, std::vector<NamedBuffer> bs, float shift) {
  for (auto& b : bs) {
    const std::string& n = b.name;
    if (n.size() < 12 || n.compare(n.size() - 12, 12, "running_mean") != 0) continue;
    const std::string bias = n.substr(0, n.size() - 12) + "bias";
    for (auto& p : ps)
      if (p.name == bias)
        for (auto& v : p.param->value) v += shift;
  }
}

Parameter& param(std::vector<NamedParameter>& ps, const std::string& name) {
  for (auto& p : ps)
    if (p.name == name) return *p.param;
  throw std::runtime_error("no parameter " + name);
}

// y = relu((x - m)/sqrt(v + eps) * g + b), per channel (BN eval + ReLU).
Tensor naive_bn_relu(const Tensor& x, const BatchNorm2d& bn) {
  Tensor y(x.shape());
  const int64_t N = x.dim(0), C = x.dim(1), hw = x.dim(2) * x.dim(3);
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t i = 0; i < hw; ++i) {
        double v = (double(x[(n * C + c) * hw + i]) - bn.running_mean[c]) /
                       std::sqrt(double(bn.running_var[c]) + 1e-5) * bn.weight.value[c] +
                   bn.bias.value[c];
        y[(n * C + c) * hw + i] = float(std::max(v, 0.0));
      }
  return y;
}

Tensor naive_double_conv(const Tensor& x, DoubleConv& dc) {
  Tensor h = naive_bn_relu(naive_conv(x, dc.conv(0).weight.value, Tensor(), 1, 1), dc.bn(0));
  return naive_bn_relu(naive_conv(h, dc.conv(1).weight.value, Tensor(), 1, 1), dc.bn(1));
}

// torch bilinear ×2, align_corners false: src = (dst + 0.5)/2 - 0.5 clamped at 0; neighbour clamped.
Tensor naive_up2(const Tensor& x) {
  const int64_t N = x.dim(0), C = x.dim(1), H = x.dim(2), W = x.dim(3);
  Tensor y({N, C, 2 * H, 2 * W});
  auto src = [](int64_t d, int64_t n, int64_t& i0, int64_t& i1, double& f) {
    double s = std::max((d + 0.5) / 2.0 - 0.5, 0.0);
    i0 = std::min<int64_t>(int64_t(std::floor(s)), n - 1);
    i1 = std::min<int64_t>(i0 + 1, n - 1);
    f = s - double(i0);
  };
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t oy = 0; oy < 2 * H; ++oy)
        for (int64_t ox = 0; ox < 2 * W; ++ox) {
          int64_t y0, y1, x0, x1;
          double fy, fx;
          src(oy, H, y0, y1, fy);
          src(ox, W, x0, x1, fx);
          auto at = [&](int64_t yy, int64_t xx) { return double(x.at({n, c, yy, xx})); };
          y.at({n, c, oy, ox}) = float((1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x1)) +
                                       fy * ((1 - fx) * at(y1, x0) + fx * at(y1, x1)));
        }
  return y;
}

Tensor naive_concat(const Tensor& a, const Tensor& b) {
  const int64_t N = a.dim(0), Ca = a.dim(1), Cb = b.dim(1), hw = a.dim(2) * a.dim(3);
  Tensor y({N, Ca + Cb, a.dim(2), a.dim(3)});
  for (int64_t n = 0; n < N; ++n) {
    for (int64_t i = 0; i < Ca * hw; ++i) y[n * (Ca + Cb) * hw + i] = a[n * Ca * hw + i];
    for (int64_t i = 0; i < Cb * hw; ++i) y[n * (Ca + Cb) * hw + Ca * hw + i] = b[n * Cb * hw + i];
  }
  return y;
}

// Central differences for whole networks. Many ReLU / max-pool kinks lie within any perturbation of an
// early weight (thousands of units downstream), and float32 rounding limits how small eps can be, so
// single elements may be off by a few percent; a wrong gradient is off everywhere. The check: relative
// errors |analytic - central| / max(|central|, floor max|analytic|) have median <= tol, at most a quarter
// exceed 5 tol, none exceeds 0.5 (each element at the better of two step sizes).
void check_grad_net(const std::function<Tensor()>& fwd, Tensor& t, const Tensor& analytic, const Tensor& w,
                    const std::string& what, double eps, double tol = 2e-2, int max_checks = 32,
                    double floor = 0.05) {
  ASSERT_EQ(t.numel(), analytic.numel()) << what;
  double amax = 0;
  for (int64_t i = 0; i < analytic.numel(); ++i) amax = std::max(amax, double(std::fabs(analytic[i])));
  ASSERT_GT(amax, 0.0) << what << ": analytic gradient is all zero";
  int64_t n = t.numel(), step = std::max<int64_t>(1, n / max_checks);
  std::vector<double> err;
  double worst = 0, worst_a = 0, worst_n = 0;
  int64_t worst_i = -1;
  for (int64_t i = 0; i < n; i += step) {
    // Two step sizes; the better one counts (large eps: rounding-safe, small eps: fewer kinks).
    double e = 1e300, num = 0;
    for (double h : {eps, eps / 4}) {
      float keep = t[i];
      t[i] = keep + float(h);
      double fp = nn_test::dot(w, fwd());
      t[i] = keep - float(h);
      double fm = nn_test::dot(w, fwd());
      t[i] = keep;
      double nh = (fp - fm) / (2 * h);
      double eh = std::fabs(nh - analytic[i]) / std::max({std::fabs(nh), floor * amax, 1e-9});
      if (eh < e) e = eh, num = nh;
    }
    err.push_back(e);
    if (e > worst) worst = e, worst_i = i, worst_a = analytic[i], worst_n = num;
  }
  std::vector<double> sorted = err;
  std::sort(sorted.begin(), sorted.end());
  const double median = sorted[sorted.size() / 2];
  const auto large = std::count_if(err.begin(), err.end(), [&](double e) { return e > 5 * tol; });
  EXPECT_LE(median, tol) << what << ": median relative error";
  EXPECT_LE(large, int64_t(err.size()) / 4) << what << ": elements off by more than " << 5 * tol;
  EXPECT_LE(worst, 0.5) << what << ": element " << worst_i << ": analytic " << worst_a
                        << " vs central difference " << worst_n;
}

// Encoder gradient check: step and BN output shift (after calibrating the running statistics).
constexpr double kEps = 1e-2;
constexpr float kShift = 1.5f;

UpsamplerConfig small_upsampler() {
  UpsamplerConfig c;
  c.guide_channels = 3;
  c.guide_resolution = 4;
  c.resolution = 16;
  c.knn = 4;
  c.base_channels = 2;
  return c;
}

EncoderConfig small_encoder() {
  EncoderConfig c;
  c.in_channels = 5;
  c.embed_channels = 4;
  c.channels = {8, 8};  // conv0: conv shortcut, conv1: subsample shortcut
  c.pool = 2;
  c.w_dim = 3;
  c.se_reduction = 4;
  return c;
}

}  // namespace

// ---- structure ------------------------------------------------------------------------------------------

TEST(ModelUNetStructure, PaperUNetParameterCountAndNames) {
  Upsampler up;  // paper config
  int64_t n = 0;
  for (auto& p : up.parameters()) n += p.param->value.numel();
  EXPECT_EQ(n, 17268430) << "trainable parameters of unet-superres (PERM_REFERENCE §4.4)";
  EXPECT_EQ(up.backbone.num_trainable(), 17268430);
  auto s = shapes_of(up.parameters());
  const std::map<std::string, Shape> want = {
      {"backbone.inc.double_conv.0.weight", {64, 11, 3, 3}},
      {"backbone.inc.double_conv.1.weight", {64}},
      {"backbone.inc.double_conv.3.weight", {64, 64, 3, 3}},
      {"backbone.inc.double_conv.4.bias", {64}},
      {"backbone.down1.maxpool_conv.1.double_conv.0.weight", {128, 64, 3, 3}},
      {"backbone.down1.maxpool_conv.1.double_conv.3.weight", {128, 128, 3, 3}},
      {"backbone.down3.maxpool_conv.1.double_conv.0.weight", {512, 256, 3, 3}},
      {"backbone.down4.maxpool_conv.1.double_conv.3.weight", {512, 512, 3, 3}},
      {"backbone.up1.conv.double_conv.0.weight", {512, 1024, 3, 3}},
      {"backbone.up1.conv.double_conv.1.weight", {512}},
      {"backbone.up1.conv.double_conv.3.weight", {256, 512, 3, 3}},
      {"backbone.up1.conv.double_conv.4.weight", {256}},
      {"backbone.up3.conv.double_conv.0.weight", {128, 256, 3, 3}},
      {"backbone.up4.conv.double_conv.0.weight", {64, 128, 3, 3}},
      {"backbone.up4.conv.double_conv.3.weight", {64, 64, 3, 3}},
      {"backbone.outc.conv.weight", {14, 64, 1, 1}},
      {"backbone.outc.conv.bias", {14}},
  };
  for (auto& [name, shape] : want) {
    ASSERT_TRUE(s.count(name)) << "missing parameter " << name;
    EXPECT_EQ(s[name], shape) << name;
  }
  EXPECT_EQ(s.size(), 18u * 3u + 2u) << "9 DoubleConvs x (2 conv + 2x2 BN) + outc weight/bias";
  auto b = shapes_of(up.buffers());
  for (const char* name : {"backbone.inc.double_conv.1.running_mean", "backbone.inc.double_conv.1.running_var",
                           "backbone.inc.double_conv.1.num_batches_tracked",
                           "backbone.up1.conv.double_conv.4.running_var"})
    EXPECT_TRUE(b.count(name)) << "missing buffer " << name;
  EXPECT_EQ(b["backbone.up1.conv.double_conv.4.running_var"], Shape({256}));
  EXPECT_EQ(up.knn_index().size(), 262144u);
}

TEST(ModelUNetStructure, PaperEncoderParameterCountAndNames) {
  Encoder enc;
  EXPECT_EQ(enc.num_trainable(), 18040704) << "trainable parameters of the VAE encoder (PERM_REFERENCE §4.5)";
  auto s = shapes_of(enc.parameters());
  const std::map<std::string, Shape> want = {
      {"encoder.embed.0.weight", {64, 55, 3, 3}},
      {"encoder.embed.1.weight", {64}},
      {"encoder.embed.2.weight", {64}},
      {"encoder.conv0.shortcut.0.weight", {128, 64, 1, 1}},
      {"encoder.conv0.shortcut.1.bias", {128}},
      {"encoder.conv0.conv.0.weight", {64}},
      {"encoder.conv0.conv.1.weight", {128, 64, 3, 3}},
      {"encoder.conv0.conv.2.weight", {128}},
      {"encoder.conv0.conv.3.weight", {128, 128, 3, 3}},
      {"encoder.conv0.conv.4.weight", {128}},
      {"encoder.conv0.conv.5.fc1.weight", {8, 128, 1, 1}},
      {"encoder.conv0.conv.5.fc2.weight", {128, 8, 1, 1}},
      {"encoder.conv2.shortcut.0.weight", {512, 256, 1, 1}},
      {"encoder.conv2.conv.5.fc1.weight", {32, 512, 1, 1}},
      {"encoder.conv3.conv.0.weight", {512}},
      {"encoder.conv3.conv.1.weight", {512, 512, 3, 3}},
      {"encoder.conv3.conv.3.weight", {512, 512, 3, 3}},
      {"encoder.fc.weight", {1024, 8192}},
      {"encoder.fc.bias", {1024}},
  };
  for (auto& [name, shape] : want) {
    ASSERT_TRUE(s.count(name)) << "missing parameter " << name;
    EXPECT_EQ(s[name], shape) << name;
  }
  for (auto& [name, shape] : s) EXPECT_EQ(name.find("encoder.conv3.shortcut"), std::string::npos) << name;
  auto b = shapes_of(enc.buffers());
  ASSERT_TRUE(b.count("encoder.w_avg"));
  EXPECT_EQ(b["encoder.w_avg"], Shape({512}));
  EXPECT_TRUE(b.count("encoder.conv1.shortcut.1.running_mean"));
  EXPECT_TRUE(b.count("encoder.conv3.conv.4.num_batches_tracked"));
}

TEST(ModelUNetStructure, RejectsBadConfigsAndInputs) {
  UpsamplerConfig c = small_upsampler();
  c.resolution = 20;
  EXPECT_THROW(Upsampler{c}, std::invalid_argument);
  Upsampler up(small_upsampler());
  EXPECT_THROW(up.forward(Tensor::zeros({1, 3, 5, 5}), Tensor::zeros({1, 1, 5, 5})), std::invalid_argument);
  EXPECT_THROW(up.forward(Tensor::zeros({1, 3, 4, 4}), Tensor::zeros({2, 1, 4, 4})), std::invalid_argument);
  EXPECT_THROW(up.set_knn_index(std::vector<int64_t>(10, 0)), std::invalid_argument);
  std::vector<int64_t> bad(16 * 16 * 4, 0);
  bad[7] = 16;  // guide has 4 x 4 = 16 texels
  EXPECT_THROW(up.set_knn_index(bad), std::invalid_argument);
  EXPECT_THROW(build_knn_index(8, 4), std::invalid_argument);
  EXPECT_THROW(build_knn_index(1, 4, 2), std::invalid_argument);
  UNet net(UNetConfig{3, 2, 2});
  EXPECT_THROW(net.forward(Tensor::zeros({1, 3, 24, 24})), std::invalid_argument);
  EncoderConfig e = small_encoder();
  e.channels.clear();
  EXPECT_THROW(Encoder{e}, std::invalid_argument);
  Encoder enc(small_encoder());
  EXPECT_THROW(enc.forward(Tensor::zeros({1, 4, 8, 8})), std::invalid_argument);
  EXPECT_THROW(enc.forward(Tensor::zeros({1, 5, 8, 8}), Tensor::zeros({1, 4})), std::invalid_argument);
}

// ---- blocks vs naive ------------------------------------------------------------------------------------

TEST(ModelUNetBlocks, DoubleConvEvalMatchesNaive) {
  Rng rng(11);
  DoubleConv dc(3, 4, 5);
  dc.init(rng);
  randomize_bn(dc.bn(0), rng);
  randomize_bn(dc.bn(1), rng);
  dc.set_training(false);
  Tensor x = randn({2, 3, 6, 7}, rng);
  Tensor y = dc.forward(x);
  ASSERT_EQ(y.shape(), Shape({2, 4, 6, 7}));
  EXPECT_LT(y.max_abs_diff(naive_double_conv(x, dc)), 1e-4f);
}

TEST(ModelUNetBlocks, UpConcatsSkipThenUpsampled) {
  Rng rng(12);
  Up up(8, 3);  // coarse 4 + skip 4 -> DoubleConv(8, 3, mid 4)
  up.conv.init(rng);
  randomize_bn(up.conv.bn(0), rng);
  randomize_bn(up.conv.bn(1), rng);
  up.set_training(false);
  Tensor coarse = randn({2, 4, 3, 4}, rng), skip = randn({2, 4, 6, 8}, rng);
  Tensor y = up.forward(coarse, skip);
  Tensor ref = naive_double_conv(naive_concat(skip, naive_up2(coarse)), up.conv);
  ASSERT_EQ(y.shape(), ref.shape());
  EXPECT_LT(y.max_abs_diff(ref), 1e-4f);
  // The swapped order [upsampled, skip] must give something else (the test can tell the two apart).
  Tensor swapped = naive_double_conv(naive_concat(naive_up2(coarse), skip), up.conv);
  EXPECT_GT(y.max_abs_diff(swapped), 1e-2f);
}

TEST(ModelUNetBlocks, UNetComposesItsBlocks) {
  Rng rng(13);
  UNet net(UNetConfig{3, 5, 2});
  net.init(rng);
  randomize_all_bn(net.buffers(), rng);
  net.set_training(false);
  Tensor x = randn({1, 3, 16, 16}, rng);
  Tensor y = net.forward(x);
  // Same graph by hand from the blocks: inc, 4 downs (maxpool + DoubleConv), 4 ups, 1×1 outc.
  auto pool = [](const Tensor& t) { return max_pool2d(t, 2, nullptr); };
  Tensor x1 = naive_double_conv(x, net.inc);
  Tensor x2 = naive_double_conv(pool(x1), net.down1.conv);
  Tensor x3 = naive_double_conv(pool(x2), net.down2.conv);
  Tensor x4 = naive_double_conv(pool(x3), net.down3.conv);
  Tensor x5 = naive_double_conv(pool(x4), net.down4.conv);
  Tensor h = naive_double_conv(naive_concat(x4, naive_up2(x5)), net.up1.conv);
  h = naive_double_conv(naive_concat(x3, naive_up2(h)), net.up2.conv);
  h = naive_double_conv(naive_concat(x2, naive_up2(h)), net.up3.conv);
  h = naive_double_conv(naive_concat(x1, naive_up2(h)), net.up4.conv);
  Tensor ref = naive_conv(h, net.outc.weight.value, net.outc.bias.value, 1, 0);
  ASSERT_EQ(y.shape(), Shape({1, 5, 16, 16}));
  EXPECT_LT(y.max_abs_diff(ref), 1e-4f);
}

// ---- knn ------------------------------------------------------------------------------------------------

TEST(ModelUNetKnn, BlendMatchesNaiveLoopAndGradients) {
  Rng rng(21);
  const int N = 2, C = 3, K = 4, g = 4, r = 8;
  Tensor guide = randn({N, C, g, g}, rng), weight = randn({N, K, r, r}, rng), res = randn({N, C, r, r}, rng);
  std::vector<int64_t> knn(size_t(r * r * K));
  for (auto& v : knn) v = int64_t(rng.next_u64() % uint64_t(g * g));
  Tensor y = knn_blend(guide, weight, res, knn);
  for (int n = 0; n < N; ++n)
    for (int c = 0; c < C; ++c)
      for (int t = 0; t < r * r; ++t) {
        double acc = res[(n * C + c) * r * r + t];
        for (int k = 0; k < K; ++k)
          acc += double(guide[(n * C + c) * g * g + knn[size_t(4 * t + k)]]) * weight[(n * K + k) * r * r + t];
        ASSERT_NEAR(y[(n * C + c) * r * r + t], acc, 1e-5) << "n " << n << " c " << c << " t " << t;
      }
  Tensor w = randn(y.shape(), rng);
  auto [gg, gw] = knn_blend_backward(w, guide, weight, knn);
  check_grad([&] { return knn_blend(guide, weight, res, knn); }, guide, gg, w, "blend d/d guide");
  check_grad([&] { return knn_blend(guide, weight, res, knn); }, weight, gw, w, "blend d/d weight");
  std::vector<int64_t> bad = knn;
  bad[3] = -1;
  EXPECT_THROW(knn_blend(guide, weight, res, bad), std::invalid_argument);
}

namespace {
// Brute force over all guides with distances in normalised uv (double), then checks that the builder's
// k neighbours are the k smallest distances, in ascending order, ties by ascending index.
void check_knn_brute_force(int gr, int r, int k, int texel_step) {
  std::vector<int64_t> knn = build_knn_index(gr, r, k);
  ASSERT_EQ(knn.size(), size_t(r) * r * k);
  const double s = 1.0 / (r - 1);
  auto guide_uv = [&](int i) { return double((int64_t(i) * r) / gr) * s; };  // nearest-downsampled linspace
  std::vector<std::pair<double, int64_t>> all(size_t(gr) * gr);
  for (int t = 0; t < r * r; t += texel_step) {
    const double u = (t % r) * s, v = (t / r) * s;
    for (int g = 0; g < gr * gr; ++g) {
      double du = u - guide_uv(g % gr), dv = v - guide_uv(g / gr);
      all[size_t(g)] = {du * du + dv * dv, g};
    }
    std::sort(all.begin(), all.end());
    for (int j = 0; j < k; ++j) {
      int64_t got = knn[size_t(t) * k + j];
      ASSERT_GE(got, 0);
      ASSERT_LT(got, gr * gr);
      double du = u - guide_uv(int(got % gr)), dv = v - guide_uv(int(got / gr));
      double d = du * du + dv * dv;
      ASSERT_NEAR(d, all[size_t(j)].first, 1e-12) << "texel " << t << " neighbour " << j << " of " << gr << "->" << r;
      if (j > 0) {
        int64_t prev = knn[size_t(t) * k + j - 1];
        double pu = u - guide_uv(int(prev % gr)), pv = v - guide_uv(int(prev / gr));
        double pd = pu * pu + pv * pv;
        EXPECT_TRUE(pd < d - 1e-12 || (std::fabs(pd - d) <= 1e-12 && prev < got))
            << "texel " << t << ": neighbours not sorted by (distance, index)";
      }
    }
  }
}
}  // namespace

TEST(ModelUNetKnn, BuilderFindsNearestGuidesBruteForce) {
  check_knn_brute_force(8, 64, 4, 1);
  check_knn_brute_force(5, 23, 4, 1);   // non-integer ratio
  check_knn_brute_force(3, 3, 9, 1);    // every guide
  check_knn_brute_force(32, 256, 4, 37);  // the paper grid, a spread subset of texels
}

TEST(ModelUNetKnn, PaperGridGuideSitsAtEightTexels) {
  auto knn = build_knn_index(32, 256, 4);
  // Texel (8h', 8w') coincides with guide (h', w'): its first neighbour is itself.
  for (int hp : {0, 5, 31})
    for (int wp : {0, 17, 31}) EXPECT_EQ(knn[size_t((8 * hp * 256 + 8 * wp) * 4)], hp * 32 + wp);
  // Last row/column extrapolate from the border guides at 248/255.
  EXPECT_EQ(knn[size_t((255 * 256 + 255) * 4)], 31 * 32 + 31);
  // Texel (0, 4) is equidistant from guides (0,0) and (0,1): the lower index comes first.
  EXPECT_EQ(knn[size_t(4 * 4) + 0], 0);
  EXPECT_EQ(knn[size_t(4 * 4) + 1], 1);
}

// ---- upsampler ------------------------------------------------------------------------------------------

TEST(ModelUNetUpsampler, ForwardIsBlendOfTheNetworkOutput) {
  Rng rng(31);
  Upsampler up(small_upsampler());
  up.init(rng);
  randomize_all_bn(up.buffers(), rng);
  up.set_training(false);
  Tensor guide = randn({2, 3, 4, 4}, rng), mask(Shape{2, 1, 4, 4});
  rng.fill_uniform(mask, 0.f, 1.f);
  Tensor y = up.forward(guide, mask);
  ASSERT_EQ(y.shape(), Shape({2, 3, 16, 16}));
  ASSERT_EQ(up.image_weight().shape(), Shape({2, 4, 16, 16}));
  // Recompute the steps independently: concat(guide, 2 mask - 1), resize, U-Net, blend.
  Tensor m = mask.clone();
  for (auto& v : m) v = 2 * v - 1;
  Tensor out = up.backbone.forward(resize_bilinear(naive_concat(guide, m), 16, 16, false));
  Tensor ref = Tensor::zeros(y.shape());
  const auto& knn = up.knn_index();
  for (int n = 0; n < 2; ++n)
    for (int c = 0; c < 3; ++c)
      for (int t = 0; t < 256; ++t) {
        double acc = out[(n * 7 + 4 + c) * 256 + t];  // residual channels 4..6, raw weights 0..3
        for (int k = 0; k < 4; ++k) acc += double(guide[(n * 3 + c) * 16 + knn[size_t(4 * t + k)]]) * out[(n * 7 + k) * 256 + t];
        ref[(n * 3 + c) * 256 + t] = float(acc);
      }
  EXPECT_LT(y.max_abs_diff(ref), 1e-4f);
}

TEST(ModelUNetUpsampler, GradientsMatchCentralDifferences) {
  Rng rng(32);
  Upsampler up(small_upsampler());
  up.init(rng);
  // Eval mode, random running statistics, BN outputs shifted up by 3: almost every ReLU is active, so
  // the net is close to linear in any one weight and a large step (0.1) is exact up to rare kinks while
  // staying far above float32 rounding of the loss. (Calibrated statistics at 2x2 make the net too
  // sensitive, and unshifted ReLUs put a kink inside every perturbation.)
  randomize_all_bn(up.buffers(), rng);
  shift_bn_bias(up.parameters(), up.buffers(), 3.f);
  up.set_training(false);
  Tensor guide = randn({1, 3, 4, 4}, rng), mask(Shape{1, 1, 4, 4});
  rng.fill_uniform(mask, 0.f, 1.f);
  Tensor w = randn({1, 3, 16, 16}, rng);
  up.zero_grad();
  up.forward(guide, mask);
  Tensor gmask;
  Tensor gguide = up.backward(w, &gmask);
  auto fwd = [&] { return up.forward(guide, mask); };
  check_grad_net(fwd, guide, gguide, w, "upsampler d/d guide", 0.1);
  // The guide reaches the output twice (blend, and the network input); the blend term dominates, so
  // check the network path on its own: hold the blended guide fixed and vary only the network's input.
  const Tensor guide_fixed = guide.clone();
  up.forward(guide, mask);  // weights at the unperturbed guide
  Tensor g_direct = knn_blend_backward(w, guide_fixed, up.image_weight().clone(), up.knn_index()).first;
  Tensor g_net = gguide.clone().add_(g_direct, -1.f);
  auto fwd_net = [&] {
    up.forward(guide, mask);
    return knn_blend(guide_fixed, up.image_weight(), up.image_reg(), up.knn_index());
  };
  check_grad_net(fwd_net, guide, g_net, w, "upsampler d/d guide through the U-Net", 0.1);
  check_grad_net(fwd, mask, gmask, w, "upsampler d/d mask", 0.1);
  auto ps = up.parameters();
  for (const char* name : {"backbone.inc.double_conv.0.weight", "backbone.down2.maxpool_conv.1.double_conv.4.weight",
                           "backbone.down4.maxpool_conv.1.double_conv.0.weight",
                           "backbone.up1.conv.double_conv.0.weight", "backbone.up4.conv.double_conv.3.weight",
                           "backbone.outc.conv.weight", "backbone.outc.conv.bias"}) {
    Parameter& p = param(ps, name);
    Tensor analytic = p.grad.clone();
    check_grad_net(fwd, p.value, analytic, w, name, 0.1);
  }
}

TEST(ModelUNetUpsampler, TrainModeGradientOfDoubleConv) {
  Rng rng(33);
  DoubleConv dc(2, 3);
  dc.init(rng);
  dc.set_training(true);
  Tensor x = randn({3, 2, 4, 4}, rng), w = randn({3, 3, 4, 4}, rng);
  BatchNorm2d& bn = dc.bn(1);
  dc.zero_grad();
  dc.forward(x);
  Tensor gx = dc.backward(w);
  Tensor gw0 = dc.conv(0).weight.grad.clone();
  // Batch statistics: the gradient couples all samples (forward recomputed on the perturbed batch).
  auto fwd = [&] { return dc.forward(x); };
  check_grad_net(fwd, x, gx, w, "DoubleConv(train) d/d x", 1e-3);
  check_grad_net(fwd, dc.conv(0).weight.value, gw0, w, "DoubleConv(train) d/d conv0", 1e-3);
  EXPECT_GT(bn.num_batches_tracked[0], 0.f) << "train mode updates the running statistics";
}

TEST(ModelUNetUpsampler, DeterministicAcrossThreadCounts) {
  auto run = [](int threads) {
    int keep = omp_get_max_threads();
    omp_set_num_threads(threads);
    Rng rng(34);
    UpsamplerConfig c = small_upsampler();
    c.base_channels = 4;
    c.resolution = 32;
    Upsampler up(c);
    up.init(rng);
    up.set_training(false);
    Tensor guide = randn({2, 3, 4, 4}, rng), mask = Tensor::full({2, 1, 4, 4}, 1.f);
    Tensor y = up.forward(guide, mask);
    Tensor g = up.backward(randn(y.shape(), rng));
    Tensor pg = up.parameters()[0].param->grad.clone();
    omp_set_num_threads(keep);
    return std::vector<Tensor>{y, g, pg};
  };
  auto a = run(1), b = run(2), c = run(2);
  for (size_t i = 0; i < a.size(); ++i) {
    EXPECT_EQ(a[i].max_abs_diff(b[i]), 0.f) << "output " << i << " differs between 1 and 2 threads";
    EXPECT_EQ(b[i].max_abs_diff(c[i]), 0.f) << "output " << i << " differs between runs";
  }
}

// ---- encoder --------------------------------------------------------------------------------------------

TEST(ModelUNetEncoder, ForwardShapesAndReparameterisation) {
  Rng rng(41);
  Encoder enc(small_encoder());
  enc.init(rng);
  enc.set_training(false);
  Tensor x = randn({2, 5, 8, 8}, rng), eps = randn({2, 3}, rng);
  EncoderOutput o = enc.forward(x, eps);
  ASSERT_EQ(o.w.shape(), Shape({2, 3}));
  for (int64_t i = 0; i < 6; ++i)
    EXPECT_NEAR(o.w[i], o.mu[i] + eps[i] * std::exp(0.5 * o.logvar[i]), 1e-5) << "w = mu + eps exp(logvar/2)";
  EncoderOutput m = enc.forward(x);
  EXPECT_EQ(m.w.max_abs_diff(m.mu), 0.f) << "no eps: w = mu";
  EXPECT_EQ(m.mu.max_abs_diff(o.mu), 0.f);
  // Bottleneck with in == out takes every second pixel on the shortcut: zero the residual branch (BN
  // weight 0, bias 0) and the block passes x[::2, ::2] through.
  BottleneckIRSE blk(3, 3, 1);
  blk.init(rng);
  blk.set_training(false);
  auto ps = blk.parameters();
  param(ps, "conv.4.weight").value.zero();
  Tensor xb = randn({1, 3, 5, 5}, rng);
  Tensor yb = blk.forward(xb);
  ASSERT_EQ(yb.shape(), Shape({1, 3, 3, 3}));
  for (int c = 0; c < 3; ++c)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) EXPECT_EQ(yb.at({0, c, i, j}), xb.at({0, c, 2 * i, 2 * j}));
}

TEST(ModelUNetEncoder, GradientsMatchCentralDifferences) {
  Rng rng(42);
  Encoder enc(small_encoder());
  enc.init(rng);
  Tensor x = randn({2, 5, 8, 8}, rng), eps = randn({2, 3}, rng);
  enc.set_training(true);  // calibrate the running statistics on this input, as for the upsampler
  for (int i = 0; i < 60; ++i) enc.forward(x, eps);
  shift_bn_bias(enc.parameters(), enc.buffers(), kShift);
  enc.set_training(false);
  // Loss = <a, w> + <b, mu> + <c, logvar>: fwd returns [w | mu | logvar] flattened.
  Tensor wts = randn({2, 9}, rng);
  Tensor a({2, 3}), b({2, 3}), c({2, 3});
  for (int n = 0; n < 2; ++n)
    for (int d = 0; d < 3; ++d) {
      a[n * 3 + d] = wts[n * 9 + d];
      b[n * 3 + d] = wts[n * 9 + 3 + d];
      c[n * 3 + d] = wts[n * 9 + 6 + d];
    }
  auto fwd = [&] {
    EncoderOutput o = enc.forward(x, eps);
    Tensor r({2, 9});
    for (int n = 0; n < 2; ++n)
      for (int d = 0; d < 3; ++d) {
        r[n * 9 + d] = o.w[n * 3 + d];
        r[n * 9 + 3 + d] = o.mu[n * 3 + d];
        r[n * 9 + 6 + d] = o.logvar[n * 3 + d];
      }
    return r;
  };
  enc.zero_grad();
  enc.forward(x, eps);
  Tensor gx = enc.backward(a, b, c);
  check_grad_net(fwd, x, gx, wts, "encoder d/d input", kEps);
  auto ps = enc.parameters();
  for (const char* name : {"encoder.embed.0.weight", "encoder.conv0.conv.2.weight", "encoder.conv0.conv.0.bias",
                           "encoder.conv0.conv.1.weight", "encoder.conv0.shortcut.0.weight",
                           "encoder.conv1.conv.3.weight", "encoder.conv1.conv.5.fc1.weight",
                           "encoder.fc.weight", "encoder.fc.bias"}) {
    Parameter& p = param(ps, name);
    Tensor analytic = p.grad.clone();
    check_grad_net(fwd, p.value, analytic, wts, name, std::string(name) == "encoder.fc.weight" ? 100 * kEps : kEps);
  }
}

TEST(ModelUNetEncoder, InputNormalisationKlAndWAvg) {
  Rng rng(43);
  Tensor res = randn({1, 2, 3, 3}, rng), mask = Tensor::full({1, 1, 3, 3}, 0.25f);
  Tensor mean = Tensor::from({1, 2, 1, 1}, {0.5f, -1.f}), sd = Tensor::from({2}, {2.f, 0.5f});
  Tensor x = encoder_input(res, mask, mean, sd);
  ASSERT_EQ(x.shape(), Shape({1, 3, 3, 3}));
  EXPECT_NEAR(x.at({0, 0, 1, 2}), (res.at({0, 0, 1, 2}) - 0.5f) / 2.f, 1e-6);
  EXPECT_NEAR(x.at({0, 1, 0, 0}), (res.at({0, 1, 0, 0}) + 1.f) / 0.5f, 1e-6);
  EXPECT_FLOAT_EQ(x.at({0, 2, 2, 2}), -0.5f);
  Tensor wx = randn(x.shape(), rng);
  check_grad([&] { return encoder_input(res, mask, mean, sd); }, res, encoder_input_backward(wx, sd), wx,
             "encoder_input d/d residual");
  EXPECT_THROW(encoder_input(res, mask, mean, Tensor::from({2}, {1.f, 0.f})), std::invalid_argument);

  Tensor mu = randn({2, 3}, rng), lv = randn({2, 3}, rng, 0.5f);
  KlDivergence kl = kl_divergence(mu, lv);
  double ref = 0;
  for (int i = 0; i < 6; ++i) ref += -0.5 * (1 + lv[i] - mu[i] * mu[i] - std::exp(double(lv[i])));
  EXPECT_NEAR(kl.value, ref / 2, 1e-6);
  Tensor one = Tensor::full({1}, 1.f);
  auto klv = [&] { return Tensor::full({1}, float(kl_divergence(mu, lv).value)); };
  check_grad(klv, mu, kl.grad_mu, one, "KL d/d mu", 1e-2, 1e-2);
  check_grad(klv, lv, kl.grad_logvar, one, "KL d/d logvar", 1e-2, 1e-2);

  Encoder enc(small_encoder());
  enc.update_w_avg(Tensor::from({2, 3}, {1, 2, 3, 3, 4, 5}), 0.9f);
  EXPECT_NEAR(enc.w_avg[0], 0.1 * 2.0, 1e-6);
  EXPECT_NEAR(enc.w_avg[2], 0.1 * 4.0, 1e-6);
}

TEST(ModelUNetEncoder, DeterministicAcrossThreadCounts) {
  auto run = [](int threads) {
    int keep = omp_get_max_threads();
    omp_set_num_threads(threads);
    Rng rng(44);
    Encoder enc(small_encoder());
    enc.init(rng);
    enc.set_training(true);
    Tensor x = randn({2, 5, 16, 16}, rng), eps = randn({2, 3}, rng);
    EncoderOutput o = enc.forward(x, eps);
    Tensor g = enc.backward(randn({2, 3}, rng));
    omp_set_num_threads(keep);
    return std::vector<Tensor>{o.w, g};
  };
  auto a = run(1), b = run(2);
  for (size_t i = 0; i < a.size(); ++i) EXPECT_EQ(a[i].max_abs_diff(b[i]), 0.f) << "output " << i;
}
