#!/usr/bin/env bash
# The evaluation behind the README's accuracy table: the fixed synthetic test
# recordings (5 built-in objects, heavy occlusion, both motion profiles, seeds 1
# and 2; no training run uses seeds below 1000), made deterministically if
# missing, then vipose-eval with the shipped weights and every baseline.
# Output: the table on stdout, out/eval/eval.json, out/eval/*.png.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
mkdir -p data/test out/eval
synth() {  # out seed motion
  [ -f "$1" ] || .venv/bin/vipose-synth --out "$1" --seed "$2" --occlusion heavy \
    --motion "$3" --seconds 20 --quiet
}
synth data/test/test_heavy_calm.mcap 1 calm
synth data/test/test_heavy_aggressive.mcap 2 aggressive
exec .venv/bin/vipose-eval data/test/test_heavy_calm.mcap data/test/test_heavy_aggressive.mcap \
  --json out/eval/eval.json --plots out/eval "$@"
