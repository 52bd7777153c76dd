"""Light pose conversions every side of the wire needs (numpy only).

Conventions (docs/protocol.md):
- A pose is ``T_co``, object -> camera: ``x_cam = R @ x_obj + t``, metres.
- Quaternions are ``[x, y, z, w]`` (ROS / Foxglove order), unit norm.
- Internally poses are 4x4 float64 homogeneous matrices.

Own quaternion helpers rather than scipy's ``Rotation``: the light install
(protocol + clients, e.g. on a drone) has numpy and msgpack only, no scipy.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "matrix_from_pose",
    "matrix_to_quat",
    "pose_from_matrix",
    "quat_normalize",
    "quat_to_matrix",
]


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Return ``q`` ([..., 4], xyzw) scaled to unit norm, with ``w >= 0``.

    The sign is fixed so that one rotation has one representation.
    Raises ValueError for a zero or non-finite quaternion.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternion must have 4 components (x, y, z, w), got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError("quaternion must be finite and non-zero")
    q = q / n
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``[..., 3, 3]`` of quaternion(s) ``[..., 4]`` in xyzw order."""
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape(m.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion ``[..., 4]`` (xyzw, ``w >= 0``) of rotation matrix(es) ``[..., 3, 3]``.

    Shepperd's method: picks the largest of the four squared components to divide
    by, so it is accurate near 180 degrees too.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got shape {R.shape}")
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    # 4*q_i^2 for i = w, x, y, z
    cand = np.stack(
        [1 + tr, 1 + 2 * R[:, 0, 0] - tr, 1 + 2 * R[:, 1, 1] - tr, 1 + 2 * R[:, 2, 2] - tr], axis=1
    )
    k = np.argmax(cand, axis=1)
    q = np.empty((R.shape[0], 4))
    for i in range(R.shape[0]):
        m = R[i]
        s = 2.0 * np.sqrt(max(cand[i, k[i]], 1e-300))
        if k[i] == 0:
            q[i] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                    (m[1, 0] - m[0, 1]) / s, s / 4]
        elif k[i] == 1:
            q[i] = [s / 4, (m[0, 1] + m[1, 0]) / s,
                    (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif k[i] == 2:
            q[i] = [(m[0, 1] + m[1, 0]) / s, s / 4,
                    (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            q[i] = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s,
                    s / 4, (m[1, 0] - m[0, 1]) / s]
    return quat_normalize(q).reshape(batch + (4,))


def matrix_from_pose(position: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 float64 ``T`` from a position [x, y, z] (m) and a quaternion [x, y, z, w]."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quat_xyzw)
    T[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return T


def pose_from_matrix(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position [3] m, quaternion [4] xyzw) of a 4x4 pose matrix."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose matrix must be 4x4, got shape {T.shape}")
    return T[:3, 3].copy(), matrix_to_quat(T[:3, :3])
