#include "perm/hair.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <sstream>
#include <stdexcept>

namespace perm {
namespace {

struct V3 {
  double x, y, z;
};
inline V3 load(const float* p) { return {p[0], p[1], p[2]}; }
inline V3 sub(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline V3 add(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline V3 mul(V3 a, double s) { return {a.x * s, a.y * s, a.z * s}; }
inline double dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline V3 cross(V3 a, V3 b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
inline double norm(V3 a) { return std::sqrt(dot(a, a)); }

size_t require_same_uniform(const Strands& a, const Strands& b, size_t min_points, const char* what) {
  const size_t n = a.uniform_size();
  if (n == 0 || b.uniform_size() != n || a.num_strands() != b.num_strands())
    throw std::invalid_argument(std::string(what) +
                                ": both strand sets need the same number of strands and the same point count "
                                "per strand (resample first); got " +
                                std::to_string(a.num_strands()) + " and " + std::to_string(b.num_strands()) +
                                " strands");
  if (n < min_points)
    throw std::invalid_argument(std::string(what) + ": needs at least " + std::to_string(min_points) +
                                " points per strand, got " + std::to_string(n));
  return n;
}

}  // namespace

std::string SanitizeReport::summary() const {
  std::ostringstream o;
  o << "kept " << kept << " strands";
  if (dropped())
    o << ", dropped " << dropped() << " (" << dropped_too_few_points << " with < 2 points, " << dropped_non_finite
      << " with NaN/inf, " << dropped_zero_length << " of zero length)";
  return o.str();
}

double polyline_length(const float* p, size_t n) {
  double len = 0;
  for (size_t q = 1; q < n; ++q) {
    const float dx = p[3 * q] - p[3 * q - 3], dy = p[3 * q + 1] - p[3 * q - 2], dz = p[3 * q + 2] - p[3 * q - 1];
    len += std::sqrt(double(dx) * dx + double(dy) * dy + double(dz) * dz);
  }
  return len;
}

float strand_length(const Strands& s, size_t i) { return float(polyline_length(s.strand(i), s.strand_size(i))); }

Strands sanitize(const Strands& in, float min_length, SanitizeReport* report) {
  in.validate("sanitize input");
  SanitizeReport r;
  Strands out;
  out.points.reserve(in.points.size());
  out.offsets.reserve(in.offsets.size());
  for (size_t i = 0; i < in.num_strands(); ++i) {
    const size_t n = in.strand_size(i);
    const float* p = in.strand(i);
    if (n < 2) {
      ++r.dropped_too_few_points;
      continue;
    }
    bool finite = true;
    for (size_t k = 0; k < 3 * n && finite; ++k) finite = std::isfinite(p[k]);
    if (!finite) {
      ++r.dropped_non_finite;
      continue;
    }
    if (!(strand_length(in, i) > min_length)) {
      ++r.dropped_zero_length;
      continue;
    }
    out.add_strand(p, n);
    ++r.kept;
  }
  if (report) *report = r;
  return out;
}

bool resample_polyline(const float* p, size_t m, size_t n, float* q) {
  // Cumulative arc length in double: long strands with many tiny segments lose precision in float.
  std::vector<double> cum(m, 0.0);
  for (size_t k = 1; k < m; ++k) cum[k] = cum[k - 1] + norm(sub(load(p + 3 * k), load(p + 3 * (k - 1))));
  const double total = cum[m - 1];
  if (!(total > 0) || !std::isfinite(total)) return false;
  size_t seg = 0;
  for (size_t j = 0; j < n; ++j) {
    const double t = total * double(j) / double(n - 1);
    while (seg + 2 < m && cum[seg + 1] < t) ++seg;
    const double span = cum[seg + 1] - cum[seg];
    const double a = span > 0 ? std::clamp((t - cum[seg]) / span, 0.0, 1.0) : 0.0;
    for (int d = 0; d < 3; ++d) q[3 * j + d] = float(p[3 * seg + d] + a * (p[3 * (seg + 1) + d] - p[3 * seg + d]));
  }
  // Exact root and tip (no interpolation rounding at the ends).
  for (int d = 0; d < 3; ++d) {
    q[d] = p[d];
    q[3 * (n - 1) + d] = p[3 * (m - 1) + d];
  }
  return true;
}

Strands resample(const Strands& in, size_t n) {
  if (n < 2) throw std::invalid_argument("resample: need at least 2 points per strand, got " + std::to_string(n));
  if (n > kMaxResamplePoints)
    throw std::invalid_argument("resample: " + std::to_string(n) + " points per strand; at most " +
                                std::to_string(kMaxResamplePoints));
  in.validate("resample input");
  const size_t c = in.num_strands();
  if (c > 0 && n > size_t(INT32_MAX) / c)  // Strands offsets are int32
    throw std::invalid_argument("resample: " + std::to_string(c) + " strands x " + std::to_string(n) +
                                " points is more than 2^31 - 1 points");
  Strands out = Strands::uniform(c, n);
  std::string error;
#pragma omp parallel for schedule(dynamic, 256)
  for (long long ii = 0; ii < (long long)c; ++ii) {
    const size_t i = size_t(ii);
    const size_t m = in.strand_size(i);
    if (m < 2) {
#pragma omp critical
      error = "resample: strand " + std::to_string(i) + " has " + std::to_string(m) + " points (need >= 2)";
      continue;
    }
    if (!resample_polyline(in.strand(i), m, n, out.strand(i))) {
#pragma omp critical
      error = "resample: strand " + std::to_string(i) + " has zero or non-finite length (sanitize first)";
    }
  }
  if (!error.empty()) throw std::invalid_argument(error);
  return out;
}

std::string StrandStats::to_string(const std::string& unit) const {
  std::ostringstream o;
  o << strands << " strands, " << points << " points (" << min_points << ".." << max_points << " per strand)\n"
    << "length " << unit << ": min " << length_min << ", mean " << length_mean << ", max " << length_max << "\n"
    << "mean segment " << segment_mean << " " << unit << "\n"
    << "bbox " << unit << ": [" << bbox_min[0] << ", " << bbox_min[1] << ", " << bbox_min[2] << "] .. ["
    << bbox_max[0] << ", " << bbox_max[1] << ", " << bbox_max[2] << "]";
  return o.str();
}

StrandStats strand_stats(const Strands& s) {
  s.validate("strand_stats input");
  StrandStats st;
  st.strands = s.num_strands();
  st.points = s.num_points();
  if (st.strands == 0) return st;
  st.min_points = std::numeric_limits<size_t>::max();
  st.length_min = std::numeric_limits<double>::infinity();
  double sum_len = 0;
  size_t segments = 0;
  for (size_t i = 0; i < st.strands; ++i) {
    const size_t n = s.strand_size(i);
    st.min_points = std::min(st.min_points, n);
    st.max_points = std::max(st.max_points, n);
    const double len = strand_length(s, i);
    sum_len += len;
    segments += n > 0 ? n - 1 : 0;
    st.length_min = std::min(st.length_min, len);
    st.length_max = std::max(st.length_max, len);
  }
  st.length_mean = sum_len / double(st.strands);
  st.segment_mean = segments ? sum_len / double(segments) : 0.0;
  for (int d = 0; d < 3; ++d) {
    st.bbox_min[d] = std::numeric_limits<float>::infinity();
    st.bbox_max[d] = -std::numeric_limits<float>::infinity();
  }
  for (size_t k = 0; k < st.points; ++k)
    for (int d = 0; d < 3; ++d) {
      st.bbox_min[d] = std::min(st.bbox_min[d], s.points[3 * k + d]);
      st.bbox_max[d] = std::max(st.bbox_max[d], s.points[3 * k + d]);
    }
  return st;
}

double position_error(const Strands& a, const Strands& b) {
  require_same_uniform(a, b, 1, "position_error");
  const size_t p = a.num_points();
  double sum = 0;
#pragma omp parallel for reduction(+ : sum)
  for (long long k = 0; k < (long long)p; ++k) sum += norm(sub(load(&a.points[3 * k]), load(&b.points[3 * k])));
  return sum / double(p);
}

float curvature(const float* p0, const float* p1, const float* p2, double eps) {
  const V3 a = sub(load(p0), load(p2)), b = sub(load(p1), load(p2));
  return float(2.0 * norm(cross(a, b)) / (norm(a) * norm(b) * norm(sub(a, b)) + eps));
}

StrandFaults strand_faults(const float* p, size_t n, const SpoiltLimits& o,
                           const std::function<float(const float*)>& sdf) {
  StrandFaults f;
  for (size_t q = 0; q < 3 * n; ++q)
    if (!std::isfinite(p[q])) {
      f.nonfinite = f.flung = true;
      return f;
    }
  double length = 0, longest = 0, extent = 0;
  for (size_t q = 1; q < n; ++q) {
    const double seg = polyline_length(p + 3 * (q - 1), 2);
    length += seg;
    longest = std::max(longest, seg);
    if (o.max_extent < std::numeric_limits<float>::infinity()) {
      const float ex = p[3 * q] - p[0], ey = p[3 * q + 1] - p[1], ez = p[3 * q + 2] - p[2];
      extent = std::max(extent, std::sqrt(double(ex) * ex + double(ey) * ey + double(ez) * ez));
    }
    if (sdf && !f.inside && sdf(p + 3 * q) < -o.penetration_depth) f.inside = true;
  }
  f.too_short = length < double(o.min_length);
  const double seg_mean = n > 1 ? length / double(n - 1) : 0.0;
  f.flung = length > double(o.max_length) || extent > double(o.max_extent) ||
            (n > 1 && longest > double(o.segment_jump) * seg_mean && longest > double(o.min_jump));
  if (o.max_curvature > 0 && n >= 3) {
    double curv = 0;
    for (size_t q = 1; q + 1 < n; ++q) curv += curvature(p + 3 * (q - 1), p + 3 * q, p + 3 * (q + 1));
    const float* tip = p + 3 * (n - 1);
    const double rx = double(tip[0]) - p[0], ry = double(tip[1]) - p[1], rz = double(tip[2]) - p[2];
    f.kinked = curv / double(n - 2) > double(o.max_curvature) &&
               (o.kink_min_reach <= 0 || std::sqrt(rx * rx + ry * ry + rz * rz) >= double(o.kink_min_reach));
  }
  return f;
}

double curvature_error(const Strands& a, const Strands& b) {
  const size_t n = require_same_uniform(a, b, 3, "curvature_error");
  const size_t c = a.num_strands();
  double sum = 0;
#pragma omp parallel for reduction(+ : sum)
  for (long long i = 0; i < (long long)c; ++i) {
    const float* pa = a.strand(size_t(i));
    const float* pb = b.strand(size_t(i));
    for (size_t k = 0; k + 2 < n; ++k)
      sum += std::fabs(double(curvature(pa + 3 * k, pa + 3 * k + 3, pa + 3 * k + 6)) -
                       double(curvature(pb + 3 * k, pb + 3 * k + 3, pb + 3 * k + 6)));
  }
  return sum / double(c * (n - 2));
}

namespace {

// Hann-windowed DFT of centred segment vectors (see GeoLoss::spec): tables for m segments, frequencies
// 1..m/2. cw[(f-1)*m + k], sw[(f-1)*m + k] = window_k · cos / sin(2π f k / m) / m.
struct SpectralTables {
  size_t m = 0, F = 0;
  std::vector<double> cw, sw;
  explicit SpectralTables(size_t segments) : m(segments), F(segments / 2), cw(F * m), sw(F * m) {
    const double two_pi = 6.283185307179586;
    for (size_t f = 1; f <= F; ++f)
      for (size_t k = 0; k < m; ++k) {
        const double w = 0.5 - 0.5 * std::cos(two_pi * (double(k) + 0.5) / double(m));
        const double th = two_pi * double(f) * double(k) / double(m);
        cw[(f - 1) * m + k] = w * std::cos(th) / double(m);
        sw[(f - 1) * m + k] = w * std::sin(th) / double(m);
      }
  }
};

// |S(f)| per axis and frequency of one strand's points p (n points): out[(f-1)*3 + a], plus the real and
// imaginary parts (for the gradient).
void segment_spectrum(const SpectralTables& T, const float* p, std::vector<double>& u, double* re, double* im,
                      double* mag) {
  const size_t m = T.m;
  u.assign(3 * m, 0.0);
  double mean[3] = {0, 0, 0};
  for (size_t k = 0; k < m; ++k)
    for (int a = 0; a < 3; ++a) {
      u[3 * k + a] = double(p[3 * k + 3 + a]) - double(p[3 * k + a]);
      mean[a] += u[3 * k + a];
    }
  for (size_t k = 0; k < m; ++k)
    for (int a = 0; a < 3; ++a) u[3 * k + a] -= mean[a] / double(m);
  for (size_t f = 0; f < T.F; ++f)
    for (int a = 0; a < 3; ++a) {
      double r = 0, i = 0;
      for (size_t k = 0; k < m; ++k) r += u[3 * k + a] * T.cw[f * m + k], i -= u[3 * k + a] * T.sw[f * m + k];
      re[3 * f + a] = r, im[3 * f + a] = i, mag[3 * f + a] = std::sqrt(r * r + i * i);
    }
}

}  // namespace

GeoLoss geo_loss(const Strands& pred, const Strands& target, float* grad_pred, const GeoWeights& weights) {
  const size_t n = require_same_uniform(pred, target, 3, "geo_loss");
  const size_t c = pred.num_strands();
  const double inv_pos = 1.0 / double(c * n * 3), inv_rot = 1.0 / double(c * (n - 1)),
               inv_cur = 1.0 / double(c * (n - 2));
  // Gradient scales of the three terms (the values below stay unweighted).
  const double gw_pos = weights.pos * inv_pos, gw_rot = weights.rot * inv_rot, gw_cur = weights.cur * inv_cur;
  const bool with_spec = weights.spec != 0 && n >= 5;
  const SpectralTables spec_t(with_spec ? n - 1 : 0);
  const double inv_spec = with_spec ? 1.0 / double(c * 3 * spec_t.F) : 0.0, gw_spec = weights.spec * inv_spec;
  double pos = 0, rot = 0, cur = 0, spec = 0;
#pragma omp parallel for reduction(+ : pos, rot, cur, spec) schedule(static)
  for (long long ii = 0; ii < (long long)c; ++ii) {
    const size_t i = size_t(ii);
    const float* p = pred.strand(i);
    const float* t = target.strand(i);
    float* g = grad_pred ? grad_pred + 3 * size_t(pred.offsets[i]) : nullptr;
    std::vector<V3> dp(n - 1), dt(n - 1), gd(n - 1, V3{0, 0, 0});
    std::vector<double> lp(n - 1);
    for (size_t k = 0; k < 3 * n; ++k) {
      const double d = double(p[k]) - double(t[k]);
      pos += std::fabs(d);
      if (g) g[k] = float((d > 0 ? 1.0 : d < 0 ? -1.0 : 0.0) * gw_pos);
    }
    // Unit segment directions (F.normalize with eps 1e-12).
    for (size_t k = 0; k + 1 < n; ++k) {
      const V3 vp = sub(load(p + 3 * k + 3), load(p + 3 * k)), vt = sub(load(t + 3 * k + 3), load(t + 3 * k));
      lp[k] = std::max(norm(vp), 1e-12);
      dp[k] = mul(vp, 1.0 / lp[k]);
      dt[k] = mul(vt, 1.0 / std::max(norm(vt), 1e-12));
      rot += 1.0 - dot(dp[k], dt[k]);
      gd[k] = add(gd[k], mul(dt[k], -gw_rot));
    }
    // Curvature term: |b_pred - b_target| with b = |d[k+1] x d[k]|.
    for (size_t k = 0; k + 2 < n; ++k) {
      const V3 cp = cross(dp[k + 1], dp[k]);
      const double bp = norm(cp), bt = norm(cross(dt[k + 1], dt[k]));
      const double diff = bp - bt;
      cur += std::fabs(diff);
      if (g && bp > 0 && diff != 0) {
        const V3 gc = mul(cp, (diff > 0 ? gw_cur : -gw_cur) / bp);  // dL/dc
        // c = a x b with a = d[k+1], b = d[k]: dL/da = b x gc, dL/db = gc x a.
        gd[k + 1] = add(gd[k + 1], cross(dp[k], gc));
        gd[k] = add(gd[k], cross(gc, dp[k + 1]));
      }
    }
    if (with_spec) {
      const size_t m = spec_t.m, F = spec_t.F;
      std::vector<double> u, re_p(3 * F), im_p(3 * F), mag_p(3 * F), re_t(3 * F), im_t(3 * F), mag_t(3 * F);
      segment_spectrum(spec_t, t, u, re_t.data(), im_t.data(), mag_t.data());
      segment_spectrum(spec_t, p, u, re_p.data(), im_p.data(), mag_p.data());
      std::vector<double> gu(g ? 3 * m : 0, 0.0);
      for (size_t f = 0; f < F; ++f)
        for (int a = 0; a < 3; ++a) {
          const size_t j = 3 * f + a;
          const double diff = mag_p[j] - mag_t[j];
          spec += std::fabs(diff);
          if (!g || diff == 0 || mag_p[j] <= 0) continue;
          // d|S|/du_k = (Re S · cw_k - Im S · sw_k) / |S|  (S = Σ u_k (cw_k - i sw_k)).
          const double sr = (diff > 0 ? gw_spec : -gw_spec) / mag_p[j];
          for (size_t k = 0; k < m; ++k)
            gu[3 * k + a] += sr * (re_p[j] * spec_t.cw[f * m + k] - im_p[j] * spec_t.sw[f * m + k]);
        }
      if (g) {
        // Through the mean removal (a projection) and v_k = p[k+1] - p[k].
        // Point j gets gv[j-1] - gv[j], written once per point: the form with two in-place updates of g per
        // segment gave wrong gradients with GCC 12 at -O3 (right at -O2), which
        // Hair.GeoLossSpectralTermGradientMatchesFiniteDifferences caught.
        double gm[3] = {0, 0, 0};
        for (size_t k = 0; k < m; ++k)
          for (int a = 0; a < 3; ++a) gm[a] += gu[3 * k + a] / double(m);
        for (size_t j = 0; j <= m; ++j)
          for (int a = 0; a < 3; ++a) {
            const double before = j > 0 ? gu[3 * (j - 1) + a] - gm[a] : 0.0, after = j < m ? gu[3 * j + a] - gm[a] : 0.0;
            g[3 * j + a] += float(before - after);
          }
      }
    }
    if (g) {
      // Through normalisation: dd/dv = (I - d d^T)/|v|; v_k = p[k+1] - p[k].
      for (size_t k = 0; k + 1 < n; ++k) {
        const V3 gv = mul(sub(gd[k], mul(dp[k], dot(dp[k], gd[k]))), 1.0 / lp[k]);
        g[3 * k + 3] += float(gv.x), g[3 * k + 4] += float(gv.y), g[3 * k + 5] += float(gv.z);
        g[3 * k] -= float(gv.x), g[3 * k + 1] -= float(gv.y), g[3 * k + 2] -= float(gv.z);
      }
    }
  }
  GeoLoss l;
  l.pos = pos * inv_pos;
  l.rot = rot * inv_rot;
  l.cur = cur * inv_cur;
  l.spec = spec * inv_spec;
  return l;
}

}  // namespace perm
