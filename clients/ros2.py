"""ROS 2 messages <-> vipose messages, without a ROS install (CDR through rosbags).

Pure conversions; the Zenoh shells are :mod:`vipose.clients.ros2_bridge`.

Keys: zenoh-bridge-ros2dds carries ROS 2 topic ``/a/b`` on Zenoh key ``a/b``
(the leading slash dropped), each sample one CDR-serialized message with its
4-byte encapsulation header; :func:`bridge_key` makes that key.

Out (vipose -> ROS 2): an ``ObjectPose`` (``T_co``) becomes a
``geometry_msgs/msg/PoseStamped`` (header = the frame's stamp and camera optical
frame, pose = the object in the camera frame) and a
``geometry_msgs/msg/TransformStamped`` parent camera frame -> child
:func:`object_frame_id` (``<rig>/<obj>``), for a ``tf2_msgs/msg/TFMessage``.

In (ROS 2 -> vipose), as the ROS 2 bag reader of ``vipose-replay`` does:

- ``sensor_msgs/msg/Image`` rgb8 / bgr8 / mono8 / rgba8 / bgra8 -> ``CameraImage``
  JPEG (``encoding="jpeg"``) or raw rgb8 / bgr8 (``"raw"``: mono8 repeated into
  bgr8, alpha dropped); other encodings raise ValueError.
- ``sensor_msgs/msg/CompressedImage``: JPEG / PNG bytes passed through
  (recognised by their signature; size from the file header).
- ``sensor_msgs/msg/Imu``: one sample each; :func:`imu_batch_from_ros` makes a
  batch. Orientation: the message's, normalised, as the attitude ``q_wb``;
  when ``orientation_covariance[0] == -1`` (ROS: no estimate) a gravity-aligned
  estimate if the caller keeps a ``GravityAttitude`` (the bag replay and the
  bridge do), else the identity; identity too when it is not a unit quaternion.
- ``sensor_msgs/msg/CameraInfo``: k, d, width, height, distortion_model
  (plumb_bob / radtan, rational_polynomial, equidistant / fisheye; coefficients
  padded with zeros to the model's count); k all zero (uncalibrated) raises
  ValueError. ROS carries no IMU extrinsics: ``T_cam_imu`` is the caller's.

Stamps: ``header.stamp`` (sec, nanosec) as integer ns; a zero stamp takes the
caller's fallback (a bag's log time, a receive time).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from vipose.protocol.image_header import encoded_size, sniff_encoding
from vipose.protocol.messages import (
    DISTORTION_MODELS,
    CameraImage,
    CameraInfo,
    ImuBatch,
    ObjectPose,
)

from .image_codec import MissingDependency, encode_image, import_cv2

__all__ = [
    "POSE_STAMPED",
    "TF_MESSAGE",
    "bridge_key",
    "camera_info_from_ros",
    "deserialize",
    "image_from_ros",
    "imu_batch_from_ros",
    "imu_orientation_from_ros",
    "object_frame_id",
    "pose_stamped",
    "ros_time",
    "serialize",
    "stamp_ns_from_ros",
    "tf_edges_from_ros",
    "tf_message",
    "transform_between",
    "typestore",
]

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
_NS = 1_000_000_000
_IDENTITY_Q = (0.0, 0.0, 0.0, 1.0)
_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}
_DISTORTION_ALIASES = {
    "": "none", "none": "none", "plumb_bob": "plumb_bob", "radtan": "plumb_bob",
    "rational_polynomial": "rational_polynomial", "equidistant": "equidistant",
    "fisheye": "equidistant", "kannala_brandt": "equidistant",
}


@functools.cache
def typestore() -> Any:
    """rosbags' ROS 2 Humble type store (message classes, CDR (de)serializer)."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise MissingDependency(f"ROS 2 messages need rosbags: pip install rosbags ({exc})"
                                ) from None
    return get_typestore(Stores.ROS2_HUMBLE)


def serialize(msg: Any, typename: str) -> bytes:
    """CDR bytes (little-endian, with the encapsulation header) of a rosbags message."""
    return bytes(typestore().serialize_cdr(msg, typename))


def deserialize(data: bytes, typename: str) -> Any:
    """A rosbags message from CDR bytes; ValueError if they are not a ``typename``."""
    try:
        return typestore().deserialize_cdr(data, typename)
    except Exception as exc:  # rosbags raises struct.error, IndexError, ... on bad bytes
        raise ValueError(f"not a CDR {typename}: {type(exc).__name__}: {exc}") from None


def bridge_key(topic: str) -> str:
    """The Zenoh key zenoh-bridge-ros2dds uses for ROS 2 ``topic``: ``/a/b`` -> ``a/b``."""
    key = topic.strip("/")
    if not key or any(c in key for c in "*$?#") or "//" in key:
        raise ValueError(f"expected a ROS 2 topic name like /camera/image_raw, got {topic!r}")
    return key


