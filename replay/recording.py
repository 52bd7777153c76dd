"""The vipose MCAP recording format: one writer and one reader for every tool.

Format (profile ``vipose``, version in the ``vipose`` metadata record):

- One channel per Zenoh key (the channel topic *is* the key, e.g.
  ``vipose/rig0/camera/image``), message encoding ``msgpack``; each channel's
  schema is the JSON Schema of its message type (schema name ``vipose.<Type>``,
  encoding ``jsonschema``), and the channel metadata names the type
  (``vipose_type``). Message data are exactly the bytes that travel on Zenoh
  (:func:`vipose.protocol.codec.encode`), so a recording replays byte for byte.
- ``log_time`` = the message's own sensor stamp (``stamp_ns``; for an IMU batch,
  its last sample); ``publish_time`` = when it was written or captured.
- Ground truth: ``<prefix>/<rig>/objects/<obj>/gt`` channels (``GroundTruth``),
  one message per camera frame.
- Metadata records: ``vipose`` (format version, generator, seed, ...),
  ``rig/<rig>`` (intrinsics, ``T_cam_imu``, IMU rate and noise figures, as
  JSON strings), free for others to add.
- Attachments: the object meshes, ``objects/<obj>.glb`` (model/gltf-binary), so
  a recording is self-contained.

Read back with :class:`RecordingReader`, which validates CRCs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from vipose.protocol import Message, codec
from vipose.protocol.keys import DEFAULT_PREFIX, parse_key
from vipose.protocol.schemas import SCHEMA_ENCODING, schema_json, schema_name

__all__ = [
    "FORMAT_VERSION",
    "RecordingError",
    "MESSAGE_ENCODING",
    "PROFILE",
    "RecordedMessage",
    "RecordingReader",
    "RecordingWriter",
    "message_log_time",
]

FORMAT_VERSION = "1"
PROFILE = "vipose"
MESSAGE_ENCODING = "msgpack"


class RecordingError(ValueError):
    """A file that is not a readable vipose/MCAP recording (says which and why)."""


class RecordingWriter:
    """Write a vipose MCAP file. Use as a context manager (``finish`` on exit)."""

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        metadata: dict[str, Any] | None = None,
        compression: str = "zstd",
    ) -> None:
        self._own = isinstance(output, (str, Path))
        self._fh: IO[bytes] = open(output, "wb") if self._own else output  # noqa: SIM115
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        self._w = Writer(self._fh, compression=comp)
        self._w.start(profile=PROFILE, library="vipose")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._done = False
        info = {"format_version": FORMAT_VERSION, "created_unix_ns": str(time.time_ns())}
        info.update({k: _as_str(v) for k, v in (metadata or {}).items()})
        self._w.add_metadata("vipose", info)

    def _channel(self, key: str, type_name: str) -> int:
        ch = self._channels.get(key)
        if ch is not None:
            return ch
        sid = self._schemas.get(type_name)
        if sid is None:
            cls = codec.message_type(type_name)
            sid = self._w.register_schema(schema_name(cls), SCHEMA_ENCODING,
                                          schema_json(cls).encode())
            self._schemas[type_name] = sid
        ch = self._w.register_channel(key, MESSAGE_ENCODING, sid, {"vipose_type": type_name})
        self._channels[key] = ch
        return ch

    def write(self, key: str, msg: Message, log_time_ns: int | None = None,
              publish_time_ns: int | None = None) -> None:
        """Encode ``msg`` and add it on the channel of ``key``.

        ``log_time_ns`` defaults to the message's ``stamp_ns`` (the last one for
        an IMU batch)."""
        if log_time_ns is None:
            log_time_ns = message_log_time(msg)
        self.write_raw(key, type(msg).__name__, codec.encode(msg), log_time_ns, publish_time_ns)

    def write_raw(self, key: str, type_name: str, data: bytes, log_time_ns: int,
                  publish_time_ns: int | None = None) -> None:
        """Add already-encoded message bytes (as received from Zenoh) unchanged."""
        ch = self._channel(key, type_name)
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        self._w.add_message(ch, int(log_time_ns), bytes(data),
                            int(log_time_ns if publish_time_ns is None else publish_time_ns), seq)

    def register_foreign_channel(self, topic: str, schema_name: str, schema_encoding: str,
                                 schema_data: bytes, message_encoding: str,
                                 metadata: dict[str, str] | None = None) -> int:
        """Add a non-vipose channel (e.g. a Foxglove JSON view); returns its channel id.

        Its channel has no ``vipose_type``: :class:`RecordingReader` gives its messages
        the type name ``""`` and the replayer skips them."""
        sid = self._w.register_schema(schema_name, schema_encoding, bytes(schema_data))
        return self._w.register_channel(topic, message_encoding, sid, dict(metadata or {}))

    def write_foreign(self, channel_id: int, log_time_ns: int, data: bytes,
                      publish_time_ns: int | None = None) -> None:
        """Add one message on a channel from :meth:`register_foreign_channel`."""
        seq = self._seq.get(channel_id, 0)
        self._seq[channel_id] = seq + 1
        self._w.add_message(channel_id, int(log_time_ns), bytes(data),
                            int(log_time_ns if publish_time_ns is None else publish_time_ns), seq)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values that are not strings are stored as JSON."""
        self._w.add_metadata(name, {k: _as_str(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time_ns: int = 0) -> None:
        """Attach a file (e.g. ``objects/<obj>.glb``)."""
        self._w.add_attachment(time.time_ns(), int(log_time_ns), name, media_type, bytes(data))

    def finish(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._done:
            return
        self._done = True
        self._w.finish()
        if self._own:
            self._fh.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording: its key, vipose type name, times and bytes."""

    key: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    def decode(self) -> Message:
        """The message, decoded and validated."""
        return codec.decode(self.data, codec.message_type(self.type_name))


class RecordingReader:
    """Read a vipose MCAP file (CRCs validated). Re-iterable; keeps the file open
    until :meth:`close` (or the end of a ``with`` block)."""

    def __init__(self, path: str | Path, prefix: str = DEFAULT_PREFIX) -> None:
        self.path = Path(path)
        self.prefix = prefix
        self._fh = open(self.path, "rb")  # noqa: SIM115
        try:
            self._reader = make_reader(self._fh, validate_crcs=True)
            summary = self._reader.get_summary()
        except Exception as e:  # the mcap library raises many types for a bad file
            self._fh.close()
            raise RecordingError(f"{self.path}: not a readable MCAP file ({e})") from e
        if summary is None:
            self._fh.close()
            raise RecordingError(f"{self.path}: MCAP file has no summary (truncated?)")
        self.summary = summary
        self._types = {
            ch.topic: ch.metadata.get("vipose_type", "")
            for ch in self.summary.channels.values()
        }

    @property
    def keys(self) -> dict[str, str]:
        """Channel key -> vipose message type name."""
        return dict(self._types)

    def messages(self, keys: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[RecordedMessage]:
        """Messages in log-time order, optionally for some keys and a time range."""
        self._fh.seek(0)
        for _schema, channel, m in self._reader.iter_messages(
            topics=list(keys) if keys is not None else None, start_time=start_ns,
            end_time=end_ns, log_time_order=True,
        ):
            yield RecordedMessage(channel.topic, channel.metadata.get("vipose_type", ""),
                                  m.log_time, m.publish_time, m.data)

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (values as stored: strings, JSON for structures)."""
        self._fh.seek(0)
        return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}

    def metadata_json(self, name: str) -> dict[str, Any]:
        """A metadata record with its JSON values parsed."""
        rec = self.metadata().get(name)
        if rec is None:
            raise KeyError(f"{self.path}: no metadata record {name!r}")
        return {k: _from_str(v) for k, v in rec.items()}

    def attachments(self) -> dict[str, bytes]:
        """Attachments by name."""
        self._fh.seek(0)
        return {a.name: a.data for a in self._reader.iter_attachments()}

    def rigs(self) -> list[str]:
        """Rig ids that have a channel in this recording."""
        rigs = set()
        for key in self._types:
            try:
                p = parse_key(key, prefix=self.prefix)
            except ValueError:
                continue
            if p.rig:
                rigs.add(p.rig)
        return sorted(rigs)

    def time_range(self) -> tuple[int, int]:
        """(first, last) log time in ns."""
        st = self.summary.statistics
        if st is None:
            return 0, 0
        return st.message_start_time, st.message_end_time

    def close(self) -> None:
        """Close the file."""
        self._fh.close()

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def message_log_time(msg: Message) -> int:
    """A message's MCAP log time: its ``stamp_ns`` (an IMU batch's last), else now."""
    st = getattr(msg, "stamp_ns", None)
    if st is None:
        return time.time_ns()
    if hasattr(st, "__len__"):
        return int(st[-1])
    return int(st)


def _as_str(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def _from_str(v: str) -> Any:
    try:
        return json.loads(v)
    except ValueError:
        return v
