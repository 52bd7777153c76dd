"""An inertial Kalman filter for an object's position in the camera frame.

Beyond the paper. The gyro carries an object's orientation between two frames
almost exactly; its *position* in the camera frame changes with the camera's
translation, which the gyro does not see. The accelerometer does: for an object
static in the world, the camera's own acceleration is the object's relative
acceleration with the sign turned. Integrated alone it drifts by metres within
seconds, but between two frames (40 ms) and corrected by every frame's visual
estimate it predicts the next position far better than a constant velocity.

State, in the current camera's axes (OpenCV optical frame), metres and m/s:
``x = [p, w]``: ``p`` the object's origin in the camera frame (``T_co[:3, 3]``)
and ``w = d/dt (p_world - c_world)`` rotated into camera axes (the object's
velocity relative to the camera in an inertial frame; ``-w`` is the camera's
velocity for a static object).

Between stamps t0 and t1 (camera-0 axes, an inertial frame for the interval)::

    p1 = p0 + w0 dt - D        D = integral (t1 - s) a_cam(s) ds
    w1 = w0 - A                A = integral a_cam(s) ds

then both are turned into camera-1 axes by ``R_{c1 c0}`` (the gyro's rotation).
``a_cam`` is the camera's acceleration (gravity removed, the IMU-to-camera lever
arm included). What the model misses (an object held and moved, accelerometer
error) is white acceleration noise of density ``accel_sigma``. Each frame's
visual estimate of ``p`` is the measurement, lateral and depth noise apart; a
measurement far outside the predicted spread (normalised innovation above
``gate``) is down-weighted in proportion, so one wild estimate (a hidden object)
moves the filter less than a steady disagreement does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vipose.protocol.poses import quat_to_matrix

from .imu_propagation import integrate_gyro

__all__ = ["DEFAULT_FILTER", "DEFAULT_TRANSLATION_FILTER", "GRAVITY_M_S2", "CameraTranslation",
           "FilterState", "TranslationFilter", "camera_translation_terms", "filter_init",
           "filter_predict", "filter_update", "imu_camera_translation", "in_view_velocity",
           "process_noise"]

#: Gravity's magnitude (m/s^2) removed from the gravity-aligned accelerometer,
#: whose z axis points up: a still IMU reads ``[0, 0, +GRAVITY_M_S2]``.
GRAVITY_M_S2 = 9.81


#: (t0_ns, t1_ns) -> (A, D): the camera's velocity change (m/s) and its
#: displacement beyond ``v0 * dt`` (m) between two stamps, both in camera-t0 axes
#: (see the module docstring); None when the IMU does not cover the interval.
CameraTranslation = Callable[[int, int], "tuple[np.ndarray, np.ndarray] | None"]


@dataclass(frozen=True)
class TranslationFilter:
    """The filter's noise model (the tracker's ``translation_filter``).

    ``accel_sigma``: white acceleration density the model misses (m/s^2/sqrt(Hz)):
    an object moved by hand, accelerometer error. ``lateral_sigma`` /
    ``depth_sigma``: one visual estimate's position error across / along the
    optical axis (m). ``velocity_sigma``: the relative velocity's spread at an
    init or after a loss (m/s). ``gate``: normalised innovation squared (3 dof)
    above which a measurement's noise is scaled up by ``nis / gate``
    (``inf``: never). ``filtered``: report the filter's estimate (True) or the
    visual one, the filter then serving only the next prior (False).
    ``visibility_ramp`` (lo, hi): with a network that predicts visibility, each
    estimate's weight is 0 below ``lo`` visible, 1 from ``hi`` up, linear between
    (``(0, 0)``: off), so a hidden object's guesses do not teach the filter.
    ``in_view_tau_s``: the object's velocity in the camera frame (its relative
    velocity beyond the one that keeps it in view) decays with this time constant
    (s) before each prediction: a hand-held or drone camera keeps its object in
    view, so that velocity is bounded and an error in it (the camera's velocity
    at an init, which nothing measures) must not integrate forever (``inf``: no
    decay, the plain inertial model).
    """

    accel_sigma: float = 0.5
    lateral_sigma: float = 0.004
    depth_sigma: float = 0.01
    velocity_sigma: float = 0.5
    gate: float = 16.0
    filtered: bool = True
    visibility_ramp: tuple[float, float] = (0.3, 0.6)
    in_view_tau_s: float = 0.25

    def __post_init__(self) -> None:
        for name in ("accel_sigma", "lateral_sigma", "depth_sigma", "velocity_sigma", "gate",
                     "in_view_tau_s"):
            v = getattr(self, name)
            if not v > 0:  # NaN fails too
                raise ValueError(f"translation filter {name}: expected > 0, got {v}")
        lo, hi = self.visibility_ramp
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError("translation filter visibility_ramp: expected 0 <= lo <= hi <= 1,"
                             f" got {self.visibility_ramp}")


#: Whether the tracker predicts each prior's position with this filter by default
#: (the service's ``tracking.translation_filter``, the evaluator's ``vipose``).
DEFAULT_TRANSLATION_FILTER = False

#: The tracker's filter by default (None: off).
DEFAULT_FILTER: TranslationFilter | None = TranslationFilter() if DEFAULT_TRANSLATION_FILTER \
    else None


@dataclass(frozen=True)
class FilterState:
    """Mean ``x`` (6,) ``[p (m), w (m/s)]`` in camera axes and covariance ``P`` (6, 6)."""

    x: np.ndarray
    P: np.ndarray

    @property
    def position(self) -> np.ndarray:
        """The object's origin in the camera frame (m), a copy."""
        return self.x[:3].copy()


