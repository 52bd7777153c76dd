"""Live view of a rig in the Foxglove app: frames, calibration, object poses and meshes.

:class:`LiveView` subscribes over Zenoh to one rig's camera images, camera info
and object poses (the tracking service's stream), and logs them to Foxglove
channels served by foxglove-sdk's WebSocket server (``foxglove.start_server``),
so that a person sees the tracked objects drawn over the live video (Image
panel with the calibration, or the 3D panel). Needs the ``view`` extra
(``foxglove-sdk``); the built-in object meshes also need trimesh and Pillow
(the ``service`` or ``synth`` extra).

Channels (``<rig>`` the rig id; schemas are Foxglove's protobuf ones):

- ``/<rig>/image``: ``foxglove.CompressedImage`` (jpeg, png: the bytes passed
  through) or ``foxglove.RawImage`` (rgb8, bgr8), from ``CameraImage``;
- ``/<rig>/calibration``: ``foxglove.CameraCalibration`` (K, D, R = I,
  P = [K | 0]), from ``CameraInfo``;
- ``/<rig>/<obj>/pose``: ``foxglove.PoseInFrame`` in the camera frame, from
  ``ObjectPose``;
- ``/tf``: ``foxglove.FrameTransforms``, camera frame -> ``<rig>/<obj>``, from
  ``ObjectPose``;
- ``/<rig>/scene``: ``foxglove.SceneUpdate``, one entity per object (its mesh as
  a ModelPrimitive, or a cube), frame-locked to ``<rig>/<obj>``.

Frames: the camera frame is the messages' ``frame_id`` (OpenCV optical frame:
x right, y down, z forward); each object gets the frame ``<rig>/<obj>``, whose
transform from the camera frame is the pose ``T_co`` (object -> camera,
``x_cam = R x_obj + t``; translation in metres, quaternion [x, y, z, w]).
Message timestamps are the sensor stamps (``stamp_ns``, integer nanoseconds);
the log time is the receive time (the SDK's default), because a rig's sensor
clock need not be the epoch.

The image channel takes the schema of the first frame: a rig that later
switches between compressed and raw frames gets the other kind on
``/<rig>/image/raw`` or ``/<rig>/image/compressed`` (the SDK refuses two
channels with the same topic in one context).

Meshes: the protocol has no mesh query, so each object's mesh comes from, in
this order: ``meshes`` (``--mesh OBJ=FILE``), ``catalogue`` (``--catalogue
OBJ=NAME``, a built-in object), or the built-in object named like the object id
(``cracker_box``, ...); without one, a cube of ``cube_size`` metres is drawn at
the object's pose. The scene is logged when an object first appears, when its
status changes (a model not ``tracking`` is tinted red, a cube is coloured by
status) and whenever a client subscribes, but not with every pose: a GLB of
several hundred kB per pose would swamp the connection, and the entities follow
``/tf`` by themselves (``frame_locked``).

Threads: Zenoh callbacks only copy the payload into a bounded queue (the oldest
entry is dropped and counted when it is full), never decode, convert meshes or
call the SDK: ``Channel.log`` itself does not block on the WebSocket sink (the
SDK drops a slow client's oldest data message beyond ``message_backlog_size``),
but building a scene can take a mesh conversion, and a future MCAP sink in the
same context would write to disk. One worker thread decodes (with
:func:`vipose.protocol.codec.decode`; a bad payload is counted and skipped) and
logs. It also re-logs the latest calibration every ``calibration_period``
seconds, because the rig publishes its camera info rarely and a client that
connects later needs it to project the scene onto the image.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import foxglove
import zenoh
from foxglove.channels import (
    CameraCalibrationChannel,
    CompressedImageChannel,
    FrameTransformsChannel,
    PoseInFrameChannel,
    RawImageChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    CameraCalibration,
    Color,
    CompressedImage,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    ModelPrimitive,
    Pose,
    PoseInFrame,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from foxglove.websocket import ChannelView, Client, ServerListener

from vipose.protocol import CameraImage, CameraInfo, ObjectPose, ProtocolError, codec
from vipose.protocol.keys import (
    KeyKind,
    camera_image_key,
    camera_info_key,
    validate_id,
    wildcard,
)

from ._zenoh import SessionOrOptions, open_session

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "MEDIA_TYPES",
    "LiveView",
    "Mesh",
    "ViewStats",
    "builtin_mesh",
    "builtin_mesh_names",
    "calibration_message",
    "image_message",
    "image_topic",
    "load_mesh_file",
    "object_frame",
    "pose_in_frame",
    "pose_message",
    "topics",
    "transform_message",
]

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"  # loopback: the view shows camera frames, so no LAN exposure by default
DEFAULT_PORT = 8765  # the Foxglove app's default connection string (ws://localhost:8765)

#: Mesh file suffix -> media type the Foxglove 3D panel loads from embedded data.
MEDIA_TYPES: dict[str, str] = {
    ".glb": "model/gltf-binary",
    ".stl": "model/stl",
    ".obj": "model/obj",
    ".dae": "model/vnd.collada+xml",
}

# Protocol distortion model -> Foxglove's CameraCalibration names.
_DISTORTION = {
    "plumb_bob": "plumb_bob",
    "rational_polynomial": "rational_polynomial",
    "equidistant": "kannala_brandt",  # Foxglove's name for the fisheye (equidistant) model
}

# Cube colours (RGBA, 0..1) by pose status; a model not tracking gets _LOST_TINT.
_STATUS_COLOURS = {
    "tracking": (0.1, 0.8, 0.2, 0.6),
    "lost": (0.9, 0.2, 0.1, 0.6),
    "uninitialised": (0.6, 0.6, 0.6, 0.4),
}
_LOST_TINT = (0.9, 0.2, 0.1, 0.7)

_IMAGE, _INFO, _POSE = "image", "info", "pose"


@dataclasses.dataclass(frozen=True)
class Mesh:
    """An object's mesh as the 3D panel takes it.

    Attributes:
        data: the file bytes (GLB, STL, OBJ or DAE).
        media_type: its media type (:data:`MEDIA_TYPES`).
        scale: mesh units -> metres (0.001 for a mesh in millimetres).
        source: where it came from (a path or ``builtin:<name>``), for the summary.
    """

    data: bytes
    media_type: str
    scale: float = 1.0
    source: str = ""


def load_mesh_file(path: str | Path, scale: float = 1.0) -> Mesh:
    """A mesh file as a :class:`Mesh`.

    GLB, STL, OBJ and DAE pass through as they are; any other format trimesh
    reads (ply, off, gltf, ...) is converted to GLB when trimesh is installed.
    Raises OSError if the file cannot be read, ValueError for a format that
    cannot be shown (or a scale that is not > 0).
    """
    path = Path(path)
    if not scale > 0:
        raise ValueError(f"mesh scale must be > 0, got {scale}")
    data = path.read_bytes()
    media = MEDIA_TYPES.get(path.suffix.lower())
    if media is not None:
        return Mesh(data, media, scale, str(path))
    try:
        import trimesh  # optional (service extra): only for formats the panel cannot load
    except ImportError:
        raise ValueError(f"{path}: the 3D panel loads {', '.join(MEDIA_TYPES)} meshes; "
                         "converting other formats needs trimesh (pip install trimesh)") from None
    try:
        loaded = trimesh.load(str(path), force="scene")
        glb = loaded.export(file_type="glb")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: cannot convert to GLB: {exc}") from exc
    return Mesh(bytes(glb), MEDIA_TYPES[".glb"], scale, str(path))


def builtin_mesh_names() -> tuple[str, ...] | None:
    """Names of the built-in objects, or None without the catalogue's packages."""
    try:
        from vipose.objects.builtin import BUILTIN_OBJECTS
    except ImportError:
        return None
    return tuple(BUILTIN_OBJECTS)


