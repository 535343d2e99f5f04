// Per-strand realism measures (perm/train/realism.h).
#include "perm/train/realism.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "perm/bvh.h"
#include "perm/hair.h"

namespace perm::train {

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

double dist(const float* a, const float* b) {
  const double x = double(a[0]) - b[0], y = double(a[1]) - b[1], z = double(a[2]) - b[2];
  return std::sqrt(x * x + y * y + z * z);
}

// Sign changes of the strand's offset from its chord along the axis of largest offset variance, counted with
// hysteresis: a side counts once the offset is more than eps away from the axis (float noise on a straight
// strand and wiggles far smaller than the strand are not curls).
int offset_sign_changes(const float* p, size_t n, double eps) {
  const float* q = p + 3 * (n - 1);
  std::vector<double> off(3 * n);
  double mean[3] = {0, 0, 0};
  for (size_t i = 0; i < n; ++i) {
    const double t = double(i) / double(n - 1);
    for (int k = 0; k < 3; ++k) {
      off[3 * i + k] = double(p[3 * i + k]) - (double(p[k]) + t * (double(q[k]) - p[k]));
      mean[k] += off[3 * i + k] / double(n);
    }
  }
  double c[3][3] = {};
  for (size_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) c[a][b] += (off[3 * i + a] - mean[a]) * (off[3 * i + b] - mean[b]);
  // The dominant axis by power iteration (3x3, symmetric, positive semi-definite).
  double v[3] = {0.577, 0.577, 0.577};
  for (int it = 0; it < 32; ++it) {
    double w[3] = {0, 0, 0};
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) w[a] += c[a][b] * v[b];
    const double nw = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    if (!(nw > 0)) return 0;  // a straight strand
    for (int a = 0; a < 3; ++a) v[a] = w[a] / nw;
  }
  int changes = 0, last = 0;
  for (size_t i = 0; i < n; ++i) {
    const double s = (off[3 * i] - mean[0]) * v[0] + (off[3 * i + 1] - mean[1]) * v[1] + (off[3 * i + 2] - mean[2]) * v[2];
    const int sign = s > eps ? 1 : s < -eps ? -1 : 0;
    if (sign != 0) {
      if (last != 0 && sign != last) ++changes;
      last = sign;
    }
  }
  return changes;
}

}  // namespace

const std::array<const char*, StrandMeasures::kCount>& StrandMeasures::names() {
  static const std::array<const char*, kCount> n = {"length",     "straightness", "curvature", "curvature_cv",
                                                    "wavelength", "droop",        "root_tilt"};
  return n;
}

void StrandMeasures::add(const Strands& s, const SdfGrid* sdf) {
  for (size_t i = 0; i < s.num_strands(); ++i) {
    const size_t n = s.strand_size(i);
    const float* p = s.strand(i);
    if (n < 3) continue;
    const double arc = polyline_length(p, n);
    if (!(arc > 0) || !std::isfinite(arc)) continue;
    double sum = 0, sq = 0, down = 0;
    for (size_t q = 1; q + 1 < n; ++q) {
      const double k = curvature(p + 3 * (q - 1), p + 3 * q, p + 3 * (q + 1));
      sum += k, sq += k * k;
    }
    const double m = double(n - 2), kmean = sum / m;
    const double kstd = std::sqrt(std::max(0.0, sq / m - kmean * kmean));
    for (size_t q = 1; q < n; ++q)
      if (p[3 * q + 2] < p[3 * q - 1]) down += dist(p + 3 * q, p + 3 * (q - 1));
    const int changes = offset_sign_changes(p, n, 1e-3 * arc);
    double tilt = kNaN;
    if (sdf) {
      float g[3];
      sdf->sample(p, g);
      const double gn = std::sqrt(double(g[0]) * g[0] + double(g[1]) * g[1] + double(g[2]) * g[2]);
      const double sn = dist(p + 3, p);
      if (gn > 0 && sn > 0) {
        double c = 0;
        for (int k = 0; k < 3; ++k) c += (double(p[3 + k]) - p[k]) * g[k];
        tilt = std::acos(std::clamp(c / (gn * sn), -1.0, 1.0));
      }
    }
    values[0].push_back(arc);
    values[1].push_back(dist(p + 3 * (n - 1), p) / arc);
    values[2].push_back(kmean);
    values[3].push_back(kmean > 0 ? kstd / kmean : 0.0);
    values[4].push_back(changes >= 2 ? 2.0 * arc / double(changes) : 2.0 * arc);
    values[5].push_back(down / arc);
    values[6].push_back(tilt);
  }
}

void StrandMeasures::append(const StrandMeasures& o) {
  for (int k = 0; k < kCount; ++k) values[k].insert(values[k].end(), o.values[k].begin(), o.values[k].end());
}

namespace {
std::vector<double> finite_sorted(std::vector<double> v) {
  v.erase(std::remove_if(v.begin(), v.end(), [](double x) { return !std::isfinite(x); }), v.end());
  std::sort(v.begin(), v.end());
  return v;
}
double quantile_sorted(const std::vector<double>& v, double u) {
  const double x = u * double(v.size() - 1);
  const size_t i = size_t(std::floor(x));
  const double f = x - double(i);
  return i + 1 < v.size() ? v[i] * (1 - f) + v[i + 1] * f : v.back();
}
}  // namespace

double wasserstein1(std::vector<double> a, std::vector<double> b) {
  a = finite_sorted(std::move(a));
  b = finite_sorted(std::move(b));
  if (a.empty() || b.empty()) return kNaN;
  constexpr int kLevels = 2048;
  double s = 0;
  for (int l = 0; l < kLevels; ++l) {
    const double u = (double(l) + 0.5) / kLevels;
    s += std::fabs(quantile_sorted(a, u) - quantile_sorted(b, u));
  }
  return s / kLevels;
}

double median_of(std::vector<double> v) {
  v = finite_sorted(std::move(v));
  return v.empty() ? kNaN : quantile_sorted(v, 0.5);
}

RealismStage compare_strands(const std::string& stage, const StrandMeasures& model, const StrandMeasures& data,
                             const StrandMeasures& data_other) {
  RealismStage st;
  st.stage = stage;
  st.strands = model.size();
  for (int k = 0; k < StrandMeasures::kCount; ++k) {
    const std::vector<double> d = finite_sorted(data.values[k]);
    double spread = d.size() > 1 ? quantile_sorted(d, 0.75) - quantile_sorted(d, 0.25) : 0.0;
    if (!(spread > 0) && d.size() > 1) {
      double mean = 0, sq = 0;
      for (double x : d) mean += x / double(d.size());
      for (double x : d) sq += (x - mean) * (x - mean) / double(d.size());
      spread = std::sqrt(sq);
    }
    RealismRow r;
    r.measure = StrandMeasures::names()[size_t(k)];
    r.model_median = median_of(model.values[k]);
    r.data_median = median_of(data.values[k]);
    const double w = wasserstein1(model.values[k], data.values[k]);
    const double f = wasserstein1(data_other.values[k], data.values[k]);
    r.w1_norm = spread > 0 ? w / spread : kNaN;
    r.floor_norm = spread > 0 ? f / spread : kNaN;
    st.rows.push_back(r);
  }
  return st;
}

}  // namespace perm::train