def filter_init(position: np.ndarray, cfg: TranslationFilter,
                velocity: np.ndarray | None = None) -> FilterState:
    """A state at ``position`` (m, camera frame) with one estimate's spread and a
    relative velocity ``velocity`` (m/s, default zero) of ``velocity_sigma`` spread
    (:func:`in_view_velocity` gives the one a hand-held camera implies)."""
    x = np.zeros(6)
    x[:3] = np.asarray(position, np.float64).reshape(3)
    if velocity is not None:
        x[3:] = np.asarray(velocity, np.float64).reshape(3)
    P = np.diag([cfg.lateral_sigma ** 2, cfg.lateral_sigma ** 2, cfg.depth_sigma ** 2]
                + [cfg.velocity_sigma ** 2] * 3)
    return FilterState(x, P)


def in_view_velocity(position: np.ndarray, dt: float, R_c1c0: np.ndarray | None,
                     D: np.ndarray | None = None,
                     image_velocity: np.ndarray | None = None) -> np.ndarray:
    """The relative velocity ``w`` (m/s, camera-0 axes) for which
    :func:`filter_predict` moves ``position`` by ``image_velocity * dt`` in the
    camera frame (default: not at all) over the next ``dt`` s, while the camera
    turns by ``R_c1c0`` and its acceleration adds ``D``.

    The velocity a new state starts with: the camera's own velocity is unknown at
    an init or after a loss, and zero (``w = 0``) would sweep the object across
    the image as the camera turns, where a hand-held camera that keeps an object
    in view translates as it turns (the gyro prior's own assumption)."""
    p0 = np.asarray(position, np.float64).reshape(3)
    v = np.zeros(3) if image_velocity is None else np.asarray(image_velocity, np.float64)
    R = np.eye(3) if R_c1c0 is None else np.asarray(R_c1c0, np.float64)
    D = np.zeros(3) if D is None else np.asarray(D, np.float64)
    dt = max(float(dt), 1e-3)
    return (R.T @ (p0 + v * dt) - p0 + D) / dt


def process_noise(dt: float, accel_sigma: float) -> np.ndarray:
    """(6, 6) discrete white-acceleration noise over ``dt`` seconds for ``[p, w]``
    (per axis ``q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``, ``q = accel_sigma^2``)."""
    q = accel_sigma ** 2
    blk = q * np.array([[dt ** 3 / 3.0, dt ** 2 / 2.0], [dt ** 2 / 2.0, dt]])
    return np.kron(blk, np.eye(3))


