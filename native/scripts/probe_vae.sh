#!/usr/bin/env bash
# Probe-evaluate one VAE checkpoint of a fine-tune run (`perm train vae --init MODEL --out RUN_DIR ...`),
# mid-run, without touching the run:
#
#   bash native/scripts/probe_vae.sh RUN_DIR VAE_STEP INIT_MODEL [OUT_DIR] [COMPONENTS]
#
# OUT_DIR (default RUN_DIR/probe_vae_<step>) gets a copy of the VAE checkpoint VAE_STEP (from
# RUN_DIR/checkpoints, or from $PERM_KEEP_DIR: trainers keep only their newest two), its loss log cut at that
# step and a link to the pool. Then `perm train vae --init INIT_MODEL` with 0 steps left assembles INIT_MODEL's
# G and F with that VAE and refits the β prior with COMPONENTS Gaussians (default 1), and `perm eval` writes
# OUT_DIR/eval.json and OUT_DIR/eval.txt (PERM_PROBE_HELD_OUT styles, default 32; PERM_PROBE_SAMPLES per psi,
# default 192 in sets of 64: recall moves by ±0.05 between sets). Then eval_descriptors.py prints where
# precision/recall go and the samples' curvature by curl-ratio band.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
usage="usage: probe_vae.sh RUN_DIR VAE_STEP INIT_MODEL [OUT_DIR] [COMPONENTS]"
run="${1:?$usage}"
step="${2:?$usage}"
init="${3:?$usage}"
[[ "$step" =~ ^[0-9]+$ ]] || { echo "probe_vae: VAE_STEP '$step' is not a step number" >&2; exit 1; }
[ -f "$init" ] || { echo "probe_vae: $init: no such model file" >&2; exit 1; }
out="${4:-$run/probe_vae_$step}"
components="${5:-1}"
perm="${PERM_CLI:-$root/build/bin/perm}"
ck="$run/checkpoints"
[ -d "$ck" ] || { echo "probe_vae: $ck: no checkpoints directory" >&2; exit 1; }
[ -d "$run/pool" ] || { echo "probe_vae: $run/pool: no pool" >&2; exit 1; }
name="vae_$(printf '%08d' "$((10#$step))").safetensors"
v=""
for d in "$ck" ${PERM_KEEP_DIR:+"$PERM_KEEP_DIR"}; do [ -f "$d/$name" ] && { v="$d/$name"; break; }; done
[ -n "$v" ] || { echo "probe_vae: no $name in $ck${PERM_KEEP_DIR:+ or $PERM_KEEP_DIR}" >&2; exit 1; }
[ "$(cd "$out" 2>/dev/null && pwd)" != "$(cd "$run" && pwd)" ] || { echo "probe_vae: OUT_DIR is the run itself" >&2; exit 1; }
rm -rf "$out/checkpoints"
mkdir -p "$out/checkpoints"
ln -sfn "$(cd "$run/pool" && pwd)" "$out/pool"
cp "$v" "$out/checkpoints/"
sv=$((10#$step))
[ -f "$ck/vae_losses.csv" ] && awk -F, -v last="$sv" 'NR == 1 || ($1 + 0 <= last && $1 != "")' "$ck/vae_losses.csv" \
  > "$out/checkpoints/vae_losses.csv"
pool=$(ls "$run/pool" | grep -c '^texture_[0-9]*\.safetensors$' || true)
[ "$pool" -ge 1 ] || { echo "probe_vae: $run/pool holds no textures" >&2; exit 1; }
config=$("$perm" model info "$init" | sed -n "s/.*configuration '\([a-z]*\)'.*/\1/p")
echo "probe_vae: VAE $sv steps on $(basename "$init")'s G and F, beta prior with $components Gaussian(s), pool $pool styles -> $out"
"$perm" train vae --init "$init" --out "$out" --pool "$pool" --steps "$sv" \
  --beta-prior-components "$components" > "$out/assemble.log"
"$perm" eval "$out/perm_$config.safetensors" --held-out "${PERM_PROBE_HELD_OUT:-32}" \
  --samples "${PERM_PROBE_SAMPLES:-192}" --timing-runs 1 --quiet --json "$out/eval.json" > "$out/eval.txt"
grep -E "precision|artefacts [0-9]|curls kept|curl moved|targets met" "$out/eval.txt" || true
# numpy: Debian's python3 (the one on PATH may be another)
"${PERM_PYTHON:-/usr/bin/python3}" "$here/eval_descriptors.py" "$out/eval.json" > "$out/descriptors.txt"
tail -n 6 "$out/descriptors.txt"
