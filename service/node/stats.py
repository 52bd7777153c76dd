"""Counters and latency windows of the service (thread-safe), and the wire snapshot.

Counter names are ids (``frames_in``); per-rig copies carry the rig after a
double dash (``frames_in--drone1``): counter names never contain ``--``, so the
first ``--`` splits name and rig unambiguously (a per-rig name longer than 64
characters, from a very long rig id, is left out of the wire message). Latencies keep the last
:data:`WINDOW` values of each stage (seconds) and report p50 / p95 / p99 / mean.

Per-rig copies are kept only for *live* rigs (:meth:`Stats.track_rig`, called when
the registry creates a rig; :meth:`Stats.forget_rig` when it releases one): a
peer sending garbage under thousands of rig ids moves the totals, never the
number of counters. The wire message holds at most :data:`MAX_WIRE_COUNTERS`
counters (totals first), below what the codec accepts in one map.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict, deque

import numpy as np

from vipose.protocol.codec import unknown_fields
from vipose.protocol.keys import is_valid_id
from vipose.protocol.limits import DEFAULT_LIMITS
from vipose.protocol.messages import ServiceStats

__all__ = ["MAX_WIRE_COUNTERS", "RIG_SEP", "WINDOW", "FpsMeter", "Stats", "capped_counters"]

WINDOW = 2048
RIG_SEP = "--"
#: Most counters in one ServiceStats (the codec refuses maps over max_list_length).
MAX_WIRE_COUNTERS = DEFAULT_LIMITS.max_list_length // 2


def capped_counters(counters: dict[str, int], cap: int = MAX_WIRE_COUNTERS) -> dict[str, int]:
    """At most ``cap`` counters: valid ids only, totals before per-rig copies (each
    group in name order); ``stats_counters_omitted`` says how many were left out."""
    valid = {k: max(0, int(v)) for k, v in counters.items() if is_valid_id(k)}
    if len(valid) <= cap:
        return valid
    order = sorted(valid, key=lambda k: (RIG_SEP in k, k))[:cap - 1]
    out = {k: valid[k] for k in order}
    out["stats_counters_omitted"] = len(valid) - len(order)
    return out


class FpsMeter:
    """Frames per second over the last ``span_s`` seconds (monotonic clock)."""

    def __init__(self, span_s: float = 5.0) -> None:
        self.span_s = span_s
        self._times: deque[float] = deque(maxlen=4096)

    def tick(self, t: float | None = None) -> None:
        """One frame done at ``t`` (default now)."""
        self._times.append(time.monotonic() if t is None else t)

    def fps(self, now: float | None = None) -> float:
        """Rate over the recent window (0 with fewer than two frames in it)."""
        now = time.monotonic() if now is None else now
        recent = [t for t in list(self._times) if now - t <= self.span_s]
        if len(recent) < 2:
            return 0.0
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0


class Stats:
    """Thread-safe counters and per-stage latency windows of one service."""

    def __init__(self, instance: str) -> None:
        self.instance = instance
        self._lock = threading.Lock()
        self._counters: dict[str, int] = defaultdict(int)
        self._lat: dict[str, deque[float]] = {}
        self._fps: dict[str, FpsMeter] = {}
        self._live: set[str] = set()
        self.started = time.monotonic()

    def track_rig(self, rig: str) -> None:
        """Keep per-rig copies for ``rig`` from now on (a live rig)."""
        with self._lock:
            self._live.add(rig)

    def forget_rig(self, rig: str) -> None:
        """Drop ``rig``'s per-rig counters and fps meter (the rig was released)."""
        suffix = f"{RIG_SEP}{rig}"
        with self._lock:
            self._live.discard(rig)
            for k in [k for k in self._counters if k.endswith(suffix)]:
                del self._counters[k]
            self._fps.pop(rig, None)

    def inc(self, name: str, n: int = 1, rig: str | None = None) -> None:
        """Add ``n`` to counter ``name`` (and to its per-rig copy when ``rig`` is live)."""
        with self._lock:
            self._counters[name] += n
            if rig is not None and rig in self._live:
                self._counters[f"{name}{RIG_SEP}{rig}"] += n

    def set(self, name: str, value: int) -> None:
        """Set a gauge-like counter (e.g. objects registered)."""
        with self._lock:
            self._counters[name] = int(value)

    def observe(self, stage: str, seconds: float) -> None:
        """Record one latency sample of ``stage``."""
        with self._lock:
            win = self._lat.get(stage)
            if win is None:
                win = self._lat[stage] = deque(maxlen=WINDOW)
            win.append(max(0.0, float(seconds)))

    def frame_done(self, rig: str, t: float | None = None) -> None:
        """A frame of ``rig`` was processed (for fps; live rigs only)."""
        with self._lock:
            if rig not in self._live:
                return
            meter = self._fps.get(rig)
            if meter is None:
                meter = self._fps[rig] = FpsMeter()
            meter.tick(t)

    def counter(self, name: str) -> int:
        """Current value of one counter (0 if never incremented)."""
        with self._lock:
            return self._counters.get(name, 0)

    def counters(self) -> dict[str, int]:
        """A copy of every counter."""
        with self._lock:
            return dict(self._counters)

    def latencies(self) -> dict[str, dict[str, float]]:
        """stage -> {p50, p95, p99, mean, n} (seconds; n is a count), plus
        ``fps`` -> {rig: frames per second over the last 5 s}."""
        with self._lock:
            windows = {k: np.asarray(v, dtype=np.float64) for k, v in self._lat.items()}
            meters = dict(self._fps)
        out: dict[str, dict[str, float]] = {}
        for stage, v in windows.items():
            if len(v):
                p50, p95, p99 = np.percentile(v, [50, 95, 99])
                out[stage] = {"p50": float(p50), "p95": float(p95), "p99": float(p99),
                              "mean": float(v.mean()), "n": float(len(v))}
        if meters:
            now = time.monotonic()
            out["fps"] = {rig: m.fps(now) for rig, m in meters.items()}
        return out

    def snapshot(self, extra: dict[str, int] | None = None) -> ServiceStats:
        """The wire message (``stamp_ns`` = wall clock, ``time.time_ns``)."""
        counters = self.counters()
        if extra:
            counters.update(extra)
        counters["uptime_s"] = int(time.monotonic() - self.started)
        # Wire fields decoding ignored (sent by a newer client), process-wide.
        counters["unknown_fields"] = sum(unknown_fields().values())
        # A per-rig name longer than an id allows (64 characters: a long rig id) is
        # left out rather than making the whole message invalid.
        return ServiceStats(instance=self.instance, stamp_ns=time.time_ns(),
                            counters=capped_counters(counters),
                            latencies=self.latencies())
