"""Foxglove views of vipose messages, written beside the vipose channels of a recording.

The vipose channels carry msgpack, which Foxglove cannot display. With these
views a recording opens in Foxglove with images, calibration and poses:

| vipose key | view topic | Foxglove schema |
|---|---|---|
| `<p>/<rig>/camera/image` (jpeg, png) | `/foxglove/<rig>/image` | foxglove.CompressedImage |
| `<p>/<rig>/camera/image` (rgb8, bgr8) | `/foxglove/<rig>/image` | foxglove.RawImage |
| `<p>/<rig>/camera/info` | `/foxglove/<rig>/calibration` | foxglove.CameraCalibration |
| `<p>/<rig>/objects/<obj>/pose` | `/foxglove/<rig>/<obj>/pose` | foxglove.PoseInFrame |
| `<p>/<rig>/objects/<obj>/gt` | `/foxglove/<rig>/<obj>/gt` | foxglove.PoseInFrame |

Message encoding ``json``, schema encoding ``jsonschema``; the schemas below are
written here after Foxglove's published field names (bytes fields are base64
strings, timestamps ``{sec, nsec}``). Poses are ``T_co`` in the camera optical
frame named by the message's ``frame_id``. There is no Foxglove IMU schema; IMU
batches have no view.

The views go through :meth:`RecordingWriter.register_foreign_channel`, so
:class:`~vipose.replay.recording.RecordingReader` users (and the replayer) see
them as non-vipose channels and skip them.
"""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np

from vipose.protocol import CameraImage, CameraInfo, GroundTruth, Message, ObjectPose, ParsedKey
from vipose.protocol.keys import KeyKind

from .recording import RecordingWriter

__all__ = ["SCHEMAS", "FoxgloveViews", "view_message", "view_topic"]

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_NUMBERS = {"type": "array", "items": {"type": "number"}}
_BASE64 = {"type": "string", "contentEncoding": "base64"}


def _schema(name: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": name, "type": "object", "properties": properties}


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": _schema("foxglove.CompressedImage", {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "data": _BASE64,
        "format": {"type": "string"},
    }),
    "foxglove.RawImage": _schema("foxglove.RawImage", {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
        "height": {"type": "integer"}, "encoding": {"type": "string"},
        "step": {"type": "integer"}, "data": _BASE64,
    }),
    "foxglove.CameraCalibration": _schema("foxglove.CameraCalibration", {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
        "height": {"type": "integer"}, "distortion_model": {"type": "string"},
        "D": _NUMBERS, "K": _NUMBERS, "R": _NUMBERS, "P": _NUMBERS,
    }),
    "foxglove.PoseInFrame": _schema("foxglove.PoseInFrame", {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
    }),
}
"""Foxglove schema name -> JSON Schema (as registered in the file)."""

# Foxglove names the pinhole-without-distortion model like ROS: plumb_bob with zeros.
_FOXGLOVE_MODEL = {"none": "plumb_bob", "plumb_bob": "plumb_bob",
                   "rational_polynomial": "rational_polynomial", "equidistant": "kannala_brandt"}


def view_topic(key: ParsedKey, msg: Message) -> tuple[str, str] | None:
    """(view topic, Foxglove schema name) for a message, or None if it has no view."""
    if key.kind is KeyKind.CAMERA_IMAGE and isinstance(msg, CameraImage):
        schema = "foxglove.CompressedImage" if msg.encoding in ("jpeg", "png") \
            else "foxglove.RawImage"
        return f"/foxglove/{key.rig}/image", schema
    if key.kind is KeyKind.CAMERA_INFO and isinstance(msg, CameraInfo):
        return f"/foxglove/{key.rig}/calibration", "foxglove.CameraCalibration"
    if key.kind is KeyKind.POSE and isinstance(msg, ObjectPose):
        return f"/foxglove/{key.rig}/{key.obj}/pose", "foxglove.PoseInFrame"
    if key.kind is KeyKind.GT and isinstance(msg, GroundTruth):
        return f"/foxglove/{key.rig}/{key.obj}/gt", "foxglove.PoseInFrame"
    return None


def _time(stamp_ns: int) -> dict[str, int]:
    return {"sec": int(stamp_ns) // 1_000_000_000, "nsec": int(stamp_ns) % 1_000_000_000}


def _image(msg: CameraImage) -> dict[str, Any]:
    data = base64.b64encode(msg.data).decode("ascii")
    if msg.encoding in ("jpeg", "png"):
        return {"timestamp": _time(msg.stamp_ns), "frame_id": msg.frame_id, "data": data,
                "format": msg.encoding}
    return {"timestamp": _time(msg.stamp_ns), "frame_id": msg.frame_id, "width": msg.width,
            "height": msg.height, "encoding": msg.encoding, "step": msg.width * 3, "data": data}


def _calibration(msg: CameraInfo) -> dict[str, Any]:
    K = np.asarray(msg.K, dtype=np.float64)
    P = np.hstack([K, np.zeros((3, 1))])  # monocular: P = [K | 0], R = identity
    return {"timestamp": _time(msg.stamp_ns), "frame_id": msg.frame_id, "width": msg.width,
            "height": msg.height, "distortion_model": _FOXGLOVE_MODEL[msg.distortion_model],
            "D": [float(v) for v in msg.D], "K": K.ravel().tolist(),
            "R": np.eye(3).ravel().tolist(), "P": P.ravel().tolist()}


def _pose(msg: ObjectPose | GroundTruth) -> dict[str, Any]:
    x, y, z = (float(v) for v in msg.position)
    qx, qy, qz, qw = (float(v) for v in msg.orientation)
    return {"timestamp": _time(msg.stamp_ns), "frame_id": msg.frame_id,
            "pose": {"position": {"x": x, "y": y, "z": z},
                     "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}}


def view_message(msg: Message) -> dict[str, Any]:
    """The Foxglove JSON object of a message that has a view (see :func:`view_topic`)."""
    if isinstance(msg, CameraImage):
        return _image(msg)
    if isinstance(msg, CameraInfo):
        return _calibration(msg)
    if isinstance(msg, (ObjectPose, GroundTruth)):
        return _pose(msg)
    raise TypeError(f"no Foxglove view for {type(msg).__name__}")


class FoxgloveViews:
    """Adds Foxglove views of vipose messages to a :class:`RecordingWriter`.

    Not thread-safe: call from the thread that writes the recording.
    """

    def __init__(self, writer: RecordingWriter) -> None:
        self._writer = writer
        self._channels: dict[str, int] = {}
        self.count = 0
        """Views written."""

    def _channel(self, topic: str, schema: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            data = json.dumps(SCHEMAS[schema]).encode()
            ch = self._writer.register_foreign_channel(
                topic, schema, "jsonschema", data, "json", {"vipose_view": "foxglove"})
            self._channels[topic] = ch
        return ch

    def add(self, key: ParsedKey, msg: Message, log_time_ns: int,
            publish_time_ns: int | None = None) -> bool:
        """Write the view of ``msg`` (received on ``key``); False if it has none.

        ``log_time_ns``: the view's MCAP log time, integer ns (the vipose message's).
        """
        target = view_topic(key, msg)
        if target is None:
            return False
        data = json.dumps(view_message(msg), separators=(",", ":")).encode()
        self._writer.write_foreign(self._channel(*target), log_time_ns, data, publish_time_ns)
        self.count += 1
        return True
