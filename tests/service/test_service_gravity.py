"""``gravity_pose = true``: every pose again on .../gravity_pose, in a z-up frame from
the rig's IMU attitude (real Zenoh on 127.0.0.1, a running service)."""

from __future__ import annotations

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
from vipose.protocol.keys import init_key
from vipose.protocol.messages import ImuBatch

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(60)]

S = np.sqrt(0.5)
OBJ = "sugar_box"


class LevelRig(FakeRig):
    """A rig held level, looking north: camera y (down) is world -z, so q_wb is -90
    degrees about x (the fake rig's IMU axes are its camera's, T_cam_imu = I)."""

    def _imu_batch(self, stamps: np.ndarray) -> ImuBatch:
        batch = super()._imu_batch(stamps)
        n = len(stamps)
        return ImuBatch(frame_id=batch.frame_id, stamp_ns=batch.stamp_ns, accel=batch.accel,
                        gyro=batch.gyro, orientation=np.tile([-S, 0, 0, S], (n, 1)))


def test_gravity_aligned_poses_beside_the_camera_ones(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model, gravity_pose=True)
    with running(cfg) as (svc, ep), client(ep) as s, LevelRig(s) as rig:
        poses, gravity = Collector(), Collector()
        s.declare_subscriber(f"vipose/rig0/objects/{OBJ}/pose", poses)
        s.declare_subscriber(f"vipose/rig0/objects/{OBJ}/gravity_pose", gravity)
        wait_for(lambda: svc.registry.known("rig0"), 5, "the rig heard")
        ok, rep = get_one(s, init_key("rig0", OBJ), init_request(OBJ, rig.now(), x=0.05))
        assert ok and rep.ok, rep
        wait_for(lambda: len(gravity.messages()) >= 5, 15, "gravity-aligned poses")
    by_stamp = {p.stamp_ns: p for p in poses.messages()}
    for g in gravity.messages():
        cam = by_stamp[g.stamp_ns]
        assert g.frame_id == "rig0/gravity" and (g.status, g.confidence) == (
            cam.status, cam.confidence)
        x, y, z = cam.position
        np.testing.assert_allclose(g.position, [x, z, -y], atol=1e-9)  # ahead = north, up = z
        R_wc = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
        np.testing.assert_allclose(g.matrix()[:3, :3], R_wc @ cam.matrix()[:3, :3], atol=1e-9)
