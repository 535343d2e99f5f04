// The per-instruction-set kernels (src/cpu): every set this CPU can run against naive references, the choice
// of set, and the layers that run on them giving the same results on every set.
#include <gtest/gtest.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "cpu/kernels.h"
#include "nn/conv_core.h"
#include "perm/nn/layers.h"
#include "perm/system.h"
#include "test_nn_util.h"

namespace {

// Restores the kernel set in use when a test that switches sets ends (pass or fail).
struct KernelSetGuard {
  std::string saved = perm::system_info().kernel_isa;
  ~KernelSetGuard() { perm::set_kernel_isa(saved); }
};

std::vector<float> random_vector(size_t n, unsigned seed) {
  std::mt19937 gen(seed);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  std::vector<float> v(n);
  for (float& x : v) x = u(gen);
  return v;
}

// A stride-1 convolution case of the direct-kernel tests (scaled: with the modulation's in_scale).
struct ConvCase {
  int n, cin, h, w, cout, k, pad;
  bool scaled = false;
};
std::string case_name(const std::string& isa, const ConvCase& c) {
  return isa + " n" + std::to_string(c.n) + " cin" + std::to_string(c.cin) + " " + std::to_string(c.h) + "x" +
         std::to_string(c.w) + " cout" + std::to_string(c.cout) + " k" + std::to_string(c.k) + " pad" +
         std::to_string(c.pad);
}

// fn(out) on a copy of `start` with 1 and with 2 OpenMP threads: the two results, which must have the same bits.
template <class Fn>
std::pair<std::vector<float>, std::vector<float>> at_1_and_2_threads(const std::vector<float>& start, Fn&& fn) {
  const int keep = omp_get_max_threads();
  std::pair<std::vector<float>, std::vector<float>> r{start, start};
  omp_set_num_threads(1);
  fn(r.first.data());
  omp_set_num_threads(2);
  fn(r.second.data());
  omp_set_num_threads(keep);
  return r;
}
bool same_bits(const std::vector<float>& a, const std::vector<float>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) == 0;
}

// Whether the CPU has AVX2, where the direct kernels must have run (x86-64 only).
bool cpu_has_avx2() {
#if defined(__x86_64__)
  const auto& f = perm::system_info().cpu_features;
  return std::find(f.begin(), f.end(), "avx2") != f.end();
#else
  return false;
#endif
}

// op(A)[i, k] and op(B)[k, j] of the layout of perm::cpu::SgemmFn.
double a_at(const std::vector<float>& A, bool ta, int64_t lda, int64_t i, int64_t k) {
  return ta ? A[size_t(k * lda + i)] : A[size_t(i * lda + k)];
}
double b_at(const std::vector<float>& B, bool tb, int64_t ldb, int64_t k, int64_t j) {
  return tb ? B[size_t(j * ldb + k)] : B[size_t(k * ldb + j)];
}

}  // namespace

TEST(CpuKernels, TheSetInUseIsTheBestThisCpuCanRunAndIsReported) {
  const perm::SystemInfo s = perm::system_info();
  ASSERT_FALSE(s.kernel_isas.empty());
  if (!std::getenv("PERM_ISA")) {
    EXPECT_EQ(s.kernel_isa, s.kernel_isas.front());
  }
  const std::string text = perm::describe_system(s);
  EXPECT_NE(text.find("kernels: " + s.kernel_isa), std::string::npos) << text;
  EXPECT_EQ(s.build_arch, "portable") << "the tests must run the portable build (PERM_NATIVE_ARCH is off by default)";
#if defined(__x86_64__)
  EXPECT_EQ(s.kernel_isas.back(), "x86-64-v2");
  const bool avx512 = std::find(s.cpu_features.begin(), s.cpu_features.end(), "avx512f") != s.cpu_features.end();
  const bool avx2 = std::find(s.cpu_features.begin(), s.cpu_features.end(), "avx2") != s.cpu_features.end();
  const bool has_v4 = std::find(s.kernel_isas.begin(), s.kernel_isas.end(), "x86-64-v4") != s.kernel_isas.end();
  const bool has_v3 = std::find(s.kernel_isas.begin(), s.kernel_isas.end(), "x86-64-v3") != s.kernel_isas.end();
  EXPECT_TRUE(!has_v4 || avx512) << "the AVX-512 set offered on a CPU without AVX-512";
  EXPECT_TRUE(!has_v3 || avx2) << "the AVX2 set offered on a CPU without AVX2";
#endif
}

