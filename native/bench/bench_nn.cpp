// nn benchmarks: the machine's float GEMM rate (the library's dispatched kernel), and conv2d / modulated conv / up-sampling conv
// throughput as GFLOP/s counters with their share of the GEMM rate (counter pct_gemm).
// Run: build/bin/perm_bench_nn [--benchmark_filter=Conv]   (OMP_NUM_THREADS picks the thread count)
#include <benchmark/benchmark.h>

#include <chrono>

#include "bench_gemm.h"

#include "nn/conv_core.h"
#include "perm/nn/layers.h"
#include "bench_main.h"

using namespace perm::nn;
using Clock = std::chrono::steady_clock;

namespace {

using perm::bench::gemm_gflops;

double reference_gemm_rate() {
  static double rate = gemm_gflops(1024, 1024, 1024);
  return rate;
}

// Times fn() per iteration and reports GFLOP/s and percent of the 1024^3 GEMM rate.
template <class Fn>
void run_timed(benchmark::State& state, double flops, Fn&& fn) {
  double rate = reference_gemm_rate();
  fn();  // warm-up (allocations, caches)
  double secs = 0;
  for (auto _ : state) {
    auto t0 = Clock::now();
    fn();
    secs += std::chrono::duration<double>(Clock::now() - t0).count();
  }
  double gf = flops * double(state.iterations()) / secs / 1e9;
  state.counters["GFLOPs"] = gf;
  state.counters["pct_gemm"] = 100.0 * gf / rate;
  state.counters["gemm_1024_GFLOPs"] = rate;
}

void BM_Gemm(benchmark::State& state) {
  int m = int(state.range(0)), k = int(state.range(1)), n = int(state.range(2));
  std::vector<float> a(size_t(m) * k, 0.5f), b(size_t(k) * n, 0.25f), c(size_t(m) * n);
  run_timed(state, 2.0 * m * k * n, [&] {
    perm::cpu::parallel_sgemm(false, false, m, n, k, 1.f, a.data(), k, b.data(), n, c.data(), n, false);
    benchmark::DoNotOptimize(c.data());
  });
}
// 1024^3; the GEMMs of a 3x3 conv 512->512 at 32x32 and 128->128 at 256x256 (a 4096-pixel tile).
BENCHMARK(BM_Gemm)->Args({1024, 1024, 1024})->Args({512, 4608, 1024})->Args({128, 1152, 4096})
    ->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_Conv2d3x3(benchmark::State& state) {
  int c = int(state.range(0)), r = int(state.range(1));
  bool backward = state.range(2) != 0;
  Rng rng(1);
  Tensor x({1, c, r, r}), w({c, c, 3, 3}), b({c});
  rng.fill_normal(x);
  rng.fill_normal(w, 0.f, 0.02f);
  b.zero();
  double fwd_flops = 2.0 * c * c * 9.0 * r * r;
  if (!backward) {
    run_timed(state, fwd_flops, [&] { benchmark::DoNotOptimize(conv2d(x, w, b, 1, 1).data()); });
  } else {
    Tensor gy = conv2d(x, w, b, 1, 1), gw = Tensor::zeros(w.shape());
    run_timed(state, 2 * fwd_flops, [&] {
      benchmark::DoNotOptimize(conv2d_backward(gy, x, w, 1, 1, &gw, nullptr).data());
    });
  }
}
// (channels, resolution, backward?): the paper's 32² and 256² layers, the compact networks' 32 x 128² and 16 x 256²
BENCHMARK(BM_Conv2d3x3)->Args({512, 32, 0})->Args({128, 256, 0})->Args({512, 32, 1})->Args({128, 256, 1})
    ->Args({32, 128, 0})->Args({32, 128, 1})->Args({16, 256, 0})->Args({16, 256, 1})
    ->Unit(benchmark::kMillisecond)->UseRealTime();

// The data gradient of a 3x3 conv alone, by path: 0 GEMM + col2im, 1 the direct convolution of the adjoint (what
// conv_backward_data runs where it applies). Batch 4 (the trainers' batch).
void BM_Conv3x3BackwardData(benchmark::State& state) {
  namespace d = perm::nn::detail;
  const int c = int(state.range(0)), r = int(state.range(1)), n = 4;
  const bool direct = state.range(2) != 0;
  const d::ConvGeom g = d::ConvGeom::make(c, r, r, c, 3, 1, 1);
  if (direct && !d::conv_backward_runs_direct(g)) {
    state.SkipWithError("the direct backward does not apply on this CPU / shape");
    return;
  }
  Rng rng(3);
  Tensor gy({n, c, r, r}), w({c, c, 3, 3}), gx({n, c, r, r});
  rng.fill_normal(gy);
  rng.fill_normal(w, 0.f, 0.02f);
  run_timed(state, 2.0 * n * c * c * 9.0 * r * r, [&] {
    if (direct)
      d::conv_backward_data(g, n, gy.data(), w.data(), gx.data());
    else
      d::conv_backward_data_columns(g, n, gy.data(), w.data(), gx.data());
    benchmark::DoNotOptimize(gx.data());
  });
}
// (channels, resolution, direct?): the compact networks' 16 x 256², 32 x 128², 64 x 64², the paper's 128 x 256²
BENCHMARK(BM_Conv3x3BackwardData)->Args({16, 256, 0})->Args({16, 256, 1})->Args({32, 128, 0})->Args({32, 128, 1})
    ->Args({64, 64, 0})->Args({64, 64, 1})->Args({128, 256, 0})->Args({128, 256, 1})
    ->Unit(benchmark::kMillisecond)->UseRealTime();

// The weight gradient of a 3x3 conv alone, by path: 0 im2col + GEMM, 1 the kernel set's direct weight gradient
// (what conv_backward_weight runs where it applies). Batch 4.
void BM_Conv3x3BackwardWeight(benchmark::State& state) {
  namespace d = perm::nn::detail;
  const int c = int(state.range(0)), r = int(state.range(1)), n = 4;
  const bool direct = state.range(2) != 0;
  const d::ConvGeom g = d::ConvGeom::make(c, r, r, c, 3, 1, 1);
  if (direct && !d::conv_weight_runs_direct(g)) {
    state.SkipWithError("the direct weight gradient does not apply on this CPU / shape");
    return;
  }
  Rng rng(3);
  Tensor gy({n, c, r, r}), x({n, c, r, r}), gw = Tensor::zeros({c, c, 3, 3});
  rng.fill_normal(gy);
  rng.fill_normal(x);
  run_timed(state, 2.0 * n * c * c * 9.0 * r * r, [&] {
    if (direct)
      d::conv_backward_weight(g, n, x.data(), gy.data(), gw.data());
    else
      d::conv_backward_weight_columns(g, n, x.data(), gy.data(), gw.data());
    benchmark::DoNotOptimize(gw.data());
  });
}
BENCHMARK(BM_Conv3x3BackwardWeight)->Args({16, 256, 0})->Args({16, 256, 1})->Args({32, 128, 0})->Args({32, 128, 1})
    ->Args({64, 64, 0})->Args({64, 64, 1})->Args({128, 256, 0})->Args({128, 256, 1})->Args({512, 32, 0})
    ->Args({512, 32, 1})->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_ModulatedConv(benchmark::State& state) {
  int c = int(state.range(0)), r = int(state.range(1)), up = int(state.range(2));
  bool backward = state.range(3) != 0;
  Rng rng(2);
  ModulatedConv2d m(c, c, 3, true, up);
  m.init(rng);
  Tensor x({1, c, r, r}), s({1, c});
  rng.fill_normal(x);
  rng.fill_normal(s);
  // up=2: the transposed conv touches every input pixel with all 9 taps (same GEMM size as a 3x3 conv
  // at the input resolution); the FIR costs extra but is not counted.
  double fwd_flops = 2.0 * c * c * 9.0 * r * r;
  Tensor y = m.forward(x, s);
  if (!backward) {
    run_timed(state, fwd_flops, [&] { benchmark::DoNotOptimize(m.forward(x, s).data()); });
  } else {
    Tensor gy = y.clone();
    run_timed(state, 2 * fwd_flops, [&] { benchmark::DoNotOptimize(m.backward(gy).first.data()); });
  }
}
// (channels, input resolution, up, backward?): the 32x32 guide generator's b32.conv1 and b32.conv0
BENCHMARK(BM_ModulatedConv)->Args({512, 32, 1, 0})->Args({512, 16, 2, 0})->Args({512, 32, 1, 1})
    ->Args({512, 16, 2, 1})->Args({128, 128, 2, 0})->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace

PERM_BENCHMARK_MAIN()
