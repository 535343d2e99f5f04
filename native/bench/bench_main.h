// main() of the Google Benchmark executables: BENCHMARK_MAIN() after perm::exec_with_omp_defaults, so that the
// figures are taken with passive OpenMP waits unless OMP_WAIT_POLICY is set (libgomp reads it before main();
// spinning waits made loaded-machine figures 5-20x worse, perm/system.h).
#pragma once

#include <benchmark/benchmark.h>

#include "perm/system.h"

#define PERM_BENCHMARK_MAIN()                                        \
  int main(int argc, char** argv) {                                  \
    perm::exec_with_omp_defaults(argv);                              \
    benchmark::Initialize(&argc, argv);                              \
    if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1; \
    benchmark::RunSpecifiedBenchmarks();                             \
    benchmark::Shutdown();                                           \
    return 0;                                                        \
  }
