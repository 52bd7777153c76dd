"""ROS 2 MCAP bags: conversion to vipose messages and replay into the vipose keys."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from mcap_ros2.writer import Writer

from tests.support.replay import peers, wait_matching
from vipose.protocol import CameraImage, CameraInfo, ImuBatch, codec
from vipose.protocol.keys import KeyKind
from vipose.protocol.poses import quat_to_matrix
from vipose.replay.recording import RecordingError
from vipose.replay.replayer import Replayer
from vipose.replay.ros2_source import Ros2Source, is_ros2_file
from vipose.replay.sources import open_source

SEP = "=" * 80
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
IMAGE_DEF = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
"""
COMPRESSED_DEF = "std_msgs/Header header\nstring format\nuint8[] data\n"
IMU_DEF = """std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
"""
QUATERNION = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
INFO_DEF = """std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi
"""
ROI = """MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
"""


def _defs(main: str, *deps: str) -> str:
    """A ros2msg definition in the concatenated format (dependencies after separators)."""
    return main + "".join(f"{SEP}\n{d}" for d in deps)


T0 = 1_600_000_000_000_000_000
W, H = 40, 30
K = [50.0, 0.0, 20.0, 0.0, 52.0, 15.0, 0.0, 0.0, 1.0]


def _header(t: int, frame: str) -> dict:
    return {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000},
            "frame_id": frame}


def _imu_value(i: int) -> tuple[list[float], list[float]]:
    return [0.1 * i, -0.2, 9.81], [0.01, 0.02 * i, -0.03]


def write_bag(path, *, seconds_frames: int = 5, compressed_too: bool = False,
              orientation_known: bool = False) -> None:
    """5 frames at 20 Hz (rgb8, with row padding), IMU at 200 Hz, a camera info per
    frame; optionally a second image topic carrying JPEG CompressedImage."""
    rng = np.random.default_rng(1)
    with open(path, "wb") as fh:
        w = Writer(fh)
        img_s = w.register_msgdef("sensor_msgs/msg/Image", _defs(IMAGE_DEF, HEADER))
        cmp_s = w.register_msgdef("sensor_msgs/msg/CompressedImage", _defs(COMPRESSED_DEF, HEADER))
        imu_s = w.register_msgdef("sensor_msgs/msg/Imu",
                                  _defs(IMU_DEF, HEADER, QUATERNION, VECTOR3))
        info_s = w.register_msgdef("sensor_msgs/msg/CameraInfo", _defs(INFO_DEF, HEADER, ROI))
        imu_i = 0
        for f in range(seconds_frames):
            t = T0 + f * 50_000_000
            for _ in range(10):  # the IMU samples of the frame period before t
                ti = T0 - 50_000_000 + imu_i * 5_000_000 + 5_000_000
                acc, gyr = _imu_value(imu_i)
                w.write_message("/imu0", imu_s, {
                    "header": _header(ti, "imu0"),
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.6, "w": 0.8},
                    "orientation_covariance": [0.01 if orientation_known else -1.0] + [0.0] * 8,
                    "angular_velocity": dict(zip("xyz", gyr, strict=True)),
                    "angular_velocity_covariance": [0.0] * 9,
                    "linear_acceleration": dict(zip("xyz", acc, strict=True)),
                    "linear_acceleration_covariance": [0.0] * 9,
                }, log_time=ti + 1000)
                imu_i += 1
            px = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            padded = np.zeros((H, W * 3 + 8), np.uint8)
            padded[:, : W * 3] = px.reshape(H, W * 3)
            w.write_message("/cam0/image_raw", img_s, {
                "header": _header(t, "cam0"), "height": H, "width": W, "encoding": "rgb8",
                "is_bigendian": 0, "step": W * 3 + 8, "data": padded.tobytes(),
            }, log_time=t + 2000)
            if compressed_too:
                ok, jpg = cv2.imencode(".jpg", px)
                w.write_message("/cam1/compressed", cmp_s, {
                    "header": _header(t, "cam1"), "format": "jpeg", "data": jpg.tobytes(),
                }, log_time=t + 2500)
            w.write_message("/cam0/camera_info", info_s, {
                "header": _header(t, "cam0"), "height": H, "width": W,
                "distortion_model": "plumb_bob", "d": [0.1, -0.05, 0.001, 0.002, 0.0],
                "k": K, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [0.0] * 12,
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                        "do_rectify": False},
            }, log_time=t + 3000)
        w.finish()


