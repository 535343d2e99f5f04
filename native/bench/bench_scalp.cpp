// Scalp benchmarks: rays/s (random rays from outside toward the head), roots/s for uv -> 3D (ray cast from
// the centroid), closest-point queries/s, exact signed distance/s and SDF-grid lookups/s.
#include <benchmark/benchmark.h>

#include <random>

#include "perm/scalp.h"
#include "bench_main.h"

namespace {

const perm::Head& head() {
  static const perm::Head h = perm::Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  return h;
}

std::vector<float> random_points(size_t n, float half, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-half, half);
  std::vector<float> p(n * 3);
  for (auto& x : p) x = u(rng);
  return p;
}

void BM_Raycast(benchmark::State& state) {
  const size_t n = 100000;
  std::vector<float> o = random_points(n, 0.4f, 1), d(n * 3);
  for (size_t i = 0; i < n * 3; ++i) d[i] = -o[i] + (i % 3 == 2 ? 0.0f : 0.02f);  // aim near the centre
  std::vector<perm::RayHit> hits(n);
  for (auto _ : state) {
    head().bvh().raycast(o.data(), d.data(), n, hits.data());
    benchmark::DoNotOptimize(hits.data());
  }
  state.counters["rays/s"] = benchmark::Counter(double(n) * state.iterations(), benchmark::Counter::kIsRate);
}

void BM_UvToPoints(benchmark::State& state) {
  const perm::Head& h = head();
  const size_t n = 65536;
  std::vector<float> uvh(n * 2), uv(n * 2), xyz(n * 3);
  for (size_t i = 0; i < n; ++i) { uvh[2 * i] = float(i % 256) / 255; uvh[2 * i + 1] = float(i / 256) / 255; }
  perm::unrescale_uv(uvh.data(), n, h.scalp_bounds(), uv.data());
  std::vector<uint8_t> hit(n);
  for (auto _ : state) {
    h.uv_to_points(uv.data(), n, xyz.data(), hit.data());
    benchmark::DoNotOptimize(xyz.data());
  }
  state.counters["roots/s"] = benchmark::Counter(double(n) * state.iterations(), benchmark::Counter::kIsRate);
}

void BM_ClosestPoint(benchmark::State& state) {
  const size_t n = 20000;
  std::vector<float> p = random_points(n, 0.15f, 2);
  for (auto _ : state) {
    float acc = 0;
#pragma omp parallel for reduction(+ : acc) schedule(dynamic, 256)
    for (long long i = 0; i < (long long)n; ++i) acc += head().bvh().closest_point(&p[3 * i]).distance;
    benchmark::DoNotOptimize(acc);
  }
  state.counters["queries/s"] = benchmark::Counter(double(n) * state.iterations(), benchmark::Counter::kIsRate);
}

void BM_SignedDistanceExact(benchmark::State& state) {
  const size_t n = 20000;
  std::vector<float> p = random_points(n, 0.15f, 3), out(n);
  for (auto _ : state) {
    head().bvh().signed_distance(p.data(), n, out.data());
    benchmark::DoNotOptimize(out.data());
  }
  state.counters["queries/s"] = benchmark::Counter(double(n) * state.iterations(), benchmark::Counter::kIsRate);
}

void BM_SdfGridLookup(benchmark::State& state) {
  const perm::SdfGrid& g = head().sdf_grid();
  const size_t n = 1000000;
  std::vector<float> p = random_points(n, 0.15f, 4), out(n), grad(n * 3);
  for (auto _ : state) {
    g.sample(p.data(), n, out.data(), grad.data());
    benchmark::DoNotOptimize(out.data());
  }
  state.counters["lookups/s"] = benchmark::Counter(double(n) * state.iterations(), benchmark::Counter::kIsRate);
}

}  // namespace

BENCHMARK(BM_Raycast)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_UvToPoints)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_ClosestPoint)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_SignedDistanceExact)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_SdfGridLookup)->Unit(benchmark::kMillisecond)->UseRealTime();
PERM_BENCHMARK_MAIN()
