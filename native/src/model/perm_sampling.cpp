// PermModel's latent sampling (perm/model/perm.h): θ and β by seed through the mapping network or the priors of
// perm/model/latent_priors.h, redrawn under the rejection rules, the official shared draw, and the encoder.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <stdexcept>

#include "model_detail.h"
#include "perm/hair.h"
#include "perm/model/encoder.h"
#include "perm/model/perm.h"
#include "perm/model/stylegan.h"
#include "perm/scalp.h"

namespace perm::model {
namespace {

using detail::check_finite;
using detail::to_wplus;

uint64_t splitmix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}
// Independent random streams per latent: the seed mixed with a stream tag.
constexpr uint64_t kThetaStream = 0x7468657461ull;  // "theta"
constexpr uint64_t kBetaStream = 0x62657461ull;     // "beta"

}  // namespace

nn::Tensor PermModel::map(const nn::Tensor& z) {
  z.expect_shape({-1, cfg_.guide.z_dim}, "map: z");
  check_finite(z, "map: z");
  nn::Tensor ws = guide_->map(z, 1.f, -1);  // [n, num_ws, w_dim], every ws equal
  const int64_t n = z.dim(0), w = cfg_.guide.w_dim, k = cfg_.theta_ws();
  nn::Tensor out({n, w});
  for (int64_t i = 0; i < n; ++i) std::memcpy(out.data() + i * w, ws.data() + i * k * w, sizeof(float) * w);
  return out;
}

nn::Tensor PermModel::theta_avg() const {
  const nn::Tensor& a = guide_->mapping.w_avg;
  return to_wplus(a, cfg_.theta_ws(), cfg_.guide.w_dim, "theta_avg");
}

nn::Tensor PermModel::beta_avg() const {
  return to_wplus(encoder_->w_avg, cfg_.beta_ws(), cfg_.residual.w_dim, "beta_avg");
}

namespace {
// StyleGAN's truncation: psi 1 samples the prior, 0 its mean; past +-2 the latents leave everything the
// networks were trained on and the hair is noise, so such values are input errors, not styles.
constexpr float kMaxTruncation = 2.0f;
void check_psi(const char* what, float psi) {
  if (!std::isfinite(psi) || std::fabs(psi) > kMaxTruncation)
    throw std::invalid_argument(std::string(what) + ": truncation psi must be in [-2, 2], got " +
                                std::to_string(psi));
}
}  // namespace

nn::Tensor PermModel::sample_theta(uint64_t seed, float psi) {
  check_psi("sample_theta", psi);
  nn::Rng rng(splitmix(seed ^ kThetaStream));
  int centre = -1;  // kernel priors: the centre of the last draw
  nn::Tensor theta = draw_theta(rng, psi, &centre);
  last_theta_draws_ = 1;
  if (!priors_.has_theta_rejection()) return theta;
  if (!head_sdf_ || guide_roots_.empty())
    throw std::logic_error("sample_theta: this model rejects theta draws whose guides enter the head; call set_head() first");
  // Later draws continue the same stream, so a seed still names one θ (for a given head). Draw t keeps the
  // centre for j = t mod centre_tries > 0, at bandwidth × shrink^j.
  const ThetaRejection& rule = priors_.theta_rejection();
  const int per_centre = rule.centre_tries;
  double best = guide_penetration_share(theta, rule.margin);
  for (int t = 1; t < rule.max_tries && best > double(rule.max_share); ++t) {
    const int j = t % per_centre;
    if (j == 0) centre = -1;
    nn::Tensor next = draw_theta(rng, psi, &centre, std::pow(double(rule.shrink), j));
    last_theta_draws_ = t + 1;
    const double share = guide_penetration_share(next, rule.margin);
    if (share < best) best = share, theta = std::move(next);
  }
  return theta;
}

double PermModel::guide_penetration_share(const nn::Tensor& theta, float margin) {
  if (!head_sdf_ || guide_roots_.empty()) throw std::logic_error("guide_penetration_share: call set_head() first");
  if (!(margin >= 0) || !std::isfinite(margin)) throw std::invalid_argument("guide_penetration_share: margin must be >= 0");
  const nn::Tensor th = theta_wplus(theta);
  const TextureOutput gt = [&] {
    nn::NoGrad inference;  // a judgement, never differentiated
    return guide_->synthesize(th.reshape({1, cfg_.theta_ws(), cfg_.guide.w_dim}));
  }();
  have_theta_ = false;  // G's activations now belong to this θ: generate() must rerun it before backward()
  const int g = cfg_.guide_resolution();
  const size_t n = size_t(g) * g;
  std::vector<float> pts(n * 3 * kStrandSamples);
  guide_codec_.decode_planes_into(gt.image.data(), n, kGuideCoeffs, guide_roots_.data(), pts.data());
  const SdfGrid& sdf = head_sdf_->grid();
  const float* mask = gt.mask.data();
  size_t hair = 0, inside = 0;
  for (size_t i = 0; i < n; ++i) {
    if (mask[i] < 0.5f) continue;
    ++hair;
    const float* p = pts.data() + i * 3 * kStrandSamples;
    for (int q = 1; q < kStrandSamples; ++q)
      if (sdf.sample(p + 3 * q) < -margin) {
        ++inside;
        break;
      }
  }
  return hair ? double(inside) / double(hair) : 0.0;
}

