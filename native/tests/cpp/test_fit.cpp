// Image side of fitting: camera conventions and files, soft rasteriser (finite-difference gradients),
// losses, Gabor orientation maps on synthetic stripes, image inputs, condition renders, point fitting.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>

#include "perm/fit.h"
#include "perm/scalp.h"

namespace {

using namespace perm::fit;
constexpr float kPi = 3.14159265f;

Camera front_camera(int w = 64, int h = 48, float fov = 40) {
  const float eye[3] = {0, -0.6f, 0.05f}, target[3] = {0, 0, 0.05f}, up[3] = {0, 0, 1};
  return Camera::look_at(eye, target, up, fov, w, h);
}

// A few smooth random strands in front of the camera (around the origin, ~10 cm).
perm::Strands random_strands(int count, int points, uint32_t seed, float size = 0.08f) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1, 1);
  perm::Strands s;
  for (int i = 0; i < count; ++i) {
    std::vector<float> p(3 * size_t(points));
    float x[3] = {size * u(rng), size * 0.5f * u(rng), 0.05f + size * u(rng)};
    float d[3] = {u(rng), u(rng), u(rng)};
    for (int k = 0; k < points; ++k) {
      for (int c = 0; c < 3; ++c) {
        p[3 * size_t(k) + c] = x[c];
        d[c] += 0.4f * u(rng);
      }
      const float n = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) + 1e-6f;
      for (int c = 0; c < 3; ++c) x[c] += 0.012f * d[c] / n;
    }
    s.add_strand(p.data(), size_t(points));
  }
  return s;
}

// A small synthetic "groom": strands from roots on a 9 cm sphere cap, falling outward and down.
perm::Strands synthetic_groom(int count, int points, float length, float swing) {
  perm::Strands s;
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(0, 1);
  for (int i = 0; i < count; ++i) {
    const float az = 2 * kPi * u(rng), el = 0.3f + 1.1f * u(rng);
    float n[3] = {std::cos(az) * std::cos(el), std::sin(az) * std::cos(el), std::sin(el)};
    std::vector<float> p(3 * size_t(points));
    for (int k = 0; k < points; ++k) {
      const float a = float(k) / float(points - 1);
      const float out = 0.09f + 0.02f * a, drop = length * a * a * swing;
      for (int c = 0; c < 3; ++c) p[3 * size_t(k) + c] = n[c] * (out + length * a * (1 - swing) * (c == 2 ? 0.3f : 1.0f));
      p[3 * size_t(k) + 2] -= drop;
    }
    s.add_strand(p.data(), size_t(points));
  }
  return s;
}

TEST(FitCamera, LookAtConventions) {
  const Camera c = front_camera(64, 48);
  float uv[2], d;
  const float target[3] = {0, 0, 0.05f};
  ASSERT_TRUE(c.project(target, uv, &d));
  EXPECT_NEAR(uv[0], 32, 1e-3);
  EXPECT_NEAR(uv[1], 24, 1e-3);
  EXPECT_NEAR(d, 0.6f, 1e-5);
  // Seen from the front (camera at -Y), world +X is image right, +Z is image up (smaller v).
  const float right[3] = {0.05f, 0, 0.05f}, up[3] = {0, 0, 0.1f};
  c.project(right, uv);
  EXPECT_GT(uv[0], 32);
  c.project(up, uv);
  EXPECT_LT(uv[1], 24);
  // Behind the camera: not projected.
  const float behind[3] = {0, -1.0f, 0.05f};
  EXPECT_FALSE(c.project(behind, uv));
  float eye[3], fwd[3];
  c.centre(eye);
  c.forward(fwd);
  EXPECT_NEAR(eye[1], -0.6f, 1e-5);
  EXPECT_NEAR(fwd[1], 1.0f, 1e-5);
  // fov across the larger side: the image edge is at half the angle.
  const float edge[3] = {0.6f * std::tan(20 * kPi / 180), 0, 0.05f};
  c.project(edge, uv);
  EXPECT_NEAR(uv[0], 64, 1e-2);
}

TEST(FitCamera, BlenderEulerMatchesLookAt) {
  // Blender: rotation_euler (90 deg, 0, 0) makes the camera look along +Y with +Z up.
  const float loc[3] = {0.1f, -0.7f, 0.02f}, rot[3] = {kPi / 2, 0, 0};
  const Camera b = Camera::from_blender(loc, rot, 50, 36, 80, 60);
  const float target[3] = {0.1f, 0.3f, 0.02f}, up[3] = {0, 0, 1};
  const Camera l = Camera::look_at(loc, target, up, 30, 80, 60);
  for (int k = 0; k < 9; ++k) EXPECT_NEAR(b.R[k], l.R[k], 1e-6) << k;
  for (int k = 0; k < 3; ++k) EXPECT_NEAR(b.t[k], l.t[k], 1e-6) << k;
  EXPECT_NEAR(b.fx, 50.0f / 36.0f * 80, 1e-4);
  // A general rotation stays a rotation; Z rotation of 90 deg turns the view from +Y to -X.
  const float rot2[3] = {kPi / 2, 0, kPi / 2};
  const Camera b2 = Camera::from_blender(loc, rot2, 50, 36, 80, 60);
  EXPECT_NO_THROW(b2.validate());
  float f[3];
  b2.forward(f);
  EXPECT_NEAR(f[0], -1, 1e-6);
}

