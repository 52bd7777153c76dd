"""Gravity-aligned IMU windows for the inertial branch, and the per-rig IMU buffer.

Pure numpy (no torch): the service's IMU path and the training data share it.

Frames and channels:

* The IMU reports ``accel`` (m/s^2, specific force *including* gravity) and
  ``gyro`` (rad/s) in its body frame, and ``orientation`` ``q_wb`` (xyzw,
  body -> world) from the device's own attitude filter, whose world frame has
  z up (against gravity) and an arbitrary, slowly drifting heading.
* As RoNIN does, each sample is rotated into that world frame with the
  orientation of the same sample: ``a_w = R_wb a_b``, ``w_w = R_wb w_b``. The
  result does not depend on how the device is held; z is along gravity (a still
  rig reads ``a_w = [0, 0, +9.81]``), x and y follow the filter's heading, which
  is consistent through a sequence but not across sequences (hence
  "heading-agnostic": training should randomise yaw if it needs invariance).
* Channel order of every 6-vector: ``[w_x, w_y, w_z, a_x, a_y, a_z]`` (gyro
  first, then accel), RoNIN's order, so that RoNIN-initialised weights of the
  1D ResNet see the channels they were trained on. See :data:`CHANNELS`.

Timestamps are integer nanoseconds on the sensor clock (docs/design.md).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from vipose.protocol.poses import quat_to_matrix

__all__ = [
    "CHANNELS",
    "DEFAULT_K",
    "DEFAULT_MAX_GAP_S",
    "DEFAULT_RATE_HZ",
    "ImuBuffer",
    "WindowInfo",
    "gravity_aligned",
    "imu_window",
]

#: Names of the 6 channels of a gravity-aligned sample / window row, in order.
CHANNELS: tuple[str, ...] = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
DEFAULT_K = 200  # samples per window: the paper's 1 s at 200 Hz
DEFAULT_RATE_HZ = 200.0
# Two nominal 200 Hz periods are 10 ms; anything above 50 ms is a lost stretch,
# not jitter, and interpolating across it would invent motion.
DEFAULT_MAX_GAP_S = 0.05


def gravity_aligned(accel: np.ndarray, gyro: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """Rotate IMU samples from the body frame into the gravity-aligned world frame.

    Args:
        accel: (N, 3) specific force in the body frame, m/s^2, gravity included.
        gyro: (N, 3) angular velocity in the body frame, rad/s.
        orientation: (N, 4) ``q_wb`` xyzw (body -> world), one per sample;
            normalised here.

    Returns:
        (N, 6) float32 ``[R_wb gyro, R_wb accel]`` (see :data:`CHANNELS`),
        computed in float64.
    """
    a = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(orientation, dtype=np.float64).reshape(-1, 4)
    if not len(a) == len(g) == len(q):
        raise ValueError(f"accel, gyro and orientation need the same N, got "
                         f"{len(a)}, {len(g)}, {len(q)}")
    R = quat_to_matrix(q)  # (N, 3, 3) R_wb
    out = np.empty((len(a), 6), dtype=np.float32)
    out[:, :3] = np.einsum("nij,nj->ni", R, g)
    out[:, 3:] = np.einsum("nij,nj->ni", R, a)
    return out


@dataclass(frozen=True)
class WindowInfo:
    """How much of a window is real data.

    Attributes:
        n_real: grid points interpolated between two real samples at most
            ``max_gap_s`` apart (or landing exactly on a sample).
        n_filled: grid points held from the nearest sample instead: before the
            first sample, after the last one, or inside a longer gap.
            ``n_real + n_filled == K``.
        gap_max_s: longest interval (s) between consecutive samples that bound
            the window's span (0 with fewer than two samples there; inf with none
            at all).
        stale_s: ``t_end - newest sample time`` (s) over the samples given:
            how late the IMU is for this frame; negative when newer samples exist,
            inf when there are none.
    """

    n_real: int
    n_filled: int
    gap_max_s: float
    stale_s: float


def imu_window(
    stamps_ns: np.ndarray,
    samples6: np.ndarray,
    t_end_ns: int,
    K: int = DEFAULT_K,
    rate_hz: float = DEFAULT_RATE_HZ,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
) -> tuple[np.ndarray, WindowInfo]:
    """The K gravity-aligned samples on a regular grid ending at ``t_end_ns``.

    Grid: ``t_k = t_end - (K - 1 - k) / rate_hz`` for ``k = 0 .. K-1`` (the last
    point is the camera frame's stamp). Each grid point is linearly interpolated
    between its two neighbouring samples; where those are more than
    ``max_gap_s`` apart, or the point lies before the first / after the last
    sample, the nearest sample is held instead (zero-order hold from either side)
    and counted in ``info.n_filled``.

    Args:
        stamps_ns: (N,) int64 sample times, strictly increasing (as
            :class:`ImuBuffer` keeps them).
        samples6: (N, 6) gravity-aligned samples (:func:`gravity_aligned`).
        t_end_ns: end of the window, ns (the frame's stamp).
        K: number of grid points.
        rate_hz: grid rate, Hz.
        max_gap_s: longest interval (s) bridged by interpolation.

    Returns:
        ``(window, info)``: window (6, K) float32, channels first (Conv1d layout),
        oldest sample first; all zeros when there are no samples.
    """
    if K < 1:
        raise ValueError(f"K must be >= 1, got {K}")
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    s = np.asarray(samples6, dtype=np.float32).reshape(-1, 6)
    n = len(stamps)
    if n != len(s):
        raise ValueError(f"{n} stamps but {len(s)} samples")
    if n == 0:
        return np.zeros((6, K), np.float32), WindowInfo(0, K, float("inf"), float("inf"))
    t_end = int(t_end_ns)
    grid = _grid(int(K), float(rate_hz))
    stale = (t_end - int(stamps[-1])) * 1e-9
    # Only the samples that bound the window matter: the last one before its
    # start and the first one at or after its end, and those between.
    first = int(np.searchsorted(stamps, t_end + int(grid[0]), side="left")) - 1
    last = int(np.searchsorted(stamps, t_end, side="left"))
    lo, hi = max(first, 0), min(last, n - 1)
    # Search and compare in integer ns relative to t_end (exact: a grid point on a
    # sample is found as such); only the interpolation weights are float64. Float
    # seconds from absolute ns stamps would resolve only ~0.2 us at today's epoch.
    rel = stamps[lo : hi + 1] - t_end
    sl = s[lo : hi + 1]
    m = len(rel)
    gap_ns = int(np.diff(rel).max()) if m > 1 else 0
    max_gap_ns = int(round(max_gap_s * 1e9))
    if first >= 0 and m > 1 and gap_ns <= max_gap_ns:
        # The common case, in few numpy calls: a sample before the first grid
        # point and no long gap. Interpolate everywhere up to the newest sample
        # and hold that one after it (live, the newest sample is usually a few ms
        # older than the frame). side="left": rel[j - 1] < g <= rel[j].
        j = np.minimum(np.searchsorted(rel, grid, side="left"), m - 1)
        r0 = rel[j - 1]
        alpha = np.minimum((grid - r0) / (rel[j] - r0), 1.0).astype(np.float32)[:, None]
        # This form is exact at alpha = 0 and 1 (on a sample, and when holding).
        win = sl[j - 1] * (1.0 - alpha) + sl[j] * alpha
        n_real = int(np.searchsorted(grid, rel[-1], side="right"))
        return np.ascontiguousarray(win.T), WindowInfo(n_real, K - n_real, gap_ns * 1e-9, stale)
    idx = np.searchsorted(rel, grid, side="right")  # rel[idx-1] <= g < rel[idx]
    i0 = np.clip(idx - 1, 0, m - 1)
    i1 = np.clip(idx, 0, m - 1)
    r0, r1 = rel[i0], rel[i1]
    span = r1 - r0
    exact = r0 == grid  # a grid point on a sample is real, even at the ends
    inside = (idx > 0) & (idx < m)
    real = exact | (inside & (span <= max_gap_ns))
    alpha = np.where(real & (span > 0), (grid - r0) / np.where(span > 0, span, 1), 0.0)
    # Hold the nearer neighbour where interpolation is not allowed.
    nearest = np.where(np.abs(grid - r0) <= np.abs(r1 - grid), i0, i1)
    base = np.where(real, i0, nearest)
    other = np.where(real, i1, nearest)
    win = sl[base] + alpha.astype(np.float32)[:, None] * (sl[other] - sl[base])
    n_real = int(real.sum())
    return np.ascontiguousarray(win.T), WindowInfo(n_real, K - n_real, gap_ns * 1e-9, stale)


@functools.lru_cache(maxsize=16)
def _grid(K: int, rate_hz: float) -> np.ndarray:
    """Grid offsets (K,) int64 ns relative to the window's end, oldest first."""
    g = -np.round(np.arange(K - 1, -1, -1, dtype=np.float64) * (1e9 / rate_hz)).astype(np.int64)
    g.flags.writeable = False
    return g


class ImuBuffer:
    """A bounded, sorted buffer of one rig's IMU samples, stored gravity-aligned.

    Takes ImuBatch-like arrays in any order and any batch size (:meth:`add`),
    keeps the samples sorted by stamp without exact-stamp duplicates, and drops
    samples older than the newest by more than ``capacity_s``; at most
    ``max_samples`` are kept (default ``2 * capacity_s * rate_hz``: twice the
    nominal rate, so a fast IMU is bounded in memory too).

    Counters (:attr:`stats`): ``received`` (samples offered), ``added`` (kept
    when added), ``duplicates`` (stamp already present; the first copy wins),
    ``out_of_order`` (kept but older than the newest sample at arrival),
    ``too_old`` (rejected: older than newest - capacity at arrival),
    ``evicted`` (aged out later, by time or by the count bound: normal
    operation), ``nonfinite`` (rejected for NaN / inf values or a zero
    quaternion), ``gaps`` (a kept sample more than ``max_gap_s`` after the
    buffered sample before it).

    Not thread-safe: the owner (the service's rig state) holds a lock around
    :meth:`add`, :meth:`window` and :meth:`orientation_at`; Zenoh callbacks
    only append under that lock, and all calls are short (tens of microseconds).
    """

    def __init__(
        self,
        capacity_s: float = 2.0,
        rate_hz: float = DEFAULT_RATE_HZ,
        max_gap_s: float = DEFAULT_MAX_GAP_S,
        max_samples: int | None = None,
    ) -> None:
        if capacity_s <= 0 or rate_hz <= 0:
            raise ValueError("capacity_s and rate_hz must be positive")
        self.capacity_ns = int(round(capacity_s * 1e9))
        self.rate_hz = float(rate_hz)
        self.max_gap_s = float(max_gap_s)
        self.max_samples = int(max_samples or max(2, round(2 * capacity_s * rate_hz)))
        self._stamps = np.zeros(0, np.int64)
        self._six = np.zeros((0, 6), np.float32)
        self._quat = np.zeros((0, 4), np.float64)
        self._stats = dict.fromkeys(
            ("received", "added", "duplicates", "out_of_order", "too_old", "evicted",
             "nonfinite", "gaps"), 0)

    # ------------------------------------------------------------------ input

    def add(
        self,
        stamp_ns: np.ndarray,
        accel: np.ndarray,
        gyro: np.ndarray,
        orientation: np.ndarray,
    ) -> int:
        """Insert samples (shapes as :class:`vipose.protocol.ImuBatch`); returns how
        many were kept.

        Args:
            stamp_ns: (N,) int64 ns, any order.
            accel: (N, 3) m/s^2 body frame, gravity included.
            gyro: (N, 3) rad/s body frame.
            orientation: (N, 4) xyzw body -> world.
        """
        st = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
        a = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
        g = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(orientation, dtype=np.float64).reshape(-1, 4)
        if not len(st) == len(a) == len(g) == len(q):
            raise ValueError("stamp_ns, accel, gyro and orientation need the same length")
        self._stats["received"] += len(st)
        ok = np.isfinite(np.concatenate([a, g, q], axis=1)).all(axis=1)
        ok &= np.einsum("ij,ij->i", q, q) > 1e-12  # a zero quaternion is no attitude
        if not ok.all():
            self._stats["nonfinite"] += int((~ok).sum())
            st, a, g, q = st[ok], a[ok], g[ok], q[ok]
        if len(st) == 0:
            return 0
        n_before = len(self._stamps)
        floor = int(self._stamps[-1]) if n_before else np.iinfo(np.int64).min
        cutoff = max(int(st.max()), floor) - self.capacity_ns
        fresh = st >= cutoff
        self._stats["too_old"] += int((~fresh).sum())
        st, a, g, q = st[fresh], a[fresh], g[fresh], q[fresh]
        if len(st) == 0:
            return 0
        six = gravity_aligned(a, g, q)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        stamps = np.concatenate([self._stamps, st])
        sixes = np.concatenate([self._six, six])
        quats = np.concatenate([self._quat, q])
        if st[0] > floor and (len(st) == 1 or bool((st[1:] > st[:-1]).all())):
            # The common case, an in-order batch after the buffer: append only.
            late = np.zeros(len(st), bool)
            new_pos = np.arange(n_before, len(stamps))
            kept = np.arange(len(st))
        else:
            # Late: older than the newest sample seen before it (buffered or earlier
            # in this batch). An equal stamp is a duplicate, not late.
            late = st < np.maximum.accumulate(np.concatenate([[floor], st[:-1]]))
            # Stable sort puts the buffered copy of a stamp before a new one, and an
            # earlier copy in the batch before a later one: the first copy wins.
            order = np.argsort(stamps, kind="stable")
            keep = np.ones(len(order), bool)
            keep[1:] = np.diff(stamps[order]) != 0
            order = order[keep]
            stamps, sixes, quats = stamps[order], sixes[order], quats[order]
            new_pos = np.flatnonzero(order >= n_before)  # positions of kept new samples
            kept = order[new_pos] - n_before  # their indices in this batch
        self._stats["duplicates"] += len(st) - len(kept)
        self._stats["out_of_order"] += int(late[kept].sum())
        # Age out (relative to the newest sample) and bound the count.
        start = int(np.searchsorted(stamps, int(stamps[-1]) - self.capacity_ns, side="left"))
        start = max(start, len(stamps) - self.max_samples)
        if start > 0:
            self._stats["evicted"] += start
            stamps, sixes, quats = stamps[start:], sixes[start:], quats[start:]
        # Gaps: a new sample far after the sample before it, both still buffered.
        prev = new_pos[new_pos > start] - start
        if len(prev):
            dt = (stamps[prev] - stamps[prev - 1]) * 1e-9
            self._stats["gaps"] += int((dt > self.max_gap_s).sum())
        self._stamps, self._six, self._quat = stamps, sixes, quats
        self._stats["added"] += len(kept)
        return len(kept)

    def add_batch(self, batch: object) -> int:
        """:meth:`add` for any object with ``stamp_ns``, ``accel``, ``gyro``,
        ``orientation`` attributes (a :class:`vipose.protocol.ImuBatch`)."""
        return self.add(batch.stamp_ns, batch.accel, batch.gyro, batch.orientation)

    def clear(self) -> None:
        """Forget all samples (counters are kept)."""
        self._stamps = self._stamps[:0]
        self._six = self._six[:0]
        self._quat = self._quat[:0]

    # ------------------------------------------------------------------ output

    def window(self, t_end_ns: int, K: int = DEFAULT_K) -> tuple[np.ndarray, WindowInfo]:
        """The (6, K) float32 gravity-aligned window ending at ``t_end_ns``
        (see :func:`imu_window`), on this buffer's rate and gap limit."""
        return imu_window(self._stamps, self._six, t_end_ns, K, self.rate_hz, self.max_gap_s)

    def orientation_at(self, t_ns: int) -> np.ndarray | None:
        """Device attitude ``q_wb`` (xyzw, float64, unit) of the sample nearest to
        ``t_ns`` in time; None when the buffer is empty."""
        n = len(self._stamps)
        if n == 0:
            return None
        i = int(np.searchsorted(self._stamps, int(t_ns)))
        if i >= n or (i > 0 and int(t_ns) - self._stamps[i - 1] <= self._stamps[i] - int(t_ns)):
            i -= 1
        return self._quat[i].copy()

    @property
    def stamps_ns(self) -> np.ndarray:
        """(N,) int64 sorted stamps of the buffered samples (read-only view)."""
        v = self._stamps.view()
        v.flags.writeable = False
        return v

    @property
    def samples(self) -> np.ndarray:
        """(N, 6) float32 gravity-aligned samples (read-only view)."""
        v = self._six.view()
        v.flags.writeable = False
        return v

    @property
    def orientations(self) -> np.ndarray:
        """(N, 4) float64 unit ``q_wb`` (xyzw) of the buffered samples (read-only view)."""
        v = self._quat.view()
        v.flags.writeable = False
        return v

    @property
    def newest_ns(self) -> int | None:
        """Stamp of the newest sample, or None."""
        return int(self._stamps[-1]) if len(self._stamps) else None

    @property
    def oldest_ns(self) -> int | None:
        """Stamp of the oldest sample, or None."""
        return int(self._stamps[0]) if len(self._stamps) else None

    @property
    def stats(self) -> dict[str, int]:
        """A copy of the counters (see the class docstring)."""
        return dict(self._stats)

    def __len__(self) -> int:
        return len(self._stamps)
