"""ROS 2 bags as replay sources: MCAP files (profile ``ros2`` or ``ros2msg``
schemas, :class:`Ros2Source`) and bag directories with SQLite (``.db3``) or MCAP
storage (:class:`Rosbag2Source`). sensor_msgs Image, CompressedImage, Imu and
CameraInfo topics are converted to vipose messages of one rig.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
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
from vipose.protocol import CameraInfo, Message, ProtocolError, codec
from vipose.protocol.keys import (
    DEFAULT_PREFIX,
    KeyKind,
    camera_image_key,
    camera_info_key,
    imu_key,
    validate_id,
)

from .recording import RecordingError
from .source_protocol import SourceMessage, _count_skip

__all__ = ["ROS2_KINDS", "Ros2Source", "Rosbag2Source", "is_ros2_file", "is_rosbag2"]

log = logging.getLogger(__name__)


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

