#!/usr/bin/env bash
# The model card's pictures: Cycles contact sheets of a Perm model (random samples at psi 0.7 and 1.0,
# theta-only / beta-only interpolation, curl transfer) into docs/images/, the same three sheets of the groom
# engine's held-out styles beside them (grooms_random.png, grooms_interp.png, grooms_transfer.png: what the
# model's should look like), plus `perm eval` as JSON beside the model.
#
#   bash native/scripts/model_sheets.sh [MODEL] [--quick]
#
# MODEL defaults to assets/models/perm_compact.safetensors. --quick makes small sheets (for a look while
# training). Takes ~10 min on 2 idle cores at full size: 16 Cycles samples, every cell rendered at twice its size
# and averaged 2 x 2 (PERM_SHEETS_SUPERSAMPLE, default 2; 1 is 4x faster and grainier; --quick uses 1).
# PERM_SKIP_EVAL=1: no `perm eval` at the end.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
model="${1:-$root/assets/models/perm_compact.safetensors}"
[ -f "$model" ] || { echo "model_sheets: $model: no such model file" >&2; exit 1; }
cell=320; samples=16; roots=30000; cols=6
if [ "${2:-}" = "--quick" ]; then cell=160; samples=8; roots=6000; cols=4; fi
out="${PERM_SHEETS_OUT:-$root/docs/images}"
mkdir -p "$out"
super="${PERM_SHEETS_SUPERSAMPLE:-2}"
[ "${2:-}" = "--quick" ] && super=1
for kind in random interp transfer grooms grooms_interp grooms_transfer; do
  case "$kind" in
    grooms) name="grooms_random" ;;
    grooms_interp) name="grooms_interp" ;;
    grooms_transfer) name="grooms_transfer" ;;
    *) name="perm_$kind" ;;
  esac
  blender -b --factory-startup -P "$root/addon/tools/contact_sheet.py" -- --kind "$kind" --model "$model" \
    --out "$out/$name.png" --json "$out/$name.json" --cell "$cell" --samples "$samples" --supersample "$super" \
    --roots "$roots" --columns "$cols" 2>&1 | grep -E "^contact_sheet: wrote|Error" || true
done
# The eval's timing row wants an idle machine: PERM_SKIP_EVAL=1 leaves it to a separate run.
[ -n "${PERM_SKIP_EVAL:-}" ] || "${PERM_CLI:-$root/build/bin/perm}" eval "$model" --json "${model%.safetensors}_eval.json"
