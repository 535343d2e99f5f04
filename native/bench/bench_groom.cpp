// Groom engine throughput: growing styles on our head (strands/s, points/s) and one full 256x256
// geometry texture per style (the target: <= 0.5 s per style on 2 cores), over a fixed set of
// prior styles so every run measures the same mix.
//   perm_bench_groom [--benchmark_filter=...]
#include <benchmark/benchmark.h>
#include <omp.h>

#include <memory>

#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/scalp.h"
#include "perm/texture.h"
#include "bench_main.h"

using namespace perm;

namespace {

struct Fixture {
  Head head = Head::load(std::string(PERM_ASSETS_DIR) + "/head");
  groom::Environment env = groom::head_environment(head);
  RootSet roots = head.sample_roots(10000, 1);
  TexelRoots texels = texel_roots(head, 256);
  StrandCodec codec;
  Fixture() {
    // A codec fitted on a few grooms: texture time includes a real encode.
    CodecFitter fit;
    for (uint64_t s = 0; s < 4; ++s) fit.add(groom::grow(groom::sample_style(s), env, roots, {}));
    codec = fit.finish(64);
  }
};

Fixture& fixture() {
  static Fixture f;
  return f;
}

constexpr int kStyles = 16;

void BM_Grow10k(benchmark::State& state) {
  Fixture& f = fixture();
  int k = 0;
  for (auto _ : state) {
    const Strands s = groom::grow(groom::sample_style(uint64_t(k++ % kStyles)), f.env, f.roots, {});
    benchmark::DoNotOptimize(s.points.data());
  }
  state.counters["strands_per_s"] = benchmark::Counter(double(f.roots.size()), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["points_per_s"] =
      benchmark::Counter(double(f.roots.size()) * 100, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["threads"] = omp_get_max_threads();
}
BENCHMARK(BM_Grow10k)->Unit(benchmark::kMillisecond)->Iterations(kStyles)->UseRealTime();

void BM_Texture256(benchmark::State& state) {
  Fixture& f = fixture();
  int k = 0;
  for (auto _ : state) {
    const GeometryTexture t = groom::groom_texture(groom::sample_style(uint64_t(k++ % kStyles)), f.env, f.texels, f.codec);
    benchmark::DoNotOptimize(t.coeffs.data());
  }
  state.counters["styles_per_s"] = benchmark::Counter(1.0, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["texel_strands"] = double(f.texels.num_valid());
  state.counters["points_per_s"] =
      benchmark::Counter(double(f.texels.num_valid()) * 100, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_Texture256)->Unit(benchmark::kMillisecond)->Iterations(kStyles)->UseRealTime();

}  // namespace

PERM_BENCHMARK_MAIN()
