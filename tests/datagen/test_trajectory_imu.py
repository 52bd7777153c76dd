"""Trajectory derivatives and the IMU physics check."""

import numpy as np
import pytest

from vipose.datagen.imu_synth import NOISE_FREE, synthesize_imu
from vipose.datagen.trajectory import GRAVITY, random_trajectory
from vipose.protocol.poses import quat_to_matrix
from vipose.service.vision.geometry import axis_angle_to_matrix, rotation_angle


@pytest.mark.parametrize("profile", ["calm", "aggressive"])
def test_derivatives_match_finite_differences(profile):
    traj = random_trajectory(np.random.default_rng(0), profile)
    t = np.linspace(0.0, 20.0, 41)
    h = 1e-5
    s0, sp, sm = traj.state(t), traj.state(t + h), traj.state(t - h)
    np.testing.assert_allclose((sp.p_wb - sm.p_wb) / (2 * h), s0.v_wb, atol=1e-6)
    np.testing.assert_allclose((sp.v_wb - sm.v_wb) / (2 * h), s0.a_wb, atol=1e-5)
    # omega_b: R^T dR/dt
    dR = (sp.R_wb - sm.R_wb) / (2 * h)
    W = np.einsum("nji,njk->nik", s0.R_wb, dR)
    w = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
    np.testing.assert_allclose(w, s0.omega_b, atol=1e-6)
    for R in s0.R_wb:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("profile", ["calm", "aggressive"])
def test_camera_distance_and_motion_envelope(profile):
    traj = random_trajectory(np.random.default_rng(1), profile)
    t = np.linspace(0.0, 60.0, 3001)
    st = traj.state(t)
    tgt = np.stack([s.eval(t)[0] for s in traj.target], -1)
    d = np.linalg.norm(st.p_wb - tgt, axis=1)
    assert d.min() >= 0.4 and d.max() <= 1.2
    rate = np.linalg.norm(st.omega_b, axis=1)
    acc = np.linalg.norm(st.a_wb, axis=1)
    if profile == "calm":
        assert rate.max() < 1.0 and acc.max() < 2.0
    else:
        assert rate.max() > 0.8 and acc.max() > 1.0
        assert rate.max() < 6.0 and acc.max() < 30.0
    # the camera looks at the target: optical axis (camera z) within 5 deg of it
    T_bc = traj.T_bc
    z_cam = np.einsum("nij,j->ni", st.R_wb, T_bc[:3, :3] @ [0, 0, 1.0])
    p_cam = st.p_wb + np.einsum("nij,j->ni", st.R_wb, T_bc[:3, 3])
    los = tgt - p_cam
    cosang = (z_cam * los).sum(1) / np.linalg.norm(los, axis=1)
    assert np.degrees(np.arccos(cosang.min())) < 5.0


def test_imu_at_rest_reads_gravity_up():
    traj = random_trajectory(np.random.default_rng(2), "calm")
    imu = synthesize_imu(traj, 0.0, 1.0, noise=NOISE_FREE)
    st = traj.state(imu.stamp_ns / 1e9)
    # accel - R^T a_kin is the gravity reaction
    g_b = imu.accel - np.einsum("nji,nj->ni", st.R_wb, st.a_wb)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", st.R_wb, g_b),
                               np.tile(-GRAVITY, (len(g_b), 1)), atol=1e-9)
    assert imu.stamp_ns[1] - imu.stamp_ns[0] == 5_000_000 and len(imu.stamp_ns) == 201


@pytest.mark.parametrize("profile", ["calm", "aggressive"])
def test_integrating_noise_free_imu_reproduces_the_trajectory(profile):
    """Strapdown integration of gyro + accel over 1 s lands within 1 mm, 0.1 deg."""
    traj = random_trajectory(np.random.default_rng(3), profile)
    t0 = 7.3
    imu = synthesize_imu(traj, t0, 1.0, noise=NOISE_FREE)
    gt = traj.state(t0 + (imu.stamp_ns - imu.stamp_ns[0]) / 1e9)
    R, p, v = gt.R_wb[0].copy(), gt.p_wb[0].copy(), gt.v_wb[0].copy()
    dt = 1.0 / 200.0
    for k in range(len(imu.stamp_ns) - 1):
        a_k = R @ imu.accel[k] + GRAVITY
        # rotation: midpoint rate; with the next attitude, the next acceleration
        R_next = R @ axis_angle_to_matrix(0.5 * (imu.gyro[k] + imu.gyro[k + 1]) * dt)
        a_next = R_next @ imu.accel[k + 1] + GRAVITY
        p = p + v * dt + dt * dt / 6.0 * (2 * a_k + a_next)
        v = v + 0.5 * dt * (a_k + a_next)
        R = R_next
    assert np.linalg.norm(p - gt.p_wb[-1]) < 1e-3
    assert np.degrees(rotation_angle(R @ gt.R_wb[-1].T)) < 0.1


def test_noisy_imu_statistics_and_orientation():
    traj = random_trajectory(np.random.default_rng(4), "calm")
    imu = synthesize_imu(traj, 0.0, 10.0, rng=np.random.default_rng(5))
    clean = synthesize_imu(traj, 0.0, 10.0, noise=NOISE_FREE)
    gyro_err = imu.gyro - clean.gyro
    # white part dominates sample-to-sample differences: std(diff)/sqrt(2) ~ sigma sqrt(rate)
    sd = np.diff(gyro_err, axis=0).std(axis=0) / np.sqrt(2)
    np.testing.assert_allclose(sd, 1.6968e-4 * np.sqrt(200), rtol=0.1)
    R = quat_to_matrix(imu.orientation)
    Rc = quat_to_matrix(clean.orientation)
    err = [np.degrees(rotation_angle(a @ b.T)) for a, b in zip(R, Rc, strict=True)]
    assert max(err) < 5.0 and np.median(err) > 0.01
    # same seed, same samples
    again = synthesize_imu(traj, 0.0, 10.0, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(again.accel, imu.accel)
