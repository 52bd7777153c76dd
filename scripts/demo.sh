#!/usr/bin/env bash
# The main job, from a fresh clone: set up (idempotent), then the whole pipeline on
# an embedded Zenoh peer (no router): synthesize a recording of the five built-in
# objects, start vipose-service, replay the recording into it with init from
# ground truth, watch the poses with the pose client, and write a report with
# accuracy, speed and pictures under out/demo/. A few minutes on 2 cores.
# Extra arguments go to scripts/demo.py (--seconds, --seed, --occlusion, --motion, --model).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
exec .venv/bin/python scripts/demo.py "$@"
