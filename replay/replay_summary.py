"""What a replay reports: the :class:`ReplaySummary` (``to_dict`` for JSON,
``format`` for humans), the :class:`InitResult` of each init-from-GT query and the
:class:`PublishRecord` of each published message (the replayer's trace).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["InitResult", "PublishRecord", "ReplaySummary"]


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
        interrupted: stopped early by :meth:`~vipose.replay.replayer.Replayer.stop`.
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