TEST(CpuKernels, ASetTheCpuCannotRunIsRefusedNamingTheOnesItCan) {
  KernelSetGuard guard;
  try {
    perm::set_kernel_isa("x86-64-v9");
    FAIL() << "an unknown kernel set was accepted";
  } catch (const std::invalid_argument& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("x86-64-v9"), std::string::npos) << m;
    for (const std::string& isa : perm::system_info().kernel_isas) EXPECT_NE(m.find(isa), std::string::npos) << m;
  }
  EXPECT_EQ(perm::system_info().kernel_isa, guard.saved) << "a refused set must leave the set in use alone";
}

TEST(CpuKernels, EverySetsGemmMatchesANaiveProductInAllLayouts) {
  KernelSetGuard guard;
  // Odd sizes and padded leading dimensions, to reach every edge path of the blocked kernels.
  const int64_t M = 37, N = 53, K = 29, pad = 3;
  for (const std::string& isa : perm::system_info().kernel_isas) {
    perm::set_kernel_isa(isa);
    const perm::cpu::KernelTable& kt = perm::cpu::kernels();
    ASSERT_EQ(std::string(kt.isa), isa);
    for (int layout = 0; layout < 8; ++layout) {
      const bool ta = layout & 1, tb = layout & 2, acc = layout & 4;
      const int64_t lda = (ta ? M : K) + pad, ldb = (tb ? K : N) + pad, ldc = N + pad;
      const auto A = random_vector(size_t((ta ? K : M) * lda), 1 + layout);
      const auto B = random_vector(size_t((tb ? N : K) * ldb), 11 + layout);
      auto C = random_vector(size_t(M * ldc), 21 + layout);
      const auto C0 = C;
      const float alpha = 0.75f;
      kt.sgemm(ta, tb, M, N, K, alpha, A.data(), lda, B.data(), ldb, C.data(), ldc, acc);
      for (int64_t i = 0; i < M; ++i)
        for (int64_t j = 0; j < ldc; ++j) {
          if (j >= N) {  // padding of C is never written
            ASSERT_EQ(C[size_t(i * ldc + j)], C0[size_t(i * ldc + j)]) << isa << " wrote C's padding";
            continue;
          }
          double ref = acc ? C0[size_t(i * ldc + j)] : 0.0;
          for (int64_t k = 0; k < K; ++k) ref += alpha * a_at(A, ta, lda, i, k) * b_at(B, tb, ldb, k, j);
          ASSERT_NEAR(C[size_t(i * ldc + j)], ref, 1e-5 * K) << isa << " layout ta=" << ta << " tb=" << tb
                                                              << " acc=" << acc << " at (" << i << ", " << j << ")";
        }
    }
    // K = 0: C = 0, or C unchanged when accumulating.
    std::vector<float> C(4, 5.f);
    kt.sgemm(false, false, 2, 2, 0, 1.f, nullptr, 1, nullptr, 2, C.data(), 2, true);
    EXPECT_EQ(C[3], 5.f) << isa;
    kt.sgemm(false, false, 2, 2, 0, 1.f, nullptr, 1, nullptr, 2, C.data(), 2, false);
    EXPECT_EQ(C[3], 0.f) << isa;
  }
}

TEST(CpuKernels, EverySetsSoftplusMatchesLibm) {
  KernelSetGuard guard;
  std::vector<float> x(1003);
  for (size_t i = 0; i < x.size(); ++i) x[i] = -40.f + 80.f * float(i) / float(x.size() - 1);
  for (const std::string& isa : perm::system_info().kernel_isas) {
    perm::set_kernel_isa(isa);
    std::vector<float> y(x.size());
    perm::cpu::kernels().softplus(x.data(), y.data(), int64_t(x.size()), 2.f);
    for (size_t i = 0; i < x.size(); ++i) {
      const double ref = 2.0 * (x[i] > 0 ? x[i] + std::log1p(std::exp(-double(x[i]))) : std::log1p(std::exp(double(x[i]))));
      ASSERT_NEAR(y[i], ref, 4e-7 * std::max(1.0, std::fabs(ref))) << isa << " at x = " << x[i];
    }
  }
}

