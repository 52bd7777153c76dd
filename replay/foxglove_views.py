"""Foxglove views of vipose messages, written beside the vipose channels of a recording.

The vipose channels carry msgpack, which Foxglove cannot display. With these
views a recording opens in Foxglove with images, calibration and poses, on the
same topics and with the same messages as the live view (``vipose-view``,
:mod:`vipose.clients.view`), so one Foxglove layout serves both:

| vipose key | view topic | Foxglove schema |
|---|---|---|
| `<p>/<rig>/camera/image` (jpeg, png) | `/<rig>/image` | foxglove.CompressedImage |
| `<p>/<rig>/camera/image` (rgb8, bgr8) | `/<rig>/image` | foxglove.RawImage |
| `<p>/<rig>/camera/info` | `/<rig>/calibration` | foxglove.CameraCalibration |
| `<p>/<rig>/objects/<obj>/pose` | `/<rig>/<obj>/pose` | foxglove.PoseInFrame |
| `<p>/<rig>/objects/<obj>/pose` | `/tf` | foxglove.FrameTransforms (camera -> `<rig>/<obj>`) |
| `<p>/<rig>/objects/<obj>/gt` | `/<rig>/<obj>/gt` | foxglove.PoseInFrame |

(The first image kind of a rig owns ``/<rig>/image``; the other goes on
``/<rig>/image/raw`` or ``/compressed``, as in the live view.) Messages and
schemas are foxglove-sdk's own (protobuf, ``foxglove.messages``): encoding
``protobuf``, the schema its FileDescriptorSet. Needs the ``view`` extra
(foxglove-sdk), imported only when views are written. Poses are ``T_co`` in
the camera optical frame named by the message's ``frame_id``. There is no
Foxglove IMU schema; IMU batches have no view.

The views go through :meth:`RecordingWriter.register_foreign_channel`, so
:class:`~vipose.replay.recording.RecordingReader` users (and the replayer) see
them as non-vipose channels and skip them.
"""

from __future__ import annotations

from typing import Any

from vipose.protocol import CameraImage, CameraInfo, GroundTruth, Message, ObjectPose, ParsedKey
from vipose.protocol.keys import KeyKind, parse_key

from .recording import RecordingWriter, message_log_time

__all__ = ["FoxgloveViews", "ViewingWriter", "view_messages"]


def _view_module() -> Any:
    try:
        from vipose.clients import view
    except ImportError as exc:
        raise RuntimeError(f"Foxglove views need foxglove-sdk: pip install 'vipose[view]' "
                           f"({exc})") from None
    return view


def view_messages(key: ParsedKey, msg: Message, first_image_kind: str | None = None
                  ) -> list[tuple[str, Any]]:
    """(view topic, foxglove message) pairs of a vipose message (none for IMU, stats, ...).

    ``first_image_kind``: the rig's first image kind (``compressed`` or ``raw``), which
    owns ``/<rig>/image``; None: this message's kind.
    """
    view = _view_module()
    if key.kind is KeyKind.CAMERA_IMAGE and isinstance(msg, CameraImage):
        kind = "compressed" if msg.encoding in ("jpeg", "png") else "raw"
        topic = view.image_topic(key.rig, kind, first_image_kind or kind)
        return [(topic, view.image_message(msg))]
    if key.kind is KeyKind.CAMERA_INFO and isinstance(msg, CameraInfo):
        return [(f"/{key.rig}/calibration", view.calibration_message(msg))]
    if key.kind is KeyKind.POSE and isinstance(msg, ObjectPose):
        from foxglove.messages import FrameTransforms

        return [(f"/{key.rig}/{key.obj}/pose", view.pose_in_frame(msg)),
                ("/tf", FrameTransforms(transforms=[view.transform_message(msg)]))]
    if key.kind is KeyKind.GT and isinstance(msg, GroundTruth):
        return [(f"/{key.rig}/{key.obj}/gt", view.pose_in_frame(msg))]
    return []


class FoxgloveViews:
    """Adds Foxglove views of vipose messages to a :class:`RecordingWriter`.

    Not thread-safe: call from the thread that writes the recording. Raises
    RuntimeError when foxglove-sdk is not installed.
    """

    def __init__(self, writer: RecordingWriter) -> None:
        _view_module()  # fail at once, not at the first message
        self._writer = writer
        self._channels: dict[str, int] = {}
        self._first_image: dict[str, str] = {}  # rig -> first image kind
        self.count = 0
        """View messages written."""

    def _channel(self, topic: str, message: Any) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            schema = type(message).get_schema()
            ch = self._writer.register_foreign_channel(
                topic, schema.name, schema.encoding, schema.data, "protobuf",
                {"vipose_view": "foxglove"})
            self._channels[topic] = ch
        return ch

    def add(self, key: ParsedKey, msg: Message, log_time_ns: int,
            publish_time_ns: int | None = None) -> bool:
        """Write the views of ``msg`` (received on ``key``); False if it has none.

        ``log_time_ns``: the views' MCAP log time, integer ns (the vipose message's).
        """
        if key.kind is KeyKind.CAMERA_IMAGE and isinstance(msg, CameraImage):
            kind = "compressed" if msg.encoding in ("jpeg", "png") else "raw"
            self._first_image.setdefault(str(key.rig), kind)
        views = view_messages(key, msg, self._first_image.get(str(key.rig)))
        for topic, message in views:
            self._writer.write_foreign(self._channel(topic, message), log_time_ns,
                                       message.encode(), publish_time_ns)
            self.count += 1
        return bool(views)


class ViewingWriter:
    """A :class:`RecordingWriter` stand-in whose :meth:`write` also writes the views
    (``vipose-synth --foxglove``); everything else goes to the writer."""

    def __init__(self, writer: RecordingWriter, prefix: str) -> None:
        self._writer = writer
        self._prefix = prefix
        self.views = FoxgloveViews(writer)

    def write(self, key: str, msg: Message, log_time_ns: int | None = None,
              publish_time_ns: int | None = None) -> None:
        """:meth:`RecordingWriter.write`, then the message's views at the same log time."""
        log_time = message_log_time(msg) if log_time_ns is None else log_time_ns
        self._writer.write(key, msg, log_time, publish_time_ns)
        self.views.add(parse_key(key, prefix=self._prefix), msg, log_time, publish_time_ns)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._writer, name)
