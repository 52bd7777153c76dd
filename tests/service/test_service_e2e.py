"""End to end: a synthetic recording replayed (init from ground truth) into a service."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from tests.support.service import (
    Collector,
    FakeRig,
    client,
    get_one,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.protocol.keys import init_key, pose_selector
from vipose.protocol.messages import ObjectPose, ServiceStats
from vipose.replay.replayer import Replayer
from vipose.replay.sources import open_source
from vipose.service.node.config import TrackingConfig

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(60)]

OBJECTS = ("sugar_box", "tomato_soup_can")


def test_replay_poses_for_every_object_on_every_processed_frame(tmp_path, still_model,
                                                                recording):
    cfg = service_config(tmp_path, still_model)
    with running(cfg) as (svc, ep), client(ep) as s:
        poses = Collector()
        sub = s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        published_stats = Collector()
        s.declare_subscriber("vipose/@service/*/stats", published_stats)
        summary = Replayer(s, open_source(recording), speed=1.0, init_from_gt=True,
                           wait_subscribers=5).run()
        assert [r.status for r in summary.init] == ["ok", "ok"], summary.init
        frames_sent = summary.messages["camera_image"]

        def settled() -> bool:
            c = svc.stats.counters()
            return c.get("frames_processed", 0) + c.get("frames_dropped", 0) >= frames_sent

        wait_for(settled, 10, "every frame processed or dropped")
        time.sleep(0.2)  # last poses in flight
        ok, stats = get_one(s, "vipose/@service/svc/stats")
        assert ok and isinstance(stats, ServiceStats)

        got = poses.messages()
        by_stamp: dict[int, set[str]] = {}
        for p in got:
            assert isinstance(p, ObjectPose)
            by_stamp.setdefault(p.stamp_ns, set()).add(p.object)
        c = stats.counters
        # Every processed frame gave a pose of both objects, all tracking. (How many
        # frames are processed at 25 Hz depends on the CPU left: on 2 busy cores about
        # 60-90 %; the others are dropped as stale, counted.)
        assert c["frames_processed"] >= 5
        assert len(got) == 2 * c["frames_processed"]
        assert all(objs == set(OBJECTS) for objs in by_stamp.values())
        # (stale: re-validated after a processing gap of more than stale_after_s)
        assert {p.status for p in got} <= {"tracking", "stale"} and got[-1].status == "tracking"
        assert all(0.0 <= p.confidence <= 1.0 for p in got)
        # Counters add up: frames in = processed + dropped (by reason).
        assert c["frames_in"] == frames_sent
        assert c["frames_in"] == c["frames_processed"] + c.get("frames_dropped", 0)
        reasons = [k for k in c if k.startswith("frames_dropped_") and "--" not in k]
        assert c.get("frames_dropped", 0) == sum(c[k] for k in reasons)
        assert c["imu_received"] > 0 and c["imu_added"] == c["imu_received"]
        assert c["poses_published"] == len(got)
        for stage in ("decode", "crop", "render", "network", "update", "publish",
                      "frame_to_pose"):
            lat = stats.latencies[stage]
            assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"]
        assert stats.latencies["fps"]["rig0"] > 5

        # The latest pose and a prediction, answered within 50 ms (median of 5 each).
        last = max(by_stamp)
        for at in (None, last + 20_000_000):
            times = []
            for _ in range(5):
                t = time.perf_counter()
                ok, pose = get_one(s, pose_selector("rig0", "sugar_box", at))
                times.append(time.perf_counter() - t)
                assert ok and pose.status in ("tracking", "stale")
                assert pose.stamp_ns == (last if at is None else at)
                assert np.all(np.isfinite(pose.position))
            assert float(np.median(times)) < 0.05, times
        sub.undeclare()
        # the stats are also published periodically (every 0.5 s in this config)
        assert published_stats.messages() and all(
            isinstance(m, ServiceStats) and m.instance == "svc" for m in published_stats.messages())

        # A client knowing only Zenoh and msgpack reads a pose (README's wire format).
        raw = [r.ok.payload.to_bytes() for r in s.get("vipose/rig0/objects/sugar_box/pose")]
        doc = msgpack.unpackb(raw[0])
        assert doc["v"] == 1 and doc["type"] == "ObjectPose" and doc["status"] == "tracking"
        pos = np.frombuffer(doc["position"]["data"], dtype=doc["position"]["dtype"])
        assert doc["position"]["shape"] == [3] and np.all(np.isfinite(pos)) and pos[2] > 0


@pytest.mark.parametrize("reduced", [True, False])
def test_jpeg_frames_decode_reduced_while_every_crop_allows(tmp_path, still_model, reduced):
    """An object close enough that its crop window is over twice the network input:
    its JPEG frames decode at 1/2 (or more) and it is tracked; with a second, far
    object the frames decode in full again; tracking.reduced_decode = false never
    reduces."""
    cfg = service_config(tmp_path, still_model,
                         tracking=TrackingConfig(reduced_decode=reduced))
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s, encoding="jpeg") as rig:
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        wait_for(lambda: svc.registry.known("rig0"), 5, "rig heard")
        # the 160x120 fake camera (fx 150): a sugar box 0.12 m away fills a ~4x window
        ok, rep = get_one(s, init_key("rig0", "near"),
                          init_request("near", rig.now(), catalogue="sugar_box", z=0.12))
        assert ok and rep.ok, rep

        def counters():
            return svc.stats_snapshot().counters

        wait_for(lambda: len(poses.messages()) >= 5, 15, "poses of the near object")
        near = counters().get("frames_decoded_reduced--rig0", 0)
        assert (near > 0) == reduced, near
        ok, rep = get_one(s, init_key("rig0", "far"),
                          init_request("far", rig.now(), catalogue="sugar_box", z=0.6))
        assert ok and rep.ok, rep
        wait_for(lambda: len(poses.messages("far/pose")) >= 5, 15, "poses of the far object")
        before = counters()
        wait_for(lambda: counters()["frames_processed--rig0"]
                 >= before["frames_processed--rig0"] + 5, 10, "more frames")
        after = counters()
        assert after.get("frames_decoded_reduced--rig0", 0) == \
            before.get("frames_decoded_reduced--rig0", 0)  # the far crop needs it all
        assert after.get("frames_dropped_decode", 0) == 0
        statuses = {m.object: m.status for m in poses.messages()[-4:]}
        assert set(statuses.values()) <= {"tracking", "stale"}, statuses  # (see above)


@pytest.mark.parametrize("mode", ["prior", "no_prior", "camera_only"])
def test_gyro_prior_turns_the_pose_with_the_camera(tmp_path, still_model, mode):
    """A rig yawing at 0.5 rad/s about its IMU's y (= the camera's y: T_cam_imu = I) and
    a network that predicts no residual: with the gyro prior the object's orientation
    follows the camera's measured rotation and its position stays; without it (config
    off, or a rig that sends no IMU: the visual head alone, counted) the pose stays."""
    from scipy.spatial.transform import Rotation

    cfg = service_config(tmp_path, still_model,
                         tracking=TrackingConfig(gyro_prior=mode != "no_prior"))
    with running(cfg) as (svc, ep), client(ep) as s, \
            FakeRig(s, yaw_rate=0.5, imu=mode != "camera_only") as rig:
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        wait_for(lambda: svc.registry.known("rig0"), 5, "rig heard")
        t0 = rig.now()
        ok, rep = get_one(s, init_key("rig0", "box"), init_request("box", t0,
                                                                   catalogue="sugar_box"))
        assert ok and rep.ok, rep
        wait_for(lambda: len(poses.messages()) >= 8, 15, "poses")
        first, last = poses.messages()[0], poses.messages()[-1]
        assert last.status != "lost"
        np.testing.assert_allclose(last.position, first.position, atol=1e-9)
        turned = (Rotation.from_quat(last.orientation)
                  * Rotation.from_quat(first.orientation).inv()).magnitude()
        expected = 0.5 * (last.stamp_ns - first.stamp_ns) * 1e-9
        c = svc.stats_snapshot().counters
        if mode == "prior":
            # every frame whose gyro had arrived turned it by exactly the measured angle;
            # under load a frame may come before its IMU samples (no prior for it), so
            # the total is at most the rig's rotation and most of it
            assert 0.6 * expected < turned <= 1.02 * expected + 2e-3, (turned, expected)
            assert c.get("frames_camera_only--rig0", 0) == 0
        else:
            assert turned < 1e-6, turned
            assert (c.get("frames_camera_only--rig0", 0) > 0) == (mode == "camera_only"), c
