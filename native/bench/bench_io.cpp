// Hair file throughput: write and read a 100k-strand x 100-point groom in every format.
// Counters: MB/s (file bytes per second) and strands/s. Files go to $TMPDIR (default /tmp) and are removed.
//   perm_bench_io                         all formats, 100k strands
//   perm_bench_io --benchmark_filter=Read  reads only
#include <benchmark/benchmark.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>

#include "perm/io.h"
#include "bench_main.h"

namespace {

constexpr size_t kStrands = 100000, kPoints = 100;

// A wavy groom in metres: deterministic, no two floats alike, so text formats write realistic digits.
const perm::Strands& groom() {
  static const perm::Strands s = [] {
    perm::Strands g = perm::Strands::uniform(kStrands, kPoints);
    for (size_t c = 0; c < kStrands; ++c) {
      const float a = 0.0003f * float(c), r = 0.09f + 0.00000013f * float(c);
      for (size_t i = 0; i < kPoints; ++i) {
        float* p = g.points.data() + 3 * (c * kPoints + i);
        const float t = float(i) / float(kPoints - 1);
        p[0] = r * std::cos(a) + 0.01f * std::sin(20.0f * t + a);
        p[1] = r * std::sin(a) + 0.01f * std::cos(17.0f * t);
        p[2] = 1.6f - 0.3f * t;
      }
    }
    return g;
  }();
  return s;
}

std::string temp_path(const char* ext) {
  const char* dir = std::getenv("TMPDIR");
  return (std::filesystem::path(dir ? dir : "/tmp") / (std::string("perm_bench_io.") + ext)).string();
}

void set_counters(benchmark::State& state, size_t bytes) {
  state.counters["MB/s"] = benchmark::Counter(double(bytes) * 1e-6, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["strands/s"] = benchmark::Counter(double(kStrands), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["file_MB"] = double(bytes) * 1e-6;
}

void BM_Write(benchmark::State& state, const char* ext, bool ascii) {
  const perm::Strands& s = groom();
  const std::string path = temp_path(ext);
  perm::WriteOptions o;
  o.ascii = ascii;
  for (auto _ : state) perm::write_hair(path, s, o);
  set_counters(state, size_t(std::filesystem::file_size(path)));
  std::filesystem::remove(path);
}

void BM_Read(benchmark::State& state, const char* ext, bool ascii) {
  const std::string path = temp_path(ext);
  perm::WriteOptions o;
  o.ascii = ascii;
  perm::write_hair(path, groom(), o);
  const size_t bytes = size_t(std::filesystem::file_size(path));
  for (auto _ : state) {
    perm::Strands s = perm::read_hair(path);
    benchmark::DoNotOptimize(s.points.data());
    if (s.num_strands() != kStrands) state.SkipWithError("wrong strand count read back");
  }
  set_counters(state, bytes);
  std::filesystem::remove(path);
}

}  // namespace

BENCHMARK_CAPTURE(BM_Write, data, "data", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Read, data, "data", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Write, hair, "hair", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Read, hair, "hair", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Write, ply_binary, "ply", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Read, ply_binary, "ply", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Write, ply_ascii, "ply", true)->Unit(benchmark::kMillisecond)->Iterations(1);
BENCHMARK_CAPTURE(BM_Read, ply_ascii, "ply", true)->Unit(benchmark::kMillisecond)->Iterations(1);
BENCHMARK_CAPTURE(BM_Write, obj, "obj", false)->Unit(benchmark::kMillisecond)->Iterations(1);
BENCHMARK_CAPTURE(BM_Read, obj, "obj", false)->Unit(benchmark::kMillisecond)->Iterations(1);
BENCHMARK_CAPTURE(BM_Write, bin, "bin", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Read, bin, "bin", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Write, npy, "npy", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Read, npy, "npy", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Write, npz, "npz", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Read, npz, "npz", false)->Unit(benchmark::kMillisecond)->MinTime(1.0);
BENCHMARK_CAPTURE(BM_Write, usda, "usda", false)->Unit(benchmark::kMillisecond)->Iterations(1);
BENCHMARK_CAPTURE(BM_Read, usda, "usda", false)->Unit(benchmark::kMillisecond)->Iterations(1);

PERM_BENCHMARK_MAIN()
