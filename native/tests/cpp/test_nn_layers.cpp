// nn layers: forward against per-sample naive references, backward (inputs and parameters) against central
// differences, batch-norm statistics, parameter names, losses.
#include <gtest/gtest.h>

#ifdef _OPENMP
#include <omp.h>
#endif

#include <cmath>
#include <cstring>
#include <stdexcept>
#include <thread>

#include "perm/nn/layers.h"
#include "perm/nn/loss.h"
#include "test_nn_util.h"

using namespace perm::nn;
using nn_test::check_grad;
using nn_test::naive_conv;
using nn_test::randn;

namespace {

// Per-sample modulated weights w''[o,i,:,:] = weight * gain * s[i] (* d[o] if demodulate).
Tensor modulated_weight(const Tensor& weight, const Tensor& styles, int n, float gain, bool demod) {
  int O = int(weight.dim(0)), I = int(weight.dim(1)), k = int(weight.dim(2));
  Tensor w({O, I, k, k});
  for (int o = 0; o < O; ++o) {
    double ss = 0;
    for (int i = 0; i < I; ++i)
      for (int t = 0; t < k * k; ++t) {
        double v = double(weight[(o * I + i) * k * k + t]) * gain * styles.at({n, i});
        w[(o * I + i) * k * k + t] = float(v);
        ss += v * v;
      }
    if (demod)
      for (int t = 0; t < I * k * k; ++t) w[o * I * k * k + t] *= float(1.0 / std::sqrt(ss + 1e-8));
  }
  return w;
}

Tensor sample(const Tensor& x, int n) {
  Shape s = x.shape();
  s[0] = 1;
  Tensor r(s);
  std::memcpy(r.data(), x.data() + n * r.numel(), sizeof(float) * r.numel());
  return r;
}

// Up-sampling modulated conv, the generic path of PERM_REFERENCE §4.1: zero-insert x2, pad 3 before / 2
// after, FIR with 4 * [1,3,3,1]x[1,3,3,1]/64 (true convolution), then a valid TRUE convolution with w''.
Tensor naive_up_conv(const Tensor& x1 /*[1,I,H,W]*/, const Tensor& w /*[O,I,3,3]*/) {
  int I = int(x1.dim(1)), H = int(x1.dim(2)), W = int(x1.dim(3)), O = int(w.dim(0));
  const double k1[4] = {1, 3, 3, 1};
  int Hf = 2 * H + 2, Wf = 2 * W + 2;
  std::vector<double> xf(size_t(I) * Hf * Wf, 0.0);
  for (int i = 0; i < I; ++i)
    for (int Y = 0; Y < Hf; ++Y)
      for (int X = 0; X < Wf; ++X) {
        double acc = 0;
        for (int a = 0; a < 4; ++a)
          for (int b = 0; b < 4; ++b) {
            int yp = Y + 3 - a - 3, xp = X + 3 - b - 3;  // padded index minus the 3 leading zeros
            if (yp < 0 || xp < 0 || yp >= 2 * H || xp >= 2 * W || yp % 2 || xp % 2) continue;
            acc += 4.0 * k1[a] * k1[b] / 64.0 * x1.at({0, i, yp / 2, xp / 2});
          }
        xf[(size_t(i) * Hf + Y) * Wf + X] = acc;
      }
  Tensor y({1, O, 2 * H, 2 * W});
  for (int o = 0; o < O; ++o)
    for (int Y = 0; Y < 2 * H; ++Y)
      for (int X = 0; X < 2 * W; ++X) {
        double acc = 0;
        for (int i = 0; i < I; ++i)
          for (int ky = 0; ky < 3; ++ky)
            for (int kx = 0; kx < 3; ++kx)
              acc += double(w.at({o, i, ky, kx})) * xf[(size_t(i) * Hf + Y + 2 - ky) * Wf + X + 2 - kx];
        y.at({0, o, Y, X}) = float(acc);
      }
  return y;
}

struct ModCase {
  int cin, cout, k, up;
  bool demod;
  float gain;
};

}  // namespace

