"""The clients work with the base install only (eclipse-zenoh, msgpack, numpy):
no torch, no OpenCV, no pyrender, no PyYAML.

A fresh venv gets ``pip install --no-deps -e <repo>`` (built in pip's isolated
environment from the local package index) plus the three base dependencies,
then imports the clients, runs both CLIs' ``--help``, a pose query with no
service (exit 3) and a publisher without OpenCV (raw and PNG frames work, JPEG
says what to install).

Measured at 15-25 s on the 2-core dev machine while other jobs ran, most of it
pip: under the 30 s bar, so it always runs. ``VIPOSE_SKIP_BASE_INSTALL=1`` skips
it (e.g. a machine without the local index).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from clients_helpers import REPO, free_port

pytestmark = [
    pytest.mark.timeout(240),
    pytest.mark.skipif(os.environ.get("VIPOSE_SKIP_BASE_INSTALL") == "1",
                       reason="VIPOSE_SKIP_BASE_INSTALL=1"),
]

CHECK = textwrap.dedent("""
    import importlib.util, sys
    import vipose.clients.pose_client, vipose.clients.pose_cli
    import vipose.clients.sensor_publisher, vipose.clients.publish_cli, vipose.clients.sources
    heavy = [m for m in ("torch", "cv2", "pyrender", "trimesh", "yaml", "OpenGL")
             if m in sys.modules]
    assert not heavy, heavy
    # and they are really absent, so the imports above prove something
    missing = [m for m in ("torch", "cv2", "pyrender") if importlib.util.find_spec(m) is None]
    assert missing == ["torch", "cv2", "pyrender"], missing
    import numpy as np
    from vipose.clients.image_codec import MissingDependency, encode_image
    assert encode_image(np.zeros((4, 4, 3), np.uint8), "png")[1].startswith(b"\\x89PNG")
    try:
        encode_image(np.zeros((4, 4, 3), np.uint8), "jpeg")
    except MissingDependency as e:
        assert "opencv-python-headless" in str(e)
    else:
        raise AssertionError("jpeg without OpenCV should fail")
    print("OK")
""")


def _run(cmd: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                          cwd="/")


def test_base_install_has_no_torch_or_opencv(tmp_path):
    venv = tmp_path / "venv"
    r = _run([sys.executable, "-m", "venv", str(venv)])
    assert r.returncode == 0, r.stderr
    py, pip = str(venv / "bin" / "python"), str(venv / "bin" / "pip")
    quiet = ["--quiet", "--disable-pip-version-check", "--no-input"]
    r = _run([pip, "install", *quiet, "--no-deps", "-e", str(REPO)], timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    r = _run([pip, "install", *quiet, "eclipse-zenoh", "msgpack", "numpy"], timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    r = _run([py, "-c", CHECK])
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr
    for module in ("pose_cli", "publish_cli"):
        r = _run([py, "-m", f"vipose.clients.{module}", "--help"])
        assert r.returncode == 0 and "exit codes" in r.stdout, r.stderr
    # a real Zenoh session from the base install: nobody answers -> exit 3
    r = _run([py, "-m", "vipose.clients.pose_cli", "get", "rig0", "obj0", "--connect",
              f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.2"])
    assert r.returncode == 3 and "no vipose service answered" in r.stderr, r.stderr
