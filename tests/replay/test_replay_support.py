"""The replay tests' helpers (tests/support/replay.py) write what they claim."""

from __future__ import annotations

import trimesh

from tests.support.replay import glb_box, make_recording, read_all
from vipose.replay.recording import RecordingReader


def test_fixture_recording_reads_back(tmp_path):
    path = make_recording(tmp_path / "r.mcap", 0.2, objects=("box", "can"))
    msgs = read_all(path)
    kinds = [k.rsplit("/", 1)[-1] for k, _, _ in msgs]
    assert kinds.count("image") == 5 and kinds.count("imu") == 10 and kinds.count("gt") == 10
    assert kinds.count("info") == 1
    with RecordingReader(path) as r:
        assert set(r.attachments()) == {"objects/box.glb", "objects/can.glb"}
    assert trimesh.load(trimesh.util.wrap_as_stream(glb_box()), file_type="glb")

