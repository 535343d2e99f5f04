// Adam / AdamW and parameter EMA (optim.h).
#include "perm/nn/optim.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace perm::nn {

Adam::Adam(std::vector<Parameter*> params, AdamOptions opt) : params_(std::move(params)), opt_(opt) {
  if (!(opt.lr >= 0) || !(opt.beta1 >= 0 && opt.beta1 < 1) || !(opt.beta2 >= 0 && opt.beta2 < 1) ||
      !(opt.eps > 0) || !(opt.weight_decay >= 0))
    throw std::invalid_argument("Adam: options out of range (lr >= 0, betas in [0,1), eps > 0, weight_decay >= 0)");
  for (Parameter* p : params_) {
    if (!p) throw std::invalid_argument("Adam: null parameter");
    if (!p->grad.empty() && !p->has_grad())
      throw std::invalid_argument("Adam: parameter '" + p->name + "' has grad " + shape_str(p->grad.shape()) +
                                  " for value " + shape_str(p->value.shape()));
    p->grad_buffer();  // training starts: the gradient storage step() reads (zeros if none yet)
    m_.push_back(Tensor::zeros(p->value.shape()));
    v_.push_back(Tensor::zeros(p->value.shape()));
  }
}

namespace {
std::vector<Parameter*> raw(const std::vector<NamedParameter>& ps) {
  std::vector<Parameter*> r;
  for (auto& p : ps) r.push_back(p.param);
  return r;
}
}  // namespace

Adam::Adam(const std::vector<NamedParameter>& params, AdamOptions opt) : Adam(raw(params), opt) {}

void Adam::step() {
  ++t_;
  const double bc1 = 1.0 - std::pow(double(opt_.beta1), double(t_));
  const double bc2 = 1.0 - std::pow(double(opt_.beta2), double(t_));
  const float b1 = opt_.beta1, b2 = opt_.beta2, lr = opt_.lr, wd = opt_.weight_decay, eps = opt_.eps;
  const float step_size = float(lr / bc1);
  const float inv_sqrt_bc2 = float(1.0 / std::sqrt(bc2));
  for (size_t k = 0; k < params_.size(); ++k) {
    Parameter& p = *params_[k];
    float* w = p.value.data();
    const float* g = p.grad.data();
    float* m = m_[k].data();
    float* v = v_[k].data();
    const int64_t n = p.value.numel();
#pragma omp parallel for schedule(static) if (n > 65536)
    for (int64_t i = 0; i < n; ++i) {
      float gi = g[i];
      if (wd != 0.f) {
        if (opt_.decoupled)
          w[i] *= 1.f - lr * wd;
        else
          gi += wd * w[i];
      }
      m[i] = b1 * m[i] + (1.f - b1) * gi;
      v[i] = b2 * v[i] + (1.f - b2) * gi * gi;
      w[i] -= step_size * m[i] / (std::sqrt(v[i]) * inv_sqrt_bc2 + eps);
    }
  }
}

void Adam::zero_grad() {
  for (Parameter* p : params_) p->zero_grad();
}

Ema::Ema(std::vector<NamedParameter> ema, std::vector<NamedParameter> source, std::vector<NamedBuffer> ema_buffers,
         std::vector<NamedBuffer> source_buffers)
    : ema_(std::move(ema)), src_(std::move(source)), ema_buf_(std::move(ema_buffers)),
      src_buf_(std::move(source_buffers)) {
  if (ema_.size() != src_.size() || ema_buf_.size() != src_buf_.size())
    throw std::invalid_argument("Ema: " + std::to_string(ema_.size()) + " ema parameters for " +
                                std::to_string(src_.size()) + " source parameters (or buffer counts differ)");
  for (size_t i = 0; i < ema_.size(); ++i)
    if (ema_[i].name != src_[i].name || !ema_[i].param->value.same_shape(src_[i].param->value))
      throw std::invalid_argument("Ema: parameter " + std::to_string(i) + " '" + ema_[i].name + "' " +
                                  shape_str(ema_[i].param->value.shape()) + " does not match source '" +
                                  src_[i].name + "' " + shape_str(src_[i].param->value.shape()));
  for (size_t i = 0; i < ema_buf_.size(); ++i)
    if (ema_buf_[i].name != src_buf_[i].name || ema_buf_[i].buffer->numel() != src_buf_[i].buffer->numel())
      throw std::invalid_argument("Ema: buffer '" + ema_buf_[i].name + "' does not match source '" +
                                  src_buf_[i].name + "'");
}

double Ema::update(double cur_nimg, int batch, double half_life_kimg, double rampup) {
  if (batch <= 0 || !(half_life_kimg >= 0) || !(rampup >= 0) || !(cur_nimg >= 0))
    throw std::invalid_argument("Ema::update: batch must be > 0 and half-life, ramp-up, cur_nimg >= 0");
  double ema_nimg = half_life_kimg * 1000.0;
  if (rampup > 0) ema_nimg = std::min(ema_nimg, cur_nimg * rampup);
  const double beta = std::pow(0.5, double(batch) / std::max(ema_nimg, 1e-8));
  const float bf = float(beta);
  for (size_t k = 0; k < ema_.size(); ++k) {
    float* e = ema_[k].param->value.data();
    const float* s = src_[k].param->value.data();
    for (int64_t i = 0; i < ema_[k].param->value.numel(); ++i) e[i] = s[i] + (e[i] - s[i]) * bf;
  }
  for (size_t k = 0; k < ema_buf_.size(); ++k)
    std::copy(src_buf_[k].buffer->begin(), src_buf_[k].buffer->end(), ema_buf_[k].buffer->begin());
  return beta;
}

void Ema::copy_from_source() {
  for (size_t k = 0; k < ema_.size(); ++k)
    std::copy(src_[k].param->value.begin(), src_[k].param->value.end(), ema_[k].param->value.begin());
  for (size_t k = 0; k < ema_buf_.size(); ++k)
    std::copy(src_buf_[k].buffer->begin(), src_buf_[k].buffer->end(), ema_buf_[k].buffer->begin());
}

}  // namespace perm::nn
