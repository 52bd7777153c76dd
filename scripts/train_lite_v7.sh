#!/usr/bin/env bash
# The fifth DAgger-style round, on top of the weights of scripts/train_lite_v6.sh
# (its mean): eleven more training recordings (procedural:345-399, five of them
# with one held, moving object, six under heavy occlusion), 30 in all; that tracker
# run on all 30 (vipose-eval --poses); the visual branch and head trained again from
# its estimates beside synthetic pairs (as train_lite_v6.sh); then averaged with the
# base.
#
# Never in training: procedural:800+ (validation 850-889, held-out 900-909), the
# scanned meshes of scripts/eval.sh, and every test / validation seed (< 1000).
#
#   OUT=out/train_v7 bash scripts/train_lite_v7.sh   # then copy the weights the
#                                                     # validation set chose
#                                                     # (soup_vis.pt) to
#                                                     # service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v7}
# the weights of train_lite_v6.sh (its out/train_v6/soup.pt)
BASE=${BASE:-out/train_v6/soup.pt}
JOBS=${JOBS:-2}
mkdir -p "$OUT/rollouts" data/train_v7
R3=data/train_v3/train_1010_heavy_aggressive_m0.mcap
if ! ls data/train_v2/train_10*.mcap data/train_v5/train_10*.mcap >/dev/null 2>&1 \
    || [ ! -f "$R3" ]; then
  echo "training recordings are missing: run scripts/train_lite_v2.sh, v3 and v5" \
       "first (they make them)" >&2
  exit 2
fi
# shellcheck source=scripts/dagger_round.sh
source scripts/dagger_round.sh
# 1. eleven more recordings, 12 s (seed, objects, occlusion, motion, held objects)
new=(
  "1019 procedural:345-349 heavy aggressive 1"
  "1020 procedural:350-354 heavy aggressive 0"
  "1021 procedural:355-359 medium calm 0"
  "1022 procedural:360-364 medium calm 1"
  "1023 procedural:365-369 heavy calm 0"
  "1024 procedural:370-374 medium aggressive 0"
  "1025 procedural:375-379 heavy aggressive 1"
  "1026 procedural:380-384 none aggressive 0"
  "1027 procedural:385-389 heavy calm 1"
  "1028 procedural:390-394 medium aggressive 1"
  "1029 procedural:395-399 heavy aggressive 0"
)
dagger_recordings data/train_v7 "$JOBS" "${new[@]}"
RECS=(data/train_v2/train_10*.mcap "$R3" data/train_v5/train_10*.mcap
      data/train_v7/train_10*.mcap)
# 2. the tracker's own estimates, tracking protocol (first 10 s of each recording)
dagger_rollouts "$OUT" "$BASE" "$JOBS" "${RECS[@]}"
# 3. the visual branch and head, as in train_lite_v6.sh
dagger_train "$OUT" lite_v7 "$BASE" --stage1-epochs 6 --stage1-minutes "${MINUTES:-24}" \
  --seed 7
# 4. the mean with the base
dagger_average "$BASE" "$OUT/lite_v7.pt" "$OUT/soup.pt"
# 5. the visibility head on the mean (its pose outputs unchanged): half synthetic pairs
#    with occluders, half recorded pairs from the prior, 10 wall-clock minutes
[ -f "$OUT/soup_vis.pt" ] || .venv/bin/vipose-train --out "$OUT/soup_vis.pt" \
  --init "$OUT/soup.pt" --stage1-epochs 0 --stage2-epochs 0 --visibility-minutes 10 \
  --objects cracker_box sugar_box tomato_soup_can mustard_bottle large_clamp procedural:0-399 \
  --recordings "${RECS[@]}" --prior --recorded-perturb tracking --min-visible 0 \
  --stage1-recorded-fraction 0.5 --perturb tracking --occluder-prob 0.5 --batch 32 \
  --threads 1 --workers 1 --val-pairs 256 --val-every 100 --fp16 --seed 11 \
  --json "$OUT/soup_vis.train.json" --quiet