def builtin_mesh(name: str) -> Mesh | None:
    """The built-in object ``name`` as GLB, or None (unknown name, or no catalogue).

    The catalogue (vipose.objects) needs trimesh and Pillow (the service or synth
    extra), so it is imported here, on demand, and only if installed.
    """
    try:
        from vipose.objects.builtin import BUILTIN_OBJECTS, builtin_glb
    except ImportError:
        return None
    if name not in BUILTIN_OBJECTS:
        return None
    return Mesh(builtin_glb(name), MEDIA_TYPES[".glb"], 1.0, f"builtin:{name}")


def object_frame(rig: str, obj: str) -> str:
    """Foxglove frame id of an object: ``<rig>/<obj>`` (child of the camera frame)."""
    return f"{rig}/{obj}"


def topics(rig: str, objects: tuple[str, ...] = ()) -> dict[str, str]:
    """Foxglove topic -> schema name that a view of ``rig`` logs (compressed frames)."""
    out = {
        f"/{rig}/image": "foxglove.CompressedImage",
        f"/{rig}/calibration": "foxglove.CameraCalibration",
        "/tf": "foxglove.FrameTransforms",
        f"/{rig}/scene": "foxglove.SceneUpdate",
    }
    out.update({f"/{rig}/{o}/pose": "foxglove.PoseInFrame" for o in objects})
    return out


