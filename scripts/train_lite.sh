#!/usr/bin/env bash
# The command that produced the first lite weights (generic over the five built-in
# objects, CPU, about 80 minutes on 2 cores): the start of scripts/train_lite_v2.sh,
# which makes the shipped service/weights/lite.pt from them. Training recordings
# use seeds 1000+, which no test recording uses (scripts/eval.sh: seeds < 1000).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
exec .venv/bin/vipose-train --out service/weights/lite.pt --preset lite --optimizer adam \
  --synth-recordings 4 --synth-seconds 20 --data-dir data/train \
  --batch 32 --epoch-samples 5000 --stage1-epochs 30 --stage2-epochs 20 \
  --stage1-minutes 58 --stage2-minutes 14 --imu-pretrain-minutes 3 \
  --val-pairs 256 --val-every 300 --fp16 --json service/weights/lite.train.json "$@"