TEST(FitCamera, JacobianMatchesFiniteDifferences) {
  const Camera c = front_camera();
  const float X[3] = {0.03f, 0.02f, 0.08f};
  float uv[2], J[6];
  ASSERT_TRUE(c.project(X, uv, nullptr, J));
  for (int k = 0; k < 3; ++k) {
    const float h = 1e-4f;
    float Xp[3] = {X[0], X[1], X[2]}, Xm[3] = {X[0], X[1], X[2]}, up[2], um[2];
    Xp[k] += h;
    Xm[k] -= h;
    c.project(Xp, up);
    c.project(Xm, um);
    EXPECT_NEAR(J[k], (up[0] - um[0]) / (2 * h), 0.05f) << "du/dX" << k;
    EXPECT_NEAR(J[3 + k], (up[1] - um[1]) / (2 * h), 0.05f) << "dv/dX" << k;
  }
}

TEST(FitCamera, JsonRoundTripAndForms) {
  const Camera c = front_camera(64, 48);
  const Camera r = camera_from_json(camera_to_json(c), "rt.json");
  EXPECT_EQ(r.width, 64);
  EXPECT_NEAR(r.fx, c.fx, 1e-3);
  for (int k = 0; k < 9; ++k) EXPECT_NEAR(r.R[k], c.R[k], 1e-6);
  const Camera l = camera_from_json(
      R"({"width": 64, "height": 48, "fov_deg": 40, "location": [0, -0.6, 0.05], "look_at": [0, 0, 0.05]})", "la.json");
  for (int k = 0; k < 9; ++k) EXPECT_NEAR(l.R[k], c.R[k], 1e-6);
  EXPECT_NEAR(l.fx, c.fx, 1e-3);
  const Camera e = camera_from_json(
      R"({"width": 64, "height": 48, "lens_mm": 50, "location": [0, -0.6, 0.05], "rotation_euler": [1.5707963, 0, 0]})",
      "eu.json");
  for (int k = 0; k < 9; ++k) EXPECT_NEAR(e.R[k], c.R[k], 1e-6);
  EXPECT_NEAR(e.fx, 50.0f / 36 * 64, 1e-3);
}

