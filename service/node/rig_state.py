"""What the service knows about one rig: latest frame slot, IMU, intrinsics, objects.

Shared by the Zenoh callbacks (which only store into it), the rig's worker
thread (which tracks) and the query threads (which read it). Everything here is
guarded by ``RigState.lock`` except :class:`FrameSlot`, which has its own
condition variable; every critical section is short (no decoding, no network,
no rendering under the lock).

Frames: a :class:`FrameSlot` holds at most ``tracking.frame_queue`` frames
(default 2). A new frame into a full slot pushes out the oldest waiting one
(counted as a stale drop by the caller), so a slow step never builds a queue
longer than that. Depth 1 is strict latest-frame-wins; depth 2 also absorbs
one burst (two frames arriving within one step, as a network link or a
publisher's hiccup delivers them) without dropping a frame, for at most one
step of extra latency.

IMU: an :class:`~vipose.service.vision.imu_window.ImuBuffer` (gravity-aligned,
the network's input) plus a :class:`GyroRing` of the raw body-frame gyro, for
``pose?at=`` prediction (:func:`~vipose.service.vision.imu_propagation.integrate_gyro`
wants body rates; keeping them raw avoids converting world-frame rates back with
the filter's orientation, and costs 32 bytes a sample).
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vipose.protocol.messages import CameraImage, CameraInfo
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.imu_window import ImuBuffer

from .budgets import LeadGuard, sensor_clock_ns
from .catalogue import LoadedMesh
from .config import TrackingConfig
from .model_cache import LoadedNet
from .rates import TokenBucket

__all__ = ["Frame", "FrameSlot", "GyroRing", "ObjectEntry", "RigImuBuffer", "RigState"]


@dataclass(frozen=True)
class Frame:
    """A received camera frame, validated, not yet decoded.

    Attributes:
        msg: the decoded ``CameraImage`` message (image bytes still encoded).
        received: ``time.perf_counter()`` when the callback got it, seconds.
        clock_step: the frame confirmed a forward step of the rig's sensor clock.
    """

    msg: CameraImage
    received: float
    clock_step: bool = False  # a confirmed forward step of the sensor clock (LeadGuard)


class FrameSlot:
    """Bounded newest-frames-win hand-off from a Zenoh callback to a worker thread.

    ``depth``: frames held at most (1 = only the latest). Frames are taken oldest
    first, so the worker sees them in arrival order.
    """

    def __init__(self, depth: int = 1) -> None:
        if depth < 1:
            raise ValueError(f"frame slot depth must be >= 1, got {depth}")
        self._cond = threading.Condition(threading.Lock())
        self._frames: collections.deque[Frame] = collections.deque()
        self._depth = depth
        self._closed = False
        self._poked = False
        self._warmed: threading.Event | None = None

    def put(self, frame: Frame) -> bool:
        """Store ``frame``; True if the slot was full and its oldest waiting frame
        was pushed out (a drop). Never blocks beyond a short lock."""
        with self._cond:
            replaced = len(self._frames) >= self._depth
            if replaced:
                self._frames.popleft()
            self._frames.append(frame)
            self._cond.notify()
        return replaced

    def take(self, timeout: float) -> Frame | None:
        """The oldest waiting frame, waiting up to ``timeout`` seconds; None if none
        came (or closed)."""
        with self._cond:
            if not self._frames and not self._closed and not self._poked:
                self._cond.wait(timeout)
            return self._frames.popleft() if self._frames else None

    def poke(self) -> threading.Event:
        """Wake the worker without a frame (objects registered: time to warm up).

        Returns an event the worker sets once it has warmed up (or failed to);
        pokes before the worker gets to them share one event.
        """
        with self._cond:
            self._poked = True
            if self._warmed is None:
                self._warmed = threading.Event()
            warmed = self._warmed
            self._cond.notify()
        return warmed

    def take_poke(self) -> threading.Event | None:
        """The event of the pending :meth:`poke` (once), or None if none is pending."""
        with self._cond:
            if not self._poked:
                return None
            self._poked = False
            warmed, self._warmed = self._warmed, None
            return warmed

    def pending(self) -> bool:
        """Whether a frame is waiting."""
        with self._cond:
            return bool(self._frames)

    def close(self) -> None:
        """Wake a waiting worker for good (service stop)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def reopen(self) -> None:
        """Undo :meth:`close` (a worker restarted on the same rig)."""
        with self._cond:
            self._closed = False


