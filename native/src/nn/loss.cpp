// Losses (loss.h).
#include "perm/nn/loss.h"

#include <cmath>
#include <stdexcept>

namespace perm::nn {

namespace {
void check_pair(const Tensor& p, const Tensor& t, const char* what) {
  if (!p.same_shape(t))
    throw std::invalid_argument(std::string(what) + ": prediction " + shape_str(p.shape()) + " and target " +
                                shape_str(t.shape()) + " differ");
  if (p.empty()) throw std::invalid_argument(std::string(what) + ": empty input");
}
}  // namespace

Loss l1_loss(const Tensor& pred, const Tensor& target) {
  check_pair(pred, target, "l1_loss");
  Loss r;
  r.grad = Tensor(pred.shape());
  const double inv = 1.0 / double(pred.numel());
  double s = 0;
  for (int64_t i = 0; i < pred.numel(); ++i) {
    float d = pred[i] - target[i];
    s += std::fabs(d);
    r.grad[i] = float(d > 0 ? inv : (d < 0 ? -inv : 0.0));
  }
  r.value = s * inv;
  return r;
}

Loss mse_loss(const Tensor& pred, const Tensor& target) {
  check_pair(pred, target, "mse_loss");
  Loss r;
  r.grad = Tensor(pred.shape());
  const double inv = 1.0 / double(pred.numel());
  double s = 0;
  for (int64_t i = 0; i < pred.numel(); ++i) {
    double d = double(pred[i]) - target[i];
    s += d * d;
    r.grad[i] = float(2.0 * d * inv);
  }
  r.value = s * inv;
  return r;
}

Loss softplus_loss(const Tensor& logits, float sign) {
  if (logits.empty()) throw std::invalid_argument("softplus_loss: empty input");
  if (sign != 1.f && sign != -1.f) throw std::invalid_argument("softplus_loss: sign must be +1 or -1");
  Loss r;
  r.grad = Tensor(logits.shape());
  const double inv = 1.0 / double(logits.numel());
  double s = 0;
  for (int64_t i = 0; i < logits.numel(); ++i) {
    double z = double(sign) * logits[i];
    s += z > 20 ? z : std::log1p(std::exp(z));
    double sig = z > 20 ? 1.0 : 1.0 / (1.0 + std::exp(-z));
    r.grad[i] = float(sign * sig * inv);
  }
  r.value = s * inv;
  return r;
}

}  // namespace perm::nn
