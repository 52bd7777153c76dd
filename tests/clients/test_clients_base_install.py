"""The clients work with the base install only (eclipse-zenoh, msgpack, numpy):
no torch, no OpenCV, no pyrender, no PyYAML.

A fresh venv gets ``pip install --no-deps -e <repo>`` (built in pip's isolated
environment from the local package index) plus the three base dependencies,
then imports the clients, runs both CLIs' ``--help``, a pose query with no
service (exit 3) and a publisher without OpenCV (raw and PNG frames work, JPEG
says what to install).

A second fresh venv gets ``pip install -e '<repo>[jpeg]'`` (the light extra,
Pillow) and runs the README's drone-side example against a listening peer here:
JPEG frames arrive, and neither torch nor OpenCV is installed.

Most of their time is pip's. ``VIPOSE_SKIP_BASE_INSTALL=1`` skips both (e.g. a
machine without the local index); the other extras: test_clients_extras.py
(``-m install`` selects them all).
"""

from __future__ import annotations

import subprocess
import textwrap

import pytest
import zenoh

from tests.support.clients import REPO, Collector, free_port, peer_config, wait_for
from tests.support.venv import SKIP_INSTALLS, _fresh_venv, _run, clean_env
from vipose.protocol.messages import CameraImage, CameraInfo, ImuBatch

pytestmark = [pytest.mark.timeout(240), pytest.mark.install, SKIP_INSTALLS]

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
        assert "opencv-python-headless" in str(e) and "vipose[jpeg]" in str(e)
    else:
        raise AssertionError("jpeg without OpenCV should fail")
    print("OK")
""")


def test_base_install_has_no_torch_or_opencv(tmp_path):
    py = _fresh_venv(tmp_path, ["--no-deps", "-e", str(REPO)],
                     ["eclipse-zenoh", "msgpack", "numpy"])
    r = _run([py, "-c", CHECK])
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr
    for module in ("pose_cli", "publish_cli"):
        r = _run([py, "-m", f"vipose.clients.{module}", "--help"])
        assert r.returncode == 0 and "exit codes" in r.stdout, r.stderr
    # a real Zenoh session from the base install: nobody answers -> exit 3
    r = _run([py, "-m", "vipose.clients.pose_cli", "get", "rig0", "obj0", "--connect",
              f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.2"])
    assert r.returncode == 3 and "no vipose service answered" in r.stderr, r.stderr


# The README's drone-side example, with data and an endpoint around it; run until
# the test has seen its messages (the first puts may go out before the link is up).
DRONE_PREAMBLE = textwrap.dedent("""
    import os, sys, time
    import numpy as np
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    T_cam_imu = np.eye(4)
    rgb_image = np.zeros((480, 640, 3), np.uint8)
    rgb_image[:, :320, 0] = 255
    done, deadline = sys.argv[1], time.monotonic() + 60
    while not os.path.exists(done) and time.monotonic() < deadline:
        stamp_ns = time.monotonic_ns()
        stamps_ns = stamp_ns - np.arange(3, -1, -1, dtype=np.int64) * 5_000_000
        accel = np.tile([0.0, 0.0, 9.81], (4, 1))
        gyro = np.zeros((4, 3))
        orientation = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
""")


def _readme_drone_example(endpoint: str) -> str:
    readme = (REPO / "README.md").read_text()
    block = readme.split("Drone side", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert "publish_frame" in block and "tcp/127.0.0.1:7447" in block
    body = textwrap.indent(block.replace("tcp/127.0.0.1:7447", endpoint), "    ")
    return DRONE_PREAMBLE + body + "    time.sleep(0.2)\n"


def test_jpeg_extra_runs_the_readme_drone_example_without_torch(tmp_path):
    py = _fresh_venv(tmp_path, ["-e", f"{REPO}[jpeg]"])
    r = _run([py, "-c", "import importlib.util as u; "
              "print([m for m in ('torch', 'cv2', 'PIL') if u.find_spec(m)])"])
    assert r.stdout.split() == ["['PIL']"], r.stdout + r.stderr

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    script, done = tmp_path / "drone.py", tmp_path / "done"
    script.write_text(_readme_drone_example(endpoint))
    got = Collector()
    session = zenoh.open(peer_config(listen=endpoint))
    try:
        session.declare_subscriber("vipose/rig0/**", got)
        proc = subprocess.Popen([py, str(script), str(done)], env=clean_env(), cwd="/",
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: got.of("/camera/image") and got.of("/imu")
                     and got.of("/camera/info") or proc.poll() is not None, 60,
                     "the drone example's frame, IMU and camera info")
            done.touch()
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0, out + err
    finally:
        session.close()
    frame = got.of("/camera/image")[0][0]
    assert isinstance(frame, CameraImage)
    assert (frame.encoding, frame.width, frame.height) == ("jpeg", 640, 480)
    assert isinstance(got.of("/imu")[0][0], ImuBatch)
    assert isinstance(got.of("/camera/info")[0][0], CameraInfo)
