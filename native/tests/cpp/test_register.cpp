// Hair on any head (perm/register.h): our head registered onto transformed, reshaped and broken copies of itself.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "perm/bvh.h"
#include "perm/register.h"
#include "perm/scalp.h"

namespace {

using perm::Head;
using perm::Mesh;
using perm::UserHead;

const Head& templ() {
  static const Head h = Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  return h;
}

// x' = s * Rz(deg) * x + t, every vertex.
Mesh transformed(const Mesh& m, double s, double deg, const double t[3], bool y_up = false) {
  Mesh out = m;
  const double a = deg * M_PI / 180, c = std::cos(a), sn = std::sin(a);
  for (size_t v = 0; v < m.num_vertices(); ++v) {
    const double x = m.vertices[3 * v], y = m.vertices[3 * v + 1], z = m.vertices[3 * v + 2];
    double p[3] = {s * (c * x - sn * y) + t[0], s * (sn * x + c * y) + t[1], s * z + t[2]};
    if (y_up) {  // +Z up, face -Y -> +Y up, face +Z: (x, y, z) -> (x, z, -y)
      const double q[3] = {p[0], p[2], -p[1]};
      std::copy(q, q + 3, p);
    }
    for (int k = 0; k < 3; ++k) out.vertices[3 * v + size_t(k)] = float(p[k]);
  }
  return out;
}

double dist(const float* a, const float* b) {
  return std::sqrt(double(a[0] - b[0]) * (a[0] - b[0]) + double(a[1] - b[1]) * (a[1] - b[1]) +
                   double(a[2] - b[2]) * (a[2] - b[2]));
}

// Straight strands of 20 points from template roots along their normals, 12 cm long.
std::vector<float> straight_strands(const perm::RootSet& r, size_t points) {
  std::vector<float> p;
  for (size_t i = 0; i < r.size(); ++i)
    for (size_t q = 0; q < points; ++q)
      for (int k = 0; k < 3; ++k)
        p.push_back(r.positions[3 * i + size_t(k)] + 0.12f * float(q) / float(points - 1) * r.normals[3 * i + size_t(k)]);
  return p;
}

}  // namespace

TEST(Register, AScaledRotatedCopyInCentimetresGivesTheTransformedHair) {
  const double t[3] = {5, -2, 10};
  const Mesh user = transformed(templ().mesh(), 120.0, 30.0, t);  // 1.2 x our head, in cm
  const UserHead h = UserHead::fit(user, templ());
  const perm::HeadRegistration& reg = h.registration();
  EXPECT_EQ(reg.units, "cm");
  EXPECT_EQ(reg.up, "z");
  EXPECT_NEAR(reg.to_user.scale, 120.0, 1.2);
  EXPECT_LT(reg.residual_median, 0.05) << reg.describe();  // 0.5 mm, in cm
  EXPECT_NEAR(h.scalp_area() / (120.0 * 120.0), templ().scalp_area(), 0.05 * templ().scalp_area());
  // Roots lie on the user's mesh; mapped to our head they land on it; hair carried back equals the transform of
  // the hair on our head (strands clear of the head, where no push-out acts), within 0.5 mm.
  const perm::RootSet roots = h.sample_roots(500, 3);
  const std::vector<float> troots = h.template_roots(roots.positions.data(), roots.size());
  for (size_t i = 0; i < roots.size(); ++i) {
    EXPECT_LT(h.bvh().closest_point(&roots.positions[3 * i]).distance, 1e-3) << "root " << i << " is off the mesh";
    EXPECT_LT(templ().bvh().closest_point(&troots[3 * i]).distance, 1e-5) << "template root " << i << " is off our head";
  }
  perm::RootSet tr;
  tr.positions = troots;
  tr.normals.resize(troots.size());
  for (size_t i = 0; i < roots.size(); ++i) {  // our head's outward normal there: the SDF gradient
    float g[3];
    templ().sdf_grid().sample(&troots[3 * i], g);
    const float l = std::sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
    for (int k = 0; k < 3; ++k) tr.normals[3 * i + size_t(k)] = g[k] / l;
  }
  const size_t P = 20;
  std::vector<float> strands = straight_strands(tr, P);
  const std::vector<float> ours = strands;
  h.carry_strands(strands.data(), roots.size(), P, roots.positions.data());
  double worst = 0;
  for (size_t i = 0; i < roots.size(); ++i)
    for (size_t q = 1; q < P; ++q) {
      float expect[3];
      reg.to_user.apply(&ours[3 * (i * P + q)], 1, expect);  // the similarity alone (the field is ~0 here)
      worst = std::max(worst, dist(&strands[3 * (i * P + q)], expect));
    }
  EXPECT_LT(worst, 0.06 + 0.05) << "cm: the carried hair is not the transformed hair";
  for (size_t i = 0; i < roots.size(); ++i) EXPECT_LT(dist(&strands[3 * i * P], &roots.positions[3 * i]), 1e-5);
}

