// Strand codec: FFT layout against a direct DFT, encode/decode against the §2 formulas, PCA fitting
// (orthonormality, determinism, streaming, subspace recovery), truncation, save/load.
#include <gtest/gtest.h>
#include <omp.h>

#include <Eigen/Dense>

#include <cmath>
#include <cstdio>
#include <random>

#include "perm/codec.h"
#include "perm/hair.h"
#include "perm/safetensors.h"

using namespace perm;

namespace {

const double kPi = 3.14159265358979323846;

// Synthetic hair: helices and waves of varying radius, frequency, length and droop, 100 points each,
// roots scattered over a 10 cm ball. Metres.
Strands synthetic_hair(size_t count, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Strands s;
  std::vector<float> p(3 * kStrandSamples);
  for (size_t c = 0; c < count; ++c) {
    const double length = 0.05 + 0.3 * u(rng);
    const double radius = 0.002 + 0.02 * u(rng);
    const double turns = 0.5 + 8.0 * u(rng);
    const double phase = 2 * kPi * u(rng), tilt = 0.5 * (u(rng) - 0.5);
    const bool wave = u(rng) < 0.5;
    const double root[3] = {0.1 * (u(rng) - 0.5), 0.1 * (u(rng) - 0.5), 0.1 * u(rng)};
    for (int i = 0; i < kStrandSamples; ++i) {
      const double t = double(i) / (kStrandSamples - 1);
      const double a = 2 * kPi * turns * t + phase;
      const double ramp = std::min(1.0, 4 * t);  // curls grow away from the root
      const double x = radius * ramp * std::cos(a) + tilt * length * t;
      const double y = wave ? 0.0 : radius * ramp * std::sin(a);
      const double z = -length * t + 0.02 * t * t;
      p[3 * i] = float(root[0] + x);
      p[3 * i + 1] = float(root[1] + y);
      p[3 * i + 2] = float(root[2] + z);
    }
    s.add_strand(p.data(), kStrandSamples);
  }
  return s;
}

std::vector<float> relative(const Strands& s, size_t i) {
  std::vector<float> r(kSpatialSize);
  const float* p = s.strand(i);
  for (int j = 0; j < kSpatialSize; ++j) r[size_t(j)] = p[3 + j] - p[j % 3];
  return r;
}

// Direct orthonormal DFT of §2.2 in double: feature[6f + c] (Re for c < 3, Im for c >= 3).
std::vector<double> direct_features(const std::vector<float>& rel) {
  std::vector<double> f(kFeatureSize, 0.0);
  for (int k = 0; k < kFreqBins; ++k)
    for (int i = 0; i < kFreqLength; ++i) {
      const double ang = -2 * kPi * k * i / kFreqLength;
      for (int a = 0; a < 3; ++a) {
        f[size_t(6 * k + a)] += rel[size_t(3 * i + a)] * std::cos(ang) / std::sqrt(99.0);
        f[size_t(6 * k + 3 + a)] += rel[size_t(3 * i + a)] * std::sin(ang) / std::sqrt(99.0);
      }
    }
  return f;
}

const StrandCodec& fitted_codec() {
  static const StrandCodec codec = [] {
    CodecFitter fit;
    fit.add(synthetic_hair(3000, 11));
    return fit.finish(64);
  }();
  return codec;
}

}  // namespace

TEST(Codec, SplitConstantsMatchThePaper) {
  EXPECT_EQ(kFeatureSize, 300);
  EXPECT_EQ(kGuideCoeffs, 10);
  EXPECT_EQ(kResidualBegin, 10);
  EXPECT_EQ(kResidualCoeffs, 54);
  EXPECT_EQ(kGuideCoeffs + kResidualCoeffs, kMaxCoeffs);
}

TEST(Codec, FeaturesMatchDirectOrthonormalDft) {
  const Strands s = synthetic_hair(3, 1);
  for (size_t c = 0; c < 3; ++c) {
    const std::vector<float> rel = relative(s, c);
    std::vector<float> f(kFeatureSize);
    strand_features(rel.data(), f.data());
    const std::vector<double> ref = direct_features(rel);
    for (int j = 0; j < kFeatureSize; ++j) EXPECT_NEAR(f[size_t(j)], ref[size_t(j)], 1e-5) << "feature " << j;
    EXPECT_EQ(f[3], 0.0f);
    EXPECT_EQ(f[4], 0.0f);
    EXPECT_EQ(f[5], 0.0f);
    std::vector<float> back(kSpatialSize);
    strand_from_features(f.data(), back.data());
    for (int j = 0; j < kSpatialSize; ++j) EXPECT_NEAR(back[size_t(j)], rel[size_t(j)], 1e-6);
  }
}

