#!/usr/bin/env bash
# The sixth DAgger-style round, on top of the weights of scripts/train_lite_v7.sh
# (its mean): uncoloured meshes. An untextured CAD mesh (or scan) gets the
# procedural vertex colours the service gives any uncoloured mesh, a look no earlier
# round trained on; the first validation pair of such meshes (val5_*) tracked far
# worse than the textured ones. So: eight more training recordings of plain:400-439 (the
# procedural geometry without colour), 38 in all; that tracker run on the eight
# (vipose-eval --poses; the other 30 keep the rollouts of train_lite_v7.sh);
# the visual branch and head trained again beside synthetic pairs of textured and
# plain objects; averaged with the base; a visibility head on the mean. On the
# validation recordings it did not beat its base, so it is not what
# service/weights/lite.pt holds (docs/accuracy.md, "Uncoloured meshes").
#
# Never in training: procedural:800+ and plain:800+ (validation 850-899, held-out
# 900-909), the scanned meshes of scripts/eval.sh, and every test / validation seed
# (< 1000).
#
#   OUT=out/train_v8 bash scripts/train_lite_v8.sh   # then copy the weights the
#                                                     # validation set chose to
#                                                     # service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v8}
# the weights of train_lite_v7.sh (its out/train_v7/soup.pt) and its rollouts
BASE=${BASE:-out/train_v7/soup.pt}
BASE_ROLLOUTS=${BASE_ROLLOUTS:-out/train_v7/rollouts}
JOBS=${JOBS:-2}
mkdir -p "$OUT/rollouts" data/train_v8
R3=data/train_v3/train_1010_heavy_aggressive_m0.mcap
if ! ls data/train_v2/train_10*.mcap data/train_v5/train_10*.mcap \
    data/train_v7/train_10*.mcap "$BASE_ROLLOUTS"/*.npz >/dev/null 2>&1 \
    || [ ! -f "$R3" ]; then
  echo "training recordings or rollouts are missing: run scripts/train_lite_v2.sh," \
       "v3, v5 and v7 first (they make them)" >&2
  exit 2
fi
# shellcheck source=scripts/dagger_round.sh
source scripts/dagger_round.sh
# 1. eight recordings of plain objects, 12 s (seed, objects, occlusion, motion, held)
new=(
  "1030 plain:400-404 heavy aggressive 1"
  "1031 plain:405-409 medium calm 0"
  "1032 plain:410-414 heavy calm 1"
  "1033 plain:415-419 medium aggressive 0"
  "1034 plain:420-424 heavy aggressive 0"
  "1035 plain:425-429 medium calm 1"
  "1036 plain:430-434 heavy calm 0"
  "1037 plain:435-439 none aggressive 0"
)
dagger_recordings data/train_v8 "$JOBS" "${new[@]}"
RECS=(data/train_v2/train_10*.mcap "$R3" data/train_v5/train_10*.mcap
      data/train_v7/train_10*.mcap data/train_v8/train_10*.mcap)
# 2. the base tracker's own estimates on the eight (tracking protocol, first 10 s)
dagger_rollouts "$OUT" "$BASE" "$JOBS" data/train_v8/train_10*.mcap
dagger_link_rollouts "$OUT" "$BASE_ROLLOUTS"
# 3. the visual branch and head, as in train_lite_v7.sh, with plain objects in a
#    third of the synthetic pairs (plain:400-449 and the plain twins of
#    procedural:0-149)
OBJECTS_EXTRA=(plain:0-149 plain:400-449)
dagger_train "$OUT" lite_v8 "$BASE" --stage1-epochs 6 --stage1-minutes "${MINUTES:-24}" \
  --seed 8
# 4. the mean with the base
dagger_average "$BASE" "$OUT/lite_v8.pt" "$OUT/soup.pt"
# 5. the visibility head on the mean (its pose outputs unchanged), as in
#    train_lite_v7.sh, with the plain objects too
[ -f "$OUT/soup_vis.pt" ] || .venv/bin/vipose-train --out "$OUT/soup_vis.pt" \
  --init "$OUT/soup.pt" --stage1-epochs 0 --stage2-epochs 0 --visibility-minutes 10 \
  --objects cracker_box sugar_box tomato_soup_can mustard_bottle large_clamp procedural:0-399 \
  "${OBJECTS_EXTRA[@]}" \
  --recordings "${RECS[@]}" --prior --recorded-perturb tracking --min-visible 0 \
  --stage1-recorded-fraction 0.5 --perturb tracking --occluder-prob 0.5 --batch 32 \
  --threads 1 --workers 1 --val-pairs 256 --val-every 100 --fp16 --seed 11 \
  --json "$OUT/soup_vis.train.json" --quiet
