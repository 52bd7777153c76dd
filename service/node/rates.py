"""Per-key rate limits: token buckets checked before a message is decoded.

Each live rig has one bucket per kind (frames, IMU batches, camera infos,
control queries (init / reset / remove) and read queries (pose / objects) on
its keys) in its :class:`~.rig_state.RigState`, so the buckets come
and go with the rig's slot; messages of ids that hold no slot (and queries
without a rig, such as stats) share one bucket per kind. A flood on one rig's
keys is dropped and counted at the cost of a key parse and a lock, and never
takes tokens from another rig. Rates are ``[limits]`` ``*_per_s`` (0: no
limit); a bucket holds one second's worth (the burst).
"""

from __future__ import annotations

import threading
import time

from .config import LimitsConfig

__all__ = ["KINDS", "KNOBS", "SHARED_KNOB", "Throttle", "TokenBucket"]

#: What is rate-limited per rig, and the ``[limits]`` knob of each.
KNOBS = {"frames": "rig_frames_per_s", "imu": "rig_imu_batches_per_s",
         "camera_info": "rig_camera_infos_per_s", "control": "rig_control_queries_per_s",
         "read": "rig_read_queries_per_s"}
KINDS = tuple(KNOBS)
#: The knob of the buckets shared by ids without a slot.
SHARED_KNOB = "unknown_rig_messages_per_s"


class TokenBucket:
    """``rate`` tokens a second, at most ``burst`` held (default: ``rate``). Thread-safe."""

    def __init__(self, rate: float, burst: float | None = None,
                 now: float | None = None) -> None:
        self.rate = float(rate)
        self.burst = float(rate if burst is None else burst)
        self._tokens = self.burst
        self._t = time.monotonic() if now is None else now
        self._lock = threading.Lock()

    def take(self, now: float | None = None) -> bool:
        """Take one token; False (none taken) when the bucket is empty."""
        now = time.monotonic() if now is None else now
        with self._lock:
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
            self._t = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True


class Throttle:
    """Whether one more message of a kind may be handled (see the module docstring)."""

    def __init__(self, limits: LimitsConfig) -> None:
        self.rates = {k: float(getattr(limits, knob)) for k, knob in KNOBS.items()}
        self.shared_rates = {k: float(getattr(limits, SHARED_KNOB)) for k in KINDS}
        self._shared = {k: TokenBucket(r) for k, r in self.shared_rates.items() if r > 0}

    def allow(self, kind: str, buckets: dict[str, TokenBucket] | None) -> bool:
        """Take a token for ``kind`` from a live rig's ``buckets`` (created on first
        use), or from the shared bucket when ``buckets`` is None (no slot)."""
        if buckets is None:
            shared = self._shared.get(kind)
            return shared is None or shared.take()
        rate = self.rates[kind]
        if rate <= 0:
            return True
        bucket = buckets.get(kind)
        if bucket is None:
            bucket = buckets.setdefault(kind, TokenBucket(rate))
        return bucket.take()

    def describe(self, kind: str, live: bool) -> str:
        """``limits.<knob>=<rate>`` of ``kind`` (a live rig's, or the shared one)."""
        if live:
            return f"limits.{KNOBS[kind]}={self.rates[kind]:g} a second on one rig"
        return (f"limits.{SHARED_KNOB}={self.shared_rates[kind]:g} a second for every rig "
                "id without a slot together")
