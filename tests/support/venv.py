"""Fresh virtual environments for the install tests (tests/clients/test_clients_base_install.py,
tests/clients/test_clients_extras.py): a new ``python -m venv``, ``pip install`` into it,
commands run with this venv's environment variables stripped.

``VIPOSE_SKIP_BASE_INSTALL=1`` skips every test that uses them (e.g. a machine
without the local index or network).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

#: Skips the fresh-venv tests (pip's time, the network or the local index).
SKIP_INSTALLS = pytest.mark.skipif(os.environ.get("VIPOSE_SKIP_BASE_INSTALL") == "1",
                                   reason="VIPOSE_SKIP_BASE_INSTALL=1")


def clean_env() -> dict[str, str]:
    """This process's environment without the venv / PYTHONPATH of the test run."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}


def _run(cmd: list[str], timeout: float = 120, **env: str) -> subprocess.CompletedProcess:
    """``cmd`` from ``/`` (not the checkout: no accidental imports from it)."""
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**clean_env(), **env}, cwd="/")


def _fresh_venv(tmp_path: Path, *installs: list[str], timeout: float = 180) -> str:
    """A new venv under ``tmp_path`` after each ``pip install <args>``; its python."""
    venv = tmp_path / "venv"
    r = _run([sys.executable, "-m", "venv", str(venv)])
    assert r.returncode == 0, r.stderr
    # --no-compile: no .pyc for every file of torch & co. up front (the service venv: 140 -> 94 s)
    quiet = ["--quiet", "--disable-pip-version-check", "--no-input", "--no-compile"]
    for args in installs:
        r = _run([str(venv / "bin" / "pip"), "install", *quiet, *args], timeout=timeout)
        assert r.returncode == 0, r.stdout + r.stderr
    return str(venv / "bin" / "python")


def importable(py: str, modules: list[str]) -> list[str]:
    """Which of ``modules`` (top-level names) the venv of ``py`` can import."""
    code = ("import importlib.util as u, sys; "
            "print(' '.join(m for m in sys.argv[1:] if u.find_spec(m)))")
    r = _run([py, "-c", code, *modules])
    assert r.returncode == 0, r.stderr
    return r.stdout.split()