TEST(FitCamera, JsonErrorsNameFileAndField) {
  auto msg = [](const std::string& text) {
    try {
      camera_from_json(text, "cam.json");
    } catch (const std::invalid_argument& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_NE(msg("[1, 2]").find("cam.json: expected a JSON object"), std::string::npos);
  EXPECT_NE(msg("{").find("not valid JSON"), std::string::npos);
  EXPECT_NE(msg(R"({"height": 4, "fov_deg": 40, "location": [0,0,1], "look_at": [0,0,0]})").find("\"width\""),
            std::string::npos);
  EXPECT_NE(msg(R"({"width": 4, "height": 4, "fov": 40})").find("unknown field \"fov\""), std::string::npos);
  EXPECT_NE(msg(R"({"width": 4, "height": 4, "fx": -1, "fy": 1, "cx": 2, "cy": 2, "rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation": [0,0,0]})")
                .find("\"fx\""), std::string::npos);
  EXPECT_NE(msg(R"({"width": 4, "height": 4, "fx": 1, "fy": 1, "cx": 2, "cy": 2, "rotation": [[2,0,0],[0,1,0],[0,0,1]], "translation": [0,0,0]})")
                .find("rotation"), std::string::npos);
  EXPECT_NE(msg(R"({"width": 4, "height": 4, "fx": 1, "fy": 1, "cx": 2, "cy": 2, "rotation": [[-1,0,0],[0,1,0],[0,0,1]], "translation": [0,0,0]})")
                .find("determinant"), std::string::npos);
  EXPECT_NE(msg(R"({"width": 4, "height": 4, "fov_deg": 40, "location": [0,0,1], "look_at": [0,0,1]})").find("coincide"),
            std::string::npos);
}

TEST(FitCamera, LookingAwayFromTheHeadIsAnError) {
  const float lo[3] = {-0.09f, -0.1f, -0.15f}, hi[3] = {0.09f, 0.1f, 0.14f};
  EXPECT_NO_THROW(check_in_view(front_camera(), lo, hi));
  const float eye[3] = {0, -0.6f, 0}, away[3] = {0, -1.6f, 0}, up[3] = {0, 0, 1};
  const Camera c = Camera::look_at(eye, away, up, 40, 64, 48);
  try {
    check_in_view(c, lo, hi);
    FAIL() << "expected an error";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("looks away from the head"), std::string::npos) << e.what();
  }
  // In front but aimed well beside it: outside the image.
  const float side[3] = {3, 0, 0};
  const Camera s = Camera::look_at(eye, side, up, 20, 64, 48);
  EXPECT_THROW(check_in_view(s, lo, hi), std::invalid_argument);
}

// ---------------------------------------------------------------------------------------------------------
TEST(FitRaster, SingleSegmentCoverageAndOrientation) {
  // A camera with identity-like pixels: build an explicit one so that a world segment maps to known pixels.
  Camera c;
  c.width = 32;
  c.height = 32;
  c.fx = c.fy = 100;
  c.cx = c.cy = 16;
  c.t[2] = -1;  // world origin 1 m in front; identity rotation: world x -> u, world y -> -v
  perm::Strands h;
  const float seg[6] = {-0.08f, 0.0f, 0.0f, 0.08f, 0.0f, 0.0f};  // u from 8 to 24 at v = 16
  h.add_strand(seg, 2);
  RasterOptions o;
  const RasterOutput r = rasterize(h, c, o);
  // Pixel centre (15.5, 15.5) is 0.5 px from the line: a = op (1 - 0.25/R^2)^3.
  const float expect = o.opacity * std::pow(1 - 0.25f / (o.radius_px * o.radius_px), 3.0f);
  EXPECT_NEAR(r.alpha[15 * 32 + 15], expect, 1e-5);
  EXPECT_EQ(r.alpha[5 * 32 + 15], 0.0f);
  EXPECT_NEAR(r.orientation[2 * (15 * 32 + 15)], 1.0f, 1e-3);   // cos 2*0
  EXPECT_NEAR(r.depth[15 * 32 + 15], 1.0f, 1e-3);
  perm::Strands v;
  const float vseg[6] = {0.0f, -0.08f, 0.0f, 0.0f, 0.08f, 0.0f};
  v.add_strand(vseg, 2);
  const RasterOutput rv = rasterize(v, c, o);
  EXPECT_NEAR(rv.orientation[2 * (15 * 32 + 15)], -1.0f, 1e-3);  // cos 2*90 deg
  // Diagonal down-right in the image (u and v growing): phi = 45 deg, sin 2phi = +1.
  perm::Strands dgl;
  const float dseg[6] = {-0.05f, 0.05f, 0.0f, 0.05f, -0.05f, 0.0f};
  dgl.add_strand(dseg, 2);
  const RasterOutput rd = rasterize(dgl, c, o);
  EXPECT_NEAR(rd.orientation[2 * (16 * 32 + 16) + 1], 1.0f, 1e-3);
}

TEST(FitRaster, OccluderHidesHairBehindIt) {
  Camera c;
  c.width = c.height = 32;
  c.fx = c.fy = 100;
  c.cx = c.cy = 16;
  c.t[2] = -1;  // the segment sits at depth 1 m
  perm::Strands h;
  const float seg[6] = {-0.08f, 0.0f, 0.0f, 0.08f, 0.0f, 0.0f};
  h.add_strand(seg, 2);
  std::vector<float> occ(32 * 32, INFINITY);
  for (int i = 0; i < 32; ++i)
    for (int j = 0; j < 16; ++j) occ[size_t(i) * 32 + j] = 0.5f;  // left half: a wall in front of the hair
  RasterOptions o;
  o.occluder = &occ;
  const RasterOutput r = rasterize(h, c, o);
  EXPECT_EQ(r.alpha[15 * 32 + 10], 0.0f);
  EXPECT_GT(r.alpha[15 * 32 + 20], 0.4f);
  RasterGrad g;
  g.alpha.assign(32 * 32, 1.0f);
  std::vector<float> grad;
  rasterize_backward(h, c, o, r, g, grad);
  EXPECT_NE(grad[0] + grad[1] + grad[3] + grad[4], 0.0f);
  std::vector<float> bad(10);
  o.occluder = &bad;
  EXPECT_THROW(rasterize(h, c, o), std::invalid_argument);
}

TEST(FitRaster, HeadOccluderDepthFromTheFront) {
  const perm::Head head = perm::Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  const float eye[3] = {0, -0.6f, 0.0f}, target[3] = {0, 0, 0.0f}, up[3] = {0, 0, 1};
  const Camera c = Camera::look_at(eye, target, up, 40, 48, 48);
  const std::vector<float> d = occluder_depth(head.bvh(), c);
  // The face (about 9-11 cm in front of the ear axis) is hit at the centre; the corners see nothing.
  const float centre = d[24 * 48 + 24];
  EXPECT_GT(centre, 0.6f - 0.13f);
  EXPECT_LT(centre, 0.6f - 0.06f);
  EXPECT_TRUE(std::isinf(d[0]));
}

TEST(FitRaster, DeterministicAcrossCalls) {
  const perm::Strands s = random_strands(40, 12, 3);
  const Camera c = front_camera();
  const RasterOutput a = rasterize(s, c), b = rasterize(s, c);
  EXPECT_EQ(a.alpha, b.alpha);
  EXPECT_EQ(a.orientation, b.orientation);
}

// Loss = sum wa alpha + wo . orientation + wd depth with fixed random weights.
struct RasterProbe {
  std::vector<float> wa, wo, wd;
  double loss(const RasterOutput& r) const {
    double L = 0;
    for (size_t p = 0; p < wa.size(); ++p)
      L += double(wa[p]) * r.alpha[p] + double(wo[2 * p]) * r.orientation[2 * p] +
           double(wo[2 * p + 1]) * r.orientation[2 * p + 1] + double(wd[p]) * r.depth[p];
    return L;
  }
};

// Weights uniform in [-1, 1) (the depth's times depth_scale) for an image of np pixels, drawn from rng in the
// order alpha, orientation, depth.
RasterProbe random_probe(size_t np, std::mt19937& rng, float depth_scale) {
  std::uniform_real_distribution<float> u(-1, 1);
  RasterProbe pr;
  pr.wa.resize(np); pr.wo.resize(2 * np); pr.wd.resize(np);
  for (auto& x : pr.wa) x = u(rng);
  for (auto& x : pr.wo) x = u(rng);
  for (auto& x : pr.wd) x = depth_scale * u(rng);
  return pr;
}

TEST(FitRaster, GradientMatchesFiniteDifferences) {
  const Camera c = front_camera(48, 40, 30);
  perm::Strands s = random_strands(6, 7, 11, 0.04f);
  RasterOptions o;
  o.radius_px = 2.0f;
  const size_t np = size_t(c.width) * c.height;
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> u(-1, 1);
  const RasterProbe pr = random_probe(np, rng, 5.0f);
  const RasterOutput f = rasterize(s, c, o);
  RasterGrad g{pr.wa, pr.wo, pr.wd};
  std::vector<float> grad;
  rasterize_backward(s, c, o, f, g, grad);
  ASSERT_EQ(grad.size(), s.points.size());
  // Per coordinate, central differences (h = 2e-5 m, about 0.03 px here).
  const float h = 2e-5f;
  int checked = 0, nonzero = 0;
  double max_err = 0, max_g = 0;
  for (size_t i = 0; i < s.points.size(); ++i) {
    perm::Strands sp = s, sm = s;
    sp.points[i] += h;
    sm.points[i] -= h;
    const double fd = (pr.loss(rasterize(sp, c, o)) - pr.loss(rasterize(sm, c, o))) / (2 * h);
    max_err = std::max(max_err, std::fabs(fd - grad[i]));
    max_g = std::max(max_g, std::fabs(fd));
    nonzero += std::fabs(fd) > 1e-3;
    ++checked;
  }
  EXPECT_GT(nonzero, checked / 2) << "most coordinates should matter";
  EXPECT_LT(max_err, 0.02 * max_g) << "max |analytic - FD| " << max_err << " vs max |FD| " << max_g;
  // Directional derivative along a random direction.
  std::vector<float> dir(s.points.size());
  double dot = 0;
  for (size_t i = 0; i < dir.size(); ++i) { dir[i] = u(rng); dot += double(dir[i]) * grad[i]; }
  perm::Strands sp = s, sm = s;
  for (size_t i = 0; i < dir.size(); ++i) { sp.points[i] += h * dir[i]; sm.points[i] -= h * dir[i]; }
  const double fd = (pr.loss(rasterize(sp, c, o)) - pr.loss(rasterize(sm, c, o))) / (2 * h);
  EXPECT_NEAR(dot, fd, 0.01 * std::fabs(fd) + 1e-3);
}

// A workspace reused over a loop gives the bits of calls without one: forward, backward (from the forward's own
// segments), strands moved between steps, a backward whose forward ran without the workspace, other strands.
TEST(FitRaster, WorkspaceGivesTheSameBitsAsFreshBuffers) {
  const Camera c = front_camera(48, 40, 30);
  RasterOptions o;
  o.radius_px = 2.0f;
  const size_t np = size_t(c.width) * c.height;
  std::mt19937 rng(9);
  std::uniform_real_distribution<float> u(-1, 1);
  const RasterProbe pr = random_probe(np, rng, 1.0f);
  const RasterGrad g{pr.wa, pr.wo, pr.wd};
  RasterWorkspace ws;
  perm::Strands s = random_strands(30, 9, 4, 0.05f);
  for (int step = 0; step < 4; ++step) {
    const RasterOutput ref = rasterize(s, c, o);
    std::vector<float> gref, gws;
    rasterize_backward(s, c, o, ref, g, gref);
    // The forward output of a call without the workspace, while the workspace still holds the last step's
    // segments of the same buffer: the backward makes its own.
    std::vector<float> gother;
    rasterize_backward(s, c, o, ref, g, gother, &ws);
    EXPECT_EQ(gother, gref) << "step " << step;
    const RasterOutput r = rasterize(s, c, o, &ws);
    EXPECT_NE(r.pass, 0u);
    EXPECT_EQ(r.alpha, ref.alpha);
    EXPECT_EQ(r.orientation, ref.orientation);
    EXPECT_EQ(r.depth, ref.depth);
    EXPECT_EQ(r.depth_front, ref.depth_front);
    rasterize_backward(s, c, o, r, g, gws, &ws);
    EXPECT_EQ(gws, gref) << "step " << step;
    ws.recycle(RasterOutput(r));
    for (float& v : s.points) v += 0.002f * u(rng);  // the next step's strands, same buffer
  }
  // Other strands (another count) after the workspace held these: nothing stale is used.
  const perm::Strands t = random_strands(12, 5, 8, 0.05f);
  const RasterOutput rt = rasterize(t, c, o, &ws);
  std::vector<float> gt_ws, gt_ref;
  rasterize_backward(t, c, o, rt, g, gt_ws, &ws);
  rasterize_backward(t, c, o, rasterize(t, c, o), g, gt_ref);
  EXPECT_EQ(gt_ws, gt_ref);
  EXPECT_EQ(gt_ws.size(), t.points.size());
}

TEST(FitRaster, RejectsBadInput) {
  const Camera c = front_camera();
  perm::Strands s = random_strands(2, 4, 1);
  RasterOptions o;
  o.opacity = 1.0f;
  EXPECT_THROW(rasterize(s, c, o), std::invalid_argument);
  s.points[2] = NAN;
  EXPECT_THROW(rasterize(s, c), std::invalid_argument);
  Camera bad = c;
  bad.fx = 0;
  EXPECT_THROW(rasterize(random_strands(2, 4, 1), bad), std::invalid_argument);
}

// ---------------------------------------------------------------------------------------------------------
// Finite-difference check of a loss L(x) with analytic gradient g at x.
template <typename F>
void check_grad(const std::vector<float>& x0, const std::vector<float>& g, F loss, float h, double tol,
                const char* what) {
  ASSERT_EQ(x0.size(), g.size()) << what;
  double max_err = 0, max_fd = 0;
  for (size_t i = 0; i < x0.size(); ++i) {
    std::vector<float> xp = x0, xm = x0;
    xp[i] += h;
    xm[i] -= h;
    const double fd = (double(loss(xp)) - double(loss(xm))) / (2 * h);
    max_err = std::max(max_err, std::fabs(fd - g[i]));
    max_fd = std::max(max_fd, std::fabs(fd));
  }
  EXPECT_GT(max_fd, 0) << what;
  EXPECT_LT(max_err, tol * max_fd) << what << ": max error " << max_err << ", max |FD| " << max_fd;
}

TEST(FitLosses, MaskLossesMatchFiniteDifferences) {
  std::mt19937 rng(2);
  std::uniform_real_distribution<float> u(0.05f, 0.95f);
  std::vector<float> a(60), m(60);
  for (size_t i = 0; i < a.size(); ++i) { a[i] = u(rng); m[i] = (i % 3 == 0) ? 1.0f : (i % 3 == 1 ? 0.0f : 0.5f); }
  std::vector<float> g;
  mask_iou_loss(a, m, &g);
  check_grad(a, g, [&](const std::vector<float>& x) { return mask_iou_loss(x, m, nullptr); }, 1e-3f, 1e-2, "iou");
  mask_bce_loss(a, m, &g);
  check_grad(a, g, [&](const std::vector<float>& x) { return mask_bce_loss(x, m, nullptr); }, 1e-3f, 1e-2, "bce");
  // Perfect prediction: IoU loss 0.
  std::vector<float> hard = {1, 0, 1, 1, 0};
  EXPECT_NEAR(mask_iou_loss(hard, hard, nullptr), 0.0f, 1e-5);
  EXPECT_THROW(mask_iou_loss(a, std::vector<float>(3), nullptr), std::invalid_argument);
}

TEST(FitLosses, OrientationLossMatchesFiniteDifferencesAndMeaning) {
  std::mt19937 rng(4);
  std::uniform_real_distribution<float> u(-0.7f, 0.7f), p(0, kPi);
  const size_t n = 40;
  std::vector<float> o(2 * n), phi(n), conf(n), mask(n);
  for (size_t i = 0; i < n; ++i) {
    o[2 * i] = u(rng); o[2 * i + 1] = u(rng); phi[i] = p(rng); conf[i] = 0.2f + 0.8f * std::fabs(u(rng));
    mask[i] = i % 4 ? 1.0f : 0.0f;
  }
  std::vector<float> g;
  orientation_loss(o, phi, conf, mask, &g);
  check_grad(o, g, [&](const std::vector<float>& x) { return orientation_loss(x, phi, conf, mask, nullptr); }, 1e-3f,
             1e-2, "orientation");
  // Rendered = target direction -> 0; perpendicular -> 2; opposite sign of direction (180 deg) -> 0.
  std::vector<float> same(2 * n), perp(2 * n), flip(2 * n);
  for (size_t i = 0; i < n; ++i) {
    same[2 * i] = std::cos(2 * phi[i]); same[2 * i + 1] = std::sin(2 * phi[i]);
    perp[2 * i] = std::cos(2 * phi[i] + kPi); perp[2 * i + 1] = std::sin(2 * phi[i] + kPi);
    flip[2 * i] = std::cos(2 * (phi[i] + kPi)); flip[2 * i + 1] = std::sin(2 * (phi[i] + kPi));
  }
  EXPECT_NEAR(orientation_loss(same, phi, conf, mask, nullptr), 0.0f, 1e-4);
  EXPECT_NEAR(orientation_loss(perp, phi, conf, mask, nullptr), 2.0f, 1e-4);
  EXPECT_NEAR(orientation_loss(flip, phi, conf, mask, nullptr), 0.0f, 1e-4);
}

// A signed-distance grid of a sphere (analytic values on the grid points).
perm::SdfGrid sphere_grid(float radius, float cell) {
  perm::SdfGrid g;
  g.cell = cell;
  const float half = radius + 0.03f;
  for (int k = 0; k < 3; ++k) g.origin[k] = -half;
  g.nx = g.ny = g.nz = int(std::ceil(2 * half / cell)) + 1;
  g.values.resize(size_t(g.nx) * g.ny * g.nz);
  for (int z = 0; z < g.nz; ++z)
    for (int y = 0; y < g.ny; ++y)
      for (int x = 0; x < g.nx; ++x) {
        const float p[3] = {g.origin[0] + cell * x, g.origin[1] + cell * y, g.origin[2] + cell * z};
        g.values[(size_t(z) * g.ny + y) * g.nx + x] = std::sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) - radius;
      }
  return g;
}

