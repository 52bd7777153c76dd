#!/usr/bin/env bash
# The DAgger-style round on top of the lite weights of scripts/train_lite_v2.sh:
# run the shipped tracker (its default: the visual head from the gyro prior) on the
# training recordings, keep its own estimates (vipose-eval --poses), and train the
# visual branch and head on pairs that start from them (half of the recorded pairs)
# beside synthetic pairs over 405 objects. CPU; the recordings of train_lite_v2.sh
# (data/train_v2, seeds 1000-1009) plus one more (seed 1010, procedural:300-304).
#
# Never in training: procedural:800+ (validation 850-859, held-out 900-909), the
# scanned meshes of scripts/eval.sh, and every test / validation seed (< 1000).
#
#   OUT=out/train_v3 bash scripts/train_lite_v3.sh   # then copy OUT/lite_v3.pt to
#                                                     # service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v3}
BASE=${BASE:-service/weights/lite.pt}  # the lite weights of train_lite_v2.sh
mkdir -p "$OUT/rollouts" data/train_v3
if ! ls data/train_v2/train_10*.mcap >/dev/null 2>&1; then
  echo "data/train_v2 is missing: run scripts/train_lite_v2.sh first (its stage 2 makes it)" >&2
  exit 2
fi
R3=data/train_v3/train_1010_heavy_aggressive_m0.mcap
[ -f "$R3" ] || .venv/bin/vipose-synth --out "$R3" --objects procedural:300-304 --seconds 20 \
  --seed 1010 --occlusion heavy --motion aggressive --quiet
RECS=(data/train_v2/train_10*.mcap "$R3")
# 1. the tracker's own estimates, tracking protocol (first 10 s of each recording)
for r in "${RECS[@]}"; do
  n=$(basename "$r" .mcap)
  [ -f "$OUT/rollouts/$n.npz" ] || .venv/bin/vipose-eval "$r" --model "$BASE" \
    --protocol tracking --methods vipose --threads 1 --quiet --max-frames 250 \
    --poses "$OUT/rollouts/$n.npz" --json "$OUT/rollouts/$n.json" > "$OUT/rollouts/$n.txt"
done
# 2. the visual branch and head: half the batch recorded pairs from the gyro prior,
# half of those starting at the tracker's own estimate; half synthetic pairs
.venv/bin/vipose-train --out "$OUT/lite_v3.pt" --init "$BASE" \
  --objects cracker_box sugar_box tomato_soup_can mustard_bottle large_clamp procedural:0-399 \
  --recordings "${RECS[@]}" --rollouts "$OUT"/rollouts/*.npz --rollout-prob 0.5 \
  --prior --recorded-perturb tracking --min-visible 0 --stage1-recorded-fraction 0.5 \
  --perturb tracking --occluder-prob 0.5 --stage2-epochs 0 --stage1-epochs 6 \
  --stage1-minutes 45 --epoch-samples 5000 --batch 32 --optimizer adam --lr-scale 0.2 \
  --threads 1 --workers 1 --val-pairs 256 --val-every 300 --fp16 --json "$OUT/lite_v3.train.json" --quiet