def filter_predict(state: FilterState, dt: float, R_c1c0: np.ndarray | None,
                   A: np.ndarray | None, D: np.ndarray | None,
                   cfg: TranslationFilter) -> FilterState:
    """The state at the next stamp, ``dt`` s later (see the module docstring).

    ``R_c1c0`` turns camera-0 axes into camera-1 axes (None: no rotation); ``A``
    and ``D`` (camera-0 axes) are the camera's inertial terms (None: no
    accelerometer, a constant relative velocity)."""
    dt = max(float(dt), 0.0)
    p, w = state.x[:3], state.x[3:]
    A = np.zeros(3) if A is None else np.asarray(A, np.float64)
    D = np.zeros(3) if D is None else np.asarray(D, np.float64)
    if np.isfinite(cfg.in_view_tau_s) and dt > 0:
        w_view = in_view_velocity(p, dt, R_c1c0, D)
        w = w_view + np.exp(-dt / cfg.in_view_tau_s) * (w - w_view)
    F = np.eye(6)
    F[:3, 3:] = dt * np.eye(3)
    x = np.concatenate([p + w * dt - D, w - A])
    P = F @ state.P @ F.T + process_noise(dt, cfg.accel_sigma)
    if R_c1c0 is not None:
        G = np.kron(np.eye(2), np.asarray(R_c1c0, np.float64))
        x, P = G @ x, G @ P @ G.T
    return FilterState(x, 0.5 * (P + P.T))


def filter_update(state: FilterState, measured: np.ndarray, cfg: TranslationFilter,
                  weight: float = 1.0) -> tuple[FilterState, float]:
    """Fuse one visual estimate of the position (m, camera frame).

    Its noise is ``lateral_sigma`` across the line of sight through the predicted
    position and ``depth_sigma`` along it, their variances divided by ``weight``
    (0-1: how far to trust this estimate; 0 ignores it); scaled up by
    ``nis / gate`` where the normalised innovation squared exceeds ``gate``.
    Returns the new state and that NIS (before any down-weighting)."""
    z = np.asarray(measured, np.float64).reshape(3)
    p = state.x[:3]
    ray = p / max(float(np.linalg.norm(p)), 1e-9)
    Rm = (cfg.lateral_sigma ** 2 * (np.eye(3) - np.outer(ray, ray))
          + cfg.depth_sigma ** 2 * np.outer(ray, ray))
    if not weight > 0:
        return state, 0.0
    Rm = Rm / min(float(weight), 1.0)
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    y = z - p
    S = state.P[:3, :3] + Rm
    nis = float(y @ np.linalg.solve(S, y))
    if nis > cfg.gate:
        Rm = Rm * (nis / cfg.gate)
        S = state.P[:3, :3] + Rm
    K = np.linalg.solve(S, H @ state.P).T  # P H^T S^-1 (S symmetric)
    x = state.x + K @ y
    IKH = np.eye(6) - K @ H
    P = IKH @ state.P @ IKH.T + K @ Rm @ K.T  # Joseph form: stays symmetric PSD
    return FilterState(x, 0.5 * (P + P.T)), nis


