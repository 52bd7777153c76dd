"""SE(3) geometry for tracking, in float64.

Conventions (docs/design.md):
- A pose is ``T_co`` (object -> camera), a 4x4 homogeneous matrix:
  ``x_cam = R @ x_obj + t``, metres, camera frame = OpenCV optical frame.
- Quaternions are ``[x, y, z, w]``; their conversions live in
  :mod:`vipose.protocol.poses` (one implementation for every side) and are
  re-exported here.
- Rotation vectors / axis-angle ``w`` are in radians, ``|w|`` = angle.

The relative pose (the network's output and label) follows se(3)-TrackNet, as
the paper does, and is used identically for labels, synthetic pair sampling and
the tracker update::

    delta = [t (3, metres, camera axes), w (3, radians, camera axes)]
    R_t = exp(w) @ R_{t-1}        # rotation about the object's own origin
    t_t = t_{t-1} + t             # translation in camera axes

Rotating about the object origin rather than the camera origin keeps the object
inside the crop for sampled rotations, and decouples the rotation from the
translation label. :func:`relative_label` and :func:`apply_relative` are exact
inverses of each other.

Euler angles, batch sampling and the rotation mean use scipy's ``Rotation``.
The rotation vector <-> matrix pair keeps its own numpy formulas: the tracker
calls it per object per frame, where scipy's per-call overhead made it slower
(docs/performance.md).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from vipose.protocol.poses import (
    matrix_from_pose,
    matrix_to_quat,
    pose_from_matrix,
    quat_normalize,
    quat_to_matrix,
)

__all__ = [
    "apply_relative",
    "average_rotations",
    "axis_angle_to_matrix",
    "compose",
    "euler_to_matrix",
    "exceeds_motion_limits",
    "invert",
    "make_pose",
    "matrix_from_pose",
    "matrix_to_axis_angle",
    "matrix_to_euler",
    "matrix_to_quat",
    "mean_motion",
    "motion_magnitude",
    "pose_distance",
    "pose_from_matrix",
    "previous_from_relative",
    "pseudo_exp",
    "pseudo_log",
    "quat_normalize",
    "quat_to_matrix",
    "relative_label",
    "rotation_angle",
    "sample_relative",
    "skew",
]

_SMALL = 1e-8


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 float64 pose from a 3x3 rotation and a translation (metres)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def compose(*poses: np.ndarray) -> np.ndarray:
    """Matrix product ``poses[0] @ poses[1] @ ...`` (``T_ab @ T_bc = T_ac``)."""
    out = np.eye(4)
    for T in poses:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, using ``R^T`` (exact for rotations)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def skew(w: np.ndarray) -> np.ndarray:
    """The 3x3 cross-product matrix ``[w]x`` with ``[w]x @ v = w x v``."""
    x, y, z = np.asarray(w, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def axis_angle_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation by ``|w|`` radians about ``w / |w|``.

    ``R = I + sin|w|/|w| [w]x + (1 - cos|w|)/|w|^2 [w]x^2``, with the Taylor
    series of both coefficients near zero so small angles stay exact. Not
    scipy's ``from_rotvec``: this is faster per call (module docstring).
    """
    w = np.asarray(w, dtype=np.float64).reshape(3)
    th2 = float(w @ w)
    th = np.sqrt(th2)
    W = skew(w)
    if th < 1e-4:
        a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
        b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th2
    return np.eye(3) + a * W + b * (W @ W)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``w`` (radians, ``|w|`` in [0, pi]) of a rotation matrix.

    Goes through the quaternion, which is well conditioned at every angle
    (the ``acos(trace)`` form loses the axis near 0 and near pi). Not scipy's
    ``as_rotvec``: this is faster per call (module docstring).
    """
    q = matrix_to_quat(R)  # w >= 0, so the angle is in [0, pi]
    v, s = q[:3], q[3]
    n = np.linalg.norm(v)
    if n < _SMALL:
        return 2.0 * v / max(s, _SMALL)  # first order: w ~ 2 v
    angle = 2.0 * np.arctan2(n, s)
    return v / n * angle


def rotation_angle(R: np.ndarray) -> float:
    """The angle (radians, [0, pi]) of a rotation matrix."""
    return float(np.linalg.norm(matrix_to_axis_angle(R)))


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """Rotation from Euler angles ``[a, b, c]`` (radians) about the fixed x, y, z axes.

    Extrinsic x-y-z: ``R = Rz(c) @ Ry(b) @ Rx(a)`` (scipy's ``"xyz"``).
    """
    return Rotation.from_euler("xyz", np.asarray(angles, dtype=np.float64).reshape(3)).as_matrix()


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix`; ``b`` in [-pi/2, pi/2].

    At gimbal lock (``|b| = pi/2``) the split between ``a`` and ``c`` is not
    unique; ``c = 0`` is returned there (scipy's choice; its warning is silenced).
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Gimbal lock", UserWarning)
        return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_euler("xyz")


def pseudo_exp(v: np.ndarray) -> np.ndarray:
    """The paper's pose map (from se(3)-TrackNet): ``v = [t, w]`` -> 4x4.

    ``R`` is Rodrigues of ``w``; ``t`` is used as is (not the SE(3) exponential's
    ``V @ t``). The result is the relative pose as a matrix ``[R | t]``; see
    :func:`apply_relative` for how it updates a pose.
    """
    v = np.asarray(v, dtype=np.float64).reshape(6)
    return make_pose(axis_angle_to_matrix(v[3:]), v[:3])


def pseudo_log(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pseudo_exp`: 4x4 -> ``[t, w]`` (``|w|`` <= pi)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], matrix_to_axis_angle(T[:3, :3])])


def apply_relative(T_prev: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Tracker update ``xi_t = delta (x) xi_{t-1}``.

    ``delta = [t, w]``: ``R_t = exp(w) R_{t-1}``, ``t_t = t_{t-1} + t`` (see the
    module docstring). ``T_prev`` and the result are ``T_co``.
    """
    d = np.asarray(delta, dtype=np.float64).reshape(6)
    T_prev = np.asarray(T_prev, dtype=np.float64)
    return make_pose(axis_angle_to_matrix(d[3:]) @ T_prev[:3, :3], T_prev[:3, 3] + d[:3])


def relative_label(T_prev: np.ndarray, T_cur: np.ndarray) -> np.ndarray:
    """Label ``[t, w]`` with ``apply_relative(T_prev, label) == T_cur``."""
    T_prev = np.asarray(T_prev, dtype=np.float64)
    T_cur = np.asarray(T_cur, dtype=np.float64)
    dR = T_cur[:3, :3] @ T_prev[:3, :3].T
    return np.concatenate([T_cur[:3, 3] - T_prev[:3, 3], matrix_to_axis_angle(dR)])


def previous_from_relative(T_cur: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The pose ``xi_{t-1}`` such that ``apply_relative(xi_{t-1}, delta) == T_cur``.

    Used to make synthetic training pairs: sample ``delta``, render the object at
    the returned pose, and ``delta`` is the label of the pair.
    """
    d = np.asarray(delta, dtype=np.float64).reshape(6)
    T_cur = np.asarray(T_cur, dtype=np.float64)
    return make_pose(axis_angle_to_matrix(d[3:]).T @ T_cur[:3, :3], T_cur[:3, 3] - d[:3])


def sample_relative(
    rng: np.random.Generator,
    n: int | None = None,
    rot_sigma: float = np.deg2rad(10.0),
    trans_sigma: float = 0.02,
) -> np.ndarray:
    """Random relative poses ``[t, w]`` as the paper samples them.

    Three Euler angles ~ N(0, rot_sigma^2) (radians; paper: 10 deg) turned into
    a rotation and then into ``w``; each translation component ~
    N(0, trans_sigma^2) (metres; paper: 2 cm). Returns (6,) or (n, 6).
    """
    m = 1 if n is None else n
    eul = rng.normal(0.0, rot_sigma, size=(m, 3))
    t = rng.normal(0.0, trans_sigma, size=(m, 3))
    w = Rotation.from_euler("xyz", eul).as_rotvec()
    out = np.concatenate([t, w], axis=1)
    return out[0] if n is None else out


def motion_magnitude(delta: np.ndarray) -> tuple[float, float]:
    """(rotation angle in radians, translation norm in metres) of ``[t, w]``."""
    d = np.asarray(delta, dtype=np.float64).reshape(6)
    return float(np.linalg.norm(d[3:])), float(np.linalg.norm(d[:3]))


def mean_motion(deltas: np.ndarray) -> tuple[float, float]:
    """Mean rotation angle (rad) and mean translation norm (m) of relative poses.

    ``deltas`` is (N, 6) of ``[t, w]``. The mean of magnitudes (not the
    magnitude of the mean) so that an estimate jittering back and forth counts
    as motion instead of cancelling out.
    """
    d = np.asarray(deltas, dtype=np.float64).reshape(-1, 6)
    if len(d) == 0:
        return 0.0, 0.0
    return (
        float(np.linalg.norm(d[:, 3:], axis=1).mean()),
        float(np.linalg.norm(d[:, :3], axis=1).mean()),
    )


def exceeds_motion_limits(
    deltas: np.ndarray,
    rot_limit: float = np.deg2rad(10.0),
    trans_limit: float = 0.01,
) -> bool:
    """The paper's loss criterion over a window of predicted relative poses.

    True when the mean predicted rotation exceeds ``rot_limit`` (radians, paper
    10 deg) or the mean translation exceeds ``trans_limit`` (metres, paper 1 cm).
    The window (paper: the last 10 frames) is the caller's choice.
    """
    rot, trans = mean_motion(deltas)
    return rot > rot_limit or trans > trans_limit


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(angle of ``R_a R_b^T`` in radians, ``|t_a - t_b|`` in metres)."""
    T_a = np.asarray(T_a, dtype=np.float64)
    T_b = np.asarray(T_b, dtype=np.float64)
    return (
        rotation_angle(T_a[:3, :3] @ T_b[:3, :3].T),
        float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])),
    )


def average_rotations(Rs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean of rotations (N, 3, 3) (Markley et al. 2007; scipy's ``mean``).

    The eigenvector of the largest eigenvalue of ``sum_i w_i q_i q_i^T``: exact
    for identical inputs and insensitive to the quaternion sign.
    """
    R = Rotation.from_matrix(np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3))
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    return R.mean(weights=w).as_matrix()
