// Head generator, BVH, spherical scalp map, roots, mask and the committed head assets.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <map>
#include <fstream>
#include <random>

#include "perm/scalp.h"

namespace {

const perm::Head& head() {
  static const perm::Head h = perm::Head::generate();
  return h;
}

// Brute-force closest hit (double precision Moller-Trumbore over every triangle).
float brute_raycast(const perm::Mesh& m, const float* o, const float* d) {
  double best = INFINITY;
  for (size_t f = 0; f < m.num_faces(); ++f) {
    const float* a = &m.vertices[3 * m.faces[3 * f]];
    const float* b = &m.vertices[3 * m.faces[3 * f + 1]];
    const float* c = &m.vertices[3 * m.faces[3 * f + 2]];
    double e1[3], e2[3], s[3];
    for (int k = 0; k < 3; ++k) { e1[k] = b[k] - a[k]; e2[k] = c[k] - a[k]; s[k] = o[k] - a[k]; }
    const double p[3] = {d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0]};
    const double det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
    if (std::fabs(det) < 1e-30) continue;
    const double u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) / det;
    if (u < 0 || u > 1) continue;
    const double q[3] = {s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]};
    const double v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) / det;
    if (v < 0 || u + v > 1) continue;
    const double t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) / det;
    if (t > 0 && t < best) best = t;
  }
  return float(best);
}

}  // namespace

TEST(Head, WatertightAndConsistentlyOriented) {
  const perm::Mesh& m = head().mesh();
  EXPECT_GE(m.num_faces(), 10000u);
  EXPECT_LE(m.num_faces(), 40000u);
  std::map<std::pair<int32_t, int32_t>, int> directed;
  for (size_t f = 0; f < m.num_faces(); ++f)
    for (int c = 0; c < 3; ++c) ++directed[{m.faces[3 * f + c], m.faces[3 * f + (c + 1) % 3]}];
  size_t bad = 0;
  for (const auto& [e, n] : directed) {
    // Every edge is used by exactly two faces, once in each direction (consistent orientation).
    const auto rev = directed.find({e.second, e.first});
    if (n != 1 || rev == directed.end() || rev->second != 1) ++bad;
  }
  EXPECT_EQ(bad, 0u) << "edges not shared by exactly two oppositely oriented faces";
  // Genus 0 (no tunnels through nose or ears): Euler characteristic V - E + F = 2.
  EXPECT_EQ(long(m.num_vertices()) - long(directed.size() / 2) + long(m.num_faces()), 2);
  const perm::HeadMeasurements meas = head().measure();
  EXPECT_GT(meas.volume, 0.003) << "volume must be positive (outward normals): " << meas.volume;
}

TEST(Head, AdultProportions) {
  const perm::HeadMeasurements m = head().measure();
  SCOPED_TRACE(m.to_string());
  EXPECT_GE(m.head_length, 0.19); EXPECT_LE(m.head_length, 0.20);
  EXPECT_GE(m.head_breadth, 0.145); EXPECT_LE(m.head_breadth, 0.156);
  EXPECT_GE(m.head_height, 0.22); EXPECT_LE(m.head_height, 0.235);
  EXPECT_GE(m.face_width, 0.13); EXPECT_LE(m.face_width, 0.14);
  EXPECT_GE(m.ear_to_ear, 0.14); EXPECT_LE(m.ear_to_ear, 0.15);
  EXPECT_GE(m.neck_circumference, 0.33); EXPECT_LE(m.neck_circumference, 0.38);
  EXPECT_GE(m.scalp_area, 0.055); EXPECT_LE(m.scalp_area, 0.070);
}

TEST(Head, MirrorSymmetricImplicit) {
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(-0.12f, 0.12f);
  for (int i = 0; i < 1000; ++i) {
    const float p[3] = {u(rng), u(rng), u(rng)}, q[3] = {-p[0], p[1], p[2]};
    EXPECT_EQ(perm::head_implicit(p), perm::head_implicit(q));
  }
}

