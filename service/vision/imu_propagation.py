"""Propagating an object pose with the gyroscope alone.

Used for the IMU-only baseline of the evaluator and for the service's pose
prediction to a later stamp (``?at=``), which hides display latency.

Model: the object is static in the world and the rig only *rotates* between
the two stamps (about the IMU). Translation is not integrated: double
integration of an uncorrected accelerometer drifts by metres within seconds,
so it would hurt more than it helps over a frame or two.
"""

from __future__ import annotations

import numpy as np

from .geometry import axis_angle_to_matrix, invert, make_pose

__all__ = ["integrate_gyro", "propagate_pose"]


def integrate_gyro(stamps_ns: np.ndarray, gyro: np.ndarray, t0_ns: int, t1_ns: int
                   ) -> np.ndarray:
    """Body rotation ``R_{b0 b1}`` (3x3) from ``t0_ns`` to ``t1_ns``.

    ``gyro`` (N,3) rad/s in the body frame at sorted ``stamps_ns`` (N,). The rate
    is linearly interpolated, integrated piecewise with the midpoint rate, and
    held constant outside the samples. ``t1 < t0`` gives the inverse rotation.
    """
    if t1_ns == t0_ns or len(stamps_ns) == 0:
        return np.eye(3)
    if t1_ns < t0_ns:
        return integrate_gyro(stamps_ns, gyro, t1_ns, t0_ns).T
    st = np.asarray(stamps_ns, dtype=np.int64)
    inner = st[(st > t0_ns) & (st < t1_ns)]
    knots = np.concatenate([[t0_ns], inner, [t1_ns]]).astype(np.float64)
    ts = st.astype(np.float64)
    g = np.stack([np.interp(knots, ts, np.asarray(gyro)[:, k]) for k in range(3)], axis=1)
    R = np.eye(3)
    for i in range(len(knots) - 1):
        dt = (knots[i + 1] - knots[i]) * 1e-9
        R = R @ axis_angle_to_matrix(0.5 * (g[i] + g[i + 1]) * dt)
    return R


def propagate_pose(T_co: np.ndarray, T_cam_imu: np.ndarray | None, R_b0b1: np.ndarray
                   ) -> np.ndarray:
    """``T_co`` at the later stamp, given the rig's body rotation ``R_{b0 b1}``.

    With ``T_cb`` = T_cam_imu (x_cam = T_cb x_imu):
    ``T_{c1 c0} = T_cb [R_{b0 b1}^T | 0] T_cb^-1`` and ``T_co' = T_{c1 c0} T_co``.
    Without an extrinsic the camera and IMU are taken as co-located and aligned.
    """
    T_cb = np.eye(4) if T_cam_imu is None else np.asarray(T_cam_imu, dtype=np.float64)
    T_b1b0 = make_pose(np.asarray(R_b0b1).T, np.zeros(3))
    return T_cb @ T_b1b0 @ invert(T_cb) @ np.asarray(T_co, dtype=np.float64)