// One θ from the next z_dim values of rng (+ one for a kernel prior's centre): the mapping (truncated), or the
// θ prior's point for that draw.
nn::Tensor PermModel::draw_theta(nn::Rng& rng, float psi, int* centre_io, double h_scale) {
  nn::Tensor z({1, cfg_.guide.z_dim});
  rng.fill_normal(z);
  if (!priors_.has_theta_prior())
    return guide_->map(z, psi, cfg_.truncation_cutoff).reshape({cfg_.theta_ws(), cfg_.guide.w_dim}).clone();
  std::vector<float> point = priors_.theta_prior_point(z.data(), rng, psi, centre_io, h_scale);
  if (priors_.theta_prior_in_z()) {
    // z' = that, then the mapping and its truncation as published.
    nn::Tensor zp({1, int64_t(point.size())});
    std::memcpy(zp.data(), point.data(), sizeof(float) * point.size());
    return guide_->map(zp, psi, cfg_.truncation_cutoff).reshape({cfg_.theta_ws(), cfg_.guide.w_dim}).clone();
  }
  nn::Tensor theta({cfg_.theta_ws(), cfg_.guide.w_dim});
  std::memcpy(theta.data(), point.data(), sizeof(float) * point.size());
  return theta;
}

nn::Tensor PermModel::sample_beta(uint64_t seed) {
  nn::Rng rng(splitmix(seed ^ kBetaStream));
  last_beta_draws_ = 1;
  return draw_beta(rng);
}

nn::Tensor PermModel::sample_beta(uint64_t seed, const nn::Tensor& theta) {
  nn::Rng rng(splitmix(seed ^ kBetaStream));
  // With β centres, every draw (redraws too) is near the β of θ's nearest θ prior centre.
  int centre = -1;
  if (priors_.has_beta_centres()) {
    const nn::Tensor t = theta_wplus(theta);
    centre = priors_.nearest_theta_centre(t.data());
  }
  auto draw = [&]() { return centre >= 0 ? draw_beta_near(rng, centre) : draw_beta(rng); };
  nn::Tensor beta = draw();
  last_beta_draws_ = 1;
  if (!priors_.has_beta_rejection()) return beta;
  if (!head_sdf_ || rule_roots_.empty())
    throw std::logic_error("sample_beta: this model rejects beta draws that spoil the haircut; call set_head() first");
  // Later draws continue the same stream, so a seed still names one β (for a given θ and head).
  const BetaRejection& rule = priors_.beta_rejection();
  double best = hair_artefact_share(theta, beta, rule);
  for (int t = 1; t < rule.max_tries && best > double(rule.max_share); ++t) {
    nn::Tensor next = draw();
    last_beta_draws_ = t + 1;
    const double share = hair_artefact_share(theta, next, rule);
    if (share < best) best = share, beta = std::move(next);
  }
  return beta;
}

double PermModel::hair_artefact_share(const nn::Tensor& theta, const nn::Tensor& beta, const BetaRejection& rule) {
  if (!head_sdf_ || rule_roots_.empty()) throw std::logic_error("hair_artefact_share: call set_head() first");
  rule.validate();
  FilterOptions bald_only;  // every strand with hair, short ones included: they are what is counted
  bald_only.min_length = 0.f;
  const PermOutput& o = generate(theta, beta, rule_roots_.data(), rule_roots_.size() / 3, bald_only);
  const SdfGrid& sdf = head_sdf_->grid();
  const SpoiltLimits limits = rule.limits();
  const auto inside = [&sdf](const float* p) { return sdf.sample(p); };
  const Strands& st = o.strands;
  size_t bad = 0;
  for (size_t i = 0; i < st.num_strands(); ++i) bad += strand_faults(st.strand(i), st.strand_size(i), limits, inside).any();
  return st.num_strands() ? double(bad) / double(st.num_strands()) : 0.0;
}

nn::Tensor PermModel::draw_beta(nn::Rng& rng) {
  const std::vector<float> w = priors_.draw_beta_w(rng);
  nn::Tensor t({cfg_.residual.w_dim});
  std::memcpy(t.data(), w.data(), sizeof(float) * w.size());
  return to_wplus(t, cfg_.beta_ws(), cfg_.residual.w_dim, "sample_beta");
}

nn::Tensor PermModel::draw_beta_near(nn::Rng& rng, int centre) {
  const std::vector<float> w = priors_.draw_beta_w_near(rng, centre);
  nn::Tensor t({cfg_.residual.w_dim});
  std::memcpy(t.data(), w.data(), sizeof(float) * w.size());
  return to_wplus(t, cfg_.beta_ws(), cfg_.residual.w_dim, "sample_beta");
}

