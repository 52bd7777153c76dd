"""vipose-replay / vipose-record command lines: help, bad input, exit codes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.support.replay import free_port, make_recording
from vipose.replay import record_cli, replay_cli

BIN = os.path.dirname(sys.executable)


@pytest.mark.parametrize("cli", [replay_cli, record_cli])
def test_help(cli, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "--connect" in out and "--prefix" in out


def test_help_of_installed_command():
    res = subprocess.run([os.path.join(BIN, "vipose-replay"), "--help"], capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 0 and "--init-from-gt" in res.stdout


def test_missing_and_corrupt_files_exit_2(tmp_path, capsys):
    assert replay_cli.main([str(tmp_path / "nope.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "junk.mcap").write_bytes(b"this is not an mcap file")
    assert replay_cli.main([str(tmp_path / "junk.mcap")]) == 2
    assert "not a readable MCAP file" in capsys.readouterr().err
    good = make_recording(tmp_path / "good.mcap", 0.2).read_bytes()
    (tmp_path / "trunc.mcap").write_bytes(good[: len(good) // 2])
    assert replay_cli.main([str(tmp_path / "trunc.mcap")]) == 2
    assert "trunc.mcap" in capsys.readouterr().err


def test_bad_options_exit_2(tmp_path, capsys):
    src = str(make_recording(tmp_path / "r.mcap", 0.2))
    assert replay_cli.main([src, "--keys", "vipose//imu"]) == 2
    assert "invalid key expression" in capsys.readouterr().err
    assert replay_cli.main([src, "--rig-map", "rig0"]) == 2
    assert "--rig-map: expected NAME=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        replay_cli.main([src, "--speed", "-1"])
    assert e.value.code == 2
    assert record_cli.main([str(tmp_path / "o.mcap"), "--keys", "a//b"]) == 2


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_replay_cli_runs_and_reports_json(tmp_path, capsys):
    src = str(make_recording(tmp_path / "r.mcap", 0.4))
    ep = f"tcp/127.0.0.1:{free_port()}"
    code = replay_cli.main([src, "--speed", "0", "--json", "-", "--quiet", "--listen", ep,
                            "--wait-subscribers", "0", "--rig-map", "rig0=r1"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["total_messages"] == 41 and report["messages"]["camera_image"] == 10
    assert report["speed"] == 0 and report["publish_error_ms"] is None


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_replay_cli_ctrl_c_exits_130(tmp_path):
    src = str(make_recording(tmp_path / "r.mcap", 0.4))
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([os.path.join(BIN, "vipose-replay"), src, "--loop", "--listen", ep,
                             "--wait-subscribers", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:  # wait until it replays, then interrupt
            if "replaying" in line:
                break
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "stop reason: stop" in stdout and "camera_image" in stdout