TEST(Codec, FittedBasisIsOrthonormalAndSortedByVariance) {
  const StrandCodec& codec = fitted_codec();
  ASSERT_EQ(codec.num_coeffs(), 64);
  const auto& B = codec.blend_shapes();
  for (int i = 0; i < 64; ++i)
    for (int j = 0; j < 64; ++j) {
      double d = 0;
      for (int k = 0; k < kFeatureSize; ++k) d += double(B[size_t(i * 300 + k)]) * B[size_t(j * 300 + k)];
      EXPECT_NEAR(d, i == j ? 1.0 : 0.0, 1e-5) << i << "," << j;
    }
  const auto& v = codec.variance_ratio();
  double total = 0;
  for (int k = 0; k < 64; ++k) {
    total += v[size_t(k)];
    if (k > 0) {
      EXPECT_LE(v[size_t(k)], v[size_t(k - 1)]) << k;
    }
  }
  EXPECT_GT(v[0], 0.0);
  EXPECT_LE(total, 1.0 + 1e-9);
  EXPECT_GT(total, 0.99);  // smooth synthetic hair: 64 components explain almost everything
  EXPECT_EQ(codec.info().num_strands_fitted, 3000u);
  EXPECT_EQ(codec.mean_shape()[3], 0.0f);  // Im X_0
}

TEST(Codec, EncodeAndDecodeFollowTheFrequencyFormulas) {
  const StrandCodec& codec = fitted_codec();
  const Strands s = synthetic_hair(5, 99);
  const RowMatrixXf c = codec.encode(s);
  const auto& B = codec.blend_shapes();
  const auto& M = codec.mean_shape();
  for (size_t i = 0; i < 5; ++i) {
    const std::vector<double> f = direct_features(relative(s, i));
    for (int k = 0; k < 64; ++k) {
      double ref = 0;
      for (int j = 0; j < kFeatureSize; ++j) ref += (f[size_t(j)] - M[size_t(j)]) * B[size_t(k * 300 + j)];
      EXPECT_NEAR(c(Eigen::Index(i), k), ref, 2e-6) << "strand " << i << " coefficient " << k;
    }
  }
  // decode: irfft(mean + Σ c_k B_k) by a direct inverse DFT, zero root prepended, root added.
  RowMatrixXf roots(5, 3);
  for (int i = 0; i < 5; ++i)
    for (int a = 0; a < 3; ++a) roots(i, a) = s.strand(size_t(i))[a];
  const Strands d = codec.decode(c, roots);
  ASSERT_EQ(d.num_strands(), 5u);
  ASSERT_EQ(d.uniform_size(), 100u);
  for (int i = 0; i < 5; ++i) {
    std::vector<double> F(M.begin(), M.end());
    for (int k = 0; k < 64; ++k)
      for (int j = 0; j < kFeatureSize; ++j) F[size_t(j)] += double(c(i, k)) * B[size_t(k * 300 + j)];
    const float* p = d.strand(size_t(i));
    for (int a = 0; a < 3; ++a) EXPECT_EQ(p[a], roots(i, a));
    for (int n = 0; n < kFreqLength; ++n)
      for (int a = 0; a < 3; ++a) {
        double x = F[size_t(a)];
        for (int f = 1; f < kFreqBins; ++f) {
          const double ang = 2 * kPi * f * n / kFreqLength;
          x += 2 * (F[size_t(6 * f + a)] * std::cos(ang) - F[size_t(6 * f + 3 + a)] * std::sin(ang));
        }
        x = x / std::sqrt(99.0) + roots(i, a);
        EXPECT_NEAR(p[3 * (n + 1) + a], x, 2e-6) << "strand " << i << " point " << n + 1;
      }
  }
}

