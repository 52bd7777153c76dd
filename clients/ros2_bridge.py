"""ROS 2 over Zenoh: vipose poses out as ROS 2 topics, bridged ROS 2 sensors in.

Both speak CDR on the keys zenoh-bridge-ros2dds gives ROS 2 topics (``/a/b`` on
key ``a/b``; :func:`vipose.clients.ros2.bridge_key`), so a ROS 2 system behind
such a bridge sees and feeds them as ordinary topics. Conversions:
:mod:`vipose.clients.ros2`.

- :class:`Ros2PoseOutput`: every ``tracking`` ``ObjectPose`` becomes a
  ``geometry_msgs/msg/PoseStamped`` on ``<namespace>/<rig>/<obj>/pose`` and a
  ``tf2_msgs/msg/TFMessage`` on ``/tf`` (camera frame -> ``<rig>/<obj>``).
  Poses of other statuses are not sent: a lost object's last estimate is not a
  measurement (its ``event`` key says it was lost). The service runs one when
  its config says ``[ros2] enabled = true``.
- :class:`Ros2SensorRelay`: ``sensor_msgs`` Image or CompressedImage, Imu and
  CameraInfo topics drive a rig through a :class:`SensorPublisher`: IMU
  samples in batches of ``imu_batch``, pending ones flushed before each frame
  (a frame never overtakes the IMU before it); a camera info re-published only
  when the calibration changes; ``T_cam_imu`` given by the caller (ROS has no
  field for it). ``vipose-publish RIG --ros2`` runs one.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import zenoh

from vipose.protocol import ProtocolError, codec
from vipose.protocol.keys import DEFAULT_PREFIX, KeyKind, wildcard
from vipose.protocol.messages import CameraInfo, ObjectPose

from .attitude import GravityAttitude
from .ros2 import (
    POSE_STAMPED,
    TF_MESSAGE,
    bridge_key,
    camera_info_from_ros,
    deserialize,
    image_from_ros,
    imu_batch_from_ros,
    pose_stamped,
    serialize,
    stamp_ns_from_ros,
    tf_message,
)
from .sensor_publisher import SensorPublisher

__all__ = ["SENSOR_TYPES", "Ros2PoseOutput", "Ros2SensorRelay", "pose_topic"]

log = logging.getLogger(__name__)

SENSOR_TYPES = {
    "image": "sensor_msgs/msg/Image",
    "compressed": "sensor_msgs/msg/CompressedImage",
    "imu": "sensor_msgs/msg/Imu",
    "info": "sensor_msgs/msg/CameraInfo",
}
"""Relay input kind -> the ROS 2 message type on its topic."""


def pose_topic(namespace: str, rig: str, obj: str) -> str:
    """ROS 2 topic of an object's PoseStamped: ``<namespace>/<rig>/<obj>/pose``."""
    return f"/{namespace.strip('/')}/{rig}/{obj}/pose"


class Ros2PoseOutput:
    """Republish vipose poses as ROS 2 PoseStamped + TF (see the module docstring).

    Args:
        session: an open Zenoh session (borrowed).
        prefix: the vipose key prefix of the poses.
        namespace: ROS 2 namespace of the pose topics.
        tf: also publish ``/tf``.
        local_only: only poses published by this session (a service: other
            instances republish their own).
    """

    def __init__(self, session: zenoh.Session, *, prefix: str = DEFAULT_PREFIX,
                 namespace: str = "/vipose", tf: bool = True, local_only: bool = False) -> None:
        self.session = session
        self.namespace = namespace
        self.tf = tf
        self.sent = 0
        self.skipped = 0
        self._lock = threading.Lock()
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._tf_key = bridge_key("/tf")
        origin = zenoh.Locality.SESSION_LOCAL if local_only else zenoh.Locality.ANY
        self._sub = session.declare_subscriber(wildcard(KeyKind.POSE, prefix=prefix),
                                               self._on_pose, allowed_origin=origin)

    def _pub(self, key: str) -> zenoh.Publisher:
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.DROP, express=True)
            return pub

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            pose = codec.decode(sample.payload.to_bytes(), ObjectPose)
        except ProtocolError:
            self.skipped += 1
            return
        if pose.status != "tracking":
            self.skipped += 1
            return
        try:
            key = bridge_key(pose_topic(self.namespace, pose.rig, pose.object))
            self._pub(key).put(serialize(pose_stamped(pose), POSE_STAMPED))
            if self.tf:
                self._pub(self._tf_key).put(serialize(tf_message([pose]), TF_MESSAGE))
            self.sent += 1
        except zenoh.ZError:  # the session is closing
            log.debug("ROS 2 pose not sent", exc_info=True)

    def close(self) -> None:
        """Undeclare the subscriber and the publishers."""
        self._sub.undeclare()
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        for pub in pubs:
            pub.undeclare()


