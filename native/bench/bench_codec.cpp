// Codec throughput: encode and decode of 100k strands at 64 coefficients, in strands/s, beside the
// machine's measured bounds (a large Eigen float GEMM's GFLOP/s -> decode FLOPs per strand, and the
// write bandwidth -> 1.2 KB of output per strand).
//   perm_bench_codec [--benchmark_filter=...]
#include <benchmark/benchmark.h>
#include <omp.h>

#include <Eigen/Dense>
#include <cstring>
#include <random>

#include "perm/codec.h"
#include "bench_main.h"

using namespace perm;

namespace {

constexpr size_t kBatch = 100000;
constexpr double kDecodeFlops = 2.0 * kMaxCoeffs * kSpatialSize;  // per strand (the GEMM; root add ~600 more)
constexpr double kStrandBytes = 3.0 * kStrandSamples * sizeof(float);

// A codec with a random orthonormal basis: speed does not depend on the basis values.
const StrandCodec& codec() {
  static const StrandCodec c = [] {
    std::mt19937 rng(1);
    std::normal_distribution<double> g(0.0, 1.0);
    Eigen::MatrixXd A(kFeatureSize, kMaxCoeffs);
    for (int i = 0; i < A.size(); ++i) A.data()[i] = g(rng);
    const Eigen::MatrixXd Q =
        Eigen::HouseholderQR<Eigen::MatrixXd>(A).householderQ() * Eigen::MatrixXd::Identity(kFeatureSize, kMaxCoeffs);
    std::vector<float> basis(size_t(kMaxCoeffs) * kFeatureSize), mean(kFeatureSize);
    for (int k = 0; k < kMaxCoeffs; ++k)
      for (int j = 0; j < kFeatureSize; ++j) basis[size_t(k * kFeatureSize + j)] = float(Q(j, k));
    for (auto& m : mean) m = float(0.01 * g(rng));
    return StrandCodec(mean, basis, {});
  }();
  return c;
}

RowMatrixXf random_matrix(size_t rows, int cols, float scale) {
  std::mt19937 rng(2);
  std::normal_distribution<float> g(0.0f, scale);
  RowMatrixXf m(Eigen::Index(rows), cols);
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = g(rng);
  return m;
}

void BM_Decode(benchmark::State& state) {
  const RowMatrixXf coeffs = random_matrix(kBatch, kMaxCoeffs, 0.05f);
  const RowMatrixXf roots = random_matrix(kBatch, 3, 0.1f);
  std::vector<float> out(kBatch * 3 * kStrandSamples);
  for (auto _ : state) {
    codec().decode_into(coeffs.data(), kMaxCoeffs, kBatch, kMaxCoeffs, roots.data(), out.data());
    benchmark::DoNotOptimize(out.data());
    benchmark::ClobberMemory();
  }
  state.counters["strands_per_s"] = benchmark::Counter(double(kBatch), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["GFLOP_per_s"] =
      benchmark::Counter(double(kBatch) * kDecodeFlops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["threads"] = omp_get_max_threads();
}
BENCHMARK(BM_Decode)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(1.0);

// Decode into a new Strands object: what a caller of decode() pays, 120 MB allocation included. On VMs
// where first-touch page faults are slow (measured ~110 MB/s on the Firecracker dev machines) this is
// dominated by the allocation, not by the codec; reuse buffers with decode_into() in hot loops.
void BM_DecodeStrands(benchmark::State& state) {
  const RowMatrixXf coeffs = random_matrix(kBatch, kMaxCoeffs, 0.05f);
  const RowMatrixXf roots = random_matrix(kBatch, 3, 0.1f);
  for (auto _ : state) {
    Strands s = codec().decode(coeffs, roots);
    benchmark::DoNotOptimize(s.points.data());
  }
  state.counters["strands_per_s"] = benchmark::Counter(double(kBatch), benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_DecodeStrands)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(1.0);

// Streaming PCA fit: features (FFT) + float64 second moments, per strand.
void BM_FitAdd(benchmark::State& state) {
  const size_t n = 20000;
  const RowMatrixXf coeffs = random_matrix(n, kMaxCoeffs, 0.05f);
  const RowMatrixXf roots = random_matrix(n, 3, 0.1f);
  const Strands s = codec().decode(coeffs, roots);
  for (auto _ : state) {
    CodecFitter fit;
    fit.add(s);
    benchmark::DoNotOptimize(fit.num_strands());
  }
  state.counters["strands_per_s"] = benchmark::Counter(double(n), benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_FitAdd)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(1.0);

void BM_Encode(benchmark::State& state) {
  const RowMatrixXf coeffs = random_matrix(kBatch, kMaxCoeffs, 0.05f);
  const RowMatrixXf roots = random_matrix(kBatch, 3, 0.1f);
  const Strands s = codec().decode(coeffs, roots);
  for (auto _ : state) {
    RowMatrixXf c = codec().encode(s);
    benchmark::DoNotOptimize(c.data());
  }
  state.counters["strands_per_s"] = benchmark::Counter(double(kBatch), benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_Encode)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(1.0);

// Arithmetic bound: a 2048^3 float GEMM (Eigen, all OpenMP threads).
void BM_GemmBound(benchmark::State& state) {
  const int n = 2048;
  const Eigen::MatrixXf A = Eigen::MatrixXf::Random(n, n), B = Eigen::MatrixXf::Random(n, n);
  Eigen::MatrixXf C(n, n);
  for (auto _ : state) {
    C.noalias() = A * B;
    benchmark::DoNotOptimize(C.data());
  }
  const double flops = 2.0 * n * n * double(n);
  state.counters["GFLOP_per_s"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["decode_bound_strands_per_s"] =
      benchmark::Counter(flops / kDecodeFlops, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_GemmBound)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(1.0);

// Memory bound: writing 120 MB (the decode output of 100k strands) in parallel.
void BM_WriteBound(benchmark::State& state) {
  std::vector<float> out(kBatch * 3 * kStrandSamples, 1.0f);
  const long n = long(out.size());
  for (auto _ : state) {
    float v = float(state.iterations());
#pragma omp parallel for schedule(static)
    for (long i = 0; i < n; ++i) out[size_t(i)] = v;
    benchmark::DoNotOptimize(out.data());
    benchmark::ClobberMemory();
  }
  state.counters["GB_per_s"] =
      benchmark::Counter(double(n) * sizeof(float) * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["write_bound_strands_per_s"] =
      benchmark::Counter(double(n) * sizeof(float) / kStrandBytes, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_WriteBound)->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(1.0);

}  // namespace

PERM_BENCHMARK_MAIN()