TEST(Codec, EncodeOfDecodeIsIdentity) {
  const StrandCodec& codec = fitted_codec();
  std::mt19937 rng(3);
  std::normal_distribution<float> g(0.0f, 0.05f);
  RowMatrixXf c(40, 64), roots(40, 3);
  for (int i = 0; i < c.size(); ++i) c.data()[i] = g(rng);
  for (int i = 0; i < roots.size(); ++i) roots.data()[i] = g(rng);
  const RowMatrixXf back = codec.encode(codec.decode(c, roots));
  EXPECT_LT((back - c).cwiseAbs().maxCoeff(), 1e-5f);
}

TEST(Codec, ErrorFallsMonotonicallyWithCoefficientCount) {
  const StrandCodec& codec = fitted_codec();
  const Strands s = synthetic_hair(400, 2024);  // held out
  const RowMatrixXf c = codec.encode(s);
  RowMatrixXf roots(Eigen::Index(s.num_strands()), 3);
  for (size_t i = 0; i < s.num_strands(); ++i)
    for (int a = 0; a < 3; ++a) roots(Eigen::Index(i), a) = s.strand(i)[a];
  double prev = 1e9;
  for (int k : {1, 5, 10, 15, 30, 64}) {
    const Strands r = codec.decode(c.leftCols(k), roots);
    const double err = position_error(s, r);
    EXPECT_LT(err, prev) << "k = " << k;
    prev = err;
    // Truncating the codec is the same as zeroing the coefficients >= k.
    const StrandCodec t = codec.truncate(k);
    EXPECT_EQ(t.num_coeffs(), k);
    const Strands rt = t.decode(t.encode(s), roots);
    EXPECT_LT(position_error(r, rt), 1e-6);
  }
  EXPECT_LT(prev, 1e-3);  // under a millimetre with 64 coefficients
}

TEST(Codec, StreamingFitEqualsOneShotAndIgnoresThreadCount) {
  const Strands all = synthetic_hair(2600, 5);
  CodecFitter one;
  one.add(all);
  const StrandCodec a = one.finish(16);

  // The same strands in uneven chunks.
  CodecFitter chunks;
  const size_t cuts[] = {0, 7, 1030, 1031, 2500, 2600};
  for (int k = 0; k + 1 < 6; ++k) {
    Strands part;
    for (size_t i = cuts[k]; i < cuts[k + 1]; ++i) part.add_strand(all.strand(i), 100);
    chunks.add(part);
  }
  const StrandCodec b = chunks.finish(16);
  EXPECT_EQ(a.blend_shapes(), b.blend_shapes());
  EXPECT_EQ(a.mean_shape(), b.mean_shape());
  EXPECT_EQ(a.variance_ratio(), b.variance_ratio());

  const int threads = omp_get_max_threads();
  omp_set_num_threads(1);
  CodecFitter serial;
  serial.add(all);
  const StrandCodec c = serial.finish(16);
  omp_set_num_threads(threads);
  EXPECT_EQ(a.blend_shapes(), c.blend_shapes());
  EXPECT_EQ(a.variance_ratio(), c.variance_ratio());
}

TEST(Codec, PcaRecoversAKnownLowRankSubspace) {
  // Features = mean + Σ_r a_r U_r with 5 random orthonormal directions U (Im X_0 = 0), mapped to space by
  // the inverse FFT; the fitted 5-component basis must span exactly U.
  const int R = 5;
  std::mt19937 rng(17);
  std::normal_distribution<double> g(0.0, 1.0);
  Eigen::MatrixXd U(kFeatureSize, R);
  for (int i = 0; i < U.size(); ++i) U.data()[i] = g(rng);
  U.row(3).setZero();
  U.row(4).setZero();
  U.row(5).setZero();
  U = Eigen::HouseholderQR<Eigen::MatrixXd>(U).householderQ() * Eigen::MatrixXd::Identity(kFeatureSize, R);
  std::vector<float> mean(kFeatureSize), f(kFeatureSize), rel(size_t(2000) * kSpatialSize);
  for (auto& m : mean) m = float(0.01 * g(rng));
  mean[3] = mean[4] = mean[5] = 0;
  const double scale[R] = {0.05, 0.03, 0.02, 0.01, 0.005};
  for (int n = 0; n < 2000; ++n) {
    for (int j = 0; j < kFeatureSize; ++j) f[size_t(j)] = mean[size_t(j)];
    for (int r = 0; r < R; ++r) {
      const double a = scale[r] * g(rng);
      for (int j = 0; j < kFeatureSize; ++j) f[size_t(j)] += float(a * U(j, r));
    }
    strand_from_features(f.data(), rel.data() + size_t(n) * kSpatialSize);
  }
  CodecFitter fit;
  fit.add_relative(rel.data(), 2000);
  const StrandCodec codec = fit.finish(R + 2);
  Eigen::MatrixXd B(kFeatureSize, R);
  for (int r = 0; r < R; ++r)
    for (int j = 0; j < kFeatureSize; ++j) B(j, r) = codec.blend_shapes()[size_t(r * 300 + j)];
  const double gap = (B * B.transpose() - U * U.transpose()).norm();
  EXPECT_LT(gap, 1e-3) << "projector onto the fitted subspace differs from the true one";
  double explained = 0;
  for (int r = 0; r < R; ++r) explained += codec.variance_ratio()[size_t(r)];
  EXPECT_NEAR(explained, 1.0, 1e-4);
  EXPECT_LT(codec.variance_ratio()[R], 1e-4);
  for (int j = 0; j < kFeatureSize; ++j) EXPECT_NEAR(codec.mean_shape()[size_t(j)], mean[size_t(j)], 2e-3);
}