TEST(NnModConv, ForwardMatchesPerSampleNaiveComputation) {
  Rng rng(21);
  for (ModCase c : {ModCase{5, 4, 3, 1, true, 1.f}, ModCase{5, 4, 3, 1, false, 1.f},
                    ModCase{6, 3, 1, 1, false, 1.f / std::sqrt(6.f)}, ModCase{4, 3, 3, 2, true, 1.f},
                    ModCase{3, 2, 3, 2, false, 0.7f}}) {
    ModulatedConv2d m(c.cin, c.cout, c.k, c.demod, c.up, c.gain);
    m.init(rng);
    Tensor x = randn({2, c.cin, 5, 4}, rng), s = randn({2, c.cin}, rng);
    Tensor y = m.forward(x, s);
    std::string tag = "k" + std::to_string(c.k) + " up" + std::to_string(c.up) + (c.demod ? " demod" : "");
    ASSERT_EQ(y.shape(), (Shape{2, c.cout, 5 * c.up, 4 * c.up})) << tag;
    for (int n = 0; n < 2; ++n) {
      Tensor w = modulated_weight(m.weight.value, s, n, c.gain, c.demod);
      Tensor ref = c.up == 1 ? naive_conv(sample(x, n), w, Tensor(), 1, c.k / 2) : naive_up_conv(sample(x, n), w);
      EXPECT_LT(sample(y, n).max_abs_diff(ref), 2e-4f) << tag << " sample " << n;
    }
  }
}

TEST(NnModConv, UpPathEqualsTransposedConvThenFir) {
  // The fast path spelled out with the public ops: conv_transpose2d stride 2, upfirdn2d pad 1 gain 4.
  Rng rng(22);
  ModulatedConv2d m(3, 2, 3, false, 2);
  m.init(rng);
  Tensor x = randn({1, 3, 4, 4}, rng), s = Tensor::full({1, 3}, 1.f);
  Tensor t = conv_transpose2d(x, m.weight.value, 2);
  EXPECT_EQ(t.shape(), (Shape{1, 2, 9, 9}));
  Tensor ref = upfirdn2d(t, fir_filter_1331(), 1, 1, {1, 1, 1, 1}, 4.f);
  EXPECT_LT(m.forward(x, s).max_abs_diff(ref), 1e-5f);
}

TEST(NnModConv, BackwardMatchesCentralDifferences) {
  Rng rng(23);
  for (ModCase c : {ModCase{4, 3, 3, 1, true, 1.f}, ModCase{4, 3, 1, 1, false, 0.5f},
                    ModCase{3, 2, 3, 2, true, 1.f}, ModCase{3, 2, 3, 2, false, 1.f}}) {
    ModulatedConv2d m(c.cin, c.cout, c.k, c.demod, c.up, c.gain);
    m.init(rng);
    m.weight.value.mul_(0.5f);
    Tensor x = randn({2, c.cin, 4, 3}, rng), s = randn({2, c.cin}, rng);
    Tensor y = m.forward(x, s);
    Tensor gy = randn(y.shape(), rng);
    auto [gx, gs] = m.backward(gy);
    Tensor gw = m.weight.grad.clone();
    auto f = [&] { return m.forward(x, s); };
    std::string tag = "modconv k" + std::to_string(c.k) + " up" + std::to_string(c.up) + (c.demod ? " demod" : "");
    check_grad(f, x, gx, gy, tag + " d/dx");
    check_grad(f, s, gs, gy, tag + " d/dstyles");
    check_grad(f, m.weight.value, gw, gy, tag + " d/dweight");
  }
}

TEST(NnModConv, RejectsBadConfigurationAndShapes) {
  EXPECT_THROW(ModulatedConv2d(3, 2, 1, true, 2), std::invalid_argument);
  EXPECT_THROW(ModulatedConv2d(3, 2, 2, true, 1), std::invalid_argument);
  ModulatedConv2d m(3, 2, 3);
  EXPECT_THROW(m.forward(Tensor::zeros({2, 3, 4, 4}), Tensor::zeros({1, 3})), std::invalid_argument);
  EXPECT_THROW(m.forward(Tensor::zeros({2, 4, 4, 4}), Tensor::zeros({2, 4})), std::invalid_argument);
}