TEST(ScalpMap, MatchesOfficialReferenceValueInOurFrame) {
  // PERM_REFERENCE §5.6 root 0, official frame (cm): (5.28698, 11.5882, -3.4982), c = (0, 0, -4.7434865)
  // -> (u, v, w) = (0.432042, 0.483760, 12.798018 cm). Ours = (x_o, -z_o, y_o) / 100.
  const float p[3] = {0.0528698f, 0.034982f, 0.115882f};
  const float c[3] = {0.0f, 0.047434865f, 0.0f};
  float uvw[3];
  perm::cartesian_to_spherical(p, 1, c, uvw);
  EXPECT_NEAR(uvw[0], 0.432042f, 2e-5f);
  EXPECT_NEAR(uvw[1], 0.483760f, 2e-5f);
  EXPECT_NEAR(uvw[2], 0.12798018f, 1e-6f);
}

TEST(ScalpMap, UvwRoundTripIsExact) {
  std::mt19937 rng(2);
  std::uniform_real_distribution<float> d(-0.1f, 0.1f);
  std::vector<float> p(3000), uvw(3000), q(3000);
  for (size_t i = 0; i < 1000; ++i) {
    p[3 * i] = d(rng); p[3 * i + 1] = d(rng); p[3 * i + 2] = 0.02f + std::fabs(d(rng));  // above the centroid
  }
  perm::cartesian_to_spherical(p.data(), 1000, head().centroid(), uvw.data());
  perm::spherical_to_cartesian(uvw.data(), 1000, head().centroid(), q.data());
  for (size_t i = 0; i < 3000; ++i) EXPECT_NEAR(p[i], q[i], 2e-6f) << i;
}

TEST(ScalpMap, UvToRayCastToUvRoundTripOnScalp) {
  const perm::Head& h = head();
  const perm::RootSet roots = h.sample_roots(500, 11);
  std::vector<float> uvw(roots.size() * 3), uv(roots.size() * 2), back(roots.size() * 3), uvw2(roots.size() * 3);
  perm::cartesian_to_spherical(roots.positions.data(), roots.size(), h.centroid(), uvw.data());
  for (size_t i = 0; i < roots.size(); ++i) { uv[2 * i] = uvw[3 * i]; uv[2 * i + 1] = uvw[3 * i + 1]; }
  std::vector<uint8_t> hit(roots.size());
  std::vector<int32_t> face(roots.size());
  EXPECT_EQ(h.uv_to_points(uv.data(), roots.size(), back.data(), hit.data(), face.data()), 0u);
  for (size_t i = 0; i < roots.size(); ++i) {
    ASSERT_TRUE(hit[i]);
    EXPECT_TRUE(h.is_scalp_face(face[i])) << "ray to a scalp point hit a non-scalp face first";
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(back[3 * i + k], roots.positions[3 * i + k], 2e-5f);
  }
  perm::cartesian_to_spherical(back.data(), roots.size(), h.centroid(), uvw2.data());
  for (size_t i = 0; i < roots.size(); ++i) {
    EXPECT_NEAR(uvw2[3 * i], uvw[3 * i], 1e-5f);
    EXPECT_NEAR(uvw2[3 * i + 1], uvw[3 * i + 1], 1e-5f);
  }
  // A direction the map cannot express is reported as a miss, never silently.
  const float out_of_domain[2] = {0.0f, 0.5f};
  float xyz[3];
  uint8_t ok = 1;
  EXPECT_EQ(h.uv_to_points(out_of_domain, 1, xyz, &ok), 1u);
  EXPECT_EQ(ok, 0);
  EXPECT_TRUE(std::isnan(xyz[0]));
}

