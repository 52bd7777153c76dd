#!/usr/bin/env bash
# The main job. Sets up (idempotent), then runs what exists of the pipeline.
# Today: the vision core's render micro-benchmark (built-in objects, EGL on CPU).
# It becomes the full demo (synthesize -> service -> replay -> pose client ->
# report) as those parts land.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
exec .venv/bin/vipose-bench-render "$@"
