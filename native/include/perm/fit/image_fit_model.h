// Single-view image fit of a Perm model: θ, β (W+) such that M(θ, β, R) seen by the camera matches the
// image's hair mask and orientation map (image_loss of perm/fit/image_fit.h), with a prior pulling θ, β
// toward their averages (decoupled weight decay, as the paper's fitting) and the head's signed distance
// keeping strands out of the head. Adam with the official ramp; warm-up on θ, then θ and β; best iterate.
#pragma once

#include <atomic>
#include <functional>
#include <vector>

#include "perm/fit/image_fit.h"
#include "perm/model/perm.h"

namespace perm::fit {

struct LatentImageFitOptions {
  int warmup_steps = 40;      // θ only
  int steps = 120;            // θ and β
  float learning_rate = 0.05f;
  float weight_decay = 0.02f; // per unit lr: x <- x - lr * wd * (x - avg)
  RasterOptions raster;
  ImageLossWeights weights;   // its `length` term is unused (strands come from the model)
  model::FilterOptions filter;  // bald/short strands are not drawn
};

struct LatentImageFitResult {
  nn::Tensor theta, beta;     // best iterate (W+)
  Strands strands;            // its kept strands
  ImageLossTerms best, initial;
  int best_step = 0;
  std::vector<ImageLossTerms> history;
  bool cancelled = false;
  double seconds = 0;
};

// roots: #n*3 on the model's head (our frame). theta0/beta0: start (empty = θ_avg / β_avg). progress(step,
// total, terms) may return false to stop; cancel is polled every step. Returns the best iterate so far.
LatentImageFitResult fit_image_latents(model::PermModel& model, const std::vector<float>& roots, const Camera& camera,
                                       const ImageTarget& target, const SdfGrid* sdf,
                                       const LatentImageFitOptions& options, const nn::Tensor& theta0 = {},
                                       const nn::Tensor& beta0 = {},
                                       const std::function<bool(int, int, const ImageLossTerms&)>& progress = {},
                                       const std::atomic<bool>* cancel = nullptr);

}  // namespace perm::fit