def test_ros2_bag_is_detected_and_converted(tmp_path):
    bag = tmp_path / "bag.mcap"
    write_bag(bag)
    assert is_ros2_file(bag)
    src = open_source(bag, rig="euroc")
    assert isinstance(src, Ros2Source)
    assert src.topic_kinds == {"/cam0/image_raw": "image", "/imu0": "imu",
                               "/cam0/camera_info": "info"}
    msgs = list(src.messages())
    src.close()
    images = [m.decoded() for m in msgs if m.kind is KeyKind.CAMERA_IMAGE]
    infos = [m.decoded() for m in msgs if m.kind is KeyKind.CAMERA_INFO]
    imus = [m.decoded() for m in msgs if m.kind is KeyKind.IMU]
    assert {m.key for m in msgs} == {"vipose/euroc/camera/image", "vipose/euroc/imu",
                                     "vipose/euroc/camera/info"}
    assert len(images) == 5 and all(isinstance(i, CameraImage) for i in images)
    img = images[0]
    assert (img.encoding, img.width, img.height, img.frame_id) == ("jpeg", W, H, "cam0")
    assert cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR).shape == (H, W, 3)
    assert [i.stamp_ns for i in images] == [T0 + f * 50_000_000 for f in range(5)]
    info = infos[0]
    assert isinstance(info, CameraInfo) and (info.width, info.height) == (W, H)
    np.testing.assert_array_equal(info.K, np.array(K).reshape(3, 3))
    np.testing.assert_allclose(info.D, [0.1, -0.05, 0.001, 0.002, 0.0])
    assert info.distortion_model == "plumb_bob"
    # IMU: all 50 samples, in order, batched by at most 4, flushed before each frame
    assert all(isinstance(b, ImuBatch) and 1 <= len(b) <= 4 for b in imus)
    stamps = np.concatenate([b.stamp_ns for b in imus])
    assert len(stamps) == 50 and np.all(np.diff(stamps) == 5_000_000)
    acc = np.concatenate([b.accel for b in imus])
    gyr = np.concatenate([b.gyro for b in imus])
    np.testing.assert_allclose(acc[7], _imu_value(7)[0])
    np.testing.assert_allclose(gyr[33], _imu_value(33)[1])
    # covariance[0] == -1: orientation unknown -> gravity-aligned (the measured "up"
    # of the first samples maps to world +z)
    up = acc[0] / np.linalg.norm(acc[0])
    assert quat_to_matrix(imus[0].orientation[0])[2] @ up == pytest.approx(1.0, abs=1e-3)
    # IMU samples up to a frame's stamp go out before the frame
    order = [(m.kind, m.decoded()) for m in msgs]
    for i, (kind, msg) in enumerate(order):
        if kind is KeyKind.CAMERA_IMAGE:
            sent_imu = [int(s) for k, b in order[:i] if k is KeyKind.IMU for s in b.stamp_ns]
            assert max(sent_imu) == msg.stamp_ns


def test_ros2_orientation_raw_images_and_topic_map(tmp_path):
    bag = tmp_path / "bag.mcap"
    write_bag(bag, compressed_too=True, orientation_known=True)
    with pytest.raises(RecordingError, match="several image topics"):
        open_source(bag)
    src = open_source(bag, topic_map={"/cam1/compressed": "image"})
    frames = [m.decoded() for m in src.messages() if m.kind is KeyKind.CAMERA_IMAGE]
    imu = next(m.decoded() for m in src.messages() if m.kind is KeyKind.IMU)
    src.close()
    assert frames[0].frame_id == "cam1" and frames[0].encoding == "jpeg"
    assert (frames[0].width, frames[0].height) == (W, H)  # read from the JPEG header
    np.testing.assert_allclose(imu.orientation[0], [0, 0, 0.6, 0.8])
    raw = Ros2Source(bag, topic_map={"/cam0/image_raw": "image"}, image_encoding="raw")
    frame = next(m.decoded() for m in raw.messages() if m.kind is KeyKind.CAMERA_IMAGE)
    raw.close()
    assert frame.encoding == "rgb8" and frame.pixels().shape == (H, W, 3)
    with pytest.raises(RecordingError, match="not in the bag"):
        open_source(bag, topic_map={"/nope": "image"})


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_ros2_bag_replays_into_vipose_keys(tmp_path):
    bag = tmp_path / "bag.mcap"
    write_bag(bag)
    got: list[tuple[str, bytes]] = []
    with peers() as (a, b, _ep):
        sub = a.declare_subscriber("vipose/**",
                                   lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
        wait_matching(b, "vipose/euroc/imu")
        summary = Replayer(b, open_source(bag, rig="euroc"), speed=4.0).run()
        time.sleep(0.2)
        sub.undeclare()
    assert summary.profile == "ros2" and summary.messages["camera_image"] == 5
    assert len(got) == summary.total_messages
    info = next(codec.decode(d) for k, d in got if k == "vipose/euroc/camera/info")
    np.testing.assert_array_equal(info.K.ravel(), K)
    img = next(codec.decode(d) for k, d in got if k == "vipose/euroc/camera/image")
    assert (img.width, img.height) == (W, H)
    imu = [codec.decode(d) for k, d in got if k == "vipose/euroc/imu"]
    assert sum(len(b) for b in imu) == 50
    np.testing.assert_allclose(imu[0].accel[0], _imu_value(0)[0])
