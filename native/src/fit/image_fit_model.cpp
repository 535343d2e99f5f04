// fit_image_latents: image_loss gradients through M(θ, β, R) (see perm/fit/image_fit_model.h).
#include "perm/fit/image_fit_model.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <stdexcept>

#include "fit_detail.h"
#include "../scalp/push_out.h"
#include "perm/fit/losses.h"

namespace perm::fit {

inline double total_of(const ImageLossTerms& t) { return t.total; }  // for detail::best_prior_centre

namespace {

using detail::fit_phase;
using detail::lr_ramp;
using Adam = detail::LatentAdam;

}  // namespace

LatentImageFitResult fit_image_latents(model::PermModel& m, const std::vector<float>& roots, const Camera& camera,
                                       const ImageTarget& target, const SdfGrid* sdf,
                                       const LatentImageFitOptions& opt, const nn::Tensor& theta0,
                                       const nn::Tensor& beta0,
                                       const std::function<bool(int, int, const ImageLossTerms&)>& progress,
                                       const std::atomic<bool>* cancel) {
  const auto t0 = std::chrono::steady_clock::now();
  if (roots.empty() || roots.size() % 3) throw std::invalid_argument("fit_image_latents: roots must be #n*3, n >= 1");
  if (opt.warmup_steps < 0 || opt.steps < 0 || opt.warmup_steps + opt.steps > 100000)
    throw std::invalid_argument("fit_image_latents: steps must be in [0, 1e5]");
  if (!(opt.learning_rate > 0) || !(opt.centre_learning_rate > 0) || !(opt.weight_decay >= 0))
    throw std::invalid_argument(
        "fit_image_latents: learning_rate and centre_learning_rate must be > 0, weight_decay >= 0");
  if (target.width != camera.width || target.height != camera.height)
    throw std::invalid_argument("fit_image_latents: the target and the camera differ in size");
  if (opt.push_out && !sdf) throw std::invalid_argument("fit_image_latents: push_out needs the head's sdf");
  if (opt.push_out && !(opt.push_out_margin >= 0 && opt.push_out_margin < 0.01f))
    throw std::invalid_argument("fit_image_latents: push_out_margin must be in [0, 0.01) m");
  const model::PermGradScope grad(m);  // every step is generate() + backward(): keep the activations
  const nn::Tensor t_avg = m.theta_avg(), b_avg = m.beta_avg();
  nn::Tensor theta = theta0.empty() ? t_avg.clone() : m.theta_wplus(theta0);
  nn::Tensor beta = beta0.empty() ? b_avg.clone() : m.beta_wplus(beta0);

  LatentImageFitResult r;
  RasterWorkspace ws;              // the rasteriser's buffers, reused from step to step
  std::vector<float> grad_points;  // d loss / d points, #P*3
  Strands shown;                   // push_out: the strands as the carry will show them
  ImageLossWeights no_penetration = opt.weights;
  no_penetration.penetration = 0;
  auto eval_at = [&](const nn::Tensor& th, const nn::Tensor& be, const std::vector<float>& at, nn::Tensor* gt,
                     nn::Tensor* gb) {
    const model::PermOutput& o = m.generate(th, be, at.data(), at.size() / 3, opt.filter);
    ImageLossTerms terms;
    if (!opt.push_out) {
      terms = image_loss(o.strands, camera, target, opt.raster, opt.weights, sdf, nullptr,
                         gt ? &grad_points : nullptr, nullptr, &ws);
    } else {
      shown = o.strands;
      for (size_t s = 0; s < shown.num_strands(); ++s)
        scalp_detail::push_strand_out(*sdf, shown.points.data() + 3 * size_t(shown.offsets[s]),
                                      size_t(shown.offsets[s + 1] - shown.offsets[s]), opt.push_out_margin);
      terms = image_loss(shown, camera, target, opt.raster, no_penetration, nullptr, nullptr,
                         gt ? &grad_points : nullptr, nullptr, &ws);
      if (opt.weights.penetration != 0) {  // on the model's own points
        std::vector<float> pg;
        terms.penetration = penetration_loss(o.strands, *sdf, opt.weights.penetration_margin, gt ? &pg : nullptr);
        terms.total += opt.weights.penetration * terms.penetration;
        for (size_t i = 0; i < pg.size(); ++i) grad_points[i] += opt.weights.penetration * pg[i];
      }
    }
    if (gt) {
      if (o.strands.num_strands() == 0) {
        *gt = nn::Tensor::zeros(th.shape());
        *gb = nn::Tensor::zeros(be.shape());
      } else {
        std::tie(*gt, *gb) = m.backward(grad_points.data());
      }
    }
    return terms;
  };
  auto eval = [&](const nn::Tensor& th, const nn::Tensor& be, nn::Tensor* gt, nn::Tensor* gb) {
    return eval_at(th, be, roots, gt, gb);
  };
  const int total = opt.warmup_steps + opt.steps;
  if (opt.init_theta_from_prior) {
    // The centre whose render has the lowest image loss on every k-th root (β and so D as they are). Progress
    // runs at step 0 while the probe runs, and may stop the fit.
    const size_t probe = std::clamp<size_t>(opt.prior_probe_roots, 1, roots.size() / 3);
    std::vector<float> sub(3 * probe);
    for (size_t k = 0; k < probe; ++k)
      std::memcpy(&sub[3 * k], &roots[3 * (k * (roots.size() / 3) / probe)], sizeof(float) * 3);
    theta = detail::best_prior_centre(
        m, theta, [&](const nn::Tensor& th) { return eval_at(th, beta, sub, nullptr, nullptr); },
        [&](const ImageLossTerms& best) {
          r.cancelled = r.cancelled || (cancel && cancel->load()) || (progress && !progress(0, total, best));
          return !r.cancelled;
        },
        &r.started_at_centre);
  }
  const float peak_lr = r.started_at_centre ? opt.centre_learning_rate : opt.learning_rate;
  r.initial = r.best = eval(theta, beta, nullptr, nullptr);
  r.theta = theta.clone();
  r.beta = beta.clone();
  r.strands = m.last_output().strands;
  Adam at(size_t(theta.numel())), ab(size_t(beta.numel()));
  for (int step = 1; step <= total && !r.cancelled; ++step) {
    if (cancel && cancel->load()) {
      r.cancelled = true;
      break;
    }
    const auto [warm, t] = fit_phase(step, opt.warmup_steps, opt.steps);
    const float lr = peak_lr * lr_ramp(t);
    nn::Tensor gt, gb;
    const ImageLossTerms terms = eval(theta, beta, &gt, &gb);
    r.history.push_back(terms);
    if (terms.total < r.best.total) {  // the loss of the latents before this step's update
      r.best = terms;
      r.theta = theta.clone();
      r.beta = beta.clone();
      r.best_step = step - 1;
      r.strands = m.last_output().strands;
    }
    at.step(theta, gt, lr, opt.weight_decay, &t_avg);
    if (!warm) ab.step(beta, gb, lr, opt.weight_decay, &b_avg);
    if (progress && !progress(step, total, terms)) {
      r.cancelled = true;
      break;
    }
  }
  if (!r.cancelled) {  // the final update has not been evaluated yet
    const ImageLossTerms last = eval(theta, beta, nullptr, nullptr);
    if (last.total < r.best.total) {
      r.best = last;
      r.theta = theta.clone();
      r.beta = beta.clone();
      r.best_step = total;
      r.strands = m.last_output().strands;
    }
  }
  r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return r;
}

}  // namespace perm::fit
