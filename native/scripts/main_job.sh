#!/usr/bin/env bash
# The README's main job: install, build, then run the product end to end on our own head and data:
# roots on the scalp, procedural grooms (the training data), every hair format, the freq-PCA codec fitted
# and evaluated on held-out styles, geometry textures, a Cycles render of the grooms, then the default
# Perm model: generation, 3D fitting of a held-out groom, and the Blender add-on's batch script.
# Output goes to ${PERM_OUT:-out/main_job}; set PERM_RENDER=0 to skip the render.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
build="${PERM_BUILD_DIR:-$root/build}"
out="${PERM_OUT:-$root/out/main_job}"
bash "$here/install_deps.sh"
bash "$here/build.sh" --lean
perm="$build/bin/perm"
mkdir -p "$out"
step() { printf '\n== %s\n' "$*"; }

step "roots: 10k uniform roots on the scalp of our head"
"$perm" roots --count 10000 --seed 0 --out "$out/roots_10k.txt"

step "grooms: 8 training styles and 4 held-out styles from the procedural groom engine"
"$perm" groom dataset --seeds 0-7 --strands 10000 --out "$out/grooms"
"$perm" groom dataset --seeds 1000-1003 --strands 10000 --out "$out/held_out"

step "formats: one groom in every hair format, read back"
for ext in hair ply obj; do
  "$perm" convert "$out/grooms/style_0.data" "$out/grooms/style_0.$ext"
done
for ext in data hair ply obj; do
  echo "-- style_0.$ext"; "$perm" info "$out/grooms/style_0.$ext" | head -3
done

step "codec: fit the 64-coefficient freq-PCA codec on the training grooms"
"$perm" codec fit "$out"/grooms/style_?.data --out "$out/codec.safetensors" --coeffs 64
"$perm" codec info "$out/codec.safetensors" | head -8

step "codec: reconstruction error on held-out grooms per coefficient count (paper Fig. 15/16)"
"$perm" codec eval "$out/codec.safetensors" "$out"/held_out/style_*.data --coeffs 5,10,15,30,64

step "textures: 256x256 geometry textures straight from the groom engine (no fitting)"
"$perm" groom dataset --seeds 0-3 --codec "$out/codec.safetensors" --resolution 256 --out "$out/textures"

if [ "${PERM_RENDER:-1}" != 0 ] && command -v blender >/dev/null; then
  step "render: Cycles contact sheet of 4 grooms on our head"
  "$perm" groom body --out "$out/body.obj"
  blender -b -P "$here/render_grooms.py" -- --head "$root/assets/head/head.obj" --body "$out/body.obj" \
    --out "$out/grooms.png" --size 320 --samples 16 --columns 4 \
    "$out"/grooms/style_0.data "$out"/grooms/style_1.data "$out"/grooms/style_2.data "$out"/grooms/style_3.data \
    2>&1 | grep -E "rendered|wrote|Error" || true
fi

step "model: the default Perm model (assets/models/perm_compact.safetensors)"
model="$root/assets/models/perm_compact.safetensors"
if [ ! -f "$model" ]; then
  model="$out/perm_compact_random.safetensors"
  echo "NOTE: no trained model is shipped yet; using a random-weight compact model (near-mean strands)"
  "$perm" model random --config compact --codec "$root/assets/models/codec.safetensors" --seed 0 --out "$model"
fi
"$perm" model info "$model"

step "generate: M(theta, beta, R) at 10k roots, seeds 1-2 (truncation 0.7), and the official shared draw"
for s in 1 2; do
  "$perm" generate "$model" --head "$root/assets/head" --seed "$s" --truncation 0.7 --roots 10000 \
    --out "$out/perm_seed$s.data" --guides "$out/perm_seed${s}_guides.data" --params "$out/perm_seed$s.json"
done
"$perm" generate "$model" --head "$root/assets/head" --seed 1 --shared-draw --out "$out/perm_shared1.data"

step "fit3d: parameterise a held-out groom with the model (theta, beta in W+), from the prior's nearest centre"
"$perm" fit3d "$out/held_out/style_1000.data" --model "$model" --head "$root/assets/head" \
  --warmup 20 --steps 60 --init-theta-from-prior --params "$out/fit3d_style_1000.json" \
  --out "$out/fit3d_style_1000.data" | tail -2

if [ "${PERM_RENDER:-1}" != 0 ] && command -v blender >/dev/null; then
  step "add-on batch: 4 hairstyles from the model in headless Blender (.blend, hair file, parameters, Cycles PNG)"
  PERM_PYTHONPATH="$build/python" PERM_ASSETS_DIR="$root/assets" \
    blender -b --factory-startup -P "$root/addon/perm_hair/batch.py" -- --seeds 0-3 --out "$out/addon" \
    --render --roots 10000 --size 320 --samples 8 --model "$model" 2>&1 | grep -v "^Fra:" | tail -8 || true
fi

step "done"
echo "outputs in $out:"
echo "  roots_10k.txt, grooms/ (styles + .data/.hair/.ply/.obj), held_out/, codec.safetensors, textures/"
echo "  model: $model; perm_seed{1,2}.data (+ guides, params), perm_shared1.data, fit3d_style_1000.{json,data}"
[ -f "$out/grooms.png" ] && echo "  render: $out/grooms.png"
ls "$out"/addon/*.png 2>/dev/null | sed 's/^/  add-on render: /' || true
exit 0
