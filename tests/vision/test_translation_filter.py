"""The inertial position filter: the camera's inertial terms by hand, the Kalman
steps by hand and as properties, and the filter inside the tracker."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.service.vision.geometry import axis_angle_to_matrix, invert, make_pose
from vipose.service.vision.imu_window import gravity_aligned
from vipose.service.vision.translation_filter import (
    GRAVITY_M_S2,
    FilterState,
    TranslationFilter,
    camera_translation_terms,
    filter_init,
    filter_predict,
    filter_update,
    imu_camera_translation,
    in_view_velocity,
    process_noise,
)

RATE = 200
MS = 1_000_000


def _still_six(n: int, accel_w=(0.0, 0.0, 0.0), omega_w=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Gravity-aligned samples of a body with world acceleration ``accel_w`` (m/s^2,
    gravity excluded) and world rate ``omega_w`` (rad/s)."""
    six = np.zeros((n, 6))
    six[:, :3] = omega_w
    six[:, 3:] = np.asarray(accel_w) + [0.0, 0.0, GRAVITY_M_S2]
    return six


def _stamps(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.int64) * (1_000_000_000 // RATE)


def test_constant_acceleration_by_hand():
    """A body accelerating at 1 m/s^2 along world x, level (q_wb identity), camera
    at the IMU with its axes: A = a dt, D = a dt^2 / 2 (in camera axes = world)."""
    n = 40
    st = _stamps(n)
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    A, D = camera_translation_terms(st, _still_six(n, (1.0, 0.0, 0.0)), quats, None,
                                    0, 40 * MS)
    np.testing.assert_allclose(A, [0.04, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(D, [0.5 * 0.04 ** 2, 0.0, 0.0], atol=1e-9)


def test_terms_are_in_camera_axes_and_gravity_is_removed():
    """A still rig reads gravity only: no terms. Acceleration along world x seen by
    a camera whose optical axis (z) points along world x: along camera z."""
    n = 40
    st = _stamps(n)
    R_wc = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # z_c = x_w
    T_cam_imu = invert(make_pose(R_wc, np.zeros(3)))  # IMU axes = world axes here
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    A0, D0 = camera_translation_terms(st, _still_six(n), quats, T_cam_imu, 0, 40 * MS)
    np.testing.assert_allclose(A0, 0.0, atol=1e-12)
    np.testing.assert_allclose(D0, 0.0, atol=1e-12)
    A, D = camera_translation_terms(st, _still_six(n, (2.0, 0.0, 0.0)), quats, T_cam_imu,
                                    0, 40 * MS)
    np.testing.assert_allclose(A, [0.0, 0.0, 0.08], atol=1e-9)
    np.testing.assert_allclose(D, [0.0, 0.0, 0.0016], atol=1e-9)


def test_the_lever_arm_of_a_rig_turning_in_place():
    """The IMU turns in place about world z at 2 rad/s; the camera's centre sits
    r = 5 cm along body x, so it moves on a circle: its velocity change and
    displacement beyond v0 dt are the circle's, to integration accuracy."""
    w, r, n = 2.0, 0.05, 60
    st = _stamps(n)
    t = st * 1e-9
    quats = np.stack([np.zeros(n), np.zeros(n), np.sin(w * t / 2), np.cos(w * t / 2)], 1)
    T_cam_imu = make_pose(np.eye(3), [-r, 0.0, 0.0])  # camera centre at +r along body x
    t0, t1 = 40 * MS, 80 * MS
    A, D = camera_translation_terms(st, _still_six(n, omega_w=(0.0, 0.0, w)), quats,
                                    T_cam_imu, t0, t1)

    def c(s):  # the camera's centre in world
        return np.array([r * np.cos(w * s), r * np.sin(w * s), 0.0])

    def v(s):
        return np.array([-r * w * np.sin(w * s), r * w * np.cos(w * s), 0.0])

    s0, s1 = t0 * 1e-9, t1 * 1e-9
    R_c0w = axis_angle_to_matrix([0.0, 0.0, w * s0]).T  # camera axes = body axes
    np.testing.assert_allclose(A, R_c0w @ (v(s1) - v(s0)), atol=2e-5)
    np.testing.assert_allclose(D, R_c0w @ (c(s1) - c(s0) - v(s0) * (s1 - s0)), atol=2e-6)


def test_gaps_and_uncovered_intervals_give_no_terms():
    n = 40
    st = _stamps(n)
    six, quats = _still_six(n), np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    terms = imu_camera_translation(st, six, quats, None)
    assert terms(0, 40 * MS) is not None
    assert terms(40 * MS, 40 * MS) is None  # no interval
    assert terms(0, int(st[-1]) + 200 * MS) is None  # the samples stop before t1
    holed = np.concatenate([st[:10], st[30:]])
    assert imu_camera_translation(holed, six[:20], quats[:20], None)(0, 180 * MS) is None


def test_predict_by_hand():
    cfg = TranslationFilter(in_view_tau_s=np.inf)
    s = FilterState(np.array([0.0, 0.0, 0.5, 0.1, 0.0, 0.0]), np.eye(6) * 1e-6)
    A, D = np.array([0.0, 0.02, 0.0]), np.array([0.0, 0.001, 0.0])
    p = filter_predict(s, 0.04, None, A, D, cfg)
    np.testing.assert_allclose(p.x, [0.004, -0.001, 0.5, 0.1, -0.02, 0.0])
    R = axis_angle_to_matrix([0.0, 0.0, np.pi / 2])
    pr = filter_predict(s, 0.04, R, A, D, cfg)
    np.testing.assert_allclose(pr.x[:3], R @ p.x[:3], atol=1e-12)
    np.testing.assert_allclose(pr.P, np.kron(np.eye(2), R) @ p.P @ np.kron(np.eye(2), R).T,
                               atol=1e-15)
    np.testing.assert_allclose(process_noise(0.04, 1.0)[0, 0], 0.04 ** 3 / 3)
    np.testing.assert_allclose(process_noise(0.04, 1.0)[3, 0], 0.04 ** 2 / 2)


def test_update_weights_by_the_spreads():
    """A confident state barely moves; an uncertain one moves to the measurement;
    equal spreads meet half way (gate off)."""
    cfg = TranslationFilter(lateral_sigma=0.01, depth_sigma=0.01, gate=np.inf)
    z = np.array([0.01, 0.0, 0.5])
    x = np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    sure = FilterState(x, np.diag([1e-8] * 3 + [1.0] * 3))
    unsure = FilterState(x, np.diag([1.0] * 3 + [1.0] * 3))
    even = FilterState(x, np.diag([1e-4] * 3 + [1.0] * 3))
    assert filter_update(sure, z, cfg)[0].x[0] < 1e-5
    assert filter_update(unsure, z, cfg)[0].x[0] == pytest.approx(0.01, rel=1e-3)
    new, nis = filter_update(even, z, cfg)
    assert new.x[0] == pytest.approx(0.005)
    assert nis == pytest.approx(0.01 ** 2 / 2e-4)
    assert np.all(np.linalg.eigvalsh(new.P) > 0)


def test_the_gate_down_weights_an_outlier():
    x = np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    s = FilterState(x, np.diag([1e-5] * 3 + [1.0] * 3))
    far = np.array([0.1, 0.0, 0.5])  # 10 cm off a 3 mm spread
    gated = filter_update(s, far, TranslationFilter(gate=16.0))[0].x[0]
    open_ = filter_update(s, far, TranslationFilter(gate=np.inf))[0].x[0]
    assert 0 < gated < 0.2 * open_


def test_filter_beats_its_measurements_on_a_moving_camera():
    """Property: a static object, a camera moving with a known acceleration,
    noisy measurements: the filtered positions are nearer the truth."""
    rng = np.random.default_rng(3)
    cfg = TranslationFilter(accel_sigma=0.05, lateral_sigma=0.004, depth_sigma=0.004,
                            in_view_tau_s=np.inf)
    dt, a = 0.04, np.array([0.5, -0.3, 0.2])
    p, w = np.array([0.0, 0.0, 0.6]), np.array([0.1, 0.0, 0.0])
    state = filter_init(p, cfg)
    err_f, err_z = [], []
    for _ in range(100):
        A, D = a * dt, 0.5 * a * dt ** 2
        p, w = p + w * dt - D, w - A
        state = filter_predict(state, dt, None, A, D, cfg)
        z = p + rng.normal(0.0, 0.004, 3)
        state, _ = filter_update(state, z, cfg)
        err_f.append(np.linalg.norm(state.position - p))
        err_z.append(np.linalg.norm(z - p))
    assert np.mean(err_f[20:]) < 0.7 * np.mean(err_z[20:])


def test_in_view_velocity_keeps_the_object_where_the_image_says():
    """A state started with in_view_velocity predicts the object at ``p + v dt``
    in the camera frame whatever the camera's turn and acceleration."""
    cfg = TranslationFilter(in_view_tau_s=np.inf)
    p, dt = np.array([0.05, -0.02, 0.7]), 0.04
    R, D = axis_angle_to_matrix([0.02, -0.05, 0.01]), np.array([0.001, 0.0, -0.002])
    for v in (None, np.array([0.1, 0.0, -0.05])):
        w = in_view_velocity(p, dt, R, D, v)
        pred = filter_predict(filter_init(p, cfg, w), dt, R, np.zeros(3), D, cfg)
        np.testing.assert_allclose(pred.position, p + (0 if v is None else v * dt), atol=1e-12)
    # no turn, no acceleration: a still object needs no relative velocity
    assert np.allclose(in_view_velocity(p, dt, None), 0.0)


def test_in_view_decay_pulls_the_prediction_toward_keeping_the_object():
    """in_view_tau_s: a relative velocity beyond the in-view one decays before the
    prediction; a tiny time constant keeps the object where it was in the image,
    an infinite one is the plain inertial model."""
    p, dt = np.array([0.05, -0.02, 0.7]), 0.04
    R, D = axis_angle_to_matrix([0.02, -0.05, 0.01]), np.array([0.001, 0.0, -0.002])
    x = np.concatenate([p, [0.3, -0.1, 0.2]])
    s = FilterState(x, np.eye(6) * 1e-4)
    kept = filter_predict(s, dt, R, np.zeros(3), D, TranslationFilter(in_view_tau_s=1e-6))
    plain = filter_predict(s, dt, R, np.zeros(3), D, TranslationFilter(in_view_tau_s=np.inf))
    half = filter_predict(s, dt, R, np.zeros(3), D,
                          TranslationFilter(in_view_tau_s=dt / np.log(2.0)))
    np.testing.assert_allclose(kept.position, p, atol=1e-12)
    np.testing.assert_allclose(plain.position, R @ (p + x[3:] * dt - D), atol=1e-12)
    np.testing.assert_allclose(half.position, 0.5 * (kept.position + plain.position),
                               atol=1e-12)


def test_config_rejects_what_is_not_positive():
    with pytest.raises(ValueError, match="depth_sigma"):
        TranslationFilter(depth_sigma=0.0)
    with pytest.raises(ValueError, match="gate"):
        TranslationFilter(gate=float("nan"))


def test_gravity_aligned_samples_feed_the_terms():
    """The same terms from raw body samples through gravity_aligned: a level body
    accelerating along body y at 1 m/s^2 while yawed 90 degrees (body y = world -x)."""
    n = 40
    st = _stamps(n)
    q = np.tile([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)], (n, 1))
    accel_b = np.tile([0.0, 1.0, GRAVITY_M_S2], (n, 1))
    six = gravity_aligned(accel_b, np.zeros((n, 3)), q)
    A, _ = camera_translation_terms(st, six, q, None, 0, 40 * MS)
    np.testing.assert_allclose(A, [0.0, 0.04, 0.0], atol=1e-6)  # body axes, still y
