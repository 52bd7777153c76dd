#!/usr/bin/env bash
# The evaluation behind the README's and docs/accuracy.md's tables, tracking
# protocol first (never reset), the paper's beside it, with the shipped weights
# and every baseline. Recordings are made deterministically if missing; no
# training run uses any of them (training seeds are 1000+, training objects the
# built-ins and procedural:0-399, never 800+ and never a mesh folder given here).
#
#   seen:     the five built-in objects (in training), heavy occlusion, calm and
#             aggressive (seeds 1, 2): data/test/
#   unseen:   procedural:900-904 (in no training set), medium occlusion + calm
#             (seed 103) and heavy + aggressive (seed 104): data/heldout/
#   held:     procedural:905-909, the first held and moving in the world (the
#             gyro does not see that motion), medium + calm (seed 105)
#   scans:    with VIPOSE_HELDOUT_MESHES=DIR (each DIR/<name>/ holding one OBJ,
#             PLY, GLB or STL in metres, e.g. scanned household objects), the same
#             two scenes with those meshes (seeds 101, 102): data/heldout/
#
# Output: the tables on stdout, out/eval/<set>.json, out/eval/<set>/*.png.
# Extra arguments go to every vipose-eval call (e.g. --methods fused visual prior).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
mkdir -p data/test data/heldout out/eval
synth() {  # out seed occlusion motion moving objects...
  local out=$1 seed=$2 occ=$3 motion=$4 moving=$5
  shift 5
  [ -f "$out" ] || .venv/bin/vipose-synth --out "$out" --seed "$seed" --occlusion "$occ" \
    --motion "$motion" --moving "$moving" --seconds 20 --quiet --objects "$@"
}
evaluate() {  # set recordings...
  local name=$1
  shift
  echo "### $name"
  .venv/bin/vipose-eval "$@" --json "out/eval/$name.json" --plots "out/eval/$name" \
    --quiet "${EXTRA[@]}"
  echo
}
EXTRA=("$@")
BUILTINS=(cracker_box sugar_box tomato_soup_can mustard_bottle large_clamp)
synth data/test/test_heavy_calm.mcap 1 heavy calm 0 "${BUILTINS[@]}"
synth data/test/test_heavy_aggressive.mcap 2 heavy aggressive 0 "${BUILTINS[@]}"
synth data/heldout/proc_medium_calm.mcap 103 medium calm 0 procedural:900-904
synth data/heldout/proc_heavy_aggressive.mcap 104 heavy aggressive 0 procedural:900-904
synth data/heldout/proc_moving_medium_calm.mcap 105 medium calm 1 procedural:905-909
evaluate seen data/test/test_heavy_calm.mcap data/test/test_heavy_aggressive.mcap
evaluate unseen_medium_calm data/heldout/proc_medium_calm.mcap
evaluate unseen_heavy_aggressive data/heldout/proc_heavy_aggressive.mcap
evaluate unseen_held_medium_calm data/heldout/proc_moving_medium_calm.mcap
if [ -n "${VIPOSE_HELDOUT_MESHES:-}" ]; then
  meshes=()
  for d in "$VIPOSE_HELDOUT_MESHES"/*/; do
    f=$(find "$d" -maxdepth 1 -type f \( -name '*.obj' -o -name '*.ply' -o -name '*.glb' \
      -o -name '*.stl' \) | sort | head -1)
    [ -n "$f" ] && meshes+=("$(basename "$d")=$f")
  done
  [ ${#meshes[@]} -gt 0 ] || { echo "no meshes under $VIPOSE_HELDOUT_MESHES/*/" >&2; exit 2; }
  synth data/heldout/scans_medium_calm.mcap 101 medium calm 0 "${meshes[@]}"
  synth data/heldout/scans_heavy_aggressive.mcap 102 heavy aggressive 0 "${meshes[@]}"
  evaluate scans_medium_calm data/heldout/scans_medium_calm.mcap
  evaluate scans_heavy_aggressive data/heldout/scans_heavy_aggressive.mcap
fi