std::pair<nn::Tensor, nn::Tensor> PermModel::sample(uint64_t seed, float psi, bool shared_draw) {
  if (!shared_draw) {
    nn::Tensor theta = sample_theta(seed, psi);
    nn::Tensor beta = sample_beta(seed, theta);
    return {std::move(theta), std::move(beta)};
  }
  if (seed > 0xffffffffull) throw std::invalid_argument("sample: shared_draw seeds must be in [0, 2^32) (numpy)");
  if (cfg_.guide.z_dim != cfg_.residual.w_dim)
    throw std::invalid_argument("sample: shared_draw needs z_dim == the residual w_dim");
  check_psi("sample", psi);
  const std::vector<double> r = legacy_randn(uint32_t(seed), size_t(cfg_.guide.z_dim));
  nn::Tensor z({1, cfg_.guide.z_dim});
  for (size_t i = 0; i < r.size(); ++i) z[int64_t(i)] = float(r[i]);
  nn::Tensor theta = guide_->map(z, psi, cfg_.truncation_cutoff).reshape({cfg_.theta_ws(), cfg_.guide.w_dim}).clone();
  return {theta, to_wplus(z.reshape({cfg_.residual.w_dim}), cfg_.beta_ws(), cfg_.residual.w_dim, "beta")};
}

nn::Tensor PermModel::theta_wplus(const nn::Tensor& theta) const {
  return to_wplus(theta, cfg_.theta_ws(), cfg_.guide.w_dim, "theta");
}
nn::Tensor PermModel::beta_wplus(const nn::Tensor& beta) const {
  return to_wplus(beta, cfg_.beta_ws(), cfg_.residual.w_dim, "beta");
}

nn::Tensor PermModel::encode_beta(const nn::Tensor& residual, const nn::Tensor& mask) {
  const int r = cfg_.texture_resolution();
  residual.expect_shape({1, kResidualCoeffs, r, r}, "encode_beta: residual texture");
  mask.expect_shape({1, 1, r, r}, "encode_beta: mask");
  check_finite(residual, "encode_beta: residual texture");
  check_finite(mask, "encode_beta: mask");
  nn::Tensor x = encoder_input(residual, mask, residual_->mean, residual_->std_dev);
  nn::NoGrad inference;  // β is read off, never differentiated here
  EncoderOutput o = encoder_->forward(x);  // empty eps: w = μ
  return to_wplus(o.mu.reshape({cfg_.residual.w_dim}), cfg_.beta_ws(), cfg_.residual.w_dim, "beta");
}

// ---- numpy's legacy Gaussian stream --------------------------------------------------------------------------

namespace {
struct MT19937 {
  uint32_t key[624];
  int pos = 624;
  explicit MT19937(uint32_t seed) {
    key[0] = seed;
    for (int i = 1; i < 624; ++i) key[i] = 1812433253u * (key[i - 1] ^ (key[i - 1] >> 30)) + uint32_t(i);
  }
  uint32_t next() {
    if (pos == 624) {
      for (int i = 0; i < 624; ++i) {
        const uint32_t y = (key[i] & 0x80000000u) | (key[(i + 1) % 624] & 0x7fffffffu);
        key[i] = key[(i + 397) % 624] ^ (y >> 1) ^ ((y & 1u) ? 0x9908b0dfu : 0u);
      }
      pos = 0;
    }
    uint32_t y = key[pos++];
    y ^= y >> 11;
    y ^= (y << 7) & 0x9d2c5680u;
    y ^= (y << 15) & 0xefc60000u;
    y ^= y >> 18;
    return y;
  }
  double next_double() {  // 53-bit, as numpy's legacy random_sample
    const uint32_t a = next() >> 5, b = next() >> 6;
    return (a * 67108864.0 + b) / 9007199254740992.0;
  }
};
}  // namespace

std::vector<double> legacy_randn(uint32_t seed, size_t n) {
  MT19937 mt(seed);
  std::vector<double> out(n);
  bool has = false;
  double spare = 0;
  for (size_t i = 0; i < n; ++i) {
    if (has) {
      out[i] = spare;
      has = false;
      continue;
    }
    double x1, x2, r2;
    do {
      x1 = 2.0 * mt.next_double() - 1.0;
      x2 = 2.0 * mt.next_double() - 1.0;
      // Two separately rounded products, as numpy computes them (no fused multiply-add).
      volatile double p1 = x1 * x1, p2 = x2 * x2;
      r2 = p1 + p2;
    } while (r2 >= 1.0 || r2 == 0.0);
    const double f = std::sqrt(-2.0 * std::log(r2) / r2);
    spare = f * x1;
    has = true;
    out[i] = f * x2;
  }
  return out;
}

}  // namespace perm::model
