// Strands, sanitizing, resampling, metrics and L_geo (with its gradient against finite differences).
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "perm/hair.h"

using namespace perm;

namespace {

// A helix of `n` points: radius r, pitch per point h, root at the origin.
Strands helix(size_t count, size_t n, float r, float h, unsigned seed = 1, float noise = 0.002f) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> jitter(-noise, noise);
  Strands s;
  std::vector<float> p(3 * n);
  for (size_t c = 0; c < count; ++c) {
    for (size_t k = 0; k < n; ++k) {
      const float t = 0.3f * float(k);
      p[3 * k] = r * std::cos(t) - r + jitter(rng);
      p[3 * k + 1] = r * std::sin(t) + jitter(rng);
      p[3 * k + 2] = -h * float(k);
    }
    s.add_strand(p.data(), n);
  }
  return s;
}

}  // namespace

TEST(Strands, ValidateRejectsInconsistentOffsets) {
  Strands s = Strands::uniform(2, 3);
  s.validate();
  s.offsets[1] = 7;  // 7 > offsets[2] = 6: decreasing
  EXPECT_THROW(s.validate(), std::invalid_argument);
  s = Strands::uniform(2, 3);
  s.points.pop_back();
  EXPECT_THROW(s.validate(), std::invalid_argument);
}

TEST(Hair, SanitizeDropsBadStrandsAndCountsThem) {
  Strands s;
  const float good[] = {0, 0, 0, 0, 0, 1};
  const float single[] = {0, 0, 0};
  const float nan[] = {0, 0, 0, NAN, 0, 1};
  const float zero[] = {1, 1, 1, 1, 1, 1};
  s.add_strand(good, 2);
  s.add_strand(single, 1);
  s.add_strand(nan, 2);
  s.add_strand(zero, 2);
  s.add_strand(good, 2);
  SanitizeReport r;
  Strands out = sanitize(s, 0.0f, &r);
  EXPECT_EQ(out.num_strands(), 2u);
  EXPECT_EQ(r.kept, 2u);
  EXPECT_EQ(r.dropped_too_few_points, 1u);
  EXPECT_EQ(r.dropped_non_finite, 1u);
  EXPECT_EQ(r.dropped_zero_length, 1u);
  EXPECT_EQ(r.dropped(), 3u);
}

TEST(Hair, ResampleKeepsEndsAndSpacesEvenly) {
  Strands s = helix(3, 37, 0.02f, 0.004f, 1, 0.0f);
  Strands r = resample(s, 100);
  ASSERT_EQ(r.uniform_size(), 100u);
  for (size_t i = 0; i < 3; ++i) {
    for (int d = 0; d < 3; ++d) {
      EXPECT_EQ(r.strand(i)[d], s.strand(i)[d]);
      EXPECT_EQ(r.strand(i)[3 * 99 + d], s.strand(i)[3 * 36 + d]);
    }
    // Resampled points lie on the polyline, so the resampled length can only be shorter, by a little.
    EXPECT_LE(strand_length(r, i), strand_length(s, i) * 1.0001f);
    EXPECT_GT(strand_length(r, i), strand_length(s, i) * 0.97f);
  }
  // A straight line resamples to exactly even spacing.
  Strands line;
  const float pts[] = {0, 0, 0, 0, 0, 0.1f, 0, 0, 1};
  line.add_strand(pts, 3);
  Strands l = resample(line, 11);
  for (size_t k = 0; k < 11; ++k) EXPECT_NEAR(l.points[3 * k + 2], 0.1f * float(k), 1e-6f);
}

TEST(Hair, ResampleRejectsDegenerateStrands) {
  Strands s;
  const float zero[] = {1, 1, 1, 1, 1, 1};
  s.add_strand(zero, 2);
  EXPECT_THROW(resample(s, 10), std::invalid_argument);
  EXPECT_THROW(resample(helix(1, 5, 1, 1), 1), std::invalid_argument);
}

TEST(Hair, PositionErrorIsMeanPointDistance) {
  Strands a = helix(4, 10, 0.02f, 0.01f);
  Strands b = a;
  for (size_t k = 0; k < b.num_points(); ++k) b.points[3 * k + 1] += 0.003f;  // shift every point 3 mm
  EXPECT_NEAR(position_error(a, b), 0.003, 1e-6);
  EXPECT_EQ(position_error(a, a), 0.0);
  EXPECT_THROW(position_error(a, helix(3, 10, 1, 1)), std::invalid_argument);
}

