"""Helpers shared by the replay/record tests (``from tests.support.replay import ...``):
small recordings written with RecordingWriter, Zenoh peers on loopback.
tests/replay/test_replay_support.py checks them."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
import zenoh

from tests.support.clients import peers as peers
from vipose.bench.common import free_port as free_port
from vipose.bench.common import peer_config as peer_config
from vipose.protocol import CameraImage, CameraInfo, GroundTruth, ImuBatch
from vipose.protocol.keys import camera_image_key, camera_info_key, gt_key, imu_key
from vipose.replay.recording import RecordingReader, RecordingWriter

T0 = 1_700_000_000_000_000_000  # a realistic sensor epoch, ns
FRAME_NS = 40_000_000  # 25 Hz
IMU_NS = 5_000_000  # 200 Hz


def wait_matching(pub_session: zenoh.Session, key: str, timeout: float = 5.0) -> None:
    """Block until a subscriber to ``key`` is known to ``pub_session``."""
    pub = pub_session.declare_publisher(key)
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching:
        assert time.monotonic() < deadline, f"no subscriber matched {key}"
        time.sleep(0.005)
    pub.undeclare()


def glb_box() -> bytes:
    """A tiny GLB mesh (a 5 cm cube)."""
    return trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(file_type="glb")


def jpeg(rng: np.random.Generator, w: int = 64, h: int = 48) -> bytes:
    ok, data = cv2.imencode(".jpg", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    assert ok
    return data.tobytes()


def camera_info(stamp: int, w: int = 64, h: int = 48) -> CameraInfo:
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    return CameraInfo(stamp_ns=stamp, frame_id="cam", width=w, height=h, K=K,
                      distortion_model="plumb_bob", D=np.array([0.1, -0.01, 0, 0, 0.001]))


def imu_batch(t_first: int, n: int = 4) -> ImuBatch:
    st = t_first + np.arange(n, dtype=np.int64) * IMU_NS
    k = (st - T0).astype(np.float64) / 1e9
    accel = np.stack([np.sin(k), np.cos(k), 9.81 + 0 * k], axis=1)
    gyro = np.stack([0.1 * k, -0.2 * k, 0.3 + 0 * k], axis=1)
    return ImuBatch(frame_id="imu", stamp_ns=st, accel=accel, gyro=gyro,
                    orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


def ground_truth(rig: str, obj: str, stamp: int, z: float) -> GroundTruth:
    return GroundTruth(rig=rig, object=obj, stamp_ns=stamp, frame_id="cam",
                       position=np.array([0.01, -0.02, z]),
                       orientation=np.array([0.0, 0.0, 0.0, 1.0]), visible_fraction=0.9)


def make_recording(path: Path, seconds: float = 1.0, *, rig: str = "rig0",
                   objects: tuple[str, ...] = ("box",), seed: int = 0) -> Path:
    """A small vipose recording: 25 Hz JPEG frames + GT per object, 200 Hz IMU in
    batches of 4, one camera info, mesh attachments. Stamps start at T0."""
    rng = np.random.default_rng(seed)
    n_frames = int(round(seconds * 25))
    with RecordingWriter(path, metadata={"generator": "test"}) as w:
        w.write(camera_info_key(rig), camera_info(T0))
        for i in range(n_frames):
            t = T0 + i * FRAME_NS
            for obj in objects:
                w.write(gt_key(rig, obj), ground_truth(rig, obj, t, 0.5 + 0.001 * i))
            w.write(camera_image_key(rig), CameraImage(
                stamp_ns=t, frame_id="cam", encoding="jpeg", width=64, height=48,
                data=jpeg(rng)))
            for b in range(2):  # two batches of 4 per frame period (200 Hz)
                w.write(imu_key(rig), imu_batch(t + b * 4 * IMU_NS + IMU_NS))
        for obj in objects:
            w.add_attachment(f"objects/{obj}.glb", glb_box(), "model/gltf-binary")
        w.add_metadata(f"rig/{rig}", {"imu_rate_hz": 200})
    return path


def read_all(path: Path) -> list[tuple[str, int, bytes]]:
    """(key, log time, data) of every vipose message, in log-time order."""
    with RecordingReader(path) as r:
        return [(m.key, m.log_time_ns, m.data) for m in r.messages() if m.type_name]

