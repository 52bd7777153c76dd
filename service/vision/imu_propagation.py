"""Propagating an object pose with the gyroscope alone.

Used for the tracker's *gyro prior* (render and crop at the previous estimate
carried by the camera rotation measured between the frames), the IMU-only
baselines of the evaluator, and the service's pose prediction to a later stamp
(``?at=``), which hides display latency.

Model: the object is static in the world. Between two stamps the gyro gives the
rig's rotation almost exactly; its translation is unknown (double integration
of an uncorrected accelerometer drifts by metres within seconds).
:func:`propagate_pose` rotates the object about the camera (the rig turned in
place); :func:`rotation_prior` turns the object's orientation by the camera's
rotation and keeps its position in the camera frame, as for a hand-held camera
that keeps the object in view: it turns *and* translates, so that the object
stays near where it was in the image.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from .geometry import invert, make_pose

__all__ = ["DEFAULT_FUSED_HEAD", "DEFAULT_GYRO_PRIOR", "DEFAULT_PRIOR_MAX_STEP",
           "DEFAULT_PRIOR_ROTATION_GAIN", "DEFAULT_PRIOR_TRANSLATION_GAIN",
           "DEFAULT_PRIOR_VELOCITY", "DEFAULT_VISIBILITY_GATE", "camera_rotation",
           "gyro_camera_rotation", "integrate_gyro", "propagate_pose", "rotation_prior"]


#: Whether the tracker starts each step from the gyro prior by default (the
#: service's ``tracking.gyro_prior`` and the evaluator's ``vipose`` method): on,
#: chosen on held-out recordings (docs/accuracy.md).
DEFAULT_GYRO_PRIOR = True

#: Whether a rig's IMU window also goes to the network's inertial branch (the
#: fused head; the service's ``models.use_imu``, the evaluator's ``vipose``) by
#: default. Off: the IMU works through the gyro prior and the visual head
#: predicts the residual, which tracked objects the model never saw far better
#: with the shipped weights, whose fused head fails on unfamiliar IMU windows
#: (docs/accuracy.md).
DEFAULT_FUSED_HEAD = False

#: Fractions of the network's residual rotation / translation applied from the
#: gyro prior (the tracker's ``prior_*_gain``, the service's
#: ``tracking.prior_*_gain``): a complementary filter between the gyro and vision.
DEFAULT_PRIOR_ROTATION_GAIN = 0.25
DEFAULT_PRIOR_TRANSLATION_GAIN = 1.0
#: Largest residual (degrees, mm) per camera period applied from the prior
#: (``tracking.prior_max_step_deg`` / ``_mm``); None = no limit.
DEFAULT_PRIOR_MAX_STEP: tuple[float, float] | None = None
#: Fraction of the object's smoothed camera-frame velocity added to the prior's
#: position (``tracking.prior_velocity``): a constant-velocity model for the
#: translation the gyro cannot see. 0 = off.
DEFAULT_PRIOR_VELOCITY = 0.5
#: Visible shares (lo, hi) between which the network's residual from the prior is
#: ramped in, by a network's visibility head (``tracking.visibility_gate_lo`` /
#: ``_hi``; the tracker's ``visibility_gate``). (0, 0) = off: always applied, the
#: default (0.35, 0.65 gained on the procedural validation recordings and lost on
#: scanned objects: docs/accuracy.md). Weights without the head are never gated.
DEFAULT_VISIBILITY_GATE: tuple[float, float] = (0.0, 0.0)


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
    # every piece's rotation in one call (called per object and frame by the gyro
    # prior), composed in time order
    from scipy.spatial.transform import Rotation

    dt = np.diff(knots)[:, None] * 1e-9
    pieces = Rotation.from_rotvec(0.5 * (g[:-1] + g[1:]) * dt).as_matrix()
    return functools.reduce(np.matmul, pieces)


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


def camera_rotation(R_b0b1: np.ndarray, T_cam_imu: np.ndarray | None) -> np.ndarray:
    """``R_{c1 c0}`` (3x3): maps camera-0 axes to camera-1 axes, given the body
    rotation ``R_{b0 b1}`` over the same interval and ``T_cam_imu`` (x_cam =
    T_cb x_imu; None: camera and IMU axes aligned). ``R_{c1c0} = R_cb R_{b0b1}^T
    R_cb^T``, so ``R_{c1 o} = R_{c1 c0} R_{c0 o}`` for an object static in the world."""
    R_cb = np.eye(3) if T_cam_imu is None else np.asarray(T_cam_imu, np.float64)[:3, :3]
    return R_cb @ np.asarray(R_b0b1, np.float64).T @ R_cb.T


def gyro_camera_rotation(stamps_ns: np.ndarray, gyro: np.ndarray,
                         T_cam_imu: np.ndarray | None, max_gap_s: float = 0.05
                         ) -> Callable[[int, int], np.ndarray | None]:
    """A ``(t0_ns, t1_ns) -> R_{c1 c0}`` callable over these body-frame gyro samples
    ((N,) int64 ns sorted, (N, 3) rad/s): the tracker's ``camera_rotation``. It
    returns None (no prior) when the samples stop more than ``max_gap_s`` before
    ``t1`` or start that long after ``t0``: a silent IMU must not be extrapolated."""
    st = np.asarray(stamps_ns, np.int64)
    g = np.asarray(gyro, np.float64)
    gap = int(round(max_gap_s * 1e9))

    def rotation(t0_ns: int, t1_ns: int) -> np.ndarray | None:
        lo, hi = min(int(t0_ns), int(t1_ns)), max(int(t0_ns), int(t1_ns))
        if len(st) == 0 or st[0] > lo + gap or st[-1] < hi - gap:
            return None
        return camera_rotation(integrate_gyro(st, g, int(t0_ns), int(t1_ns)), T_cam_imu)

    return rotation


def rotation_prior(T_co: np.ndarray, R_c1c0: np.ndarray) -> np.ndarray:
    """The tracker's prior for the next frame: the orientation turned by the
    camera's measured rotation (object static in the world), the position kept in
    the camera frame (see the module docstring). ``T_co`` 4x4, metres."""
    T = np.array(T_co, dtype=np.float64)
    T[:3, :3] = np.asarray(R_c1c0, np.float64) @ T[:3, :3]
    return T
