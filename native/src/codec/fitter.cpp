// CodecFitter: streaming float64 moments of the strand features, then PCA by a self-adjoint eigensolver.
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "perm/codec.h"

namespace perm {

namespace {

// Full blocks reduced per parallel round; bounds the pending features (8 × 1024 × 1.2 KB = 10 MB) and
// the partial moments (8 × 720 KB) whatever the size of one add() call.
constexpr size_t kGroup = 8;

struct Partial {
  Eigen::VectorXd sum;
  Eigen::MatrixXd moment;  // lower triangle only (rankUpdate)
};

// Sum and second moment of `n` features (n × 300 floats), in float64.
Partial reduce_block(const float* features, size_t n) {
  const Eigen::MatrixXd X =
      Eigen::Map<const Eigen::Matrix<float, Eigen::Dynamic, kFeatureSize, Eigen::RowMajor>>(features, Eigen::Index(n),
                                                                                            kFeatureSize)
          .cast<double>()
          .transpose();  // 300 × n
  Partial p;
  p.sum = X.rowwise().sum();
  p.moment = Eigen::MatrixXd::Zero(kFeatureSize, kFeatureSize);
  p.moment.selfadjointView<Eigen::Lower>().rankUpdate(X);
  return p;
}

}  // namespace

void CodecFitter::add(const Strands& strands) {
  strands.validate("CodecFitter::add");
  const size_t C = strands.num_strands();
  for (size_t i = 0; i < C; ++i)
    if (strands.strand_size(i) != size_t(kStrandSamples))
      throw std::invalid_argument("CodecFitter::add: strand " + std::to_string(i) + " has " +
                                  std::to_string(strands.strand_size(i)) + " points; the codec needs exactly " +
                                  std::to_string(kStrandSamples) + " (resample first: perm::resample(s, 100))");
  // Root-relative points in pieces, so that memory stays bounded for any number of strands.
  const size_t piece = kGroup * kBlock;
  std::vector<float> rel;
  for (size_t i0 = 0; i0 < C; i0 += piece) {
    const size_t n = std::min(piece, C - i0);
    rel.resize(n * kSpatialSize);
    for (size_t i = 0; i < n; ++i) {
      const float* p = strands.strand(i0 + i);
      float* x = rel.data() + i * kSpatialSize;
      for (int j = 0; j < kFreqLength; ++j)
        for (int a = 0; a < 3; ++a) x[3 * j + a] = p[3 * (j + 1) + a] - p[a];
    }
    add_relative(rel.data(), n);
  }
}

void CodecFitter::add_relative(const float* rel, size_t count) {
  const size_t piece = kGroup * kBlock;
  for (size_t i0 = 0; i0 < count; i0 += piece) {
    const size_t n = std::min(piece, count - i0);
    const float* r = rel + i0 * kSpatialSize;
    for (size_t i = 0; i < n * kSpatialSize; ++i)
      if (!std::isfinite(r[i]))
        throw std::invalid_argument("CodecFitter::add: strand " + std::to_string(count_ + i / kSpatialSize) +
                                    " has a non-finite coordinate (sanitize first)");
    const size_t base = pending_.size();
    pending_.resize(base + n * kFeatureSize);
#pragma omp parallel for schedule(static)
    for (long i = 0; i < long(n); ++i)
      strand_features(r + size_t(i) * kSpatialSize, pending_.data() + base + size_t(i) * kFeatureSize);
    count_ += n;
    flush_blocks();
  }
}

void CodecFitter::flush_blocks() {
  const size_t full = pending_.size() / (kBlock * kFeatureSize);
  if (full == 0) return;
  std::vector<Partial> parts(full);
#pragma omp parallel for schedule(dynamic, 1)
  for (long b = 0; b < long(full); ++b)
    parts[size_t(b)] = reduce_block(pending_.data() + size_t(b) * kBlock * kFeatureSize, kBlock);
  // Combined in block order: the same bits whatever the thread count or the add() split.
  for (const Partial& p : parts) {
    sum_ += p.sum;
    moment_ += p.moment;
  }
  pending_.erase(pending_.begin(), pending_.begin() + std::ptrdiff_t(full * kBlock * kFeatureSize));
}

StrandCodec CodecFitter::finish(int num_coeffs, CodecInfo info) const {
  if (num_coeffs < 1 || num_coeffs > kMaxCoeffs)
    throw std::invalid_argument("CodecFitter::finish: number of coefficients " + std::to_string(num_coeffs) +
                                " outside [1, 64]");
  if (count_ < 2)
    throw std::invalid_argument("CodecFitter::finish: needs at least 2 strands, got " + std::to_string(count_));
  Eigen::VectorXd sum = sum_;
  Eigen::MatrixXd moment = moment_;
  const size_t rest = pending_.size() / kFeatureSize;
  if (rest > 0) {
    const Partial p = reduce_block(pending_.data(), rest);
    sum += p.sum;
    moment += p.moment;
  }
  const double N = double(count_);
  const Eigen::VectorXd mean = sum / N;
  // Covariance (divisor N - 1 as scikit-learn's PCA; the ratios do not depend on it), full from lower.
  Eigen::MatrixXd cov = moment.selfadjointView<Eigen::Lower>();
  cov = (cov - N * mean * mean.transpose()) / (N - 1.0);
  cov = 0.5 * (cov + cov.transpose()).eval();

  const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(cov);
  if (eig.info() != Eigen::Success) throw std::runtime_error("CodecFitter::finish: eigensolver did not converge");
  const Eigen::VectorXd& lambda = eig.eigenvalues();  // ascending
  double total = 0.0;
  for (int i = 0; i < kFeatureSize; ++i) total += std::max(lambda(i), 0.0);

  std::vector<float> basis(static_cast<size_t>(num_coeffs) * kFeatureSize);
  std::vector<double> ratio(static_cast<size_t>(num_coeffs));
  for (int k = 0; k < num_coeffs; ++k) {
    const int col = kFeatureSize - 1 - k;  // decreasing variance
    Eigen::VectorXd v = eig.eigenvectors().col(col);
    Eigen::Index arg = 0;
    v.cwiseAbs().maxCoeff(&arg);  // first index of the largest |entry|
    if (v(arg) < 0) v = -v;
    for (int j = 0; j < kFeatureSize; ++j) basis[size_t(k) * kFeatureSize + size_t(j)] = float(v(j));
    ratio[size_t(k)] = total > 0 ? std::max(lambda(col), 0.0) / total : 0.0;
  }
  std::vector<float> mean_shape(kFeatureSize);
  for (int j = 0; j < kFeatureSize; ++j) mean_shape[size_t(j)] = float(mean(j));
  mean_shape[3] = mean_shape[4] = mean_shape[5] = 0.0f;  // Im X_0
  info.num_strands_fitted = count_;
  return StrandCodec(std::move(mean_shape), std::move(basis), std::move(ratio), std::move(info));
}

}  // namespace perm
