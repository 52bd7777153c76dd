"""Replayer and Recorder over real Zenoh peers on 127.0.0.1."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
import trimesh

from tests.support.replay import (
    FRAME_NS,
    T0,
    make_recording,
    peers,
    read_all,
    wait_matching,
)
from vipose.protocol import ErrorReply, InitRequest, Reply, codec
from vipose.protocol.keys import init_key
from vipose.replay.recorder import Recorder
from vipose.replay.replayer import Replayer

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(60)]


class Collector:
    """A subscriber callback keeping (key, payload, monotonic receive time)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes, float]] = []
        self.lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(),
                                 time.perf_counter()))

    def stamps(self, suffix: str) -> list[int]:
        out = []
        for key, data, _t in self.samples:
            if key.endswith(suffix):
                st = codec.decode(data).stamp_ns
                out.append(int(st[-1]) if isinstance(st, np.ndarray) else int(st))
        return out


def test_replay_to_record_is_byte_identical_and_lossless(tmp_path):
    src = make_recording(tmp_path / "src.mcap", 3.0, objects=("box", "can"))
    out = tmp_path / "out.mcap"
    with peers() as (rec_session, pub_session, _ep):
        recorder = Recorder(rec_session, out)
        recorder.start()
        wait_matching(pub_session, "vipose/rig0/imu")
        t = time.perf_counter()
        summary = Replayer(pub_session, src, speed=1.0, wait_subscribers=5).run()
        wall = time.perf_counter() - t
        time.sleep(0.3)  # let the last samples land
        rsum = recorder.stop()
    assert summary.subscribers_matched
    # paced: never ahead of the recording's clock (a loaded host is late, never early;
    # how late is the replay benchmark's business, not a test's)
    assert 2.8 < wall < 30
    assert summary.messages == {"camera_info": 1, "camera_image": 75, "imu": 150, "gt": 150}
    err = summary.publish_error_ms
    assert err is not None and err["n"] == 376 and err["p50"] >= 0.0
    assert rsum.dropped == 0 and not rsum.decode_failures
    sent, got = read_all(src), read_all(out)
    assert len(got) == len(sent)  # none lost
    for key in {k for k, _, _ in sent}:  # byte identical, same order, per key
        assert [d for k, _, d in got if k == key] == [d for k, _, d in sent if k == key]
    # and the same global order by log time (ties broken by key)
    assert sorted((t, k, d) for k, t, d in got) == sorted((t, k, d) for k, t, d in sent)


def test_speed_factor(tmp_path):
    """Speed 2 takes at least half the recording's span (never ahead of its clock;
    lateness on a loaded host is not judged), speed 0 publishes unpaced: faster than
    that, with no publish error, the same messages."""
    src = make_recording(tmp_path / "src.mcap", 2.0)
    with peers() as (_a, b, _ep):
        t = time.perf_counter()
        fast = Replayer(b, src, speed=2.0).run()
        half = time.perf_counter() - t
        t = time.perf_counter()
        asap = Replayer(b, src, speed=0).run()
        unpaced = time.perf_counter() - t
    span = 1.96  # first to last stamp of the 2 s recording
    assert span / 2 <= half < span / 2 + 10.0
    assert fast.real_time_factor <= 2.0 * 1.02 and fast.publish_error_ms["p50"] >= 0.0
    assert unpaced < half and asap.publish_error_ms is None
    assert asap.total_messages == fast.total_messages == 201


def test_loop_keeps_stamps_increasing(tmp_path):
    src = make_recording(tmp_path / "src.mcap", 0.4)  # 10 frames, 20 IMU batches, 10 GT, 1 info
    col = Collector()
    with peers() as (a, b, _ep):
        sub = a.declare_subscriber("vipose/**", col)
        wait_matching(b, "vipose/rig0/imu")
        summary = Replayer(b, src, speed=0, loop=True, max_messages=41 * 3).run()
        time.sleep(0.2)
        sub.undeclare()
    assert summary.passes == 3 and summary.stop_reason == "max_messages"
    frames = col.stamps("camera/image")
    assert len(frames) == 30
    assert all(b > a for a, b in zip(frames, frames[1:], strict=False))
    # each pass is shifted by the recorded span (first info at T0 to the last IMU
    # sample at T0 + 400 ms) plus one frame period
    shift = 400_000_000 + FRAME_NS
    assert frames[10] - frames[0] == shift and frames[20] - frames[10] == shift
    assert set(np.diff(frames)) == {FRAME_NS, shift - 9 * FRAME_NS}
    imu = col.stamps("imu")
    assert len(imu) == 60 and all(b > a for a, b in zip(imu, imu[1:], strict=False))
    assert col.stamps("camera/info") == sorted(col.stamps("camera/info"))