def _same_calibration(a: CameraInfo | None, b: CameraInfo) -> bool:
    return a is not None and (a.width, a.height, a.distortion_model) == (
        b.width, b.height, b.distortion_model) and np.array_equal(a.K, b.K) and np.array_equal(
        a.D, b.D)


class Ros2SensorRelay:
    """Feed a rig from bridged ROS 2 sensor topics (see the module docstring).

    Args:
        pub: the rig's publisher (its session also receives the ROS 2 topics).
        topics: kind (``image``, ``compressed``, ``imu``, ``info``) -> ROS 2 topic.
        encoding: raw Image frames as ``jpeg`` or ``raw`` (CompressedImage passes through).
        imu_batch: IMU samples per ImuBatch.
        T_cam_imu: 4x4 IMU -> camera extrinsics for the CameraInfo, or None.
        max_frames: relay this many frames, then none (``done`` is set); None: no limit.
            Checked under the relay's lock, so a frame arriving while the caller
            reacts to ``done`` is not relayed.
    """

    def __init__(self, pub: SensorPublisher, topics: Mapping[str, str], *,
                 encoding: str = "jpeg", imu_batch: int = 4,
                 T_cam_imu: np.ndarray | None = None, max_frames: int | None = None) -> None:
        unknown = sorted(set(topics) - set(SENSOR_TYPES))
        if unknown or not topics:
            raise ValueError(f"topics: kinds must be among {sorted(SENSOR_TYPES)}, got "
                             f"{sorted(topics)}")
        if imu_batch < 1:
            raise ValueError(f"imu_batch: expected >= 1, got {imu_batch}")
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames: expected >= 1 or None, got {max_frames}")
        self.pub = pub
        self.max_frames = max_frames
        self.done = threading.Event()
        self.encoding = encoding
        self.imu_batch = int(imu_batch)
        self.T_cam_imu = T_cam_imu
        self.frames = 0
        self.errors: dict[str, int] = {}
        self._lock = threading.Lock()
        self._pending: list[tuple[int, Any]] = []
        self._attitude = GravityAttitude()  # for Imu messages without an orientation
        self._subs = [
            pub.session.declare_subscriber(bridge_key(topic), self._handler(kind))
            for kind, topic in topics.items()
        ]

    def _handler(self, kind: str):
        typename = SENSOR_TYPES[kind]

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                ros = deserialize(sample.payload.to_bytes(), typename)
                with self._lock:  # callbacks of different topics may run at once
                    self._take(kind, ros)
            except (ValueError, ProtocolError) as exc:
                with self._lock:
                    self.errors[kind] = self.errors.get(kind, 0) + 1
                    first = self.errors[kind] == 1
                if first:
                    log.warning("ROS 2 %s message not converted: %s", kind, exc)
            except zenoh.ZError:  # the session is closing
                log.debug("ROS 2 %s message not relayed", kind, exc_info=True)

        return on_sample

    def _take(self, kind: str, ros: Any) -> None:
        now = time.time_ns()
        if kind == "imu":
            self._pending.append((stamp_ns_from_ros(ros.header, now), ros))
            if len(self._pending) >= self.imu_batch:
                self._flush_imu()
        elif kind == "info":
            info = camera_info_from_ros(ros, now, self.T_cam_imu)
            if not _same_calibration(self.pub.camera_info, info):
                self.pub.publish_camera_info(info)
        else:
            if self.done.is_set():
                return
            self._flush_imu()
            frame = image_from_ros(ros, now, encoding=self.encoding,
                                   jpeg_quality=self.pub.jpeg_quality)
            self.pub.put_frame(dataclasses.replace(frame, frame_id=self.pub.camera_frame_id))
            self.frames += 1
            if self.max_frames is not None and self.frames >= self.max_frames:
                self.done.set()

    def _flush_imu(self) -> None:
        if not self._pending:
            return
        samples, self._pending = self._pending, []
        batch = imu_batch_from_ros([s for s, _ in samples], [m for _, m in samples],
                                   self._attitude)
        self.pub.publish_imu(batch.stamp_ns, batch.accel, batch.gyro, batch.orientation)

    def close(self) -> None:
        """Undeclare the subscribers and send the IMU samples still pending."""
        for sub in self._subs:
            sub.undeclare()
        with self._lock:
            self._flush_imu()
