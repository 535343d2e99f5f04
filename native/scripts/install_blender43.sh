#!/usr/bin/env bash
# Blender 4.3 for testing the add-on's 4.x code paths: a Debian 13 (trixie) chroot made by debootstrap,
# with Debian's blender (4.3.x, system Python 3.13), numpy, pytest and the build dependencies; the Python
# module is built inside it for Python 3.13 (into build-trixie/ by default) and, with --test, the
# headless-Blender suite runs there with the repository bind-mounted at /repo.
#
#   bash native/scripts/install_blender43.sh            # install or update (idempotent), build the module
#   bash native/scripts/install_blender43.sh --test [pytest args]   # ... then run blender_tests in 4.3
#
# Environment: PERM_TRIXIE_ROOT (default /srv/perm-trixie), PERM_TRIXIE_BUILD (default <repo>/build-trixie),
# PERM_TRIXIE_MIRROR (default http://deb.debian.org/debian). Needs root. A second run with everything in
# place only rebuilds the module incrementally.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
root="${PERM_TRIXIE_ROOT:-/srv/perm-trixie}"
build_rel="${PERM_TRIXIE_BUILD_REL:-build-trixie}"
mirror="${PERM_TRIXIE_MIRROR:-http://deb.debian.org/debian}"
jobs="${PERM_JOBS:-2}"
run_tests=0
if [ "${1:-}" = "--test" ]; then run_tests=1; shift; fi
[ "$(id -u)" -eq 0 ] || { echo "install_blender43: needs root (debootstrap, chroot, mount)" >&2; exit 1; }

t0=$(date +%s)
log() { echo "install_blender43 [$(( $(date +%s) - t0 )) s]: $*"; }

# 1. debootstrap itself (on the host).
if ! command -v debootstrap >/dev/null; then
  log "installing debootstrap"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap >/dev/null \
    || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap >/dev/null; }
fi

# 2. The base system (a marker file says a previous debootstrap finished).
if [ ! -f "$root/.perm-debootstrap-done" ]; then
  log "debootstrap trixie into $root"
  rm -rf "$root"
  mkdir -p "$root"
  debootstrap --variant=minbase --include=ca-certificates trixie "$root" "$mirror" >"$root.debootstrap.log" 2>&1 \
    || { echo "install_blender43: debootstrap failed, see $root.debootstrap.log" >&2; exit 1; }
  touch "$root/.perm-debootstrap-done"
fi

# 3. Mounts (undone on exit): proc, dev, the repository at /repo.
mounted=()
cleanup() {
  for ((i=${#mounted[@]}-1; i>=0; i--)); do umount -l "${mounted[$i]}" 2>/dev/null || true; done
}
trap cleanup EXIT
mount_once() {  # src dst [options]
  mkdir -p "$2"
  if ! mountpoint -q "$2"; then mount "${@:3}" "$1" "$2"; mounted+=("$2"); fi
}
mount_once proc "$root/proc" -t proc
mount_once /dev "$root/dev" --bind
mount_once /dev/pts "$root/dev/pts" --bind
mount_once "$repo" "$root/repo" --bind
cp -f /etc/resolv.conf "$root/etc/resolv.conf" 2>/dev/null || true
in_root() { chroot "$root" /usr/bin/env -i HOME=/root PATH=/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8 "$@"; }

# 4. Packages (only when one is missing).
PACKAGES=(blender python3 python3-dev python3-numpy python3-pytest pybind11-dev python3-pybind11
          build-essential cmake ninja-build pkg-config libeigen3-dev libfftw3-dev libpng-dev nlohmann-json3-dev)
missing=()
for p in "${PACKAGES[@]}"; do
  in_root dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  log "apt-get install in the chroot: ${missing[*]}"
  in_root apt-get update -qq
  in_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
log "blender in the chroot: $(in_root blender --version 2>/dev/null | head -1)"

# 5. The Python module for the chroot's Python (3.13), built inside the chroot.
log "building the perm module for $(in_root python3 --version) into /repo/$build_rel"
in_root cmake -S /repo -B "/repo/$build_rel" -G Ninja -DCMAKE_BUILD_TYPE=Release \
  -DPERM_BUILD_CLI=OFF -DPERM_BUILD_TESTS=OFF -DPERM_BUILD_BENCH=OFF -DPERM_BUILD_FUZZ=OFF \
  -DPERM_PYTHON_EXECUTABLE=/usr/bin/python3 >/dev/null
in_root ninja -C "/repo/$build_rel" -j "$jobs" _perm perm_python_package >/dev/null
log "ready"

# 6. Optionally the headless-Blender suite in 4.3.
if [ $run_tests -eq 1 ]; then
  log "blender_tests in Blender 4.3"
  in_root env PERM_PYTHONPATH="/repo/$build_rel/python" PERM_ASSETS_DIR=/repo/assets \
    blender -b --factory-startup --python-exit-code 1 -P /repo/blender_tests/run.py -- "$@"
fi
