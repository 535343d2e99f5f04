// nn optimisers and EMA against hand-computed updates; initialiser determinism.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <stdexcept>

#include "perm/nn/init.h"
#include "perm/nn/layers.h"
#include "perm/nn/optim.h"

using namespace perm::nn;

TEST(NnAdam, TwoStepsMatchHandComputedUpdates) {
  Parameter p({2});
  p.value[0] = 1.f, p.value[1] = -2.f;
  AdamOptions o;
  o.lr = 0.1f, o.beta1 = 0.9f, o.beta2 = 0.99f, o.eps = 1e-8f, o.weight_decay = 0.f;
  Adam adam({&p}, o);
  const double g1[2] = {0.5, -1.0}, g2[2] = {0.2, 3.0};
  double w[2] = {1, -2}, m[2] = {0, 0}, v[2] = {0, 0};
  for (int t = 1; t <= 2; ++t) {
    const double* g = t == 1 ? g1 : g2;
    p.grad[0] = float(g[0]), p.grad[1] = float(g[1]);
    adam.step();
    for (int i = 0; i < 2; ++i) {
      m[i] = 0.9 * m[i] + 0.1 * g[i];
      v[i] = 0.99 * v[i] + 0.01 * g[i] * g[i];
      double mh = m[i] / (1 - std::pow(0.9, t)), vh = v[i] / (1 - std::pow(0.99, t));
      w[i] -= 0.1 * mh / (std::sqrt(vh) + 1e-8);
      EXPECT_NEAR(p.value[i], w[i], 1e-6) << "step " << t << " element " << i;
    }
  }
  EXPECT_EQ(adam.steps(), 2);
}

TEST(NnAdam, WeightDecayCoupledAndDecoupled) {
  for (bool decoupled : {false, true}) {
    Parameter p({1});
    p.value[0] = 2.f;
    p.grad_buffer()[0] = 0.5f;  // no gradient storage until first use
    AdamOptions o;
    o.lr = 0.01f, o.beta1 = 0.f, o.beta2 = 0.99f, o.weight_decay = 0.1f, o.decoupled = decoupled;
    Adam adam({&p}, o);
    adam.step();
    double w = 2.0, g = 0.5;
    if (decoupled) {
      w *= 1 - 0.01 * 0.1;  // AdamW: decay the weight, Adam update on the raw gradient
    } else {
      g += 0.1 * 2.0;       // Adam: L2 term added to the gradient
    }
    double mh = g, vh = (0.01 * g * g) / (1 - 0.99);
    w -= 0.01 * mh / (std::sqrt(vh) + 1e-8);
    EXPECT_NEAR(p.value[0], w, 1e-6) << (decoupled ? "AdamW" : "Adam");
  }
  Parameter q({1});
  AdamOptions bad;
  bad.beta1 = 1.f;
  EXPECT_THROW(Adam({&q}, bad), std::invalid_argument);
}

TEST(NnEma, HalfLifeRampupAndBuffers) {
  FullyConnected src(3, 2), ema(3, 2);
  Rng rng(5);
  src.init(rng);
  ema.init(rng);
  Ema e(ema.parameters(), src.parameters());
  Tensor before = ema.weight.value.clone();
  // half-life 10 kimg, batch 32, no ramp-up: beta = 0.5^(32/10000)
  double beta = e.update(64, 32, 10.0);
  EXPECT_NEAR(beta, std::pow(0.5, 32.0 / 10000.0), 1e-12);
  for (int i = 0; i < 6; ++i)
    EXPECT_NEAR(ema.weight.value[i], src.weight.value[i] + (before[i] - src.weight.value[i]) * float(beta), 1e-5);
  // ramp-up 0.05 at 1000 images: ema_nimg = min(10000, 50) -> beta = 0.5^(32/50)
  EXPECT_NEAR(e.update(1000, 32, 10.0, 0.05), std::pow(0.5, 32.0 / 50.0), 1e-12);
  e.copy_from_source();
  EXPECT_EQ(ema.weight.value.max_abs_diff(src.weight.value), 0.f);
  FullyConnected other(4, 2);
  EXPECT_THROW(Ema(other.parameters(), src.parameters()), std::invalid_argument);
  BatchNorm2d bs(2), be(2);
  bs.running_mean[1] = 3.f;
  Ema eb({}, {}, be.buffers(), bs.buffers());
  eb.update(10, 1, 1.0);
  EXPECT_EQ(be.running_mean[1], 3.f) << "buffers are copied";
}

TEST(NnInit, DeterministicBySeed) {
  Conv2d a(4, 8, 3), b(4, 8, 3);
  Rng ra(7), rb(7);
  a.init_kaiming_uniform(ra);
  b.init_kaiming_uniform(rb);
  EXPECT_EQ(0, std::memcmp(a.weight.value.data(), b.weight.value.data(), sizeof(float) * a.weight.value.numel()));
  Tensor t({4000});
  Rng r(1);
  init_kaiming_normal(t, r, 200);
  double ss = 0;
  for (float v : t) ss += double(v) * v;
  EXPECT_NEAR(std::sqrt(ss / 4000), std::sqrt(2.0 / 200), 0.005);
  EXPECT_THROW(init_torch_default(t, r, 0), std::invalid_argument);
}
