"""Gyro integration and pose propagation against an exact trajectory."""

import numpy as np

from vipose.datagen.imu_synth import NOISE_FREE, synthesize_imu
from vipose.datagen.trajectory import random_trajectory
from vipose.service.vision.geometry import axis_angle_to_matrix, invert, make_pose, rotation_angle
from vipose.service.vision.imu_propagation import (
    camera_rotation,
    integrate_gyro,
    propagate_pose,
    rotation_prior,
)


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


def test_camera_rotation_hand_case():
    # the IMU turns +90 deg about its z; the camera looks along the IMU's x
    # (camera z = imu x, camera x = -imu y, camera y = -imu z)
    R_cb = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    T_cb = make_pose(R_cb, [0.01, 0.02, 0.03])  # the lever arm plays no part in a rotation
    R_b0b1 = axis_angle_to_matrix([0, 0, np.pi / 2])
    R_c1c0 = camera_rotation(R_b0b1, T_cb)
    # imu z is camera up (-y): the rig turned 90 deg to its left, so what was straight
    # ahead of camera 0 (its +z) is now to camera 1's right (+x); up stays up
    np.testing.assert_allclose(R_c1c0 @ [0, 0, 1.0], [1.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R_c1c0 @ [0, -1.0, 0], [0, -1.0, 0], atol=1e-12)
    # no extrinsic: camera and IMU axes aligned
    np.testing.assert_allclose(camera_rotation(R_b0b1, None), R_b0b1.T, atol=1e-12)


def test_rotation_prior_turns_the_orientation_and_keeps_the_position():
    T = make_pose(axis_angle_to_matrix([0.1, -0.2, 0.3]), [0.05, -0.02, 0.6])
    R = axis_angle_to_matrix([0.0, 0.1, 0.0])
    P = rotation_prior(T, R)
    np.testing.assert_allclose(P[:3, :3], R @ T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(P[:3, 3], T[:3, 3])
    np.testing.assert_allclose(P[3], [0, 0, 0, 1])
    np.testing.assert_allclose(rotation_prior(T, np.eye(3)), T)


def test_rotation_prior_orientation_matches_the_true_one():
    """Object static in the world, the rig moving: the prior's orientation is the
    true one at the later frame (the gyro is exact), whatever the rig's translation."""
    traj = random_trajectory(np.random.default_rng(1), "aggressive")
    imu = synthesize_imu(traj, 0.0, 2.0, noise=NOISE_FREE)
    T_cb = invert(traj.T_bc)
    T_wo = make_pose(axis_angle_to_matrix([0.2, 0.1, 0.3]), [0.05, 0.0, 0.05])
    for t0, t1 in ((0.5, 0.54), (1.0, 1.2)):
        T_co0 = invert(traj.T_wc(t0)) @ T_wo
        T_co1 = invert(traj.T_wc(t1)) @ T_wo
        R = camera_rotation(integrate_gyro(imu.stamp_ns, imu.gyro, int(t0 * 1e9),
                                           int(t1 * 1e9)), T_cb)
        P = rotation_prior(T_co0, R)
        assert np.degrees(rotation_angle(P[:3, :3] @ T_co1[:3, :3].T)) < 0.01
        np.testing.assert_allclose(P[:3, 3], T_co0[:3, 3])
