"""Replay sources of files: vipose recordings (:class:`RecordingSource`), and
:func:`open_source`, which opens a file as a vipose recording or a ROS 2 bag
(:mod:`vipose.replay.ros2_source`), whichever it is.

A vipose recording is replayed byte for byte: the bytes of each message are
published unchanged on its channel's key.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

from vipose.protocol import CameraInfo, ProtocolError, codec
from vipose.protocol.keys import DEFAULT_PREFIX, KeyKind, parse_key

from .recording import RecordingError, RecordingReader
from .ros2_source import Ros2Source, Rosbag2Source, is_ros2_file, is_rosbag2
from .source_protocol import ReplaySource, SourceMessage

__all__ = ["RecordingSource", "open_source"]

log = logging.getLogger(__name__)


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

