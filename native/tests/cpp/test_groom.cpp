// The groom engine: determinism, validation, physical plausibility and parameter -> output invariants.
// Runs on the analytic sphere environment (the head-mesh environment is tested where it is built).
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include <nlohmann/json.hpp>

#include "perm/groom.h"
#include "perm/hair.h"

using namespace perm;
using namespace perm::groom;

namespace {

// Roots on the upper part of a sphere (the "scalp"), with outward normals.
RootSet sphere_roots(size_t n, float radius, unsigned seed = 7) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> g;
  RootSet r;
  while (r.size() < n) {
    float d[3] = {g(rng), g(rng), g(rng)};
    const float l = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    for (float& v : d) v /= l;
    // Scalp: above the ears, not the face (the face looks toward -Y): the front hairline at a polar angle of
    // about 0.75 rad, as on our head (the natural fall's source point sits on the forehead below it).
    if (d[2] < 0.05f || (d[1] < -0.45f && d[2] < 0.73f)) continue;
    for (int k = 0; k < 3; ++k) r.positions.push_back(radius * d[k]), r.normals.push_back(d[k]);
  }
  return r;
}

}  // namespace

TEST(Groom, SameSeedSameBitsAndRootsAreIndependent) {
  const Environment env = sphere_environment();
  const RootSet roots = sphere_roots(300, env.radius);
  const Style s = sample_style(11);
  const Strands a = grow(s, env, roots, {});
  const Strands b = grow(s, env, roots, {});
  EXPECT_TRUE(a == b);
  // Growing a subset gives the same strands for those roots: a strand is a function of its root only.
  RootSet sub;
  sub.positions.assign(roots.positions.begin() + 30, roots.positions.begin() + 60);
  sub.normals.assign(roots.normals.begin() + 30, roots.normals.begin() + 60);
  const Strands c = grow(s, env, sub, {});
  for (size_t k = 0; k < c.points.size(); ++k) ASSERT_EQ(c.points[k], a.points[3 * 100 * 10 + k]);
  const Strands d = grow(sample_style(12), env, roots, {});
  EXPECT_FALSE(a == d);
}

TEST(Groom, PriorStylesAreValidAndPenetrationIsBounded) {
  const Environment env = sphere_environment();
  const RootSet roots = sphere_roots(400, env.radius);
  for (uint64_t seed = 0; seed < 24; ++seed) {
    const Style s = sample_style(seed);
    EXPECT_NO_THROW(validate(s));
    std::vector<uint8_t> hair;
    const Strands st = grow(s, env, roots, {}, &hair);
    ASSERT_EQ(st.uniform_size(), 100u);
    const GroomStats gs = groom_stats(st, hair, env);
    EXPECT_LE(gs.penetration_rate, 0.001) << "seed " << seed << " family " << family_name(s.family);
    for (float v : st.points) ASSERT_TRUE(std::isfinite(v));
  }
}

TEST(Groom, StrandsStartAtTheirRootsAndHaveTheRequestedLength) {
  const Environment env = sphere_environment();
  const RootSet roots = sphere_roots(200, env.radius);
  Style s = sample_style(3, Family::long_straight);
  s.local = sample_local(3, 1);
  s.local.length_jitter = 0;
  s.global.length_top = s.global.length_front = s.global.length_side = s.global.length_back = 0.3f;
  const Strands st = grow(s, env, roots, {});
  for (size_t i = 0; i < st.num_strands(); ++i) {
    for (int d = 0; d < 3; ++d) ASSERT_EQ(st.strand(i)[d], roots.positions[3 * i + d]);
    EXPECT_NEAR(strand_length(st, i), 0.3f, 0.03f) << "strand " << i;
  }
  // Curls coil the centreline, not the strand: a curly strand keeps its length too.
  for (int type = 3; type <= 6; ++type) {
    s.local = sample_local(7, type);
    s.local.length_jitter = 0, s.local.frizz = 0, s.local.flyaway_fraction = 0, s.local.clump = 0;
    const Strands c = grow(s, env, roots, {});
    double mean = 0;
    for (size_t i = 0; i < c.num_strands(); ++i) mean += strand_length(c, i);
    mean /= double(c.num_strands());
    EXPECT_NEAR(mean, 0.3, 0.045) << "curl type " << type;
  }
}

