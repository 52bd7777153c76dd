#!/usr/bin/env bash
# Fine-tune the shipped lite weights on one mesh (per-object adaptation): synthetic
# pairs of that mesh only, the visual branch and head the service runs, one
# training thread and one render worker, a wall-clock cap.
#
#   bash scripts/finetune.sh MESH [MINUTES=20] [OUT=out/finetune/<mesh name>.pt]
#
# Then name the checkpoint in the service's config ([models.named] my_part =
# "OUT") and init the object with it (vipose-pose init ... --model my_part).
# Check it first with vipose-eval on a recording of the object: from the shipped
# weights this recipe has made tracking worse (docs/accuracy.md, "Per-object
# fine-tuning").
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
[ $# -ge 1 ] || { sed -n '2,12p' "$0" >&2; exit 2; }
MESH=$1
MINUTES=${2:-20}
NAME=$(basename "${MESH%.*}")
OUT=${3:-out/finetune/$NAME.pt}
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
mkdir -p "$(dirname "$OUT")"
.venv/bin/vipose-train --out "$OUT" --init service/weights/lite.pt --objects "$MESH" \
  --perturb tracking --occluder-prob 0.5 --stage2-epochs 0 --stage1-epochs 100 \
  --stage1-minutes "$MINUTES" --epoch-samples 2000 --batch 32 --optimizer adam \
  --lr-scale 0.3 --threads 1 --workers 1 --val-pairs 128 --val-every 300 \
  --json "${OUT%.pt}.train.json"
echo "finetune: wrote $OUT; check it with vipose-eval REC.mcap --model $OUT --protocol tracking" \
  "before using it: from the shipped weights this recipe has made tracking worse" \
  "(docs/accuracy.md, \"Per-object fine-tuning\")" >&2