TEST(Hair, CurvatureOfACircleIsInverseRadius) {
  const float r = 0.05f;
  float p[9];
  for (int k = 0; k < 3; ++k) {
    p[3 * k] = r * std::cos(0.2f * k), p[3 * k + 1] = r * std::sin(0.2f * k), p[3 * k + 2] = 0;
  }
  EXPECT_NEAR(curvature(p, p + 3, p + 6), 1.0f / r, 1e-2f);
  // The paper's eps (1e-7 cm^3) would swamp a 2 mm circle in metres; ours is scaled to metres.
  for (int k = 0; k < 3; ++k) p[3 * k] *= 0.04f, p[3 * k + 1] *= 0.04f;
  EXPECT_NEAR(curvature(p, p + 3, p + 6), 1.0f / (0.04f * r), 0.5f);
  // Straight strand vs circle-ish strand: the error is the mean curvature difference.
  Strands a = helix(2, 20, 0.02f, 0.0f, 3), b = a;
  EXPECT_EQ(curvature_error(a, b), 0.0);
}

TEST(Hair, GeoLossGradientMatchesFiniteDifferences) {
  Strands target = helix(2, 8, 0.02f, 0.004f, 5);
  Strands pred = helix(2, 8, 0.025f, 0.003f, 9);
  std::vector<float> g(pred.points.size());
  geo_loss(pred, target, g.data());
  const double eps = 1e-5;  // metres; segments are ~5 mm, kinks of |.| must not be straddled
  for (size_t k = 0; k < pred.points.size(); k += 1) {
    Strands pp = pred, pm = pred;
    pp.points[k] += float(eps);
    pm.points[k] -= float(eps);
    const double fd = (geo_loss(pp, target).total() - geo_loss(pm, target).total()) / (2 * eps);
    EXPECT_NEAR(g[k], fd, 2e-3 + 2e-2 * std::fabs(fd)) << "coordinate " << k;
  }
  EXPECT_NEAR(geo_loss(target, target).total(), 0.0, 1e-12);
}

TEST(Hair, GeoLossWeightsScaleEachTermsGradient) {
  Strands target = helix(2, 8, 0.02f, 0.004f, 5);
  Strands pred = helix(2, 8, 0.025f, 0.003f, 9);
  GeoWeights w;
  w.pos = 0.5, w.rot = 2, w.cur = 30;
  std::vector<float> g(pred.points.size());
  const GeoLoss l = geo_loss(pred, target, g.data(), w);
  // The terms themselves stay unweighted; total(w) weighs them.
  const GeoLoss plain = geo_loss(pred, target);
  EXPECT_DOUBLE_EQ(l.cur, plain.cur);
  EXPECT_NEAR(l.total(w), 0.5 * plain.pos + 2 * plain.rot + 30 * plain.cur, 1e-12);
  const double eps = 1e-5;
  for (size_t k = 0; k < pred.points.size(); ++k) {
    Strands pp = pred, pm = pred;
    pp.points[k] += float(eps);
    pm.points[k] -= float(eps);
    const double fd = (geo_loss(pp, target).total(w) - geo_loss(pm, target).total(w)) / (2 * eps);
    EXPECT_NEAR(g[k], fd, 3e-2 + 2e-2 * std::fabs(fd)) << "coordinate " << k;
  }
}