TEST(NnFullyConnected, EqualisedLearningRateForwardAndGradients) {
  Rng rng(24);
  FullyConnected fc(6, 4, Act::LReLU, 0.01f, 0.5f);
  fc.init(rng);
  rng.fill_normal(fc.bias.value);
  Tensor x = randn({3, 6}, rng);
  Tensor y = fc.forward(x);
  for (int n = 0; n < 3; ++n)
    for (int o = 0; o < 4; ++o) {
      double a = fc.bias.value[o] * 0.01;
      for (int i = 0; i < 6; ++i) a += double(fc.weight.value.at({o, i})) * 0.01 / std::sqrt(6.0) * x.at({n, i});
      double ref = (a > 0 ? a : 0.2 * a) * std::sqrt(2.0);
      EXPECT_NEAR(y.at({n, o}), ref, 1e-5);
    }
  // weight ~ N(0,1)/lr_mul
  FullyConnected big(256, 64, Act::Linear, 0.01f);
  big.init(rng);
  double ss = 0;
  for (float v : big.weight.value) ss += double(v) * v;
  EXPECT_NEAR(std::sqrt(ss / big.weight.value.numel()), 100.0, 3.0);

  Tensor gy = randn(y.shape(), rng);
  fc.zero_grad();
  Tensor gx = fc.backward(gy);
  auto f = [&] { return fc.forward(x); };
  check_grad(f, x, gx, gy, "fc d/dx", 1e-3);
  Tensor gw = fc.weight.grad.clone(), gb = fc.bias.grad.clone();
  check_grad(f, fc.weight.value, gw, gy, "fc d/dweight", 0.5);   // weights are O(100): step relative
  check_grad(f, fc.bias.value, gb, gy, "fc d/dbias", 0.5);
  EXPECT_THROW(fc.forward(Tensor::zeros({3, 5})), std::invalid_argument);
}

TEST(NnConv2dModule, WeightGainBiasAndGradients) {
  Rng rng(25);
  Conv2d conv(3, 4, 3, 2, 1, true, 0.5f);
  conv.init_kaiming_uniform(rng);
  float bound = 1.f / std::sqrt(27.f);
  for (float v : conv.weight.value) EXPECT_LE(std::fabs(v), bound);
  Tensor x = randn({2, 3, 6, 5}, rng);
  Tensor y = conv.forward(x);
  Tensor w = conv.weight.value.clone();
  w.mul_(0.5f);
  EXPECT_LT(y.max_abs_diff(naive_conv(x, w, conv.bias.value, 2, 1)), 1e-5f);
  Tensor gy = randn(y.shape(), rng);
  Tensor gx = conv.backward(gy);
  auto f = [&] { return conv.forward(x); };
  Tensor gw = conv.weight.grad.clone(), gb = conv.bias.grad.clone();
  check_grad(f, x, gx, gy, "Conv2d d/dx");
  check_grad(f, conv.weight.value, gw, gy, "Conv2d d/dweight");
  check_grad(f, conv.bias.value, gb, gy, "Conv2d d/dbias");
}

TEST(NnLayers, NoiseBiasActPReLUGradients) {
  Rng rng(26);
  NoiseConst noise(3, 4);
  noise.init(rng);
  noise.noise_strength.value[0] = 0.3f;
  BiasAct ba(2, Act::LReLU, -1.f, 0.5f);
  rng.fill_normal(ba.bias.value);
  PReLU pr(2);
  rng.fill_normal(pr.weight.value, 0.2f, 0.1f);
  Tensor x = randn({2, 2, 3, 4}, rng);
  Tensor y = noise.forward(x);
  EXPECT_NEAR(y.at({1, 1, 2, 3}), x.at({1, 1, 2, 3}) + 0.3f * noise.noise_const.at({2, 3}), 1e-6);
  Tensor gy = randn(x.shape(), rng);
  noise.backward(gy);
  Tensor gn = noise.noise_strength.grad.clone();
  check_grad([&] { return noise.forward(x); }, noise.noise_strength.value, gn, gy, "noise_strength");

  Tensor yb = ba.forward(x);
  float pre = x.at({0, 1, 1, 1}) + ba.bias.value[1] * 0.5f;
  EXPECT_NEAR(yb.at({0, 1, 1, 1}), (pre > 0 ? pre : 0.2f * pre) * std::sqrt(2.f), 1e-5);
  Tensor gxb = ba.backward(gy), gbb = ba.bias.grad.clone();
  check_grad([&] { return ba.forward(x); }, x, gxb, gy, "bias_act d/dx", 1e-3);
  check_grad([&] { return ba.forward(x); }, ba.bias.value, gbb, gy, "bias_act d/dbias", 1e-3);

  Tensor yp = pr.forward(x);
  Tensor gxp = pr.backward(gy), gpw = pr.weight.grad.clone();
  check_grad([&] { return pr.forward(x); }, x, gxp, gy, "prelu d/dx", 1e-3);
  check_grad([&] { return pr.forward(x); }, pr.weight.value, gpw, gy, "prelu d/dweight", 1e-3);
  (void)yp;
}

