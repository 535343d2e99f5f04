// 3D hair parameterisation (PERM_REFERENCE §7.3): target strands -> θ, β (both W+) of a Perm model, by Adam
// on L_geo between M(θ, β, target roots) and the target, plus an L1 between the model's texture and the
// target's texture (nearest-root codes, inside the target's mask only).
//
// As the official projector: warm-up on θ (β fixed), then θ and β jointly; Adam (0.9, 0.999), lr 0.1 with the
// official ramp (linear warm-up over the first 5 %, cosine ramp-down over the last 25 %), latent noise of std
// 0.05·max(0, 1 − t/0.75)² added before each forward. Beyond it: β starts from the VAE encoder of the
// target's residual texture (not β_avg), the texture L1 skips bald texels (§9.7), each step may use a random
// subset of the roots, and the best iterate (lowest loss on all roots) is returned, not the last.
// Units: strands in our frame (metres); L_geo is evaluated on strands in centimetres, as the official code.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>

#include "perm/model/perm.h"
#include "perm/strands.h"

namespace perm::fit {

struct Fit3DOptions {
  int warmup_steps = 60;       // θ only (official: 1000)
  int steps = 180;             // θ and β (official: 9000)
  float learning_rate = 0.1f;  // peak; ramped as the official projector
  float noise = 0.05f;         // latent noise std at t = 0 (0 = none)
  float texture_weight = 1.f;  // weight of the texture L1 (0 = off)
  size_t roots_per_step = 4000;  // random subset per step (0 = all roots)
  bool init_beta_from_encoder = true;
  // Start θ at the kernel θ prior's centre (W or W+) whose hair is nearest the target (L_geo + texture on
  // prior_probe_roots of the roots, one G + F pass per centre; β and so D stay as they are), or at θ_avg when
  // that is nearer. Off by default; a model without centres in W / W+ starts at θ_avg either way.
  bool init_theta_from_prior = false;
  size_t prior_probe_roots = 500;
  // Peak learning rate when the fit starts at a prior centre (init_theta_from_prior found one nearer than θ_avg).
  // On the model's own samples a lower one is better (self-recovery seed 7, noise 0, 60 + 600 steps: 0.86 mm at
  // 0.1, 0.52 at 0.05, 0.30 at 0.02; at short budgets 0.1 may not leave the centre at all); on grooms the model did
  // not make a higher one is (6 held-out engine styles at the defaults: mean 8.1 mm at 0.1, 8.7 at 0.05, 9.9 at
  // 0.02, 9.2 from θ_avg at 0.1). 0.05 is better than θ_avg on both (docs/FIT.md).
  float centre_learning_rate = 0.05f;
  uint64_t seed = 303;         // noise and root subsets (the official default seed)
};

// Result of PermModel.fit3d (best iterate; errors in metres, 1/m).
struct Fit3DResult {
  nn::Tensor theta, beta;      // best iterate, W+ [theta_ws, w_dim], [beta_ws, w_dim]
  int best_step = 0;           // 0 = the initialisation
  bool started_at_centre = false;  // init_theta_from_prior started θ at a prior centre (centre_learning_rate)
  double best_loss = 0;        // L_geo (cm) + texture term on all roots
  double position_error = 0;   // metres, mean over points (§7.2) of the best iterate vs the target
  double curvature_error = 0;  // 1/metre
  double initial_position_error = 0, initial_curvature_error = 0;
  double seconds = 0;
  bool cancelled = false;
};

// Called after every step with (step, total steps, loss of the step); return false to stop (cancel).
using Fit3DCallback = std::function<bool(int step, int total, double loss)>;

// target: strands of exactly 100 points rooted on the head (resample first); the model must have its head
// set. Throws std::invalid_argument (empty target, wrong point count, non-finite points, bad options).
// A cancelled fit still returns the best iterate so far (cancelled = true).
Fit3DResult fit_3d(model::PermModel& model, const Head& head, const Strands& target, const Fit3DOptions& options = {},
                   const Fit3DCallback& callback = nullptr, const std::atomic<bool>* cancel = nullptr);

}  // namespace perm::fit
