"""Publish a recording into Zenoh with its recorded timing (library API, no argparse).

Two kinds of file are replayed:

- vipose recordings (:mod:`vipose.replay.recording`): the bytes of each message are
  published unchanged on its channel's key, so a replay is byte for byte what
  was recorded (unless stamps are shifted by ``loop`` or a rig is renamed, which
  needs a re-encode).
- ROS 2 bags, MCAP files (profile ``ros2`` or ``ros2msg`` schemas) or bag
  directories with SQLite (``.db3``) or MCAP storage: sensor_msgs Image,
  CompressedImage, Imu and CameraInfo topics are converted to vipose messages
  (see :class:`Ros2Source`).

Timing: message *i* is published at ``t0 + (time_i - time_0) / speed`` on the
monotonic clock (``time.perf_counter``), where ``time_i`` is the MCAP log time
(for vipose recordings the sensor stamp; for ROS 2 bags when the bag got it) and
``t0`` the moment the replay starts. ``speed`` 0 or ``inf`` publishes as fast as
possible. The publish-time error (actual - intended, seconds) of every message is
kept for the jitter report. A replay that falls behind (slow network, BLOCK
congestion) publishes late rather than skipping, and the error shows it.

Looping: each pass restarts at the ``start`` offset and shifts every stamp (and
the schedule) forward by ``span + period`` per completed pass, where ``span`` is
the replayed time range (last - first message time of the pass) and ``period``
one camera frame period (median spacing of one rig's camera frames; the mean
spacing of all messages if there are none). Stamps therefore keep increasing
across loops: the first message of a pass comes one frame period after the last
one of the previous pass, as a consumer that drops out-of-order data expects.

QoS per key kind (:data:`QOS`): camera images are real-time and may be dropped
when the link is congested (``CongestionControl.DROP``: a stale frame is worth
less than a fresh one); IMU batches, camera info and ground truth use
``BLOCK`` + reliable, so they are never lost silently (the replay slows down
instead). IMU has the highest priority (the tracker needs every sample before
the frame it belongs to), images the default one, ground truth the lowest
(evaluation only). A publisher cannot see what a DROP discarded: count losses at
the subscriber (``vipose-record`` or ``vipose-bench-replay``).

``init_from_gt``: before the first camera frame of each rig is published, every
object with a ground-truth pose at or before that frame gets an ``InitRequest``
query (mesh from the attachment ``objects/<obj>.glb``, pose from the GT, stamp of
the frame), so a running service starts tracking exactly where the recording
begins. The time the queries take is added to the schedule (the replay pauses).
"""

from __future__ import annotations

import array
import dataclasses
import itertools
import logging
import math
import statistics
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zenoh
from mcap.reader import make_reader

from vipose.clients.attitude import GravityAttitude
from vipose.clients.ros2 import (
    camera_info_from_ros,
    image_from_ros,
    imu_batch_from_ros,
    stamp_ns_from_ros,
    tf_edges_from_ros,
    transform_between,
)
from vipose.protocol import (
    CameraInfo,
    ErrorReply,
    GroundTruth,
    InitRequest,
    Message,
    ProtocolError,
    Reply,
    codec,
)
from vipose.protocol.keys import (
    DEFAULT_PREFIX,
    KeyKind,
    build_key,
    camera_image_key,
    camera_info_key,
    imu_key,
    init_key,
    parse_key,
    token_attachment,
    validate_id,
)

from .recording import RecordingError, RecordingReader

__all__ = [
    "QOS",
    "ROS2_KINDS",
    "InitResult",
    "KeyQos",
    "PublishRecord",
    "ReplaySource",
    "ReplaySummary",
    "Replayer",
    "Ros2Source",
    "Rosbag2Source",
    "SourceMessage",
    "RecordingSource",
    "is_ros2_file",
    "is_rosbag2",
    "key_filter",
    "open_source",
    "parse_assignments",
]

log = logging.getLogger(__name__)

_NS = 1_000_000_000
_SPIN_S = 0.0003  # last stretch of each wait is spun: Event.wait overshoots ~0.1 ms


# --------------------------------------------------------------------------- QoS


