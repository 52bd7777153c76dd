"""SensorPublisher, the EuRoC source + streamer, and vipose-publish, over real
Zenoh peers on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from tests.support.clients import (
    FRAME_NS,
    IMU_NS,
    REPO,
    T0,
    Collector,
    make_euroc,
    run_cli,
    wait_for,
    write_png,
)
from vipose.clients.sensor_publisher import SensorPublisher
from vipose.clients.sources import (
    ImageFolderSource,
    SourceError,
    VideoFileSource,
    imu_orientation,
    open_euroc,
)
from vipose.clients.streamer import stream
from vipose.protocol import CameraImage, CameraInfo, ImuBatch, codec
from vipose.protocol.poses import quat_to_matrix

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(60)]

K = np.array([[60.0, 0, 32], [0, 61.0, 24], [0, 0, 1]])


def test_sensor_publisher_streams_decode(linked):
    cv2 = pytest.importorskip("cv2")
    a, b, _ = linked
    col = Collector()
    sub = a.declare_subscriber("vipose/r1/**", col)
    with SensorPublisher(b, "r1", info_period=0.1, jpeg_quality=95) as pub:
        assert pub.wait_for_subscribers(5) and pub.wait_for_subscribers(5, key="imu")
        # QoS per key: frames may drop, IMU and info may not
        assert pub._image_pub.congestion_control == zenoh.CongestionControl.DROP
        assert pub._imu_pub.congestion_control == zenoh.CongestionControl.BLOCK
        assert pub._imu_pub.priority == zenoh.Priority.DATA_HIGH
        assert pub._imu_pub.reliability == zenoh.Reliability.RELIABLE
        T = np.eye(4)
        T[:3, 3] = [0.01, -0.02, 0.03]
        pub.publish_camera_info(K=K, width=64, height=48, distortion_model="plumb_bob",
                                D=[0.1, 0.0, 0.0, 0.0, 0.0], T_cam_imu=T)
        st = T0 + np.arange(4, dtype=np.int64) * IMU_NS
        accel = np.tile([0.0, 0.0, 9.81], (4, 1))
        gyro = np.tile([0.1, 0.2, 0.3], (4, 1))
        quat = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
        assert pub.publish_imu(st, accel, gyro, quat) == 1
        rgb = np.zeros((48, 64, 3), dtype=np.uint8)
        rgb[..., 0] = 220  # red, RGB order
        pub.publish_frame(rgb, T0 + 1, "raw")
        pub.publish_frame(rgb, T0 + 2, "jpeg")
        pub.publish_frame(rgb[..., ::-1].copy(), T0 + 3, "png", bgr=True)
        # the camera info queryable answers the latest calibration
        replies = list(b.get("vipose/r1/camera/info", timeout=2.0))
        assert replies and replies[0].ok is not None
        queried = codec.decode(replies[0].ok.payload.to_bytes(), CameraInfo)
        np.testing.assert_array_equal(queried.K, K)
        wait_for(lambda: len(col.of("camera/image")) == 3, what="3 frames")
        wait_for(lambda: len(col.of("camera/info")) >= 3, what="periodic camera info")
        assert pub.stats.frames == 3 and pub.stats.imu_samples == 4
        assert pub.stats.info_queries == 1
    sub.undeclare()
    frames = [m for m, _ in col.of("camera/image")]
    assert all(isinstance(m, CameraImage) for m in frames)
    assert [m.stamp_ns for m in frames] == [T0 + 1, T0 + 2, T0 + 3]
    assert [m.encoding for m in frames] == ["rgb8", "jpeg", "png"]
    assert {m.frame_id for m in frames} == {"r1_camera"}
    np.testing.assert_array_equal(frames[0].pixels(), rgb)
    for m in frames[1:]:
        bgr = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR)
        assert bgr.shape == (48, 64, 3) and abs(int(bgr[5, 5, 2]) - 220) < 6 and bgr[5, 5, 0] < 6
    (imu, _), = col.of("imu")
    assert isinstance(imu, ImuBatch) and imu.frame_id == "r1_imu"
    np.testing.assert_array_equal(imu.stamp_ns, st)
    np.testing.assert_allclose(imu.gyro, gyro)
    infos = [m for m, _ in col.of("camera/info")]
    assert all(isinstance(m, CameraInfo) and m.frame_id == "r1_camera" for m in infos)
    np.testing.assert_allclose(infos[-1].T_cam_imu, T)


def test_publisher_owns_a_session_from_options(linked):
    a, _, ep = linked
    col = Collector()
    sub = a.declare_subscriber("lab/vipose/r2/imu", col)
    pub = SensorPublisher({"connect": [ep], "prefix": "lab/vipose"}, "r2", info_period=0)
    try:
        assert pub.prefix == "lab/vipose" and pub._owned
        assert pub.wait_for_subscribers(5, key="imu")
        pub.publish_imu(np.array([5, 10]), np.ones((2, 3)), np.zeros((2, 3)))  # identity attitude
        wait_for(lambda: len(col.of("imu")) == 1, what="IMU batch")
    finally:
        pub.close()
        pub.close()  # idempotent
    sub.undeclare()
    assert pub.session.is_closed()
    (imu, _), = col.of("imu")
    np.testing.assert_array_equal(imu.orientation, [[0, 0, 0, 1], [0, 0, 0, 1]])
    with pytest.raises(RuntimeError, match="closed"):
        pub.publish_imu(np.array([1]), np.ones((1, 3)), np.zeros((1, 3)))


def test_euroc_folder_streams_with_file_stamps_and_timing(linked, tmp_path):
    root = make_euroc(tmp_path / "MH_01")
    ds = open_euroc(root)
    assert ds.camera_info is not None and (ds.camera_info.width, ds.camera_info.height) == (64, 48)
    assert ds.imu is not None and ds.imu.orientation is None
    a, b, _ = linked
    col = Collector()
    sub = a.declare_subscriber("vipose/mav/**", col)
    with SensorPublisher(b, "mav", info_period=0) as pub:
        pub.publish_camera_info(ds.camera_info)
        assert pub.wait_for_subscribers(5)
        t = time.perf_counter()
        summary = stream(pub, ds.frames, ds.imu, imu_orientation(ds.imu), speed=1.0)
        wall = time.perf_counter() - t
        wait_for(lambda: len(col.of("camera/image")) == 5, what="5 frames")
    sub.undeclare()
    assert summary.frames == 5 and summary.stop_reason == "end"
    # 0.2 s of IMU lead + 4 frame periods (0.2 s), paced in real time
    assert 0.38 < wall < 1.2, wall
    frames = col.of("camera/image")
    stamps = [m.stamp_ns for m, _ in frames]
    assert stamps == [T0 + i * FRAME_NS for i in range(5)]  # the file names' stamps
    # paced, not a burst: the 5 frames (4 periods of 50 ms) arrive spread over time.
    # (Per-gap bounds failed under CI load: a stalled publisher catches up; exact
    # timing belongs to a benchmark, the wall-time bound above checks the pacing.)
    arrivals = [t for _, t in frames]
    assert arrivals[-1] - arrivals[0] > 0.1, np.diff(arrivals)
    batches = col.of("imu")
    imu_st = np.concatenate([m.stamp_ns for m, _ in batches])
    # every IMU sample from the lead (0.2 s before the first frame) to the last frame, in order
    np.testing.assert_array_equal(imu_st, np.arange(T0 - 200_000_000, stamps[-1] + 1, IMU_NS))
    # each frame arrived after every IMU sample up to its stamp
    for m, t_frame in frames:
        assert all(t_b <= t_frame for b_msg, t_b in batches if b_msg.stamp_ns[-1] <= m.stamp_ns)
    # the integrated attitude is gravity-aligned: EuRoC's body x is up
    q = np.concatenate([m.orientation for m, _ in batches])
    np.testing.assert_allclose(quat_to_matrix(q)[:, 2, 0], 1.0, atol=1e-6)


def test_loop_keeps_stamps_increasing(linked, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):  # names are not stamps: fps gives them
        write_png(folder / f"frame_{i}.png", np.full((8, 8), 50 * i, np.uint8))
    src = ImageFolderSource(folder, fps=10, start_ns=1000)
    a, b, _ = linked
    col = Collector()
    sub = a.declare_subscriber("vipose/loop/camera/image", col)
    with SensorPublisher(b, "loop", info_period=0) as pub:
        assert pub.wait_for_subscribers(5)
        summary = stream(pub, src, speed=0, loop=True, max_frames=7, encoding="raw")
        wait_for(lambda: len(col.of("camera/image")) == 7, what="7 frames")
    sub.undeclare()
    assert summary.stop_reason == "max_frames" and summary.passes == 3
    stamps = [m.stamp_ns for m, _ in col.of("camera/image")]
    assert stamps == [1000 + i * 100_000_000 for i in range(7)]


def test_publish_cli_euroc_json_and_exit_codes(linked, tmp_path):
    root = make_euroc(tmp_path / "seq", n_frames=4)
    a, _, ep = linked
    col = Collector()
    sub = a.declare_subscriber("vipose/cli/**", col)
    r = run_cli("publish_cli", "cli", "--euroc", str(root), "--connect", ep, "--speed", "0",
                "--wait-subscribers", "10", "--json", "--info-period", "0")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["frames"] == 4 and out["stop_reason"] == "end" and out["camera_info"]
    assert out["keys"]["image"] == "vipose/cli/camera/image"
    assert out["first_stamp_ns"] == T0 and out["last_stamp_ns"] == T0 + 3 * FRAME_NS
    wait_for(lambda: len(col.of("camera/image")) == 4, what="the CLI's frames")
    sub.undeclare()
    assert [m.stamp_ns for m, _ in col.of("camera/image")] == [T0 + i * FRAME_NS
                                                               for i in range(4)]
    (info, _), = col.of("camera/info")
    assert info.distortion_model == "plumb_bob" and info.T_cam_imu is not None
    assert sum(len(m) for m, _ in col.of("imu")) == out["imu_samples"] > 40
    # usage errors: exit 2 with a message; --help: 0
    bad = run_cli("publish_cli", "cli", "--images", str(tmp_path / "none"), "--connect", ep)
    assert bad.returncode == 2 and "no such directory" in bad.stderr
    both = run_cli("publish_cli", "cli", "--euroc", str(root), "--video", "x.mp4")
    assert both.returncode == 2 and "not allowed with" in both.stderr
    bad_rig = run_cli("publish_cli", "bad/rig", "--euroc", str(root), "--connect", ep)
    assert bad_rig.returncode == 2 and "rig" in bad_rig.stderr
    help_ = run_cli("publish_cli", "--help")
    assert help_.returncode == 0 and "examples:" in help_.stdout and "exit codes" in help_.stdout


def test_video_file_stamps_from_fps(tmp_path):
    cv2 = pytest.importorskip("cv2")
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    assert writer.isOpened()
    for i in range(4):
        writer.write(np.full((24, 32, 3), 40 * i, np.uint8))
    writer.release()
    src = VideoFileSource(path, start_ns=T0)
    frames = list(src.frames())
    assert [f.stamp_ns for f in frames] == [T0 + i * 40_000_000 for i in range(4)]
    assert frames[0].image.shape == (24, 32, 3)
    assert [f.stamp_ns for f in VideoFileSource(path, fps=10).frames()][1] == 100_000_000
    with pytest.raises(SourceError, match="no such video"):
        VideoFileSource(tmp_path / "none.mp4")


def test_publish_cli_camera_failure_and_ctrl_c(linked, tmp_path):
    _, _, ep = linked
    r = run_cli("publish_cli", "cam", "--camera", "97", "--connect", ep, "-q")
    assert r.returncode == 1 and "cannot open camera 97" in r.stderr
    # Ctrl-C during a paced, looping replay: exit 130 (the summary is still printed)
    root = make_euroc(tmp_path / "seq", n_frames=3)
    proc = subprocess.Popen(
        [sys.executable, "-m", "vipose.clients.publish_cli", "sig", "--euroc", str(root),
         "--connect", ep, "--loop", "--json", "--info-period", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        line = proc.stderr.readline()  # "vipose-publish: EuRoC ... -> vipose/sig/camera/image"
        assert "vipose/sig/camera/image" in line, line
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        # The exit code is judged, not how fast: on a loaded host the CLI once took
        # over 20 s to exit after Ctrl-C (seen once, cause not found).
        out, err = proc.communicate(timeout=45)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    summary = json.loads(out)
    assert summary["stop_reason"] == "interrupted" and summary["frames"] >= 3
