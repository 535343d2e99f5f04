// Strand geometry: cleaning, arc-length resampling, statistics, and the paper's metrics and losses.
//
// Metrics follow PERM_REFERENCE §7: position error = mean Euclidean distance over all points (roots
// included); curvature error = mean |kappa_a - kappa_b| over interior triples with kappa the inverse
// circumradius; L_geo = pos (mean L1 over coordinates) + rot (1 - cos of segment directions) + cur
// (|sin of turning angle| differences). Units are those of the input (metres in our frame).
#pragma once

#include <cstddef>
#include <functional>
#include <limits>
#include <string>

#include "perm/strands.h"

namespace perm {

// What sanitize() removed, so callers can report it.
struct SanitizeReport {
  size_t kept = 0;
  size_t dropped_too_few_points = 0;  // fewer than 2 points
  size_t dropped_non_finite = 0;      // any NaN/inf coordinate
  size_t dropped_zero_length = 0;     // total length <= min_length
  size_t dropped() const { return dropped_too_few_points + dropped_non_finite + dropped_zero_length; }
  std::string summary() const;
};

// Drops strands with < 2 points, non-finite coordinates (NaN/inf), or total length <= min_length. Never silent:
// the report says how many of each kind went.
// Python: returns Sanitized(strands, report), a named tuple.
Strands sanitize(const Strands& in, float min_length = 0.0f, SanitizeReport* report = nullptr);

// Arc-length resampling of every strand to exactly n points (n >= 2), root kept as point 0 and tip as
// point n-1. Input strands must have >= 2 points and positive length (see sanitize()); throws otherwise.
// n <= kMaxResamplePoints (a strand of 0.5 m at 0.05 mm spacing), and c * n < 2^31.
constexpr size_t kMaxResamplePoints = 10000;
// Arc-length resampling of every strand to n points.
Strands resample(const Strands& in, size_t n = 100);
// One polyline of m >= 2 points p [m*3] resampled by arc length to n >= 2 points q [n*3] (root and tip exact).
// false (q untouched) when its length is zero or not finite.
bool resample_polyline(const float* p, size_t m, size_t n, float* q);

// Total polyline length of strand i.
float strand_length(const Strands& s, size_t i);
// Polyline length of n points p [n*3] (float differences, summed in double): the one every filter uses.
double polyline_length(const float* p, size_t n);

struct StrandStats {
  size_t strands = 0, points = 0;
  size_t min_points = 0, max_points = 0;
  double length_min = 0, length_mean = 0, length_max = 0;   // polyline length
  double segment_mean = 0;                                  // mean segment length
  float bbox_min[3] = {0, 0, 0}, bbox_max[3] = {0, 0, 0};
  std::string to_string(const std::string& unit = "m") const;
};
StrandStats strand_stats(const Strands& s);

// Mean point distance, PERM_REFERENCE §7.2. Both strand sets must have the same uniform point count (>= 3 for
// curvature).
double position_error(const Strands& a, const Strands& b);
// Mean |kappa_a - kappa_b| over interior triples (§7.2).
double curvature_error(const Strands& a, const Strands& b);

// Inverse circumradius of the triple (p0, p1, p2) as §7.2 defines it (a = p0 - p2, b = p1 - p2):
// 2|a x b| / (|a||b||a - b| + eps). The paper's eps is 1e-7 in cm^3; the default here is the same
// amount in m^3 (our frame), so metric values agree with the paper's after unit conversion.
constexpr double kCurvatureEps = 1e-13;
float curvature(const float* p0, const float* p1, const float* p2, double eps = kCurvatureEps);

// What makes a strand an artefact: one definition for perm eval's artefact counts and the models' β rule.
// Lengths in metres, curvature in 1/m.
struct SpoiltLimits {
  float min_length = 0.01f;          // shorter is too short
  float penetration_depth = 0.002f;  // a non-root point deeper inside the head (when a signed distance is given)
  // Flung out: longer than max_length, a point farther than max_extent from the root, or a segment longer than
  // segment_jump x the strand's mean segment and longer than min_jump.
  float max_length = std::numeric_limits<float>::infinity();
  float max_extent = std::numeric_limits<float>::infinity();
  float segment_jump = 5.f;
  float min_jump = 0.002f;
  // Kinked: a mean curvature (curvature() over the interior points) above max_curvature (0: never), on a strand
  // whose tip is at least kink_min_reach from its root (0: every strand).
  float max_curvature = 0.f;
  float kink_min_reach = 0.f;
};
struct StrandFaults {
  bool nonfinite = false, too_short = false, inside = false, flung = false, kinked = false;
  bool any() const { return nonfinite || too_short || inside || flung || kinked; }
};
// The faults of one strand of n points p [n*3] (non-finite coordinates count as flung out too). sdf: signed
// distance (m, negative inside the head) or empty (no penetration test).
StrandFaults strand_faults(const float* p, size_t n, const SpoiltLimits& limits,
                           const std::function<float(const float*)>& sdf = {});

// L_geo of §7.1 between two strand sets of equal uniform size, with gradients w.r.t. `pred` if
// grad_pred is non-null (#P*3, overwritten). The returned terms are unweighted; `weights` scale each term's
// gradient (§7.1 uses 1:1:1 everywhere), and GeoLoss::total(weights) is the matching weighted value.
//
// `spec` is ours, not §7.1's (weight 0 by default, and then not computed): a spectral-magnitude term that
// does not depend on the phase of a curl. Per strand and axis, the m = n-1 segment vectors minus their mean,
// Hann-windowed, are Fourier transformed (frequencies 1 .. m/2, divided by m); spec is the mean over strands,
// axes and frequencies of | |S_pred(f)| - |S_target(f)| |. A helix and the same helix shifted in phase have
// (nearly) the same |S| at every frequency, a straight strand does not: a decoder that cannot yet place a
// curl's phase is still asked for its period and amplitude (docs/history/LOG.md).
struct GeoWeights {
  double pos = 1, rot = 1, cur = 1, spec = 0;
};
struct GeoLoss {
  double pos = 0, rot = 0, cur = 0, spec = 0;
  double total() const { return pos + rot + cur; }  // §7.1's three terms
  double total(const GeoWeights& w) const { return w.pos * pos + w.rot * rot + w.cur * cur + w.spec * spec; }
};
// L_geo (§7.1) as a dict pos/rot/cur/total plus grad (P, 3) w.r.t. pred.
GeoLoss geo_loss(const Strands& pred, const Strands& target, float* grad_pred = nullptr,
                 const GeoWeights& weights = {});


// Bound in Python only (native/python/src), documented here:
// Python perm.strand_lengths: Polyline length of every strand, float32 (C,).

}  // namespace perm
