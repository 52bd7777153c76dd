"""The MCAP recording format: write, read back with CRCs, byte identity."""

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from vipose.protocol import CameraInfo, GroundTruth, ImuBatch, codec
from vipose.protocol.keys import camera_info_key, gt_key, imu_key
from vipose.replay.recording import RecordingError, RecordingReader, RecordingWriter


def _imu(t0: int, n: int = 4) -> ImuBatch:
    st = t0 + np.arange(n, dtype=np.int64) * 5_000_000
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return ImuBatch(frame_id="imu", stamp_ns=st, accel=np.ones((n, 3)), gyro=np.zeros((n, 3)),
                    orientation=q)


def test_write_read_round_trip(tmp_path):
    path = tmp_path / "r.mcap"
    info = CameraInfo(stamp_ns=1, frame_id="cam", width=640, height=480,
                      K=np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]]),
                      distortion_model="none", D=np.zeros(0), T_cam_imu=None)
    with RecordingWriter(path, metadata={"seed": 3, "generator": "test"}) as w:
        w.write(camera_info_key("rig0"), info)
        sent = []
        for k in range(10):
            m = _imu(1_000_000_000 + k * 20_000_000)
            w.write(imu_key("rig0"), m)
            sent.append(codec.encode(m))
        gt = GroundTruth(rig="rig0", object="box", stamp_ns=5, frame_id="cam",
                         position=np.array([0, 0, 1.0]), orientation=np.array([0, 0, 0, 1.0]),
                         visible_fraction=0.5)
        w.write(gt_key("rig0", "box"), gt)
        w.add_metadata("rig/rig0", {"T_cam_imu": np.eye(4).tolist()})
        w.add_attachment("objects/box.glb", b"glTF-data", "model/gltf-binary")

    with RecordingReader(path) as r:
        assert r.keys == {"vipose/rig0/camera/info": "CameraInfo", "vipose/rig0/imu": "ImuBatch",
                          "vipose/rig0/objects/box/gt": "GroundTruth"}
        assert r.rigs() == ["rig0"]
        got = [m.data for m in r.messages([imu_key("rig0")])]
        assert got == sent  # byte identical, in order
        msgs = list(r.messages())
        assert [m.log_time_ns for m in msgs] == sorted(m.log_time_ns for m in msgs)
        assert msgs[0].decode().width == 640
        assert r.metadata_json("vipose")["seed"] == 3
        assert r.metadata_json("rig/rig0")["T_cam_imu"] == np.eye(4).tolist()
        assert r.attachments() == {"objects/box.glb": b"glTF-data"}
        assert r.time_range() == (1, 1_000_000_000 + 9 * 20_000_000 + 15_000_000)

    # any MCAP reader lists the channels with their JSON schemas, CRCs valid
    with open(path, "rb") as fh:
        rd = make_reader(fh, validate_crcs=True)
        s = rd.get_summary()
        names = {sc.name: sc for sc in s.schemas.values()}
        assert set(names) == {"vipose.CameraInfo", "vipose.ImuBatch", "vipose.GroundTruth"}
        assert all(sc.encoding == "jsonschema" for sc in names.values())
        assert "accel" in json.loads(names["vipose.ImuBatch"].data)["properties"]
        assert {c.message_encoding for c in s.channels.values()} == {"msgpack"}
        assert sum(1 for _ in rd.iter_messages()) == 12


def test_corrupt_file_is_refused(tmp_path):
    path = tmp_path / "r.mcap"
    with RecordingWriter(path, compression="none") as w:
        for k in range(5):
            w.write(imu_key("rig0"), _imu(k * 20_000_000))
    data = path.read_bytes()
    (tmp_path / "trunc.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match="trunc.mcap"):
        RecordingReader(tmp_path / "trunc.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError):
        RecordingReader(tmp_path / "junk.mcap")