// The facing hint only chooses among orientations that fit nearly as well: a wrong one (+X for a head that looks
// along -Y turned by 30 degrees) leaves a real head's registration as exact as the right one.
TEST(Register, AFacingHintNeverSpoilsAHead) {
  const double t[3] = {5, -2, 10};
  const Mesh user = transformed(templ().mesh(), 120.0, 30.0, t);
  for (const float hint_x : {1.f, 0.5f}) {
    perm::HeadFitOptions o;
    o.facing[0] = hint_x;                                    // +X: wrong
    if (hint_x != 1.f) o.facing[0] = float(std::sin(M_PI / 6)), o.facing[1] = float(-std::cos(M_PI / 6));  // right
    const UserHead h = UserHead::fit(user, templ(), o);
    const perm::Similarity& T = h.registration().to_user;
    EXPECT_NEAR(T.scale, 120.0, 1.2);
    // Rz(30) maps our front (0, -1, 0) to (sin 30, -cos 30, 0).
    const double face[3] = {T.R[1] * -1, T.R[4] * -1, T.R[7] * -1};
    EXPECT_GT(face[0] * std::sin(M_PI / 6) - face[1] * std::cos(M_PI / 6), std::cos(M_PI / 180)) << h.registration().describe();
    EXPECT_LT(h.registration().residual_median, 0.05) << h.registration().describe();
  }
}

TEST(Register, AYUpCopyInMillimetresIsFoundAsSuch) {
  const double t[3] = {0, 0, 0};
  const UserHead h = UserHead::fit(transformed(templ().mesh(), 1000.0, 0.0, t, true), templ());
  EXPECT_EQ(h.registration().units, "mm");
  EXPECT_EQ(h.registration().up, "y");
  EXPECT_LT(h.registration().residual_p95, 0.5);  // mm
}

TEST(Register, ReshapedHeadsFitWithinAMillimetre) {
  for (const auto& [sx, sy, sz] : {std::array<float, 3>{1.15f, 1.f, 1.f}, std::array<float, 3>{1.f, 1.12f, 0.95f},
                                   std::array<float, 3>{0.82f, 0.82f, 0.82f}}) {
    Mesh m = templ().mesh();
    for (size_t v = 0; v < m.num_vertices(); ++v) m.vertices[3 * v] *= sx, m.vertices[3 * v + 1] *= sy, m.vertices[3 * v + 2] *= sz;
    const UserHead h = UserHead::fit(m, templ());
    EXPECT_EQ(h.registration().units, "m");
    EXPECT_LT(h.registration().residual_p95, 0.001) << sx << " " << sy << " " << sz << ": " << h.registration().describe();
    // Strands pushed into the head come out of it: no point deeper than the SDF grid's error.
    const perm::RootSet roots = h.sample_roots(300, 1);
    std::vector<float> inward;
    for (size_t i = 0; i < roots.size(); ++i)
      for (size_t q = 0; q < 10; ++q)
        for (int k = 0; k < 3; ++k)
          inward.push_back(roots.positions[3 * i + size_t(k)] - 0.004f * float(q) * roots.normals[3 * i + size_t(k)]);
    // carry_strands maps from our head: hand it the template points of these user-frame strands.
    std::vector<float> tpts(inward.size());
    h.registration().to_user.apply_inverse(inward.data(), inward.size() / 3, tpts.data());
    h.carry_strands(tpts.data(), roots.size(), 10, roots.positions.data());
    size_t inside = 0;
    for (size_t i = 0; i < tpts.size() / 3; ++i) inside += h.sdf_grid().sample(&tpts[3 * i]) < -0.001f;
    EXPECT_EQ(inside, 0u) << "points left inside the head";
  }
}