TEST(NnLayers, ActivationsValuesAndGradients) {
  Rng rng(27);
  Tensor x = randn({64}, rng, 3.f);
  x[0] = 25.f;  // softplus threshold branch
  x[1] = -30.f;
  for (Act a : {Act::ReLU, Act::LReLU, Act::Sigmoid, Act::Softplus, Act::Linear}) {
    Activation m(a);
    Tensor y = m.forward(x);
    Tensor gy = randn(y.shape(), rng);
    Tensor gx = m.backward(gy);
    check_grad([&] { return m.forward(x); }, x, gx, gy, "activation", 1e-3);
  }
  Tensor sp = activate(x, Act::Softplus, 1.f);
  EXPECT_FLOAT_EQ(sp[0], 25.f);
  EXPECT_NEAR(sp[2], std::log1p(std::exp(x[2])), 1e-5);
  // The vectorised softplus against a double reference over a wide range, in chunks spread over threads.
  Tensor wide = randn({200003}, rng, 12.f);
  wide[5] = 0.f, wide[6] = -88.f, wide[7] = 88.f, wide[8] = 1e-8f;
  Tensor spw = activate(wide, Act::Softplus, 2.f);
  double worst = 0;
  for (int64_t i = 0; i < wide.numel(); ++i) {
    const double v = wide[i], ref = 2 * (std::max(v, 0.0) + std::log1p(std::exp(-std::abs(v))));
    worst = std::max(worst, std::abs(spw[i] - ref) / std::max(std::abs(ref), 1e-30));
  }
  EXPECT_LT(worst, 4e-7) << "softplus relative error";
  Tensor sg = activate(Tensor::from({2}, {0.f, -100.f}), Act::Sigmoid, 1.f);
  EXPECT_FLOAT_EQ(sg[0], 0.5f);
  EXPECT_GE(sg[1], 0.f);
  EXPECT_FLOAT_EQ(default_gain(Act::LReLU), std::sqrt(2.f));
  EXPECT_THROW(parse_act("swish"), std::invalid_argument);
}

TEST(NnBatchNorm, TrainUsesBatchStatsAndUpdatesRunningStats) {
  Rng rng(28);
  BatchNorm2d bn(3);
  rng.fill_normal(bn.weight.value, 1.f, 0.2f);
  rng.fill_normal(bn.bias.value);
  Tensor x = randn({2, 3, 3, 4}, rng, 2.f);
  for (float& v : x) v += 1.5f;
  Tensor y = bn.forward(x);
  for (int c = 0; c < 3; ++c) {
    double s = 0, s2 = 0;
    for (int n = 0; n < 2; ++n)
      for (int i = 0; i < 12; ++i) s += x[(n * 3 + c) * 12 + i];
    double mu = s / 24;
    for (int n = 0; n < 2; ++n)
      for (int i = 0; i < 12; ++i) s2 += std::pow(x[(n * 3 + c) * 12 + i] - mu, 2);
    double var = s2 / 24;
    double ref = (x.at({1, c, 2, 3}) - mu) / std::sqrt(var + 1e-5) * bn.weight.value[c] + bn.bias.value[c];
    EXPECT_NEAR(y.at({1, c, 2, 3}), ref, 1e-4);
    EXPECT_NEAR(bn.running_mean[c], 0.1 * mu, 1e-5);
    EXPECT_NEAR(bn.running_var[c], 0.9 + 0.1 * s2 / 23, 1e-5) << "running_var uses the unbiased variance";
  }
  EXPECT_EQ(bn.num_batches_tracked[0], 1.f);
  Tensor gy = randn(y.shape(), rng);
  Tensor gx = bn.backward(gy);
  Tensor gw = bn.weight.grad.clone(), gb = bn.bias.grad.clone();
  auto f = [&] {
    BatchNorm2d b2 = bn;
    return b2.forward(x);
  };
  check_grad(f, x, gx, gy, "batchnorm train d/dx", 1e-2, 3e-2);
  check_grad(f, bn.weight.value, gw, gy, "batchnorm d/dweight");
  check_grad(f, bn.bias.value, gb, gy, "batchnorm d/dbias");
  EXPECT_THROW(BatchNorm2d(2).forward(Tensor::zeros({1, 2, 1, 1})), std::invalid_argument);
}