@dataclass(frozen=True)
class KeyQos:
    """Zenoh QoS of one key kind (see the module docstring for the reasons)."""

    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool
    reliable: bool = True

    def publisher_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``Session.declare_publisher``."""
        return {
            "congestion_control": self.congestion_control,
            "priority": self.priority,
            "express": self.express,
            "reliability": zenoh.Reliability.RELIABLE
            if self.reliable
            else zenoh.Reliability.BEST_EFFORT,
        }


_CC = zenoh.CongestionControl
_PRIO = zenoh.Priority
QOS: dict[KeyKind, KeyQos] = {
    # express: no batching delay for the small, latency-critical IMU batches.
    KeyKind.IMU: KeyQos(_CC.BLOCK, _PRIO.DATA_HIGH, express=True),
    KeyKind.CAMERA_INFO: KeyQos(_CC.BLOCK, _PRIO.DATA_HIGH, express=False),
    KeyKind.CAMERA_IMAGE: KeyQos(_CC.DROP, _PRIO.DATA, express=False),
    KeyKind.GT: KeyQos(_CC.BLOCK, _PRIO.DATA_LOW, express=False),
}
"""QoS per key kind; kinds not listed (poses, events from a recorded service) get
:data:`_DEFAULT_QOS` (BLOCK, default priority)."""
_DEFAULT_QOS = KeyQos(_CC.BLOCK, _PRIO.DATA, express=False)


# ----------------------------------------------------------------------- sources


@dataclass(frozen=True)
class SourceMessage:
    """One message to publish, as a source yields it.

    Attributes:
        key: vipose key in the recording's own rig naming.
        kind: what the key is for.
        type_name: vipose message type name (``CameraImage``...).
        time_ns: pacing time, integer ns (MCAP log time).
        data: encoded vipose payload.
        msg: the decoded message when the source already has it (ROS 2), else None.
    """

    key: str
    kind: KeyKind
    type_name: str
    time_ns: int
    data: bytes
    msg: Message | None = None

    def decoded(self) -> Message:
        """The message (decoded from ``data`` unless already at hand)."""
        if self.msg is not None:
            return self.msg
        return codec.decode(self.data, codec.message_type(self.type_name))


class ReplaySource(Protocol):
    """What the :class:`Replayer` reads from: a vipose recording or a ROS 2 bag."""

    path: Path
    profile: str
    skipped: dict[str, int]

    def keys(self) -> dict[str, str]:
        """Key -> vipose type name of every key the source yields."""

    def messages(self, start_ns: int | None = None,
                 keys: Iterable[str] | None = None) -> Iterator[SourceMessage]:
        """Messages with ``time_ns >= start_ns`` (of ``keys``, default all) in time order."""

    def time_range(self) -> tuple[int, int]:
        """(first, last) message time, integer ns."""

    def attachments(self) -> dict[str, bytes]:
        """Attachments by name (meshes: ``objects/<obj>.glb``)."""

    def message_count(self) -> int | None:
        """Number of messages one pass yields, if known."""

    def close(self) -> None:
        """Release the file."""


def _count_skip(skipped: dict[str, int], reason: str, where: str) -> None:
    """Count a skipped message; log the first occurrence of each reason."""
    if reason not in skipped:
        log.warning("skipping %s: %s (further ones counted in the summary)", where, reason)
    skipped[reason] = skipped.get(reason, 0) + 1


class RecordingSource:
    """A vipose recording (:class:`RecordingReader`) as a replay source.

    Channels that are not vipose keys (e.g. Foxglove views, which have no
    ``vipose_type``) are skipped.
    """

    profile = "vipose"

    def __init__(self, path: str | Path, prefix: str = DEFAULT_PREFIX) -> None:
        self.path = Path(path)
        self.prefix = prefix
        self.skipped: dict[str, int] = {}
        self._reader = RecordingReader(self.path, prefix=prefix)
        self._keys: dict[str, tuple[KeyKind, str]] = {}
        for key, type_name in self._reader.keys.items():
            kind = _vipose_kind(key, type_name, prefix)
            if kind is not None:
                self._keys[key] = (kind, type_name)
        if not self._keys:
            self._reader.close()
            raise RecordingError(f"{self.path}: no vipose channels under {prefix!r} to replay")
        self._attachments: dict[str, bytes] | None = None

    def keys(self) -> dict[str, str]:
        """Key -> vipose type name (vipose channels only)."""
        return {k: t for k, (_kind, t) in self._keys.items()}

    def messages(self, start_ns: int | None = None,
                 keys: Iterable[str] | None = None) -> Iterator[SourceMessage]:
        """Messages in log-time order from ``start_ns`` (bytes as recorded)."""
        wanted = list(self._keys) if keys is None else [k for k in keys if k in self._keys]
        for m in self._reader.messages(keys=wanted):
            if start_ns is not None and m.log_time_ns < start_ns:
                continue  # filtered here: the reader's start_time is deprecated in mcap 1.6
            kind, type_name = self._keys[m.key]
            yield SourceMessage(m.key, kind, type_name, m.log_time_ns, m.data)

    def time_range(self) -> tuple[int, int]:
        """(first, last) log time, integer ns."""
        return self._reader.time_range()

    def attachments(self) -> dict[str, bytes]:
        """Attachments by name, read once."""
        if self._attachments is None:
            self._attachments = self._reader.attachments()
        return self._attachments

    def message_count(self) -> int | None:
        """Messages on vipose channels, from the MCAP statistics."""
        stats = self._reader.summary.statistics
        if stats is None:
            return None
        ids = {cid for cid, ch in self._reader.summary.channels.items() if ch.topic in self._keys}
        return sum(n for cid, n in stats.channel_message_counts.items() if cid in ids)

    def close(self) -> None:
        """Close the file."""
        self._reader.close()


def _vipose_kind(key: str, type_name: str, prefix: str) -> KeyKind | None:
    if not type_name:
        return None
    try:
        codec.message_type(type_name)
        return parse_key(key, prefix=prefix).kind
    except ProtocolError:
        log.warning("not replaying channel %r (type %r): not a vipose key", key, type_name)
        return None


# ----------------------------------------------------------------- ROS 2 bags

ROS2_KINDS = ("image", "imu", "info")
"""Topic kinds of a ROS 2 topic map (``--topic-map TOPIC=KIND``)."""

_KIND_ALIASES = {"image": "image", "camera_image": "image", "imu": "imu", "info": "info",
                 "camera_info": "info"}
_ROS_TYPES = {
    "sensor_msgs/msg/Image": "image",
    "sensor_msgs/msg/CompressedImage": "image",
    "sensor_msgs/msg/Imu": "imu",
    "sensor_msgs/msg/CameraInfo": "info",
}


def is_ros2_file(path: str | Path) -> bool:
    """True for a ROS 2 bag: MCAP profile ``ros2`` or any ``ros2msg`` schema.

    Raises :class:`RecordingError` for a missing file or one that is not MCAP.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            header = reader.get_header()
            summary = reader.get_summary()
    except Exception as e:  # the mcap library raises many types for a bad file
        raise RecordingError(f"{path}: not a readable MCAP file ({e})") from e
    if header.profile == "ros2":
        return True
    schemas = summary.schemas.values() if summary is not None else ()
    return any(s.encoding == "ros2msg" for s in schemas)