def object_frame_id(rig: str, obj: str) -> str:
    """The TF frame of an object: ``<rig>/<obj>`` (one object seen by two rigs: two frames)."""
    return f"{rig}/{obj}"


def ros_time(stamp_ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` of integer nanoseconds."""
    sec, nanosec = divmod(int(stamp_ns), _NS)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def stamp_ns_from_ros(header: Any, fallback_ns: int = 0) -> int:
    """``header.stamp`` in integer ns; ``fallback_ns`` if it is unset (0)."""
    ns = int(header.stamp.sec) * _NS + int(header.stamp.nanosec)
    return ns if ns > 0 else int(fallback_ns)


def _header(stamp_ns: int, frame_id: str) -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=ros_time(stamp_ns), frame_id=frame_id)


def pose_stamped(pose: ObjectPose) -> Any:
    """``geometry_msgs/msg/PoseStamped`` of ``T_co``: the object in the camera frame."""
    t = typestore().types
    x, y, z = (float(v) for v in pose.position)
    qx, qy, qz, qw = (float(v) for v in pose.orientation)
    return t[POSE_STAMPED](
        header=_header(pose.stamp_ns, pose.frame_id),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))


def tf_message(poses: Sequence[ObjectPose]) -> Any:
    """``tf2_msgs/msg/TFMessage``: per pose, camera frame -> :func:`object_frame_id`."""
    t = typestore().types
    transforms = []
    for pose in poses:
        x, y, z = (float(v) for v in pose.position)
        qx, qy, qz, qw = (float(v) for v in pose.orientation)
        transforms.append(t["geometry_msgs/msg/TransformStamped"](
            header=_header(pose.stamp_ns, pose.frame_id),
            child_frame_id=object_frame_id(pose.rig, pose.object),
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                rotation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))))
    return t[TF_MESSAGE](transforms=transforms)


# ----------------------------------------------------------------------------- in


def camera_info_from_ros(ros: Any, fallback_ns: int = 0,
                         T_cam_imu: np.ndarray | None = None) -> CameraInfo:
    """``CameraInfo`` of a ``sensor_msgs/msg/CameraInfo`` (see the module docstring)."""
    K = np.asarray(ros.k, dtype=np.float64).reshape(3, 3)
    if not K.any():
        raise ValueError("uncalibrated camera (k all zero)")
    model = _DISTORTION_ALIASES.get(str(ros.distortion_model).lower())
    D = np.asarray(ros.d, dtype=np.float64)
    if model is None:
        raise ValueError(f"unsupported distortion model {ros.distortion_model!r}")
    if model == "plumb_bob" and not D.size:
        model = "none"
    want = DISTORTION_MODELS[model]
    if D.size > want and np.any(D[want:]):
        raise ValueError(f"{D.size} distortion coefficients for {model} (expected {want})")
    D = np.concatenate([D[:want], np.zeros(max(0, want - D.size))])
    return CameraInfo(stamp_ns=stamp_ns_from_ros(ros.header, fallback_ns),
                      frame_id=ros.header.frame_id or "camera", width=int(ros.width),
                      height=int(ros.height), K=K, distortion_model=model, D=D,
                      T_cam_imu=T_cam_imu)


def _decoded_size(data: bytes) -> tuple[int, int]:
    cv2 = import_cv2("the size of an image without a readable header")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("image bytes do not decode")
    return int(img.shape[1]), int(img.shape[0])


def _compressed_image(ros: Any, fallback_ns: int) -> CameraImage:
    data = bytes(ros.data)
    encoding = sniff_encoding(data)
    if encoding is None:
        raise ValueError(f"compressed format {ros.format!r} is neither JPEG nor PNG")
    try:
        size = encoded_size(data, encoding)
    except ValueError:  # no readable header: the decoder says
        size = _decoded_size(data)
    return CameraImage(stamp_ns=stamp_ns_from_ros(ros.header, fallback_ns),
                       frame_id=ros.header.frame_id or "camera", encoding=encoding,
                       width=size[0], height=size[1], data=data)


def _raw_pixels(ros: Any) -> tuple[np.ndarray, bool]:
    """(uint8 [H, W, 3] pixels, True if BGR) of a raw ``sensor_msgs/msg/Image``."""
    enc = str(ros.encoding).lower()
    ch = _RAW_CHANNELS.get(enc)
    if ch is None:
        raise ValueError(f"unsupported image encoding {ros.encoding!r}")
    w, h, step = int(ros.width), int(ros.height), int(ros.step)
    buf = np.frombuffer(bytes(ros.data), dtype=np.uint8)
    if step < w * ch or buf.size < step * h:
        raise ValueError(f"{buf.size} bytes do not hold {w}x{h} {enc} with step {step}")
    px = buf[: step * h].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if ch == 1:
        return np.repeat(px, 3, axis=2), True  # grey: the same in either order
    return np.ascontiguousarray(px[:, :, :3]), enc.startswith("bgr")


def image_from_ros(ros: Any, fallback_ns: int = 0, *, encoding: str = "jpeg",
                   jpeg_quality: int = 90) -> CameraImage:
    """``CameraImage`` of a ``sensor_msgs/msg/Image`` or ``CompressedImage``.

    ``encoding`` (raw images only): jpeg, or raw (rgb8 / bgr8 as received; other
    raw encodings as bgr8). Raises ValueError for what cannot be converted.
    """
    if hasattr(ros, "format"):  # CompressedImage has format, Image has encoding
        return _compressed_image(ros, fallback_ns)
    if encoding not in ("jpeg", "raw"):
        raise ValueError(f"encoding: expected jpeg or raw, got {encoding!r}")
    px, bgr = _raw_pixels(ros)
    wire = encoding
    if encoding == "raw" and str(ros.encoding).lower() not in ("rgb8", "bgr8"):
        wire = "bgr8"
    enc, data, w, h = encode_image(px, wire, bgr=bgr, jpeg_quality=jpeg_quality)
    return CameraImage(stamp_ns=stamp_ns_from_ros(ros.header, fallback_ns),
                       frame_id=ros.header.frame_id or "camera", encoding=enc,
                       width=w, height=h, data=data)


def imu_orientation_from_ros(ros: Any) -> tuple[float, float, float, float]:
    """The Imu message's orientation [x, y, z, w]; identity if unknown (module docstring)."""
    if float(ros.orientation_covariance[0]) == -1.0:
        return _IDENTITY_Q
    o = ros.orientation
    q = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or abs(norm - 1.0) > 0.01:
        return _IDENTITY_Q
    return tuple(q / norm)


def tf_edges_from_ros(tf: Any) -> list[tuple[str, str, np.ndarray]]:
    """(parent frame, child frame, ``T_parent_child`` 4x4) of each transform of a
    ``tf2_msgs/msg/TFMessage`` (``x_parent = T x_child``), leading slashes dropped."""
    from vipose.protocol.poses import matrix_from_pose

    out = []
    for t in tf.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
        if not np.isfinite(quat).all() or np.linalg.norm(quat) < 1e-9:
            continue
        T = matrix_from_pose(np.array([tr.x, tr.y, tr.z], np.float64),
                             quat / np.linalg.norm(quat))
        out.append((str(t.header.frame_id).lstrip("/"), str(t.child_frame_id).lstrip("/"), T))
    return out


def transform_between(edges: Sequence[tuple[str, str, np.ndarray]], target: str,
                      source: str) -> np.ndarray | None:
    """``T_target_source`` (4x4: ``x_target = T x_source``) composed along the tf tree
    ``edges`` (:func:`tf_edges_from_ros`); None when the frames are not connected.
    ``transform_between(edges, camera_frame, imu_frame)`` is ``T_cam_imu``."""
    target, source = target.lstrip("/"), source.lstrip("/")
    nbrs: dict[str, list[tuple[str, np.ndarray]]] = {}
    for parent, child, T in edges:
        nbrs.setdefault(parent, []).append((child, T))  # T_parent_child
        nbrs.setdefault(child, []).append((parent, np.linalg.inv(T)))  # T_child_parent
    known = {target: np.eye(4)}  # frame -> T_target_frame
    todo = [target]
    while todo:
        a = todo.pop()
        for b, T_ab in nbrs.get(a, []):
            if b not in known:
                known[b] = known[a] @ T_ab
                todo.append(b)
    return known.get(source)


def imu_batch_from_ros(stamps: Sequence[int], samples: Sequence[Any],
                       attitude: Any = None) -> ImuBatch:
    """``ImuBatch`` of ``sensor_msgs/msg/Imu`` samples and their stamps (integer ns).

    ``attitude``: a :class:`~vipose.clients.attitude.GravityAttitude` fed with every
    batch of the stream; samples without an orientation (``orientation_covariance[0]
    == -1``) take its gravity-aligned estimate instead of the identity.
    """
    acc = np.asarray([(s.linear_acceleration.x, s.linear_acceleration.y,
                       s.linear_acceleration.z) for s in samples], dtype=np.float64)
    gyro = np.asarray([(s.angular_velocity.x, s.angular_velocity.y, s.angular_velocity.z)
                       for s in samples], dtype=np.float64)
    st = np.asarray(stamps, dtype=np.int64)
    q = np.asarray([imu_orientation_from_ros(s) for s in samples], np.float64)
    if attitude is not None:
        est = attitude.update(st, acc, gyro)
        unknown = np.array([float(s.orientation_covariance[0]) == -1.0 for s in samples])
        q[unknown] = est[unknown]
    return ImuBatch(frame_id=samples[0].header.frame_id or "imu", stamp_ns=st, accel=acc,
                    gyro=gyro, orientation=q)
