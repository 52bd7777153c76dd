#!/usr/bin/env bash
# The third DAgger-style round, on top of the shipped mean of the first two rounds
# (scripts/train_lite_v4.sh): eight more training recordings (procedural:305-344, six
# of them with one held, moving object, six under heavy occlusion); the shipped
# tracker run on all 19 training recordings (vipose-eval --poses); then the visual
# branch and head trained again from those estimates beside synthetic pairs, this
# time with no appearance randomisation (the second round's --appearance-prob 0.2
# is the suspect of its heavy-occlusion losses on textured objects); then averaged
# with the base.
#
# Never in training: procedural:800+ (validation 850-889, held-out 900-909), the
# scanned meshes of scripts/eval.sh, and every test / validation seed (< 1000).
#
#   OUT=out/train_v5 bash scripts/train_lite_v5.sh   # then copy the weights the
#                                                     # validation set chose to
#                                                     # service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v5}
# the weights of train_lite_v4.sh (the mean of the two rounds)
BASE=${BASE:-out/train_v4/soup_50.pt}
JOBS=${JOBS:-2}
mkdir -p "$OUT/rollouts" data/train_v5
R3=data/train_v3/train_1010_heavy_aggressive_m0.mcap
if ! ls data/train_v2/train_10*.mcap >/dev/null 2>&1 || [ ! -f "$R3" ]; then
  echo "data/train_v2 or $R3 is missing: run scripts/train_lite_v2.sh and" \
       "scripts/train_lite_v3.sh first (they make them)" >&2
  exit 2
fi
# shellcheck source=scripts/dagger_round.sh
source scripts/dagger_round.sh
# 1. eight more recordings, 12 s (seed, objects, occlusion, motion, held objects)
new=(
  "1011 procedural:305-309 heavy calm 1"
  "1012 procedural:310-314 heavy aggressive 1"
  "1013 procedural:315-319 heavy calm 1"
  "1014 procedural:320-324 heavy aggressive 1"
  "1015 procedural:325-329 medium calm 1"
  "1016 procedural:330-334 medium aggressive 1"
  "1017 procedural:335-339 heavy calm 0"
  "1018 procedural:340-344 heavy aggressive 0"
)
dagger_recordings data/train_v5 "$JOBS" "${new[@]}"
RECS=(data/train_v2/train_10*.mcap "$R3" data/train_v5/train_10*.mcap)
# 2. the tracker's own estimates, tracking protocol (first 10 s of each recording)
dagger_rollouts "$OUT" "$BASE" "$JOBS" "${RECS[@]}"
# 3. the visual branch and head, as in train_lite_v4.sh, without --appearance-prob
dagger_train "$OUT" lite_v5 "$BASE" --stage1-epochs 8 --stage1-minutes "${MINUTES:-40}" \
  --seed 5
# 4. the mean with the base (itself the mean of the first two rounds)
dagger_average "$BASE" "$OUT/lite_v5.pt" "$OUT/soup.pt"
