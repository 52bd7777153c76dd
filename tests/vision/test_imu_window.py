"""Gravity-aligned IMU samples, regular-grid windows with gap filling, the IMU buffer."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.protocol import ImuBatch
from vipose.protocol.poses import matrix_to_quat
from vipose.service.vision.geometry import axis_angle_to_matrix
from vipose.service.vision.imu_window import (
    CHANNELS,
    ImuBuffer,
    gravity_aligned,
    imu_window,
)

DT = 5_000_000  # 200 Hz in ns
T0 = 1_700_000_000_000_000_000  # an epoch-like stamp: float64 ns would lose precision here


def _quats(R: np.ndarray, n: int) -> np.ndarray:
    return np.repeat(matrix_to_quat(R)[None], n, axis=0)


def _linear(stamps: np.ndarray, t_ref: int) -> np.ndarray:
    """(N, 6) samples linear in time: channel c = c + (c + 1) * t (t in s from t_ref)."""
    t = (stamps - t_ref).astype(np.float64) * 1e-9
    c = np.arange(6, dtype=np.float64)
    return (c + (c + 1.0) * t[:, None]).astype(np.float32)


# ------------------------------------------------------------------ gravity alignment


def test_identity_orientation_passes_through():
    rng = np.random.default_rng(0)
    a, g = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    out = gravity_aligned(a, g, _quats(np.eye(3), 5))
    assert out.dtype == np.float32 and out.shape == (5, 6)
    assert CHANNELS[:3] == ("gyro_x", "gyro_y", "gyro_z")
    np.testing.assert_allclose(out[:, :3], g, atol=1e-6)
    np.testing.assert_allclose(out[:, 3:], a, atol=1e-6)


def test_yaw_90_rotates_x_to_y():
    q = np.array([[0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])  # +90 deg about z
    out = gravity_aligned(np.array([[1.0, 0, 0]]), np.array([[2.0, 0, 0]]), q)
    np.testing.assert_allclose(out[0], [0, 2, 0, 0, 1, 0], atol=1e-6)


def test_tilted_still_rig_reads_gravity_on_plus_z():
    R_wb = axis_angle_to_matrix([0.5, -0.3, 1.2])  # tilted and turned
    f_b = R_wb.T @ np.array([0.0, 0.0, 9.81])  # a still rig's specific force, body frame
    out = gravity_aligned(f_b[None], np.zeros((1, 3)), matrix_to_quat(R_wb)[None])
    np.testing.assert_allclose(out[0], [0, 0, 0, 0, 0, 9.81], atol=1e-5)
    # an unnormalised quaternion means the same rotation
    out2 = gravity_aligned(f_b[None], np.zeros((1, 3)), 3.0 * matrix_to_quat(R_wb)[None])
    np.testing.assert_allclose(out2, out, atol=1e-5)


def test_gravity_aligned_rejects_mismatched_lengths():
    with pytest.raises(ValueError):
        gravity_aligned(np.zeros((3, 3)), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (3, 1)))


# ------------------------------------------------------------------ windows


def test_window_on_grid_samples_is_exact():
    stamps = T0 + DT * np.arange(400, dtype=np.int64)
    s = _linear(stamps, T0)
    t_end = int(stamps[300])
    win, info = imu_window(stamps, s, t_end)
    assert win.shape == (6, 200) and win.dtype == np.float32
    np.testing.assert_array_equal(win, s[101:301].T)
    assert (info.n_real, info.n_filled) == (200, 0)
    assert info.gap_max_s == pytest.approx(0.005)
    assert info.stale_s == pytest.approx(-99 * 0.005)  # newer samples exist


def test_interpolation_is_exact_for_linear_signals_on_jittered_stamps():
    rng = np.random.default_rng(1)
    stamps = T0 + np.cumsum(rng.integers(2_000_000, 9_000_000, 500)).astype(np.int64)
    s = _linear(stamps, T0)
    t_end = int(stamps[400]) - 1_234_567  # between samples
    win, info = imu_window(stamps, s, t_end, K=200)
    grid = t_end - DT * np.arange(199, -1, -1, dtype=np.int64)
    np.testing.assert_allclose(win, _linear(grid, T0).T, rtol=1e-5, atol=1e-4)
    assert info.n_filled == 0 and info.gap_max_s < 0.009


@pytest.mark.parametrize("gap_s", [0.1, 2.0])
def test_gaps_are_held_and_counted(gap_s):
    gap = int(round(gap_s * 1e9))
    before = T0 + DT * np.arange(300, dtype=np.int64)
    after = before[-1] + gap + DT * np.arange(300, dtype=np.int64)
    stamps = np.concatenate([before, after])
    s = _linear(stamps, T0)
    # a window that ends 10 samples after the gap
    t_end = int(after[10])
    win, info = imu_window(stamps, s, t_end)
    grid = t_end - DT * np.arange(199, -1, -1, dtype=np.int64)
    in_gap = (grid > before[-1]) & (grid < after[0])
    assert info.n_filled == int(in_gap.sum()) > 0
    assert info.n_real == 200 - info.n_filled
    assert info.gap_max_s == pytest.approx(gap_s + 0.0)
    # filled points hold the nearer edge sample of the gap
    nearer_after = np.abs(grid - after[0]) < np.abs(grid - before[-1])
    expect = np.where(nearer_after[:, None], s[300], s[299])
    np.testing.assert_array_equal(win.T[in_gap], expect[in_gap])
    # real points stay exact
    np.testing.assert_allclose(win.T[~in_gap], _linear(grid[~in_gap], T0), atol=1e-4)
    if gap_s == 2.0:
        # a window wholly inside the gap: all held, from the nearer side
        w2, i2 = imu_window(stamps, s, int(before[-1]) + 1_200_000_000)
        assert (i2.n_real, i2.n_filled) == (0, 200)
        assert i2.stale_s < 0
        np.testing.assert_array_equal(w2[:, 0], s[299])


def test_window_before_any_sample_and_stale_window():
    stamps = T0 + DT * np.arange(10, dtype=np.int64)
    s = _linear(stamps, T0)
    win, info = imu_window(stamps, s, T0 - 1_000_000_000)
    assert (info.n_real, info.n_filled) == (0, 200)
    np.testing.assert_array_equal(win, np.repeat(s[:1].T, 200, axis=1))
    assert info.stale_s == pytest.approx(-1.045)
    # after the last sample: held, stale by the time since it
    win, info = imu_window(stamps, s, int(stamps[-1]) + 20_000_000)
    assert (info.n_real, info.n_filled) == (10, 190) and info.stale_s == pytest.approx(0.02)
    np.testing.assert_array_equal(win[:, -4:], np.repeat(s[-1:].T, 4, axis=1))
    # long after the last sample: all held, never NaN
    win, info = imu_window(stamps, s, int(stamps[-1]) + 3_000_000_000)
    assert info.n_filled == 200 and np.isfinite(win).all()
    np.testing.assert_array_equal(win, np.repeat(s[-1:].T, 200, axis=1))
    # a grid point exactly on the newest sample is real
    _, info = imu_window(stamps, s, int(stamps[-1]))
    assert info.n_filled == 190 and info.stale_s == 0.0


def _reference_window(stamps, s, t_end, K=200, max_gap=50_000_000):
    """Point by point, as the docstring says (slow, obviously right)."""
    out, real = np.zeros((K, 6), np.float64), 0
    for k in range(K):
        g = t_end - (K - 1 - k) * DT
        before, after = stamps[stamps <= g], stamps[stamps > g]
        i = len(before) - 1
        if len(before) and before[-1] == g:
            out[k], real = s[i], real + 1
        elif len(before) and len(after) and after[0] - before[-1] <= max_gap:
            a = (g - before[-1]) / (after[0] - before[-1])
            out[k], real = (1 - a) * s[i] + a * s[i + 1], real + 1
        elif not len(before) or (len(after) and after[0] - g < g - before[-1]):
            out[k] = s[i + 1]
        else:
            out[k] = s[i]
    return out.T, real


def test_window_matches_a_pointwise_reference_on_random_streams():
    rng = np.random.default_rng(4)
    for _ in range(40):
        steps = rng.integers(1_000_000, 9_000_000, 300)
        steps[rng.random(300) < 0.02] = rng.integers(60_000_000, 400_000_000)  # gaps
        stamps = T0 + np.cumsum(steps).astype(np.int64)
        s = rng.normal(size=(300, 6)).astype(np.float32)
        t_end = int(rng.integers(stamps[0] - 500_000_000, stamps[-1] + 500_000_000))
        win, info = imu_window(stamps, s, t_end)
        ref, n_real = _reference_window(stamps, s, t_end)
        np.testing.assert_allclose(win, ref, atol=1e-5)
        assert info.n_real == n_real


def test_window_of_nothing_is_zeros():
    win, info = imu_window(np.zeros(0, np.int64), np.zeros((0, 6), np.float32), T0)
    assert win.shape == (6, 200) and not win.any()
    assert info.n_filled == 200 and info.stale_s == float("inf")


def test_large_buffer_window_sanity():
    # searchsorted over a long recording (10 min at 200 Hz): still exact
    stamps = T0 + DT * np.arange(120_000, dtype=np.int64)
    s = _linear(stamps, T0)
    for i in (250, 60_000, 119_999):
        win, info = imu_window(stamps, s, int(stamps[i]) - 2_500_000, K=200)
        assert info.n_filled == 0
        grid = int(stamps[i]) - 2_500_000 - DT * np.arange(199, -1, -1, dtype=np.int64)
        np.testing.assert_allclose(win, _linear(grid, T0).T, rtol=1e-5, atol=1e-2)


# ------------------------------------------------------------------ buffer


def _batch(stamps: np.ndarray) -> dict[str, np.ndarray]:
    n = len(stamps)
    t = (stamps - T0).astype(np.float64) * 1e-9
    return dict(stamp_ns=stamps, accel=np.stack([t, 2 * t, 9.81 + 0 * t], 1),
                gyro=np.stack([-t, 0 * t, 3 * t], 1), orientation=_quats(np.eye(3), n))


def test_buffer_in_order_batches_and_window():
    buf = ImuBuffer()
    stamps = T0 + DT * np.arange(400, dtype=np.int64)
    for i in range(0, 400, 4):
        buf.add(**_batch(stamps[i : i + 4]))
    assert len(buf) == 400 and buf.newest_ns == stamps[-1] and buf.oldest_ns == stamps[0]
    st = buf.stats
    assert st["received"] == st["added"] == 400
    assert st["duplicates"] == st["out_of_order"] == st["gaps"] == st["too_old"] == 0
    win, info = buf.window(int(stamps[-1]))
    assert info.n_filled == 0
    t = (stamps[200:] - T0) * 1e-9
    np.testing.assert_allclose(win[0], -t, atol=1e-5)  # gyro x
    np.testing.assert_allclose(win[5], 9.81, atol=1e-5)  # accel z


def test_buffer_duplicates_and_reordering():
    rng = np.random.default_rng(2)
    stamps = T0 + DT * np.arange(200, dtype=np.int64)
    chunks = [stamps[i : i + 5] for i in range(0, 200, 5)]
    order = rng.permutation(len(chunks))
    buf = ImuBuffer()
    for k in order:
        buf.add(**_batch(chunks[k]))
    # re-send 3 batches and a batch with an internal duplicate
    for k in order[:3]:
        buf.add(**_batch(chunks[k]))
    buf.add(**_batch(np.array([stamps[7], stamps[7]])))
    np.testing.assert_array_equal(buf.stamps_ns, stamps)
    st = buf.stats
    assert st["duplicates"] == 15 + 2
    assert st["added"] == 200 and st["received"] == 217
    # every sample of a batch that arrived after a newer one was out of order
    newest, late = -1, 0
    for k in order:
        late += int((chunks[k] < newest).sum())
        newest = max(newest, int(chunks[k].max()))
    assert st["out_of_order"] == late > 0
    # and the sorted buffer gives the same window as in-order delivery
    ref = ImuBuffer()
    ref.add(**_batch(stamps))
    np.testing.assert_array_equal(buf.window(int(stamps[-1]))[0], ref.window(int(stamps[-1]))[0])
    # a batch reversed in itself
    rev = ImuBuffer()
    rev.add(**_batch(stamps[::-1].copy()))
    np.testing.assert_array_equal(rev.stamps_ns, stamps)
    assert rev.stats["out_of_order"] == 199


def test_buffer_capacity_gaps_and_bad_samples():
    buf = ImuBuffer(capacity_s=2.0)
    stamps = T0 + DT * np.arange(1000, dtype=np.int64)  # 5 s
    buf.add(**_batch(stamps[:500]))
    buf.add(**_batch(stamps[500:]))
    assert buf.oldest_ns >= int(stamps[-1]) - 2_000_000_000 and len(buf) == 401
    # the first batch alone spans 2.5 s: its oldest 99 never enter
    assert buf.stats["too_old"] == 198 and buf.stats["evicted"] == 401
    # a sample older than newest - capacity is refused
    buf.add(**_batch(stamps[:1]))
    assert buf.stats["too_old"] == 199 and len(buf) == 401
    # a 0.1 s gap is counted once
    later = int(stamps[-1]) + 100_000_000 + DT * np.arange(3, dtype=np.int64)
    buf.add(**_batch(later))
    assert buf.stats["gaps"] == 1
    # NaN samples are dropped and counted
    b = _batch(int(later[-1]) + DT * np.arange(1, 3, dtype=np.int64))
    b["accel"][0, 0] = np.nan
    assert buf.add(**b) == 1 and buf.stats["nonfinite"] == 1
    # the count bound holds for a fast IMU too
    fast = ImuBuffer(capacity_s=1.0, rate_hz=200.0)
    fast.add(**_batch(T0 + 1_000_000 * np.arange(1000, dtype=np.int64)))  # 1 kHz
    assert len(fast) == fast.max_samples == 400


def test_buffer_takes_imu_batch_messages_and_orientation_at():
    R = axis_angle_to_matrix([0.0, 0.0, np.pi / 2])
    stamps = T0 + DT * np.arange(8, dtype=np.int64)
    q = _quats(np.eye(3), 8)
    q[4:] = matrix_to_quat(R)
    msg = ImuBatch(frame_id="imu", stamp_ns=stamps, accel=np.tile([1.0, 0, 0], (8, 1)),
                   gyro=np.zeros((8, 3)), orientation=q)
    buf = ImuBuffer()
    assert buf.orientation_at(T0) is None
    assert buf.add_batch(msg) == 8
    np.testing.assert_allclose(buf.samples[:4, 3:], [[1, 0, 0]] * 4, atol=1e-6)
    np.testing.assert_allclose(buf.samples[4:, 3:], [[0, 1, 0]] * 4, atol=1e-6)
    np.testing.assert_allclose(buf.orientation_at(int(stamps[3]) + 2_000_000), q[3])
    np.testing.assert_allclose(buf.orientation_at(int(stamps[3]) + 3_000_000), q[4])
    np.testing.assert_allclose(buf.orientation_at(T0 - 10**9), q[0])
    np.testing.assert_allclose(buf.orientation_at(T0 + 10**10), q[7])
    buf.clear()
    assert len(buf) == 0 and buf.stats["added"] == 8