TEST(Codec, EncodeRejectsStrandsThatAreNotResampled) {
  const StrandCodec& codec = fitted_codec();
  Strands s = resample(synthetic_hair(2, 1), 50);
  try {
    codec.encode(s);
    FAIL() << "encode accepted 50-point strands";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("resample"), std::string::npos) << e.what();
  }
  CodecFitter fit;
  EXPECT_THROW(fit.add(s), std::invalid_argument);
  EXPECT_THROW(fit.finish(64), std::invalid_argument);  // no strands
  EXPECT_THROW(StrandCodec().encode(synthetic_hair(1, 1)), std::logic_error);
  EXPECT_THROW(codec.truncate(65), std::invalid_argument);
  RowMatrixXf c = RowMatrixXf::Zero(2, 64), roots = RowMatrixXf::Zero(3, 3);
  EXPECT_THROW(codec.decode(c, roots), std::invalid_argument);
}

TEST(Codec, SaveLoadRoundTripAndValidation) {
  const StrandCodec& codec = fitted_codec();
  const std::string path = ::testing::TempDir() + "perm_codec.safetensors";
  codec.save(path);
  const StrandCodec back = StrandCodec::load(path);
  EXPECT_EQ(back.blend_shapes(), codec.blend_shapes());
  EXPECT_EQ(back.mean_shape(), codec.mean_shape());
  EXPECT_EQ(back.variance_ratio(), codec.variance_ratio());
  EXPECT_EQ(back.info().frame, "blender");
  EXPECT_EQ(back.info().num_strands_fitted, 3000u);

  TensorFile f = read_safetensors(path);
  EXPECT_EQ(f.metadata.at("format"), "perm-codec");
  f.expect("blend_shapes", DType::F32, {64, 50, 6});

  auto expect_load_error = [&](TensorFile g, const std::string& needle) {
    const std::string p = ::testing::TempDir() + "perm_codec_bad.safetensors";
    write_safetensors(p, g);
    try {
      StrandCodec::load(p);
      FAIL() << "loaded a bad codec (" << needle << ")";
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find(p), std::string::npos) << e.what();
    }
    std::remove(p.c_str());
  };
  TensorFile g = f;
  auto b = g.at("blend_shapes").as<float>();
  b[7] += 0.01f;  // breaks orthonormality
  g.tensors["blend_shapes"] = Tensor::from(b, {64, 50, 6});
  expect_load_error(g, "orthonormal");
  g = f;
  g.tensors["mean_shape"] = Tensor::from(std::vector<float>(300), {50, 6});
  expect_load_error(g, "mean_shape");
  g = f;
  g.tensors["variance_ratio"] = Tensor::from(std::vector<float>(64), {64});
  expect_load_error(g, "variance_ratio");
  g = f;
  g.tensors.erase("blend_shapes");
  expect_load_error(g, "missing tensor 'blend_shapes'");
  g = f;
  g.metadata["format"] = "something-else";
  expect_load_error(g, "perm-codec");
  std::remove(path.c_str());
}