TEST(ScalpMap, RescaleAndTexelConventions) {
  const perm::ScalpBounds b;  // official defaults
  const float uv[4] = {0.1870f, 0.8047f, 0.0f, 1.0f};
  float uvh[4], back[2];
  perm::rescale_uv(uv, 2, b, uvh);
  EXPECT_NEAR(uvh[0], 0.0f, 1e-6f);
  EXPECT_NEAR(uvh[1], 1.0f, 1e-6f);
  EXPECT_EQ(uvh[2], 0.0f);  // clamped
  EXPECT_EQ(uvh[3], 1.0f);
  const float half[2] = {0.5f, 0.5f};
  perm::unrescale_uv(half, 1, b, back);
  EXPECT_NEAR(back[0], 0.1870f + 0.5f * 0.6148f, 1e-6f);
  EXPECT_EQ(perm::texel_to_uv(0, 256), 0.0f);
  EXPECT_EQ(perm::texel_to_uv(255, 256), 1.0f);
  EXPECT_EQ(perm::uv_to_texel(0.398571f, 256), 102);  // §5.6 root 0 column
  EXPECT_EQ(perm::uv_to_texel(0.204806f, 256), 52);   // and row
  for (int j = 0; j < 256; ++j) EXPECT_EQ(perm::uv_to_texel(perm::texel_to_uv(j, 256), 256), j);
  EXPECT_EQ(perm::uv_to_texel(-3.0f, 256), 0);
  EXPECT_EQ(perm::uv_to_texel(NAN, 256), 0);
}

TEST(Bvh, RaycastAgreesWithBruteForce) {
  const perm::Head& h = head();
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> u(-1, 1);
  int hits = 0;
  for (int i = 0; i < 200; ++i) {
    float o[3] = {0.3f * u(rng), 0.3f * u(rng), 0.3f * u(rng)};
    if (i % 2) { o[0] *= 0.1f; o[1] *= 0.1f; o[2] *= 0.1f; }  // half of them start inside the head
    float d[3] = {u(rng), u(rng), u(rng)};
    const perm::RayHit r = h.bvh().raycast(o, d);
    const float t = brute_raycast(h.mesh(), o, d);
    if (std::isinf(t)) {
      EXPECT_FALSE(r.hit()) << i;
    } else {
      ASSERT_TRUE(r.hit()) << i;
      EXPECT_NEAR(r.t, t, 1e-5f * std::max(1.0f, t)) << i;
      ++hits;
    }
  }
  EXPECT_GT(hits, 100);
}

TEST(Bvh, SignedDistanceSignAndGridAccuracy) {
  const perm::Head& h = head();
  const float inside[3] = {0, 0, 0.05f}, outside[3] = {0, 0, 0.5f}, neck[3] = {0, 0.02f, -0.12f};
  EXPECT_LT(h.bvh().signed_distance(inside), -0.05f);
  EXPECT_LT(h.bvh().signed_distance(neck), -0.03f);
  EXPECT_NEAR(h.bvh().signed_distance(outside), 0.5f - 0.131f, 0.01f);
  // Points near the surface: a normal offset of +-2 mm gives the sign of the offset.
  const perm::RootSet roots = h.sample_roots(300, 3);
  const perm::SdfGrid& grid = h.sdf_grid();
  double max_err = 0;
  for (size_t i = 0; i < roots.size(); ++i)
    for (float s : {-0.002f, 0.002f, 0.006f}) {
      float p[3];
      for (int k = 0; k < 3; ++k) p[k] = roots.positions[3 * i + k] + s * roots.normals[3 * i + k];
      const float exact = h.bvh().signed_distance(p);
      EXPECT_EQ(exact < 0, s < 0) << "sign at offset " << s;
      float g[3];
      const float approx = grid.sample(p, g);
      max_err = std::max(max_err, double(std::fabs(approx - exact)));
      if (s > 0.005f) {  // the gradient points away from the head
        const float* n = &roots.normals[3 * i];
        const float gn = std::sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
        EXPECT_GT((g[0] * n[0] + g[1] * n[1] + g[2] * n[2]) / gn, 0.5f);
      }
    }
  EXPECT_LT(max_err, 1e-3) << "SDF grid error near the scalp";
  // Random points within 1 cm of the whole surface.
  std::mt19937 rng(9);
  std::uniform_real_distribution<float> u(-0.15f, 0.15f);
  int n = 0;
  double err = 0;
  while (n < 400) {
    const float p[3] = {u(rng), u(rng) - 0.01f, u(rng)};
    const float exact = h.bvh().signed_distance(p);
    if (std::fabs(exact) > 0.01f) continue;
    err = std::max(err, double(std::fabs(grid.sample(p) - exact)));
    ++n;
  }
  EXPECT_LT(err, 1.5e-3);
}

