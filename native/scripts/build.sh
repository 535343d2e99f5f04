#!/usr/bin/env bash
# Configure and build everything (library, CLI, Python module, tests, benchmarks, fuzzers) into
# ${PERM_BUILD_DIR:-build}. Release by default.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
build="${PERM_BUILD_DIR:-$root/build}"
jobs="${PERM_JOBS:-$(nproc)}"
cmake -S "$root" -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=Release "$@" >/dev/null
ninja -C "$build" -j "$jobs"