TEST(Groom, StraightHairHasNearZeroCurvatureVarianceAndCurlsRaiseCurvature) {
  const Environment env = sphere_environment();
  const RootSet roots = sphere_roots(200, env.radius);
  Style s = sample_style(5, Family::layered);
  std::vector<GroomStats> by_type;
  for (int type = 1; type <= 6; ++type) {
    s.local = sample_local(5, type);
    s.local.frizz = 0, s.local.flyaway_fraction = 0;
    std::vector<uint8_t> hair;
    const Strands st = grow(s, env, roots, {}, &hair);
    by_type.push_back(groom_stats(st, hair, env));
    RecordProperty("curvature_mean_type_" + std::to_string(type), std::to_string(by_type.back().curvature_mean));
  }
  // Type I: only the bends of combing and gravity (hair from the top runs back over the head, following its
  // curvature, 1/r = 10 1/m here, before it turns down: curvature std under 28 1/m). Curls are helices of
  // centimetre radius: mean curvature far above, rising with the type.
  EXPECT_LT(by_type[0].curvature_std, 28.0) << "type I";
  EXPECT_LT(by_type[0].curvature_std, 0.35 * by_type[2].curvature_mean) << "type I spread vs type III curls";
  EXPECT_LT(by_type[0].curvature_mean, 10.0) << "type I";
  EXPECT_GT(by_type[2].curvature_mean, 4 * by_type[0].curvature_mean) << "type III vs I";
  EXPECT_GT(by_type[3].curvature_mean, by_type[2].curvature_mean) << "type IV vs III";
  EXPECT_GT(by_type[4].curvature_mean, by_type[3].curvature_mean) << "type V vs IV";
}

// Smooth texture models average neighbouring strands. Where the comb direction reverses between neighbours
// (a source point of the fall on the scalp, a hard switch at a part line) the average of opposite strands is
// an upright one: the crown tuft of issue 5. The fall's only singular point is off the scalp and part lines
// change side over a band, so neighbouring roots (< 8 mm apart) never point in opposite directions. Fringes
// are left out: a fringe combed forward over a fall combed back must turn somewhere.
TEST(Groom, NeighbouringStrandsNeverPointInOppositeDirections) {
  const Environment env = sphere_environment();
  const RootSet roots = sphere_roots(2500, env.radius);
  const size_t n = roots.size();
  int styles = 0;
  for (uint64_t seed = 0; seed < 40 && styles < 12; ++seed) {
    Style s = sample_style(seed);
    if (s.global.fringe > 0) continue;
    ++styles;
    std::vector<uint8_t> hair;
    const Strands st = grow(s, env, roots, {}, &hair);
    // Initial direction in the tangent plane: 3 points (a few mm) along the strand.
    std::vector<float> dir(3 * n, 0.f);
    for (size_t i = 0; i < n; ++i) {
      const float* p = st.strand(i);
      const float* nn = &roots.normals[3 * i];
      float d[3], dn = 0, l = 0;
      for (int k = 0; k < 3; ++k) d[k] = p[9 + k] - p[k], dn += d[k] * nn[k];
      for (int k = 0; k < 3; ++k) d[k] -= dn * nn[k], l += d[k] * d[k];
      l = std::sqrt(l);
      if (l > 1e-6f)
        for (int k = 0; k < 3; ++k) dir[3 * i + k] = d[k] / l;
    }
    size_t pairs = 0, reversed = 0;
    for (size_t i = 0; i < n; ++i)
      for (size_t j = i + 1; j < n; ++j) {
        if (!hair[i] || !hair[j]) continue;
        float d2 = 0, dot = 0;
        for (int k = 0; k < 3; ++k) {
          const float e = roots.positions[3 * i + k] - roots.positions[3 * j + k];
          d2 += e * e, dot += dir[3 * i + k] * dir[3 * j + k];
        }
        if (d2 > 0.008f * 0.008f) continue;
        ++pairs, reversed += dot < -0.3f;
      }
    ASSERT_GT(pairs, 1000u) << "seed " << seed;
    EXPECT_LT(double(reversed), 5e-4 * double(pairs))
        << "seed " << seed << " (" << family_name(s.family) << "): " << reversed << " of " << pairs
        << " neighbouring pairs point in opposite directions";
  }
  EXPECT_GE(styles, 8);
}

TEST(Groom, LeftPartingCombsAwayFromAPartOnTheLeft) {
  const Environment env = sphere_environment();
  const RootSet roots = sphere_roots(2000, env.radius);
  Style s = sample_style(9, Family::side_part);
  s.global.parting = Parting::left;  // the character's left is +X (the face looks toward -Y)
  s.global.parting_offset = 0.035f;
  s.global.comb_back = 0, s.global.whorl = 0, s.global.fringe = 0;
  const Strands st = grow(s, env, roots, {});
  // On top of the head, between the midline and the part, hair goes toward -X (away from the part);
  // beyond the part it goes toward +X.
  int toward_minus = 0, between = 0, toward_plus = 0, beyond = 0;
  for (size_t i = 0; i < st.num_strands(); ++i) {
    const float* p = st.strand(i);
    if (p[2] < 0.8f * env.radius || p[1] > 0.02f) continue;  // top front
    const float dx = p[3 * 10] - p[0];
    if (p[0] > 0.005f && p[0] < 0.03f) ++between, toward_minus += dx < 0;
    if (p[0] > 0.04f) ++beyond, toward_plus += dx > 0;
  }
  ASSERT_GT(between, 5);
  ASSERT_GT(beyond, 5);
  EXPECT_GT(toward_minus, 0.8 * between);
  EXPECT_GT(toward_plus, 0.8 * beyond);
}