TEST(NnBatchNorm, EvalUsesRunningStats) {
  Rng rng(29);
  BatchNorm2d bn(2);
  bn.set_training(false);
  bn.running_mean[0] = 0.5f, bn.running_mean[1] = -1.f;
  bn.running_var[0] = 4.f, bn.running_var[1] = 0.25f;
  bn.weight.value[1] = 2.f;
  bn.bias.value[1] = 0.1f;
  Tensor x = randn({1, 2, 2, 2}, rng);
  Tensor y = bn.forward(x);
  EXPECT_NEAR(y.at({0, 0, 1, 1}), (x.at({0, 0, 1, 1}) - 0.5f) / std::sqrt(4.f + 1e-5f), 1e-5);
  EXPECT_NEAR(y.at({0, 1, 0, 1}), (x.at({0, 1, 0, 1}) + 1.f) / std::sqrt(0.25f + 1e-5f) * 2.f + 0.1f, 1e-5);
  EXPECT_EQ(bn.num_batches_tracked[0], 0.f);
  Tensor gy = randn(y.shape(), rng);
  check_grad([&] { return bn.forward(x); }, x, bn.backward(gy), gy, "batchnorm eval d/dx");
}

TEST(NnLayers, SqueezeExcitationAndPoolModules) {
  // A seed whose pre-ReLU values all sit well away from the kink, so central differences of 1e-3 stay on one
  // side of it with every kernel set's rounding (seed 30 had one at 6e-5).
  Rng rng(31);
  SqueezeExcitation se(8, 4);
  se.init_kaiming_uniform(rng);
  Tensor x = randn({2, 8, 3, 3}, rng);
  Tensor y = se.forward(x);
  Tensor gy = randn(y.shape(), rng);
  Tensor gx = se.backward(gy);
  Tensor g1 = se.fc1.weight.grad.clone(), g2 = se.fc2.weight.grad.clone();
  auto f = [&] { return se.forward(x); };
  check_grad(f, x, gx, gy, "SE d/dx", 1e-3);
  check_grad(f, se.fc1.weight.value, g1, gy, "SE d/dfc1", 1e-3);
  check_grad(f, se.fc2.weight.value, g2, gy, "SE d/dfc2", 1e-3);
  auto names = se.parameters("res.se.");
  ASSERT_EQ(names.size(), 2u);
  EXPECT_EQ(names[0].name, "res.se.fc1.weight");
  EXPECT_EQ(se.fc1.weight.value.shape(), (Shape{2, 8, 1, 1}));

  AvgPool2d ap = AvgPool2d::kernel(3);
  Tensor p = ap.forward(x);
  EXPECT_EQ(p.shape(), (Shape{2, 8, 1, 1}));
  Tensor gp = randn(p.shape(), rng);
  check_grad([&] { return ap.forward(x); }, x, ap.backward(gp), gp, "avgpool module");
}

TEST(NnModule, SequentialNamesAndBackwardChain) {
  Rng rng(31);
  Sequential net;
  net.emplace<Conv2d>("0", 2, 3, 3, 1, 1, false).init_kaiming_uniform(rng);
  net.emplace<BatchNorm2d>("1", 3);
  net.emplace<Activation>("2", Act::ReLU, 1.f);
  net.emplace<MaxPool2d>("3", 2);
  net.emplace<Flatten>("4");
  auto params = net.parameters("inc.double_conv.");
  ASSERT_EQ(params.size(), 3u);
  EXPECT_EQ(params[0].name, "inc.double_conv.0.weight");
  EXPECT_EQ(params[1].name, "inc.double_conv.1.weight");
  EXPECT_EQ(params[2].name, "inc.double_conv.1.bias");
  auto bufs = net.buffers();
  ASSERT_EQ(bufs.size(), 3u);
  EXPECT_EQ(bufs[1].name, "1.running_var");
  net.set_training(false);
  Tensor x = randn({2, 2, 4, 4}, rng);
  Tensor y = net.forward(x);
  EXPECT_EQ(y.shape(), (Shape{2, 12}));
  Tensor gy = randn(y.shape(), rng);
  net.zero_grad();
  Tensor gx = net.backward(gy);
  Tensor gw = params[0].param->grad.clone();
  auto f = [&] { return net.forward(x); };
  check_grad(f, x, gx, gy, "sequential d/dx", 1e-3);
  check_grad(f, params[0].param->value, gw, gy, "sequential d/dconv.weight", 1e-3);
}

