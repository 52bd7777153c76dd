"""Each extra installs what its commands need: one fresh venv per extra.

``pip install -e '<repo>[extra]'`` into a new ``python -m venv`` (the helpers of
tests/support/venv.py, shared with test_clients_base_install.py, which covers the
base install and ``jpeg``), then the extra's commands run ``--help`` and one small
real action each, and the test asserts which heavy packages are (not) importable.
A command whose extra is missing says which one to install (exit 1, no traceback):
the ``replay`` venv runs ``vipose-synth`` and ``vipose-service`` to see it.

The ``service`` extra installs torch==2.13.0 first, as scripts/setup.sh does: the
CPU wheel of the local wheel house (``2.13.0+cpu``), else PyTorch's CPU index.

Select them with ``-m install`` (with the base install's); most of their time is
pip's. ``VIPOSE_SKIP_BASE_INSTALL=1`` skips them all. The table of commands and
extras (vipose/protocol/commands.py) is checked against pyproject.toml without
installing anything.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.clients import REPO, free_port
from tests.support.venv import SKIP_INSTALLS, _fresh_venv, _run, importable
from vipose.protocol.commands import COMMANDS, install_hint

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
HEAVY = ["torch", "cv2", "pyrender", "trimesh", "scipy", "mcap", "mcap_ros2", "rosbags",
         "foxglove", "PIL", "tqdm"]


def _script(py: str, name: str) -> str:
    """The console script ``name`` of the venv of ``py``."""
    return str(Path(py).parent / name)


def _ok(r, *expected: str) -> None:
    assert r.returncode == 0, r.stdout + r.stderr
    for text in expected:
        assert text in r.stdout + r.stderr, (text, r.stdout, r.stderr)


def _needs_extra(r, extras: str) -> None:
    """Exit 1 with the one-line message naming ``pip install 'vipose[extras]'``."""
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"pip install 'vipose[{extras}]'" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr, r.stderr


# --- without installing: the launcher table against pyproject.toml -------------

def test_every_script_goes_through_the_launcher_table():
    scripts = PYPROJECT["project"]["scripts"]
    assert set(scripts) == set(COMMANDS)
    for name, target in scripts.items():
        assert target == f"vipose.protocol.commands:{name.replace('-', '_')}", name
    extras = set(PYPROJECT["project"]["optional-dependencies"])
    for name, command in COMMANDS.items():
        assert set(command.extras) <= extras, name


def test_a_missing_extra_is_one_line_not_a_traceback(monkeypatch, capsys):
    from vipose.protocol import commands

    def broken(argv=None):
        raise ModuleNotFoundError("No module named 'mcap'", name="mcap")

    monkeypatch.setattr("vipose.replay.replay_cli.main", broken)
    assert commands.launch("vipose-replay", []) == 1
    err = capsys.readouterr().err
    assert err.strip() == ("vipose-replay: needs the 'replay' extra (No module named 'mcap'): "
                           "pip install 'vipose[replay]'")
    assert "torch==2.13.0 --index-url" in install_hint(("service", "replay"))
    assert commands.launch("vipose-protocol", ["example"]) == 0


# --- fresh venvs, one per extra --------------------------------------------------

@pytest.mark.install
@SKIP_INSTALLS
@pytest.mark.timeout(300)
def test_replay_extra(tmp_path):
    py = _fresh_venv(tmp_path, ["-e", f"{REPO}[replay]"])
    assert importable(py, HEAVY) == ["cv2", "trimesh", "mcap", "mcap_ros2", "rosbags", "tqdm"]
    for name, text in (("vipose-replay", "FILE.mcap"), ("vipose-record", "OUT.mcap"),
                       ("vipose-import", "usage:")):
        _ok(_run([_script(py, name), "--help"]), text)
    # record a short silence from a peer of its own, then replay it
    out = tmp_path / "rec.mcap"
    _ok(_run([_script(py, "vipose-record"), str(out), "--duration", "0.3", "--quiet",
              "--listen", f"tcp/127.0.0.1:{free_port()}"], timeout=60))
    assert out.stat().st_size > 0
    # the other extras' commands say what to install
    _needs_extra(_run([_script(py, "vipose-synth"), "--help"]), "synth")
    r = _run([_script(py, "vipose-service"), "--help"])
    _needs_extra(r, "service")
    assert "download.pytorch.org/whl/cpu" in r.stderr


@pytest.mark.install
@SKIP_INSTALLS
@pytest.mark.timeout(300)
def test_synth_extra_renders_a_scene_without_torch(tmp_path):
    py = _fresh_venv(tmp_path, ["-e", f"{REPO}[synth]"])
    assert importable(py, HEAVY) == ["cv2", "pyrender", "trimesh", "scipy", "mcap", "PIL",
                                     "tqdm"]
    _ok(_run([_script(py, "vipose-synth"), "--help"]), "--occlusion")
    out = tmp_path / "scene.mcap"
    _ok(_run([_script(py, "vipose-synth"), "--out", str(out), "--seconds", "0.2",
              "--objects", "sugar_box", "--quiet"], timeout=120, PYOPENGL_PLATFORM="egl"))
    assert out.stat().st_size > 10_000


@pytest.mark.install
@SKIP_INSTALLS
@pytest.mark.timeout(240)
def test_view_extra(tmp_path):
    py = _fresh_venv(tmp_path, ["-e", f"{REPO}[view]"])
    assert importable(py, HEAVY) == ["foxglove"]
    _ok(_run([_script(py, "vipose-view"), "--help"]), "exit codes")
    # a real WebSocket server and Zenoh session, for half a second
    _ok(_run([_script(py, "vipose-view"), "rig0", "--duration", "0.5",
              "--port", str(free_port()), "--listen", f"tcp/127.0.0.1:{free_port()}"],
             timeout=60))


@pytest.mark.install
@SKIP_INSTALLS
@pytest.mark.timeout(240)
def test_ros2_extra(tmp_path):
    py = _fresh_venv(tmp_path, ["-e", f"{REPO}[ros2]"])
    assert importable(py, HEAVY) == ["rosbags"]
    _ok(_run([_script(py, "vipose-publish"), "--help"]), "--ros2")
    # the relay of bridged topics: rosbags' type store, a Zenoh session, half a second
    _ok(_run([_script(py, "vipose-publish"), "drone1", "--ros2", "--imu-topic", "/imu/data",
              "--duration", "0.5", "--listen", f"tcp/127.0.0.1:{free_port()}"], timeout=60))
    _ok(_run([_script(py, "vipose-protocol"), "example"]), "ObjectPose")


@pytest.mark.install
@SKIP_INSTALLS
@pytest.mark.timeout(600)
def test_service_extra(tmp_path):
    py = _fresh_venv(tmp_path, ["torch==2.13.0"], ["-e", f"{REPO}[service]"], timeout=280)
    assert importable(py, HEAVY) == ["torch", "cv2", "pyrender", "trimesh", "scipy", "rosbags",
                                     "PIL"]
    r = _run([py, "-c", "import torch; print(torch.__version__)"])
    assert r.stdout.strip().endswith("+cpu"), r.stdout + r.stderr
    _ok(_run([_script(py, "vipose-service"), "--help"]), "config")
    # the documented default config, written and checked; the service module's imports
    # (torch, the renderer, OpenCV) load
    r = _run([_script(py, "vipose-service"), "config"])
    _ok(r)
    (tmp_path / "service.toml").write_text(r.stdout)
    _ok(_run([_script(py, "vipose-service"), "config", "--check",
              str(tmp_path / "service.toml")]), ": ok")
    _ok(_run([py, "-c", "from vipose.service.node.service import Service; print('OK')"],
             PYOPENGL_PLATFORM="egl"), "OK")
