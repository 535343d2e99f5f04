#!/usr/bin/env bash
# Fit figures of docs/FIT.md (issue 7), full size; the CI test (test_fit_roundtrip.py) runs a smaller round trip.
#   1. held-out 3D parameterisation: N held-out groom-engine styles (held_out_seed(i) = 1e9 + i, never in
#      training) fitted by `perm fit3d` on the compact model; mean position / curvature error and seconds per
#      fit beside the paper's 16.6 mm / 0.769 (issue 7's figures; the curvature unit is not certain, see FIT.md);
#   2. the Cycles round trip (native/scripts/fit_tools/fit_roundtrip.py) at 384^2;
#   3. the astronaut photograph (assets/test_images): perm fit-image --model, and the point fit from a bob.
# Usage: native/scripts/fit_figures.sh [OUT=out/fit_figures]; env PERM_BUILD_DIR (default build), PERM_MODEL
# (default assets/models/perm_compact.safetensors, else a random compact model), N (held-out styles, default 4),
# STEPS / WARMUP (fit3d), ROOTS (fit3d roots per style, default 10000), AWARMUP / AITER (astronaut model fit,
# default 20 / 40), PITER (astronaut point fit, 100), SKIP="heldout roundtrip astronaut".
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
build="${PERM_BUILD_DIR:-$root/build}"
out="${1:-$root/out/fit_figures}"
perm="$build/bin/perm"
py=/usr/bin/python3
tools="$root/native/scripts/fit_tools"
N="${N:-4}"; STEPS="${STEPS:-180}"; WARMUP="${WARMUP:-60}"; ROOTS="${ROOTS:-10000}"; SKIP="${SKIP:-}"
export OMP_WAIT_POLICY=PASSIVE
mkdir -p "$out"
[ -x "$perm" ] || { echo "fit_figures.sh: $perm not found (build first, or set PERM_BUILD_DIR)" >&2; exit 1; }
model="${PERM_MODEL:-$root/assets/models/perm_compact.safetensors}"
if [ ! -f "$model" ]; then
  model="$out/perm_compact_random.safetensors"
  echo "NOTE: no trained model; using a random-weight compact model (seed 0)"
  [ -f "$model" ] || "$perm" model random --config compact --codec "$root/assets/models/codec.safetensors" --seed 0 --out "$model"
fi

if [[ " $SKIP " != *" heldout "* ]]; then
  echo "== held-out 3D fits: $N styles, $ROOTS roots, $WARMUP + $STEPS steps, model $model"
  table="$out/heldout.md"
  echo "| style (seed) | family | position error (mm) start -> fit | curvature error (1/mm) start -> fit | s / fit |" > "$table"
  echo "| --- | --- | --- | --- | --- |" >> "$table"
  sum_p=0; sum_c=0; sum_s=0
  for i in $(seq 0 $((N - 1))); do
    seed=$((1000000000 + i))
    "$perm" groom sample --seed "$seed" --roots "$ROOTS" --head "$root/assets/head" -o "$out/heldout_$i.data" > "$out/heldout_$i.groom.txt"
    family=$(grep -o '([a-z_]*,' "$out/heldout_$i.groom.txt" | head -1 | tr -d '(,')
    line=$("$perm" fit3d "$out/heldout_$i.data" --model "$model" --head "$root/assets/head" --warmup "$WARMUP" \
           --steps "$STEPS" --params "$out/heldout_$i.json" | tail -1)
    echo "  $seed ($family): $line"
    # "position error A mm -> B mm, curvature error C -> D 1/mm (best step K, S s)"
    read -r p0 p1 c0 c1 s < <(echo "$line" | sed -E 's/position error ([0-9.]+) mm -> ([0-9.]+) mm, curvature error ([0-9.]+) -> ([0-9.]+) 1\/mm \(best step [0-9]+, ([0-9.]+) s\)/\1 \2 \3 \4 \5/')
    echo "| $seed | $family | $p0 -> $p1 | $c0 -> $c1 | $s |" >> "$table"
    sum_p=$(echo "$sum_p + $p1" | bc -l); sum_c=$(echo "$sum_c + $c1" | bc -l); sum_s=$(echo "$sum_s + $s" | bc -l)
  done
  printf '| **mean** | | **%.2f** | **%.4f** | %.1f |\n' "$(echo "$sum_p / $N" | bc -l)" "$(echo "$sum_c / $N" | bc -l)" \
    "$(echo "$sum_s / $N" | bc -l)" >> "$table"
  echo "| paper (Perm) | | 16.6 | 0.769 | |" >> "$table"
  cat "$table"
fi

if [[ " $SKIP " != *" roundtrip "* ]]; then
  echo "== Cycles round trip (384^2)"
  PYTHONPATH="$build/python" "$py" "$tools/fit_roundtrip.py" --out "$out/roundtrip" --cli "$perm" --size 384 \
    --iterations 150 | tee "$out/roundtrip.md"
fi

if [[ " $SKIP " != *" astronaut "* ]]; then
  echo "== astronaut.png (512^2): model fit and point fit"
  img="$root/assets/test_images/astronaut.png"; mask="$root/assets/test_images/astronaut_hair_mask.png"
  cam="$root/assets/test_images/astronaut_camera.json"
  "$perm" fit-image "$img" --mask "$mask" --camera "$cam" --model "$model" --warmup "${AWARMUP:-20}" \
    --iterations "${AITER:-40}" --out "$out/astronaut_model.data" --overlay "$out/fit_astronaut_model.png" \
    --params "$out/astronaut_model.json" | tail -3
  "$perm" groom sample --seed 4 --family bob --roots 4000 --head "$root/assets/head" -o "$out/astronaut_start.data" > /dev/null
  "$perm" fit-image "$img" --mask "$mask" --camera "$cam" --init "$out/astronaut_start.data" --iterations "${PITER:-100}" \
    --lr 0.002 --out "$out/astronaut_points.data" --overlay "$out/fit_astronaut_points.png" | tail -3
  # docs/images/fit_astronaut.png: input with the mask tinted | model fit overlay | point fit overlay.
  "$py" "$tools/astronaut_mask.py" --out "$out/astronaut_mask_check.png" --preview "$out/astronaut_mask_preview.png"
  "$py" - "$out" "$tools" <<'EOF'
import sys, numpy as np
sys.path.insert(0, sys.argv[2])
from pngio import read_png, write_png
d = sys.argv[1]
names = ("astronaut_mask_preview", "fit_astronaut_model", "fit_astronaut_points")
write_png(f"{d}/fit_astronaut.png", np.concatenate([read_png(f"{d}/{n}.png")[:320, :, :3] for n in names], axis=1))
print(f"wrote {d}/fit_astronaut.png")
EOF
fi
echo "outputs in $out"