TEST(NnLayers, ResizeAndStyleGanModules) {
  Rng rng(32);
  Tensor x = randn({2, 3, 4, 4}, rng);
  ResizeBilinear rb(7, 5, false);
  Upsample2d us;
  MinibatchStd mb(2);
  Normalize2ndMoment nm;
  Tensor gy;
  gy = randn({2, 3, 7, 5}, rng);
  rb.forward(x);
  check_grad([&] { return rb.forward(x); }, x, rb.backward(gy), gy, "ResizeBilinear module");
  gy = randn({2, 3, 8, 8}, rng);
  us.forward(x);
  check_grad([&] { return us.forward(x); }, x, us.backward(gy), gy, "Upsample2d module");
  gy = randn({2, 4, 4, 4}, rng);
  mb.forward(x);
  check_grad([&] { return mb.forward(x); }, x, mb.backward(gy), gy, "MinibatchStd module", 1e-3);
  Tensor z = randn({2, 8}, rng);
  gy = randn({2, 8}, rng);
  nm.forward(z);
  check_grad([&] { return nm.forward(z); }, z, nm.backward(gy), gy, "Normalize2ndMoment module", 1e-3);
  Reshape r({-1, 3, 16});
  EXPECT_EQ(r.forward(x).shape(), (Shape{2, 3, 16}));
  EXPECT_EQ(r.backward(r.forward(x)).shape(), x.shape());
}

// ---- losses --------------------------------------------------------------------------------------------
TEST(NnLoss, ValuesAndGradients) {
  Rng rng(33);
  Tensor p = randn({3, 5}, rng), t = randn({3, 5}, rng);
  Loss l1 = l1_loss(p, t), l2 = mse_loss(p, t);
  double r1 = 0, r2 = 0;
  for (int i = 0; i < 15; ++i) r1 += std::fabs(p[i] - t[i]), r2 += std::pow(p[i] - t[i], 2);
  EXPECT_NEAR(l1.value, r1 / 15, 1e-6);
  EXPECT_NEAR(l2.value, r2 / 15, 1e-6);
  Tensor one = Tensor::full({1}, 1.f);
  auto scalar = [](double v) { return Tensor::full({1}, float(v)); };
  check_grad([&] { return scalar(l1_loss(p, t).value); }, p, l1.grad, one, "l1 grad", 1e-3);
  check_grad([&] { return scalar(mse_loss(p, t).value); }, p, l2.grad, one, "mse grad", 1e-3);
  Tensor logits = randn({8}, rng, 3.f);
  logits[0] = 30.f;
  for (float sign : {1.f, -1.f}) {
    Loss g = softplus_loss(logits, sign);
    double ref = 0;
    for (int i = 0; i < 8; ++i) {
      double z = sign * logits[i];
      ref += z > 20 ? z : std::log1p(std::exp(z));
    }
    EXPECT_NEAR(g.value, ref / 8, 1e-6);
    check_grad([&] { return scalar(softplus_loss(logits, sign).value); }, logits, g.grad, one, "softplus loss", 1e-3);
  }
  EXPECT_THROW(l1_loss(p, Tensor::zeros({5, 3})), std::invalid_argument);
}

// ---- grad mode and lazy gradients --------------------------------------------------------------------------

namespace {
bool same_bits(const Tensor& a, const Tensor& b) {
  return a.same_shape(b) && std::memcmp(a.data(), b.data(), sizeof(float) * size_t(a.numel())) == 0;
}
}  // namespace

