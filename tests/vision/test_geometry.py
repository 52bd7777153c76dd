"""Geometry: hand-computed cases and round-trip properties on random poses."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vipose.service.vision import geometry as g

finite = st.floats(-1.0, 1.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
# Rotation vectors with angle below pi (log is unique there).
rotvec = st.tuples(finite, finite, finite).map(lambda v: np.array(v) * 1.7)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    return g.make_pose(R, rng.normal(0, 0.5, 3) + [0, 0, 1])


def test_rodrigues_hand_case_90deg_about_z():
    R = g.axis_angle_to_matrix([0, 0, np.pi / 2])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_quaternion_hand_case():
    # 180 deg about x: q = (1, 0, 0, 0) in xyzw
    R = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(np.abs(g.matrix_to_quat(R)), [1, 0, 0, 0], atol=1e-15)
    q = np.array([0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)])  # 45 deg about z
    np.testing.assert_allclose(g.quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-14)


@settings(max_examples=200, deadline=None)
@given(rotvec)
def test_axis_angle_matches_scipy_and_round_trips(w):
    R = g.axis_angle_to_matrix(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_axis_angle(R), w, atol=1e-9)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(rotvec)
def test_quat_round_trip(w):
    R = g.axis_angle_to_matrix(w)
    q = g.matrix_to_quat(R)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(g.quat_to_matrix(q), R, atol=1e-12)
    # sign of q does not matter
    np.testing.assert_allclose(g.quat_to_matrix(-q), R, atol=1e-12)


def test_axis_angle_near_zero_and_near_pi():
    for w in ([1e-10, 0, 0], [0, 1e-6, -2e-6], [np.pi - 1e-7, 0, 0], [0, 0, np.pi]):
        w = np.array(w)
        R = g.axis_angle_to_matrix(w)
        np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
        back = g.matrix_to_axis_angle(R)
        np.testing.assert_allclose(g.axis_angle_to_matrix(back), R, atol=1e-9)
        assert abs(np.linalg.norm(back) - np.linalg.norm(w)) < 1e-7


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1)))
def test_euler_matches_scipy_extrinsic_xyz_and_round_trips(e):
    e = np.array(e)
    R = g.euler_to_matrix(e)
    np.testing.assert_allclose(R, Rotation.from_euler("xyz", e).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.euler_to_matrix(g.matrix_to_euler(R)), R, atol=1e-9)


def test_euler_gimbal_lock_reconstructs():
    for b in (np.pi / 2, -np.pi / 2):
        R = g.euler_to_matrix([0.3, b, 0.0])
        np.testing.assert_allclose(g.euler_to_matrix(g.matrix_to_euler(R)), R, atol=1e-9)


def test_compose_invert_properties():
    rng = np.random.default_rng(0)
    for _ in range(100):
        A, B, C = (random_pose(rng) for _ in range(3))
        np.testing.assert_allclose(g.compose(A, g.invert(A)), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(g.invert(g.compose(A, B)), g.compose(g.invert(B), g.invert(A)),
                                   atol=1e-12)
        np.testing.assert_allclose(g.compose(g.compose(A, B), C), g.compose(A, g.compose(B, C)),
                                   atol=1e-12)


def test_compose_hand_case():
    A = g.make_pose(g.axis_angle_to_matrix([0, 0, np.pi / 2]), [1, 0, 0])
    p = g.compose(A, g.make_pose(np.eye(3), [1, 0, 0]))[:3, 3]
    np.testing.assert_allclose(p, [1, 1, 0], atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(vec3, rotvec)
def test_pseudo_exp_formula_and_log(t, w):
    v = np.concatenate([t, w])
    T = g.pseudo_exp(v)
    th = np.linalg.norm(w)
    W = g.skew(w)
    if th > 1e-6:
        R = np.eye(3) + W / th * np.sin(th) + W @ W / th**2 * (1 - np.cos(th))
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
    np.testing.assert_array_equal(T[:3, 3], t)  # t used as is
    np.testing.assert_allclose(g.pseudo_log(T), v, atol=1e-9)


def test_label_update_round_trip_random():
    rng = np.random.default_rng(1)
    for _ in range(200):
        A, B = random_pose(rng), random_pose(rng)
        d = g.relative_label(A, B)
        np.testing.assert_allclose(g.apply_relative(A, d), B, atol=1e-10)
        d2 = g.sample_relative(rng)
        np.testing.assert_allclose(g.relative_label(A, g.apply_relative(A, d2)), d2, atol=1e-10)
        P = g.previous_from_relative(B, d2)
        np.testing.assert_allclose(g.apply_relative(P, d2), B, atol=1e-10)


def test_update_rotates_about_object_origin_and_translates_in_camera_axes():
    T = g.make_pose(np.eye(3), [0.1, -0.2, 0.8])
    # pure rotation: the object's origin stays where it is
    T2 = g.apply_relative(T, [0, 0, 0, 0.3, -0.1, 0.2])
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3], atol=1e-15)
    # pure translation: added in camera axes whatever the rotation
    Tr = g.make_pose(g.axis_angle_to_matrix([1.0, 0.5, 0.0]), [0, 0, 1])
    np.testing.assert_allclose(g.apply_relative(Tr, [0.01, 0.02, 0.03, 0, 0, 0])[:3, 3],
                               [0.01, 0.02, 1.03], atol=1e-15)


def test_sample_relative_statistics():
    rng = np.random.default_rng(2)
    d = g.sample_relative(rng, 20000)
    assert d.shape == (20000, 6)
    np.testing.assert_allclose(d[:, :3].std(axis=0), 0.02, rtol=0.03)
    eul = np.stack([g.matrix_to_euler(g.axis_angle_to_matrix(w)) for w in d[:2000, 3:]])
    np.testing.assert_allclose(eul.std(axis=0), np.deg2rad(10), rtol=0.08)
    assert abs(d.mean()) < 1e-3


def test_motion_criterion():
    small = np.tile([0.001, 0, 0, np.deg2rad(2), 0, 0], (10, 1))
    assert not g.exceeds_motion_limits(small)
    big_rot = small.copy()
    big_rot[:, 3] = np.deg2rad(11)
    assert g.exceeds_motion_limits(big_rot)
    big_t = small.copy()
    big_t[:, 0] = 0.011
    assert g.exceeds_motion_limits(big_t)
    # jitter back and forth counts as motion (mean of magnitudes)
    jitter = np.array([[0.02, 0, 0, 0, 0, 0], [-0.02, 0, 0, 0, 0, 0]] * 5)
    assert g.exceeds_motion_limits(jitter)
    rot, trans = g.mean_motion(jitter)
    assert rot == 0 and trans == pytest.approx(0.02)
    assert g.mean_motion(np.zeros((0, 6))) == (0.0, 0.0)


def test_pose_distance_and_average_rotations():
    A = g.make_pose(g.axis_angle_to_matrix([0, 0, 0.2]), [0, 0, 1])
    B = g.make_pose(np.eye(3), [0, 0.03, 1])
    rot, tr = g.pose_distance(A, B)
    assert rot == pytest.approx(0.2) and tr == pytest.approx(0.03)
    Rs = np.stack([g.axis_angle_to_matrix([0, 0, a]) for a in (-0.1, 0.1)])
    np.testing.assert_allclose(g.average_rotations(Rs), np.eye(3), atol=1e-12)
    R = g.axis_angle_to_matrix([0.5, -1, 2])
    np.testing.assert_allclose(g.average_rotations(np.stack([R] * 3)), R, atol=1e-12)
