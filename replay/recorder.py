"""Record vipose keys from Zenoh into a vipose MCAP recording (library API).

Threads (a slow Zenoh callback blocks Zenoh's network thread):

- the Zenoh subscriber callback only copies (key, payload bytes, receive time)
  into a bounded queue (``queue_size``, default 100,000 messages). It never
  blocks and never calls Zenoh; when the queue is full the sample is counted in
  ``dropped`` (never lost silently) and the writer is logged as too slow.
- one writer thread decodes each payload with :func:`vipose.protocol.codec.decode`
  (to learn its type and stamp; messages that fail are counted per key with a
  logged reason, and skipped), then writes the *received bytes unchanged* with
  :meth:`RecordingWriter.write_raw`: ``log_time`` = the message's ``stamp_ns``
  (an IMU batch's last sample; the receive time for messages without a stamp),
  ``publish_time`` = the receive time (``time.time_ns``).

Stopping (:meth:`Recorder.stop`, a ``duration``, ``max_messages``) undeclares the
subscribers, writes what is already queued (up to ``max_messages``) and
finishes the file, so it is a valid MCAP with a summary.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from vipose.protocol import Message, ProtocolError, codec
from vipose.protocol.keys import DEFAULT_PREFIX, ParsedKey, parse_key

from .foxglove_views import FoxgloveViews
from .recording import RecordingWriter

__all__ = ["RecordSummary", "Recorder", "message_stamp_ns"]

log = logging.getLogger(__name__)

_LOG_FIRST = 5  # decode failures logged in full per key; then one line per _LOG_EVERY
_LOG_EVERY = 1000


def message_stamp_ns(msg: Message) -> int | None:
    """The sensor stamp of a message, integer ns (IMU batch: its last sample); None if none."""
    stamp = getattr(msg, "stamp_ns", None)
    if stamp is None:
        return None
    if isinstance(stamp, np.ndarray):
        return int(stamp[-1])
    return int(stamp)


@dataclass
class RecordSummary:
    """What a recording session did.

    Attributes:
        output: the MCAP file written.
        messages / bytes: messages and payload bytes written, per key kind
            (``camera_image``, ``imu``, ...; ``other`` for keys outside the key table).
        received: samples the subscriber callback got (all, before decoding).
        dropped: samples lost because the queue was full (the writer fell behind).
        decode_failures: payloads that did not decode, per key (not written).
        not_written: decoded messages left in the queue after ``max_messages``.
        deletes: DELETE samples ignored.
        foxglove_views: Foxglove view messages written (``foxglove=True``).
        duration_s: wall time from start to stop, seconds.
        queue_high_water: most samples waiting in the queue at once.
        stop_reason: stop (called), duration or max_messages.
    """

    output: str
    messages: dict[str, int] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=dict)
    received: int = 0
    dropped: int = 0
    decode_failures: dict[str, int] = field(default_factory=dict)
    not_written: int = 0
    deletes: int = 0
    foxglove_views: int = 0
    duration_s: float = 0.0
    queue_high_water: int = 0
    stop_reason: str = "stop"

    @property
    def total_messages(self) -> int:
        """Messages written, all kinds."""
        return sum(self.messages.values())

    def to_dict(self) -> dict[str, Any]:
        """Plain data for JSON."""
        d = dataclasses.asdict(self)
        d["total_messages"] = self.total_messages
        d["total_decode_failures"] = sum(self.decode_failures.values())
        return d

    def format(self) -> str:
        """A short human-readable report."""
        lines = [f"recorded {self.total_messages} messages "
                 f"({sum(self.bytes.values()) / 1e6:.2f} MB) to {self.output} in "
                 f"{self.duration_s:.2f} s (stopped by {self.stop_reason})"]
        for kind in sorted(self.messages):
            lines.append(f"  {kind:<13} {self.messages[kind]:>8} msgs "
                         f"{self.bytes.get(kind, 0) / 1e6:>9.2f} MB")
        lines.append(f"  received {self.received}, dropped (queue full) {self.dropped}, "
                     f"decode failures {sum(self.decode_failures.values())}, "
                     f"not written after the limit {self.not_written}")
        for key, n in sorted(self.decode_failures.items()):
            lines.append(f"    undecodable on {key}: {n}")
        if self.foxglove_views:
            lines.append(f"  Foxglove views: {self.foxglove_views}")
        return "\n".join(lines)


_Item = tuple[str, bytes, int]  # key, payload, receive time (time.time_ns)


class Recorder:
    """Subscribe to vipose keys and write them to an MCAP recording.

    Args:
        session: an open ``zenoh.Session`` (the caller owns and closes it).
        output: path of the MCAP file to write (overwritten).
        keys: key expressions to subscribe to; default ``<prefix>/**`` (every
            vipose key; ``@service`` keys are verbatim and need their own).
        prefix: key prefix, to tell key kinds apart.
        duration: stop after this many seconds (None: until stopped).
        max_messages: stop after writing this many messages (None: no bound).
        queue_size: bound of the callback -> writer queue, messages.
        foxglove: also write Foxglove views (:mod:`vipose.replay.foxglove_views`).
        metadata: extra fields of the ``vipose`` metadata record.

    Use :meth:`run` (blocking), or :meth:`start` ... :meth:`stop`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        output: str | Path,
        *,
        keys: Sequence[str] | None = None,
        prefix: str = DEFAULT_PREFIX,
        duration: float | None = None,
        max_messages: int | None = None,
        queue_size: int = 100_000,
        foxglove: bool = False,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        if duration is not None and duration <= 0:
            raise ValueError(f"duration: expected > 0 seconds, got {duration}")
        if max_messages is not None and max_messages < 1:
            raise ValueError(f"max_messages: expected >= 1, got {max_messages}")
        if queue_size < 1:
            raise ValueError(f"queue_size: expected >= 1, got {queue_size}")
        self.session = session
        self.output = Path(output)
        self.keys = list(keys) if keys else [f"{prefix}/**"]
        for k in self.keys:  # raise now, not in the middle of recording
            try:
                zenoh.KeyExpr(k)
            except zenoh.ZError as e:
                raise ValueError(f"keys: invalid key expression {k!r} "
                                 f"({str(e).split(' at ')[0]})") from None
        self.prefix = prefix
        self.duration = duration
        self.max_messages = max_messages
        self.foxglove = foxglove
        self.metadata = {"generator": "vipose-record", **(metadata or {})}
        self.summary = RecordSummary(output=str(self.output))
        self._queue: queue.Queue[_Item | None] = queue.Queue(maxsize=queue_size)
        self._drop_lock = threading.Lock()
        self._accepting = False
        self._limit_hit = threading.Event()
        self._subs: list[zenoh.Subscriber] = []
        self._writer: RecordingWriter | None = None
        self._views: FoxgloveViews | None = None
        self._thread: threading.Thread | None = None
        self._parsed: dict[str, ParsedKey | None] = {}
        self._t0 = 0.0
        self._stopped = False

    # -- lifecycle

    def start(self) -> None:
        """Open the file, start the writer thread, declare the subscribers."""
        self._writer = RecordingWriter(self.output, metadata=self.metadata)
        if self.foxglove:
            self._views = FoxgloveViews(self._writer)
        self._thread = threading.Thread(target=self._write_loop, name="vipose-record-writer",
                                        daemon=True)
        self._thread.start()
        self._t0 = time.monotonic()
        self._accepting = True
        self._subs = [self.session.declare_subscriber(k, self._on_sample) for k in self.keys]
        log.info("recording %s to %s", ", ".join(self.keys), self.output)

    def wait(self, stop_event: threading.Event | None = None) -> str:
        """Block until ``duration``, ``max_messages`` or ``stop_event``; returns which."""
        deadline = None if self.duration is None else self._t0 + self.duration
        while True:
            if self._limit_hit.is_set():
                return "max_messages"
            if stop_event is not None and stop_event.is_set():
                return "stop"
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return "duration"
            step = 0.05 if deadline is None else min(0.05, max(0.0, deadline - now))
            self._limit_hit.wait(step)

    def stop(self, reason: str = "stop") -> RecordSummary:
        """Stop receiving, write what is queued, finish the file (idempotent)."""
        if self._stopped:
            return self.summary
        self._stopped = True
        self._accepting = False
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        self._queue.put(None)  # sentinel: the writer drains, then ends
        if self._thread is not None:
            self._thread.join()
        if self._writer is not None:
            self._writer.finish()
        s = self.summary
        s.stop_reason = reason if not self._limit_hit.is_set() else "max_messages"
        s.duration_s = time.monotonic() - self._t0
        s.foxglove_views = self._views.count if self._views is not None else 0
        log.info("finished %s: %d messages", self.output, s.total_messages)
        return s

    def run(self, stop_event: threading.Event | None = None) -> RecordSummary:
        """:meth:`start`, :meth:`wait`, :meth:`stop`; the file is finished even on errors."""
        self.start()
        reason = "stop"
        try:
            reason = self.wait(stop_event)
        finally:
            summary = self.stop(reason)
        return summary

    # -- Zenoh callback: no blocking, no Zenoh calls

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if not self._accepting:
            return
        if sample.kind != zenoh.SampleKind.PUT:
            self.summary.deletes += 1
            return
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._drop_lock:
                self.summary.dropped += 1
                first = self.summary.dropped == 1
            if first:
                log.error("recording queue full (%d): the writer is too slow; dropped samples "
                          "are counted in the summary", self._queue.maxsize)

    # -- writer thread

    def _write_loop(self) -> None:
        s = self.summary
        while True:
            item = self._queue.get()
            s.queue_high_water = max(s.queue_high_water, self._queue.qsize() + 1)
            if item is None:
                break
            s.received += 1
            if self._limit_hit.is_set():
                s.not_written += 1
                continue
            try:
                self._write_one(*item)
            except Exception:  # a bug must not kill the recording: log, count, go on
                log.exception("failed to write a message on %s", item[0])
                s.decode_failures[item[0]] = s.decode_failures.get(item[0], 0) + 1
            if self.max_messages is not None and s.total_messages >= self.max_messages:
                self._limit_hit.set()

    def _kind(self, key: str) -> tuple[str, ParsedKey | None]:
        if key not in self._parsed:
            try:
                self._parsed[key] = parse_key(key, prefix=self.prefix)
            except ProtocolError:
                self._parsed[key] = None
        p = self._parsed[key]
        return ("other" if p is None else p.kind.value), p

    def _write_one(self, key: str, data: bytes, received_ns: int) -> None:
        s = self.summary
        try:
            msg = codec.decode(data)
        except ProtocolError as e:
            n = s.decode_failures.get(key, 0) + 1
            s.decode_failures[key] = n
            if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
                log.warning("undecodable payload #%d on %s (%d bytes), not recorded: %s",
                            n, key, len(data), e)
            return
        stamp = message_stamp_ns(msg)
        log_time = received_ns if stamp is None else stamp
        assert self._writer is not None
        self._writer.write_raw(key, type(msg).__name__, data, log_time, received_ns)
        kind, parsed = self._kind(key)
        s.messages[kind] = s.messages.get(kind, 0) + 1
        s.bytes[kind] = s.bytes.get(kind, 0) + len(data)
        if self._views is not None and parsed is not None:
            self._views.add(parsed, msg, log_time, received_ns)
