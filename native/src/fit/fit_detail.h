// Private to fit/: the latent optimiser shared by the 3D and the image fits of θ, β.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#include "perm/model/perm.h"
#include "perm/nn/tensor.h"

namespace perm::fit::detail {

// The official projector's learning-rate schedule at t in [0, 1] (PERM_REFERENCE §7.3): linear warm-up over
// the first 5 %, cosine ramp-down over the last 25 %.
inline float lr_ramp(float t) {
  float r = std::min(1.f, (1.f - t) / 0.25f);
  r = 0.5f - 0.5f * std::cos(float(M_PI) * r);
  return r * std::min(1.f, t / 0.05f);
}

// Where step (1-based) of a fit with `warmup` θ-only steps, then `steps` steps on θ and β, stands: its phase
// and t in [0, 1] within that phase (the learning-rate ramp and the noise restart for each phase).
struct FitPhase {
  bool warm;  // the θ-only warm-up
  float t;
};
inline FitPhase fit_phase(int step, int warmup, int steps) {
  const bool warm = step <= warmup;
  const int len = warm ? warmup : steps, s = warm ? step : step - warmup;
  return {warm, float(s - 1) / float(std::max(1, len - 1))};
}

// Adam (0.9, 0.999, 1e-8) on one latent tensor, with optional decoupled weight decay toward `avg`
// (x <- x - lr * wd * (x - avg)).
struct LatentAdam {
  std::vector<float> m, v;
  int t = 0;
  explicit LatentAdam(size_t n) : m(n, 0.f), v(n, 0.f) {}
  void step(nn::Tensor& x, const nn::Tensor& g, float lr, float wd = 0.f, const nn::Tensor* avg = nullptr) {
    ++t;
    const float b1 = 0.9f, b2 = 0.999f, eps = 1e-8f;
    const float c1 = 1.f - std::pow(b1, float(t)), c2 = 1.f - std::pow(b2, float(t));
    for (int64_t i = 0; i < x.numel(); ++i) {
      m[i] = b1 * m[i] + (1 - b1) * g[i];
      v[i] = b2 * v[i] + (1 - b2) * g[i] * g[i];
      const float xi = x[i];
      x[i] = xi - lr * (m[i] / c1) / (std::sqrt(v[i] / c2) + eps) - (avg && wd > 0 ? lr * wd * (xi - (*avg)[i]) : 0.f);
    }
  }
};

inline double total_of(double loss) { return loss; }

// The start of a fit at the kernel θ prior's centres: the centre (as W+) whose loss(θ) is lowest, or `start` when
// its own loss is lower (and when the model has no centres in W / W+); *at_centre says which. loss(θ) returns a
// double or terms with a total (total_of); keep_going(best so far) is asked before every centre, and false stops
// the probe there (a cancel). No gradient state is kept.
template <class Loss, class KeepGoing>
nn::Tensor best_prior_centre(model::PermModel& m, const nn::Tensor& start, const Loss& loss,
                             const KeepGoing& keep_going, bool* at_centre) {
  *at_centre = false;
  const model::LatentPriors& pr = m.priors();
  if (!pr.has_theta_prior_centres() || pr.theta_prior_in_z()) return start;
  const model::PermGradScope inference(m, false);  // no activations kept per centre
  const int K = pr.theta_prior_kernels();
  const size_t size = pr.theta_prior_centres().size() / size_t(K);
  const int w = m.config().guide.w_dim;
  const std::vector<int64_t> shape = pr.theta_prior_in_wplus() ? std::vector<int64_t>{int64_t(size) / w, w}
                                                                : std::vector<int64_t>{w};
  nn::Tensor best = start.clone();
  auto best_loss = loss(start);
  for (int c = 0; c < K && keep_going(best_loss); ++c) {
    nn::Tensor t(shape);
    std::memcpy(t.data(), pr.theta_prior_centres().data() + size_t(c) * size, sizeof(float) * size);
    const nn::Tensor th = m.theta_wplus(t);
    auto l = loss(th);
    if (total_of(l) < total_of(best_loss)) {
      best_loss = l;
      best = th;
      *at_centre = true;
    }
  }
  return best;
}

}  // namespace perm::fit::detail
