"""AR conventions (vipose.clients.ar) against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.clients import ar

S = np.sqrt(0.5)


def pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


# The object 0.5 m ahead, 0.1 m right, 0.2 m below the optical axis; mesh axes
# = camera axes (x right, y down, z forward).
AHEAD = pose(np.eye(3), [0.1, 0.2, 0.5])
# The same place, turned 90 degrees about the camera's z: mesh x -> camera y (down).
TURNED = pose([[0, -1, 0], [1, 0, 0], [0, 0, 1]], [0.1, 0.2, 0.5])


def test_opengl_model_view() -> None:
    mv = ar.opengl_model_view(AHEAD)
    # in front of an OpenGL camera is -z; below is -y
    np.testing.assert_array_equal(mv, pose(np.diag([1, -1, -1]), [0.1, -0.2, -0.5]))
    mv = ar.opengl_model_view(TURNED)
    np.testing.assert_array_equal(mv[:3, :3], [[0, -1, 0], [-1, 0, 0], [0, 0, -1]])
    # the mesh's +x tip (1 cm) is 1 cm further down on screen: GL y decreases
    tip = mv @ [0.01, 0, 0, 1]
    np.testing.assert_allclose(tip[:3], [0.1, -0.21, -0.5])


def test_arkit_world_transform() -> None:
    # ARKit camera 1.5 m above the world origin, looking down world -z (identity
    # rotation: ARKit's camera frame is x right, y up, -z forward)
    cam = pose(np.eye(3), [0, 1.5, 0])
    world = ar.arkit_world_transform(AHEAD, cam)
    np.testing.assert_allclose(world[:3, 3], [0.1, 1.3, -0.5])
    # camera yawed 90 degrees left (about world +y): forward is world -x
    cam = pose([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], [0, 1.5, 0])
    np.testing.assert_allclose(ar.arkit_world_transform(AHEAD, cam)[:3, 3], [-0.5, 1.3, -0.1])


def test_webxr_reference_transform_and_column_major() -> None:
    view = pose(np.eye(3), [0, 1.6, 0])
    m = ar.webxr_reference_transform(AHEAD, view)
    flat = ar.column_major(m)
    assert len(flat) == 16 and flat[12:16] == pytest.approx([0.1, 1.4, -0.5, 1.0])
    assert flat[0:4] == [1.0, 0.0, 0.0, 0.0]  # the first column
    assert flat[4:8] == [0.0, -1.0, 0.0, 0.0]


def test_unity_local_pose() -> None:
    # Unity camera: x right, y up, z forward; a right-handed mesh imported with x
    # negated (glTFast, OBJ): identity in OpenCV is a half turn about z in Unity
    pos, q = ar.unity_local_pose(AHEAD)
    np.testing.assert_allclose(pos, [0.1, -0.2, 0.5])
    np.testing.assert_allclose(np.abs(q), [0, 0, 1, 0], atol=1e-12)
    # mesh point (-1, 0, 0) in Unity (the file's +x) goes right, as in OpenCV
    from vipose.protocol.poses import quat_to_matrix

    np.testing.assert_allclose(quat_to_matrix(q) @ [-1, 0, 0], [1, 0, 0], atol=1e-12)
    pos, q = ar.unity_local_pose(TURNED)  # the file's +x points down: Unity -y
    np.testing.assert_allclose(quat_to_matrix(q) @ [-1, 0, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(q, [0, 0, S, S], atol=1e-12)  # 90 degrees about Unity z
    _, qz = ar.unity_local_pose(AHEAD, mesh_flip="z")  # z negated: a half turn about x
    np.testing.assert_allclose(np.abs(qz), [1, 0, 0, 0], atol=1e-12)
    with pytest.raises(ValueError):
        ar.unity_local_pose(AHEAD, mesh_flip="y")  # type: ignore[arg-type]


def test_gravity_aligned() -> None:
    # a level camera looking north (world y), IMU axes = camera axes: camera y
    # (down) is world -z; q_wb = -90 degrees about x
    q_wb = [-S, 0, 0, S]
    T = ar.gravity_aligned(pose(np.eye(3), [0, 0.5, 2]), q_wb)
    np.testing.assert_allclose(T[:3, 3], [0, 2, -0.5], atol=1e-12)  # 2 m ahead, 0.5 m down
    np.testing.assert_allclose(T[:3, :3] @ [0, -1, 0], [0, 0, 1], atol=1e-12)  # mesh "up"
    # a camera looking straight down (image top = north) on a level IMU (x east,
    # y north, z up): camera x = east, y = south, z = down, so R_ci = diag(1, -1, -1);
    # the object 1.2 m in front of the camera is 1.2 m below it
    T_cam_imu = pose(np.diag([1, -1, -1]), [0, 0, 0])
    T = ar.gravity_aligned(pose(np.eye(3), [0, 0, 1.2]), [0, 0, 0, 1], T_cam_imu)
    np.testing.assert_allclose(T[:3, 3], [0, 0, -1.2], atol=1e-12)


def test_scipy_agrees_on_the_quaternions() -> None:
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = Rotation.random(random_state=rng).as_matrix()
        pos, q = ar.unity_local_pose(pose(R, rng.normal(size=3)))
        want = np.diag([1, -1, 1]) @ R @ np.diag([-1, 1, 1])
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), want, atol=1e-9)


def test_attitude_at_the_nearest_sample() -> None:
    from vipose.clients.gravity_output import AttitudeRing, attitude_at
    from vipose.protocol.messages import ImuBatch

    st = np.array([100, 200, 300])
    q = np.array([[0, 0, 0, 1.0], [0, 0, S, S], [0, 0, 1.0, 0]])
    assert attitude_at(st, q, 240, 50).tolist() == [0, 0, S, S]
    assert attitude_at(st, q, 260, 50).tolist() == [0, 0, 1, 0]
    assert attitude_at(st, q, 0, 100).tolist() == [0, 0, 0, 1]
    assert attitude_at(st, q, 351, 50) is None  # beyond the gap
    assert attitude_at(st[:0], q[:0], 100, 50) is None
    ring = AttitudeRing(capacity=3)
    for stamps in ([300, 100], [200, 400]):  # out of order; the oldest falls out
        n = len(stamps)
        ring.add(ImuBatch(frame_id="imu", stamp_ns=stamps, accel=np.zeros((n, 3)),
                          gyro=np.zeros((n, 3)), orientation=np.tile([0, 0, 0, 1.0], (n, 1))))
    assert ring.stamps.tolist() == [200, 300, 400]
