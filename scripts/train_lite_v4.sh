#!/usr/bin/env bash
# The second DAgger-style round, on top of the weights of scripts/train_lite_v3.sh:
# run that tracker (the service's default: the visual head from the gyro prior, the
# constant-velocity translation of tracking.prior_velocity) on the same 11 training
# recordings, keep its own estimates (vipose-eval --poses), and train the visual
# branch and head again from them beside synthetic pairs, a fifth of which show the
# object in another appearance than the image (--appearance-prob); then average
# the new weights with the first round's (a model soup). CPU, JOBS rollouts at once.
#
# Never in training: procedural:800+ (validation 850-859, held-out 900-909), the
# scanned meshes of scripts/eval.sh, and every test / validation seed (< 1000).
#
#   OUT=out/train_v4 bash scripts/train_lite_v4.sh   # then copy OUT/soup_50.pt
#                                                     # to service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v4}
# the weights of train_lite_v3.sh (the lite.pt shipped before this round)
BASE=${BASE:-out/train_v3/lite_v3_fp16.pt}
JOBS=${JOBS:-2}
mkdir -p "$OUT/rollouts"
R3=data/train_v3/train_1010_heavy_aggressive_m0.mcap
if ! ls data/train_v2/train_10*.mcap >/dev/null 2>&1 || [ ! -f "$R3" ]; then
  echo "data/train_v2 or $R3 is missing: run scripts/train_lite_v2.sh and" \
       "scripts/train_lite_v3.sh first (they make them)" >&2
  exit 2
fi
RECS=(data/train_v2/train_10*.mcap "$R3")
# shellcheck source=scripts/dagger_round.sh
source scripts/dagger_round.sh
# 1. the tracker's own estimates, tracking protocol (first 10 s of each recording)
dagger_rollouts "$OUT" "$BASE" "$JOBS" "${RECS[@]}"
# 2. the visual branch and head, as in train_lite_v3.sh, at half its learning rate
dagger_train "$OUT" lite_v4 "$BASE" --appearance-prob 0.2 --stage1-epochs 6 \
  --stage1-minutes "${MINUTES:-32}" --seed 4
# 3. the mean of the two rounds' weights (a model soup): it kept the validation
# figures of both (calm: the second round's; heavy, aggressive: the first's)
dagger_average "$BASE" "$OUT/lite_v4.pt" "$OUT/soup_50.pt"
