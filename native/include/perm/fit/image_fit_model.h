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
  // For a user's head, fitted on ours through the registration: render what carry_strands will show there. It
  // pushes every point out of the head (follow the leader, segment lengths kept), so hair that dips into our head,
  // hidden by it here, shows on the user's. With push_out each step's strands are pushed out of the head the
  // same way (the fit's sdf, so it must be given even with the penetration weight 0) before they are rendered,
  // and the image gradient passes straight through the push to the model's points. The penetration term still
  // sees the model's own points, and the result's strands are the model's, not pushed.
  bool push_out = false;
  float push_out_margin = 0.0005f;  // m above the skin: carry_strands' margin
  // Start θ at the kernel θ prior's centre (W or W+) whose render matches the image best (the image loss on
  // prior_probe_roots of the roots, one G + F pass per centre, β and so D as they are), or at the given start
  // (θ_avg) when that matches better. A prior's draws lie around its centres, and the average haircut between
  // them is one G rarely made: from θ_avg a fit of a long cut whose ends leave the frame grows every strand
  // beyond it (nothing in the image holds them). A model without centres in W / W+ starts as before.
  bool init_theta_from_prior = false;
  size_t prior_probe_roots = 2000;
  // Peak learning rate when the fit starts at a prior centre: such a start is near the target already. The tenth
  // model's round trip (224², 2 000 roots, 40 + 150 steps, seeds 1-4): 3D error 21 / 32 / 320 / 54 mm from θ_avg
  // at 0.05, 11 / 14 / 81 / 30 from the centre at 0.05, 3.7 / 6.4 / 56 / 18 at 0.02 (docs/FIT.md).
  float centre_learning_rate = 0.02f;
};

struct LatentImageFitResult {
  nn::Tensor theta, beta;     // best iterate (W+)
  Strands strands;            // its kept strands
  ImageLossTerms best, initial;  // initial: at the start the fit ran from (after the prior's probe)
  int best_step = 0;
  bool started_at_centre = false;  // init_theta_from_prior started θ at a prior centre (centre_learning_rate)
  std::vector<ImageLossTerms> history;
  bool cancelled = false;
  double seconds = 0;
};

// roots: #n*3 on the model's head (our frame). sdf: our head's (the penetration term; push_out). theta0/beta0:
// start (empty = θ_avg / β_avg). progress(step, total, terms) may return false to stop (step 0: during the prior's
// probe); cancel is polled every step. Returns the best iterate so far.
LatentImageFitResult fit_image_latents(model::PermModel& model, const std::vector<float>& roots, const Camera& camera,
                                       const ImageTarget& target, const SdfGrid* sdf,
                                       const LatentImageFitOptions& options, const nn::Tensor& theta0 = {},
                                       const nn::Tensor& beta0 = {},
                                       const std::function<bool(int, int, const ImageLossTerms&)>& progress = {},
                                       const std::atomic<bool>* cancel = nullptr);

}  // namespace perm::fit