TEST(FitLosses, PenetrationPenalisesInsidePointsWithSdfGradient) {
  const perm::SdfGrid sdf = sphere_grid(0.09f, 0.004f);
  perm::Strands s;
  // Root on the surface (skipped), then points inside, at the surface margin and outside.
  const float pts[12] = {0.09f, 0, 0, 0.0731f, 0.0123f, 0.0057f, 0.0605f, -0.021f, 0.0109f, 0.13f, 0.0117f, 0.0033f};
  s.add_strand(pts, 4);
  std::vector<float> g;
  const float L = penetration_loss(s, sdf, 0.001f, &g);
  EXPECT_GT(L, 0);
  for (int k = 0; k < 3; ++k) EXPECT_EQ(g[k], 0.0f) << "root is skipped";
  for (int k = 0; k < 3; ++k) EXPECT_EQ(g[9 + k], 0.0f) << "outside point";
  // Gradient points inward (descent pushes out): g . p < 0 for inside points.
  EXPECT_LT(g[3] * pts[3] + g[4] * pts[4] + g[5] * pts[5], 0);
  check_grad(s.points, g, [&](const std::vector<float>& x) {
    perm::Strands t = s;
    t.points = x;
    return penetration_loss(t, sdf, 0.001f, nullptr);
  }, 1e-4f, 2e-2, "penetration");
}