TEST(NnGradMode, ParametersHaveNoGradientStorageUntilFirstUse) {
  Rng rng(3);
  FullyConnected fc(5, 4, Act::LReLU);
  fc.init(rng);
  EXPECT_FALSE(fc.weight.has_grad());
  EXPECT_TRUE(fc.weight.grad.empty());
  Tensor x = randn({3, 5}, rng);
  fc.forward(x);
  EXPECT_TRUE(fc.weight.grad.empty()) << "a forward allocated gradient storage";
  fc.backward(randn({3, 4}, rng));
  ASSERT_TRUE(fc.weight.has_grad());
  ASSERT_TRUE(fc.bias.has_grad());
  EXPECT_GT(std::fabs(fc.weight.grad.sum()), 0.0);
  fc.weight.free_grad();
  EXPECT_FALSE(fc.weight.has_grad());
  fc.zero_grad();  // allocates zeros
  ASSERT_TRUE(fc.weight.has_grad());
  EXPECT_EQ(fc.weight.grad.sum(), 0.0);
  Parameter scalar(Shape{});  // a 0-d parameter (noise_strength) has 1 element, its grad too once used
  EXPECT_FALSE(scalar.has_grad());
  EXPECT_EQ(scalar.grad_buffer().numel(), 1);
}

// Inference folds the modulation x * s into the conv's columns (no image-sized copy) for up = 1, k > 1: the
// same bits as the training path, per sample, with and without demodulation, on odd and tiny images.
TEST(NnGradMode, ModulatedConvInferenceFoldsTheStylesWithTheSameBits) {
  struct Case { int cin, cout, k; bool demod; int h, w; float gain; };
  const Case cases[] = {{4, 5, 3, true, 6, 7, 0.5f}, {4, 5, 3, false, 6, 7, 1.f}, {3, 2, 3, true, 1, 1, 1.f},
                        {6, 3, 5, true, 4, 9, 0.25f}, {4, 5, 1, false, 5, 5, 0.5f}};
  for (const Case& c : cases) {
    Rng rng(uint64_t(40 + c.k * 7 + c.h));
    ModulatedConv2d mod(c.cin, c.cout, c.k, c.demod, 1, c.gain);
    mod.init(rng);
    const Tensor x = randn({2, c.cin, c.h, c.w}, rng), s = randn({2, c.cin}, rng);
    const Tensor with_grad = mod.forward(x, s).clone();
    Tensor without;
    {
      NoGrad inference;
      without = mod.forward(x, s);
    }
    EXPECT_TRUE(same_bits(with_grad, without)) << "k " << c.k << " demod " << c.demod << " " << c.h << "x" << c.w;
    // And it is the modulated conv: sample 1 with sample 0's styles differs (the styles are used per sample).
    Tensor s_same = s.clone();
    for (int i = 0; i < c.cin; ++i) s_same.data()[c.cin + i] = s[i];
    Tensor swapped;
    {
      NoGrad inference;
      swapped = mod.forward(x, s_same);
    }
    const int64_t half = without.numel() / 2;
    double diff = 0;
    for (int64_t i = half; i < without.numel(); ++i) diff += std::fabs(double(without[i]) - swapped[i]);
    EXPECT_GT(diff, 0.0) << "sample 1 ignored its own styles";
    for (int64_t i = 0; i < half; ++i) ASSERT_EQ(without[i], swapped[i]) << "sample 0 changed with sample 1's styles";
  }
}

