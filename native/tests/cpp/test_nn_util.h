// Shared helpers for the nn tests: random tensors and central-difference gradient checks.
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <string>

#include "perm/nn/tensor.h"

namespace nn_test {

using perm::nn::Rng;
using perm::nn::Shape;
using perm::nn::Tensor;

inline Tensor randn(const Shape& s, Rng& rng, float scale = 1.f) {
  Tensor t(s);
  rng.fill_normal(t, 0.f, scale);
  return t;
}

// sum(w * y) in double.
inline double dot(const Tensor& w, const Tensor& y) {
  EXPECT_EQ(w.numel(), y.numel());
  double s = 0;
  for (int64_t i = 0; i < y.numel(); ++i) s += double(w[i]) * y[i];
  return s;
}

// Checks `analytic` = d/dt sum(w * fwd()) at (up to max_checks, evenly spread) elements of t by central
// differences. Error measure: |a - n| / max(|n|, floor * max|analytic|, 1e-3) <= tol.
inline void check_grad(const std::function<Tensor()>& fwd, Tensor& t, const Tensor& analytic, const Tensor& w,
                       const std::string& what, double eps = 1e-2, double tol = 2e-2, int max_checks = 48,
                       double floor = 0.05) {
  ASSERT_EQ(t.numel(), analytic.numel()) << what;
  double amax = 0;
  for (int64_t i = 0; i < analytic.numel(); ++i) amax = std::max(amax, double(std::fabs(analytic[i])));
  int64_t n = t.numel(), step = std::max<int64_t>(1, n / max_checks);
  double worst = 0;
  int64_t worst_i = -1;
  double worst_a = 0, worst_n = 0;
  for (int64_t i = 0; i < n; i += step) {
    float keep = t[i];
    t[i] = keep + float(eps);
    double lp = dot(w, fwd());
    t[i] = keep - float(eps);
    double lm = dot(w, fwd());
    t[i] = keep;
    double num = (lp - lm) / (2 * eps);
    double err = std::fabs(num - analytic[i]) / std::max({std::fabs(num), floor * amax, 1e-3});
    if (err > worst) worst = err, worst_i = i, worst_a = analytic[i], worst_n = num;
  }
  EXPECT_LE(worst, tol) << what << ": gradient mismatch at element " << worst_i << ": analytic " << worst_a
                        << " vs central difference " << worst_n;
}

// y[n,o,oy,ox] = b[o] + sum w[o,i,ky,kx] x[n,i,oy*s-p+ky, ox*s-p+kx]   (cross-correlation, zero padding)
inline Tensor naive_conv(const Tensor& x, const Tensor& w, const Tensor& b, int s, int p) {
  int N = int(x.dim(0)), C = int(x.dim(1)), H = int(x.dim(2)), W = int(x.dim(3));
  int O = int(w.dim(0)), k = int(w.dim(2));
  int Ho = (H + 2 * p - k) / s + 1, Wo = (W + 2 * p - k) / s + 1;
  Tensor y({N, O, Ho, Wo});
  for (int n = 0; n < N; ++n)
    for (int o = 0; o < O; ++o)
      for (int oy = 0; oy < Ho; ++oy)
        for (int ox = 0; ox < Wo; ++ox) {
          double acc = b.empty() ? 0.0 : b[o];
          for (int i = 0; i < C; ++i)
            for (int ky = 0; ky < k; ++ky)
              for (int kx = 0; kx < k; ++kx) {
                int iy = oy * s - p + ky, ix = ox * s - p + kx;
                if (iy < 0 || iy >= H || ix < 0 || ix >= W) continue;
                acc += double(w.at({o, i, ky, kx})) * x.at({n, i, iy, ix});
              }
          y.at({n, o, oy, ox}) = float(acc);
        }
  return y;
}

}  // namespace nn_test