TEST(FitLosses, LengthLossMatchesFiniteDifferences) {
  perm::Strands s = random_strands(3, 5, 9);
  const std::vector<float> rest = rest_lengths(s);
  EXPECT_NEAR(length_loss(s, rest, nullptr), 0.0f, 1e-9);
  for (float& v : s.points) v *= 1.1f;
  std::vector<float> g;
  EXPECT_GT(length_loss(s, rest, &g), 0);
  check_grad(s.points, g, [&](const std::vector<float>& x) {
    perm::Strands t = s;
    t.points = x;
    return length_loss(t, rest, nullptr);
  }, 1e-4f, 1e-2, "length");
}

// ---------------------------------------------------------------------------------------------------------
std::vector<float> stripes(int w, int h, float theta, float lambda) {
  std::vector<float> g(size_t(w) * h);
  const float nx = -std::sin(theta), ny = std::cos(theta);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x)
      g[size_t(y) * w + x] = 0.5f + 0.5f * std::cos(2 * kPi * (nx * (x + 0.5f) + ny * (y + 0.5f)) / lambda);
  return g;
}

float angle_error_deg(float a, float b) {
  float d = std::fabs(a - b);
  d = std::fmod(d, kPi);
  return std::min(d, kPi - d) * 180 / kPi;
}