def camera_translation_terms(stamps_ns: np.ndarray, samples6: np.ndarray, quats: np.ndarray,
                             T_cam_imu: np.ndarray | None, t0_ns: int, t1_ns: int
                             ) -> tuple[np.ndarray, np.ndarray]:
    """The camera's ``(A, D)`` between ``t0_ns < t1_ns``, in camera-t0 axes.

    ``samples6`` (N, 6) are gravity-aligned ``[w_w, a_w]`` samples
    (:func:`imu_window.gravity_aligned`: world axes, z up, specific force with
    gravity) at sorted ``stamps_ns`` (N,), ``quats`` (N, 4) their ``q_wb`` (xyzw).
    The body's acceleration ``a_w - [0, 0, g]`` is linearly interpolated and
    integrated (trapezoids at the samples) and turned into camera-0 axes by the
    attitude at t0; the lever arm from the IMU to the camera's centre
    (``T_cam_imu``: x_cam = T_cb x_imu) adds its rotation-driven terms from the
    body rates (the gyro's rotation over the interval and the rates at t0, t1).
    ``A``: velocity change (m/s); ``D = integral (t1 - s) a(s) ds`` (m)."""
    st = np.asarray(stamps_ns, np.int64)
    six = np.asarray(samples6, np.float64)
    t0, t1 = int(t0_ns), int(t1_ns)
    inner = st[(st > t0) & (st < t1)]
    knots = np.concatenate([[t0], inner, [t1]]).astype(np.float64)
    ts = st.astype(np.float64)
    acc = np.stack([np.interp(knots, ts, six[:, 3 + k]) for k in range(3)], axis=1)
    acc[:, 2] -= GRAVITY_M_S2
    s = (knots - knots[0]) * 1e-9
    dt = s[-1]
    h = np.diff(s)[:, None]
    A = np.sum(0.5 * (acc[:-1] + acc[1:]) * h, axis=0)
    lever = (dt - s)[:, None] * acc
    D = np.sum(0.5 * (lever[:-1] + lever[1:]) * h, axis=0)
    T_cb = np.eye(4) if T_cam_imu is None else np.asarray(T_cam_imu, np.float64)
    R_cb, t_cb = T_cb[:3, :3], T_cb[:3, 3]
    R_wb0 = quat_to_matrix(_quat_at(st, quats, [t0]))[0]
    R_c0w = R_cb @ R_wb0.T
    A, D = R_c0w @ A, R_c0w @ D
    r_b = -R_cb.T @ t_cb  # the camera's centre in the IMU frame
    if np.any(r_b):
        # In body-0 axes, from the gyro alone (the attitude's own noise would
        # swamp these millimetre terms): the body rates back from world axes.
        gyro_b = np.einsum("nji,nj->ni", quat_to_matrix(np.asarray(quats, np.float64)),
                           six[:, :3])
        R01 = integrate_gyro(st, gyro_b, t0, t1)
        w0, w1 = (np.array([np.interp(float(t), ts, gyro_b[:, k]) for k in range(3)])
                  for t in (t0, t1))
        A = A + R_cb @ (R01 @ np.cross(w1, r_b) - np.cross(w0, r_b))
        D = D + R_cb @ ((R01 - np.eye(3)) @ r_b - np.cross(w0, r_b) * dt)
    return A, D


def _quat_at(stamps_ns: np.ndarray, quats: np.ndarray, ts: list[int]) -> np.ndarray:
    """The attitude of the sample nearest each stamp in ``ts`` ((len(ts), 4))."""
    t = np.asarray(ts, np.int64)
    if len(stamps_ns) < 2:
        return np.repeat(np.asarray(quats, np.float64)[:1], len(t), axis=0)
    idx = np.clip(np.searchsorted(stamps_ns, t), 1, len(stamps_ns) - 1)
    prev = idx - 1
    nearer_prev = np.abs(t - stamps_ns[prev]) <= np.abs(stamps_ns[idx] - t)
    return np.asarray(quats, np.float64)[np.where(nearer_prev, prev, idx)]


def imu_camera_translation(stamps_ns: np.ndarray, samples6: np.ndarray, quats: np.ndarray,
                           T_cam_imu: np.ndarray | None, max_gap_s: float = 0.05
                           ) -> CameraTranslation:
    """A :data:`CameraTranslation` over these samples (see
    :func:`camera_translation_terms`). It returns None where the samples stop
    more than ``max_gap_s`` before t1 or start that long after t0, or hold a gap
    longer than that inside the interval: a silent accelerometer is not
    extrapolated. Arrays are taken as they are (callers pass copies or read-only
    views). The last interval's terms are kept: the objects of one rig, stepped
    from the same frame, ask for the same one."""
    st = np.asarray(stamps_ns, np.int64)
    gap = int(round(max_gap_s * 1e9))
    last: dict[tuple[int, int], tuple[np.ndarray, np.ndarray] | None] = {}

    def terms(t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        key = (int(t0_ns), int(t1_ns))
        if key not in last:
            last.clear()
            last[key] = _terms(*key)
        out = last[key]
        return None if out is None else (out[0].copy(), out[1].copy())

    def _terms(t0: int, t1: int) -> tuple[np.ndarray, np.ndarray] | None:
        if t1 <= t0 or len(st) < 2 or st[0] > t0 + gap or st[-1] < t1 - gap:
            return None
        lo = max(int(np.searchsorted(st, t0, side="right")) - 1, 0)
        hi = min(int(np.searchsorted(st, t1, side="left")) + 1, len(st))
        if hi - lo < 2 or int(np.max(np.diff(st[lo:hi]))) > gap:
            return None
        return camera_translation_terms(st[lo:hi], samples6[lo:hi], quats[lo:hi],
                                        T_cam_imu, t0, t1)

    return terms