TEST(Roots, CountDeterminismAndOnScalp) {
  const perm::Head& h = head();
  const perm::RootSet a = h.sample_roots(2000, 42), b = h.sample_roots(2000, 42), c = h.sample_roots(2000, 43);
  ASSERT_EQ(a.size(), 2000u);
  EXPECT_EQ(a.positions, b.positions);
  EXPECT_NE(a.positions, c.positions);
  for (size_t i = 0; i < a.size(); ++i) {
    const perm::ClosestPoint cp = h.bvh().closest_point(&a.positions[3 * i]);
    EXPECT_LT(cp.distance, 1e-6f);
    const float* n = &a.normals[3 * i];
    EXPECT_NEAR(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], 1.0f, 1e-4f);
    EXPECT_TRUE(perm::in_scalp_region(&a.positions[3 * i]) || cp.distance < 1e-6f);
  }
  EXPECT_THROW(h.sample_roots(0), std::invalid_argument);
}

TEST(Roots, PoissonMinimumSpacing) {
  const perm::Head& h = head();
  float spacing = 0;
  const perm::RootSet r = h.sample_roots(3000, 1, true, nullptr, &spacing);
  ASSERT_EQ(r.size(), 3000u);
  EXPECT_GT(spacing, 0.5f * std::sqrt(float(h.scalp_area()) / 3000));
  float min_d2 = INFINITY;
  for (size_t i = 0; i < r.size(); ++i)
    for (size_t j = i + 1; j < r.size(); ++j) {
      float d2 = 0;
      for (int k = 0; k < 3; ++k) d2 += (r.positions[3 * i + k] - r.positions[3 * j + k]) * (r.positions[3 * i + k] - r.positions[3 * j + k]);
      min_d2 = std::min(min_d2, d2);
    }
  EXPECT_GE(std::sqrt(min_d2), spacing * 0.9999f);
}

TEST(Scalp, UvsDoNotOverlap) {
  const perm::Mesh s = head().scalp_mesh();
  ASSERT_EQ(s.num_faces(), head().num_scalp_faces());
  for (float x : s.uvs) { EXPECT_GT(x, 0.0f); EXPECT_LT(x, 1.0f); }
  // Rasterise every uv triangle on a 1024^2 grid of sample points: no point may be strictly inside two.
  const int R = 1024;
  std::vector<uint8_t> cover(size_t(R) * R, 0);
  size_t overlaps = 0;
  int orientation = 0;
  for (size_t f = 0; f < s.num_faces(); ++f) {
    const float* a = &s.uvs[2 * s.face_uvs[3 * f]];
    const float* b = &s.uvs[2 * s.face_uvs[3 * f + 1]];
    const float* c = &s.uvs[2 * s.face_uvs[3 * f + 2]];
    const double area = (double(b[0]) - a[0]) * (double(c[1]) - a[1]) - (double(b[1]) - a[1]) * (double(c[0]) - a[0]);
    const int sgn = area > 0 ? 1 : -1;
    if (orientation == 0) orientation = sgn;
    EXPECT_EQ(sgn, orientation) << "uv triangle " << f << " is flipped, at " << s.vertices[3 * s.faces[3 * f]] << " "
                                << s.vertices[3 * s.faces[3 * f] + 1] << " " << s.vertices[3 * s.faces[3 * f] + 2];
    const int x0 = std::max(0, int(std::floor(std::min({a[0], b[0], c[0]}) * R))), x1 = std::min(R - 1, int(std::ceil(std::max({a[0], b[0], c[0]}) * R)));
    const int y0 = std::max(0, int(std::floor(std::min({a[1], b[1], c[1]}) * R))), y1 = std::min(R - 1, int(std::ceil(std::max({a[1], b[1], c[1]}) * R)));
    for (int y = y0; y <= y1; ++y)
      for (int x = x0; x <= x1; ++x) {
        const double px = (x + 0.5) / R, py = (y + 0.5) / R;
        auto edge = [&](const float* p, const float* q) {
          return ((double(q[0]) - p[0]) * (py - p[1]) - (double(q[1]) - p[1]) * (px - p[0])) * sgn;
        };
        const double eps = 1e-9;
        if (edge(a, b) > eps && edge(b, c) > eps && edge(c, a) > eps && cover[size_t(y) * R + x]++) ++overlaps;
      }
  }
  EXPECT_EQ(overlaps, 0u);
}

