// LatentPriors (perm/model/latent_priors.h): the θ and β priors, the rejection rules, their draws' algebra
// and their model-file tensors.
#include "perm/model/latent_priors.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <set>
#include <stdexcept>

#include "perm/nn/tensor.h"
#include "perm/safetensors.h"

namespace perm::model {

LatentPriors::LatentPriors(const PermConfig& cfg)
    : guide_w_dim_(cfg.guide.w_dim), theta_ws_(cfg.theta_ws()), z_dim_(cfg.guide.z_dim),
      residual_w_dim_(cfg.residual.w_dim), truncation_cutoff_(cfg.truncation_cutoff) {}

// ---- rules --------------------------------------------------------------------------------------------------

void ThetaRejection::validate() const {
  const ThetaRejection& r = *this;
  if (!(r.max_share >= 0 && r.max_share < 1))
    throw std::invalid_argument("theta rejection: max_share must be in [0, 1) (got " + std::to_string(r.max_share) + ")");
  if (!(r.margin >= 0 && r.margin <= 0.05f))
    throw std::invalid_argument("theta rejection: margin must be in [0, 0.05] m (got " + std::to_string(r.margin) + ")");
  if (r.max_tries < 1 || r.max_tries > 1000)
    throw std::invalid_argument("theta rejection: max_tries must be in [1, 1000] (got " + std::to_string(r.max_tries) + ")");
  if (r.centre_tries < 1 || r.centre_tries > r.max_tries)
    throw std::invalid_argument("theta rejection: centre_tries must be in [1, max_tries = " + std::to_string(r.max_tries) +
                                "] (got " + std::to_string(r.centre_tries) + ")");
  if (!(r.shrink > 0 && r.shrink <= 1))
    throw std::invalid_argument("theta rejection: shrink must be in (0, 1] (got " + std::to_string(r.shrink) + ")");
}

void BetaRejection::validate() const {
  const BetaRejection& r = *this;
  if (!(r.max_share >= 0 && r.max_share < 1))
    throw std::invalid_argument("beta rejection: max_share must be in [0, 1) (got " + std::to_string(r.max_share) + ")");
  if (!(r.margin >= 0 && r.margin <= 0.05f))
    throw std::invalid_argument("beta rejection: margin must be in [0, 0.05] m (got " + std::to_string(r.margin) + ")");
  if (!(r.min_length >= 0 && r.min_length <= 0.5f))
    throw std::invalid_argument("beta rejection: min_length must be in [0, 0.5] m (got " + std::to_string(r.min_length) + ")");
  if (r.max_tries < 1 || r.max_tries > 1000)
    throw std::invalid_argument("beta rejection: max_tries must be in [1, 1000] (got " + std::to_string(r.max_tries) + ")");
  if (!(r.kink_min_reach >= 0 && r.kink_min_reach <= 0.5f))
    throw std::invalid_argument("beta rejection: kink_min_reach must be in [0, 0.5] m (got " +
                                std::to_string(r.kink_min_reach) + ")");
  if (!(r.max_curvature >= 0 && r.max_curvature <= 1e5f))
    throw std::invalid_argument("beta rejection: max_curvature must be in [0, 1e5] 1/m (got " +
                                std::to_string(r.max_curvature) + ")");
}

SpoiltLimits BetaRejection::limits() const {
  SpoiltLimits l;
  l.min_length = min_length;
  l.penetration_depth = margin;
  l.max_curvature = max_curvature;
  l.kink_min_reach = kink_min_reach;
  return l;
}

std::string BetaRejection::describe_spoilt() const {
  const BetaRejection& r = *this;
  char buf[160];
  std::snprintf(buf, sizeof buf, "shorter than %.1f cm, %.1f mm inside the head", 100 * r.min_length, 1000 * r.margin);
  std::string s = buf;
  if (r.max_curvature > 0) {
    std::snprintf(buf, sizeof buf, ", kinked (mean curvature above %.0f 1/m", r.max_curvature);
    s += buf;
    if (r.kink_min_reach > 0) {
      std::snprintf(buf, sizeof buf, ", reaching %.1f cm or more", 100 * r.kink_min_reach);
      s += buf;
    }
    s += ")";
  }
  return s + " or flung out";
}

void LatentPriors::set_theta_rejection(const ThetaRejection* rule) {
  if (!rule) {
    theta_rejection_on_ = false;
    theta_rejection_ = ThetaRejection{};
    return;
  }
  rule->validate();
  theta_rejection_ = *rule;
  theta_rejection_on_ = true;
}

void LatentPriors::set_beta_rejection(const BetaRejection* rule) {
  if (!rule) {
    beta_rejection_on_ = false;
    beta_rejection_ = BetaRejection{};
    return;
  }
  rule->validate();
  beta_rejection_ = *rule;
  beta_rejection_on_ = true;
}

// ---- θ prior ------------------------------------------------------------------------------------------------

int LatentPriors::theta_prior_kernels() const {
  return theta_mean_.empty() ? 0 : int(theta_centres_.size() / theta_mean_.size());
}

int LatentPriors::theta_prior_components() const {
  return theta_mean_.empty() ? 0 : int(theta_axes_.size() / theta_mean_.size());
}

bool LatentPriors::theta_prior_in_wplus() const {
  return !theta_z_ && theta_mean_.size() == size_t(theta_ws_) * size_t(guide_w_dim_) && theta_ws_ > 1;
}

void LatentPriors::set_theta_prior(const std::vector<float>& mean, const std::vector<float>& axes, bool in_z,
                                const std::vector<float>& centres, float bandwidth) {
  if (mean.empty() && axes.empty()) {
    if (!centres.empty()) throw std::invalid_argument("theta prior: centres need a mean and axes");
    theta_mean_.clear();
    theta_axes_.clear();
    theta_centres_.clear();
    theta_bandwidth_ = 1.f;
    theta_z_ = false;
    beta_centres_.clear();
    beta_centre_bandwidth_ = 0.f;
    return;
  }
  const size_t wd = size_t(guide_w_dim_), nws = size_t(theta_ws_), zd = size_t(z_dim_);
  const std::string w = std::to_string(wd);
  if (in_z && mean.size() != zd)
    throw std::invalid_argument("theta prior: a prior in Z needs a mean of z_dim = " + std::to_string(zd) +
                                " values (got " + std::to_string(mean.size()) + ")");
  if (!in_z && mean.size() != wd && mean.size() != nws * wd)
    throw std::invalid_argument("theta prior: mean has " + std::to_string(mean.size()) + " values, expected w_dim = " +
                                w + " (W) or theta_ws x w_dim = " + std::to_string(nws * wd) + " (W+)");
  if (axes.empty() || axes.size() % mean.size() != 0 || axes.size() / mean.size() > zd)
    throw std::invalid_argument("theta prior: axes must be [k, " + std::to_string(mean.size()) + "] with 1 <= k <= z_dim = " +
                                std::to_string(zd) + " (got " + std::to_string(axes.size()) + " values)");
  for (float v : mean)
    if (!std::isfinite(v)) throw std::invalid_argument("theta prior: mean has a non-finite value");
  for (float v : axes)
    if (!std::isfinite(v)) throw std::invalid_argument("theta prior: axes have a non-finite value");
  if (!centres.empty()) {
    const size_t K = centres.size() / mean.size();
    if (centres.size() % mean.size() != 0 || K < 2 || K > size_t(kMaxThetaPriorCentres))
      throw std::invalid_argument("theta prior: centres must be [K, " + std::to_string(mean.size()) + "] with 2 <= K <= " +
                                  std::to_string(kMaxThetaPriorCentres) + " (got " + std::to_string(centres.size()) +
                                  " values)");
    for (float v : centres)
      if (!std::isfinite(v)) throw std::invalid_argument("theta prior: centres have a non-finite value");
    if (!(bandwidth > 0 && std::isfinite(bandwidth)))
      throw std::invalid_argument("theta prior: the kernel bandwidth must be a finite number > 0 (got " +
                                  std::to_string(bandwidth) + ")");
  }
  theta_mean_ = mean;
  theta_axes_ = axes;
  theta_centres_ = centres;
  theta_bandwidth_ = centres.empty() ? 1.f : bandwidth;
  theta_z_ = in_z;
  // β centres are paired with the old θ prior's centres by index: they do not belong to this one.
  beta_centres_.clear();
  beta_centre_bandwidth_ = 0.f;
}

std::vector<float> LatentPriors::theta_prior_point(const float* z, nn::Rng& rng, float psi, int* centre_io,
                                                   double h_scale) const {
  const size_t d = theta_mean_.size();
  const int k = theta_prior_components();
  // Centre: the mean (one Gaussian) or a uniformly picked kernel centre, whose spread is h times the axes.
  const float* centre = theta_mean_.data();
  double h = 1.0;
  if (has_theta_prior_centres()) {
    const size_t K = size_t(theta_prior_kernels());
    size_t ci = std::min(K - 1, size_t(double(rng.uniform()) * double(K)));
    if (centre_io && *centre_io >= 0 && size_t(*centre_io) < K) ci = size_t(*centre_io);
    if (centre_io) *centre_io = int(ci);
    centre = theta_centres_.data() + ci * d;
    h = theta_bandwidth_ * h_scale;
  }
  std::vector<double> acc(centre, centre + d);  // centre + h·Σ_i z_i axes_i
  for (int i = 0; i < k; ++i) {
    const double zi = h * z[i];
    const float* a = theta_axes_.data() + size_t(i) * d;
    for (size_t j = 0; j < d; ++j) acc[j] += zi * a[j];
  }
  if (theta_z_) return std::vector<float>(acc.begin(), acc.end());  // z' for the mapping and its truncation
  // θ = c + ψ·(that − c) on the truncated ws (that elsewhere), with the same draw z; c is the draw's kernel centre
  // (ψ shrinks the kernel's spread: ψ 0 is an inverted style itself) or, for one Gaussian, its mean. Pulling a
  // kernel draw toward the global mean instead shrank the haircuts toward one average cut (recall at ψ 0.7 0.34
  // against 0.56 at ψ 1 on the ninth model; toward the centre 0.56: docs/history/LOG.md).
  const int64_t wd = guide_w_dim_, nws = theta_ws_;
  const int64_t cutoff = truncation_cutoff_ < 0 ? nws : std::min<int64_t>(nws, truncation_cutoff_);
  std::vector<float> theta(size_t(nws * wd));
  for (int64_t l = 0; l < nws; ++l) {
    const size_t off = theta_prior_in_wplus() ? size_t(l * wd) : 0;
    const double s = l < cutoff ? double(psi) : 1.0;
    for (int64_t j = 0; j < wd; ++j) {
      const double m = centre[off + size_t(j)];
      theta[size_t(l * wd + j)] = float(m + s * (acc[off + size_t(j)] - m));
    }
  }
  return theta;
}

// ---- β prior ------------------------------------------------------------------------------------------------

std::vector<float> LatentPriors::draw_beta_w(nn::Rng& rng) const {
  const int64_t wd = residual_w_dim_;
  nn::Tensor w({wd});
  rng.fill_normal(w);
  std::vector<float> out(w.data(), w.data() + wd);
  if (!has_beta_prior()) return out;
  // w = mean_c + Σ_i z_i axes_c,i with z = the first k values of the same draw; the component c of a mixture
  // from the next value of the stream (one Gaussian draws nothing more, as before mixtures existed).
  const int k = beta_prior_components();
  size_t c = 0;
  if (beta_weights_.size() > 1) {
    const double u = rng.uniform();
    double cum = 0;
    c = beta_weights_.size() - 1;
    for (size_t i = 0; i + 1 < beta_weights_.size(); ++i) {
      cum += beta_weights_[i];
      if (u < cum) {
        c = i;
        break;
      }
    }
  }
  const float* mean = beta_mean_.data() + c * size_t(wd);
  std::vector<double> acc(mean, mean + wd);
  for (int i = 0; i < k; ++i) {
    const double zi = w[i];
    const float* a = beta_axes_.data() + (c * size_t(k) + size_t(i)) * size_t(wd);
    for (int64_t j = 0; j < wd; ++j) acc[size_t(j)] += zi * a[j];
  }
  for (int64_t j = 0; j < wd; ++j) out[size_t(j)] = float(acc[size_t(j)]);
  return out;
}

int LatentPriors::beta_prior_components() const {
  return beta_mean_.empty() ? 0 : int(beta_axes_.size() / beta_mean_.size());
}

void LatentPriors::set_beta_prior(const std::vector<float>& mean, const std::vector<float>& axes) {
  set_beta_prior_mixture(mean.empty() && axes.empty() ? std::vector<float>{} : std::vector<float>{1.f}, mean, axes);
}

void LatentPriors::set_beta_prior_mixture(const std::vector<float>& weights, const std::vector<float>& means,
                                       const std::vector<float>& axes) {
  const size_t wd = size_t(residual_w_dim_);
  if (weights.empty() && means.empty() && axes.empty()) {
    beta_mean_.clear();
    beta_axes_.clear();
    beta_weights_.clear();
    beta_centres_.clear();  // their draws are shaped by the prior's Gaussians
    beta_centre_bandwidth_ = 0.f;
    return;
  }
  const size_t K = weights.size();
  const std::string w = std::to_string(wd);
  if (K < 1 || K > size_t(kMaxBetaPriorMixture))
    throw std::invalid_argument("beta prior: weights must hold one value per component, 1 to " +
                                std::to_string(kMaxBetaPriorMixture) + " (got " + std::to_string(K) + ")");
  double sum = 0;
  for (float v : weights) {
    if (!(std::isfinite(v) && v > 0)) throw std::invalid_argument("beta prior: every component weight must be finite and > 0");
    sum += v;
  }
  if (means.size() != K * wd)
    throw std::invalid_argument("beta prior: mean has " + std::to_string(means.size()) + " values, expected " +
                                (K == 1 ? "w_dim = " + w : std::to_string(K) + " x w_dim = " + std::to_string(K * wd)));
  if (axes.empty() || axes.size() % (K * wd) != 0 || axes.size() / (K * wd) > wd)
    throw std::invalid_argument("beta prior: axes must be [" + (K == 1 ? std::string() : std::to_string(K) + ", ") +
                                "k, " + w + "] with 1 <= k <= " + w + " (got " + std::to_string(axes.size()) +
                                " values)");
  for (float v : means)
    if (!std::isfinite(v)) throw std::invalid_argument("beta prior: mean has a non-finite value");
  for (float v : axes)
    if (!std::isfinite(v)) throw std::invalid_argument("beta prior: axes have a non-finite value");
  beta_mean_ = means;
  beta_axes_ = axes;
  beta_weights_.resize(K);
  for (size_t c = 0; c < K; ++c) beta_weights_[c] = float(double(weights[c]) / sum);
}

// ---- β centres -----------------------------------------------------------------------------------------------

void LatentPriors::set_beta_centres(const std::vector<float>& centres, float bandwidth) {
  if (centres.empty()) {
    beta_centres_.clear();
    beta_centre_bandwidth_ = 0.f;
    return;
  }
  const size_t wd = size_t(residual_w_dim_), K = size_t(theta_prior_kernels());
  if (K == 0 || theta_z_)
    throw std::invalid_argument("beta centres: they pair with the centres of a kernel theta prior in W or W+, and "
                                "this model has " + std::string(K == 0 ? "none" : "a theta prior in Z") +
                                " (perm model fit-theta-prior --bandwidth)");
  if (!has_beta_prior())
    throw std::invalid_argument("beta centres: they need a beta prior, whose Gaussians shape the draws around them "
                                "(perm model fit-beta-prior)");
  if (centres.size() != K * wd)
    throw std::invalid_argument("beta centres: expected [" + std::to_string(K) + ", " + std::to_string(wd) +
                                "] (one w per theta prior centre), got " + std::to_string(centres.size()) + " values");
  for (float v : centres)
    if (!std::isfinite(v)) throw std::invalid_argument("beta centres: a centre has a non-finite value");
  if (!(bandwidth >= 0 && std::isfinite(bandwidth)))
    throw std::invalid_argument("beta centres: the bandwidth must be a finite number >= 0 (got " +
                                std::to_string(bandwidth) + ")");
  beta_centres_ = centres;
  beta_centre_bandwidth_ = bandwidth;
}

int LatentPriors::nearest_theta_centre(const float* theta) const {
  const int K = theta_prior_kernels();
  if (K == 0 || theta_z_) throw std::logic_error("nearest_theta_centre: no kernel theta prior in W or W+");
  const int64_t wd = guide_w_dim_, nws = theta_ws_;
  const size_t d = theta_mean_.size();
  const bool wplus = theta_prior_in_wplus();
  int best = 0;
  double best_d2 = std::numeric_limits<double>::infinity();
  for (int c = 0; c < K; ++c) {
    // |θ − centre|² over every ws: truncation pulls a draw toward its own centre (theta_prior_point), so a
    // truncated draw is nearer its centre still.
    const float* centre = theta_centres_.data() + size_t(c) * d;
    double d2 = 0;
    for (int64_t l = 0; l < nws; ++l) {
      const size_t off = wplus ? size_t(l * wd) : 0;
      const float* tl = theta + l * wd;
      for (int64_t j = 0; j < wd; ++j) {
        const double x = double(tl[j]) - double(centre[off + size_t(j)]);
        d2 += x * x;
      }
    }
    if (d2 < best_d2) best_d2 = d2, best = c;
  }
  return best;
}

int LatentPriors::beta_centre_component(int centre) const {
  if (centre < 0 || centre >= int(beta_centres_.size() / std::max<size_t>(1, size_t(residual_w_dim_))))
    throw std::out_of_range("beta_centre_component: no beta centre " + std::to_string(centre));
  const size_t wd = size_t(residual_w_dim_);
  const float* b = beta_centres_.data() + size_t(centre) * wd;
  int best = 0;
  double best_d2 = std::numeric_limits<double>::infinity();
  for (size_t m = 0; m < beta_weights_.size(); ++m) {
    double d2 = 0;
    for (size_t j = 0; j < wd; ++j) d2 += double(b[j] - beta_mean_[m * wd + j]) * double(b[j] - beta_mean_[m * wd + j]);
    if (d2 < best_d2) best_d2 = d2, best = int(m);
  }
  return best;
}

std::vector<float> LatentPriors::draw_beta_w_near(nn::Rng& rng, int centre) const {
  if (!has_beta_centres()) throw std::logic_error("draw_beta_w_near: the model has no beta centres");
  const int m = beta_centre_component(centre);  // also checks `centre`
  const int64_t wd = residual_w_dim_;
  const int k = beta_prior_components();
  nn::Tensor z({wd});
  rng.fill_normal(z);
  const float* b = beta_centres_.data() + size_t(centre) * size_t(wd);
  std::vector<double> acc(b, b + wd);  // β_c + h_β·Σ_i z_i axes_m,i
  for (int i = 0; i < k; ++i) {
    const double zi = double(beta_centre_bandwidth_) * z[i];
    const float* a = beta_axes_.data() + (size_t(m) * size_t(k) + size_t(i)) * size_t(wd);
    for (int64_t j = 0; j < wd; ++j) acc[size_t(j)] += zi * a[j];
  }
  return std::vector<float>(acc.begin(), acc.end());
}

// ---- model files --------------------------------------------------------------------------------------------

void LatentPriors::write(TensorFile& f) const {
  if (has_beta_prior()) {
    const int64_t wd = residual_w_dim_;
    const int64_t K = beta_prior_mixture_size(), k = beta_prior_components();
    if (K == 1) {
      f.tensors["residual.beta_prior.mean"] = perm::Tensor::from<float>(beta_mean_, {wd});
      f.tensors["residual.beta_prior.axes"] = perm::Tensor::from<float>(beta_axes_, {k, wd});
    } else {
      f.tensors["residual.beta_prior.mean"] = perm::Tensor::from<float>(beta_mean_, {K, wd});
      f.tensors["residual.beta_prior.axes"] = perm::Tensor::from<float>(beta_axes_, {K, k, wd});
      f.tensors["residual.beta_prior.weights"] = perm::Tensor::from<float>(beta_weights_, {K});
    }
  }
  if (has_theta_prior()) {
    const int64_t wd = guide_w_dim_, k = theta_prior_components();
    const int64_t width = theta_z_ ? z_dim_ : wd;
    const nn::Shape ms = theta_prior_in_wplus() ? nn::Shape{theta_ws_, wd} : nn::Shape{width};
    nn::Shape as = ms;
    as.insert(as.begin(), k);
    const std::string pre = theta_z_ ? "guide.theta_prior.z_" : "guide.theta_prior.";
    f.tensors[pre + "mean"] = perm::Tensor::from<float>(theta_mean_, ms);
    f.tensors[pre + "axes"] = perm::Tensor::from<float>(theta_axes_, as);
    if (has_theta_prior_centres()) {
      nn::Shape cs = ms;
      cs.insert(cs.begin(), theta_prior_kernels());
      f.tensors[pre + "centres"] = perm::Tensor::from<float>(theta_centres_, cs);
      f.tensors["guide.theta_prior.bandwidth"] = perm::Tensor::from<float>({theta_bandwidth_}, {1});
    }
  }
  if (has_beta_centres()) {
    f.tensors["residual.beta_prior.centres"] =
        perm::Tensor::from<float>(beta_centres_, {int64_t(theta_prior_kernels()), residual_w_dim_});
    f.tensors["residual.beta_prior.centre_bandwidth"] = perm::Tensor::from<float>({beta_centre_bandwidth_}, {1});
  }
  if (theta_rejection_on_)
    f.tensors["guide.theta_rejection"] = perm::Tensor::from<float>(
        {theta_rejection_.max_share, theta_rejection_.margin, float(theta_rejection_.max_tries),
         float(theta_rejection_.centre_tries), theta_rejection_.shrink},
        {5});
  if (beta_rejection_on_) {
    std::vector<float> v = {beta_rejection_.max_share, beta_rejection_.margin, beta_rejection_.min_length,
                            float(beta_rejection_.max_tries)};
    if (beta_rejection_.max_curvature > 0 || beta_rejection_.kink_min_reach > 0) v.push_back(beta_rejection_.max_curvature);
    if (beta_rejection_.kink_min_reach > 0) v.push_back(beta_rejection_.kink_min_reach);
    const int64_t n = int64_t(v.size());
    f.tensors["residual.beta_rejection"] = perm::Tensor::from<float>(std::move(v), {n});
  }
}

bool LatentPriors::is_prior_tensor(const std::string& name) {
  static const std::set<std::string> kNames = {
      "guide.theta_prior.mean",    "guide.theta_prior.axes",      "guide.theta_prior.z_mean",
      "guide.theta_prior.z_axes",  "guide.theta_prior.centres",   "guide.theta_prior.z_centres",
      "guide.theta_prior.bandwidth", "guide.theta_rejection",     "residual.beta_prior.mean",
      "residual.beta_prior.axes",  "residual.beta_prior.weights", "residual.beta_rejection",
      "residual.beta_prior.centres", "residual.beta_prior.centre_bandwidth"};
  return kNames.count(name) > 0;
}

LatentPriors LatentPriors::read(const TensorFile& f, const PermConfig& cfg) {
  const std::string& src = f.source;
  // The optional β prior: mean and axes or neither, F32. One Gaussian: mean [w_dim], axes [k, w_dim]; a
  // mixture: mean [K, w_dim], axes [K, k, w_dim], weights [K].
  const bool prior_mean = f.has("residual.beta_prior.mean"), prior_axes = f.has("residual.beta_prior.axes");
  const bool prior_weights = f.has("residual.beta_prior.weights");
  if (prior_mean != prior_axes)
    throw std::invalid_argument(src + ": the beta prior needs both 'residual.beta_prior.mean' and "
                                "'residual.beta_prior.axes' (the file has only one)");
  if (prior_weights && !prior_mean)
    throw std::invalid_argument(src + ": 'residual.beta_prior.weights' without the prior's mean and axes");
  if (prior_mean) {
    const int64_t wd = cfg.residual.w_dim;
    const std::string w = std::to_string(wd);
    const perm::Tensor& mt = f.at("residual.beta_prior.mean");
    const perm::Tensor& ax = f.at("residual.beta_prior.axes");
    if (mt.shape.size() == 2) {
      const int64_t K = mt.shape[0];
      if (K < 2 || K > kMaxBetaPriorMixture || mt.shape[1] != wd)
        throw std::invalid_argument(src + ": 'residual.beta_prior.mean' must be [" + w + "] or [K, " + w +
                                    "] with 2 <= K <= " + std::to_string(kMaxBetaPriorMixture));
      if (!prior_weights)
        throw std::invalid_argument(src + ": a mixture beta prior (mean [K, " + w +
                                    "]) needs 'residual.beta_prior.weights' [K]");
      f.expect("residual.beta_prior.mean", DType::F32, mt.shape);
      f.expect("residual.beta_prior.weights", DType::F32, {K});
      if (ax.shape.size() != 3 || ax.shape[0] != K || ax.shape[2] != wd || ax.shape[1] < 1 || ax.shape[1] > wd)
        throw std::invalid_argument(src + ": 'residual.beta_prior.axes' must be [" + std::to_string(K) + ", k, " + w +
                                    "] with 1 <= k <= " + w + " (the mean is [K, w_dim])");
    } else {
      f.expect("residual.beta_prior.mean", DType::F32, {wd});
      if (prior_weights)
        throw std::invalid_argument(src + ": 'residual.beta_prior.weights' belongs to a mixture prior, whose mean is "
                                    "[K, " + w + "]; this mean is [" + w + "]");
      if (ax.shape.size() != 2 || ax.shape[1] != wd || ax.shape[0] < 1 || ax.shape[0] > wd)
        throw std::invalid_argument(src + ": 'residual.beta_prior.axes' must be [k, " + w + "] with 1 <= k <= " + w);
    }
    f.expect("residual.beta_prior.axes", DType::F32, ax.shape);
  }
  // The optional θ prior, F32, 1 <= k <= z_dim: in W mean [w_dim] with axes [k, w_dim], in W+ mean
  // [theta_ws, w_dim] with axes [k, theta_ws, w_dim], in Z z_mean [z_dim] with z_axes [k, z_dim]; at most one.
  const bool theta_z = f.has("guide.theta_prior.z_mean") || f.has("guide.theta_prior.z_axes");
  if (theta_z && (f.has("guide.theta_prior.mean") || f.has("guide.theta_prior.axes")))
    throw std::invalid_argument(src + ": two theta priors (in W and in Z); a model has at most one");
  if (theta_z && f.has("guide.theta_prior.z_mean") != f.has("guide.theta_prior.z_axes"))
    throw std::invalid_argument(src + ": the theta prior needs both 'guide.theta_prior.z_mean' and "
                                "'guide.theta_prior.z_axes' (the file has only one)");
  if (theta_z) {
    const int64_t zd = cfg.guide.z_dim;
    const std::string zs = std::to_string(zd);
    f.expect("guide.theta_prior.z_mean", DType::F32, {zd});
    const perm::Tensor& ax = f.at("guide.theta_prior.z_axes");
    if (ax.shape.size() != 2 || ax.shape[1] != zd || ax.shape[0] < 1 || ax.shape[0] > zd)
      throw std::invalid_argument(src + ": 'guide.theta_prior.z_axes' must be [k, " + zs + "] with 1 <= k <= " + zs);
    f.expect("guide.theta_prior.z_axes", DType::F32, ax.shape);
  }
  const bool theta_mean = f.has("guide.theta_prior.mean"), theta_axes = f.has("guide.theta_prior.axes");
  if (theta_mean != theta_axes)
    throw std::invalid_argument(src + ": the theta prior needs both 'guide.theta_prior.mean' and "
                                "'guide.theta_prior.axes' (the file has only one)");
  if (theta_mean) {
    const int64_t wd = cfg.guide.w_dim, nws = cfg.theta_ws(), zd = cfg.guide.z_dim;
    const perm::Tensor& mt = f.at("guide.theta_prior.mean");
    const perm::Tensor& ax = f.at("guide.theta_prior.axes");
    const std::string w = std::to_string(wd), l = std::to_string(nws);
    const bool wplus = mt.shape.size() == 2;
    if (!(mt.shape == std::vector<int64_t>{wd} || mt.shape == std::vector<int64_t>{nws, wd}))
      throw std::invalid_argument(src + ": 'guide.theta_prior.mean' must be [" + w + "] or [" + l + ", " + w + "]");
    f.expect("guide.theta_prior.mean", DType::F32, mt.shape);
    std::vector<int64_t> rest(mt.shape);
    if (ax.shape.size() != rest.size() + 1 || !std::equal(rest.begin(), rest.end(), ax.shape.begin() + 1) ||
        ax.shape[0] < 1 || ax.shape[0] > zd)
      throw std::invalid_argument(src + ": 'guide.theta_prior.axes' must be [k, " + (wplus ? l + ", " : "") + w +
                                  "] with 1 <= k <= " + std::to_string(zd));
    f.expect("guide.theta_prior.axes", DType::F32, ax.shape);
  }
  // A kernel θ prior's centres [K, mean shape] and bandwidth [1], both or neither (values: set_theta_prior).
  const std::string centres_name = theta_z ? "guide.theta_prior.z_centres" : "guide.theta_prior.centres";
  const std::string other_centres = theta_z ? "guide.theta_prior.centres" : "guide.theta_prior.z_centres";
  if (f.has(other_centres))
    throw std::invalid_argument(src + ": '" + other_centres + "' does not belong to " +
                                (theta_z ? "a theta prior in Z" : theta_mean ? "a theta prior in W" : "a model without a theta prior"));
  const bool theta_centres = f.has(centres_name);
  if (theta_centres != f.has("guide.theta_prior.bandwidth"))
    throw std::invalid_argument(src + ": a kernel theta prior needs both '" + centres_name +
                                "' and 'guide.theta_prior.bandwidth' (the file has only one)");
  if (theta_centres && !(theta_mean || theta_z))
    throw std::invalid_argument(src + ": '" + centres_name + "' without a theta prior (mean and axes)");
  if (theta_centres) {
    const std::vector<int64_t>& ms = f.at(theta_z ? "guide.theta_prior.z_mean" : "guide.theta_prior.mean").shape;
    const perm::Tensor& ct = f.at(centres_name);
    if (ct.shape.size() != ms.size() + 1 || !std::equal(ms.begin(), ms.end(), ct.shape.begin() + 1))
      throw std::invalid_argument(src + ": '" + centres_name + "' must be [K] + the mean's shape");
    f.expect(centres_name, DType::F32, ct.shape);
    f.expect("guide.theta_prior.bandwidth", DType::F32, {1});
  }
  // The optional θ rejection rule, F32 [5] = {max_share, margin, max_tries, centre_tries, shrink} or the
  // session-11 [3] without the last two; checked by set_theta_rejection.
  const bool theta_rej = f.has("guide.theta_rejection");
  ThetaRejection rej;
  if (theta_rej) {
    const auto& shape = f.at("guide.theta_rejection").shape;
    f.expect("guide.theta_rejection", DType::F32, {shape.size() == 1 && shape[0] == 3 ? 3 : 5});
    const std::vector<float> v = f.at("guide.theta_rejection").as<float>("guide.theta_rejection");
    auto whole = [&](float x, const char* what) {
      if (!(x >= 1 && x <= 1000 && x == std::floor(x)))
        throw std::invalid_argument(src + ": 'guide.theta_rejection' " + what + " must be a whole number in [1, 1000]");
      return int(x);
    };
    rej = ThetaRejection{v[0], v[1], whole(v[2], "max_tries")};
    if (v.size() == 5) rej.centre_tries = whole(v[3], "centre_tries"), rej.shrink = v[4];
    try {
      rej.validate();
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  }
  // The optional β rejection rule, F32 [4] = {max_share, margin, min_length, max_tries}, [5] (+ max_curvature)
  // or [6] (+ kink_min_reach).
  const bool beta_rej = f.has("residual.beta_rejection");
  BetaRejection brej;
  if (beta_rej) {
    const auto& t = f.at("residual.beta_rejection");
    const bool longer = t.shape.size() == 1 && (t.shape[0] == 5 || t.shape[0] == 6);
    f.expect("residual.beta_rejection", DType::F32, {longer ? t.shape[0] : int64_t(4)});
    const std::vector<float> v = t.as<float>("residual.beta_rejection");
    if (!(v[3] >= 1 && v[3] <= 1000 && v[3] == std::floor(v[3])))
      throw std::invalid_argument(src + ": 'residual.beta_rejection' max_tries must be a whole number in [1, 1000]");
    brej = BetaRejection{v[0], v[1], v[2], int(v[3]), v.size() >= 5 ? v[4] : 0.f, v.size() >= 6 ? v[5] : 0.f};
    try {
      brej.validate();
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  }
  LatentPriors p(cfg);
  if (prior_mean) {
    try {
      p.set_beta_prior_mixture(prior_weights ? f.at("residual.beta_prior.weights").as<float>("residual.beta_prior.weights")
                                           : std::vector<float>{1.f},
                             f.at("residual.beta_prior.mean").as<float>("residual.beta_prior.mean"),
                             f.at("residual.beta_prior.axes").as<float>("residual.beta_prior.axes"));
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  } else {
    p.set_beta_prior({}, {});
  }
  if (theta_mean || theta_z) {
    const std::string pre = theta_z ? "guide.theta_prior.z_" : "guide.theta_prior.";
    try {
      p.set_theta_prior(f.at(pre + "mean").as<float>(pre + "mean"), f.at(pre + "axes").as<float>(pre + "axes"), theta_z,
                      theta_centres ? f.at(centres_name).as<float>(centres_name) : std::vector<float>{},
                      theta_centres ? f.at("guide.theta_prior.bandwidth").as<float>("guide.theta_prior.bandwidth")[0] : 1.f);
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  } else {
    p.set_theta_prior({}, {});
  }
  // The optional β centres [K, w_dim] and their bandwidth [1], both or neither, after the θ prior they pair
  // with (values: set_beta_centres).
  const bool beta_centres = f.has("residual.beta_prior.centres");
  if (beta_centres != f.has("residual.beta_prior.centre_bandwidth"))
    throw std::invalid_argument(src + ": beta centres need both 'residual.beta_prior.centres' and "
                                "'residual.beta_prior.centre_bandwidth' (the file has only one)");
  if (beta_centres) {
    if (p.theta_prior_kernels() == 0 || p.theta_prior_in_z())
      throw std::invalid_argument(src + ": 'residual.beta_prior.centres' without a kernel theta prior in W or W+ "
                                  "to pair with");
    f.expect("residual.beta_prior.centres", DType::F32, {int64_t(p.theta_prior_kernels()), int64_t(cfg.residual.w_dim)});
    f.expect("residual.beta_prior.centre_bandwidth", DType::F32, {1});
    try {
      p.set_beta_centres(f.at("residual.beta_prior.centres").as<float>("residual.beta_prior.centres"),
                         f.at("residual.beta_prior.centre_bandwidth").as<float>("residual.beta_prior.centre_bandwidth")[0]);
    } catch (const std::invalid_argument& e) {
      throw std::invalid_argument(src + ": " + e.what());
    }
  }
  p.set_theta_rejection(theta_rej ? &rej : nullptr);
  p.set_beta_rejection(beta_rej ? &brej : nullptr);
  return p;
}

}  // namespace perm::model
