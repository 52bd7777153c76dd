"""Gravity-aligned poses published beside the camera-frame ones.

:class:`GravityPoseOutput` listens to a rig's IMU batches (their attitude
``q_wb``), camera info (``T_cam_imu``) and object poses, and publishes each
pose again on ``<p>/<rig>/objects/<obj>/gravity_pose`` as an ``ObjectPose``
whose ``position`` / ``orientation`` are ``T_wo``: the object in a world frame
with z up (against gravity), its origin at the camera, heading the IMU
attitude's (:func:`vipose.clients.ar.gravity_aligned`). ``frame_id`` is
``<rig>/gravity``; stamp, status and confidence are the pose's. A pose with no
IMU sample within ``max_gap_s`` of its stamp is not republished (counted).

The service runs one for its own poses when its config says
``gravity_pose = true``.
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import zenoh

from vipose.protocol import ProtocolError, codec
from vipose.protocol.keys import DEFAULT_PREFIX, KeyKind, gravity_pose_key, parse_key, wildcard
from vipose.protocol.messages import CameraInfo, ImuBatch, ObjectPose
from vipose.protocol.poses import pose_from_matrix

from .ar import gravity_aligned

__all__ = ["AttitudeRing", "GravityPoseOutput", "attitude_at", "gravity_frame_id"]


def gravity_frame_id(rig: str) -> str:
    """Frame id of a rig's gravity-aligned poses: ``<rig>/gravity``."""
    return f"{rig}/gravity"


def attitude_at(stamps_ns: np.ndarray, quats: np.ndarray, t_ns: int,
                max_gap_ns: int) -> np.ndarray | None:
    """The attitude sample nearest ``t_ns`` (``stamps_ns`` sorted), or None if the
    nearest is further than ``max_gap_ns`` away (or there is none)."""
    if len(stamps_ns) == 0:
        return None
    i = int(np.searchsorted(stamps_ns, t_ns))
    best = min((j for j in (i - 1, i) if 0 <= j < len(stamps_ns)),
               key=lambda j: abs(int(stamps_ns[j]) - t_ns))
    if abs(int(stamps_ns[best]) - t_ns) > max_gap_ns:
        return None
    return quats[best]


class AttitudeRing:
    """The last ``capacity`` attitude samples of one rig, kept sorted by stamp."""

    def __init__(self, capacity: int = 2000) -> None:
        self.capacity = int(capacity)
        self.stamps = np.zeros(0, dtype=np.int64)
        self.quats = np.zeros((0, 4))

    def add(self, batch: ImuBatch) -> None:
        """Take a batch's stamps and orientations (any order; the newest are kept)."""
        st = np.concatenate([self.stamps, batch.stamp_ns])
        q = np.concatenate([self.quats, batch.orientation])
        order = np.argsort(st, kind="stable")[-self.capacity:]
        self.stamps, self.quats = st[order], q[order]


class GravityPoseOutput:
    """Republish poses in a gravity-aligned frame (see the module docstring).

    Args:
        session: an open Zenoh session (borrowed).
        prefix: the vipose key prefix.
        max_gap_s: furthest IMU sample from a pose's stamp that may give its attitude.
        local_only: only poses this session publishes (a service's own).
    """

    def __init__(self, session: zenoh.Session, *, prefix: str = DEFAULT_PREFIX,
                 max_gap_s: float = 0.05, local_only: bool = False) -> None:
        self.session = session
        self.prefix = prefix
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.sent = 0
        self.skipped = 0
        self._lock = threading.Lock()
        self._attitude: dict[str, AttitudeRing] = {}
        self._T_cam_imu: dict[str, np.ndarray | None] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        origin = zenoh.Locality.SESSION_LOCAL if local_only else zenoh.Locality.ANY
        self._subs = [
            session.declare_subscriber(wildcard(KeyKind.IMU, prefix=prefix), self._on_imu),
            session.declare_subscriber(wildcard(KeyKind.CAMERA_INFO, prefix=prefix),
                                       self._on_info),
            session.declare_subscriber(wildcard(KeyKind.POSE, prefix=prefix), self._on_pose,
                                       allowed_origin=origin),
        ]

    def _rig(self, sample: zenoh.Sample) -> str | None:
        try:
            return parse_key(str(sample.key_expr), prefix=self.prefix).rig
        except ProtocolError:
            return None

    def _on_imu(self, sample: zenoh.Sample) -> None:
        rig = self._rig(sample)
        try:
            batch = codec.decode(sample.payload.to_bytes(), ImuBatch)
        except ProtocolError:
            return  # the service counts bad IMU batches
        if rig is None:
            return
        with self._lock:
            self._attitude.setdefault(rig, AttitudeRing()).add(batch)

    def _on_info(self, sample: zenoh.Sample) -> None:
        rig = self._rig(sample)
        try:
            info = codec.decode(sample.payload.to_bytes(), CameraInfo)
        except ProtocolError:
            return
        if rig is not None:
            with self._lock:
                self._T_cam_imu[rig] = info.T_cam_imu

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            pose = codec.decode(sample.payload.to_bytes(), ObjectPose)
        except ProtocolError:
            return
        with self._lock:
            ring = self._attitude.get(pose.rig)
            q = None if ring is None else attitude_at(ring.stamps, ring.quats, pose.stamp_ns,
                                                      self.max_gap_ns)
            T_ci = self._T_cam_imu.get(pose.rig)
        if q is None:
            self.skipped += 1
            return
        position, orientation = pose_from_matrix(gravity_aligned(pose.matrix(), q, T_ci))
        out = dataclasses.replace(pose, frame_id=gravity_frame_id(pose.rig), position=position,
                                  orientation=orientation)
        key = gravity_pose_key(pose.rig, pose.object, prefix=self.prefix)
        try:
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._pubs[key] = self.session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.DROP, express=True)
            pub.put(codec.encode(out))
            self.sent += 1
        except zenoh.ZError:  # the session is closing
            pass

    def close(self) -> None:
        """Undeclare the subscribers and publishers."""
        for sub in self._subs:
            sub.undeclare()
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        for pub in pubs:
            pub.undeclare()
