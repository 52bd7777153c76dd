"""Publish a recording into Zenoh with its recorded timing (library API, no argparse).

Two kinds of file are replayed (sources: :mod:`vipose.replay.sources`):

- vipose recordings (:mod:`vipose.replay.recording`): the bytes of each message are
  published unchanged on its channel's key, so a replay is byte for byte what
  was recorded (unless stamps are shifted by ``loop`` or a rig is renamed, which
  needs a re-encode).
- ROS 2 bags, MCAP files (profile ``ros2`` or ``ros2msg`` schemas) or bag
  directories with SQLite (``.db3``) or MCAP storage: sensor_msgs Image,
  CompressedImage, Imu and CameraInfo topics are converted to vipose messages
  (see :class:`~vipose.replay.ros2_source.Ros2Source`).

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
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from vipose.protocol import (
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
    init_key,
    parse_key,
    token_attachment,
    validate_id,
)

from .replay_summary import InitResult, PublishRecord, ReplaySummary
from .source_protocol import ReplaySource, SourceMessage, _count_skip
from .sources import open_source

__all__ = ["QOS", "KeyQos", "Replayer", "key_filter"]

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


# ------------------------------------------------------------------------ helpers


def key_filter(text: str, what: str) -> zenoh.KeyExpr:
    """A Zenoh key expression; ValueError (not zenoh.ZError) naming ``what`` if invalid."""
    try:
        return zenoh.KeyExpr(text)
    except zenoh.ZError as e:
        raise ValueError(f"{what}: invalid key expression {text!r} ({str(e).split(' at ')[0]})")\
            from None


def _percentiles_ms(values: Sequence[float]) -> dict[str, float] | None:
    if not len(values):
        return None
    a = np.asarray(values, dtype=np.float64)
    ms = a * 1e3
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"p50": round(float(p50), 4), "p95": round(float(p95), 4),
            "p99": round(float(p99), 4), "max": round(float(ms.max()), 4),
            "mean": round(float(ms.mean()), 4), "n": int(a.size)}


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