// A layer gives the same result on every kernel set (within float rounding: the sets sum in other orders),
// and bit-identical results again when the first set is chosen back (the choice is the only state).
TEST(CpuKernels, AConvolutionAgreesAcrossKernelSets) {
  KernelSetGuard guard;
  nn_test::Rng rng(5);
  perm::nn::Conv2d conv(6, 10, 3);
  conv.init_normal(rng);
  const nn_test::Tensor x = nn_test::randn({2, 6, 17, 19}, rng);
  const auto isas = perm::system_info().kernel_isas;
  perm::set_kernel_isa(isas.front());
  const nn_test::Tensor ref = conv.forward(x).clone();
  for (const std::string& isa : isas) {
    perm::set_kernel_isa(isa);
    const nn_test::Tensor y = conv.forward(x);
    ASSERT_EQ(y.numel(), ref.numel());
    for (int64_t i = 0; i < y.numel(); ++i) ASSERT_NEAR(y[i], ref[i], 1e-5f) << isa << " at " << i;
  }
  perm::set_kernel_isa(isas.front());
  const nn_test::Tensor again = conv.forward(x);
  for (int64_t i = 0; i < again.numel(); ++i) ASSERT_EQ(again[i], ref[i]) << "the same set gave other bits at " << i;
}

TEST(CpuThreads, CgroupQuotaTextGivesCpusRoundedUpAndNoLimitOtherwise) {
  EXPECT_EQ(perm::cpus_from_cgroup_max("max 100000"), 0);
  EXPECT_EQ(perm::cpus_from_cgroup_max("200000 100000\n"), 2);
  EXPECT_EQ(perm::cpus_from_cgroup_max("150000 100000"), 2);  // 1.5 CPUs of quota: 2 threads
  EXPECT_EQ(perm::cpus_from_cgroup_max("50000 100000"), 1);
  EXPECT_EQ(perm::cpus_from_cgroup_max(""), 0);
  EXPECT_EQ(perm::cpus_from_cgroup_max("12x 100000"), 0);
  EXPECT_EQ(perm::cpus_from_cgroup_max("100000 0"), 0);
  EXPECT_EQ(perm::cpus_from_cgroup_max("-5 100000"), 0);
  const int n = perm::usable_cpus();
  EXPECT_GE(n, 1);
  EXPECT_LE(n, perm::affinity_cpus());
}

TEST(CpuThreads, TheSpinCountIsTheOneTheEnvironmentAskedFor) {
  // ctest runs this executable with OMP_WAIT_POLICY=PASSIVE: libgomp must then spin 0 times. Run by hand
  // without it, libgomp's default is 300 000.
  const char* policy = std::getenv("OMP_WAIT_POLICY");
  const long long spins = perm::omp_spin_count();
  if (spins < 0) GTEST_SKIP() << "not libgomp: the spin count cannot be read";
  if (policy && (std::string(policy) == "PASSIVE" || std::string(policy) == "passive")) {
    EXPECT_EQ(spins, 0);
  } else if (!policy && !std::getenv("GOMP_SPINCOUNT")) {
    EXPECT_GT(spins, 0);
  }
  EXPECT_EQ(perm::system_info().omp_spin_count, spins);
}

