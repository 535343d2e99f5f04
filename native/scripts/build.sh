#!/usr/bin/env bash
# Configure and build into ${PERM_BUILD_DIR:-build}, Release, portable (baseline x86-64-v2 with the hot kernels
# also built for AVX2 and AVX-512, chosen at run time):
#   build.sh            everything: library, CLI, Python module, tests, benchmarks, fuzzers
#   build.sh --lean     only what the main job runs: library, CLI, Python module
# Further arguments go to cmake (e.g. -DPERM_NATIVE_ARCH=ON for a local -march=native experiment).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
build="${PERM_BUILD_DIR:-$root/build}"
jobs="${PERM_JOBS:-$(nproc)}"
targets=()
if [ "${1:-}" = "--lean" ]; then
  shift
  opts=(-DPERM_BUILD_TESTS=OFF -DPERM_BUILD_BENCH=OFF -DPERM_BUILD_FUZZ=OFF)
  targets=(perm_cli _perm)
else
  opts=(-DPERM_BUILD_TESTS=ON -DPERM_BUILD_BENCH=ON -DPERM_BUILD_FUZZ=ON)
fi
cmake -S "$root" -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=Release "${opts[@]}" "$@" >/dev/null
ninja -C "$build" -j "$jobs" "${targets[@]}"