TEST(NnGradMode, NoGradGivesTheSameBitsKeepsNothingAndBackwardThrows) {
  Rng rng(11);
  Conv2d conv(3, 4, 3, 1, -1, true, 0.5f);
  conv.init_normal(rng);
  ModulatedConv2d mod(4, 5, 3, true, 2);
  mod.init(rng);
  BatchNorm2d bn(5);
  bn.set_training(false);
  SqueezeExcitation se(5, 2);
  se.init_kaiming_uniform(rng);
  MaxPool2d pool(2);
  BiasAct act(5, Act::LReLU);
  const Tensor x = randn({2, 3, 6, 6}, rng), s = randn({2, 4}, rng);
  auto run = [&] {
    Tensor h = conv.forward(x);
    h = mod.forward(h, s);
    h = act.forward(bn.forward(h));
    return pool.forward(se.forward(h));
  };
  EXPECT_TRUE(grad_enabled());
  const Tensor with_grad = run();
  Tensor without;
  {
    NoGrad inference;
    EXPECT_FALSE(grad_enabled());
    without = run();
  }
  EXPECT_TRUE(grad_enabled()) << "NoGrad did not restore grad mode";
  EXPECT_TRUE(same_bits(with_grad, without));
  const Tensor gy = randn(without.shape(), rng);
  // The NoGrad forward dropped what the first forward kept: every backward refuses.
  EXPECT_THROW(se.backward(gy.reshape({2, 5, 12, 12})), std::logic_error);
  EXPECT_THROW(act.backward(randn({2, 5, 12, 12}, rng)), std::logic_error);
  EXPECT_THROW(bn.backward(randn({2, 5, 12, 12}, rng)), std::logic_error);
  EXPECT_THROW(mod.backward(randn({2, 5, 12, 12}, rng)), std::logic_error);
  EXPECT_THROW(conv.backward(randn({2, 4, 6, 6}, rng)), std::logic_error);
  EXPECT_FALSE(conv.weight.has_grad());
  // Back in grad mode the same chain differentiates as before.
  run();
  Tensor g = se.backward(pool.backward(gy));
  g = mod.backward(bn.backward(act.backward(g))).first;
  EXPECT_TRUE(conv.backward(g).same_shape(x));
  EXPECT_TRUE(conv.weight.has_grad() && mod.weight.has_grad() && bn.weight.has_grad());
}

TEST(NnGradMode, GradModeIsPerThread) {
  NoGrad inference;
  bool mode[2] = {true, false};  // per OpenMP thread number
  int team = 1;
#pragma omp parallel num_threads(2)
  {
#ifdef _OPENMP
    const int t = omp_get_thread_num();
#pragma omp master
    team = omp_get_num_threads();
#else
    const int t = 0;
#endif
    mode[t] = grad_enabled();
  }
  EXPECT_FALSE(mode[0]) << "the calling thread is in NoGrad";
  if (team > 1) {
    EXPECT_TRUE(mode[1]) << "an OpenMP worker took the caller's grad mode (module.h: it has its own)";
  }
  bool fresh = false;
  std::thread t([&] { fresh = grad_enabled(); });
  t.join();
  EXPECT_TRUE(fresh) << "a new thread starts in grad mode";
}

TEST(NnGradMode, NoParamGradsGivesTheSameInputGradientsAndTouchesNoParameter) {
  Rng rng(13);
  Conv2d conv(3, 4, 3, 1, -1, true, 0.5f);
  conv.init_normal(rng);
  ModulatedConv2d mod(4, 5, 3, true, 2);
  mod.init(rng);
  BatchNorm2d bn(5);
  BiasAct act(5, Act::LReLU);
  NoiseConst noise(12, 12);
  noise.init(rng);
  noise.noise_strength.value[0] = 0.3f;
  PReLU prelu(5);
  FullyConnected fc(5 * 12 * 12, 3, Act::LReLU);
  fc.init(rng);
  const Tensor x = randn({2, 3, 6, 6}, rng), s = randn({2, 4}, rng), gy = randn({2, 3}, rng);
  auto run = [&] {  // forward then backward: {gx, gstyles}
    Tensor h = mod.forward(conv.forward(x), s);
    h = prelu.forward(act.forward(noise.forward(bn.forward(h))));
    fc.forward(h.reshape({2, -1}));
    Tensor g = prelu.backward(fc.backward(gy).reshape({2, 5, 12, 12}));
    auto [gh, gs] = mod.backward(bn.backward(noise.backward(act.backward(g))));
    return std::make_pair(conv.backward(gh), gs);
  };
  std::pair<Tensor, Tensor> without;
  {
    NoParamGrads latents_only;
    without = run();
  }
  EXPECT_TRUE(param_grads_enabled());
  for (Parameter* p : {&conv.weight, &conv.bias, &mod.weight, &bn.weight, &bn.bias, &act.bias,
                       &noise.noise_strength, &prelu.weight, &fc.weight, &fc.bias})
    EXPECT_FALSE(p->has_grad()) << "NoParamGrads allocated a gradient";
  const auto with = run();
  EXPECT_TRUE(same_bits(with.first, without.first));
  EXPECT_TRUE(same_bits(with.second, without.second));
  EXPECT_TRUE(conv.weight.has_grad() && mod.weight.has_grad() && fc.weight.has_grad() && noise.noise_strength.has_grad());
}