// The direct convolution (cpu::DirectConv, the AVX2 / AVX-512 sets) against a double-precision sum and against
// the im2col path, on shapes that reach its edges: rows narrower than two vectors and not a multiple of one,
// odd segment counts, padding wider than the kernel's reach, output-channel counts that leave a partial block,
// 1x1 with padding, 5x5, batches, the modulation's in_scale, and rows so wide that the sums go on over blocks of
// input channels. Then the same bits with 1 and 2 threads.
TEST(CpuKernels, EverySetsDirectConvolutionMatchesADoubleSumAndTheColumnsPath) {
  KernelSetGuard guard;
  namespace d = perm::nn::detail;
  const ConvCase cases[] = {{1, 3, 5, 16, 5, 3, 1, false},   {2, 4, 7, 17, 13, 3, 1, true},
                        {1, 6, 9, 33, 12, 3, 1, false},  {1, 2, 4, 40, 25, 5, 2, true},
                        {3, 5, 6, 31, 7, 1, 1, false},   {1, 7, 3, 20, 24, 3, 0, true},
                        {1, 16, 16, 16, 64, 3, 1, true}, {1, 2, 6, 19, 3, 3, 3, false},
                        {2, 400, 6, 200, 13, 3, 1, true}};  // wide rows: the sums go on over input-channel blocks
  bool ran_direct = false;
  for (const std::string& isa : perm::system_info().kernel_isas) {
    perm::set_kernel_isa(isa);
    const perm::cpu::KernelTable& kt = perm::cpu::kernels();
    for (const ConvCase& c : cases) {
      const d::ConvGeom g = d::ConvGeom::make(c.cin, c.h, c.w, c.cout, c.k, 1, c.pad);
      const std::string what = case_name(isa, c);
      const bool direct = kt.direct_conv && g.wo >= kt.direct_conv_lanes;
      ASSERT_EQ(d::conv_runs_direct(g), direct) << what;
      ran_direct = ran_direct || direct;
      if (direct && c.cin == 400) {
        EXPECT_GT(d::conv_direct_channel_blocks(g), 1) << what << ": meant to reach the channel-block path";
      }
      const auto x = random_vector(size_t(c.n) * c.cin * g.in_plane(), 3 + c.cin);
      const auto w = random_vector(size_t(c.cout) * size_t(g.K()), 5 + c.cout);
      auto s = random_vector(size_t(c.n) * c.cin, 7);
      const float* scale = c.scaled ? s.data() : nullptr;
      const size_t ny = size_t(c.n) * c.cout * size_t(g.P());
      std::vector<float> y(ny, 1e30f), cols(ny, 1e30f);
      d::conv_forward(g, c.n, x.data(), w.data(), y.data(), scale);
      d::conv_forward_columns(g, c.n, x.data(), w.data(), cols.data(), scale);
      for (int b = 0; b < c.n; ++b)
        for (int co = 0; co < c.cout; ++co)
          for (int oy = 0; oy < g.ho; ++oy)
            for (int ox = 0; ox < g.wo; ++ox) {
              double ref = 0, mag = 0;
              for (int ci = 0; ci < c.cin; ++ci)
                for (int ky = 0; ky < c.k; ++ky)
                  for (int kx = 0; kx < c.k; ++kx) {
                    const int iy = oy + ky - c.pad, ix = ox + kx - c.pad;
                    if (iy < 0 || iy >= c.h || ix < 0 || ix >= c.w) continue;
                    double v = x[size_t(((int64_t(b) * c.cin + ci) * c.h + iy) * c.w + ix)];
                    if (scale) v = double(float(v) * scale[size_t(b * c.cin + ci)]);
                    const double p = v * w[size_t(int64_t(co) * g.K() + (ci * c.k + ky) * c.k + kx)];
                    ref += p, mag += std::fabs(p);
                  }
              const size_t i = size_t(((int64_t(b) * c.cout + co) * g.ho + oy) * g.wo + ox);
              ASSERT_NEAR(y[i], ref, 1e-6 * mag + 1e-30) << what << " at (" << b << ", " << co << ", " << oy << ", " << ox << ")";
              ASSERT_NEAR(cols[i], ref, 1e-6 * mag + 1e-30) << what << " (columns)";
            }
      // Bands of rows are tiles of fixed size: 1 and 2 threads give the same bits.
      const auto [y1, y2] = at_1_and_2_threads(std::vector<float>(ny), [&](float* out) {
        d::conv_forward(g, c.n, x.data(), w.data(), out, scale);
      });
      ASSERT_TRUE(same_bits(y1, y2)) << what << ": 1 and 2 threads differ";
    }
  }
  if (cpu_has_avx2()) {
    EXPECT_TRUE(ran_direct) << "a CPU with AVX2 never ran the direct convolution";
  }
}

