"""Gyro integration and pose propagation against an exact trajectory."""

import numpy as np

from vipose.replay.imu_synth import NOISE_FREE, synthesize_imu
from vipose.replay.trajectory import random_trajectory
from vipose.service.vision.geometry import axis_angle_to_matrix, invert, make_pose, rotation_angle
from vipose.service.vision.imu_propagation import integrate_gyro, propagate_pose


def test_integrate_constant_rate_hand_case():
    st = np.arange(0, 11) * 10_000_000  # 0..100 ms
    gyro = np.tile([0.0, 0.0, 1.0], (11, 1))  # 1 rad/s about z
    R = integrate_gyro(st, gyro, 0, 50_000_000)
    np.testing.assert_allclose(R, axis_angle_to_matrix([0, 0, 0.05]), atol=1e-12)
    np.testing.assert_allclose(integrate_gyro(st, gyro, 50_000_000, 0), R.T, atol=1e-12)
    np.testing.assert_allclose(integrate_gyro(st, gyro, 5, 5), np.eye(3))


def test_propagation_matches_the_true_rotation():
    traj = random_trajectory(np.random.default_rng(0), "aggressive")
    imu = synthesize_imu(traj, 0.0, 2.0, noise=NOISE_FREE)
    T_cb = invert(traj.T_bc)
    T_wo = make_pose(axis_angle_to_matrix([0.2, 0.1, 0.3]), [0.05, 0.0, 0.05])
    for t0, t1 in ((0.5, 0.54), (1.0, 1.2), (1.5, 1.5123)):
        T_co0 = invert(traj.T_wc(t0)) @ T_wo
        T_co1 = invert(traj.T_wc(t1)) @ T_wo
        R = integrate_gyro(imu.stamp_ns, imu.gyro, int(t0 * 1e9), int(t1 * 1e9))
        est = propagate_pose(T_co0, T_cb, R)
        assert np.degrees(rotation_angle(est[:3, :3] @ T_co1[:3, :3].T)) < 0.01
        # better than not propagating at all
        assert rotation_angle(est[:3, :3] @ T_co1[:3, :3].T) < rotation_angle(
            T_co0[:3, :3] @ T_co1[:3, :3].T)