TEST(FitOrientation, StripesOfKnownOrientation) {
  const int W = 80, H = 64;
  OrientationOptions o;
  o.wavelengths = {4, 8};
  for (float deg : {0.0f, 17.0f, 45.0f, 77.0f, 90.0f, 123.0f, 161.0f}) {
    const float th = deg * kPi / 180;
    const OrientationMap m = orientation_map(stripes(W, H, th, 6.0f), W, H, o);
    std::vector<float> errs;
    double conf = 0;
    for (int y = 12; y < H - 12; ++y)
      for (int x = 12; x < W - 12; ++x) {
        errs.push_back(angle_error_deg(m.phi[size_t(y) * W + x], th));
        conf += m.confidence[size_t(y) * W + x];
      }
    std::sort(errs.begin(), errs.end());
    EXPECT_LT(errs[errs.size() / 2], 1.5f) << deg << " deg: median error";
    EXPECT_LT(errs[errs.size() * 9 / 10], 3.0f) << deg << " deg: 90th percentile error";
    EXPECT_GT(conf / double(errs.size()), 0.5) << deg << " deg: mean confidence";
  }
}

TEST(FitOrientation, NoiseHasLowConfidence) {
  const int W = 80, H = 64;
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(0, 1);
  std::vector<float> noise(size_t(W) * H);
  for (float& v : noise) v = u(rng);
  OrientationOptions o;
  o.wavelengths = {4, 8};
  const OrientationMap n = orientation_map(noise, W, H, o);
  const OrientationMap s = orientation_map(stripes(W, H, 0.6f, 6.0f), W, H, o);
  double cn = 0, cs = 0;
  for (size_t p = 0; p < n.confidence.size(); ++p) { cn += n.confidence[p]; cs += s.confidence[p]; }
  cn /= double(n.confidence.size());
  cs /= double(s.confidence.size());
  EXPECT_LT(cn, 0.6 * cs) << "noise " << cn << " vs stripes " << cs;
  // A flat image has no orientation at all.
  const OrientationMap f = orientation_map(std::vector<float>(size_t(W) * H, 0.3f), W, H, o);
  for (float c : f.confidence) ASSERT_LT(c, 0.05f);
}