def _clock_went_back(newest: int | None, stamps: np.ndarray, reset_ns: int | None) -> bool:
    """A batch entirely more than ``reset_ns`` older than the newest sample held: the
    sensor clock restarted (the frames' rule, ``tracking.clock_reset_s``)."""
    return (reset_ns is not None and newest is not None and len(stamps) > 0
            and int(stamps.max()) < newest - reset_ns)


class RigImuBuffer(ImuBuffer):
    """The rig's :class:`ImuBuffer`, plus the frames' rule for a restarted sensor
    clock: a batch stamped more than ``clock_reset_s`` before the newest sample held
    forgets the old clock's samples first (counted ``clock_resets``, so
    ``imu_clock_resets`` in the stats). Without it every sample of the new clock
    would be rejected as ``too_old`` until the new clock passed the old one, and
    every window after the restart would be empty."""

    def __init__(self, *, clock_reset_s: float | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.reset_ns = None if clock_reset_s is None else int(round(clock_reset_s * 1e9))
        self._stats["clock_resets"] = 0

    def add(self, stamp_ns: np.ndarray, accel: np.ndarray, gyro: np.ndarray,
            orientation: np.ndarray) -> int:
        if _clock_went_back(self.newest_ns, np.asarray(stamp_ns, np.int64).reshape(-1),
                            self.reset_ns):
            self.clear()
            self._stats["clock_resets"] += 1
        return super().add(stamp_ns, accel, gyro, orientation)


class GyroRing:
    """Raw body-frame gyro samples, sorted by stamp, bounded in time and count.

    Duplicated stamps keep the first copy (as :class:`ImuBuffer` does). With
    ``clock_reset_s``, a batch that far behind the newest sample (a restarted
    sensor clock) replaces the old clock's samples, as in :class:`RigImuBuffer`.
    """

    def __init__(self, capacity_s: float, max_samples: int,
                 clock_reset_s: float | None = None) -> None:
        self.capacity_ns = int(capacity_s * 1e9)
        self.max_samples = int(max_samples)
        self.reset_ns = None if clock_reset_s is None else int(round(clock_reset_s * 1e9))
        self._st = np.zeros(0, np.int64)
        self._g = np.zeros((0, 3), np.float64)

    def add(self, stamps_ns: np.ndarray, gyro: np.ndarray) -> None:
        """Insert (N,) int64 stamps with (N, 3) rad/s body-frame rates (finite rows only)."""
        st = np.asarray(stamps_ns, np.int64).reshape(-1)
        g = np.asarray(gyro, np.float64).reshape(-1, 3)
        ok = np.isfinite(g).all(axis=1)
        st, g = st[ok], g[ok]
        if not len(st):
            return
        if _clock_went_back(int(self._st[-1]) if len(self._st) else None, st, self.reset_ns):
            self._st, self._g = self._st[:0], self._g[:0]
        st = np.concatenate([self._st, st])
        g = np.concatenate([self._g, g])
        if len(st) > 1 and not bool((st[1:] > st[:-1]).all()):
            order = np.argsort(st, kind="stable")
            st, g = st[order], g[order]
            keep = np.ones(len(st), bool)
            keep[1:] = np.diff(st) != 0
            st, g = st[keep], g[keep]
        start = int(np.searchsorted(st, int(st[-1]) - self.capacity_ns, side="left"))
        start = max(start, len(st) - self.max_samples)
        self._st, self._g = st[start:], g[start:]

    def between(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the samples spanning [min, max] of the two stamps, plus one on each
        side (so interpolation at the ends uses real neighbours)."""
        lo, hi = min(t0_ns, t1_ns), max(t0_ns, t1_ns)
        i = max(int(np.searchsorted(self._st, lo, side="left")) - 1, 0)
        j = min(int(np.searchsorted(self._st, hi, side="right")) + 1, len(self._st))
        return self._st[i:j].copy(), self._g[i:j].copy()

    def __len__(self) -> int:
        return len(self._st)


@dataclass
class ObjectEntry:
    """One object registered on a rig (guarded by its rig's lock).

    Attributes:
        rig, obj: ids.
        mesh: the mesh and where it came from.
        model_id: the init request's model id (None: the default network).
        net: the network tracking it.
        T_co: latest pose, 4x4 float64, object -> camera, metres.
        stamp_ns: sensor time of ``T_co``, integer ns.
        state: tracking, lost or uninitialised.
        confidence: 0..1 (Track.confidence; 0 when lost).
        frame_id: camera frame of the pose.
        generation: bumped by every init / reset; the worker re-initialises its
            track when it sees a new one, and discards results of an older one.
        restored: loaded from the state directory and not yet seen in a frame:
            reported as ``stale``.
        updated: ``time.monotonic()`` of the last fresh estimate (frame or init).
        lost_reason: why tracking was lost (the loss criterion's words).
        unconfirmed: frames still to pass the loss criterion after a gap in the
            track (``tracking.revalidate_frames``); reported ``stale`` meanwhile.
    """

    rig: str
    obj: str
    mesh: LoadedMesh
    model_id: str | None
    net: LoadedNet
    T_co: np.ndarray
    stamp_ns: int
    state: str = "tracking"
    confidence: float = 1.0
    frame_id: str = ""
    generation: int = 0
    restored: bool = False
    updated: float = field(default_factory=time.monotonic)
    lost_reason: str = ""
    unconfirmed: int = 0

    def reported_status(self, now: float, stale_after_s: float) -> str:
        """The wire status: ``stale`` for a restored object, for a tracking object
        without a frame for ``stale_after_s`` and for one still re-validated after
        a gap (``unconfirmed``); else the state."""
        if self.restored or (self.state == "tracking" and self.unconfirmed > 0):
            return "stale"
        if self.state == "tracking" and now - self.updated > stale_after_s:
            return "stale"
        return self.state


class RigState:
    """One rig (see the module docstring). Public attributes are read and written
    under :attr:`lock`, except :attr:`slot`."""

    def __init__(self, rig: str, cfg: TrackingConfig) -> None:
        self.rig = rig
        self.lock = threading.Lock()
        self.slot = FrameSlot(cfg.frame_queue)
        self.imu = RigImuBuffer(capacity_s=cfg.imu_capacity_s, rate_hz=cfg.imu_rate_hz,
                                max_gap_s=cfg.imu_max_gap_s, clock_reset_s=cfg.clock_reset_s)
        self.gyro = GyroRing(cfg.imu_capacity_s, self.imu.max_samples, cfg.clock_reset_s)
        self.info: CameraInfo | None = None
        self.intr: Intrinsics | None = None
        self.T_cam_imu: np.ndarray | None = None
        self.info_seq = 0  # bumped when the intrinsics change
        self.objects: dict[str, ObjectEntry] = {}
        self.worker: threading.Thread | None = None
        self.last_frame: float | None = None  # time.monotonic() of the last processed frame
        self.last_stamp: int | None = None  # sensor stamp of the last processed frame
        self.imu_heard: float | None = None  # time.monotonic() of the last IMU batch taken
        self.heard = False  # any message (image, info, IMU) received from this rig
        self.last_heard = time.monotonic()  # when the last message was (or it was made)
        self.first_heard = self.last_heard  # since when its id has been heard (eviction)
        self.buckets: dict[str, TokenBucket] = {}  # per-key rate limits (.rates)
        # frames stamped off the clock, checked by the callback
        self.lead = LeadGuard(cfg.max_frame_lead_s, behind_s=cfg.clock_reset_s)
        # IMU batches: further ahead than the buffer holds, or a clock reset back
        self.imu_lead = LeadGuard(cfg.imu_capacity_s, behind_s=cfg.clock_reset_s)
        self.released = False  # dropped from the registry (idle): a new state replaces it
        self.frames_without_info = 0

    def clock_ns(self, now: float) -> int | None:
        """The rig's sensor clock at monotonic ``now`` (call under :attr:`lock`): its
        newest IMU sample or last processed frame carried forward (None: neither)."""
        return sensor_clock_ns([(self.imu.newest_ns, self.imu_heard),
                                (self.last_stamp, self.last_frame)], now)

    def set_camera_info(self, info: CameraInfo, intr: Intrinsics) -> bool:
        """Store new intrinsics (call under :attr:`lock`); True if they changed."""
        old = self.intr
        self.info = info
        self.T_cam_imu = None if info.T_cam_imu is None else np.array(info.T_cam_imu)
        if old == intr:
            return False
        self.intr = intr
        self.info_seq += 1
        return True
