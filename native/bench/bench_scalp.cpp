// Scalp benchmarks: rays/s (random rays from outside toward the head), roots/s for uv -> 3D (ray cast from
// the centroid), closest-point queries/s, exact signed distance/s, SDF-grid lookups/s and SDF-grid builds
// (SdfGrid::build and the reference build_exact) for our head and a 120 000-triangle version of it.
// `perm_bench_scalp --sdf-first-use[=exact]` instead times, in this fresh process, loading our head and its
// first Head::sdf_grid() (or a first build_exact on the same grid) and prints the seconds.
#include <benchmark/benchmark.h>

#include <chrono>
#include <cstdio>
#include <cstring>
#include <map>
#include <random>
#include <utility>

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

// Every triangle split in four at its edge midpoints: the same surface with 4x the triangles.
perm::Mesh split_in_four(const perm::Mesh& m) {
  perm::Mesh out;
  out.vertices = m.vertices;
  std::map<std::pair<int32_t, int32_t>, int32_t> mid;
  auto midpoint = [&](int32_t a, int32_t b) {
    const auto key = std::make_pair(std::min(a, b), std::max(a, b));
    const auto it = mid.find(key);
    if (it != mid.end()) return it->second;
    const int32_t id = int32_t(out.vertices.size() / 3);
    for (int k = 0; k < 3; ++k) out.vertices.push_back(0.5f * (m.vertices[3 * size_t(a) + k] + m.vertices[3 * size_t(b) + k]));
    mid.emplace(key, id);
    return id;
  };
  for (size_t f = 0; f < m.num_faces(); ++f) {
    const int32_t a = m.faces[3 * f], b = m.faces[3 * f + 1], c = m.faces[3 * f + 2];
    const int32_t ab = midpoint(a, b), bc = midpoint(b, c), ca = midpoint(c, a);
    for (int32_t v : {a, ab, ca, ab, b, bc, ca, bc, c, ab, bc, ca}) out.faces.push_back(v);
  }
  return out;
}

// range 0: our head (30 000 triangles); 1: split in four (120 000).
const perm::MeshBVH& test_bvh(int64_t which) {
  static const perm::MeshBVH fine(split_in_four(head().mesh()));
  return which == 0 ? head().bvh() : fine;
}

// Head::sdf_grid's grid: the mesh box + 2 cm, 4 mm cells.
void head_grid_bounds(const perm::MeshBVH& bvh, float* lo, float* hi) {
  for (int k = 0; k < 3; ++k) {
    lo[k] = bvh.bounds_min()[k] - 0.02f;
    hi[k] = bvh.bounds_max()[k] + 0.02f;
  }
}

template <bool Exact>
void BM_SdfGridBuild(benchmark::State& state) {
  const perm::MeshBVH& bvh = test_bvh(state.range(0));
  float lo[3], hi[3];
  head_grid_bounds(bvh, lo, hi);
  size_t points = 0;
  for (auto _ : state) {
    const perm::SdfGrid g = Exact ? perm::SdfGrid::build_exact(bvh, lo, hi, 0.004f) : perm::SdfGrid::build(bvh, lo, hi, 0.004f);
    points = g.values.size();
    benchmark::DoNotOptimize(g.values.data());
  }
  state.counters["triangles"] = double(bvh.num_faces());
  state.counters["points"] = double(points);
}

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// The first SDF grid of a fresh process (what the add-on pays on a head's first lookup).
int sdf_first_use(bool exact) {
  const auto t0 = std::chrono::steady_clock::now();
  const perm::Head h = perm::Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  const double load = seconds_since(t0);
  const auto t1 = std::chrono::steady_clock::now();
  size_t points = 0;
  if (exact) {
    float lo[3], hi[3];
    head_grid_bounds(h.bvh(), lo, hi);
    points = perm::SdfGrid::build_exact(h.bvh(), lo, hi, 0.004f).values.size();
  } else {
    points = h.sdf_grid().values.size();
  }
  std::printf("first use in a fresh process: head load %.3f s, first %s %.3f s (%zu points)\n", load,
              exact ? "SdfGrid::build_exact" : "Head::sdf_grid", seconds_since(t1), points);
  return 0;
}

}  // namespace

BENCHMARK(BM_Raycast)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_UvToPoints)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_ClosestPoint)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_SignedDistanceExact)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_SdfGridLookup)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK_TEMPLATE(BM_SdfGridBuild, false)->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK_TEMPLATE(BM_SdfGridBuild, true)->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond)->UseRealTime();

int main(int argc, char** argv) {
  perm::exec_with_omp_defaults(argv);  // passive OpenMP waits unless OMP_WAIT_POLICY is set (perm/system.h)
  for (int i = 1; i < argc; ++i) {
    if (std::strcmp(argv[i], "--sdf-first-use") == 0) return sdf_first_use(false);
    if (std::strcmp(argv[i], "--sdf-first-use=exact") == 0) return sdf_first_use(true);
  }
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
