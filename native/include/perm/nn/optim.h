// Optimisers (Adam, AdamW) and the exponential moving average of parameters (StyleGAN2 G_ema).
#pragma once

#include <cstdint>
#include <vector>

#include "perm/nn/module.h"

namespace perm::nn {

struct AdamOptions {
  float lr = 1e-3f;
  float beta1 = 0.9f, beta2 = 0.999f;
  float eps = 1e-8f;
  float weight_decay = 0.f;
  bool decoupled = false;  // false: Adam (L2 added to the gradient, as torch.optim.Adam); true: AdamW
};

// torch.optim.Adam / AdamW (amsgrad off). step() reads Parameter::grad and updates Parameter::value:
//   g = grad (+ wd*value for Adam); value *= 1 - lr*wd for AdamW; m = b1 m + (1-b1) g;
//   v = b2 v + (1-b2) g^2; value -= lr * (m / (1-b1^t)) / (sqrt(v / (1-b2^t)) + eps).
class Adam {
 public:
  Adam(std::vector<Parameter*> params, AdamOptions opt);
  Adam(const std::vector<NamedParameter>& params, AdamOptions opt);
  void step();
  void zero_grad();
  AdamOptions& options() { return opt_; }  // e.g. to change lr per step
  int64_t steps() const { return t_; }
  // Moment estimates, one per parameter (same shapes), for checkpoints.
  std::vector<Tensor>& exp_avg() { return m_; }
  std::vector<Tensor>& exp_avg_sq() { return v_; }
  void set_steps(int64_t t) { t_ = t; }

 private:
  std::vector<Parameter*> params_;
  AdamOptions opt_;
  std::vector<Tensor> m_, v_;
  int64_t t_ = 0;
};

// StyleGAN2-ADA EMA: ema_nimg = half_life_kimg*1000, with ramp-up r > 0 ema_nimg = min(ema_nimg,
// cur_nimg*r); beta = 0.5^(batch / max(ema_nimg, 1e-8)); ema = param + (ema - param)*beta. Buffers are
// copied. `ema` and `source` must list the same names and shapes (checked, std::invalid_argument).
class Ema {
 public:
  Ema(std::vector<NamedParameter> ema, std::vector<NamedParameter> source,
      std::vector<NamedBuffer> ema_buffers = {}, std::vector<NamedBuffer> source_buffers = {});
  // cur_nimg: images seen so far (after this step); batch: images in this step. Returns beta.
  double update(double cur_nimg, int batch, double half_life_kimg, double rampup = 0.0);
  // Copy source -> ema (at the start of training).
  void copy_from_source();

 private:
  std::vector<NamedParameter> ema_, src_;
  std::vector<NamedBuffer> ema_buf_, src_buf_;
};

}  // namespace perm::nn
