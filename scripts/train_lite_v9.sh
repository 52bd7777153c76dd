#!/usr/bin/env bash
# A DAgger-style round on thin objects, on top of the weights of
# scripts/train_lite_v7.sh (its mean, the shipped weights): validation recordings
# of thin:890-899 (flat, elongated printed objects with off-centre origins, like
# thin scanned objects) tracked worse than the procedural ones, calm scenes too.
# So: eight training recordings of thin:0-39 (seeds 1040-1047), 38 in all with
# those of v2-v7; the base tracker run on the eight (vipose-eval --poses; the other
# 30 keep the rollouts of train_lite_v7.sh); the visual branch and head trained
# again beside synthetic pairs with thin:0-199 in a third of them; averaged with
# the base; a visibility head on the mean.
#
# Never in training: procedural:800+, plain:800+ and thin:800+ (validation
# 850-899, held-out 900-909), the scanned meshes of scripts/eval.sh, and every
# test / validation seed (< 1000).
#
#   OUT=out/train_v9 bash scripts/train_lite_v9.sh   # then copy the weights the
#                                                     # validation set chose to
#                                                     # service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v9}
# the weights of train_lite_v7.sh (its out/train_v7/soup.pt) and its rollouts
BASE=${BASE:-out/train_v7/soup.pt}
BASE_ROLLOUTS=${BASE_ROLLOUTS:-out/train_v7/rollouts}
JOBS=${JOBS:-2}
mkdir -p "$OUT/rollouts" data/train_v9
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
# 1. eight recordings of thin objects, 12 s (seed, objects, occlusion, motion, held)
new=(
  "1040 thin:0-4 heavy aggressive 1"
  "1041 thin:5-9 medium calm 0"
  "1042 thin:10-14 heavy calm 1"
  "1043 thin:15-19 medium aggressive 0"
  "1044 thin:20-24 heavy aggressive 0"
  "1045 thin:25-29 medium calm 1"
  "1046 thin:30-34 heavy calm 0"
  "1047 thin:35-39 none aggressive 0"
)
dagger_recordings data/train_v9 "$JOBS" "${new[@]}"
RECS=(data/train_v2/train_10*.mcap "$R3" data/train_v5/train_10*.mcap
      data/train_v7/train_10*.mcap data/train_v9/train_10*.mcap)
# 2. the base tracker's own estimates on the eight (tracking protocol, first 10 s)
dagger_rollouts "$OUT" "$BASE" "$JOBS" data/train_v9/train_10*.mcap
dagger_link_rollouts "$OUT" "$BASE_ROLLOUTS"
# 3. the visual branch and head, as in train_lite_v7.sh, with thin objects in a
#    third of the synthetic pairs
OBJECTS_EXTRA=(thin:0-199)
dagger_train "$OUT" lite_v9 "$BASE" --stage1-epochs 6 --stage1-minutes "${MINUTES:-24}" \
  --seed 9
# 4. the mean with the base
dagger_average "$BASE" "$OUT/lite_v9.pt" "$OUT/soup.pt"
# 5. the visibility head on the mean (its pose outputs unchanged), as in
#    train_lite_v7.sh, with the thin objects too
[ -f "$OUT/soup_vis.pt" ] || .venv/bin/vipose-train --out "$OUT/soup_vis.pt" \
  --init "$OUT/soup.pt" --stage1-epochs 0 --stage2-epochs 0 --visibility-minutes 10 \
  --objects cracker_box sugar_box tomato_soup_can mustard_bottle large_clamp procedural:0-399 \
  "${OBJECTS_EXTRA[@]}" \
  --recordings "${RECS[@]}" --prior --recorded-perturb tracking --min-visible 0 \
  --stage1-recorded-fraction 0.5 --perturb tracking --occluder-prob 0.5 --batch 32 \
  --threads 1 --workers 1 --val-pairs 256 --val-every 100 --fp16 --seed 11 \
  --json "$OUT/soup_vis.train.json" --quiet
