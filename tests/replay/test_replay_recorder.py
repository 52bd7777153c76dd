"""vipose-record: decode failures, Foxglove views, SIGINT on the real command."""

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
from mcap.reader import make_reader

from tests.support.replay import (
    T0,
    camera_info,
    free_port,
    ground_truth,
    imu_batch,
    make_recording,
    peer_config,
    peers,
    read_all,
    wait_matching,
)
from vipose.protocol import CameraImage, ObjectPose, codec
from vipose.protocol.keys import camera_image_key, camera_info_key, gt_key, imu_key, pose_key
from vipose.replay.recorder import Recorder
from vipose.replay.recording import RecordingReader
from vipose.replay.replayer import Replayer

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(60)]


def _wait_written(recorder: Recorder, n: int, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    s = recorder.summary
    while s.total_messages + sum(s.decode_failures.values()) < n:
        assert time.monotonic() < deadline, f"only {s.total_messages} written"
        time.sleep(0.01)


def test_malformed_payloads_are_counted_and_skipped(tmp_path, caplog):
    out = tmp_path / "out.mcap"
    good = [codec.encode(imu_batch(T0 + i * 20_000_000)) for i in range(5)]
    with peers() as (a, b, _ep):
        rec = Recorder(a, out)
        rec.start()
        wait_matching(b, imu_key("rig0"))
        pub = b.declare_publisher(imu_key("rig0"), congestion_control=zenoh.CongestionControl.BLOCK)
        for i, data in enumerate(good):
            pub.put(data)
            pub.put(b"\x00not msgpack" if i % 2 else codec.encode(camera_info(T0))[:-3])
        b.put(imu_key("rig0"), b"")  # empty payload
        b.put("vipose/rig0/camera/info", codec.encode(camera_info(T0)))
        _wait_written(rec, 12)
        summary = rec.stop()
    assert summary.decode_failures == {imu_key("rig0"): 6}
    assert summary.messages == {"imu": 5, "camera_info": 1}
    assert "undecodable payload" in caplog.text
    got = read_all(out)
    assert [d for k, _, d in got if k == imu_key("rig0")] == good  # raw bytes, in order
    # log time = stamp of the last IMU sample, publish time = receive time
    with RecordingReader(out) as r:
        m = next(iter(r.messages([imu_key("rig0")])))
        assert m.log_time_ns == int(imu_batch(T0).stamp_ns[-1])
        assert abs(m.publish_time_ns - time.time_ns()) < 60e9


def test_max_messages_and_foxglove_views(tmp_path):
    out = tmp_path / "fox.mcap"
    rng = np.random.default_rng(0)
    import cv2

    _ok, jpg = cv2.imencode(".jpg", rng.integers(0, 255, (8, 8, 3), dtype=np.uint8))
    image = CameraImage(stamp_ns=T0, frame_id="cam", encoding="jpeg", width=8, height=8,
                        data=jpg.tobytes())
    pose = ObjectPose(rig="rig0", object="box", stamp_ns=T0, frame_id="cam",
                      position=[0, 0, 0.5], orientation=[0, 0, 0, 1], status="tracking",
                      confidence=0.9)
    msgs = [(camera_info_key("rig0"), camera_info(T0)), (camera_image_key("rig0"), image),
            (gt_key("rig0", "box"), ground_truth("rig0", "box", T0, 0.5)),
            (pose_key("rig0", "box"), pose), (imu_key("rig0"), imu_batch(T0))]
    with peers() as (a, b, _ep):
        rec = Recorder(a, out, foxglove=True, max_messages=5)
        rec.start()
        wait_matching(b, imu_key("rig0"))
        for key, m in msgs + msgs:  # twice: the second half is beyond max_messages
            b.put(key, codec.encode(m), congestion_control=zenoh.CongestionControl.BLOCK)
        assert rec.wait() == "max_messages"
        summary = rec.stop()
    assert summary.total_messages == 5 and summary.stop_reason == "max_messages"
    assert summary.foxglove_views == 5  # pose: PoseInFrame + TF; no view for IMU
    from foxglove.messages import FrameTransforms

    from vipose.clients import view

    want = {  # the live view's topics and foxglove-sdk's own messages
        "/rig0/image": view.image_message(image),
        "/rig0/calibration": view.calibration_message(camera_info(T0)),
        "/rig0/box/gt": view.pose_in_frame(ground_truth("rig0", "box", T0, 0.5)),
        "/rig0/box/pose": view.pose_in_frame(pose),
        "/tf": FrameTransforms(transforms=[view.transform_message(pose)]),
    }
    assert set(view.topics("rig0", ("box",))) - set(want) == {"/rig0/scene"}
    with open(out, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        s = reader.get_summary()
        chans = {ch.topic: (s.schemas[ch.schema_id], ch.message_encoding)
                 for ch in s.channels.values() if ch.metadata.get("vipose_view") == "foxglove"}
        assert set(chans) == set(want)
        for topic, (schema, encoding) in chans.items():
            ref = type(want[topic]).get_schema()
            assert (schema.name, schema.encoding, encoding) == (ref.name, "protobuf", "protobuf")
            assert schema.data == ref.data
        data = {ch.topic: m.data for _s, ch, m in reader.iter_messages(topics=list(want))}
    for topic, msg in want.items():
        assert data[topic] == msg.encode(), topic
    # the vipose reader and the replayer skip the views
    assert sorted(k for k, _, _ in read_all(out)) == sorted(k for k, _ in msgs)
    with zenoh.open(peer_config()) as session:
        replay = Replayer(session, out, speed=0).run()
    assert replay.total_messages == 5


def test_record_cli_finishes_a_valid_file_on_sigint(tmp_path):
    src = make_recording(tmp_path / "src.mcap", 0.6)
    out = tmp_path / "rec.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    exe = os.path.join(os.path.dirname(sys.executable), "vipose-record")
    proc = subprocess.Popen([exe, str(out), "--listen", ep, "--json", "-"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with zenoh.open(peer_config(connect=ep)) as session:
            wait_matching(session, "vipose/rig0/imu", timeout=20)
            Replayer(session, src, speed=0).run()
            session.put("vipose/rig0/imu", b"garbage")
            time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    report = json.loads(stdout)
    assert report["total_decode_failures"] == 1 and report["dropped"] == 0
    assert report["stop_reason"] == "stop"
    sent, got = read_all(src), read_all(out)
    assert sorted(got) == sorted(sent)  # valid MCAP with summary, nothing lost
