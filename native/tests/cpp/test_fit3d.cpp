// fit: 3D parameterisation through the whole Perm model (perm/fit/fit3d.h) on a random tiny model: a
// target the model made from other parameters is approached, cancel stops early and keeps the best,
// bad targets fail before any work.
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <string>

#include "perm/codec.h"
#include "perm/fit/fit3d.h"
#include "perm/hair.h"
#include "perm/scalp.h"

using namespace perm;

namespace {

const Head& head() {
  static Head h = Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  return h;
}

model::PermModel tiny() {
  model::PermModel m(model::tiny_config());
  m.init(5, StrandCodec::load(std::string(PERM_ASSETS_DIR) + "/models/codec.safetensors"));
  m.set_head(head());
  return m;
}

}  // namespace

TEST(Fit3D, ApproachesATargetTheModelMadeFromOtherParameters) {
  model::PermModel m = tiny();
  const RootSet roots = head().sample_roots(300, 4);
  auto [theta, beta] = m.sample(21, 0.8f);
  model::FilterOptions off;
  off.enabled = false;
  const Strands target = m.generate(theta, beta, roots.positions.data(), roots.size(), off).strands;
  fit::Fit3DOptions opt;
  opt.warmup_steps = 10;
  opt.steps = 30;
  opt.roots_per_step = 150;
  int calls = 0;
  const fit::Fit3DResult r = fit::fit_3d(m, head(), target, opt, [&](int step, int total, double loss) {
    EXPECT_EQ(total, 40);
    EXPECT_TRUE(std::isfinite(loss));
    ++calls;
    return true;
  });
  EXPECT_EQ(calls, 40);
  EXPECT_FALSE(r.cancelled);
  EXPECT_GT(r.best_step, 0);
  EXPECT_LT(r.position_error, 0.6 * r.initial_position_error)
      << "initial " << r.initial_position_error << " m, fitted " << r.position_error << " m";
  // The returned latents reproduce the reported error.
  const Strands again = m.generate(r.theta, r.beta, roots.positions.data(), roots.size(), off).strands;
  EXPECT_NEAR(position_error(again, target), r.position_error, 1e-9);
}

TEST(Fit3D, CancelStopsAndKeepsTheBestSoFar) {
  model::PermModel m = tiny();
  const RootSet roots = head().sample_roots(200, 1);
  auto [theta, beta] = m.sample(3);
  model::FilterOptions off;
  off.enabled = false;
  const Strands target = m.generate(theta, beta, roots.positions.data(), roots.size(), off).strands;
  std::atomic<bool> cancel{false};
  fit::Fit3DOptions opt;
  int calls = 0;
  const fit::Fit3DResult r = fit::fit_3d(m, head(), target, opt, [&](int step, int, double) {
    ++calls;
    if (step == 3) cancel = true;
    return true;
  }, &cancel);
  EXPECT_TRUE(r.cancelled);
  EXPECT_EQ(calls, 3);
  EXPECT_LE(r.position_error, r.initial_position_error + 1e-12);
}

TEST(Fit3D, BadTargetsFailFirst) {
  model::PermModel m = tiny();
  EXPECT_THROW(fit::fit_3d(m, head(), Strands{}, {}), std::invalid_argument);
  Strands s = Strands::uniform(3, 50);
  EXPECT_THROW(fit::fit_3d(m, head(), s, {}), std::invalid_argument);
  Strands t = Strands::uniform(2, 100);
  t.points[7] = NAN;
  EXPECT_THROW(fit::fit_3d(m, head(), t, {}), std::invalid_argument);
  fit::Fit3DOptions bad;
  bad.learning_rate = -1;
  EXPECT_THROW(fit::fit_3d(m, head(), Strands::uniform(2, 100), bad), std::invalid_argument);
}