TEST(FitOrientation, RefinementKeepsStripeOrientation) {
  const int W = 64, H = 64;
  OrientationOptions o;
  o.wavelengths = {4, 8};
  o.iterations = 2;
  const OrientationMap m = orientation_map(stripes(W, H, 0.9f, 6.0f), W, H, o);
  EXPECT_LT(angle_error_deg(m.phi[32 * 64 + 32], 0.9f), 3.0f);
  EXPECT_THROW(orientation_map(std::vector<float>(10), W, H, o), std::invalid_argument);
  o.orientations = 2;
  EXPECT_THROW(orientation_map(std::vector<float>(size_t(W) * H), W, H, o), std::invalid_argument);
}

// ---------------------------------------------------------------------------------------------------------
perm::Image rgba(int w, int h, int alpha_on) {
  perm::Image img;
  img.width = w;
  img.height = h;
  img.channels = 4;
  img.pixels.assign(size_t(w) * h * 4, 100);
  for (int p = 0; p < w * h; ++p) img.pixels[size_t(p) * 4 + 3] = p < alpha_on ? 255 : 0;
  return img;
}

TEST(FitInputs, MaskValidation) {
  const perm::Image img = rgba(20, 10, 60);
  const std::vector<float> m = hair_mask(img, nullptr);
  EXPECT_EQ(m.size(), 200u);
  EXPECT_EQ(m[0], 1.0f);
  EXPECT_EQ(m[199], 0.0f);
  auto what = [](auto f) {
    try { f(); } catch (const std::invalid_argument& e) { return std::string(e.what()); }
    return std::string("no error");
  };
  perm::Image small = rgba(10, 10, 50);
  small.channels = 1;
  small.pixels.assign(100, 255);
  EXPECT_NE(what([&] { hair_mask(img, &small, "photo.png", "hair.png"); }).find("hair.png: mask is 10x10 but photo.png is 20x10"),
            std::string::npos);
  EXPECT_NE(what([&] { hair_mask(rgba(20, 10, 3), nullptr, "photo.png"); }).find("empty"), std::string::npos);
  perm::Image rgb = rgba(20, 10, 0);
  rgb.channels = 3;
  rgb.pixels.resize(600);
  EXPECT_NE(what([&] { hair_mask(rgb, nullptr, "photo.png"); }).find("no alpha channel"), std::string::npos);
  EXPECT_NE(what([&] { hair_mask(rgba(20, 10, 200), nullptr); }).find("whole image"), std::string::npos);
}

