// Initialisers, all driven by the deterministic perm::nn::Rng (same seed -> same bits everywhere).
#pragma once

#include "perm/nn/tensor.h"

namespace perm::nn {

// N(0, std^2), e.g. equalised layers: std = 1/lr_mul.
void init_normal(Tensor& t, Rng& rng, float std = 1.f);
// He/kaiming normal: N(0, gain^2/fan_in) (gain sqrt(2) for ReLU).
void init_kaiming_normal(Tensor& t, Rng& rng, int64_t fan_in, float gain = 1.41421356f);
// torch's default for Conv2d / Linear weights (kaiming_uniform, a = sqrt(5)) and biases:
// U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
void init_torch_default(Tensor& t, Rng& rng, int64_t fan_in);

}  // namespace perm::nn