// The data gradient of a stride-1 convolution runs as the direct convolution of gy with the kernel turned by 180°
// (conv_adjoint_geom) where that applies: on edge shapes (pads 0..k-1, channel-block sums, 5x5) every kernel set
// equals a double sum of the scatter definition and the GEMM + col2im path; 1 and 2 threads give the same bits;
// pads beyond k - 1 and narrow images keep the columns.
TEST(CpuKernels, EverySetsDirectBackwardDataMatchesADoubleSumAndTheColumnsPath) {
  KernelSetGuard guard;
  namespace d = perm::nn::detail;
  const ConvCase cases[] = {{1, 3, 5, 16, 5, 3, 1},  {2, 4, 7, 17, 13, 3, 1},  {1, 6, 9, 33, 12, 3, 0},
                        {1, 2, 4, 40, 25, 5, 2}, {1, 3, 6, 20, 4, 5, 4},   {1, 5, 6, 31, 7, 1, 1},
                        {2, 13, 6, 200, 400, 3, 1}, {1, 4, 8, 8, 6, 3, 1}};
  bool ran_direct = false;
  for (const std::string& isa : perm::system_info().kernel_isas) {
    perm::set_kernel_isa(isa);
    const perm::cpu::KernelTable& kt = perm::cpu::kernels();
    for (const ConvCase& c : cases) {
      const d::ConvGeom g = d::ConvGeom::make(c.cin, c.h, c.w, c.cout, c.k, 1, c.pad);
      const std::string what = case_name(isa, c);
      const bool direct = kt.direct_conv && c.pad <= c.k - 1 && c.w >= kt.direct_conv_lanes;
      ASSERT_EQ(d::conv_backward_runs_direct(g), direct) << what;
      ran_direct = ran_direct || direct;
      if (direct) {
        ASSERT_EQ(d::conv_adjoint_geom(g).ho, c.h) << what;
        ASSERT_EQ(d::conv_adjoint_geom(g).wo, c.w) << what;
      }
      if (direct && c.cout == 400) {
        EXPECT_GT(d::conv_direct_channel_blocks(d::conv_adjoint_geom(g)), 1) << what << ": meant to block channels";
      }
      const auto gy = random_vector(size_t(c.n) * c.cout * size_t(g.P()), 3 + c.cout);
      const auto w = random_vector(size_t(c.cout) * size_t(g.K()), 5 + c.cin);
      const size_t nx = size_t(c.n) * c.cin * size_t(g.in_plane());
      std::vector<float> gx(nx, 1e30f), cols(nx, 1e30f);
      d::conv_backward_data(g, c.n, gy.data(), w.data(), gx.data());
      d::conv_backward_data_columns(g, c.n, gy.data(), w.data(), cols.data());
      std::vector<double> ref(nx, 0.0), mag(nx, 0.0);
      for (int b = 0; b < c.n; ++b)
        for (int co = 0; co < c.cout; ++co)
          for (int oy = 0; oy < g.ho; ++oy)
            for (int ox = 0; ox < g.wo; ++ox) {
              const double v = gy[size_t(((int64_t(b) * c.cout + co) * g.ho + oy) * g.wo + ox)];
              for (int ci = 0; ci < c.cin; ++ci)
                for (int ky = 0; ky < c.k; ++ky)
                  for (int kx = 0; kx < c.k; ++kx) {
                    const int iy = oy + ky - c.pad, ix = ox + kx - c.pad;
                    if (iy < 0 || iy >= c.h || ix < 0 || ix >= c.w) continue;
                    const double p = v * w[size_t(int64_t(co) * g.K() + (ci * c.k + ky) * c.k + kx)];
                    const size_t i = size_t(((int64_t(b) * c.cin + ci) * c.h + iy) * c.w + ix);
                    ref[i] += p, mag[i] += std::fabs(p);
                  }
            }
      for (size_t i = 0; i < nx; ++i) {
        ASSERT_NEAR(gx[i], ref[i], 1e-6 * mag[i] + 1e-30) << what << " at " << i;
        ASSERT_NEAR(cols[i], ref[i], 1e-6 * mag[i] + 1e-30) << what << " (columns) at " << i;
      }
      const auto [g1, g2] = at_1_and_2_threads(std::vector<float>(nx), [&](float* out) {
        d::conv_backward_data(g, c.n, gy.data(), w.data(), out);
      });
      ASSERT_TRUE(same_bits(g1, g2)) << what << ": 1 and 2 threads differ";
    }
  }
  if (cpu_has_avx2()) {
    EXPECT_TRUE(ran_direct) << "a CPU with AVX2 never ran the direct backward";
  }
}

