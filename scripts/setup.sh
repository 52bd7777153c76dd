#!/usr/bin/env bash
# One-time (and idempotent) set-up on a fresh Debian/Ubuntu machine:
#   1. system packages for headless EGL rendering (Mesa llvmpipe; no GPU, no display)
#   2. a virtual environment in .venv
#   3. torch==2.13.0 *before* the project, the CPU build: where pip's own indexes
#      offer only PyPI's (the CUDA build, several GB of nvidia-* wheels), from
#      PyTorch's CPU index instead
#   4. the project, editable, with its extras (default: service,onnx,replay,view,dev)
# Re-running is quick: each step is skipped when already done.
# Environment: VIPOSE_EXTRAS (comma list, default service,onnx,replay,view,dev),
# VIPOSE_VENV (path), PYTHON (interpreter).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="${VIPOSE_VENV:-$root/.venv}"
extras="${VIPOSE_EXTRAS:-service,onnx,replay,view,dev}"
python="${PYTHON:-python3}"
log() { printf '[setup] %s\n' "$*" >&2; }

# 1. System packages (EGL + Mesa's software rasteriser).
sys_pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglib2.0-0)
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
  for p in "${sys_pkgs[@]}"; do
    # libglib2.0-0 was renamed libglib2.0-0t64 on newer releases; either will do.
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" \
       && ! dpkg-query -W -f='${Status}' "${p}t64" 2>/dev/null | grep -q "ok installed"; then
      missing+=("$p")
    fi
  done
  if [ ${#missing[@]} -gt 0 ]; then
    sudo=""
    if [ "$(id -u)" -ne 0 ]; then
      if command -v sudo >/dev/null 2>&1; then sudo="sudo"; else
        log "missing system packages: ${missing[*]}; run as root or install sudo"; exit 1; fi
    fi
    log "installing system packages: ${missing[*]}"
    $sudo apt-get update -qq
    # libglib2.0-0 is a virtual name on t64 releases; apt resolves it.
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi
  if ! "$python" -c 'import venv, ensurepip' >/dev/null 2>&1; then
    log "python venv support missing: installing python3-venv"
    sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq python3-venv >/dev/null
  fi
else
  log "not a Debian-like system: install EGL + Mesa (libEGL, llvmpipe) yourself"
fi

# 2. Virtual environment.
if [ ! -x "$venv/bin/python" ]; then
  log "creating $venv"
  "$python" -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
fi
pip=("$venv/bin/python" -m pip install -q --disable-pip-version-check)

# 3. torch first, CPU build, only when the service extra is wanted.
if [[ ",$extras," == *",service,"* ]]; then
  if ! "$venv/bin/python" -c 'import torch' >/dev/null 2>&1; then
    # Which build would a plain install pick? A local wheel house or mirror may
    # carry the CPU one (version 2.13.0+cpu); PyPI's has no "+cpu".
    picked="$("$venv/bin/python" -m pip install --dry-run --no-deps --ignore-installed -q \
      --disable-pip-version-check --report - "torch==2.13.0" 2>/dev/null \
      | "$venv/bin/python" -c 'import json, sys; print(json.load(sys.stdin)["install"][0]["metadata"]["version"])' \
      2>/dev/null || true)"
    if [[ "$picked" == *+cpu ]]; then
      log "installing torch==2.13.0 (CPU: $picked)"
      "${pip[@]}" "torch==2.13.0"
    else
      log "installing torch==2.13.0 (CPU) from PyTorch's CPU index"
      "${pip[@]}" "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu \
        --extra-index-url https://pypi.org/simple
    fi
  fi
fi

# 4. The project; re-installed only when pyproject.toml or the extras change.
stamp="$venv/.vipose-install-stamp"
want="$(sha256sum pyproject.toml | cut -d' ' -f1) $extras"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log "installing vipose[$extras] (editable)"
  "${pip[@]}" -e ".[$extras]"
  printf '%s' "$want" > "$stamp"
fi
log "ready: $venv"