def image_topic(rig: str, kind: str, first_kind: str) -> str:
    """Topic of a rig's ``kind`` (compressed, raw) frames: the first kind seen owns
    ``/<rig>/image``, the other goes on ``/<rig>/image/<kind>`` (one schema a topic)."""
    return f"/{rig}/image" if kind == first_kind else f"/{rig}/image/{kind}"


def _stamp(stamp_ns: int) -> Timestamp:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Timestamp(sec, nsec)


def _colour(rgba: tuple[float, float, float, float]) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def _identity_pose() -> Pose:
    return Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def calibration_message(info: CameraInfo) -> CameraCalibration:
    """Foxglove CameraCalibration of a CameraInfo: K (3x3 row-major, pixels), D,
    R = identity (a monocular camera), P = [K | 0] (3x4)."""
    K = [float(v) for v in info.K.reshape(-1)]
    P = [K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0]
    if info.distortion_model == "none":
        # Foxglove has no "none": zero plumb_bob coefficients mean the same.
        model, D = "plumb_bob", [0.0] * 5
    else:
        model, D = _DISTORTION[info.distortion_model], [float(v) for v in info.D]
    return CameraCalibration(timestamp=_stamp(info.stamp_ns), frame_id=info.frame_id,
                             width=info.width, height=info.height, distortion_model=model,
                             D=D, K=K, R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], P=P)


def pose_message(pose: ObjectPose) -> Pose:
    """Foxglove Pose of an ObjectPose (T_co: metres, quaternion [x, y, z, w])."""
    p, q = pose.position, pose.orientation
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                       w=float(q[3])))


def pose_in_frame(pose: ObjectPose | Any) -> PoseInFrame:
    """Foxglove PoseInFrame of an ObjectPose (or GroundTruth): ``T_co`` in its camera frame."""
    return PoseInFrame(timestamp=_stamp(pose.stamp_ns), frame_id=pose.frame_id,
                       pose=pose_message(pose))


def image_message(img: CameraImage) -> CompressedImage | RawImage:
    """Foxglove CompressedImage (jpeg, png: the bytes as they are) or RawImage (rgb8,
    bgr8) of a CameraImage."""
    stamp = _stamp(img.stamp_ns)
    if img.encoding in ("jpeg", "png"):
        return CompressedImage(timestamp=stamp, frame_id=img.frame_id, data=img.data,
                               format=img.encoding)
    return RawImage(timestamp=stamp, frame_id=img.frame_id, width=img.width,
                    height=img.height, encoding=img.encoding, step=img.width * 3, data=img.data)


def transform_message(pose: ObjectPose) -> FrameTransform:
    """The camera frame -> ``<rig>/<obj>`` transform of a pose (the child's pose in the
    parent is exactly T_co)."""
    p, q = pose.position, pose.orientation
    return FrameTransform(timestamp=_stamp(pose.stamp_ns), parent_frame_id=pose.frame_id,
                          child_frame_id=object_frame(pose.rig, pose.object),
                          translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                          rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                              w=float(q[3])))