TEST(Scalp, MaskIsSymmetricAndCoversTheScalp) {
  const perm::Image m = head().scalp_mask(128);
  ASSERT_EQ(m.width, 128);
  ASSERT_EQ(m.channels, 1);
  size_t white = 0;
  for (int r = 0; r < 128; ++r)
    for (int c = 0; c < 128; ++c) {
      EXPECT_EQ(m.pixels[r * 128 + c], m.pixels[r * 128 + 127 - c]);
      white += m.pixels[r * 128 + c] == 255;
    }
  EXPECT_GT(white, size_t(0.5 * 128 * 128));
  // Roots restricted by the mask all fall on white texels.
  const perm::RootSet r = head().sample_roots(500, 4, false, &m);
  for (size_t i = 0; i < r.size(); ++i) {
    float uvw[3], uvh[2];
    perm::cartesian_to_spherical(&r.positions[3 * i], 1, head().centroid(), uvw);
    perm::rescale_uv(uvw, 1, head().scalp_bounds(), uvh);
    EXPECT_EQ(m.pixels[perm::uv_to_texel(uvh[1], 128) * 128 + perm::uv_to_texel(uvh[0], 128)], 255);
  }
}

TEST(Assets, CommittedHeadMatchesTheGenerator) {
  const std::string dir = std::string(PERM_ASSETS_DIR) + "/head";
  ASSERT_TRUE(std::filesystem::exists(dir + "/head.json")) << "run `perm head --out-dir assets/head`";
  const perm::Head loaded = perm::Head::load(dir);
  const perm::Head& fresh = head();
  EXPECT_EQ(loaded.mesh().vertices, fresh.mesh().vertices) << "assets/head is stale: regenerate with `perm head`";
  EXPECT_EQ(loaded.mesh().faces, fresh.mesh().faces);
  EXPECT_EQ(loaded.num_scalp_faces(), fresh.num_scalp_faces());
  for (int k = 0; k < 3; ++k) EXPECT_EQ(loaded.centroid()[k], fresh.centroid()[k]);
  EXPECT_EQ(loaded.scalp_bounds().u_min, fresh.scalp_bounds().u_min);
  EXPECT_EQ(loaded.scalp_bounds().v_max, fresh.scalp_bounds().v_max);
  const perm::Mesh scalp = perm::read_mesh_obj(dir + "/scalp.obj");
  EXPECT_EQ(scalp.num_faces(), fresh.num_scalp_faces());
  const perm::Image mask = perm::read_png(dir + "/scalp_mask.png");
  EXPECT_EQ(mask.pixels, fresh.scalp_mask(256).pixels);
}

TEST(Assets, LoadRejectsBrokenJson) {
  const auto dir = std::filesystem::temp_directory_path() / "perm_test_head_bad";
  std::filesystem::create_directories(dir);
  perm::write_mesh_obj((dir / "head.obj").string(), head().mesh());
  std::ofstream((dir / "head.json").string()) << "{\"centroid\": [0, 0], \"scalp_bounds\": [0.2, 0.8, 0.4, 0.8]}";
  try {
    perm::Head::load(dir.string());
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("centroid"), std::string::npos) << e.what();
  }
}
