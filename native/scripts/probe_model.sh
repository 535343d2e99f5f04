#!/usr/bin/env bash
# Probe-evaluate one G checkpoint of a training run, mid-run, without touching the run:
#
#   bash native/scripts/probe_model.sh RUN_DIR GUIDE_STEP [OUT_DIR] [CONFIG]
#
# G gets worse as well as better while it trains (session 4: step 15 500 was worse than 12 000), so pick the
# checkpoint to ship by evaluating several. OUT_DIR (default RUN_DIR/probe_<step>) gets copies of G's
# checkpoint GUIDE_STEP (from RUN_DIR/checkpoints, or from $PERM_KEEP_DIR: trainers keep only their newest two
# checkpoints) and of F's and the VAE's newest, the loss logs cut at those steps, and a link to the pool. Then
# `perm train all` with 0 steps left assembles the model, and `perm eval` writes OUT_DIR/eval.json and
# OUT_DIR/eval.txt (PERM_PROBE_HELD_OUT styles, default 32; PERM_PROBE_SAMPLES per psi, default 64).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
run="${1:?usage: probe_model.sh RUN_DIR GUIDE_STEP [OUT_DIR] [CONFIG]}"
step="${2:?usage: probe_model.sh RUN_DIR GUIDE_STEP [OUT_DIR] [CONFIG]}"
[[ "$step" =~ ^[0-9]+$ ]] || { echo "probe_model: GUIDE_STEP '$step' is not a step number" >&2; exit 1; }
out="${3:-$run/probe_$step}"
config="${4:-compact}"
perm="${PERM_CLI:-$root/build/bin/perm}"
ck="$run/checkpoints"
[ -d "$ck" ] || { echo "probe_model: $ck: no checkpoints directory" >&2; exit 1; }
[ -d "$run/pool" ] || { echo "probe_model: $run/pool: no pool" >&2; exit 1; }
name="guide_$(printf '%08d' "$((10#$step))").safetensors"
g=""
for d in "$ck" ${PERM_KEEP_DIR:+"$PERM_KEEP_DIR"}; do [ -f "$d/$name" ] && { g="$d/$name"; break; }; done
[ -n "$g" ] || { echo "probe_model: no $name in $ck${PERM_KEEP_DIR:+ or $PERM_KEEP_DIR}" >&2; exit 1; }
newest() {  # newest checkpoint file of trainer $1
  local f
  f="$(ls "$ck"/"$1"_[0-9]*.safetensors 2>/dev/null | sort | tail -1)"
  [ -n "$f" ] || { echo "probe_model: no $1 checkpoint in $ck" >&2; exit 1; }
  echo "$f"
}
f_ck="$(newest superres)"; v_ck="$(newest vae)"
step_of() { local s="${1##*_}"; s="${s%.safetensors}"; echo $((10#$s)); }
sg=$((10#$step)); sf=$(step_of "$f_ck"); sv=$(step_of "$v_ck")
[ "$(cd "$out" 2>/dev/null && pwd)" != "$(cd "$run" && pwd)" ] || { echo "probe_model: OUT_DIR is the run itself" >&2; exit 1; }
rm -rf "$out/checkpoints"
mkdir -p "$out/checkpoints"
ln -sfn "$(cd "$run/pool" && pwd)" "$out/pool"
cp "$g" "$f_ck" "$v_ck" "$out/checkpoints/"
cut_log() {  # trainer, last step: the run's loss log without the rows after the probed checkpoint
  local src="$ck/$1_losses.csv"
  [ -f "$src" ] || return 0
  awk -F, -v last="$2" 'NR == 1 || ($1 + 0 <= last && $1 != "")' "$src" > "$out/checkpoints/$1_losses.csv"
}
cut_log guide "$sg"; cut_log superres "$sf"; cut_log vae "$sv"
pool=$(ls "$run/pool" | grep -c '^texture_[0-9]*\.safetensors$' || true)
[ "$pool" -ge 1 ] || { echo "probe_model: $run/pool holds no textures" >&2; exit 1; }
echo "probe_model: G $sg, F $sf, VAE $sv steps, pool $pool styles -> $out"
"$perm" train all --config "$config" --out "$out" --pool "$pool" \
  --steps-superres "$sf" --steps-vae "$sv" --steps-guide "$sg" --held-out 0 > "$out/assemble.log"
"$perm" eval "$out/perm_$config.safetensors" --held-out "${PERM_PROBE_HELD_OUT:-32}" \
  --samples "${PERM_PROBE_SAMPLES:-64}" --timing-runs 1 --quiet --json "$out/eval.json" > "$out/eval.txt"
grep -E "precision|artefacts [0-9]|upright strands|targets met" "$out/eval.txt" || true
