// The β prior (PermModel::set_beta_prior_mixture): a Gaussian, or a mixture of K Gaussians, fitted to the
// trained encoder's aggregate posterior.
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>
#include <nlohmann/json.hpp>
#include <stdexcept>

#include "perm/model/perm_networks.h"
#include "perm/model/encoder.h"
#include "perm/model/stylegan.h"
#include "perm/nn/module.h"
#include "perm/nn/tensor.h"
#include "perm/train/trainers.h"
#include "trainer_detail.h"

namespace perm::train {
namespace {

// Covariance rows √λ_i · v_i by decreasing λ (all wd of them) into axes[offset ...]; returns the λ.
std::vector<double> principal_axes(const Eigen::MatrixXd& cov, std::vector<float>& axes, size_t offset) {
  const int wd = int(cov.rows());
  Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(cov);
  if (es.info() != Eigen::Success) throw std::runtime_error("beta prior: the eigen decomposition failed");
  std::vector<double> lambdas;
  // Eigen sorts eigenvalues ascending: row i of axes is the i-th largest.
  for (int i = 0; i < wd; ++i) {
    const int c = wd - 1 - i;
    const double lambda = std::max(0.0, es.eigenvalues()[c]);
    lambdas.push_back(lambda);
    const double s = std::sqrt(lambda);
    for (int j = 0; j < wd; ++j) axes[offset + size_t(i) * wd + j] = float(s * es.eigenvectors()(j, c));
  }
  return lambdas;
}

// Lloyd's k-means with k-means++ seeding (our Rng, fixed seed: the fit is deterministic) on the rows of x.
// Returns each row's cluster; clusters that end empty are dropped (labels renumbered 0 .. K'-1).
std::vector<int> kmeans(const Eigen::MatrixXd& x, int k) {
  const Eigen::Index n = x.rows();
  nn::Rng rng(0x6b6d65616e73ull);
  Eigen::MatrixXd c(k, x.cols());
  c.row(0) = x.row(Eigen::Index(rng.next_u64() % uint64_t(n)));
  Eigen::VectorXd d2 = (x.rowwise() - c.row(0)).rowwise().squaredNorm();
  for (int j = 1; j < k; ++j) {
    // Next centre with probability ∝ squared distance to the nearest chosen one (any row if all are 0).
    const double total = d2.sum();
    Eigen::Index pick = n - 1;
    if (total > 0) {
      double u = double(rng.uniform()) * total;
      for (Eigen::Index i = 0; i < n; ++i) {
        u -= d2[i];
        if (u < 0) {
          pick = i;
          break;
        }
      }
    } else {
      pick = Eigen::Index(rng.next_u64() % uint64_t(n));
    }
    c.row(j) = x.row(pick);
    d2 = d2.cwiseMin((x.rowwise() - c.row(j)).rowwise().squaredNorm());
  }
  std::vector<int> label(size_t(n), -1);
  for (int iter = 0; iter < 200; ++iter) {
    bool changed = false;
    for (Eigen::Index i = 0; i < n; ++i) {
      int best = 0;
      double bd = std::numeric_limits<double>::infinity();
      for (int j = 0; j < k; ++j) {
        const double d = (x.row(i) - c.row(j)).squaredNorm();
        if (d < bd) bd = d, best = j;
      }
      if (label[size_t(i)] != best) label[size_t(i)] = best, changed = true;
    }
    if (!changed) break;
    Eigen::MatrixXd sum = Eigen::MatrixXd::Zero(k, x.cols());
    std::vector<int> count(size_t(k), 0);
    for (Eigen::Index i = 0; i < n; ++i) sum.row(label[size_t(i)]) += x.row(i), ++count[size_t(label[size_t(i)])];
    for (int j = 0; j < k; ++j)
      if (count[size_t(j)] > 0) c.row(j) = sum.row(j) / double(count[size_t(j)]);
  }
  std::vector<int> renumber(size_t(k), -1);
  int next = 0;
  for (int& l : label) {
    if (renumber[size_t(l)] < 0) renumber[size_t(l)] = next++;
    l = renumber[size_t(l)];
  }
  return label;
}

}  // namespace

BetaPriorFit fit_beta_prior(model::PermModel& model, const TrainingPool& pool, size_t max_items, int components,
                            double posterior_noise) {
  if (pool.size() == 0) throw std::invalid_argument("beta prior: the pool is empty");
  if (max_items < 1) throw std::invalid_argument("beta prior: needs at least 1 style");
  if (!(posterior_noise >= 0 && posterior_noise <= 1))
    throw std::invalid_argument("beta prior: posterior_noise must be in [0, 1] (got " + std::to_string(posterior_noise) + ")");
  if (components < 1 || components > model::kMaxBetaPriorMixture)
    throw std::invalid_argument("beta prior: components must be in [1, " +
                                std::to_string(model::kMaxBetaPriorMixture) + "] (got " +
                                std::to_string(components) + ")");
  const model::PermConfig& cfg = model.config();
  const int wd = cfg.residual.w_dim, g = cfg.guide_resolution();
  const size_t n = std::min(max_items, pool.size());
  model::Encoder& E = model::PermNetworks::encoder(model);
  model::ResidualDecoder& D = model::PermNetworks::residual(model);
  E.set_training(false);  // running BatchNorm statistics, as encode_beta uses them
  // μ and σ² of every style (evenly spaced pool items), in batches.
  Eigen::MatrixXd mu(Eigen::Index(n), wd), var(Eigen::Index(n), wd);
  const size_t batch = 8;
  for (size_t s = 0; s < n; s += batch) {
    std::vector<size_t> idx;
    for (size_t i = s; i < std::min(n, s + batch); ++i) idx.push_back(i * pool.size() / n);
    const TextureBatch b = make_batch(pool, idx, g);
    const model::EncoderOutput enc = E.forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
    for (size_t k = 0; k < idx.size(); ++k)
      for (int j = 0; j < wd; ++j) {
        mu(Eigen::Index(s + k), j) = enc.mu.at({int64_t(k), j});
        var(Eigen::Index(s + k), j) = std::exp(double(enc.logvar.at({int64_t(k), j})));
      }
  }
  // The aggregate posterior (a mixture of N(μ_n, diag σ_n²)) as one Gaussian: mean = mean μ, covariance =
  // Cov(μ) + diag(mean σ²). Its λ are the fit's summary whatever the number of components.
  auto gaussian = [&](const std::vector<Eigen::Index>& rows, Eigen::RowVectorXd& mean) {
    const Eigen::Index m = Eigen::Index(rows.size());
    Eigen::MatrixXd x(m, wd), v(m, wd);
    for (Eigen::Index i = 0; i < m; ++i) x.row(i) = mu.row(rows[size_t(i)]), v.row(i) = var.row(rows[size_t(i)]);
    mean = x.colwise().mean();
    const Eigen::MatrixXd xc = x.rowwise() - mean;
    // One style: only its own posterior noise (no spread of μ to estimate).
    Eigen::MatrixXd cov = m > 1 ? Eigen::MatrixXd(xc.transpose() * xc / double(m - 1)) : Eigen::MatrixXd::Zero(wd, wd);
    cov.diagonal() += posterior_noise * v.colwise().mean().transpose();
    return cov;
  };
  std::vector<Eigen::Index> all(n);
  for (size_t i = 0; i < n; ++i) all[i] = Eigen::Index(i);
  BetaPriorFit fit;
  fit.styles = n;
  Eigen::RowVectorXd mean;
  const Eigen::MatrixXd cov = gaussian(all, mean);
  if (components == 1) {
    fit.mean.assign(mean.data(), mean.data() + wd);
    fit.axes.resize(size_t(wd) * wd);
    fit.variances = principal_axes(cov, fit.axes, 0);
    fit.weights = {1.f};
  } else {
    Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(cov);
    if (es.info() != Eigen::Success) throw std::runtime_error("beta prior: the eigen decomposition failed");
    for (int i = wd - 1; i >= 0; --i) fit.variances.push_back(std::max(0.0, es.eigenvalues()[i]));
    // K clusters of μ (at most one per style); each component is that cluster's Gaussian as above.
    const std::vector<int> label = kmeans(mu, int(std::min<size_t>(size_t(components), n)));
    const int K = 1 + *std::max_element(label.begin(), label.end());
    fit.axes.resize(size_t(K) * wd * wd);
    for (int c = 0; c < K; ++c) {
      std::vector<Eigen::Index> rows;
      for (size_t i = 0; i < n; ++i)
        if (label[i] == c) rows.push_back(Eigen::Index(i));
      Eigen::RowVectorXd mc;
      const Eigen::MatrixXd cc = gaussian(rows, mc);
      fit.mean.insert(fit.mean.end(), mc.data(), mc.data() + wd);
      principal_axes(cc, fit.axes, size_t(c) * wd * wd);
      fit.weights.push_back(float(double(rows.size()) / double(n)));
    }
  }
  fit.components = int(fit.weights.size());
  fit.total_variance = 0;
  for (double v : fit.variances) fit.total_variance += v;
  fit.posterior_variance = posterior_noise * var.colwise().mean().sum();
  return fit;
}

std::string refit_beta_prior(model::PermModel& model, const TrainingPool& pool, size_t max_items, int components,
                             double posterior_noise) {
  const BetaPriorFit fit = fit_beta_prior(model, pool, max_items, components, posterior_noise);
  model.priors().set_beta_prior_mixture(fit.weights, fit.mean, fit.axes);
  const size_t k90 = detail::components_for_share(fit.variances, fit.total_variance, 0.9);
  return nlohmann::json{{"styles", fit.styles},
                        {"total_variance", fit.total_variance},
                        {"posterior_variance", fit.posterior_variance},
                        {"components_for_90_percent", k90},
                        {"mixture_components", fit.components},
                        {"posterior_noise", posterior_noise}}
      .dump();
}

BetaCentresFit fit_beta_centres(model::PermModel& model, const TrainingPool& pool, size_t max_items) {
  const model::LatentPriors& pr = model.priors();
  if (!pr.has_theta_prior_centres() || pr.theta_prior_in_z())
    throw std::invalid_argument("beta centres: the model needs a kernel theta prior in W or W+ (perm model "
                                "fit-theta-prior --bandwidth)");
  if (!pr.has_beta_prior())
    throw std::invalid_argument("beta centres: the model needs a beta prior (perm model fit-beta-prior)");
  if (pool.size() == 0) throw std::invalid_argument("beta centres: the pool is empty");
  if (max_items < 1) throw std::invalid_argument("beta centres: needs at least 1 style");
  const model::PermConfig& cfg = model.config();
  const int g = cfg.guide_resolution(), nws = cfg.theta_ws(), wd = cfg.guide.w_dim, bwd = cfg.residual.w_dim;
  const int64_t plane = int64_t(g) * g;
  const int K = pr.theta_prior_kernels();
  const size_t n = std::min(max_items, pool.size());
  nn::NoGrad inference;
  model::GuideGenerator& G = model::PermNetworks::guide(model);
  model::Encoder& E = model::PermNetworks::encoder(model);
  model::ResidualDecoder& D = model::PermNetworks::residual(model);
  E.set_training(false);

  // G's guides and mask at every centre, θ = the centre itself (W: its w on every layer).
  const std::vector<float>& tc = pr.theta_prior_centres();
  const size_t d = tc.size() / size_t(K);
  std::vector<float> cimage, cmask;
  const int chunk = 16;
  for (int c0 = 0; c0 < K; c0 += chunk) {
    const int cb = std::min(chunk, K - c0);
    nn::Tensor wp({cb, nws, wd});
    for (int c = 0; c < cb; ++c)
      for (int l = 0; l < nws; ++l)
        std::copy_n(tc.data() + size_t(c0 + c) * d + (d == size_t(wd) ? 0 : size_t(l) * wd), wd,
                    wp.data() + (int64_t(c) * nws + l) * wd);
    const model::TextureOutput out = G.synthesize(wp);
    cimage.insert(cimage.end(), out.image.data(), out.image.data() + out.image.numel());
    cmask.insert(cmask.end(), out.mask.data(), out.mask.data() + out.mask.numel());
  }

  // The θ prior's inversion loss of every centre against every candidate style: the style's normalised guide
  // L1 over its hair texels + the mask's L1 (ThetaPriorOptions' default mask weight).
  const ChannelStats st = channel_stats(pool);
  const float mask_weight = ThetaPriorOptions{}.mask_weight;
  std::vector<double> best(size_t(K), std::numeric_limits<double>::infinity());
  std::vector<size_t> pick(size_t(K), 0);
  const size_t batch = 16;
  for (size_t s = 0; s < n; s += batch) {
    std::vector<size_t> idx;
    for (size_t i = s; i < std::min(n, s + batch); ++i) idx.push_back(i * pool.size() / n);
    const TextureBatch b = make_batch(pool, idx, g);
    for (size_t k = 0; k < idx.size(); ++k) {
      const float* gt = b.guide.data() + int64_t(k) * kGuideCoeffs * plane;
      const float* gm = b.guide_mask.data() + int64_t(k) * plane;
      std::vector<int32_t> texels;
      for (int32_t t = 0; t < plane; ++t)
        if (gm[t] > 0.5f) texels.push_back(t);
      const double norm = 1.0 / std::max(1.0, double(texels.size()) * kGuideCoeffs);
      for (int c = 0; c < K; ++c) {
        const float* im = cimage.data() + int64_t(c) * kGuideCoeffs * plane;
        const float* mk = cmask.data() + int64_t(c) * plane;
        double l1 = 0, lm = 0;
        for (int ch = 0; ch < kGuideCoeffs; ++ch) {
          const double inv = st.std[size_t(ch)] > 0 ? 1.0 / st.std[size_t(ch)] : 1.0;
          for (int32_t t : texels) l1 += inv * std::abs(im[ch * plane + t] - gt[ch * plane + t]);
        }
        for (int64_t t = 0; t < plane; ++t) lm += std::abs(mk[t] - gm[t]);
        const double loss = l1 * norm + mask_weight * lm / double(plane);
        if (loss < best[size_t(c)]) best[size_t(c)] = loss, pick[size_t(c)] = idx[k];
      }
    }
  }

  // The matched styles' β: the encoder's μ, as encode_beta reads it.
  BetaCentresFit fit;
  fit.candidates = n;
  fit.styles = pick;
  fit.match_loss = best;
  fit.centres.resize(size_t(K) * size_t(bwd));
  for (int c0 = 0; c0 < K; c0 += int(batch)) {
    std::vector<size_t> idx(pick.begin() + c0, pick.begin() + std::min(K, c0 + int(batch)));
    const TextureBatch b = make_batch(pool, idx, g);
    const model::EncoderOutput enc = E.forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
    for (size_t k = 0; k < idx.size(); ++k)
      for (int j = 0; j < bwd; ++j) fit.centres[(size_t(c0) + k) * size_t(bwd) + size_t(j)] = enc.mu.at({int64_t(k), j});
  }
  std::vector<size_t> sorted = pick;
  std::sort(sorted.begin(), sorted.end());
  fit.distinct_styles = size_t(std::unique(sorted.begin(), sorted.end()) - sorted.begin());
  return fit;
}

std::string refit_beta_centres(model::PermModel& model, const TrainingPool& pool, size_t max_items, float bandwidth) {
  if (!(bandwidth >= 0 && std::isfinite(bandwidth)))
    throw std::invalid_argument("beta centres: the bandwidth must be a finite number >= 0");
  const BetaCentresFit fit = fit_beta_centres(model, pool, max_items);
  model.priors().set_beta_centres(fit.centres, bandwidth);
  std::vector<double> l = fit.match_loss;
  std::sort(l.begin(), l.end());
  return nlohmann::json{{"candidates", fit.candidates},
                        {"distinct_styles", fit.distinct_styles},
                        {"bandwidth", bandwidth},
                        {"match_loss_median", l[l.size() / 2]},
                        {"match_loss_max", l.back()}}
      .dump();
}

}  // namespace perm::train
