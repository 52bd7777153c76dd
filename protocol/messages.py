"""Message types of vipose: frozen dataclasses, validated when constructed.

Conventions (docs/protocol.md): SI units; ``stamp_ns`` is integer nanoseconds on the
sensor's clock; camera frames are OpenCV optical frames (x right, y down,
z forward); a pose is ``T_co`` (object -> camera, ``x_cam = R @ x_obj + t``)
carried as ``position`` [x, y, z] in metres and ``orientation`` [x, y, z, w], a
unit quaternion. Field names are the wire contract: each field is one key of
the message's msgpack map (see :mod:`vipose.protocol.codec`).

Construction raises :class:`~vipose.protocol.errors.ProtocolError` for any
invalid field. Arrays are stored read-only in their wire dtype; lists are
accepted and converted (``ObjectPose(position=[0, 0, 0.5], ...)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from .errors import ProtocolError
from .fields import (
    Array,
    Bool,
    Bytes,
    Dict,
    Float,
    Int,
    Optional,
    Record,
    Records,
    Scalar,
    Str,
    wire,
)
from .image_header import JPEG_MAGIC, PNG_MAGIC
from .limits import Limits
from .poses import matrix_from_pose, pose_from_matrix

__all__ = [
    "DISTORTION_MODELS",
    "ERROR_CODES",
    "EVENT_KINDS",
    "IMAGE_ENCODINGS",
    "MESH_FORMATS",
    "MESSAGE_TYPES",
    "POSE_STATUSES",
    "QUATERNION_TOLERANCE",
    "CameraImage",
    "CameraInfo",
    "ErrorReply",
    "GroundTruth",
    "ImuBatch",
    "InitRequest",
    "Message",
    "ObjectEvent",
    "ObjectList",
    "ObjectPose",
    "ObjectStatus",
    "RemoveRequest",
    "Reply",
    "ResetRequest",
    "ServiceStats",
]

ImageEncoding = Literal["jpeg", "png", "rgb8", "bgr8"]
PoseStatus = Literal["tracking", "lost", "uninitialised", "stale"]
EventKind = Literal["initialised", "reset", "lost", "removed"]
MeshFormat = Literal["obj", "ply", "glb", "gltf", "stl"]
DistortionModel = Literal["none", "plumb_bob", "rational_polynomial", "equidistant"]
ErrorCode = Literal["bad_request", "not_found", "conflict", "unavailable", "internal",
                    "forbidden"]

IMAGE_ENCODINGS: tuple[str, ...] = get_args(ImageEncoding)
POSE_STATUSES: tuple[str, ...] = get_args(PoseStatus)
EVENT_KINDS: tuple[str, ...] = get_args(EventKind)
MESH_FORMATS: tuple[str, ...] = get_args(MeshFormat)
ERROR_CODES: tuple[str, ...] = get_args(ErrorCode)
DISTORTION_MODELS: dict[str, int] = {
    "none": 0,
    "plumb_bob": 5,  # k1, k2, p1, p2, k3 (ROS sensor_msgs/CameraInfo)
    "rational_polynomial": 8,  # k1, k2, p1, p2, k3, k4, k5, k6
    "equidistant": 4,  # fisheye k1..k4
}
"""Distortion models and their number of coefficients ``D``."""

QUATERNION_TOLERANCE = 1e-3
"""Largest accepted ``| ||q|| - 1 |``: a float32 round trip stays well inside it,
an unnormalised or garbage quaternion does not."""

_RIGID_TOLERANCE = 1e-5

STAMP = Int(0)
ID = Str(id=True)
FRAME_ID = Str()
POSITION = Array("<f8", (3,))
ORIENTATION = Array("<f8", (4,))


def _check_unit_quaternions(q: np.ndarray, path: str) -> None:
    err = np.abs(np.linalg.norm(q, axis=-1) - 1.0)
    if err.size and err.max() > QUATERNION_TOLERANCE:
        raise ProtocolError(
            f"expected unit quaternions (|norm - 1| <= {QUATERNION_TOLERANCE}), "
            f"got norm error {err.max():.3g}",
            path,
        )


def _check_rigid(T: np.ndarray, path: str) -> None:
    """4x4 rigid transform: last row [0, 0, 0, 1], rotation orthonormal with det +1."""
    if not np.isfinite(T).all():
        raise ProtocolError("expected finite values, got NaN or inf", path)
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ProtocolError(f"expected last row [0, 0, 0, 1], got {T[3].tolist()}", path)
    R = T[:3, :3]
    ortho = np.abs(R.T @ R - np.eye(3)).max()
    if ortho > _RIGID_TOLERANCE or np.linalg.det(R) < 0:
        raise ProtocolError(
            f"expected a rotation (R^T R = I within {_RIGID_TOLERANCE}, det +1), "
            f"got error {ortho:.3g}, det {np.linalg.det(R):.3g}",
            path,
        )


class Message(Record):
    """Base of every top-level message type (the ones that travel with an envelope)."""


class _Posed:
    """Shared helpers of messages carrying ``position`` + ``orientation`` (``T_co``)."""

    position: np.ndarray
    orientation: np.ndarray

    def matrix(self) -> np.ndarray:
        """The pose as a 4x4 float64 matrix ``T_co`` (object -> camera), metres."""
        return matrix_from_pose(self.position, self.orientation)


def _pose_from_matrix(T: Any, path: str) -> tuple[np.ndarray, np.ndarray]:
    T = Array("<f8", (4, 4)).check(T, path)
    _check_rigid(T, path)
    return pose_from_matrix(T)


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class CameraImage(Message):
    """One camera frame. Key ``<p>/<rig>/camera/image``.

    Attributes:
        stamp_ns: capture time, integer nanoseconds on the rig's sensor clock.
        frame_id: camera optical frame (x right, y down, z forward) the image is in.
        encoding: jpeg or png (compressed file bytes), rgb8 or bgr8 (raw, 3 bytes
            per pixel, row-major, no row padding).
        width: image width in pixels.
        height: image height in pixels.
        data: the encoded image; for raw encodings exactly width * height * 3 bytes.
    """

    stamp_ns: int = wire(STAMP)
    frame_id: str = wire(FRAME_ID)
    encoding: ImageEncoding = wire(Str(choices=IMAGE_ENCODINGS))
    width: int = wire(Int(1, 65535))
    height: int = wire(Int(1, 65535))
    data: bytes = wire(Bytes())

    def pixels(self) -> np.ndarray:
        """Raw frames only: a read-only uint8 [height, width, 3] view of ``data``.

        Compressed frames (jpeg, png) need an image decoder (e.g. cv2.imdecode),
        which the protocol package does not carry; they raise ProtocolError.
        """
        if self.encoding not in ("rgb8", "bgr8"):
            raise ProtocolError(
                f"pixels() needs a raw encoding (rgb8, bgr8), got {self.encoding}",
                "CameraImage.encoding",
            )
        return np.frombuffer(self.data, dtype=np.uint8).reshape(self.height, self.width, 3)

    def _validate(self) -> None:
        if self.encoding in ("rgb8", "bgr8"):
            want = self.width * self.height * 3
            if len(self.data) != want:
                raise ProtocolError(
                    f"expected {want} bytes for {self.width}x{self.height} {self.encoding}, "
                    f"got {len(self.data)}",
                    "CameraImage.data",
                )
        # A mislabelled encoding would be decoded wrongly downstream: check the magic.
        magic = JPEG_MAGIC if self.encoding == "jpeg" else PNG_MAGIC
        if self.encoding in ("jpeg", "png") and not self.data.startswith(magic):
            raise ProtocolError(
                f"data does not start with the {self.encoding} signature {magic!r}, "
                f"got {self.data[:8]!r}",
                "CameraImage.data",
            )


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class CameraInfo(Message):
    """Camera intrinsics, like sensor_msgs/CameraInfo. Key ``<p>/<rig>/camera/info``.

    Attributes:
        stamp_ns: time from which this calibration holds, integer nanoseconds.
        frame_id: camera optical frame (x right, y down, z forward).
        width: calibrated image width in pixels.
        height: calibrated image height in pixels.
        K: 3x3 intrinsic matrix, row-major, pixels: [[fx, 0, cx], [0, fy, cy],
            [0, 0, 1]]; float64.
        distortion_model: none, plumb_bob (5 coefficients), rational_polynomial (8)
            or equidistant (4).
        D: distortion coefficients of distortion_model, float64 [n].
        T_cam_imu: optional 4x4 float64 rigid transform from the IMU frame to this
            camera frame (x_cam = T_cam_imu @ x_imu), metres; None if unknown.
    """

    stamp_ns: int = wire(STAMP)
    frame_id: str = wire(FRAME_ID)
    width: int = wire(Int(1, 65535))
    height: int = wire(Int(1, 65535))
    K: np.ndarray = wire(Array("<f8", (3, 3)))
    distortion_model: DistortionModel = wire(Str(choices=tuple(DISTORTION_MODELS)))
    D: np.ndarray = wire(Array("<f8", ("n",)))
    T_cam_imu: np.ndarray | None = wire(Optional(Array("<f8", (4, 4))), default=None)

    def _validate(self) -> None:
        K = self.K
        if not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise ProtocolError(f"expected last row [0, 0, 1], got {K[2].tolist()}", "CameraInfo.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ProtocolError(
                f"expected fx > 0 and fy > 0, got fx={K[0, 0]}, fy={K[1, 1]}", "CameraInfo.K"
            )
        want = DISTORTION_MODELS[self.distortion_model]
        if self.D.shape[0] != want:
            raise ProtocolError(
                f"expected {want} coefficients for {self.distortion_model}, "
                f"got {self.D.shape[0]}",
                "CameraInfo.D",
            )
        if self.T_cam_imu is not None:
            _check_rigid(self.T_cam_imu, "CameraInfo.T_cam_imu")


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ImuBatch(Message):
    """N IMU samples, sensor_msgs/Imu semantics. Key ``<p>/<rig>/imu``.

    Order and spacing of the stamps are not checked here: sorting, de-duplicating
    and gap handling belong to the receiver's IMU buffer.

    Attributes:
        frame_id: IMU frame the vectors are expressed in.
        stamp_ns: int64 [N], sample times, integer nanoseconds on the sensor clock.
        accel: float64 [N, 3], linear acceleration in m/s^2, including gravity.
        gyro: float64 [N, 3], angular velocity in rad/s.
        orientation: float64 [N, 4], attitude [x, y, z, w] of the IMU frame from
            the device's own filter (unit quaternions).
    """

    frame_id: str = wire(FRAME_ID)
    stamp_ns: np.ndarray = wire(Array("<i8", ("N",)))
    accel: np.ndarray = wire(Array("<f8", ("N", 3)))
    gyro: np.ndarray = wire(Array("<f8", ("N", 3)))
    orientation: np.ndarray = wire(Array("<f8", ("N", 4)))

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    def _validate(self) -> None:
        n = self.stamp_ns.shape[0]
        if n < 1:
            raise ProtocolError("expected at least one sample, got 0", "ImuBatch.stamp_ns")
        for name in ("accel", "gyro", "orientation"):
            got = getattr(self, name).shape[0]
            if got != n:
                raise ProtocolError(
                    f"expected N={n} rows (len(stamp_ns)), got {got}", f"ImuBatch.{name}"
                )
        if self.stamp_ns.min() < 0:
            raise ProtocolError(
                f"expected stamps >= 0, got {int(self.stamp_ns.min())}", "ImuBatch.stamp_ns"
            )
        _check_unit_quaternions(self.orientation, "ImuBatch.orientation")

    def _check_limits(self, limits: Limits) -> None:
        if len(self) > limits.max_imu_samples:
            raise ProtocolError(
                f"{len(self)} samples exceed max_imu_samples={limits.max_imu_samples}",
                "ImuBatch.stamp_ns",
            )


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ObjectPose(Message, _Posed):
    """Pose of one object. Key ``<p>/<rig>/objects/<obj>/pose`` (stream and replies).

    Attributes:
        rig: rig id (the camera the pose is relative to).
        object: object id.
        stamp_ns: time the pose holds at, integer nanoseconds, rig sensor clock
            (the frame's stamp, or the query's ``at`` for a prediction).
        frame_id: camera optical frame the pose is expressed in.
        position: float64 [3], object origin in the camera frame, metres (t of T_co).
        orientation: float64 [4], rotation object -> camera [x, y, z, w] (unit).
        status: tracking (fresh estimate), lost (tracking failed; last estimate),
            uninitialised (no pose yet; position/orientation meaningless), stale
            (last estimate, no new frame for a while).
        confidence: 0..1, the tracker's confidence in this pose.
    """

    rig: str = wire(ID)
    object: str = wire(ID)
    stamp_ns: int = wire(STAMP)
    frame_id: str = wire(FRAME_ID)
    position: np.ndarray = wire(POSITION)
    orientation: np.ndarray = wire(ORIENTATION)
    status: PoseStatus = wire(Str(choices=POSE_STATUSES))
    confidence: float = wire(Float(0.0, 1.0))

    def _validate(self) -> None:
        _check_unit_quaternions(self.orientation, "ObjectPose.orientation")

    @classmethod
    def from_matrix(
        cls,
        T_co: Any,
        *,
        rig: str,
        object: str,
        stamp_ns: int,
        frame_id: str,
        status: PoseStatus = "tracking",
        confidence: float = 1.0,
    ) -> ObjectPose:
        """Build from a 4x4 rigid ``T_co`` (object -> camera, metres)."""
        position, orientation = _pose_from_matrix(T_co, "ObjectPose.from_matrix.T_co")
        return cls(
            rig=rig,
            object=object,
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            position=position,
            orientation=orientation,
            status=status,
            confidence=confidence,
        )


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class InitRequest(Message, _Posed):
    """Start tracking an object. Query payload on ``<p>/<rig>/objects/<obj>/init``.

    The mesh comes either inline (mesh_bytes + mesh_format) or by name from the
    service's catalogue (catalogue), never both.

    Attributes:
        object: object id; must equal the ``<obj>`` of the key.
        stamp_ns: time the initial pose holds at (a frame's stamp), integer ns.
        position: float64 [3], initial T_co translation, metres, camera frame.
        orientation: float64 [4], initial T_co rotation [x, y, z, w] (unit).
        mesh_bytes: the mesh file's bytes, or None when catalogue is given.
        mesh_format: format of mesh_bytes: obj, ply, glb, gltf or stl; None with
            catalogue.
        catalogue: id of a mesh known to the service, or None with mesh_bytes.
        mesh_scale: factor turning mesh units into metres (0.001 for a mesh in mm).
        model: id of the tracking network to use, or None for the service default.
        colour: float64 [3], the object's uniform colour as sRGB [r, g, b], each in
            [0, 1] (gamma-encoded, as in an image file or a colour picker: 8-bit
            values / 255); the mesh is rendered in this one colour, which
            replaces any texture or colours of its own; None keeps the mesh's
            colours (procedural ones for a mesh without any).
    """

    object: str = wire(ID)
    stamp_ns: int = wire(STAMP)
    position: np.ndarray = wire(POSITION)
    orientation: np.ndarray = wire(ORIENTATION)
    mesh_bytes: bytes | None = wire(Optional(Bytes()), default=None)
    mesh_format: MeshFormat | None = wire(Optional(Str(choices=MESH_FORMATS)), default=None)
    catalogue: str | None = wire(Optional(ID), default=None)
    mesh_scale: float = wire(Float(0.0, 1e6), default=1.0)
    model: str | None = wire(Optional(ID), default=None)
    colour: np.ndarray | None = wire(Optional(Array("<f8", (3,))), default=None)

    def _validate(self) -> None:
        _check_unit_quaternions(self.orientation, "InitRequest.orientation")
        if self.colour is not None and not ((self.colour >= 0) & (self.colour <= 1)).all():
            raise ProtocolError(
                f"expected sRGB values in [0, 1] (8-bit values / 255), got "
                f"{self.colour.tolist()}",
                "InitRequest.colour",
            )
        if (self.mesh_bytes is None) == (self.catalogue is None):
            raise ProtocolError(
                "expected exactly one of mesh_bytes and catalogue, got "
                + ("both" if self.catalogue is not None else "neither"),
                "InitRequest.mesh_bytes",
            )
        if (self.mesh_bytes is None) != (self.mesh_format is None):
            raise ProtocolError(
                "expected mesh_format exactly when mesh_bytes is given, got "
                f"mesh_format={self.mesh_format!r}",
                "InitRequest.mesh_format",
            )
        if self.mesh_scale <= 0:
            raise ProtocolError(f"expected > 0, got {self.mesh_scale}", "InitRequest.mesh_scale")


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ResetRequest(Message, _Posed):
    """Re-initialise a tracked object's pose. Query payload on ``.../<obj>/reset``.

    Attributes:
        object: object id; must equal the ``<obj>`` of the key.
        stamp_ns: time the pose holds at (a frame's stamp), integer nanoseconds.
        position: float64 [3], T_co translation, metres, camera frame.
        orientation: float64 [4], T_co rotation [x, y, z, w] (unit).
    """

    object: str = wire(ID)
    stamp_ns: int = wire(STAMP)
    position: np.ndarray = wire(POSITION)
    orientation: np.ndarray = wire(ORIENTATION)

    def _validate(self) -> None:
        _check_unit_quaternions(self.orientation, "ResetRequest.orientation")


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class RemoveRequest(Message):
    """Stop tracking an object and forget it (its mesh, pose and persisted state).
    Query payload on ``.../<obj>/remove``.

    Attributes:
        object: object id; must equal the ``<obj>`` of the key.
        reason: why, for the service's log and the ``removed`` event (optional).
    """

    object: str = wire(ID)
    reason: str = wire(Str(), default="")


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class Reply(Message):
    """Answer to an init, reset or remove query that was understood (ok or refused).

    Attributes:
        ok: True if the request was carried out.
        error: why it was refused (None exactly when ok).
        details: extra facts, id -> nil/bool/int/float/str (e.g. mesh_faces).
    """

    ok: bool = wire(Bool())
    error: str | None = wire(Optional(Str(nonempty=True)), default=None)
    details: dict[str, Any] = wire(Dict(Scalar()), default_factory=dict)

    def _validate(self) -> None:
        if self.ok != (self.error is None):
            raise ProtocolError(
                f"expected error None exactly when ok, got ok={self.ok}, error={self.error!r}",
                "Reply.error",
            )


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ErrorReply(Message):
    """Payload of ``query.reply_err``: the query could not be handled at all.

    Attributes:
        code: bad_request (undecodable or invalid payload or key), not_found
            (unknown rig or object), conflict (e.g. init of a tracked object),
            unavailable (service not ready), internal (a bug; see the logs),
            forbidden (an init / reset / remove without the service's control token).
        message: what went wrong, for humans (a ProtocolError's text).
    """

    code: ErrorCode = wire(Str(choices=ERROR_CODES))
    message: str = wire(Str(nonempty=True))


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ObjectStatus(Record):
    """One entry of an :class:`ObjectList` (not a message on its own).

    Attributes:
        object: object id.
        status: tracking, lost, uninitialised or stale (as ObjectPose.status).
        stamp_ns: stamp of the object's latest pose, integer ns; None if none yet.
    """

    object: str = wire(ID)
    status: PoseStatus = wire(Str(choices=POSE_STATUSES))
    stamp_ns: int | None = wire(Optional(STAMP), default=None)


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ObjectList(Message):
    """Objects registered on a rig. Reply of ``<p>/<rig>/objects``.

    Attributes:
        rig: rig id.
        objects: one ObjectStatus per object, object ids unique.
    """

    rig: str = wire(ID)
    objects: tuple[ObjectStatus, ...] = wire(Records(ObjectStatus), default=())

    def _validate(self) -> None:
        ids = [o.object for o in self.objects]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ProtocolError(f"expected unique object ids, got duplicates {dup}",
                                "ObjectList.objects")


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ObjectEvent(Message):
    """A change of an object's tracking state. Key ``<p>/<rig>/objects/<obj>/event``.

    Attributes:
        rig: rig id.
        object: object id.
        stamp_ns: sensor time of the frame at which it happened, integer ns.
        event: initialised, reset, lost (the loss criterion fired) or removed.
        reason: human-readable cause, e.g. the motion that triggered a loss.
    """

    rig: str = wire(ID)
    object: str = wire(ID)
    stamp_ns: int = wire(STAMP)
    event: EventKind = wire(Str(choices=EVENT_KINDS))
    reason: str = wire(Str(), default="")


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class GroundTruth(Message, _Posed):
    """True pose of one object in a recording. Key ``<p>/<rig>/objects/<obj>/gt``.

    Attributes:
        rig: rig id.
        object: object id.
        stamp_ns: frame time the pose holds at, integer nanoseconds.
        frame_id: camera optical frame the pose is expressed in.
        position: float64 [3], T_co translation, metres.
        orientation: float64 [4], T_co rotation [x, y, z, w] (unit).
        visible_fraction: 0..1, share of the object's projected area not occluded
            and inside the image.
    """

    rig: str = wire(ID)
    object: str = wire(ID)
    stamp_ns: int = wire(STAMP)
    frame_id: str = wire(FRAME_ID)
    position: np.ndarray = wire(POSITION)
    orientation: np.ndarray = wire(ORIENTATION)
    visible_fraction: float = wire(Float(0.0, 1.0))

    def _validate(self) -> None:
        _check_unit_quaternions(self.orientation, "GroundTruth.orientation")


@dataclass(frozen=True, eq=False, repr=False, kw_only=True)
class ServiceStats(Message):
    """Counters and latencies of one service. Key ``<p>/@service/<instance>/stats``.

    Attributes:
        instance: service instance id.
        stamp_ns: when the stats were taken, integer ns on the service's wall clock
            (time.time_ns), not a sensor clock.
        counters: id -> count since start (frames_in, frames_dropped,
            decode_errors, ...), each >= 0.
        latencies: stage id -> {statistic id -> seconds}, e.g.
            {"step": {"p50": 0.012, "p99": 0.031}}.
    """

    instance: str = wire(ID)
    stamp_ns: int = wire(STAMP)
    counters: dict[str, int] = wire(Dict(Int(0)), default_factory=dict)
    latencies: dict[str, dict[str, float]] = wire(Dict(Dict(Float(0.0))), default_factory=dict)


MESSAGE_TYPES: tuple[type[Message], ...] = (
    CameraImage,
    CameraInfo,
    ImuBatch,
    ObjectPose,
    InitRequest,
    ResetRequest,
    RemoveRequest,
    Reply,
    ErrorReply,
    ObjectList,
    ObjectEvent,
    GroundTruth,
    ServiceStats,
)
"""Every top-level message type; the wire ``type`` is the class name."""
