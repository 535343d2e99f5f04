// Losses: each returns the scalar value (double) and the gradient w.r.t. its first argument (same shape).
#pragma once

#include "perm/nn/tensor.h"

namespace perm::nn {

struct Loss {
  double value = 0;
  Tensor grad;  // d value / d pred, shape of pred
};

// mean |pred - target| (subgradient 0 at equality), as torch l1_loss(reduction='mean').
Loss l1_loss(const Tensor& pred, const Tensor& target);
// mean (pred - target)^2.
Loss mse_loss(const Tensor& pred, const Tensor& target);
// mean softplus(sign * logits), sign = +1 or -1 (softplus beta 1, threshold 20). The non-saturating GAN
// losses are: generator softplus_loss(D(G(z)), -1); discriminator softplus_loss(D(fake), +1) +
// softplus_loss(D(real), -1).
Loss softplus_loss(const Tensor& logits, float sign);

}  // namespace perm::nn