class Ros2Source:
    """A ROS 2 MCAP bag as a replay source, converted to vipose messages of one rig.

    Topics are mapped to kinds ``image`` (sensor_msgs/msg/Image or
    CompressedImage), ``imu`` (sensor_msgs/msg/Imu) and ``info``
    (sensor_msgs/msg/CameraInfo) by ``topic_map``; a kind not in the map is taken
    from the only topic of a matching type, if there is exactly one (several
    candidates raise :class:`RecordingError` naming them).

    Conversions: :mod:`vipose.clients.ros2` (the same as for live bridged topics),
    stamps from ``header.stamp`` (the MCAP log time if it is 0); what does not
    convert is skipped and counted. ``imu_batch`` consecutive Imu samples make
    one ``ImuBatch``, and pending samples are flushed before each image so that
    a frame never arrives before the IMU samples that precede it. Imu messages
    without an orientation (``orientation_covariance[0] == -1``) get a
    gravity-aligned one (:class:`~vipose.clients.attitude.GravityAttitude`).

    ``camera_info`` (a calibration file's) replaces the bag's CameraInfo messages,
    or is sent first for a bag without any; else ``T_cam_imu`` comes from the
    bag's ``/tf_static`` (the CameraInfo frame <- the Imu frame) when present.
    """

    profile = "ros2"

    def __init__(
        self,
        path: str | Path,
        *,
        rig: str = "rig0",
        topic_map: Mapping[str, str] | None = None,
        prefix: str = DEFAULT_PREFIX,
        image_encoding: str = "jpeg",
        jpeg_quality: int = 90,
        imu_batch: int = 4,
        camera_info: CameraInfo | None = None,
    ) -> None:
        from mcap_ros2.decoder import DecoderFactory  # only ROS 2 replays need it

        self._setup(path, rig=rig, prefix=prefix, image_encoding=image_encoding,
                    jpeg_quality=jpeg_quality, imu_batch=imu_batch, camera_info=camera_info)
        self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        try:
            self._reader = make_reader(self._fh, decoder_factories=[DecoderFactory()])
            summary = self._reader.get_summary()
        except Exception as e:
            self._fh.close()
            raise RecordingError(f"{self.path}: not a readable MCAP file ({e})") from e
        if summary is None:
            self._fh.close()
            raise RecordingError(f"{self.path}: MCAP file has no summary (truncated?)")
        self._summary = summary
        try:
            self.topic_kinds = self._map_topics(topic_map or {})
        except RecordingError:
            self._fh.close()
            raise

    def _setup(self, path: str | Path, *, rig: str = "rig0", prefix: str = DEFAULT_PREFIX,
               image_encoding: str = "jpeg", jpeg_quality: int = 90, imu_batch: int = 4,
               camera_info: CameraInfo | None = None) -> None:
        if image_encoding not in ("jpeg", "raw"):
            raise ValueError(f"image_encoding: expected jpeg or raw, got {image_encoding!r}")
        if imu_batch < 1:
            raise ValueError(f"imu_batch: expected >= 1, got {imu_batch}")
        self.path = Path(path)
        self.rig = validate_id(rig, "rig")
        self.prefix = prefix
        self.image_encoding = image_encoding
        self.jpeg_quality = int(jpeg_quality)
        self.imu_batch = int(imu_batch)
        self.camera_info = camera_info
        self.T_cam_imu: np.ndarray | None = None if camera_info is None else \
            camera_info.T_cam_imu
        self.skipped: dict[str, int] = {}
        self._attitude = GravityAttitude()  # for Imu messages without an orientation
        self._keys = {
            "image": (camera_image_key(self.rig, prefix=prefix), KeyKind.CAMERA_IMAGE,
                      "CameraImage"),
            "imu": (imu_key(self.rig, prefix=prefix), KeyKind.IMU, "ImuBatch"),
            "info": (camera_info_key(self.rig, prefix=prefix), KeyKind.CAMERA_INFO, "CameraInfo"),
        }

    # -- topic mapping

    def _topic_types(self) -> dict[str, str]:
        schemas = self._summary.schemas
        return {
            ch.topic: schemas[ch.schema_id].name if ch.schema_id in schemas else ""
            for ch in self._summary.channels.values()
        }

    def _map_topics(self, topic_map: Mapping[str, str]) -> dict[str, str]:
        """Topic -> kind: the explicit map, then unambiguous auto-mapping by type."""
        types = self._topic_types()
        mapping: dict[str, str] = {}
        for topic, kind in topic_map.items():
            if topic not in types:
                raise RecordingError(
                    f"{self.path}: topic {topic!r} of the topic map is not in the bag; "
                    f"topics: {', '.join(sorted(types)) or 'none'}"
                )
            norm = _KIND_ALIASES.get(kind)
            if norm is None:
                raise RecordingError(f"topic map: kind of {topic!r} must be one of "
                                     f"{', '.join(ROS2_KINDS)}, got {kind!r}")
            mapping[topic] = norm
        for kind in ROS2_KINDS:
            if kind in mapping.values():
                continue
            candidates = sorted(t for t, ty in types.items() if _ROS_TYPES.get(ty) == kind)
            if len(candidates) == 1:
                mapping[candidates[0]] = kind
            elif len(candidates) > 1:
                raise RecordingError(
                    f"{self.path}: several {kind} topics ({', '.join(candidates)}); pick one "
                    f"with --topic-map TOPIC={kind}"
                )
        if not mapping:
            raise RecordingError(
                f"{self.path}: no sensor_msgs Image/CompressedImage/Imu/CameraInfo topic "
                f"to replay; topics: {', '.join(f'{t} ({ty})' for t, ty in types.items())}"
            )
        for topic, kind in mapping.items():
            if _ROS_TYPES.get(types[topic], kind) != kind:
                raise RecordingError(f"{self.path}: topic {topic!r} is {types[topic]}, "
                                     f"which cannot be replayed as {kind}")
        return mapping

    # -- ReplaySource

    def keys(self) -> dict[str, str]:
        """Key -> vipose type name of the mapped kinds."""
        kinds = set(self.topic_kinds.values()) | ({"info"} if self.camera_info else set())
        return {key: type_name for kind, (key, _k, type_name) in self._keys.items()
                if kind in kinds}

    def time_range(self) -> tuple[int, int]:
        """(first, last) log time of the mapped topics, integer ns (whole bag's)."""
        st = self._summary.statistics
        return (0, 0) if st is None else (st.message_start_time, st.message_end_time)

    def attachments(self) -> dict[str, bytes]:
        """The bag's attachments by name (rarely any)."""
        self._fh.seek(0)
        return {a.name: a.data for a in self._reader.iter_attachments()}

    def message_count(self) -> int | None:
        """Unknown in advance: IMU samples are batched."""
        return None

    def close(self) -> None:
        """Close the file."""
        self._fh.close()

    def messages(self, start_ns: int | None = None,
                 keys: Iterable[str] | None = None) -> Iterator[SourceMessage]:
        """Converted messages in log-time order from ``start_ns`` (of ``keys``)."""
        kinds = {kind for kind, (key, _k, _t) in self._keys.items() if keys is None or key in
                 set(keys)}
        topics = [t for t, kind in self.topic_kinds.items() if kind in kinds]
        if not topics:
            return
        if self.T_cam_imu is None:
            self.T_cam_imu = self._tf_static_T_cam_imu()
        pending: list[tuple[int, int, Any]] = []  # (log time, stamp, Imu message)
        # a --camera-info file for a bag without a CameraInfo topic: sent first
        owed = self.camera_info is not None and "info" not in self.topic_kinds.values() \
            and "info" in kinds
        for topic, log_time, ros in self._decoded(topics):
            if start_ns is not None and log_time < start_ns:
                continue
            if owed:
                assert self.camera_info is not None
                yield self._make("info", dataclasses.replace(self.camera_info,
                                                             stamp_ns=int(log_time)), log_time)
                owed = False
            kind = self.topic_kinds[topic]
            if kind == "imu":
                stamp = stamp_ns_from_ros(ros.header, log_time)
                pending.append((log_time, stamp, ros))
                if len(pending) >= self.imu_batch:
                    yield from self._flush_imu(pending)
                continue
            if kind == "image" and pending:
                yield from self._flush_imu(pending)
            out = self._convert(kind, ros, log_time, topic)
            if out is not None:
                yield out
        if pending:
            yield from self._flush_imu(pending)

    def _decoded(self, topics: Sequence[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, decoded ROS message) of ``topics`` in log-time order."""
        self._fh.seek(0)
        decoded = self._reader.iter_decoded_messages(topics=topics, log_time_order=True)
        for _schema, channel, mcap_msg, ros in decoded:
            yield channel.topic, mcap_msg.log_time, ros

    def _tf_static_T_cam_imu(self) -> np.ndarray | None:
        """``T_cam_imu`` from the bag's ``/tf_static`` (camera info frame <- IMU frame),
        or None: no such topic, no camera info or IMU topic, frames not connected."""
        types = self._topic_types()
        tf_topics = [t for t, ty in types.items() if t.rstrip("/").endswith("tf_static")
                     and ty == "tf2_msgs/msg/TFMessage"]
        kinds = {kind: t for t, kind in self.topic_kinds.items()}
        if not tf_topics or "imu" not in kinds or ("info" not in kinds and "image" not in kinds):
            return None
        edges: list = []
        frames: dict[str, str] = {}
        want = {kinds["imu"]: "imu", kinds.get("info", kinds.get("image")): "cam"}
        for topic, _t, ros in self._decoded([*tf_topics, *want]):
            if topic in tf_topics:
                edges += tf_edges_from_ros(ros)
            elif want[topic] not in frames:
                frames[want[topic]] = str(ros.header.frame_id)
            if len(frames) == 2 and edges:
                break
        if len(frames) < 2 or not edges:
            return None
        T = transform_between(edges, frames["cam"], frames["imu"])
        if T is not None:
            log.info("%s: T_cam_imu from /tf_static (%s <- %s)", self.path, frames["cam"],
                     frames["imu"])
        return T

    # -- conversions

    def _make(self, kind: str, msg: Message, time_ns: int) -> SourceMessage:
        key, key_kind, type_name = self._keys[kind]
        return SourceMessage(key, key_kind, type_name, int(time_ns), codec.encode(msg), msg)

    def _convert(self, kind: str, ros: Any, log_time: int, topic: str) -> SourceMessage | None:
        try:
            if kind == "info":
                msg: Message = self.camera_info if self.camera_info is not None else \
                    camera_info_from_ros(ros, log_time, self.T_cam_imu)
            else:
                msg = image_from_ros(ros, log_time, encoding=self.image_encoding,
                                     jpeg_quality=self.jpeg_quality)
        except (ProtocolError, ValueError) as e:
            _count_skip(self.skipped, f"{kind}: {e}", topic)
            return None
        return None if msg is None else self._make(kind, msg, log_time)

    def _flush_imu(self, pending: list[tuple[int, int, Any]]) -> Iterator[SourceMessage]:
        samples = list(pending)
        pending.clear()
        try:
            batch = imu_batch_from_ros([s[1] for s in samples], [s[2] for s in samples],
                                       self._attitude)
        except (ProtocolError, ValueError) as e:
            _count_skip(self.skipped, f"imu: {e}", "IMU batch")
            return
        yield self._make("imu", batch, samples[-1][0])


class Rosbag2Source(Ros2Source):
    """A ROS 2 bag *directory* (``metadata.yaml`` + ``.db3`` SQLite or ``.mcap``
    storage), or one ``.db3`` file of such a directory, read with the rosbags
    library: the same topics, conversions and options as :class:`Ros2Source`."""

    def __init__(self, path: str | Path, *, topic_map: Mapping[str, str] | None = None,
                 **options: Any) -> None:
        """``options``: :class:`Ros2Source`'s (rig, prefix, image_encoding,
        jpeg_quality, imu_batch, camera_info)."""
        from rosbags.highlevel import AnyReader, AnyReaderError

        self._setup(path, **options)
        bag = self.path.parent if self.path.is_file() else self.path
        if not (bag / "metadata.yaml").is_file():
            raise RecordingError(f"{self.path}: not a ROS 2 bag: no metadata.yaml in {bag} "
                                 "(give the bag's directory, as `ros2 bag record` wrote it)")
        try:
            self._reader = AnyReader([bag])
            self._reader.open()
        except (AnyReaderError, OSError, ValueError, KeyError) as e:
            raise RecordingError(f"{self.path}: not a readable ROS 2 bag ({e})") from e
        try:
            self.topic_kinds = self._map_topics(topic_map or {})
        except RecordingError:
            self._reader.close()
            raise

    def _topic_types(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self._reader.connections}

    def _decoded(self, topics: Sequence[str]) -> Iterator[tuple[str, int, Any]]:
        conns = [c for c in self._reader.connections if c.topic in set(topics)]
        for conn, log_time, raw in self._reader.messages(connections=conns):
            yield conn.topic, int(log_time), self._reader.deserialize(raw, conn.msgtype)

    def time_range(self) -> tuple[int, int]:
        """(first, last) log time of the bag, integer ns."""
        return int(self._reader.start_time), int(self._reader.end_time)

    def attachments(self) -> dict[str, bytes]:
        """ROS 2 bags carry none."""
        return {}

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()


def is_rosbag2(path: str | Path) -> bool:
    """True for a ROS 2 bag directory or a ``.db3`` file (read with rosbags)."""
    path = Path(path)
    return path.is_dir() or path.suffix == ".db3"


def key_filter(text: str, what: str) -> zenoh.KeyExpr:
    """A Zenoh key expression; ValueError (not zenoh.ZError) naming ``what`` if invalid."""
    try:
        return zenoh.KeyExpr(text)
    except zenoh.ZError as e:
        raise ValueError(f"{what}: invalid key expression {text!r} ({str(e).split(' at ')[0]})")\
            from None


def open_source(
    path: str | Path,
    *,
    prefix: str = DEFAULT_PREFIX,
    rig: str = "rig0",
    topic_map: Mapping[str, str] | None = None,
    image_encoding: str = "jpeg",
    imu_batch: int = 4,
    camera_info: CameraInfo | None = None,
) -> ReplaySource:
    """Open ``path`` as a vipose recording or a ROS 2 bag (detected from the file):
    an MCAP bag file, a bag directory or a ``.db3`` of one.

    ``rig``, ``topic_map``, ``image_encoding``, ``imu_batch`` and ``camera_info``
    (replaces the bag's CameraInfo, or gives one to a bag without) apply to ROS 2
    bags only (see :class:`Ros2Source`). Raises :class:`RecordingError` for a
    missing, unreadable or unsuitable file.
    """
    if is_rosbag2(path):
        return Rosbag2Source(path, rig=rig, topic_map=topic_map, prefix=prefix,
                             image_encoding=image_encoding, imu_batch=imu_batch,
                             camera_info=camera_info)
    if is_ros2_file(path):
        return Ros2Source(path, rig=rig, topic_map=topic_map, prefix=prefix,
                          image_encoding=image_encoding, imu_batch=imu_batch,
                          camera_info=camera_info)
    if camera_info is not None:
        raise RecordingError(f"{path}: a vipose recording carries its camera info; "
                             "--camera-info is for ROS 2 bags")
    return RecordingSource(path, prefix=prefix)


def parse_assignments(items: Iterable[str], what: str) -> dict[str, str]:
    """``["A=B", ...]`` -> ``{"A": "B"}``; raises ValueError naming ``what``."""
    out: dict[str, str] = {}
    for item in items:
        left, sep, right = item.partition("=")
        if not sep or not left or not right:
            raise ValueError(f"{what}: expected NAME=VALUE, got {item!r}")
        out[left] = right
    return out


# ----------------------------------------------------------------------- results


@dataclass(frozen=True)
class InitResult:
    """Outcome of one init-from-GT query.

    Attributes:
        rig: rig id (as published).
        object: object id.
        key: the init key queried.
        status: ok (accepted), refused (Reply ok=False), error (ErrorReply or a
            reply that did not decode), no_reply (nobody answered in time) or
            no_mesh (the recording has no ``objects/<obj>.glb``; not sent).
        message: the service's error text or what went wrong; "" when ok.
        details: the Reply's details.
        latency_ms: query round trip, milliseconds.
    """

    rig: str
    object: str
    key: str
    status: str
    message: str = ""
    details: dict[str, Any] = field(default_factory=dict)
    latency_ms: float = 0.0


@dataclass(frozen=True)
class PublishRecord:
    """One published message (kept when ``keep_trace``): key, stamp, times (s)."""

    key: str
    kind: str
    time_ns: int
    intended_s: float
    actual_s: float


def _percentiles_ms(values: Sequence[float]) -> dict[str, float] | None:
    if not len(values):
        return None
    a = np.asarray(values, dtype=np.float64)
    ms = a * 1e3
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"p50": round(float(p50), 4), "p95": round(float(p95), 4),
            "p99": round(float(p99), 4), "max": round(float(ms.max()), 4),
            "mean": round(float(ms.mean()), 4), "n": int(a.size)}


@dataclass
class ReplaySummary:
    """What a replay did (``to_dict`` for JSON, ``format`` for humans).

    Attributes:
        source: the file replayed; profile: vipose or ros2.
        messages / bytes: published messages and payload bytes per key kind.
        skipped: messages not published, per reason.
        dropped: messages lost by DROP congestion control; None because a
            publisher cannot see them (count at the subscriber).
        passes: passes over the recording started (1 without loop).
        wall_s: wall time of the replay, seconds (init queries included).
        recording_s: recording time replayed (first to last stamp), seconds.
        real_time_factor: recording_s / wall_s (1.0 = real time).
        speed: requested speed factor (0: as fast as possible).
        publish_error_ms: actual - intended publish time, ms (p50, p95, p99, max,
            mean, n); None when unpaced.
        put_ms: duration of the put calls, ms (same statistics).
        init: init-from-GT results.
        subscribers_matched: whether a subscriber matched before the start (None
            when not waited for).
        interrupted: stopped early by :meth:`Replayer.stop`.
        stop_reason: end (of the recording), duration, max_messages or stop (called).
    """

    source: str
    profile: str
    messages: dict[str, int] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    dropped: int | None = None
    passes: int = 0
    wall_s: float = 0.0
    recording_s: float = 0.0
    real_time_factor: float | None = None
    speed: float = 1.0
    publish_error_ms: dict[str, float] | None = None
    put_ms: dict[str, float] | None = None
    init: list[InitResult] = field(default_factory=list)
    subscribers_matched: bool | None = None
    interrupted: bool = False
    stop_reason: str = "end"

    @property
    def total_messages(self) -> int:
        """Messages published, all kinds."""
        return sum(self.messages.values())

    def to_dict(self) -> dict[str, Any]:
        """Plain data for JSON."""
        d = dataclasses.asdict(self)
        d["total_messages"] = self.total_messages
        d["speed"] = None if math.isinf(self.speed) else self.speed
        return d

    def format(self) -> str:
        """A short human-readable report."""
        lines = [f"replayed {self.source} ({self.profile}): {self.total_messages} messages, "
                 f"{sum(self.bytes.values()) / 1e6:.2f} MB in {self.wall_s:.2f} s "
                 f"({self.passes} pass{'es' if self.passes != 1 else ''}, "
                 f"stop reason: {self.stop_reason})"]
        for kind in sorted(self.messages):
            lines.append(f"  {kind:<13} {self.messages[kind]:>8} msgs "
                         f"{self.bytes.get(kind, 0) / 1e6:>9.2f} MB")
        rtf = "n/a" if self.real_time_factor is None else f"{self.real_time_factor:.3f}"
        lines.append(f"  recording time {self.recording_s:.2f} s, real-time factor {rtf}")
        if self.publish_error_ms:
            e = self.publish_error_ms
            lines.append(f"  publish-time error ms: p50 {e['p50']:.3f} p95 {e['p95']:.3f} "
                         f"p99 {e['p99']:.3f} max {e['max']:.3f}")
        for reason, n in sorted(self.skipped.items()):
            lines.append(f"  skipped {n}: {reason}")
        lines.append("  dropped: not detectable at the publisher (images use DROP; "
                     "count at a subscriber)")
        for r in self.init:
            extra = f" ({r.message})" if r.message else ""
            lines.append(f"  init {r.rig}/{r.object}: {r.status}{extra}")
        return "\n".join(lines)


# ---------------------------------------------------------------------- replayer


def _shift_stamps(msg: Message, offset_ns: int) -> Message:
    """``msg`` with its ``stamp_ns`` (int or int64 array) moved by ``offset_ns``."""
    stamp = getattr(msg, "stamp_ns", None)
    if stamp is None or offset_ns == 0:
        return msg
    if isinstance(stamp, np.ndarray):
        return dataclasses.replace(msg, stamp_ns=stamp + np.int64(offset_ns))
    return dataclasses.replace(msg, stamp_ns=int(stamp) + offset_ns)


def _rename_rig(msg: Message, rig: str) -> Message:
    if getattr(msg, "rig", None) not in (None, rig):
        return dataclasses.replace(msg, rig=rig)
    return msg


def _shift_ns(count: int, times: array.array, first: int, last: int) -> int:
    """Loop shift: replayed span plus one frame period (median frame spacing)."""
    if len(times) >= 2:
        diffs = [b - a for a, b in zip(times[:-1], times[1:], strict=True) if b > a]
        period = int(statistics.median(diffs)) if diffs else 0
    else:
        period = 0
    if period <= 0:
        period = max(1, (last - first) // max(1, count - 1)) if count > 1 else _NS // 30
    return (last - first) + period


_SENSOR_KINDS = (KeyKind.CAMERA_IMAGE, KeyKind.CAMERA_INFO, KeyKind.IMU)
"""Keys whose samples carry the rig token (``Replayer(token=...)``)."""


class Replayer:
    """Publish a :class:`ReplaySource` into Zenoh with its recorded timing.

    Args:
        session: an open ``zenoh.Session`` (the caller owns and closes it).
        source: a source from :func:`open_source`, or a path to open with it.
        speed: speed factor (2.0 = twice as fast); 0 or inf = as fast as possible.
        loop: start over at the end, shifting stamps forward (module docstring).
        start: offset into the recording, seconds from its first message.
            The latest camera info before the offset is published first, so a
            consumer still gets intrinsics.
        duration: stop after this much recording time, seconds (None: no bound).
        max_messages: stop after publishing this many messages (None: no bound).
        keys: key expressions (Zenoh syntax, ``*``/``**``) selecting which
            recorded keys to replay, matched before rig renaming; None: all.
        rig_map: rig renaming, old id -> new id (keys and ``rig`` fields).
        prefix: key prefix of the recording and of the published keys.
        init_from_gt: send init queries from GT before each rig's first frame.
        init_timeout: seconds to wait for each init reply.
        wait_subscribers: wait up to this many seconds for a matching subscriber
            before publishing (a peer links up asynchronously; without it the
            first messages may go nowhere); 0 or None: do not wait.
        keep_trace: keep a :class:`PublishRecord` per message in ``trace``.
        on_publish: called after each put with (kind, payload bytes); for progress.
        token: a rig token, sent in the Zenoh attachment of every frame, IMU batch and
            camera info (a service with ``security.pin_rigs`` drops them without it).
        control_token: a control token, sent with the init queries of ``init_from_gt``
            (a service with ``security.control_tokens`` refuses them without it).
    """

    def __init__(
        self,
        session: zenoh.Session,
        source: ReplaySource | str | Path,
        *,
        speed: float = 1.0,
        loop: bool = False,
        start: float = 0.0,
        duration: float | None = None,
        max_messages: int | None = None,
        keys: Sequence[str] | None = None,
        rig_map: Mapping[str, str] | None = None,
        prefix: str = DEFAULT_PREFIX,
        init_from_gt: bool = False,
        init_timeout: float = 5.0,
        wait_subscribers: float | None = None,
        keep_trace: bool = False,
        on_publish: Callable[[str, int], None] | None = None,
        token: str | None = None,
        control_token: str | None = None,
    ) -> None:
        if speed < 0 or math.isnan(speed):
            raise ValueError(f"speed: expected >= 0 (0 or inf: as fast as possible), got {speed}")
        if start < 0:
            raise ValueError(f"start: expected >= 0 seconds, got {start}")
        if duration is not None and duration <= 0:
            raise ValueError(f"duration: expected > 0 seconds, got {duration}")
        if max_messages is not None and max_messages < 1:
            raise ValueError(f"max_messages: expected >= 1, got {max_messages}")
        self.session = session
        self._own_source = isinstance(source, (str, Path))
        self.source: ReplaySource = (
            open_source(source, prefix=prefix) if self._own_source else source  # type: ignore[arg-type]
        )
        self.speed = float(speed)
        self.paced = self.speed > 0 and not math.isinf(self.speed)
        self.loop = loop
        self.start = float(start)
        self.duration_ns = None if duration is None else int(duration * _NS)
        self.max_messages = max_messages
        self.prefix = prefix
        self.rig_map = {validate_id(k, "rig_map"): validate_id(v, "rig_map")
                        for k, v in (rig_map or {}).items()}
        self._filters = [key_filter(k, "keys") for k in keys] if keys else None
        self.init_from_gt = init_from_gt
        self.init_timeout = float(init_timeout)
        self.wait_subscribers = wait_subscribers
        self.keep_trace = keep_trace
        self.on_publish = on_publish
        self._rig_attachment = token_attachment(token) if token is not None else None
        self._control_attachment = token_attachment(control_token) \
            if control_token is not None else None
        self._attach: dict[str, bytes | None] = {}
        self.trace: list[PublishRecord] = []
        self._stop = threading.Event()
        self._hinted = False  # the "start a service" hint is logged once
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._out_keys: dict[str, tuple[str, str | None]] = {}
        self._errors = array.array("d")
        self._puts = array.array("d")
        self._summary = ReplaySummary(source=str(self.source.path), profile=self.source.profile,
                                      speed=self.speed)

    # -- public

    @property
    def publish_errors_s(self) -> np.ndarray:
        """Publish-time error (actual - intended) of every paced message so far, seconds."""
        return np.asarray(self._errors, dtype=np.float64).copy()

    def stop(self) -> None:
        """Ask a running :meth:`run` to return soon (thread- and signal-safe)."""
        self._stop.set()

    def run(self) -> ReplaySummary:
        """Replay until the end (or a bound, or :meth:`stop`); returns the summary.

        Publishers are declared once per key; they are undeclared before returning.
        """
        s = self._summary
        try:
            selected = self._selected_keys()
            if not selected:
                raise ValueError(f"no key of {self.source.path} matches the key filter")
            log.info("replaying %s (%s): %d keys, speed %s%s", self.source.path,
                     self.source.profile, len(selected), self.speed if self.paced else "max",
                     ", looping" if self.loop else "")
            self._declare(selected)
            if self.wait_subscribers:
                s.subscribers_matched = self._wait_for_subscribers(self.wait_subscribers)
            inits = self._initial_gt(selected) if self.init_from_gt else {}
            self._replay(selected, inits)
        finally:
            for pub in self._pubs.values():
                pub.undeclare()
            self._pubs.clear()
            if self._own_source:
                self.source.close()
        s.skipped.update({k: s.skipped.get(k, 0) + v for k, v in self.source.skipped.items()})
        s.publish_error_ms = _percentiles_ms(self._errors) if self.paced else None
        s.put_ms = _percentiles_ms(self._puts)
        s.interrupted = s.stop_reason == "stop"
        return s

    # -- set-up

    def _selected_keys(self) -> dict[str, str]:
        keys = self.source.keys()
        if self._filters is None:
            return keys
        return {k: t for k, t in keys.items()
                if any(f.includes(zenoh.KeyExpr(k)) for f in self._filters)}

    def _out_key(self, key: str) -> tuple[str, str | None]:
        """(published key, new rig id or None when not renamed) of a recorded key."""
        hit = self._out_keys.get(key)
        if hit is None:
            p = parse_key(key, prefix=self.prefix)
            new_rig = self.rig_map.get(p.rig) if p.rig else None
            if new_rig is None:
                hit = (key, None)
            else:
                hit = (build_key(p.kind, rig=new_rig, obj=p.obj, prefix=self.prefix), new_rig)
            self._out_keys[key] = hit
        return hit

    def _declare(self, selected: Mapping[str, str]) -> None:
        for key in selected:
            out, _ = self._out_key(key)
            kind = parse_key(key, prefix=self.prefix).kind
            qos = QOS.get(kind, _DEFAULT_QOS)
            self._pubs[out] = self.session.declare_publisher(out, **qos.publisher_kwargs())
            self._attach[out] = self._rig_attachment if kind in _SENSOR_KINDS else None

    def _wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until some publisher has a matching subscriber (True) or ``timeout``."""
        deadline = time.monotonic() + timeout
        while not self._stop.is_set():
            if any(p.matching_status.matching for p in self._pubs.values()):
                # Declarations of one remote session arrive together; a short settle
                # lets the other keys' matches land too.
                self._stop.wait(0.05)
                return True
            if time.monotonic() >= deadline:
                log.warning("no subscriber matched within %.1f s; publishing anyway "
                            "(check --connect/--listen and that the consumer runs)", timeout)
                return False
            self._stop.wait(0.01)
        return False

    def _start_ns(self) -> int:
        first, _last = self.source.time_range()
        return first + int(round(self.start * _NS))

    def _initial_gt(
        self, selected: Mapping[str, str]
    ) -> dict[str, tuple[int, dict[str, SourceMessage]]]:
        """Per recorded rig: (first frame stamp, {obj: latest GT at or before it})."""
        parsed = {k: parse_key(k, prefix=self.prefix) for k in self.source.keys()}
        image_rigs = {p.rig for k, p in parsed.items()
                      if k in selected and p.kind is KeyKind.CAMERA_IMAGE}
        if not any(p.kind is KeyKind.GT for p in parsed.values()) or not image_rigs:
            log.warning("--init-from-gt: %s has no %s; no init queries sent", self.source.path,
                        "camera frames to replay" if not image_rigs else "ground truth")
            return {}
        start_ns = self._start_ns()
        first_frame: dict[str, int] = {}
        latest: dict[str, dict[str, SourceMessage]] = {}
        wanted = [k for k, p in parsed.items() if p.kind in (KeyKind.GT, KeyKind.CAMERA_IMAGE)]
        # GT is per frame: one second before the start offset is ample lookback.
        for sm in self.source.messages(max(0, start_ns - _NS), keys=wanted):
            p = parsed[sm.key]
            if len(first_frame) == len(image_rigs) and sm.time_ns > max(first_frame.values()):
                break
            if p.kind is KeyKind.GT and sm.time_ns <= first_frame.get(p.rig, sm.time_ns):
                # a GT stamped like the frame may come after it in the file: still taken
                latest.setdefault(p.rig, {})[p.obj] = sm
            elif (p.kind is KeyKind.CAMERA_IMAGE and p.rig in image_rigs
                  and sm.time_ns >= start_ns and p.rig not in first_frame):
                first_frame[p.rig] = sm.time_ns
        return {rig: (stamp, latest.get(rig, {})) for rig, stamp in first_frame.items()}

    # -- the loop

    def _messages(self, selected: Mapping[str, str], pass_index: int,
                  start_ns: int) -> Iterator[SourceMessage]:
        """One pass; pass 0 starts with the latest camera info before ``start_ns``."""
        if pass_index == 0 and start_ns > self.source.time_range()[0]:
            yield from self._latched_infos(selected, start_ns)
        for sm in self.source.messages(start_ns):
            if sm.key in selected:
                yield sm

    def _latched_infos(self, selected: Mapping[str, str],
                       start_ns: int) -> Iterator[SourceMessage]:
        info_keys = [k for k in selected
                     if parse_key(k, prefix=self.prefix).kind is KeyKind.CAMERA_INFO]
        if not info_keys:
            return
        last: dict[str, SourceMessage] = {}
        for sm in self.source.messages(None, keys=info_keys):  # often only one, at the start
            if sm.time_ns >= start_ns:
                break
            last[sm.key] = sm
        for sm in last.values():
            # Published at the start of the schedule, stamp unchanged (it held then).
            yield dataclasses.replace(sm, time_ns=start_ns)

    def _schedule(self, selected: Mapping[str, str],
                  start_ns: int) -> Iterator[tuple[SourceMessage, int]]:
        """(message, stamp offset ns) over all passes (one unless ``loop``)."""
        offset = 0
        for pass_index in itertools.count():
            self._summary.passes = pass_index + 1
            count, first, last = 0, start_ns, start_ns
            frames, frame_key = array.array("q"), None
            for sm in self._messages(selected, pass_index, start_ns):
                first = sm.time_ns if count == 0 else first
                last = max(last, sm.time_ns)
                count += 1
                if sm.kind is KeyKind.CAMERA_IMAGE and sm.key == (frame_key or sm.key):
                    frame_key = sm.key  # one rig's frames give the frame period
                    if len(frames) < 1000:
                        frames.append(sm.time_ns)
                yield sm, offset
            if not self.loop or count == 0:
                return
            offset += _shift_ns(count, frames, first, last)

    def _replay(self, selected: Mapping[str, str],
                inits: Mapping[str, tuple[int, dict[str, SourceMessage]]]) -> None:
        s = self._summary
        pending_init = set(inits)
        origin: int | None = None  # pacing time of the first message, ns
        t0 = time.perf_counter()
        last = 0
        sent = 0
        s.stop_reason = "end"
        for sm, offset in self._schedule(selected, self._start_ns()):
            if self._stop.is_set():
                s.stop_reason = "stop"
                break
            t = sm.time_ns + offset
            if origin is None:
                origin, last, t0 = t, t, time.perf_counter()
            if self.duration_ns is not None and t - origin > self.duration_ns:
                s.stop_reason = "duration"
                break
            if sm.kind is KeyKind.CAMERA_IMAGE and pending_init:
                rig = parse_key(sm.key, prefix=self.prefix).rig
                if rig in pending_init:
                    pending_init.discard(rig)
                    t0 += self._send_inits(rig, *inits[rig])  # the schedule waits for it
            target = t0 + (t - origin) / _NS / self.speed if self.paced else None
            self._publish(sm, offset, target)
            last = max(last, t)
            sent += 1
            if self.max_messages is not None and sent >= self.max_messages:
                s.stop_reason = "max_messages"
                break
        s.wall_s = time.perf_counter() - t0
        s.recording_s = 0.0 if origin is None else (last - origin) / _NS
        s.real_time_factor = s.recording_s / s.wall_s if origin is not None and s.wall_s else None

    def _wait_until(self, target: float) -> None:
        remaining = target - time.perf_counter()
        if remaining > _SPIN_S:
            self._stop.wait(remaining - _SPIN_S)
        while time.perf_counter() < target and not self._stop.is_set():
            time.sleep(0)  # spin the last fraction of a millisecond, letting others run

    def _payload(self, sm: SourceMessage, offset: int, new_rig: str | None) -> bytes:
        if offset == 0 and new_rig is None:
            return sm.data  # the recorded bytes, unchanged
        msg = _shift_stamps(sm.decoded(), offset)
        if new_rig is not None:
            msg = _rename_rig(msg, new_rig)
        return codec.encode(msg)

    def _publish(self, sm: SourceMessage, offset: int, target: float | None) -> None:
        out_key, new_rig = self._out_key(sm.key)
        try:
            data = self._payload(sm, offset, new_rig)
        except ProtocolError as e:
            _count_skip(self._summary.skipped, f"re-encode failed: {e}", sm.key)
            return
        if target is not None:
            self._wait_until(target)
        before = time.perf_counter()
        self._pubs[out_key].put(data, attachment=self._attach.get(out_key))
        after = time.perf_counter()
        if target is not None:
            self._errors.append(before - target)
        self._puts.append(after - before)
        kind = sm.kind.value
        s = self._summary
        s.messages[kind] = s.messages.get(kind, 0) + 1
        s.bytes[kind] = s.bytes.get(kind, 0) + len(data)
        if self.keep_trace:
            self.trace.append(PublishRecord(out_key, kind, sm.time_ns + offset,
                                            before if target is None else target, before))
        if self.on_publish is not None:
            self.on_publish(kind, len(data))

    # -- init from ground truth

    def _send_inits(self, rig: str, frame_ns: int, gts: Mapping[str, SourceMessage]) -> float:
        """Init every object of ``rig``; returns the seconds it took (added to the schedule)."""
        t = time.perf_counter()
        out_rig = self.rig_map.get(rig, rig)
        meshes = self.source.attachments()
        if not gts:
            log.warning("--init-from-gt: no ground truth at or before the first frame of rig %s",
                        rig)
        for obj, sm in sorted(gts.items()):
            key = init_key(out_rig, obj, prefix=self.prefix)
            mesh = meshes.get(f"objects/{obj}.glb")
            if mesh is None:
                log.warning("--init-from-gt: no attachment objects/%s.glb; %s not initialised",
                            obj, key)
                self._summary.init.append(InitResult(out_rig, obj, key, "no_mesh",
                                                     f"no attachment objects/{obj}.glb"))
                continue
            gt = sm.decoded()
            assert isinstance(gt, GroundTruth)
            req = InitRequest(object=obj, stamp_ns=frame_ns, position=gt.position,
                              orientation=gt.orientation, mesh_bytes=mesh, mesh_format="glb")
            self._summary.init.append(self._query_init(out_rig, obj, key, req))
        return time.perf_counter() - t

    def _query_init(self, rig: str, obj: str, key: str, req: InitRequest) -> InitResult:
        t = time.perf_counter()
        replies = list(self.session.get(key, payload=codec.encode(req),
                                        timeout=self.init_timeout,
                                        attachment=self._control_attachment))
        ms = (time.perf_counter() - t) * 1e3
        if not replies:
            if self._hinted:
                log.warning("--init-from-gt: no service answered %s either", key)
            else:
                log.warning(
                    "--init-from-gt: no vipose service answered %s within %.1f s; start one "
                    "(`vipose-service start` with the same --prefix) and check --connect/"
                    "--listen reach it; the replay goes on without initialisation", key,
                    self.init_timeout)
                self._hinted = True
            return InitResult(rig, obj, key, "no_reply", "no service answered", latency_ms=ms)
        result = _init_result(rig, obj, key, replies[0], ms)
        level = logging.INFO if result.status == "ok" else logging.WARNING
        log.log(level, "init %s: %s%s (%.1f ms)", key, result.status,
                f" ({result.message})" if result.message else "", ms)
        return result


def _init_result(rig: str, obj: str, key: str, reply: zenoh.Reply, ms: float) -> InitResult:
    """Decode one init reply (``Reply`` on ok, ``ErrorReply`` on reply_err)."""
    try:
        if reply.ok is not None:
            r = codec.decode(reply.ok.payload.to_bytes(), Reply)
            if r.ok:
                return InitResult(rig, obj, key, "ok", "", dict(r.details), ms)
            return InitResult(rig, obj, key, "refused", r.error or "", dict(r.details), ms)
        err = codec.decode(reply.err.payload.to_bytes(), ErrorReply)
        return InitResult(rig, obj, key, "error", f"{err.code}: {err.message}", latency_ms=ms)
    except ProtocolError as e:
        return InitResult(rig, obj, key, "error", f"undecodable reply: {e}", latency_ms=ms)