TEST(Groom, BaldPatternsAndBobCut) {
  const Environment env = sphere_environment();
  const RootSet roots = sphere_roots(1000, env.radius);
  Style s = sample_style(4, Family::receding);
  s.global.bald_crown = 0.6f;
  std::vector<uint8_t> hair;
  const Strands grown = grow(s, env, roots, {}, &hair);
  const GroomStats gs = groom_stats(grown, hair, env);
  EXPECT_GT(gs.bald_fraction, 0.05);
  EXPECT_LT(gs.bald_fraction, 0.9);
  Style bob = sample_style(4, Family::bob);
  bob.local = sample_local(4, 1);
  bob.global.cut_slope = 0;
  const Strands b = grow(bob, env, roots, {});
  const float z_cut = bob.global.cut_height;
  for (size_t i = 0; i < b.num_strands(); ++i)
    EXPECT_GE(b.strand(i)[3 * 99 + 2], z_cut - 0.02f) << "strand " << i << " hangs below the bob's cut line";
}

TEST(Groom, BadParametersAreRejectedWithTheFieldName) {
  Style s = sample_style(1);
  s.global.length_back = -0.1f;
  try {
    validate(s);
    FAIL() << "negative length accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("length_back"), std::string::npos) << e.what();
  }
  s = sample_style(1);
  s.local.curl_type = 7;
  EXPECT_THROW(validate(s), std::invalid_argument);
  s = sample_style(1);
  s.global.gravity = NAN;
  EXPECT_THROW(validate(s), std::invalid_argument);
  EXPECT_THROW(sample_local(1, 0), std::invalid_argument);
  EXPECT_THROW(family_from_name("mullet"), std::invalid_argument);
}

TEST(Groom, StyleJsonRoundTrip) {
  for (uint64_t seed = 0; seed < 10; ++seed) {
    const Style s = sample_style(seed);
    const Style t = style_from_json(to_json(s));
    EXPECT_EQ(to_json(s), to_json(t));
    EXPECT_EQ(s.family, t.family);
    EXPECT_EQ(s.local.curl_type, t.local.curl_type);
  }
  EXPECT_THROW(style_from_json("{\"global\": {\"lift\": \"high\"}}"), std::invalid_argument);
  EXPECT_THROW(style_from_json("{not json"), std::invalid_argument);
}

// Every field of a style file that has the wrong type is named in the error (not a bare json type_error).
TEST(Groom, StyleJsonErrorsNameTheField) {
  const nlohmann::json base = nlohmann::json::parse(to_json(sample_style(3)));
  std::vector<std::pair<std::string, std::string>> fields;  // (section or "", key)
  for (auto it = base.begin(); it != base.end(); ++it) {
    if (it.value().is_object())
      for (auto f = it.value().begin(); f != it.value().end(); ++f) fields.push_back({it.key(), f.key()});
    else
      fields.push_back({"", it.key()});
  }
  ASSERT_GT(fields.size(), 20u);
  for (const auto& [section, key] : fields)
    for (const nlohmann::json& wrong : {nlohmann::json("x"), nlohmann::json(nullptr), nlohmann::json::array({1, 2}),
                                        nlohmann::json(-1.5)}) {
      nlohmann::json j = base;
      (section.empty() ? j[key] : j[section][key]) = wrong;
      try {
        style_from_json(j.dump());
      } catch (const std::invalid_argument& e) {
        const std::string msg = e.what();
        EXPECT_NE(msg.find(key), std::string::npos) << section << "." << key << " = " << wrong.dump() << ": " << msg;
        EXPECT_EQ(msg.find("json.exception"), std::string::npos) << msg;
        continue;
      }
      // accepted: only a number in range for a numeric field can be (-1.5 for cut heights and the like)
      EXPECT_TRUE(wrong.is_number()) << section << "." << key << " accepted " << wrong.dump();
    }
  EXPECT_THROW(style_from_json("[1, 2]"), std::invalid_argument);
  EXPECT_THROW(style_from_json("{\"global\": 3}"), std::invalid_argument);
}
