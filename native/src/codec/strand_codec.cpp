// StrandCodec: validation, precomputed spatial bases, batched encode/decode GEMMs, safetensors I/O.

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "../cpu/kernels.h"
#include "perm/codec.h"
#include "perm/safetensors.h"

namespace perm {

namespace {

// Strands per GEMM block: a block's output (256 × 1.2 KB) stays in L2 while the roots are added.
constexpr size_t kCodecBlock = 256;

using RowMatrixXd = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

bool all_finite(const float* p, size_t n) {
  for (size_t i = 0; i < n; ++i)
    if (!std::isfinite(p[i])) return false;
  return true;
}

void require_100_points(const Strands& s, const char* what) {
  s.validate(what);
  for (size_t i = 0; i < s.num_strands(); ++i)
    if (s.strand_size(i) != size_t(kStrandSamples))
      throw std::invalid_argument(std::string(what) + ": strand " + std::to_string(i) + " has " +
                                  std::to_string(s.strand_size(i)) + " points; the codec needs exactly " +
                                  std::to_string(kStrandSamples) + " (resample first: perm::resample(s, 100))");
}

// Distance between rows of a (possibly strided) row-major Ref; a single row has no meaningful stride.
size_t row_stride(const Eigen::Ref<const RowMatrixXf>& m) {
  return m.rows() > 1 ? size_t(m.outerStride()) : size_t(m.cols());
}

}  // namespace

StrandCodec::StrandCodec(std::vector<float> mean_shape, std::vector<float> blend_shapes,
                         std::vector<double> variance_ratio, CodecInfo info, double tol)
    : mean_(std::move(mean_shape)),
      basis_(std::move(blend_shapes)),
      variance_ratio_(std::move(variance_ratio)),
      info_(std::move(info)) {
  if (mean_.size() != size_t(kFeatureSize))
    throw std::invalid_argument("StrandCodec: mean_shape has " + std::to_string(mean_.size()) +
                                " values, expected 300 ([1,50,6])");
  if (basis_.empty() || basis_.size() % kFeatureSize != 0 || basis_.size() / kFeatureSize > size_t(kMaxCoeffs))
    throw std::invalid_argument("StrandCodec: blend_shapes has " + std::to_string(basis_.size()) +
                                " values, expected K*300 with 1 <= K <= 64 ([K,50,6])");
  num_coeffs_ = int(basis_.size() / kFeatureSize);
  if (variance_ratio_.empty()) variance_ratio_.assign(size_t(num_coeffs_), 0.0);
  if (variance_ratio_.size() != size_t(num_coeffs_))
    throw std::invalid_argument("StrandCodec: variance_ratio has " + std::to_string(variance_ratio_.size()) +
                                " values, expected K = " + std::to_string(num_coeffs_));
  if (!all_finite(mean_.data(), mean_.size())) throw std::invalid_argument("StrandCodec: mean_shape is not finite");
  if (!all_finite(basis_.data(), basis_.size()))
    throw std::invalid_argument("StrandCodec: blend_shapes is not finite");
  const Eigen::Map<const Eigen::Matrix<float, Eigen::Dynamic, kFeatureSize, Eigen::RowMajor>> B(basis_.data(),
                                                                                               num_coeffs_, kFeatureSize);
  const Eigen::MatrixXd G = B.cast<double>() * B.cast<double>().transpose();
  for (int i = 0; i < num_coeffs_; ++i)
    for (int j = 0; j < num_coeffs_; ++j) {
      const double dev = std::abs(G(i, j) - (i == j ? 1.0 : 0.0));
      if (!(dev <= tol))
        throw std::invalid_argument("StrandCodec: blend_shapes rows are not orthonormal: <B_" + std::to_string(i) +
                                    ", B_" + std::to_string(j) + "> = " + std::to_string(G(i, j)) +
                                    " (tolerance " + std::to_string(tol) + ")");
    }
  precompute();
}

void StrandCodec::precompute() {
  const int K = num_coeffs_;
  D_.resize(K, kSpatialSize);
  for (int k = 0; k < K; ++k) strand_from_features(basis_.data() + size_t(k) * kFeatureSize, D_.row(k).data());
  d0_.resize(kSpatialSize);
  strand_from_features(mean_.data(), d0_.data());

  // F (300 × 297): the rfft map applied to unit impulses, column by column.
  RowMatrixXd F(kFeatureSize, kSpatialSize);
  float impulse[kSpatialSize] = {};
  float feature[kFeatureSize];
  for (int j = 0; j < kSpatialSize; ++j) {
    impulse[j] = 1.0f;
    strand_features(impulse, feature);
    impulse[j] = 0.0f;
    for (int r = 0; r < kFeatureSize; ++r) F(r, j) = feature[r];
  }
  const Eigen::Map<const Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>> B(basis_.data(), K,
                                                                                                 kFeatureSize);
  const Eigen::Map<const Eigen::VectorXf> mean(mean_.data(), kFeatureSize);
  E_ = (B.cast<double>() * F).cast<float>();
  e0_ = (-(B.cast<double>() * mean.cast<double>())).cast<float>();
}

StrandCodec StrandCodec::truncate(int k) const {
  if (k < 1 || k > num_coeffs_)
    throw std::invalid_argument("StrandCodec::truncate: k = " + std::to_string(k) + " outside [1, " +
                                std::to_string(num_coeffs_) + "]");
  std::vector<float> b(basis_.begin(), basis_.begin() + size_t(k) * kFeatureSize);
  std::vector<double> v(variance_ratio_.begin(), variance_ratio_.begin() + k);
  return StrandCodec(mean_, std::move(b), std::move(v), info_);
}

void StrandCodec::encode_relative(const float* rel, size_t count, float* out) const {
  if (num_coeffs_ == 0) throw std::logic_error("StrandCodec::encode: empty codec (fit or load one first)");
  const int K = num_coeffs_;
  const long nblocks = long((count + kCodecBlock - 1) / kCodecBlock);
  const auto sgemm = cpu::kernels().sgemm;
#pragma omp parallel for schedule(static)
  for (long b = 0; b < nblocks; ++b) {
    const size_t i0 = size_t(b) * kCodecBlock, n = std::min(kCodecBlock, count - i0);
    // C [n, K] = X [n, 297] * E^T + e0, E [K, 297]
    sgemm(false, true, int64_t(n), K, kSpatialSize, 1.f, rel + i0 * kSpatialSize, kSpatialSize, E_.data(),
          kSpatialSize, out + i0 * size_t(K), K, false);
    Eigen::Map<RowMatrixXf> C(out + i0 * size_t(K), Eigen::Index(n), K);
    C.rowwise() += e0_.transpose();
  }
}

RowMatrixXf StrandCodec::encode(const Strands& strands) const {
  if (num_coeffs_ == 0) throw std::logic_error("StrandCodec::encode: empty codec (fit or load one first)");
  require_100_points(strands, "StrandCodec::encode");
  const size_t C = strands.num_strands();
  const int K = num_coeffs_;
  RowMatrixXf out(Eigen::Index(C), K);
  const long nblocks = long((C + kCodecBlock - 1) / kCodecBlock);
  const auto sgemm = cpu::kernels().sgemm;
#pragma omp parallel
  {
    RowMatrixXf X(Eigen::Index(kCodecBlock), kSpatialSize);  // root-relative points of one block
#pragma omp for schedule(static)
    for (long b = 0; b < nblocks; ++b) {
      const size_t i0 = size_t(b) * kCodecBlock, n = std::min(kCodecBlock, C - i0);
      for (size_t i = 0; i < n; ++i) {
        const float* p = strands.strand(i0 + i);
        float* x = X.row(Eigen::Index(i)).data();
        for (int j = 0; j < kFreqLength; ++j)
          for (int a = 0; a < 3; ++a) x[3 * j + a] = p[3 * (j + 1) + a] - p[a];
      }
      sgemm(false, true, int64_t(n), K, kSpatialSize, 1.f, X.data(), kSpatialSize, E_.data(), kSpatialSize,
            out.row(Eigen::Index(i0)).data(), K, false);
      out.middleRows(Eigen::Index(i0), Eigen::Index(n)).rowwise() += e0_.transpose();
    }
  }
  return out;
}

void StrandCodec::decode_planes_into(const float* planes, size_t count, int k, const float* roots, float* out) const {
  if (k < 0 || k > num_coeffs_)
    throw std::invalid_argument("StrandCodec::decode: " + std::to_string(k) + " coefficients per strand, the codec has " +
                                std::to_string(num_coeffs_));
  std::vector<float> rows(count * size_t(k));
  for (int c = 0; c < k; ++c)
    for (size_t i = 0; i < count; ++i) rows[i * k + c] = planes[c * count + i];
  decode_into(rows.data(), size_t(k), count, k, roots, out);
}

void StrandCodec::decode_into(const float* coeffs, size_t ld, size_t count, int k, const float* roots,
                              float* out) const {
  if (num_coeffs_ == 0) throw std::logic_error("StrandCodec::decode: empty codec (fit or load one first)");
  if (k < 0 || k > num_coeffs_)
    throw std::invalid_argument("StrandCodec::decode: " + std::to_string(k) + " coefficients per strand, the codec has " +
                                std::to_string(num_coeffs_));
  if (ld < size_t(k)) throw std::invalid_argument("StrandCodec::decode: row stride smaller than the coefficient count");
  const long nblocks = long((count + kCodecBlock - 1) / kCodecBlock);
  const auto sgemm = cpu::kernels().sgemm;
#pragma omp parallel for schedule(static)
  for (long b = 0; b < nblocks; ++b) {
    const size_t i0 = size_t(b) * kCodecBlock, n = std::min(kCodecBlock, count - i0);
    float* o = out + i0 * (3 * kStrandSamples);
    // Points 1..99 of each strand: the GEMM writes straight into the output rows (stride 300):
    // P [n, 297] = coefficients [n, k] (stride ld) * D_k [k, 297] (k = 0 writes zeros).
    sgemm(false, false, int64_t(n), kSpatialSize, k, 1.f, coeffs + i0 * ld, int64_t(ld), D_.data(), kSpatialSize,
          o + 3, 3 * kStrandSamples, false);
    for (size_t i = 0; i < n; ++i) {
      float* s = o + i * (3 * kStrandSamples);
      const float r0 = roots ? roots[3 * (i0 + i)] : 0.0f;
      const float r1 = roots ? roots[3 * (i0 + i) + 1] : 0.0f;
      const float r2 = roots ? roots[3 * (i0 + i) + 2] : 0.0f;
      s[0] = r0;
      s[1] = r1;
      s[2] = r2;
      const float* d = d0_.data();
      for (int j = 0; j < kFreqLength; ++j) {
        s[3 + 3 * j] += d[3 * j] + r0;
        s[4 + 3 * j] += d[3 * j + 1] + r1;
        s[5 + 3 * j] += d[3 * j + 2] + r2;
      }
    }
  }
}

Strands StrandCodec::decode(const Eigen::Ref<const RowMatrixXf>& coeffs,
                            const Eigen::Ref<const RowMatrixXf>& roots) const {
  if (roots.rows() != coeffs.rows() || roots.cols() != 3)
    throw std::invalid_argument("StrandCodec::decode: roots must be #C by 3 with #C = " +
                                std::to_string(coeffs.rows()) + " (the coefficient rows), got " +
                                std::to_string(roots.rows()) + " by " + std::to_string(roots.cols()));
  if (coeffs.cols() > num_coeffs_)
    throw std::invalid_argument("StrandCodec::decode: " + std::to_string(coeffs.cols()) +
                                " coefficients per strand, the codec has " + std::to_string(num_coeffs_));
  Strands s = Strands::uniform(size_t(coeffs.rows()), kStrandSamples);
  // Ref<const RowMatrixXf> may carry an outer stride; roots must be packed for the kernel.
  RowMatrixXf packed_roots;
  const float* r = roots.data();
  if (roots.rows() > 1 && roots.outerStride() != 3) {
    packed_roots = roots;
    r = packed_roots.data();
  }
  decode_into(coeffs.data(), row_stride(coeffs), size_t(coeffs.rows()), int(coeffs.cols()), r, s.points.data());
  return s;
}

void StrandCodec::decode_relative(const Eigen::Ref<const RowMatrixXf>& coeffs, float* out) const {
  if (coeffs.cols() > num_coeffs_)
    throw std::invalid_argument("StrandCodec::decode_relative: " + std::to_string(coeffs.cols()) +
                                " coefficients per strand, the codec has " + std::to_string(num_coeffs_));
  decode_into(coeffs.data(), row_stride(coeffs), size_t(coeffs.rows()), int(coeffs.cols()), nullptr, out);
}

void StrandCodec::save(const std::string& path) const {
  if (num_coeffs_ == 0) throw std::logic_error("StrandCodec::save: empty codec");
  TensorFile f;
  f.tensors["mean_shape"] = Tensor::from(mean_, {1, kFreqBins, kFeatureCols});
  f.tensors["blend_shapes"] = Tensor::from(basis_, {num_coeffs_, kFreqBins, kFeatureCols});
  f.tensors["variance_ratio"] = Tensor::from(variance_ratio_, {num_coeffs_});
  f.metadata["format"] = "perm-codec";
  f.metadata["version"] = "1";
  f.metadata["frame"] = info_.frame;
  f.metadata["units"] = info_.units;
  f.metadata["num_strands_fitted"] = std::to_string(info_.num_strands_fitted);
  write_safetensors(path, f);
}

StrandCodec StrandCodec::load(const std::string& path) {
  const TensorFile f = read_safetensors(path);
  auto meta = [&](const char* key) -> std::string {
    auto it = f.metadata.find(key);
    if (it == f.metadata.end())
      throw std::invalid_argument(path + ": __metadata__ lacks '" + key + "' (not a perm codec file?)");
    return it->second;
  };
  if (meta("format") != "perm-codec")
    throw std::invalid_argument(path + ": __metadata__ format is '" + meta("format") + "', expected 'perm-codec'");
  if (meta("version") != "1")
    throw std::invalid_argument(path + ": codec version '" + meta("version") + "' is not supported (expected 1)");
  CodecInfo info;
  info.frame = meta("frame");
  info.units = meta("units");
  try {
    const std::string n = meta("num_strands_fitted");
    size_t used = 0;
    info.num_strands_fitted = std::stoull(n, &used);
    if (used != n.size()) throw std::invalid_argument("trailing characters");
  } catch (const std::logic_error&) {
    throw std::invalid_argument(path + ": __metadata__ num_strands_fitted is not a non-negative integer");
  }
  f.expect("mean_shape", DType::F32, {1, kFreqBins, kFeatureCols});
  const Tensor& b = f.at("blend_shapes");
  const int64_t K = b.shape.empty() ? 0 : b.shape[0];
  if (K < 1 || K > kMaxCoeffs)
    throw std::invalid_argument(path + ": tensor 'blend_shapes' must have shape [K,50,6] with 1 <= K <= 64");
  f.expect("blend_shapes", DType::F32, {K, kFreqBins, kFeatureCols});
  f.expect("variance_ratio", DType::F64, {K});
  try {
    return StrandCodec(f.at("mean_shape").as<float>(), b.as<float>(), f.at("variance_ratio").as<double>(), info);
  } catch (const std::invalid_argument& e) {
    throw std::invalid_argument(path + ": " + e.what());
  }
}

}  // namespace perm