TEST(Register, AFullBodyIsCutToItsHead) {
  Mesh m = templ().mesh();
  m.uvs.clear();
  m.face_uvs.clear();
  // A crude torso and legs under the head: boxes of 12 triangles.
  auto add_box = [&](float x0, float y0, float z0, float x1, float y1, float z1) {
    const int32_t b = int32_t(m.num_vertices());
    const float v[8][3] = {{x0, y0, z0}, {x1, y0, z0}, {x1, y1, z0}, {x0, y1, z0},
                           {x0, y0, z1}, {x1, y0, z1}, {x1, y1, z1}, {x0, y1, z1}};
    for (const auto& p : v) m.vertices.insert(m.vertices.end(), p, p + 3);
    const int32_t f[12][3] = {{0, 2, 1}, {0, 3, 2}, {4, 5, 6}, {4, 6, 7}, {0, 1, 5}, {0, 5, 4},
                              {1, 2, 6}, {1, 6, 5}, {2, 3, 7}, {2, 7, 6}, {3, 0, 4}, {3, 4, 7}};
    for (const auto& t : f)
      for (int k = 0; k < 3; ++k) m.faces.push_back(b + t[k]);
  };
  add_box(-0.2f, -0.12f, -0.85f, 0.2f, 0.12f, -0.17f);
  add_box(-0.15f, -0.1f, -1.6f, -0.03f, 0.1f, -0.85f);
  add_box(0.03f, -0.1f, -1.6f, 0.15f, 0.1f, -0.85f);
  const UserHead h = UserHead::fit(m, templ());
  EXPECT_TRUE(h.registration().body);
  EXPECT_NEAR(h.scalp_area(), templ().scalp_area(), 0.05 * templ().scalp_area());
}

TEST(Register, MeshesThatAreNoHeadAreRefusedNamingWhy) {
  auto message = [](const Mesh& m) {
    try {
      UserHead::fit(m, templ());
    } catch (const std::invalid_argument& e) {
      return std::string(e.what());
    }
    return std::string("accepted");
  };
  Mesh few;
  few.vertices = {0, 0, 0, 1, 0, 0, 0, 1, 0};
  few.faces = {0, 1, 2};
  EXPECT_NE(message(few).find("cannot be a head"), std::string::npos) << message(few);
  Mesh nan = templ().mesh();
  nan.vertices[7] = NAN;
  EXPECT_NE(message(nan).find("not finite"), std::string::npos) << message(nan);
  // A box of a head's size, 6 x 20 x 20 quads (a sphere passes: a round cartoon head is a head).
  Mesh box;
  const int n = 20;
  const float half = 0.1f;
  for (int axis = 0; axis < 3; ++axis)
    for (int sign = -1; sign <= 1; sign += 2) {
      const int32_t base = int32_t(box.num_vertices());
      for (int i = 0; i <= n; ++i)
        for (int j = 0; j <= n; ++j) {
          float p[3];
          p[axis] = float(sign) * half;
          p[(axis + 1) % 3] = -half + 2 * half * float(i) / float(n);
          p[(axis + 2) % 3] = -half + 2 * half * float(j) / float(n);
          box.vertices.insert(box.vertices.end(), p, p + 3);
        }
      for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) {
          const int32_t a = base + i * (n + 1) + j, b = a + 1, c = a + n + 1, d = c + 1;
          if (sign > 0)
            box.faces.insert(box.faces.end(), {a, c, d, a, d, b});
          else
            box.faces.insert(box.faces.end(), {a, d, c, a, b, d});
        }
    }
  const std::string s = message(box);
  EXPECT_NE(s.find("does not look like a head"), std::string::npos) << s;
  perm::HeadFitOptions bad;
  bad.skin_faces = {1, 0};
  try {
    UserHead::fit(templ().mesh(), templ(), bad);
    FAIL() << "a skin mask of the wrong size was accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("skin_faces"), std::string::npos);
  }
}

TEST(Register, AHeadDirectoryRoundTripsAndBadFilesAreNamed) {
  const double t[3] = {0.01, 0, 0};
  const UserHead h = UserHead::fit(transformed(templ().mesh(), 1.05, -12.0, t), templ());
  const std::string dir = (std::filesystem::temp_directory_path() / "perm_user_head_test").string();
  std::filesystem::remove_all(dir);
  h.save(dir);
  EXPECT_TRUE(UserHead::is_user_head_dir(dir));
  EXPECT_FALSE(UserHead::is_user_head_dir(std::string(PERM_ASSETS_DIR) + "/head"));
  const UserHead back = UserHead::load(dir, templ());
  const perm::RootSet a = h.sample_roots(200, 5), b = back.sample_roots(200, 5);
  EXPECT_EQ(a.positions, b.positions);
  EXPECT_EQ(h.template_roots(a.positions.data(), a.size()), back.template_roots(b.positions.data(), b.size()));
  EXPECT_EQ(h.scalp_faces(), back.scalp_faces());
  // A registration file of another kind is named.
  std::filesystem::copy_file(std::string(PERM_ASSETS_DIR) + "/models/codec.safetensors",
                             std::filesystem::path(dir) / "registration.safetensors",
                             std::filesystem::copy_options::overwrite_existing);
  try {
    UserHead::load(dir, templ());
    FAIL() << "a codec file loaded as a registration";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("registration.safetensors"), std::string::npos) << e.what();
  }
  std::filesystem::remove_all(dir);
}