// The weight gradient of a stride-1 convolution through the kernel set's direct weight gradient where it applies
// (few channels, wide rows): on edge shapes (rows not whole vectors, bands, channel blocks, 5x5, pad 0 and 2) it
// adds to what the buffer held the same sums as a double sum of the definition and the im2col + GEMM path; 1 and 2
// threads give the same bits; many channels or narrow rows keep the GEMM.
TEST(CpuKernels, EverySetsDirectWeightGradientMatchesADoubleSumAndTheColumnsPath) {
  KernelSetGuard guard;
  namespace d = perm::nn::detail;
  const ConvCase cases[] = {{1, 3, 5, 64, 5, 3, 1},  {2, 4, 7, 70, 13, 3, 1}, {1, 6, 9, 97, 12, 3, 0},
                        {1, 2, 4, 80, 25, 5, 2}, {2, 16, 40, 64, 16, 3, 1}, {1, 3, 6, 20, 4, 3, 1},
                        {1, 65, 4, 64, 3, 3, 1}, {2, 60, 3, 300, 7, 3, 1},
                        {1, 64, 3, 2000, 5, 3, 1}};  // wide rows: the band in input-channel blocks
  bool ran_direct = false;
  for (const std::string& isa : perm::system_info().kernel_isas) {
    perm::set_kernel_isa(isa);
    const perm::cpu::KernelTable& kt = perm::cpu::kernels();
    for (const ConvCase& c : cases) {
      const d::ConvGeom g = d::ConvGeom::make(c.cin, c.h, c.w, c.cout, c.k, 1, c.pad);
      const std::string what = case_name(isa, c);
      const bool direct = kt.direct_conv_weight && std::max(c.cin, c.cout) <= 64 && g.wo >= 64;
      ASSERT_EQ(d::conv_weight_runs_direct(g), direct) << what;
      ran_direct = ran_direct || direct;
      if (direct && c.w == 2000) {
        EXPECT_GT(d::conv_direct_channel_blocks(g), 1) << what << ": meant to reach the channel-block path";
      }
      const auto x = random_vector(size_t(c.n) * c.cin * size_t(g.in_plane()), 3 + c.cin);
      const auto gy = random_vector(size_t(c.n) * c.cout * size_t(g.P()), 5 + c.cout);
      const auto start = random_vector(size_t(c.cout) * size_t(g.K()), 9);  // the sums add to what was there
      std::vector<float> gw = start, cols = start;
      d::conv_backward_weight(g, c.n, x.data(), gy.data(), gw.data());
      d::conv_backward_weight_columns(g, c.n, x.data(), gy.data(), cols.data());
      for (int co = 0; co < c.cout; ++co)
        for (int ci = 0; ci < c.cin; ++ci)
          for (int ky = 0; ky < c.k; ++ky)
            for (int kx = 0; kx < c.k; ++kx) {
              double ref = 0, mag = 0;
              for (int b = 0; b < c.n; ++b)
                for (int oy = 0; oy < g.ho; ++oy)
                  for (int ox = 0; ox < g.wo; ++ox) {
                    const int iy = oy + ky - c.pad, ix = ox + kx - c.pad;
                    if (iy < 0 || iy >= c.h || ix < 0 || ix >= c.w) continue;
                    const double p = double(gy[size_t(((int64_t(b) * c.cout + co) * g.ho + oy) * g.wo + ox)]) *
                                     x[size_t(((int64_t(b) * c.cin + ci) * c.h + iy) * c.w + ix)];
                    ref += p, mag += std::fabs(p);
                  }
              const size_t i = size_t(int64_t(co) * g.K() + (ci * c.k + ky) * c.k + kx);
              ref += start[i], mag += std::fabs(start[i]);
              ASSERT_NEAR(gw[i], ref, 1e-6 * mag + 1e-30) << what << " at " << i;
              ASSERT_NEAR(cols[i], ref, 1e-6 * mag + 1e-30) << what << " (columns) at " << i;
            }
      const auto [g1, g2] = at_1_and_2_threads(start, [&](float* out) {
        d::conv_backward_weight(g, c.n, x.data(), gy.data(), out);
      });
      ASSERT_TRUE(same_bits(g1, g2)) << what << ": 1 and 2 threads differ";
    }
  }
  if (cpu_has_avx2()) {
    EXPECT_TRUE(ran_direct) << "a CPU with AVX2 never ran the direct weight gradient";
  }
}

namespace {
// bfloat16 to nearest even, as the bf16 kernels round (finite inputs).
double to_bf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  u = (u + 0x7fffu + ((u >> 16) & 1u)) & 0xffff0000u;
  float r;
  std::memcpy(&r, &u, 4);
  return r;
}
}  // namespace