def test_duration_start_keys_and_rig_map(tmp_path):
    src = make_recording(tmp_path / "src.mcap", 1.0)
    col = Collector()
    with peers() as (a, b, _ep):
        sub = a.declare_subscriber("**", col)
        wait_matching(b, "vipose/drone1/camera/image")
        summary = Replayer(b, src, speed=0, start=0.4, duration=0.2,
                           keys=["vipose/*/camera/**", "vipose/*/objects/*/gt"],
                           rig_map={"rig0": "drone1"}).run()
        time.sleep(0.2)
        sub.undeclare()
    keys = {k for k, _, _ in col.samples}
    assert keys == {"vipose/drone1/camera/image", "vipose/drone1/camera/info",
                    "vipose/drone1/objects/box/gt"}
    first_key, first_data, _ = col.samples[0]
    assert first_key.endswith("camera/info")  # latched from before the start offset
    assert codec.decode(first_data).stamp_ns == T0
    frames = col.stamps("camera/image")
    assert frames[0] == T0 + 10 * FRAME_NS and frames[-1] <= T0 + 15 * FRAME_NS
    gt = [codec.decode(d) for k, d, _ in col.samples if k.endswith("gt")]
    assert {g.rig for g in gt} == {"drone1"}  # the payload follows the key
    assert summary.stop_reason == "duration"


def test_init_from_gt_reaches_service_before_first_frame(tmp_path):
    src = make_recording(tmp_path / "src.mcap", 0.4, objects=("box", "can"))
    events: list[tuple[str, str]] = []
    lock = threading.Lock()

    def service(query) -> None:
        with query:  # every query must be dropped
            req = codec.decode(query.payload.to_bytes(), InitRequest)
            mesh = trimesh.load(trimesh.util.wrap_as_stream(req.mesh_bytes), file_type="glb",
                                force="mesh")
            with lock:
                events.append(("init", req.object))
            assert req.stamp_ns == T0 and req.mesh_format == "glb"
            if req.object == "can":
                query.reply_err(codec.encode(ErrorReply(code="not_found", message="no can")))
                return
            query.reply(str(query.key_expr), codec.encode(
                Reply(ok=True, details={"faces": len(mesh.faces)})))

    def on_image(sample) -> None:
        with lock:
            events.append(("image", str(sample.key_expr)))

    with peers() as (a, b, _ep):
        q = a.declare_queryable("vipose/*/objects/*/init", service)
        sub = a.declare_subscriber("vipose/*/camera/image", on_image)
        wait_matching(b, "vipose/rig0/camera/image")
        summary = Replayer(b, src, speed=0, init_from_gt=True, init_timeout=3).run()
        time.sleep(0.2)
        sub.undeclare()
        q.undeclare()
    assert events[:2] == [("init", "box"), ("init", "can")]
    assert [e for e, _ in events[2:]] == ["image"] * 10
    by_obj = {r.object: r for r in summary.init}
    assert by_obj["box"].status == "ok" and by_obj["box"].details == {"faces": 12}
    assert by_obj["can"].status == "error" and "no can" in by_obj["can"].message
    assert by_obj["box"].key == init_key("rig0", "box")


def test_init_from_gt_without_service_goes_on(tmp_path, caplog):
    src = make_recording(tmp_path / "src.mcap", 0.4)
    with peers() as (_a, b, _ep), caplog.at_level(logging.WARNING):
        t = time.perf_counter()
        summary = Replayer(b, src, speed=0, init_from_gt=True, init_timeout=1.0).run()
        assert time.perf_counter() - t < 2.5
    assert [r.status for r in summary.init] == ["no_reply"]
    assert summary.messages["camera_image"] == 10
    assert "vipose-service start" in caplog.text and "--connect" in caplog.text
