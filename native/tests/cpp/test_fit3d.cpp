// fit: 3D parameterisation through the whole Perm model (perm/fit/fit3d.h) on a random tiny model: a
// target the model made from other parameters is approached, cancel stops early and keeps the best,
// bad targets fail before any work.
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <string>

#include "perm/codec.h"
#include "perm/fit/fit3d.h"
#include "perm/fit/image_fit_model.h"
#include "perm/fit/raster.h"
#include "perm/hair.h"
#include "perm/scalp.h"
#include "scalp/push_out.h"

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

// Image fit of the latents: the model's own render from other parameters is approached (mask loss falls,
// IoU rises), and bad sizes fail first.
TEST(FitImageLatents, ApproachesTheModelsOwnRender) {
  model::PermModel m = tiny();
  const RootSet roots = head().sample_roots(400, 6);
  auto [theta, beta] = m.sample(12, 0.9f);
  model::FilterOptions off;
  off.enabled = false;
  const Strands target_hair = m.generate(theta, beta, roots.positions.data(), roots.size(), off).strands;
  const float eye[3] = {0.f, -0.9f, 0.03f}, at[3] = {0.f, 0.f, 0.03f}, up[3] = {0.f, 0.f, 1.f};
  const fit::Camera cam = fit::Camera::look_at(eye, at, up, 30.f, 96, 96);
  fit::RasterOptions ro;
  ro.radius_px = 1.5f;
  const fit::RasterOutput ren = fit::rasterize(target_hair, cam, ro);
  fit::ImageTarget tg;
  tg.width = tg.height = 96;
  tg.mask.resize(ren.alpha.size());
  for (size_t i = 0; i < ren.alpha.size(); ++i) tg.mask[i] = ren.alpha[i] > 0.5f ? 1.f : 0.f;
  fit::LatentImageFitOptions opt;
  opt.warmup_steps = 10;
  opt.steps = 30;
  opt.filter = off;
  opt.raster = ro;
  opt.weights.orientation = 0;
  opt.weights.penetration = 0;
  opt.weight_decay = 0;
  int calls = 0;
  const auto r = fit::fit_image_latents(m, roots.positions, cam, tg, nullptr, opt, {}, {},
                                        [&](int, int total, const fit::ImageLossTerms&) { ++calls; return total == 40; });
  EXPECT_EQ(calls, 40);
  EXPECT_LT(r.best.total, r.initial.total);
  EXPECT_GE(r.best.iou, r.initial.iou) << "IoU " << r.initial.iou << " -> " << r.best.iou;
  EXPECT_LT(r.initial.iou, 0.999f);  // the start is really different from the target
  fit::ImageTarget bad = tg;
  bad.width = 95;
  EXPECT_THROW(fit::fit_image_latents(m, roots.positions, cam, bad, nullptr, opt), std::invalid_argument);
}

// push_out (a fit for a user's head): each step renders the model's strands pushed out of the head, as
// carry_strands will show them, not as the head (the occluder) hides them. A tiny random model's hair enters the
// head, so the two renders differ; the fit's terms are the pushed render's, penetration on the model's points.
TEST(FitImageLatents, PushOutRendersTheStrandsAsTheCarryShowsThem) {
  model::PermModel m = tiny();
  const RootSet roots = head().sample_roots(400, 6);
  const float eye[3] = {0.f, -0.9f, 0.03f}, at[3] = {0.f, 0.f, 0.03f}, up[3] = {0.f, 0.f, 1.f};
  const fit::Camera cam = fit::Camera::look_at(eye, at, up, 30.f, 96, 96);
  const std::vector<float> occ = fit::occluder_depth(head().bvh(), cam);
  fit::LatentImageFitOptions opt;
  opt.warmup_steps = 0;
  opt.steps = 0;
  opt.filter.enabled = false;
  opt.raster.radius_px = 1.5f;
  opt.raster.occluder = &occ;
  opt.weights.orientation = 0;
  fit::ImageTarget tg;
  tg.width = tg.height = 96;
  tg.mask.assign(96 * 96, 0.f);
  for (int y = 20; y < 60; ++y)
    for (int x = 20; x < 76; ++x) tg.mask[size_t(y) * 96 + size_t(x)] = 1.f;
  const SdfGrid& sdf = head().sdf_grid();
  EXPECT_THROW(fit::fit_image_latents(m, roots.positions, cam, tg, nullptr, [&] {
    auto o = opt;
    o.push_out = true;
    return o;
  }()), std::invalid_argument);  // push_out needs the head

  const auto plain = fit::fit_image_latents(m, roots.positions, cam, tg, &sdf, opt);
  opt.push_out = true;
  const auto pushed = fit::fit_image_latents(m, roots.positions, cam, tg, &sdf, opt);
  // The model's strands are returned either way, and they enter the head.
  ASSERT_EQ(plain.strands.points, pushed.strands.points);
  Strands shown = pushed.strands;
  size_t moved = 0;
  for (size_t s = 0; s < shown.num_strands(); ++s) {
    const size_t a = size_t(shown.offsets[s]), b = size_t(shown.offsets[s + 1]);
    scalp_detail::push_strand_out(sdf, shown.points.data() + 3 * a, b - a, opt.push_out_margin);
    for (size_t q = a + 1; q < b; ++q) {  // the root stays on the scalp
      const float d = sdf.sample(&shown.points[3 * q]);
      EXPECT_GT(d, 0.f) << "strand " << s << " point " << q - a << " is inside the head";
      moved += shown.points[3 * q] != pushed.strands.points[3 * q];
      if (!(d > 0.f)) break;
    }
  }
  EXPECT_GT(moved, 100u);
  fit::ImageLossWeights w = opt.weights;
  w.penetration = 0;
  const fit::ImageLossTerms seen = fit::image_loss(shown, cam, tg, opt.raster, w, nullptr, nullptr, nullptr);
  const fit::ImageLossTerms hidden = fit::image_loss(pushed.strands, cam, tg, opt.raster, w, nullptr, nullptr, nullptr);
  EXPECT_FLOAT_EQ(pushed.initial.iou, seen.iou);
  EXPECT_FLOAT_EQ(pushed.initial.mask_iou, seen.mask_iou);
  EXPECT_FLOAT_EQ(plain.initial.iou, hidden.iou);
  EXPECT_GT(std::abs(seen.iou - hidden.iou), 0.005f) << "pushing out changed nothing in the render";
  EXPECT_FLOAT_EQ(pushed.initial.penetration, plain.initial.penetration);  // on the model's own points
  EXPECT_GT(pushed.initial.penetration, 0.f);
  // A fit with the push still approaches the target and renders its best iterate the same way.
  opt.warmup_steps = 5;
  opt.steps = 10;
  opt.weights.penetration = 0;
  const auto fitted = fit::fit_image_latents(m, roots.positions, cam, tg, &sdf, opt);
  EXPECT_LT(fitted.best.total, fitted.initial.total);
}
