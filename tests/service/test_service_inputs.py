"""Bad and missing sensor data: counted, logged drops; other rigs unaffected."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from tests.support.service import (
    Collector,
    FakeRig,
    H,
    W,
    camera_info,
    client,
    get_one,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.protocol import codec
from vipose.protocol.keys import camera_image_key, camera_info_key, imu_key, init_key
from vipose.protocol.messages import CameraImage, CameraInfo, ImuBatch
from vipose.service.node.config import LimitsConfig

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(60)]


def _imu(stamps, gyro=None) -> ImuBatch:
    n = len(stamps)
    return ImuBatch(frame_id="imu", stamp_ns=np.asarray(stamps, np.int64),
                    accel=np.tile([0.0, 0.0, 9.81], (n, 1)),
                    gyro=np.zeros((n, 3)) if gyro is None else gyro,
                    orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


def _tamper(msg, **fields) -> bytes:
    """``msg`` encoded with some wire fields replaced (what a broken sender might send)."""
    doc = msgpack.unpackb(codec.encode(msg), raw=False)
    for k, v in fields.items():
        if isinstance(v, dict):
            doc[k].update(v)
        else:
            doc[k] = v
    return msgpack.packb(doc, use_bin_type=True)


def _frame(stamp: int, data: bytes | None = None, encoding: str = "rgb8", w: int = W,
           h: int = H) -> bytes:
    img = data if data is not None else np.full((h, w, 3), 128, np.uint8).tobytes()
    return codec.encode(CameraImage(stamp_ns=stamp, frame_id="cam", encoding=encoding,
                                    width=w, height=h, data=img))


def test_malformed_and_missing_inputs_are_counted_drops(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model,
                         limits=LimitsConfig(max_payload_bytes=1_000_000,
                                             max_mesh_bytes=500_000, max_rigs=3))
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s) as rig:
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        wait_for(lambda: svc.registry.known("rig0"), 5, "rig0 heard")
        ok, rep = get_one(s, init_key("rig0", "sugar_box"), init_request("sugar_box", rig.now()))
        assert ok and rep.ok
        wait_for(lambda: len(poses.messages()) >= 3, 10, "rig0 tracking")

        c0 = svc.stats.counters()
        bad_img = camera_image_key("bad")
        bad_imu = imu_key("bad")
        t = time.monotonic_ns()
        # image key: not msgpack, another message type, wrong raw size, NaN-free but
        # mislabelled jpeg, oversized payload
        s.put(bad_img, b"\x00garbage")
        s.put(bad_img, codec.encode(_imu([t])))
        good = _frame(t)
        s.put(bad_img, _tamper(CameraImage(stamp_ns=t, frame_id="c", encoding="rgb8", width=W,
                                           height=H, data=b"\1" * (W * H * 3)), width=W + 1))
        s.put(bad_img, _tamper(codec.decode(good), encoding="jpeg"))
        s.put(bad_img, b"\0" * 1_200_000)
        # IMU key: garbage, NaN, wrong shape, negative stamp
        s.put(bad_imu, b"\x93\x01\x02")
        nan = np.full(3, np.nan).tobytes()
        s.put(bad_imu, _tamper(_imu([t]), gyro={"data": nan}))
        s.put(bad_imu, _tamper(_imu([t, t + 1]), accel={"shape": [3, 2]}))
        s.put(bad_imu, _tamper(_imu([t]), stamp_ns={"data": np.array([-5], "<i8").tobytes()}))
        wait_for(lambda: svc.stats.counter("frames_dropped_decode") - c0.get(
            "frames_dropped_decode", 0) >= 5 and svc.stats.counter("imu_decode_errors") >= 4,
                 5, "the bad payloads counted")
        c = svc.stats.counters()
        assert c["frames_dropped_decode"] - c0.get("frames_dropped_decode", 0) == 5
        assert c["imu_decode_errors"] - c0.get("imu_decode_errors", 0) == 4
        # nothing of rig 'bad' decoded: it was never made live, so no per-rig counters
        assert not [k for k in c if k.endswith("--bad")]

        # a rig without camera info: frames dropped and counted
        for i in range(3):
            s.put(camera_image_key("nocam"), _frame(t + i))
        wait_for(lambda: svc.stats.counter("frames_dropped_no_camera_info--nocam") == 3, 5,
                 "frames without camera info dropped")

        # a rig fed by hand: wrong size, undecodable jpeg, out-of-order, then a good frame
        s.put(camera_info_key("hand"), codec.encode(camera_info(t)))
        wait_for(lambda: svc.registry.known("hand"), 5, "rig 'hand' heard")
        ok, rep = get_one(s, init_key("hand", "can"),
                          init_request("can", t, catalogue="tomato_soup_can"))
        assert ok and rep.ok, rep
        hand = Collector()
        s.declare_subscriber("vipose/hand/objects/*/pose", hand)
        time.sleep(0.3)

        def put_and_settle(payload: bytes) -> None:
            n = svc.stats.counter("frames_processed--hand") + svc.stats.counter(
                "frames_dropped--hand")
            s.put(camera_image_key("hand"), payload)
            wait_for(lambda: svc.stats.counter("frames_processed--hand") + svc.stats.counter(
                "frames_dropped--hand") > n, 5, "the frame handled")

        put_and_settle(_frame(t + 10, w=W // 2, h=H // 2))
        put_and_settle(_frame(t + 20, data=b"\xff\xd8\xff" + b"\0" * 100, encoding="jpeg"))
        put_and_settle(_frame(t + 30))
        put_and_settle(_frame(t + 25))  # older than the last processed frame
        put_and_settle(_frame(t + 40))
        c = svc.stats.counters()
        assert c["frames_dropped_bad_image--hand"] == 1
        assert c["frames_dropped_decode--hand"] == 1
        assert c["frames_dropped_out_of_order--hand"] == 1
        assert c["frames_processed--hand"] == 2
        wait_for(lambda: len(hand.messages()) == 2, 5, "two poses of rig 'hand'")
        assert [p.stamp_ns for p in hand.messages()] == [t + 30, t + 40]

        # IMU gaps, duplicates, out of order: kept sorted and counted by the buffer
        imu = imu_key("hand")
        s.put(imu, codec.encode(_imu([t, t + 5_000_000, t + 10_000_000])))
        s.put(imu, codec.encode(_imu([t + 5_000_000])))  # duplicate
        s.put(imu, codec.encode(_imu([t + 2_500_000])))  # out of order
        s.put(imu, codec.encode(_imu([t + 500_000_000])))  # after a 0.49 s gap
        wait_for(lambda: svc.stats_snapshot().counters.get("imu_received--hand", 0) == 6, 5,
                 "IMU counted")
        c = svc.stats_snapshot().counters
        assert c["imu_duplicates--hand"] == 1
        assert c["imu_out_of_order--hand"] == 1
        assert c["imu_gaps--hand"] == 1
        assert len(svc.registry.get("hand").imu) == 5

        # a fourth rig is over limits.max_rigs=3 (rig0, nocam, hand): dropped, counted
        # (nocam and hand made to stand above it: else the lower one gives its slot)
        for rig in ("nocam", "hand"):
            state = svc.registry.get(rig)
            with state.lock:
                state.first_heard, state.last_heard = time.monotonic() - 5, time.monotonic()
        s.put(camera_image_key("extra"), _frame(t))
        wait_for(lambda: svc.stats.counter("frames_dropped_rig_limit") == 1, 5,
                 "the rig-limit drop")  # (a rig refused a slot has no per-rig counters)
        assert svc.stats.counter("rigs_refused") == 1
        assert svc.registry.get("extra") is None

        # and rig0 kept tracking through all of it
        n = len(poses.messages())
        wait_for(lambda: len(poses.messages()) >= n + 3, 5, "rig0 still tracking")
        # (stale: re-validated after a processing gap of more than stale_after_s)
        statuses = {p.status for p in poses.messages()}
        assert statuses <= {"tracking", "stale"} and "tracking" in statuses


def test_a_distorted_camera_is_undistorted_once_per_frame(tmp_path, still_model):
    # the service undoes the lens once per frame before tracking: its `undistort` stage
    pin = camera_info()
    info = CameraInfo(stamp_ns=0, frame_id="cam", width=pin.width, height=pin.height, K=pin.K,
                      distortion_model="plumb_bob",
                      D=np.array([-0.28, 0.074, 0.0002, 0.00002, 0.0]), T_cam_imu=np.eye(4))
    with running(service_config(tmp_path, still_model)) as (svc, ep), client(ep) as s:
        pub = s.declare_publisher(camera_info_key("rig0"))
        with FakeRig(s, info=False) as rig:
            deadline = time.monotonic() + 5
            while not svc.registry.known("rig0") or svc.registry.get("rig0").intr is None:
                pub.put(codec.encode(info))
                assert time.monotonic() < deadline, "camera info not heard"
                time.sleep(0.05)
            assert svc.registry.get("rig0").intr.distortion_model == "plumb_bob"
            ok, rep = get_one(s, init_key("rig0", "sugar_box"),
                              init_request("sugar_box", rig.now(), catalogue="sugar_box"))
            assert ok and rep.ok, rep
            wait_for(lambda: svc.stats.counters().get("frames_processed", 0) >= 3, 10,
                     "tracked frames")
        stats = svc.stats_snapshot()
        assert "undistort" in stats.latencies and stats.latencies["undistort"]["p50"] > 0
