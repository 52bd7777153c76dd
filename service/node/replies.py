"""Building the service's outgoing messages (poses, errors) from internal state."""

from __future__ import annotations

import numpy as np

from vipose.protocol import codec
from vipose.protocol.messages import ErrorReply, ObjectPose, Reply
from vipose.protocol.poses import pose_from_matrix

__all__ = ["error_payload", "pose_message", "reply_payload", "rigid"]

_IDENTITY = np.eye(4)


def rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation re-orthonormalised (nearest rotation, SVD).

    Thousands of composed updates leave float rounding in R; the wire contract
    wants a rotation within 1e-5, so it is cleaned before it leaves.
    """
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:  # cannot come from a valid pose; keep it a rotation anyway
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def pose_message(rig: str, obj: str, T_co: np.ndarray | None, stamp_ns: int, frame_id: str,
                 status: str, confidence: float) -> ObjectPose:
    """An ``ObjectPose``; ``T_co`` None (or non-finite) sends the identity with status
    uninitialised (the contract: position/orientation meaningless then)."""
    if T_co is None or not np.all(np.isfinite(T_co)):
        T_co, status, confidence = _IDENTITY, "uninitialised", 0.0
    position, orientation = pose_from_matrix(rigid(T_co))
    return ObjectPose(rig=rig, object=obj, stamp_ns=max(0, int(stamp_ns)), frame_id=frame_id,
                      position=position, orientation=orientation, status=status,
                      confidence=float(np.clip(confidence, 0.0, 1.0)))


def error_payload(code: str, message: str) -> bytes:
    """Encoded ``ErrorReply`` for ``query.reply_err``."""
    return codec.encode(ErrorReply(code=code, message=message))


def reply_payload(ok: bool, error: str | None = None, **details: object) -> bytes:
    """Encoded ``Reply`` (ok, or refused with ``error``); details are scalars."""
    return codec.encode(Reply(ok=ok, error=None if ok else (error or "refused"),
                              details={k: v for k, v in details.items() if v is not None}))