// The bfloat16 direct convolution (cpu::Bf16KernelTable, CPUs with AVX512-BF16): on the same edge shapes, odd
// channel counts (the last pair half empty) included, it equals a double sum of the bf16-rounded inputs and
// weights (the modulation applied in float32 first), and it is not the float32 result; it runs only in its
// scope, with grad mode off; 1 and 2 threads give the same bits.
TEST(CpuKernels, Bf16DirectConvolutionSumsTheBf16RoundedInputsAndRunsOnlyInItsScope) {
  namespace d = perm::nn::detail;
  if (!perm::cpu::bf16_kernels()) {
    EXPECT_FALSE(perm::nn::bf16_convolutions_available());
    GTEST_SKIP() << "this CPU (or kernel set) has no AVX512-BF16";
  }
  EXPECT_TRUE(perm::nn::bf16_convolutions_available());
  const ConvCase cases[] = {{1, 3, 5, 16, 5, 3, 1, false},   {2, 4, 7, 17, 13, 3, 1, true},
                        {1, 7, 9, 33, 12, 3, 1, false},  {1, 2, 4, 40, 25, 5, 2, true},
                        {1, 1, 3, 20, 24, 3, 0, true},   {1, 16, 16, 16, 64, 3, 1, true},
                        {2, 401, 6, 200, 13, 3, 1, true}};  // wide rows: the sums go on over blocks of pairs
  const perm::nn::NoGrad no_grad;
  for (const ConvCase& c : cases) {
    const d::ConvGeom g = d::ConvGeom::make(c.cin, c.h, c.w, c.cout, c.k, 1, c.pad);
    const std::string what = case_name("bf16", c);
    ASSERT_TRUE(d::conv_runs_direct(g)) << what;
    const auto x = random_vector(size_t(c.n) * c.cin * g.in_plane(), 3 + c.cin);
    const auto w = random_vector(size_t(c.cout) * size_t(g.K()), 5 + c.cout);
    auto s = random_vector(size_t(c.n) * c.cin, 7);
    const float* scale = c.scaled ? s.data() : nullptr;
    const size_t ny = size_t(c.n) * c.cout * size_t(g.P());
    std::vector<float> y(ny, 1e30f), f32(ny, 1e30f);
    EXPECT_FALSE(d::conv_runs_bf16(g)) << "off outside its scope";
    d::conv_forward(g, c.n, x.data(), w.data(), f32.data(), scale);
    {
      const perm::nn::Bf16Convolutions bf16(true);
      ASSERT_TRUE(d::conv_runs_bf16(g)) << what;
      {
        const perm::nn::GradMode grad(true);
        EXPECT_FALSE(d::conv_runs_bf16(g)) << "never in grad mode";
      }
      d::conv_forward(g, c.n, x.data(), w.data(), y.data(), scale);
    }
    double differ = 0;
    for (int b = 0; b < c.n; ++b)
      for (int co = 0; co < c.cout; ++co)
        for (int oy = 0; oy < g.ho; ++oy)
          for (int ox = 0; ox < g.wo; ++ox) {
            double ref = 0, mag = 0;
            for (int ci = 0; ci < c.cin; ++ci)
              for (int ky = 0; ky < c.k; ++ky)
                for (int kx = 0; kx < c.k; ++kx) {
                  const int iy = oy + ky - c.pad, ix = ox + kx - c.pad;
                  if (iy < 0 || iy >= c.h || ix < 0 || ix >= c.w) continue;
                  float v = x[size_t(((int64_t(b) * c.cin + ci) * c.h + iy) * c.w + ix)];
                  if (scale) v = v * scale[size_t(b * c.cin + ci)];
                  const double p = to_bf16(v) * to_bf16(w[size_t(int64_t(co) * g.K() + (ci * c.k + ky) * c.k + kx)]);
                  ref += p, mag += std::fabs(p);
                }
            const size_t i = size_t(((int64_t(b) * c.cout + co) * g.ho + oy) * g.wo + ox);
            ASSERT_NEAR(y[i], ref, 1e-6 * mag + 1e-30) << what << " at (" << b << ", " << co << ", " << oy << ", " << ox << ")";
            differ = std::max(differ, std::fabs(double(y[i]) - f32[i]));
          }
    EXPECT_GT(differ, 0.0) << what << ": the bf16 result equals the float32 one (did it run?)";
    const perm::nn::Bf16Convolutions bf16(true);
    const auto [y1, y2] = at_1_and_2_threads(std::vector<float>(ny), [&](float* out) {
      d::conv_forward(g, c.n, x.data(), w.data(), out, scale);
    });
    ASSERT_TRUE(same_bits(y1, y2)) << what << ": 1 and 2 threads differ";
    ASSERT_TRUE(same_bits(y1, y)) << what << ": not the same bits again";
  }
}