@dataclasses.dataclass
class ViewStats:
    """Counters of a :class:`LiveView` (all since it started).

    Attributes:
        received: Zenoh samples received, per kind (image, info, pose).
        logged: Foxglove messages logged, per topic kind (image, raw_image,
            calibration, pose, tf, scene).
        bad_payloads: samples that did not decode (or were of another rig); skipped.
        dropped: samples dropped because the worker queue was full (oldest first).
        subscriptions: Foxglove client subscriptions seen.
        objects: object id -> {"mesh": source or "cube", "poses": n, "status": last}.
    """

    received: dict[str, int] = dataclasses.field(
        default_factory=lambda: {_IMAGE: 0, _INFO: 0, _POSE: 0})
    logged: dict[str, int] = dataclasses.field(
        default_factory=lambda: {"image": 0, "raw_image": 0, "calibration": 0, "pose": 0,
                                 "tf": 0, "scene": 0})
    bad_payloads: int = 0
    dropped: int = 0
    subscriptions: int = 0
    objects: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON data (copies)."""
        return {"received": dict(self.received), "logged": dict(self.logged),
                "bad_payloads": self.bad_payloads, "dropped": self.dropped,
                "subscriptions": self.subscriptions,
                "objects": {k: dict(v) for k, v in self.objects.items()}}


class _Listener(ServerListener):
    """Foxglove server callbacks (on the SDK's own thread): only set a flag."""

    def __init__(self, view: LiveView) -> None:
        self._view = view

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self._view._on_subscribe()


@dataclasses.dataclass
class _ObjectState:
    channel: PoseInFrameChannel
    mesh: Mesh | None
    status: str = ""
    poses: int = 0


class LiveView:
    """Bridge one rig's Zenoh streams to a Foxglove WebSocket server (see the module doc).

    Usage::

        with LiveView("drone1", args, meshes={"mug": load_mesh_file("mug.glb")}) as view:
            print(view.url)           # ws://127.0.0.1:8765
            time.sleep(60)
        print(view.stats.as_dict())

    Args:
        rig: rig id.
        session_or_options: a ``zenoh.Session`` (borrowed) or the Zenoh options
            (argparse namespace, mapping, ZenohOptions: a session is opened and owned).
        prefix: key prefix (None: the options', else ``vipose``).
        host: address the WebSocket server binds to (default loopback).
        port: its TCP port (0 picks a free one; :attr:`port` tells which).
        meshes: object id -> :class:`Mesh` given explicitly.
        catalogue: object id -> built-in object name.
        builtin: also use the built-in object named like an object id.
        cube_size: side of the cube drawn for an object without a mesh, metres.
        queue_size: bound of the callback -> worker queue, samples.
        calibration_period: seconds between re-logs of the latest calibration
            (0: only when a CameraInfo arrives or a client subscribes).
        server_name: name the server gives the app (default ``vipose-view <rig>``).

    Raises ProtocolError (bad ids or options), zenoh.ZError (no session),
    RuntimeError (the server cannot bind, e.g. the port is in use).
    """

    def __init__(
        self,
        rig: str,
        session_or_options: SessionOrOptions,
        *,
        prefix: str | None = None,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        meshes: Mapping[str, Mesh] | None = None,
        catalogue: Mapping[str, str] | None = None,
        builtin: bool = True,
        cube_size: float = 0.1,
        queue_size: int = 256,
        calibration_period: float = 1.0,
        server_name: str | None = None,
    ) -> None:
        self.rig = validate_id(rig, "rig")
        for obj in (meshes or {}):
            validate_id(obj, "object")
        for obj in (catalogue or {}):
            validate_id(obj, "object")
        if not cube_size > 0:
            raise ValueError(f"cube_size must be > 0 m, got {cube_size}")
        self.meshes = dict(meshes or {})
        self.catalogue = dict(catalogue or {})
        self.host = host
        self.builtin = builtin
        self.cube_size = float(cube_size)
        self.calibration_period = float(calibration_period)
        self.stats = ViewStats()
        self._lock = threading.Lock()  # stats written by callbacks and the worker
        self._queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=max(1, queue_size))
        self._stop = threading.Event()
        self._resend = threading.Event()
        self._objects: dict[str, _ObjectState] = {}
        self._info: CameraInfo | None = None
        self._image_channels: dict[str, Any] = {}  # "compressed" / "raw" -> channel
        self._subs: list[Any] = []
        self._closed = False

        self._ctx = foxglove.Context()  # own context: several views (tests) never share channels
        self._server = foxglove.start_server(
            name=server_name or f"vipose-view {self.rig}", host=host, port=port,
            context=self._ctx, server_listener=_Listener(self))
        self._calibration = CameraCalibrationChannel(f"/{self.rig}/calibration",
                                                     context=self._ctx)
        self._tf = FrameTransformsChannel("/tf", context=self._ctx)
        self._scene = SceneUpdateChannel(f"/{self.rig}/scene", context=self._ctx)
        try:
            self.session, self._owned, self.prefix = open_session(session_or_options, prefix)
        except BaseException:
            self._server.stop()
            raise
        self._worker = threading.Thread(target=self._run, name=f"vipose-view-{self.rig}",
                                        daemon=True)
        self._worker.start()
        info_key = camera_info_key(self.rig, prefix=self.prefix)
        self._subs = [
            self.session.declare_subscriber(camera_image_key(self.rig, prefix=self.prefix),
                                            self._callback(_IMAGE)),
            self.session.declare_subscriber(info_key, self._callback(_INFO)),
            self.session.declare_subscriber(
                wildcard(KeyKind.POSE, rig=self.rig, prefix=self.prefix), self._callback(_POSE)),
        ]
        # The rig answers its camera info on a queryable: ask once, so the
        # calibration is there before the next periodic re-publication.
        self.session.get(info_key, self._on_info_reply)

    # ------------------------------------------------------------------ public

    @property
    def port(self) -> int:
        """TCP port the WebSocket server listens on."""
        return self._server.port

    @property
    def url(self) -> str:
        """``ws://host:port`` of the server, for the app's "Open connection" dialog."""
        return f"ws://{self.host}:{self.port}"

    def app_url(self) -> str | None:
        """A Foxglove web app link that opens this server (None once stopped)."""
        return self._server.app_url()

    def snapshot(self) -> dict[str, Any]:
        """The counters as plain JSON data, taken under the lock."""
        with self._lock:
            return self.stats.as_dict()

    def close(self) -> None:
        """Stop receiving, let the worker finish, stop the server; idempotent."""
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:  # the session may already be closed by its owner
                pass
        self._stop.set()
        self._worker.join(timeout=5.0)
        if self._owned:
            self.session.close()
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --------------------------------------------------------------- callbacks

    def _callback(self, kind: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            self._enqueue(kind, sample.payload.to_bytes())

        return on_sample

    def _on_info_reply(self, reply: zenoh.Reply) -> None:
        ok = reply.ok
        if ok is not None:
            self._enqueue(_INFO, ok.payload.to_bytes())

    def _enqueue(self, kind: str, payload: bytes) -> None:
        # Runs on Zenoh's threads: never block. A full queue drops its oldest entry.
        with self._lock:
            self.stats.received[kind] += 1
        while True:
            try:
                self._queue.put_nowait((kind, payload))
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    continue
                with self._lock:
                    self.stats.dropped += 1

    def _on_subscribe(self) -> None:
        with self._lock:
            self.stats.subscriptions += 1
        self._resend.set()

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        next_calibration = time.monotonic() + self.calibration_period
        while not self._stop.is_set():
            try:
                kind, payload = self._queue.get(timeout=0.05)
            except queue.Empty:
                kind, payload = "", b""
            try:
                if kind:
                    self._handle(kind, payload)
                if self._resend.is_set():
                    # A new subscriber: give it the state that is not re-sent by itself.
                    self._resend.clear()
                    self._log_calibration()
                    self._log_scene(list(self._objects))
                now = time.monotonic()
                if self.calibration_period > 0 and now >= next_calibration:
                    next_calibration = now + self.calibration_period
                    self._log_calibration()
            except Exception:  # a bug in one message must not end the view
                log.exception("vipose-view: failed to log a %s message", kind or "periodic")

    def _handle(self, kind: str, payload: bytes) -> None:
        want = {_IMAGE: CameraImage, _INFO: CameraInfo, _POSE: ObjectPose}[kind]
        try:
            msg = codec.decode(payload, want)
        except ProtocolError as exc:
            self._bad(f"bad {kind} payload: {exc}")
            return
        if isinstance(msg, CameraImage):
            self._log_image(msg)
        elif isinstance(msg, CameraInfo):
            self._info = msg
            self._log_calibration()
        elif isinstance(msg, ObjectPose):
            if msg.rig != self.rig:
                self._bad(f"pose of rig {msg.rig!r} on rig {self.rig!r}'s key")
                return
            self._log_pose(msg)

    def _bad(self, why: str) -> None:
        with self._lock:
            self.stats.bad_payloads += 1
            n = self.stats.bad_payloads
        # Log the first few and then every 100th: a misbehaving publisher must not flood.
        if n <= 5 or n % 100 == 0:
            log.warning("vipose-view: %s (%d bad so far)", why, n)

    def _count(self, what: str) -> None:
        with self._lock:
            self.stats.logged[what] += 1

    def _image_channel(self, compressed: bool) -> Any:
        kind = "compressed" if compressed else "raw"
        ch = self._image_channels.get(kind)
        if ch is None:
            first = next(iter(self._image_channels), kind)
            cls = CompressedImageChannel if compressed else RawImageChannel
            ch = self._image_channels[kind] = cls(image_topic(self.rig, kind, first),
                                                  context=self._ctx)
        return ch

    def _log_image(self, img: CameraImage) -> None:
        compressed = img.encoding in ("jpeg", "png")
        self._image_channel(compressed).log(image_message(img))
        self._count("image" if compressed else "raw_image")

    def _log_calibration(self) -> None:
        if self._info is not None:
            self._calibration.log(calibration_message(self._info))
            self._count("calibration")

    def _mesh_for(self, obj: str) -> Mesh | None:
        if obj in self.meshes:
            return self.meshes[obj]
        name = self.catalogue.get(obj) or (obj if self.builtin else None)
        if name is None:
            return None
        try:
            return builtin_mesh(name)
        except Exception as exc:  # a broken optional extra must not end the view
            log.warning("vipose-view: built-in mesh %r failed (%s); drawing a cube", name, exc)
            return None

    def _log_pose(self, pose: ObjectPose) -> None:
        obj = pose.object
        state = self._objects.get(obj)
        if state is None:
            state = _ObjectState(
                channel=PoseInFrameChannel(f"/{self.rig}/{obj}/pose", context=self._ctx),
                mesh=self._mesh_for(obj))
            self._objects[obj] = state
        state.poses += 1
        state.channel.log(pose_in_frame(pose))
        self._count("pose")
        self._tf.log(FrameTransforms(transforms=[transform_message(pose)]))
        self._count("tf")
        changed = state.status != pose.status
        state.status = pose.status
        with self._lock:
            self.stats.objects[obj] = {"mesh": state.mesh.source if state.mesh else "cube",
                                       "poses": state.poses, "status": pose.status}
        if changed:
            self._log_scene([obj])

    def _entity(self, obj: str) -> SceneEntity:
        state = self._objects[obj]
        common = {"frame_id": object_frame(self.rig, obj), "id": obj, "frame_locked": True}
        if state.mesh is None:
            s = self.cube_size
            rgba = _STATUS_COLOURS.get(state.status, _STATUS_COLOURS["uninitialised"])
            cube = CubePrimitive(pose=_identity_pose(), size=Vector3(x=s, y=s, z=s),
                                 color=_colour(rgba))
            return SceneEntity(cubes=[cube], **common)
        m = state.mesh
        tint = state.status != "tracking"
        model = ModelPrimitive(pose=_identity_pose(), scale=Vector3(x=m.scale, y=m.scale,
                                                                     z=m.scale),
                               color=_colour(_LOST_TINT), override_color=tint,
                               media_type=m.media_type, data=m.data)
        return SceneEntity(models=[model], **common)

    def _log_scene(self, objects: list[str]) -> None:
        if objects:
            self._scene.log(SceneUpdate(entities=[self._entity(o) for o in objects]))
            self._count("scene")