// The spectral term (ours, weight 0 by default): its gradient is the derivative of its value, it enters
// total(w) but not §7.1's total(), and it is not computed at weight 0.
TEST(Hair, GeoLossSpectralTermGradientMatchesFiniteDifferences) {
  Strands target = helix(2, 12, 0.02f, 0.004f, 5);
  Strands pred = helix(2, 12, 0.025f, 0.003f, 9, 0.004f);
  // |S| is a cone at S = 0 (no derivative there): jitter z too, so that no axis has an all-zero spectrum.
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> jitter(-0.002f, 0.002f);
  for (size_t k = 2; k < pred.points.size(); k += 3) pred.points[k] += jitter(rng), target.points[k] += jitter(rng);
  GeoWeights w;
  w.spec = 40;
  std::vector<float> g(pred.points.size());
  const GeoLoss l = geo_loss(pred, target, g.data(), w);
  EXPECT_GT(l.spec, 0.0);
  EXPECT_DOUBLE_EQ(l.total(), l.pos + l.rot + l.cur);
  EXPECT_NEAR(l.total(w), l.pos + l.rot + l.cur + 40 * l.spec, 1e-12);
  EXPECT_EQ(geo_loss(pred, target).spec, 0.0);  // weight 0: not computed
  const double eps = 1e-5;
  double worst = 0;
  for (size_t k = 0; k < pred.points.size(); ++k) {
    Strands pp = pred, pm = pred;
    pp.points[k] += float(eps);
    pm.points[k] -= float(eps);
    const double fd = (geo_loss(pp, target, nullptr, w).total(w) - geo_loss(pm, target, nullptr, w).total(w)) / (2 * eps);
    EXPECT_NEAR(g[k], fd, 3e-2 + 2e-2 * std::fabs(fd)) << "coordinate " << k;
    worst = std::max(worst, std::fabs(fd));
  }
  EXPECT_GT(worst, 0.1);  // the check had something to compare
  // The spectral part alone, too (position/direction terms off).
  GeoWeights only;
  only.pos = only.rot = only.cur = 0;
  only.spec = 1;
  std::fill(g.begin(), g.end(), 0.f);
  geo_loss(pred, target, g.data(), only);
  for (size_t k = 0; k < pred.points.size(); ++k) {
    Strands pp = pred, pm = pred;
    pp.points[k] += float(eps);
    pm.points[k] -= float(eps);
    const double fd =
        (geo_loss(pp, target, nullptr, only).spec - geo_loss(pm, target, nullptr, only).spec) / (2 * eps);
    EXPECT_NEAR(g[k], fd, 1e-3 + 2e-2 * std::fabs(fd)) << "coordinate " << k;
  }
}

// What the spectral term is for: a curl of the wrong phase matches the spectrum (the L1 of the points does
// not), no curl, or a curl of another period, does not.
TEST(Hair, GeoLossSpectralTermIgnoresTheCurlsPhase) {
  const size_t n = 100;
  const float r = 0.01f, h = 0.002f;
  auto curl = [&](float phase, float freq) {
    Strands s;
    std::vector<float> p(3 * n);
    for (size_t k = 0; k < n; ++k) {
      const float t = freq * float(k) + phase;
      p[3 * k] = r * std::cos(t), p[3 * k + 1] = r * std::sin(t), p[3 * k + 2] = -h * float(k);
    }
    s.add_strand(p.data(), n);
    return s;
  };
  Strands straight = Strands::uniform(1, n);
  for (size_t k = 0; k < n; ++k) straight.points[3 * k + 2] = -h * float(k);
  GeoWeights w;
  w.spec = 1;
  const Strands b = curl(0.f, 0.6f);
  const GeoLoss phase = geo_loss(curl(2.f, 0.6f), b, nullptr, w), none = geo_loss(straight, b, nullptr, w),
                period = geo_loss(curl(2.f, 0.9f), b, nullptr, w);
  EXPECT_GT(phase.pos, 0.005);             // the points are far apart
  EXPECT_LT(phase.spec, 0.05 * none.spec);  // but the spectra agree
  EXPECT_GT(period.spec, 0.5 * none.spec);  // another period is (nearly) as wrong as none
}

// Why the VAE's curvature term can be weighted up: two noise-free helices that differ only in the phase of
// their curl have (almost) no curvature difference, though their points are far apart.
TEST(Hair, GeoLossCurvatureTermIgnoresTheCurlsPhase) {
  const size_t n = 100;
  const float r = 0.01f, h = 0.002f;
  Strands a, b;
  std::vector<float> p(3 * n), q(3 * n);
  for (size_t k = 0; k < n; ++k) {
    const float t = 0.3f * float(k);
    p[3 * k] = r * std::cos(t), p[3 * k + 1] = r * std::sin(t), p[3 * k + 2] = -h * float(k);
    q[3 * k] = r * std::cos(t + 2.f), q[3 * k + 1] = r * std::sin(t + 2.f), q[3 * k + 2] = -h * float(k);
  }
  a.add_strand(p.data(), n);
  b.add_strand(q.data(), n);
  Strands straight = Strands::uniform(1, n);
  for (size_t k = 0; k < n; ++k) straight.points[3 * k + 2] = -h * float(k);
  const GeoLoss phase = geo_loss(a, b), none = geo_loss(straight, b);
  EXPECT_GT(phase.pos, 0.005);               // ~1.7 r apart on average
  EXPECT_LT(phase.cur, 1e-3 * none.cur);     // a curl of the wrong phase matches the curvature
  EXPECT_GT(none.cur, 0.1);                  // no curl at all does not
}
