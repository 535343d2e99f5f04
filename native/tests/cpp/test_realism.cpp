// Per-strand realism measures (perm/train/realism.h) on strands whose answers are known in closed form.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "perm/train/realism.h"

namespace {

using perm::Strands;
using perm::train::StrandMeasures;

enum { kLength, kStraightness, kCurvature, kCurvatureCv, kWavelength, kDroop, kRootTilt };

// A helix hanging down from the origin: radius r, pitch (drop per turn) h, `turns` turns, n points.
std::vector<float> helix(double r, double h, double turns, int n) {
  std::vector<float> p;
  for (int i = 0; i < n; ++i) {
    const double t = turns * 2 * M_PI * i / (n - 1);
    p.push_back(float(r * std::cos(t) - r));
    p.push_back(float(r * std::sin(t)));
    p.push_back(float(-h * t / (2 * M_PI)));
  }
  return p;
}

}  // namespace

TEST(Realism, AStraightHangingStrandMeasuresAsStraight) {
  Strands s;
  std::vector<float> p;
  for (int i = 0; i < 100; ++i) p.insert(p.end(), {0.f, 0.f, -0.002f * float(i)});
  s.add_strand(p.data(), 100);
  StrandMeasures m;
  m.add(s, nullptr);
  ASSERT_EQ(m.size(), 1u);
  EXPECT_NEAR(m.values[kLength][0], 0.198, 1e-6);
  EXPECT_NEAR(m.values[kStraightness][0], 1.0, 1e-9);
  EXPECT_NEAR(m.values[kCurvature][0], 0.0, 1e-3);
  EXPECT_NEAR(m.values[kWavelength][0], 2 * 0.198, 1e-6) << "a strand without curls gets twice its arc";
  EXPECT_NEAR(m.values[kDroop][0], 1.0, 1e-9);
  EXPECT_TRUE(std::isnan(m.values[kRootTilt][0])) << "no head given: no tilt";
}

TEST(Realism, AHelixGivesItsCurvatureAndWavelength) {
  const double r = 0.01, h = 0.03, turns = 5;
  const std::vector<float> p = helix(r, h, turns, 400);
  Strands s;
  s.add_strand(p.data(), 400);
  StrandMeasures m;
  m.add(s, nullptr);
  ASSERT_EQ(m.size(), 1u);
  const double c = h / (2 * M_PI), kappa = r / (r * r + c * c);  // a helix's curvature
  const double arc = turns * 2 * M_PI * std::sqrt(r * r + c * c);
  EXPECT_NEAR(m.values[kLength][0], arc, 1e-3 * arc);
  EXPECT_NEAR(m.values[kCurvature][0], kappa, 0.01 * kappa);
  EXPECT_LT(m.values[kCurvatureCv][0], 0.01) << "constant curvature along a helix";
  // One curl period per turn: the wavelength is the arc of one turn (within the sign-change count's rounding).
  EXPECT_NEAR(m.values[kWavelength][0], arc / turns, 0.15 * arc / turns);
  EXPECT_NEAR(m.values[kStraightness][0], turns * h / arc, 0.02);
  EXPECT_NEAR(m.values[kDroop][0], 1.0, 1e-9) << "a hanging helix always descends";
}

TEST(Realism, WassersteinIsTheShiftBetweenShiftedSamples) {
  std::mt19937 gen(3);
  std::normal_distribution<double> g(0.0, 1.0);
  std::vector<double> a(5000), b(7000);
  for (double& x : a) x = g(gen);
  for (double& x : b) x = g(gen) + 0.5;
  EXPECT_NEAR(perm::train::wasserstein1(a, b), 0.5, 0.05);
  EXPECT_NEAR(perm::train::wasserstein1(a, a), 0.0, 1e-12);
  EXPECT_TRUE(std::isnan(perm::train::wasserstein1({}, a)));
}

TEST(Realism, CompareNormalisesByTheDataSpreadAndGivesAFloor) {
  std::mt19937 gen(4);
  std::normal_distribution<double> g(0.0, 1.0);
  StrandMeasures model, data, other;
  for (int k = 0; k < StrandMeasures::kCount; ++k)
    for (int i = 0; i < 4000; ++i) {
      data.values[size_t(k)].push_back(g(gen));
      other.values[size_t(k)].push_back(g(gen));
      model.values[size_t(k)].push_back(2.0 * g(gen) + 1.0);
    }
  const perm::train::RealismStage st = perm::train::compare_strands("full model", model, data, other);
  ASSERT_EQ(st.rows.size(), size_t(StrandMeasures::kCount));
  const double iqr = 2 * 0.6745;  // of N(0, 1)
  for (const auto& r : st.rows) {
    EXPECT_NEAR(r.data_median, 0.0, 0.06) << r.measure;
    EXPECT_NEAR(r.model_median, 1.0, 0.1) << r.measure;
    // W1(N(1, 4), N(0, 1)) = E|X + 1|, X ~ N(0, 1): 2 φ(1) + 1 (2Φ(1) - 1) = 1.166
    EXPECT_NEAR(r.w1_norm, 1.166 / iqr, 0.08) << r.measure;
    EXPECT_LT(r.floor_norm, 0.1) << r.measure << ": two samples of one distribution";
  }
}
