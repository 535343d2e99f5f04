// Shared by the benchmarks: the machine's float GEMM rate through the library's own dispatched kernel (the set
// `perm info --system` reports), the yardstick every network stage's GFLOP/s is compared with.
#pragma once

#include <algorithm>
#include <chrono>
#include <random>
#include <vector>

#include "cpu/parallel_gemm.h"

namespace perm::bench {

// Best-of-5 GFLOP/s of an m x k times k x n float GEMM on all OpenMP threads.
inline double gemm_gflops(int m, int k, int n) {
  std::mt19937 gen(1);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  std::vector<float> a(size_t(m) * k), b(size_t(k) * n), c(size_t(m) * n);
  for (float& x : a) x = u(gen);
  for (float& x : b) x = u(gen);
  auto run = [&] { cpu::parallel_sgemm(false, false, m, n, k, 1.f, a.data(), k, b.data(), n, c.data(), n, false); };
  run();  // warm-up
  double best = 1e30;
  for (int r = 0; r < 5; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    run();
    best = std::min(best, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  volatile float sink = c[0];
  (void)sink;
  return 2.0 * m * k * n / best / 1e9;
}

}  // namespace perm::bench
