"""Publish a frame source (and IMU samples) through a SensorPublisher, with timing.

Order: every IMU sample with a stamp at or before a frame's stamp is published
before that frame, in batches of about ``imu_batch_s`` (each batch once its
last sample is due), so the service always has the inertial window that ends
at the frame when the frame arrives. The first pass starts with up to
``imu_lead_s`` of IMU before the first frame (the network's window is 1 s).
IMU after the last frame is not published.

Timing (file sources): event *i* (a frame, or an IMU batch at its last
sample's stamp) is published at ``t0 + (stamp_i - stamp_0) / speed`` on the
monotonic clock; ``speed`` 0 publishes as fast as possible. A frame is encoded
before its due time and put on time; how late each frame went out (actual -
due, ms) is summarised in ``late_ms``. Live sources are published as they
come (they are real time already).

Looping (file sources, ``loop=True``): each pass shifts every stamp by
``span + period`` (span: first to last frame stamp of a pass; period: the
median frame spacing), so stamps keep increasing, as ``vipose-replay`` does.
The IMU of later passes starts right after the previous pass's last frame.
The attitude (orientation) is replayed as it was, so it jumps at each loop
boundary, as the motion itself does.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .sensor_publisher import SensorPublisher
from .sources import FrameSource, ImuSamples

__all__ = ["StreamSummary", "stream"]


@dataclasses.dataclass
class StreamSummary:
    """What :func:`stream` did.

    Attributes:
        source: the source's description.
        frames: frames published.
        imu_samples: IMU samples published; imu_batches: in that many messages.
        passes: passes started over the source (loop).
        wall_s: seconds from the first publication to the end.
        first_stamp_ns / last_stamp_ns: stamps of the first and last frame sent.
        stop_reason: end, max_frames, interrupted (stop event or Ctrl-C), empty.
        late_ms: frame publish lateness {p50, p99, max} in ms (paced sources).
        real_time_factor: (stamp span) / (wall span), None if under 2 frames.
    """

    source: str
    frames: int = 0
    imu_samples: int = 0
    imu_batches: int = 0
    passes: int = 0
    wall_s: float = 0.0
    first_stamp_ns: int | None = None
    last_stamp_ns: int | None = None
    stop_reason: str = "end"
    late_ms: dict[str, float] | None = None
    real_time_factor: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """Plain dict, JSON-ready."""
        return dataclasses.asdict(self)


class _Clock:
    """Maps stamps to due times on perf_counter; waits interruptibly."""

    def __init__(self, speed: float, stop: threading.Event) -> None:
        self.speed = speed
        self.paced = speed > 0 and math.isfinite(speed)
        self.stop = stop
        self.origin: tuple[int, float] | None = None

    def wait(self, stamp_ns: int) -> float | None:
        """Sleep until ``stamp_ns`` is due; returns the due perf_counter time (or None)."""
        now = time.perf_counter()
        if self.origin is None:
            self.origin = (stamp_ns, now)
        if not self.paced:
            return None
        due = self.origin[1] + (stamp_ns - self.origin[0]) / 1e9 / self.speed
        delay = due - now
        if delay > 0:
            self.stop.wait(delay)
        return due


def stream(
    publisher: SensorPublisher,
    source: FrameSource,
    imu: ImuSamples | None = None,
    orientation: np.ndarray | None = None,
    *,
    speed: float = 1.0,
    loop: bool = False,
    max_frames: int | None = None,
    encoding: str = "jpeg",
    imu_batch_s: float = 0.01,
    imu_lead_s: float = 1.0,
    stop: threading.Event | None = None,
    progress: Callable[[StreamSummary], None] | None = None,
    progress_period: float = 1.0,
) -> StreamSummary:
    """Publish ``source``'s frames (BGR) and ``imu`` through ``publisher`` (module docstring).

    Args:
        publisher: an open SensorPublisher (camera info is the caller's to set).
        source: frames; live sources are not paced and take no IMU here.
        imu: samples on the frames' clock, or None.
        orientation: [N, 4] ``q_wb`` per IMU sample (``sources.imu_orientation``);
            None: ``imu.orientation``, else identity (publish_imu warns).
        speed: 1 = real time, 2 = twice as fast, 0 = as fast as possible.
        loop: restart a file source at its end, stamps shifted.
        max_frames: stop after this many frames (all passes), None = no limit.
        encoding: jpeg, png or raw.
        imu_batch_s: IMU batch duration, seconds.
        imu_lead_s: IMU published before the first frame, seconds.
        stop: set it (from another thread) to stop; Ctrl-C stops too.
        progress: called about every ``progress_period`` s with the running summary.

    Returns:
        The summary (``stop_reason`` says why it ended). Exceptions of the
        source or publisher propagate.
    """
    stop = stop or threading.Event()
    summary = StreamSummary(source.describe())
    clock = _Clock(0.0 if source.live else float(speed), stop)
    if source.live:
        imu = None  # a live camera's IMU comes from elsewhere (publish_imu)
    if imu is not None and len(imu) == 0:
        imu = None
    if imu is not None:
        st = imu.stamp_ns
        ori = orientation if orientation is not None else imu.orientation
        if ori is not None and len(ori) != len(st):
            raise ValueError(f"orientation has {len(ori)} rows for {len(st)} IMU samples")
        dt = float(np.median(np.diff(st))) if len(st) > 1 else 5e6
        batch_n = max(1, int(round(imu_batch_s * 1e9 / max(dt, 1.0))))
    lateness: list[float] = []
    first_wall: float | None = None
    last_report = time.perf_counter()
    shift = 0
    period = None
    frame_stamps: list[int] = []  # unshifted, first pass: for the loop period
    try:
        while not stop.is_set():
            summary.passes += 1
            pass_first: int | None = None
            pass_last: int | None = None
            cursor = 0
            for frame in source.frames():
                if stop.is_set():
                    summary.stop_reason = "interrupted"
                    break
                t_f = int(frame.stamp_ns)
                if pass_first is None:
                    pass_first = t_f
                    if imu is not None:
                        if summary.passes == 1:
                            cursor = int(np.searchsorted(st, t_f - int(imu_lead_s * 1e9), "left"))
                        else:
                            cursor = int(np.searchsorted(st, t_f - int(period or 0), "right"))
                if pass_last is not None and t_f <= pass_last:
                    continue  # out of order or duplicate stamp: the service would drop it
                if imu is not None:
                    end = int(np.searchsorted(st, t_f, "right"))
                    for c in range(cursor, end, batch_n):
                        e = min(c + batch_n, end)
                        clock.wait(int(st[e - 1]) + shift)
                        if stop.is_set():
                            break
                        publisher.publish_imu(st[c:e] + shift, imu.accel[c:e], imu.gyro[c:e],
                                              None if ori is None else ori[c:e])
                        summary.imu_batches += 1
                        summary.imu_samples += e - c
                    cursor = end
                msg = publisher.encode_frame(frame.image, t_f + shift, encoding, bgr=True)
                due = clock.wait(t_f + shift)
                if stop.is_set():
                    summary.stop_reason = "interrupted"
                    break
                publisher.put_frame(msg)
                now = time.perf_counter()
                if first_wall is None:
                    first_wall = now
                if due is not None:
                    lateness.append((now - due) * 1e3)
                summary.frames += 1
                if summary.first_stamp_ns is None:
                    summary.first_stamp_ns = t_f + shift
                summary.last_stamp_ns = t_f + shift
                pass_last = t_f
                if summary.passes == 1:
                    frame_stamps.append(t_f)
                if progress is not None and now - last_report >= progress_period:
                    last_report = now
                    _finish(summary, first_wall, lateness)
                    progress(summary)
                if max_frames is not None and summary.frames >= max_frames:
                    summary.stop_reason = "max_frames"
                    return summary
            else:
                if stop.is_set():
                    summary.stop_reason = "interrupted"
                    return summary
                if pass_first is None or pass_last is None:
                    summary.stop_reason = "empty" if summary.frames == 0 else "end"
                    return summary
                if not loop or source.live:
                    summary.stop_reason = "end"
                    return summary
                if period is None:
                    period = (float(np.median(np.diff(frame_stamps)))
                              if len(frame_stamps) > 1 else 1e9 / 30)
                shift += pass_last - pass_first + int(period)
                continue
            return summary  # broke out of the frame loop: interrupted
        summary.stop_reason = "interrupted"
        return summary
    except KeyboardInterrupt:
        summary.stop_reason = "interrupted"
        return summary
    finally:
        _finish(summary, first_wall, lateness)


def _finish(summary: StreamSummary, first_wall: float | None, lateness: list[float]) -> None:
    if first_wall is not None:
        summary.wall_s = time.perf_counter() - first_wall
    if lateness:
        arr = np.asarray(lateness)
        summary.late_ms = {"p50": round(float(np.percentile(arr, 50)), 3),
                           "p99": round(float(np.percentile(arr, 99)), 3),
                           "max": round(float(arr.max()), 3)}
    if (summary.frames > 1 and summary.wall_s > 0 and summary.first_stamp_ns is not None
            and summary.last_stamp_ns is not None):
        span = (summary.last_stamp_ns - summary.first_stamp_ns) / 1e9
        summary.real_time_factor = round(span / summary.wall_s, 3)
