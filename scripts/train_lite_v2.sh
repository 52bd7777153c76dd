#!/usr/bin/env bash
# The commands that produced the shipped service/weights/lite.pt: the first
# lite weights (scripts/train_lite.sh, made here if missing) fine-tuned over many
# objects (the five built-ins + procedural:0-299), then trained for the tracker
# the service runs (stage 2 from the gyro prior, a heavier-tailed drift, frames
# down to a sliver visible, the visual head trained beside the fused one). CPU,
# about 80 minutes on 2 cores after the first weights.
#
# Never in training: procedural:800+ (validation 850-859, held-out 900-904), the
# scanned meshes of scripts/eval.sh, and every test / validation seed (< 1000).
# Training recordings use seeds 1000-1009.
#
#   OUT=out/train_v2 bash scripts/train_lite_v2.sh   # then copy OUT/lite_v2.pt to
#                                                     # service/weights/lite.pt
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
OUT=${OUT:-out/train_v2}
OBJECTS=(cracker_box sugar_box tomato_soup_can mustard_bottle large_clamp procedural:0-299)
mkdir -p "$OUT"
BASE=${BASE:-$OUT/lite_v1.pt}  # the first lite weights (the previous shipped lite.pt)
[ -f "$BASE" ] || bash scripts/train_lite.sh --out "$BASE" --json "$OUT/lite_v1.train.json"
# stage 1: the visual branch and head over 305 objects, synthetic pairs only
[ -f "$OUT/visual_v2.pt" ] || .venv/bin/vipose-train --out "$OUT/visual_v2.pt" \
  --init "$BASE" --objects "${OBJECTS[@]}" --perturb tracking \
  --occluder-prob 0.5 --stage2-epochs 0 --stage1-epochs 20 --stage1-minutes 50 \
  --epoch-samples 5000 --batch 32 --optimizer adam --lr-scale 0.3 --threads 1 --workers 1 \
  --val-pairs 256 --val-every 300 --json "$OUT/visual_v2.train.json" --quiet
# stage 2: the fused head for the residual from the gyro prior, on 10 training
# recordings of 20 s (made if missing: five objects each, the built-ins first, then
# procedural objects in turn; occlusion / motion cycle through six combinations)
.venv/bin/vipose-train --out "$OUT/lite_v2.pt" --init "$OUT/visual_v2.pt" \
  --objects "${OBJECTS[@]}" --synth-recordings 10 --synth-seconds 20 \
  --data-dir data/train_v2 --prior \
  --recorded-perturb tracking --min-visible 0 --stage2-visual-weight 0.5 \
  --stage1-epochs 0 --stage2-epochs 10 --stage2-minutes 34 --imu-pretrain-minutes 0 \
  --epoch-samples 5000 --batch 32 --optimizer adam --lr-scale 0.5 --threads 1 --workers 1 \
  --val-pairs 256 --val-every 300 --fp16 --json "$OUT/lite_v2.train.json" --quiet
