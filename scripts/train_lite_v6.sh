#!/usr/bin/env bash
# The fourth DAgger-style round, on top of the weights of scripts/train_lite_v5.sh
# (the mean of its round and the two before): that tracker run on the same 19
# training recordings (vipose-eval --poses), the visual branch and head trained
# again from its estimates beside synthetic pairs (as train_lite_v5.sh), then
# averaged with the base.
#
# Never in training: procedural:800+ (validation 850-889, held-out 900-909), the
# scanned meshes of scripts/eval.sh, and every test / validation seed (< 1000).
#
#   OUT=out/train_v6 bash scripts/train_lite_v6.sh   # then copy the weights the
#                                                     # validation set chose to
#                                                     # service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v6}
# the weights of train_lite_v5.sh (its out/train_v5/soup.pt)
BASE=${BASE:-out/train_v5/soup.pt}
JOBS=${JOBS:-2}
mkdir -p "$OUT/rollouts"
R3=data/train_v3/train_1010_heavy_aggressive_m0.mcap
if ! ls data/train_v2/train_10*.mcap data/train_v5/train_10*.mcap >/dev/null 2>&1 \
    || [ ! -f "$R3" ]; then
  echo "training recordings are missing: run scripts/train_lite_v2.sh, v3 and v5" \
       "first (they make them)" >&2
  exit 2
fi
RECS=(data/train_v2/train_10*.mcap "$R3" data/train_v5/train_10*.mcap)
# shellcheck source=scripts/dagger_round.sh
source scripts/dagger_round.sh
# 1. the tracker's own estimates, tracking protocol (first 10 s of each recording)
dagger_rollouts "$OUT" "$BASE" "$JOBS" "${RECS[@]}"
# 2. the visual branch and head, as in train_lite_v5.sh
dagger_train "$OUT" lite_v6 "$BASE" --stage1-epochs 6 --stage1-minutes "${MINUTES:-22}" \
  --seed 6
# 3. the mean with the base
dagger_average "$BASE" "$OUT/lite_v6.pt" "$OUT/soup.pt"
