// The freq-PCA strand codec S(γ) of Perm (PERM_REFERENCE §2).
//
// A strand is 100 points, root first. Its 99 root-relative points x_i = p_i - p_0 go through a length-99
// orthonormal real FFT (50 complex bins per axis), laid out as a [50, 6] feature (cols 0..2 = Re xyz,
// 3..5 = Im xyz; flat index 6f + c). A PCA basis with orthonormal rows (blend_shapes [K, 50, 6], K <= 64)
// around mean_shape [1, 50, 6] gives coefficients c_k = <F(x) - mean, B_k>. Decoding is
// irfft(mean + Σ c_k B_k), a zero root prepended, the root added. Both maps are affine in space, so the
// codec precomputes D_k = irfft(B_k), d_0 = irfft(mean) (decode = d_0 + c·D, a GEMM) and E = B·F,
// e_0 = -B·mean (encode = E·x + e_0). Coefficients 0..9 are the "guide" part, 10..63 the "residual".
// Units are those of the strands (ours: metres, Blender frame); coefficients carry the same unit.
#pragma once

#include <Eigen/Core>
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "perm/strands.h"

namespace perm {

constexpr int kStrandSamples = 100;                    // points per strand, root first
constexpr int kFreqLength = kStrandSamples - 1;       // 99 root-relative points go through the FFT
constexpr int kFreqBins = kFreqLength / 2 + 1;        // 50 complex bins (99 odd: no Nyquist bin)
constexpr int kFeatureCols = 6;                       // Re x,y,z | Im x,y,z
constexpr int kFeatureSize = kFreqBins * kFeatureCols;  // 300
constexpr int kSpatialSize = kFreqLength * 3;         // 297
constexpr int kMaxCoeffs = 64;
constexpr int kGuideCoeffs = 10;                      // coefficients [0, 10): guide / global shape
constexpr int kResidualBegin = kGuideCoeffs;          // coefficients [10, 64): residual / curls
constexpr int kResidualCoeffs = kMaxCoeffs - kGuideCoeffs;  // 54

// Row-major float matrix: coefficient matrices (#C by K), roots (#C by 3).
using RowMatrixXf = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// Orthonormal rfft (n = 99) of root-relative points (xyz) -> features [50,6] (columns Re x,y,z | Im x,y,z),
// PERM_REFERENCE §2.2.
// C++: one strand: rel 99×3 floats (xyz interleaved) -> feature 300 floats. Thread-safe (FFTW plans are created
// once, under a mutex).
// Python: points (C, 99, 3) float32 -> features (C, 50, 6) float32.
void strand_features(const float* rel, float* feature);
// Inverse: feature 300 -> rel 99×3 (Im of the DC bin is ignored, as any c2r FFT does). Thread-safe.
void strand_from_features(const float* feature, float* rel);

// Frame/unit record stored with a codec (safetensors metadata).
struct CodecInfo {
  std::string frame = "blender";  // a frame_name() of perm/io.h: "blender" (m, +Z up), "perm" (cm), "usc" (m)
  std::string units = "m";
  uint64_t num_strands_fitted = 0;
};

// The freq-PCA strand codec of Perm (PERM_REFERENCE §2): strands of 100 points (root first) <-> K <= 64 coefficients.
// mean_shape (1, 50, 6) and blend_shapes (K, 50, 6) float32 live in the orthonormal rfft domain of the 99
// root-relative points; coefficients 0..9 are the guide part, 10..63 the residual. Coefficients and positions share
// the strands' unit (ours: metres, Blender frame).
class StrandCodec {
 public:
  // Python StrandCodec.empty: An empty codec (fit or load one).
  StrandCodec() = default;  // empty (num_coeffs() == 0); decode/encode throw
  // A codec from its arrays: mean_shape [1,50,6], blend_shapes [K,50,6] with rows orthonormal to `tol` (max
  // |B Bᵀ - I|, 1e-4 by default), variance_ratio K values (empty = unknown, stored as zeros). Throws
  // std::invalid_argument (ValueError in Python) naming the offending part.
  // C++: mean_shape 300 floats, blend_shapes K*300 floats (flattened).
  // Python: float32 arrays (1, 50, 6) and (K, 50, 6); variance_ratio (K,) or None.
  StrandCodec(std::vector<float> mean_shape, std::vector<float> blend_shapes, std::vector<double> variance_ratio,
              CodecInfo info = {}, double tol = 1e-4);

