// fit_3d: Adam on θ, β (W+) through the whole Perm model (see perm/fit/fit3d.h).
#include "perm/fit/fit3d.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <numeric>
#include <stdexcept>
#include <vector>

#include "perm/codec.h"
#include "perm/hair.h"
#include "perm/scalp.h"
#include "perm/texture_fit.h"
#include "fit_detail.h"

namespace perm::fit {
namespace {

constexpr float kCm = 100.f;  // L_geo on centimetres, as the official code (position has units, the rest not)

using detail::fit_phase;
using detail::lr_ramp;
using Adam = detail::LatentAdam;

struct Target {
  const Strands* strands;
  std::vector<float> roots;       // #N*3
  nn::Tensor texture;             // [1,64,R,R] nearest-root codes
  std::vector<uint8_t> mask;      // #R*R
  size_t mask_count = 0;
};

// Loss of M(θ, β) against the target on the strands `idx` (all when empty) and, with grads, its gradients.
double evaluate(model::PermModel& m, const Target& tg, const nn::Tensor& theta, const nn::Tensor& beta,
                const std::vector<int32_t>& idx, float texture_weight, nn::Tensor* g_theta, nn::Tensor* g_beta) {
  const size_t n = idx.empty() ? tg.strands->num_strands() : idx.size();
  std::vector<float> roots(3 * n);
  Strands target = Strands::uniform(n, kStrandSamples);
  for (size_t j = 0; j < n; ++j) {
    const size_t i = idx.empty() ? j : size_t(idx[j]);
    std::memcpy(roots.data() + 3 * j, tg.roots.data() + 3 * i, sizeof(float) * 3);
    std::memcpy(target.points.data() + j * kStrandSamples * 3, tg.strands->points.data() + i * kStrandSamples * 3,
                sizeof(float) * kStrandSamples * 3);
  }
  model::FilterOptions off;
  off.enabled = false;
  const model::PermOutput& o = m.generate(theta, beta, roots.data(), n, off);
  // L_geo in centimetres.
  Strands pred_cm = o.strands, target_cm = target;
  for (float& p : pred_cm.points) p *= kCm;
  for (float& p : target_cm.points) p *= kCm;
  std::vector<float> grad(g_theta ? pred_cm.points.size() : 0);
  const GeoLoss geo = geo_loss(pred_cm, target_cm, g_theta ? grad.data() : nullptr);
  double loss = geo.total();
  // Texture L1 over the target's hair texels, mean over texels and channels, in centimetres.
  nn::Tensor g_tex;
  if (texture_weight > 0 && tg.mask_count) {
    const int64_t RR = tg.texture.dim(2) * tg.texture.dim(3), C = tg.texture.dim(1);
    const double scale = double(texture_weight) / double(tg.mask_count * C);
    if (g_theta) g_tex = nn::Tensor::zeros(tg.texture.shape());
    double l1 = 0;
    for (int64_t c = 0; c < C; ++c)
      for (int64_t t = 0; t < RR; ++t) {
        if (!tg.mask[t]) continue;
        const float d = (o.texture[c * RR + t] - tg.texture[c * RR + t]) * kCm;
        l1 += std::fabs(d);
        if (g_theta) g_tex[c * RR + t] = float(scale * kCm * (d > 0 ? 1 : d < 0 ? -1 : 0));
      }
    loss += scale * l1;
  }
  if (g_theta) {
    for (float& gv : grad) gv *= kCm;  // d/d(metres) = 100 d/d(cm)
    auto [gt, gb] = m.backward(grad.data(), g_tex);
    *g_theta = gt;
    *g_beta = gb;
  }
  return loss;
}

}  // namespace

Fit3DResult fit_3d(model::PermModel& m, const Head& head, const Strands& target, const Fit3DOptions& opt,
                   const Fit3DCallback& callback, const std::atomic<bool>* cancel) {
  const auto t_start = std::chrono::steady_clock::now();
  const size_t n = target.num_strands();
  if (n == 0) throw std::invalid_argument("fit_3d: the target has no strands");
  if (target.uniform_size() != size_t(kStrandSamples))
    throw std::invalid_argument("fit_3d: target strands must have exactly 100 points each (resample first)");
  for (float p : target.points)
    if (!std::isfinite(p)) throw std::invalid_argument("fit_3d: the target has non-finite points");
  if (opt.warmup_steps < 0 || opt.steps < 0 || opt.warmup_steps + opt.steps > 1000000)
    throw std::invalid_argument("fit_3d: steps must be in [0, 1e6]");
  if (!(opt.learning_rate > 0) || !std::isfinite(opt.learning_rate) || !(opt.noise >= 0) || !(opt.texture_weight >= 0))
    throw std::invalid_argument("fit_3d: learning_rate must be > 0, noise and texture_weight >= 0");
  if (!(opt.centre_learning_rate > 0) || !std::isfinite(opt.centre_learning_rate))
    throw std::invalid_argument("fit_3d: centre_learning_rate must be > 0");
  const model::PermGradScope grad(m);  // every step is generate() + backward(): keep the activations

  Target tg;
  tg.strands = &target;
  tg.roots.resize(3 * n);
  for (size_t i = 0; i < n; ++i)
    std::memcpy(tg.roots.data() + 3 * i, target.points.data() + i * kStrandSamples * 3, sizeof(float) * 3);
  const int R = m.config().texture_resolution();
  {
    TextureFitOptions to;
    to.resolution = R;
    to.iterations = 0;  // nearest-root codes: the L1 target and the encoder's input
    TextureFit tf = fit_texture(target, head, m.codec(), to);
    tg.texture = nn::Tensor({1, kMaxCoeffs, R, R});
    std::memcpy(tg.texture.data(), tf.texture.coeffs.data(), sizeof(float) * tg.texture.numel());
    tg.mask = tf.texture.mask;
    tg.mask_count = size_t(std::count(tg.mask.begin(), tg.mask.end(), uint8_t(1)));
  }

  nn::Tensor theta = m.theta_avg(), beta = m.beta_avg();
  if (opt.init_beta_from_encoder) {
    const int64_t RR = int64_t(R) * R;
    nn::Tensor res({1, kResidualCoeffs, R, R}), mask({1, 1, R, R});
    std::memcpy(res.data(), tg.texture.data() + kGuideCoeffs * RR, sizeof(float) * res.numel());
    for (int64_t t = 0; t < RR; ++t) mask[t] = tg.mask[t];
    beta = m.encode_beta(res, mask);
  }

  Fit3DResult r;
  const int total = opt.warmup_steps + opt.steps;
  if (opt.init_theta_from_prior) {
    // The centre whose hair is nearest the target on every k-th root (L_geo + texture; β and so D as they are).
    // The callback runs at step 0 while the probe runs, and may stop the fit.
    const size_t probe = std::clamp<size_t>(opt.prior_probe_roots, 1, n);
    std::vector<int32_t> idx(probe);
    for (size_t k = 0; k < probe; ++k) idx[k] = int32_t(k * n / probe);
    theta = detail::best_prior_centre(
        m, theta,
        [&](const nn::Tensor& th) { return evaluate(m, tg, th, beta, idx, opt.texture_weight, nullptr, nullptr); },
        [&](double best) {
          r.cancelled = r.cancelled || (cancel && cancel->load()) || (callback && !callback(0, total, best));
          return !r.cancelled;
        },
        &r.started_at_centre);
  }
  const float peak_lr = r.started_at_centre ? opt.centre_learning_rate : opt.learning_rate;

  const std::vector<int32_t> all;
  r.best_loss = evaluate(m, tg, theta, beta, all, opt.texture_weight, nullptr, nullptr);
  r.theta = theta.clone();
  r.beta = beta.clone();
  r.best_step = 0;
  {
    const model::PermOutput& o = m.last_output();
    r.initial_position_error = position_error(o.strands, target);
    r.initial_curvature_error = curvature_error(o.strands, target);
  }

  nn::Rng rng(opt.seed);
  Adam adam_t(size_t(theta.numel())), adam_b(size_t(beta.numel()));
  std::vector<int32_t> order(n);
  std::iota(order.begin(), order.end(), 0);
  const int eval_every = std::max(1, total / 20);
  for (int step = 1; step <= total && !r.cancelled; ++step) {
    if (cancel && cancel->load()) {
      r.cancelled = true;
      break;
    }
    const auto [warm, t] = fit_phase(step, opt.warmup_steps, opt.steps);
    const float lr = peak_lr * lr_ramp(t);
    const float sigma = opt.noise * std::pow(std::max(0.f, 1.f - t / 0.75f), 2.f);
    nn::Tensor th = theta.clone(), be = beta.clone();
    for (int64_t i = 0; i < th.numel(); ++i) th[i] += sigma * rng.normal();
    if (!warm)
      for (int64_t i = 0; i < be.numel(); ++i) be[i] += sigma * rng.normal();
    std::vector<int32_t> idx;
    if (opt.roots_per_step && opt.roots_per_step < n) {
      for (size_t k = 0; k < opt.roots_per_step; ++k) {
        const size_t j = k + size_t(rng.next_u64() % uint64_t(n - k));
        std::swap(order[k], order[j]);
      }
      idx.assign(order.begin(), order.begin() + opt.roots_per_step);
      std::sort(idx.begin(), idx.end());
    }
    nn::Tensor gt, gb;
    const double loss = evaluate(m, tg, th, be, idx, opt.texture_weight, &gt, &gb);
    adam_t.step(theta, gt, lr);
    if (!warm) adam_b.step(beta, gb, lr);
    if (step % eval_every == 0 || step == total) {
      const double full = evaluate(m, tg, theta, beta, all, opt.texture_weight, nullptr, nullptr);
      if (full < r.best_loss) {
        r.best_loss = full;
        r.theta = theta.clone();
        r.beta = beta.clone();
        r.best_step = step;
      }
    }
    if (callback && !callback(step, total, loss)) {
      r.cancelled = true;
      break;
    }
  }
  model::FilterOptions off;
  off.enabled = false;
  const model::PermOutput& o = m.generate(r.theta, r.beta, tg.roots.data(), n, off);
  r.position_error = position_error(o.strands, target);
  r.curvature_error = curvature_error(o.strands, target);
  r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_start).count();
  return r;
}

}  // namespace perm::fit
