#!/usr/bin/env bash
# Installs the Debian 12 packages Perm Hair builds with (library, CLI, Python module, Blender for the add-on,
# Dask distributed for `perm batch --scheduler`);
# with --tests also what the tests need (GoogleTest, Google Benchmark, clang for the fuzzers, pytest, qemu-user
# for the older-CPU runs, a virtual X display for the windowed Blender test). Idempotent: when everything is already installed it does nothing (no apt-get
# update), so repeated runs are fast. Needs root for the install.
#
#   bash native/scripts/install_deps.sh [--tests]
set -euo pipefail

PACKAGES=(
  build-essential cmake ninja-build pkg-config git
  libeigen3-dev libfftw3-dev libpng-dev zlib1g-dev nlohmann-json3-dev libcli11-dev
  python3 python3-dev python3-numpy pybind11-dev python3-pybind11
  blender python3-distributed
)
if [ "${1:-}" = "--tests" ]; then
  PACKAGES+=(libgtest-dev libbenchmark-dev clang libclang-rt-14-dev python3-pytest qemu-user binutils xvfb xauth)
elif [ -n "${1:-}" ]; then
  echo "install_deps: unknown option '$1' (expected --tests or nothing)" >&2
  exit 2
fi

missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  echo "install_deps: all ${#PACKAGES[@]} packages present"
  exit 0
fi
echo "install_deps: installing ${missing[*]}"
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
