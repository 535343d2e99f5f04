// The β prior (PermModel::set_beta_prior): a Gaussian fitted to the trained encoder's aggregate posterior.
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "perm/model/encoder.h"
#include "perm/train/trainers.h"

namespace perm::train {

BetaPriorFit fit_beta_prior(model::PermModel& model, const TrainingPool& pool, size_t max_items) {
  if (pool.size() == 0) throw std::invalid_argument("beta prior: the pool is empty");
  if (max_items < 1) throw std::invalid_argument("beta prior: needs at least 1 style");
  const model::PermConfig& cfg = model.config();
  const int wd = cfg.residual.w_dim, g = cfg.guide_resolution();
  const size_t n = std::min(max_items, pool.size());
  model::Encoder& E = model.encoder();
  model::ResidualDecoder& D = model.residual();
  E.set_training(false);  // running BatchNorm statistics, as encode_beta uses them
  // μ and σ² of every style (evenly spaced pool items), in batches.
  Eigen::MatrixXd mu(Eigen::Index(n), wd);
  Eigen::VectorXd var_sum = Eigen::VectorXd::Zero(wd);
  const size_t batch = 8;
  for (size_t s = 0; s < n; s += batch) {
    std::vector<size_t> idx;
    for (size_t i = s; i < std::min(n, s + batch); ++i) idx.push_back(i * pool.size() / n);
    const TextureBatch b = make_batch(pool, idx, g);
    const model::EncoderOutput enc = E.forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
    for (size_t k = 0; k < idx.size(); ++k)
      for (int j = 0; j < wd; ++j) {
        mu(Eigen::Index(s + k), j) = enc.mu.at({int64_t(k), j});
        var_sum[j] += std::exp(double(enc.logvar.at({int64_t(k), j})));
      }
  }
  // Aggregate posterior (a mixture of N(μ_n, diag σ_n²)): mean = mean μ, covariance = Cov(μ) + diag(mean σ²).
  const Eigen::RowVectorXd mean = mu.colwise().mean();
  const Eigen::MatrixXd x = mu.rowwise() - mean;
  // One style: only its own posterior noise (no spread of μ to estimate).
  Eigen::MatrixXd cov = n > 1 ? Eigen::MatrixXd(x.transpose() * x / double(n - 1)) : Eigen::MatrixXd::Zero(wd, wd);
  cov.diagonal() += var_sum / double(n);
  Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(cov);
  if (es.info() != Eigen::Success) throw std::runtime_error("beta prior: the eigen decomposition failed");
  BetaPriorFit fit;
  fit.styles = n;
  fit.mean.assign(mean.data(), mean.data() + wd);
  fit.axes.resize(size_t(wd) * wd);
  // Eigen sorts eigenvalues ascending: row i of axes is the i-th largest, √λ · v.
  for (int i = 0; i < wd; ++i) {
    const int c = wd - 1 - i;
    const double lambda = std::max(0.0, es.eigenvalues()[c]);
    fit.variances.push_back(lambda);
    const double s = std::sqrt(lambda);
    for (int j = 0; j < wd; ++j) fit.axes[size_t(i) * wd + j] = float(s * es.eigenvectors()(j, c));
  }
  fit.total_variance = 0;
  for (double v : fit.variances) fit.total_variance += v;
  fit.posterior_variance = var_sum.sum() / double(n);
  return fit;
}

}  // namespace perm::train
