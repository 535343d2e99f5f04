// Image-fit losses (mask, orientation, penetration, inextensibility) with analytic gradients.
#include "perm/fit/losses.h"

#include <cmath>
#include <stdexcept>
#include <string>

namespace perm::fit {
namespace {

constexpr long long kParallelMin = 1 << 15;  // smaller arrays run on one thread

void same_size(const std::vector<float>& a, const std::vector<float>& b, const char* what) {
  if (a.size() != b.size() || a.empty())
    throw std::invalid_argument(std::string(what) + ": rendered and target images differ in size (" +
                                std::to_string(a.size()) + " vs " + std::to_string(b.size()) + " pixels)");
}

}  // namespace

float mask_iou_loss(const std::vector<float>& alpha, const std::vector<float>& target, std::vector<float>* grad,
                    float eps) {
  same_size(alpha, target, "mask_iou_loss");
  double I = 0, A = 0, M = 0;
#pragma omp parallel for reduction(+ : I, A, M) schedule(static) if ((long long)alpha.size() > kParallelMin)
  for (long long p = 0; p < (long long)alpha.size(); ++p) {
    I += double(alpha[p]) * target[p];
    A += alpha[p];
    M += target[p];
  }
  const double U = A + M - I + eps;
  if (grad) {
    grad->resize(alpha.size());
    // L = 1 - I/U; dI/da = m, dU/da = 1 - m.
    const double u2 = U * U;
#pragma omp parallel for schedule(static) if ((long long)alpha.size() > kParallelMin)
    for (long long p = 0; p < (long long)alpha.size(); ++p)
      (*grad)[p] = float(-(target[p] * U - I * (1.0 - target[p])) / u2);
  }
  return float(1.0 - I / U);
}

float mask_bce_loss(const std::vector<float>& alpha, const std::vector<float>& target, std::vector<float>* grad) {
  same_size(alpha, target, "mask_bce_loss");
  const float lo = 1e-6f, hi = 1 - 1e-6f;
  const double inv_n = 1.0 / double(alpha.size());
  if (grad) grad->resize(alpha.size());
  double L = 0;
#pragma omp parallel for reduction(+ : L) schedule(static) if ((long long)alpha.size() > kParallelMin)
  for (long long p = 0; p < (long long)alpha.size(); ++p) {
    const float a = std::min(hi, std::max(lo, alpha[p]));
    const float m = target[p];
    L += -(double(m) * std::log(a) + double(1 - m) * std::log(1 - a));
    if (grad) (*grad)[p] = (alpha[p] <= lo || alpha[p] >= hi) ? 0.0f : float(inv_n * (-(m / a) + (1 - m) / (1 - a)));
  }
  return float(L * inv_n);
}

float orientation_loss(const std::vector<float>& o, const std::vector<float>& phi, const std::vector<float>& conf,
                       const std::vector<float>& mask, std::vector<float>* grad, float eps) {
  const size_t n = phi.size();
  if (n == 0 || o.size() != 2 * n || conf.size() != n || mask.size() != n)
    throw std::invalid_argument("orientation_loss: expected orientation #H*W*2 and phi, confidence, mask #H*W (got " +
                                std::to_string(o.size()) + ", " + std::to_string(n) + ", " +
                                std::to_string(conf.size()) + ", " + std::to_string(mask.size()) + ")");
  double L = 0, Wsum = 0;
#pragma omp parallel for reduction(+ : L, Wsum) schedule(static) if ((long long)n > kParallelMin)
  for (long long p = 0; p < (long long)n; ++p) {
    const double w = double(conf[p]) * mask[p];
    if (w == 0) continue;
    L += w * (1.0 - (o[2 * p] * std::cos(2 * phi[p]) + o[2 * p + 1] * std::sin(2 * phi[p])));
    Wsum += w;
  }
  const double inv = 1.0 / (Wsum + eps);
  if (grad) {
    grad->assign(2 * n, 0.0f);
#pragma omp parallel for schedule(static) if ((long long)n > kParallelMin)
    for (long long p = 0; p < (long long)n; ++p) {
      const double w = double(conf[p]) * mask[p];
      if (w == 0) continue;
      (*grad)[2 * p] = float(-w * std::cos(2 * phi[p]) * inv);
      (*grad)[2 * p + 1] = float(-w * std::sin(2 * phi[p]) * inv);
    }
  }
  return float(L * inv);
}

float penetration_loss(const Strands& strands, const SdfGrid& sdf, float margin, std::vector<float>* grad,
                       bool skip_roots) {
  strands.validate("penetration_loss: strands");
  if (sdf.values.empty()) throw std::invalid_argument("penetration_loss: empty signed-distance grid");
  const size_t n = strands.num_points();
  std::vector<uint8_t> use(n, 1);
  size_t count = n;
  if (skip_roots)
    for (size_t i = 0; i < strands.num_strands(); ++i)
      if (strands.strand_size(i) > 0) { use[size_t(strands.offsets[i])] = 0; --count; }
  if (grad) grad->assign(3 * n, 0.0f);
  if (count == 0) return 0;
  const double inv = 1.0 / double(count);
  double L = 0;
#pragma omp parallel for reduction(+ : L) schedule(static) if ((long long)n > kParallelMin)
  for (long long i = 0; i < (long long)n; ++i) {
    if (!use[i]) continue;
    float g[3];
    const float d = sdf.sample(&strands.points[3 * i], g);
    const float e = margin - d;
    if (e <= 0) continue;
    L += double(e) * e;
    if (grad)
      for (int k = 0; k < 3; ++k) (*grad)[3 * i + k] = float(-2.0 * e * g[k] * inv);
  }
  return float(L * inv);
}

std::vector<float> rest_lengths(const Strands& s) {
  std::vector<float> r;
  for (size_t i = 0; i < s.num_strands(); ++i)
    for (int32_t k = s.offsets[i]; k + 1 < s.offsets[i + 1]; ++k) {
      const float* a = &s.points[3 * size_t(k)];
      r.push_back(std::sqrt((a[3] - a[0]) * (a[3] - a[0]) + (a[4] - a[1]) * (a[4] - a[1]) + (a[5] - a[2]) * (a[5] - a[2])));
    }
  return r;
}

float length_loss(const Strands& s, const std::vector<float>& rest, std::vector<float>* grad) {
  size_t expect = 0;
  for (size_t i = 0; i < s.num_strands(); ++i) expect += s.strand_size(i) > 0 ? s.strand_size(i) - 1 : 0;
  if (rest.size() != expect)
    throw std::invalid_argument("length_loss: rest lengths: expected " + std::to_string(expect) + " segments, got " +
                                std::to_string(rest.size()));
  if (grad) grad->assign(s.points.size(), 0.0f);
  if (expect == 0) return 0;
  double L = 0;
  size_t e = 0;
  const double inv = 1.0 / double(expect);
  for (size_t i = 0; i < s.num_strands(); ++i)
    for (int32_t k = s.offsets[i]; k + 1 < s.offsets[i + 1]; ++k, ++e) {
      const float* a = &s.points[3 * size_t(k)];
      const float d[3] = {a[3] - a[0], a[4] - a[1], a[5] - a[2]};
      const float len = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
      const float l0 = std::max(rest[e], 1e-6f);
      const float r = (len - l0) / l0;
      L += double(r) * r;
      if (grad && len > 0) {
        const float c = float(2.0 * r / l0 * inv) / len;
        for (int q = 0; q < 3; ++q) {
          (*grad)[3 * size_t(k) + q] -= c * d[q];
          (*grad)[3 * size_t(k) + 3 + q] += c * d[q];
        }
      }
    }
  return float(L * inv);
}

}  // namespace perm::fit