TEST(FitInputs, ImagesThatDoNotDecode) {
  const std::string dir = testing::TempDir();
  const std::string jpg = dir + "/fit_test.jpg", junk = dir + "/fit_test.png";
  { std::ofstream(jpg, std::ios::binary) << "\xFF\xD8\xFF\xE0 JFIF"; }
  { std::ofstream(junk, std::ios::binary) << "hello, not an image"; }
  try { read_image(jpg); FAIL(); } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("JPEG"), std::string::npos) << e.what(); }
  try { read_image(junk); FAIL(); } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("not a PNG"), std::string::npos) << e.what(); }
  EXPECT_THROW(read_image(dir + "/does_not_exist.png"), std::runtime_error);
}

TEST(FitInputs, TargetChecksCameraSizeAndView) {
  const perm::Image img = rgba(64, 48, 500);
  const float lo[3] = {-0.09f, -0.1f, -0.15f}, hi[3] = {0.09f, 0.1f, 0.14f};
  EXPECT_NO_THROW(make_target(img, nullptr, front_camera(64, 48), lo, hi, nullptr));
  EXPECT_THROW(make_target(img, nullptr, front_camera(32, 48), lo, hi, nullptr), std::invalid_argument);
}

// ---------------------------------------------------------------------------------------------------------
TEST(FitConditions, RendersAllFourMaps) {
  const perm::Strands s = synthetic_groom(150, 12, 0.12f, 0.6f);
  const float eye[3] = {0, -0.7f, 0.02f}, target[3] = {0, 0, 0.02f}, up[3] = {0, 0, 1};
  const Camera c = Camera::look_at(eye, target, up, 35, 64, 64);
  const ConditionImages im = render_conditions(s, c);
  size_t on = 0, lines = 0, depth = 0;
  for (size_t p = 0; p < 64 * 64; ++p) {
    on += im.mask.pixels[p] > 127;
    lines += im.lines.pixels[p] > 127;
    depth += im.depth.pixels[p] > 0;
  }
  EXPECT_GT(on, 300u);
  EXPECT_GT(lines, 100u);
  EXPECT_GT(depth, on / 2);
  EXPECT_EQ(im.orientation.channels, 3);
  EXPECT_GT(im.depth_far, im.depth_near);
  EXPECT_GT(im.depth_near, 0.5f);  // the camera is 0.7 m away, hair within ~0.2 m of the head centre
}

TEST(FitPoints, RecoversItsOwnRender) {
  const perm::Strands truth = synthetic_groom(120, 10, 0.14f, 0.7f);
  const float eye[3] = {0, -0.7f, 0.0f}, target[3] = {0, 0, 0.0f}, up[3] = {0, 0, 1};
  const Camera c = Camera::look_at(eye, target, up, 40, 64, 64);
  RasterOptions ro;
  ro.radius_px = 1.5f;
  const RasterOutput r = rasterize(truth, c, ro);
  ImageTarget t;
  t.width = t.height = 64;
  t.mask = r.alpha;
  for (float& v : t.mask) v = v > 0.5f ? 1.0f : 0.0f;
  // Start: every strand swung up and shortened about its root (a different silhouette).
  perm::Strands init = synthetic_groom(120, 10, 0.08f, 0.1f);
  PointFitOptions o;
  o.iterations = 80;
  o.lr = 2e-3f;
  o.raster = ro;
  o.weights.orientation = 0;
  o.weights.length = 0.05f;
  const ImageLossTerms start = image_loss(init, c, t, ro, o.weights, nullptr, nullptr, nullptr);
  int calls = 0;
  const PointFitResult res = fit_points(init, c, t, nullptr, o, [&](const FitProgress&) { ++calls; return true; });
  EXPECT_LT(start.iou, 0.75f);
  EXPECT_GE(res.best.iou, 0.9f) << "start IoU " << start.iou;
  EXPECT_EQ(calls, o.iterations + 1);
  for (size_t i = 0; i < init.num_strands(); ++i)
    for (int k = 0; k < 3; ++k) ASSERT_EQ(res.strands.strand(i)[k], init.strand(i)[k]) << "roots stay fixed";
  // Cancel stops at once and still returns strands.
  std::atomic<bool> cancel{true};
  const PointFitResult cr = fit_points(init, c, t, nullptr, o, {}, &cancel);
  EXPECT_TRUE(cr.cancelled);
  EXPECT_EQ(cr.strands.num_points(), init.num_points());
  const PointFitResult pr = fit_points(init, c, t, nullptr, o, [](const FitProgress& p) { return p.iteration < 3; });
  EXPECT_TRUE(pr.cancelled);
  EXPECT_EQ(pr.history.size(), 4u);
}

}  // namespace
