#!/usr/bin/env bash
# The test command: set up (idempotent), lint, then the whole test suite.
# Extra arguments go to pytest, e.g. scripts/test.sh -k geometry -x
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
echo "[test] ruff check" >&2
.venv/bin/ruff check .
echo "[test] pytest" >&2
exec .venv/bin/python -m pytest "$@"