  int num_coeffs() const { return num_coeffs_; }
  // The mean feature [1,50,6].
  // C++: 300 floats.
  // Python: a float32 (1, 50, 6) copy.
  const std::vector<float>& mean_shape() const { return mean_; }
  // The orthonormal basis [K,50,6].
  // C++: K*300 floats.
  // Python: a float32 (K, 50, 6) copy.
  const std::vector<float>& blend_shapes() const { return basis_; }
  // Explained variance / total variance of each of the K components.
  // Python: float64 (K,).
  const std::vector<double>& variance_ratio() const { return variance_ratio_; }
  const CodecInfo& info() const { return info_; }
  // Spatial bases: decode_basis() is K×297, K × (99, 3) (row k = irfft(B_k)), decode_offset() 297 (irfft(mean)), so
  // decode = decode_offset + c @ decode_basis; encode_basis() is K×297 (E = B·F), encode_offset() K (-B·mean).
  // Python: float32 (K, 99, 3).
  const RowMatrixXf& decode_basis() const { return D_; }
  // float32 (99, 3): irfft of the mean shape.
  const Eigen::VectorXf& decode_offset() const { return d0_; }
  const RowMatrixXf& encode_basis() const { return E_; }
  const Eigen::VectorXf& encode_offset() const { return e0_; }

  // A codec with only the first k blend shapes (1 <= k <= num_coeffs()): hair smoothing (coefficients >= k dropped).
  StrandCodec truncate(int k) const;

  // Coefficients (C, K) of every strand. Strands must all have 100 points (else std::invalid_argument, ValueError in
  // Python, telling to resample).
  // Python: float32, of perm.Strands or of an array (C, 100, 3).
  RowMatrixXf encode(const Strands& strands) const;
  // Same from root-relative points: rel is #C × 99 × 3 floats (the root dropped); out #C by K.
  void encode_relative(const float* rel, size_t count, float* out) const;

  // Strands of 100 points from coefficients (C, k), k <= K (coefficients k.. are taken as zero) and roots (C, 3)
  // (world positions, the strands' unit).
  // Python: coefficients float32.
  Strands decode(const Eigen::Ref<const RowMatrixXf>& coeffs, const Eigen::Ref<const RowMatrixXf>& roots) const;
  // Root-relative strands (C, 100, 3) (point 0 = zero root) from coefficients (C, k).
  // C++: out is #C × 100 × 3 floats.
  // Python: returns float32 (C, 100, 3).
  void decode_relative(const Eigen::Ref<const RowMatrixXf>& coeffs, float* out) const;
  // The kernel behind both: coeffs is #C rows of `k` values, row i at coeffs + i*ld (ld >= k); out rows
  // are 300 floats (100 points); roots (#C by 3) may be null (zero roots).
  void decode_into(const float* coeffs, size_t ld, size_t count, int k, const float* roots, float* out) const;
  // decode_into for coefficients stored channel-major, as network textures hold them: planes[c * count + i]
  // is coefficient c of item i, c < k (a [k,g,g] texture gives its g² texels in row-major order).
  void decode_planes_into(const float* planes, size_t count, int k, const float* roots, float* out) const;

  // Writes the codec as safetensors, atomically: mean_shape F32 [1,50,6], blend_shapes F32 [K,50,6], variance_ratio
  // F64 [K] and __metadata__ {"format":"perm-codec","version":"1","frame","units","num_strands_fitted"}.
  void save(const std::string& path) const;
  // Read a codec safetensors file; names, dtypes, shapes and orthonormality are checked.
  static StrandCodec load(const std::string& path);

  // Bound in Python only (native/python/src), documented here:
  // Python StrandCodec.fit: Fit the PCA basis (streaming, float64 moments) to perm.Strands / arrays (C, 100, 3), or
  // an iterable of them (each batch is added and released). resample=True sanitizes and resamples each batch to 100
  // points first; otherwise strands must already have 100 points. Deterministic.

 private:
  void precompute();
  int num_coeffs_ = 0;
  std::vector<float> mean_, basis_;
  std::vector<double> variance_ratio_;
  CodecInfo info_;
  RowMatrixXf D_, E_;
  Eigen::VectorXf d0_, e0_;
};

// Streaming PCA fit: add() any number of strand batches (features accumulate in float64, in fixed blocks
// of strands so the result does not depend on how the strands were split into add() calls, nor on the
// thread count); finish(K) solves the 300×300 covariance with a self-adjoint eigensolver. Components are
// sorted by decreasing variance, each with its largest-|entry| made positive.
class CodecFitter {
 public:
  // Strands must have 100 points each (resample first); throws std::invalid_argument otherwise.
  void add(const Strands& strands);
  // Root-relative points, #C × 99 × 3 floats.
  void add_relative(const float* rel, size_t count);
  uint64_t num_strands() const { return count_; }
  // Needs at least 2 strands; 1 <= K <= 64.
  StrandCodec finish(int num_coeffs = kMaxCoeffs, CodecInfo info = {}) const;

 private:
  void flush_blocks();  // reduce every full block of pending_ into sum_ and moment_
  static constexpr size_t kBlock = 1024;  // strands per partial sum
  std::vector<float> pending_;            // features of strands not yet reduced (< kBlock strands)
  Eigen::VectorXd sum_ = Eigen::VectorXd::Zero(kFeatureSize);
  Eigen::MatrixXd moment_ = Eigen::MatrixXd::Zero(kFeatureSize, kFeatureSize);
  uint64_t count_ = 0;
};

}  // namespace perm
