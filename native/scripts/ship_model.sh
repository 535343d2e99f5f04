#!/usr/bin/env bash
# Assemble a trained model from a training run and ship it as the default model:
#
#   bash native/scripts/ship_model.sh RUN_DIR [CONFIG]
#
# RUN_DIR is the --out of `perm train superres|vae|guide` (run separately, e.g. in parallel on one pool) or of
# `perm train all`. The newest checkpoint of each trainer fixes its step count; `perm train all` with those
# counts then restores every stage (0 steps left), measures the held-out F / VAE errors and writes the model
# with its training metadata. The model (weights stored as F16 unless PERM_WEIGHTS=f32: half the file, hair
# within ~0.1 mm), the loss CSVs and their SVG curves go to assets/models/.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
run="${1:?usage: ship_model.sh RUN_DIR [CONFIG]}"
config="${2:-compact}"
perm="${PERM_CLI:-$root/build/bin/perm}"
ck="$run/checkpoints"
[ -d "$ck" ] || { echo "ship_model: $ck: no checkpoints directory" >&2; exit 1; }
last_step() {  # newest checkpoint step of trainer $1 (file names <trainer>_<8 digits>.safetensors)
  local f
  f="$(ls "$ck"/"$1"_[0-9]*.safetensors 2>/dev/null | sort | tail -1)"
  [ -n "$f" ] || { echo "ship_model: no $1 checkpoint in $ck" >&2; exit 1; }
  f="${f##*_}"; f="${f%.safetensors}"; echo $((10#$f))
}
sf=$(last_step superres); sv=$(last_step vae); sg=$(last_step guide)
pool=$(ls "$run/pool" | grep -c '^texture_[0-9]*\.safetensors$' || true)
[ "$pool" -ge 1 ] || { echo "ship_model: $run/pool holds no textures" >&2; exit 1; }
echo "ship_model: F $sf steps, VAE $sv steps, G $sg steps, pool $pool styles"
"$perm" train all --config "$config" --out "$run" --pool "$pool" \
  --steps-superres "$sf" --steps-vae "$sv" --steps-guide "$sg" --held-out "${PERM_HELD_OUT:-16}"
dst="$root/assets/models"
mkdir -p "$dst/training"
"$perm" model convert "$run/perm_$config.safetensors" "$dst/perm_$config.safetensors" --force \
  --weights "${PERM_WEIGHTS:-f16}"
for t in superres vae guide; do cp "$ck/${t}_losses.csv" "$dst/training/${t}_losses.csv"; done
python3 "$here/plot_losses.py" "$dst"/training/*_losses.csv --out "$dst/training" --smooth 50
"$perm" model info "$dst/perm_$config.safetensors"
