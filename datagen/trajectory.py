"""Smooth random hand-held rig trajectories with analytic derivatives.

World frame: z up, gravity ``[0, 0, -9.81]`` m/s^2, the table top at z = 0 with
the objects around the origin. The rig is a camera + IMU: the body frame ``b``
is the IMU's; the camera ``c`` (OpenCV optical frame) is fixed to it by the
extrinsic ``T_bc`` (camera -> IMU body).

The body position is an orbit around a wandering look-at target,
``p_b = target + [rho cos(theta), rho sin(theta), h]``, with ``rho``, ``theta``,
``h`` and the target each a sum of sinusoids, so position, velocity and
acceleration are exact closed forms. The camera looks at the target (with a
roll wobble); its angular velocity is the closed-form derivative of that
look-at rotation. The IMU samples are therefore exact, not finite differences.

A held object (:class:`ObjectTrajectory`, :func:`random_object_trajectory`) moves
in the world with the same sums of sinusoids: lifted off its resting pose, its
position wanders ~10-15 cm and it turns by a rotation vector (world frame,
about the object's origin) of up to ~20-45 degrees over 10 s, never below the
table top nor into the objects it is lifted over. The rig's IMU does not see it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "GRAVITY",
    "HELD_PROFILES",
    "MOTION_PROFILES",
    "HeldProfile",
    "MotionProfile",
    "ObjectTrajectory",
    "RigState",
    "Sinusoids",
    "Trajectory",
    "default_extrinsic",
    "random_object_trajectory",
    "random_trajectory",
]

GRAVITY = np.array([0.0, 0.0, -9.81])  # world frame, m/s^2


@dataclass(frozen=True)
class Sinusoids:
    """``f(t) = c + v t + sum_i a_i sin(2 pi f_i t + phi_i)`` with exact derivatives."""

    c: float
    v: float
    amp: np.ndarray
    freq: np.ndarray  # Hz
    phase: np.ndarray  # rad

    def eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f, f', f'') at times ``t`` (seconds)."""
        t = np.asarray(t, dtype=np.float64)[..., None]
        w = 2 * np.pi * self.freq
        arg = w * t + self.phase
        s, co = np.sin(arg), np.cos(arg)
        f = self.c + self.v * t[..., 0] + (self.amp * s).sum(-1)
        df = self.v + (self.amp * w * co).sum(-1)
        ddf = -(self.amp * w * w * s).sum(-1)
        return f, df, ddf


@dataclass(frozen=True)
class MotionProfile:
    """How a person moves the rig; amplitudes in metres / radians, rates in Hz."""

    name: str
    orbit_rate: float  # mean angular rate of the orbit, rad/s
    orbit_wobble: float  # rad, amplitude of the orbit angle's sinusoids
    rho_amp: float  # m, horizontal distance amplitude
    h_amp: float  # m, height amplitude
    target_amp: float  # m, look-at target wander
    roll_amp: float  # rad
    freq_lo: float  # Hz
    freq_hi: float  # Hz
    shake_amp: float  # m, high-frequency hand shake on the position
    shake_freq: float  # Hz


MOTION_PROFILES: dict[str, MotionProfile] = {
    # A person walking slowly around a table with the rig: ~0.1-0.2 rad/s.
    "calm": MotionProfile("calm", 0.12, 0.15, 0.06, 0.04, 0.02, 0.03, 0.04, 0.25, 0.001, 2.0),
    # Quicker swings and approaches, shaky hands: ~0.3-0.5 rad/s typical, peaks
    # above 1 rad/s and a few m/s^2. At 25 Hz this is where the paper's loss
    # criterion (1 cm / 10 deg mean predicted motion per frame) starts to bite.
    "aggressive": MotionProfile(
        "aggressive", 0.3, 0.35, 0.12, 0.08, 0.04, 0.1, 0.1, 0.5, 0.002, 3.0
    ),
}


@dataclass(frozen=True)
class HeldProfile:
    """How a hand moves a held object; amplitudes in metres / radians, rates in Hz.

    ``trans_amp`` bounds each horizontal axis's wander, ``lift_amp`` the vertical
    bob, ``rot_amp`` each rotation-vector component; ``lift`` is the range of the
    height above its resting pose it is held at (more where it must clear the
    objects under it).
    """

    name: str
    trans_amp: float  # m
    lift_amp: float  # m
    rot_amp: float  # rad
    freq_lo: float  # Hz
    freq_hi: float  # Hz
    lift: tuple[float, float]  # m
    shake_amp: float  # m
    shake_freq: float  # Hz


HELD_PROFILES: dict[str, HeldProfile] = {
    # Turning an object over slowly to look at it: peaks ~0.03-0.05 m/s and
    # ~0.2-0.4 rad/s, 8-12 cm of travel, turned by up to 17-35 deg (10 s).
    "calm": HeldProfile("calm", 0.06, 0.02, 0.4, 0.05, 0.15, (0.03, 0.06), 0.0005, 2.0),
    # Waving it around: peaks ~0.08-0.15 m/s and ~0.5-1.1 rad/s, 12-16 cm of
    # travel, turned by up to 36-47 deg (10 s).
    "aggressive": HeldProfile("aggressive", 0.08, 0.03, 0.55, 0.1, 0.3, (0.04, 0.08),
                              0.001, 3.0),
}


@dataclass(frozen=True)
class RigState:
    """The rig at times ``t`` (N,): everything in the world frame unless named.

    ``R_wb`` (N,3,3), ``p_wb`` (N,3) m, ``v_wb`` (N,3) m/s, ``a_wb`` (N,3) m/s^2
    (kinematic, without gravity), ``omega_b`` (N,3) rad/s in the body frame.
    """

    t: np.ndarray
    R_wb: np.ndarray
    p_wb: np.ndarray
    v_wb: np.ndarray
    a_wb: np.ndarray
    omega_b: np.ndarray

    def T_wb(self, i: int) -> np.ndarray:
        """4x4 body -> world pose of sample ``i``."""
        T = np.eye(4)
        T[:3, :3] = self.R_wb[i]
        T[:3, 3] = self.p_wb[i]
        return T


def default_extrinsic() -> np.ndarray:
    """``T_bc``, camera -> IMU body: the IMU sits 3 cm below and 1 cm behind the
    lens, with its axes as a drone's (x forward, y left, z up) while the camera
    is the optical frame (x right, y down, z forward)."""
    R_bc = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = R_bc
    T[:3, 3] = [-0.01, 0.0, -0.03]  # camera origin in body coordinates
    return T


def _normalize(a: np.ndarray, da: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``n = a / |a|`` and its derivative ``(I - n n^T) a' / |a|`` (row-wise)."""
    norm = np.linalg.norm(a, axis=-1, keepdims=True)
    n = a / norm
    dn = (da - n * (n * da).sum(-1, keepdims=True)) / norm
    return n, dn


@dataclass(frozen=True)
class Trajectory:
    """A rig trajectory; sample it with :meth:`state` at any times."""

    rho: Sinusoids
    theta: Sinusoids
    h: Sinusoids
    target: tuple[Sinusoids, Sinusoids, Sinusoids]
    roll: Sinusoids
    T_bc: np.ndarray

    def state(self, t: np.ndarray) -> RigState:
        """Exact pose, velocities and accelerations at times ``t`` (seconds)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        rho, drho, ddrho = self.rho.eval(t)
        th, dth, ddth = self.theta.eval(t)
        h, dh, ddh = self.h.eval(t)
        tg = np.stack([s.eval(t) for s in self.target], axis=-1)  # (3 derivs, N, 3)
        c, s = np.cos(th), np.sin(th)
        off = np.stack([rho * c, rho * s, h], -1)
        doff = np.stack([drho * c - rho * s * dth, drho * s + rho * c * dth, dh], -1)
        ddoff = np.stack(
            [
                ddrho * c - 2 * drho * s * dth - rho * c * dth**2 - rho * s * ddth,
                ddrho * s + 2 * drho * c * dth - rho * s * dth**2 + rho * c * ddth,
                ddh,
            ],
            -1,
        )
        p, v, a = tg[0] + off, tg[1] + doff, tg[2] + ddoff

        # The camera looks from p at the target: z forward, x right, y down.
        up = np.array([0.0, 0.0, 1.0])
        z, dz = _normalize(-off, -doff)
        x, dx = _normalize(np.cross(z, up), np.cross(dz, up))
        y = np.cross(z, x)
        dy = np.cross(dz, x) + np.cross(z, dx)
        R_look = np.stack([x, y, z], axis=-1)  # columns are the camera axes in world
        dR_look = np.stack([dx, dy, dz], axis=-1)
        # angular velocity in the look-at camera frame: [w]x = R^T R'
        W = np.einsum("nji,njk->nik", R_look, dR_look)
        w_look = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
        # roll about the optical axis: R_wc = R_look Rz(psi)
        psi, dpsi, _ = self.roll.eval(t)
        Rz = Rotation.from_euler("z", psi[:, None]).as_matrix()
        R_wc = R_look @ Rz
        w_c = np.einsum("nji,nj->ni", Rz, w_look) + np.stack(
            [np.zeros_like(dpsi), np.zeros_like(dpsi), dpsi], -1
        )
        R_bc = self.T_bc[:3, :3]
        R_wb = R_wc @ R_bc.T
        w_b = w_c @ R_bc.T
        # p is the body (IMU) position: the IMU's own acceleration is exact.
        return RigState(t, R_wb, p, v, a, w_b)

    def T_wc(self, t: float) -> np.ndarray:
        """4x4 camera -> world pose at time ``t``."""
        st = self.state(np.array([t]))
        return st.T_wb(0) @ self.T_bc


def _sines(
    rng: np.random.Generator, c: float, amp: float, lo: float, hi: float, n: int = 3,
    v: float = 0.0,
) -> Sinusoids:
    # amplitudes split so that the sum never exceeds `amp`
    a = rng.dirichlet(np.ones(n)) * amp
    return Sinusoids(c, v, a, rng.uniform(lo, hi, n), rng.uniform(0, 2 * np.pi, n))


def random_trajectory(
    rng: np.random.Generator,
    profile: MotionProfile | str = "calm",
    T_bc: np.ndarray | None = None,
    distance: tuple[float, float] = (0.4, 1.2),
    target_centre: tuple[float, float, float] = (0.0, 0.0, 0.05),
) -> Trajectory:
    """A random trajectory whose camera stays ``distance`` (m) from the target.

    The look-at target wanders around ``target_centre`` (world, m).

    Horizontal distance ``rho`` and height ``h`` are drawn so that
    ``sqrt(rho^2 + h^2)`` stays inside ``distance`` for every t.
    """
    prof = MOTION_PROFILES[profile] if isinstance(profile, str) else profile
    d_lo, d_hi = distance
    # elevation between ~25 and ~55 degrees: looking down at a table
    h_mean = rng.uniform(0.35, 0.5) * (d_lo + d_hi) / 2
    h_lo, h_hi = h_mean - prof.h_amp, h_mean + prof.h_amp
    rho_lo = np.sqrt(max(d_lo**2 - h_lo**2, 0.0)) + prof.rho_amp + 0.01
    rho_hi = np.sqrt(d_hi**2 - h_hi**2) - prof.rho_amp - prof.target_amp - 0.01
    if rho_hi < rho_lo:
        raise ValueError(f"distance range {distance} too narrow for profile {prof.name}")
    rho_mean = rng.uniform(rho_lo, rho_hi)
    direction = rng.choice([-1.0, 1.0])
    shake = lambda: _sines(rng, 0.0, prof.shake_amp, prof.shake_freq * 0.7, prof.shake_freq)  # noqa: E731
    tgt = tuple(
        Sinusoids(
            c, 0.0,
            np.concatenate([s1.amp, s2.amp]), np.concatenate([s1.freq, s2.freq]),
            np.concatenate([s1.phase, s2.phase]),
        )
        for c, s1, s2 in (
            (target_centre[0], _sines(rng, 0, prof.target_amp, prof.freq_lo, prof.freq_hi),
             shake()),
            (target_centre[1], _sines(rng, 0, prof.target_amp, prof.freq_lo, prof.freq_hi),
             shake()),
            (target_centre[2], _sines(rng, 0, prof.target_amp / 2, prof.freq_lo, prof.freq_hi),
             shake()),
        )
    )
    return Trajectory(
        rho=_sines(rng, rho_mean, prof.rho_amp, prof.freq_lo, prof.freq_hi),
        theta=_sines(rng, rng.uniform(0, 2 * np.pi), prof.orbit_wobble, prof.freq_lo,
                     prof.freq_hi, v=direction * prof.orbit_rate),
        h=_sines(rng, h_mean, prof.h_amp, prof.freq_lo, prof.freq_hi),
        target=tgt,  # type: ignore[arg-type]
        roll=_sines(rng, 0.0, prof.roll_amp, prof.freq_lo, prof.freq_hi),
        T_bc=default_extrinsic() if T_bc is None else np.asarray(T_bc, dtype=np.float64),
    )


@dataclass(frozen=True)
class ObjectTrajectory:
    """A held object's world pose over time: ``T_wo(t)`` (object -> world).

    ``R_wo(t) = exp([rotvec(t)]x) R_wo0`` and ``p_wo(t) = p_wo0 + offset(t)``,
    each component a :class:`Sinusoids` (``offset`` includes the lift).
    """

    T_wo0: np.ndarray
    offset: tuple[Sinusoids, Sinusoids, Sinusoids]
    rotvec: tuple[Sinusoids, Sinusoids, Sinusoids]

    def poses(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) object -> world poses at times ``t`` (seconds)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        r = np.stack([s.eval(t)[0] for s in self.rotvec], -1)
        off = np.stack([s.eval(t)[0] for s in self.offset], -1)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = Rotation.from_rotvec(r).as_matrix() @ self.T_wo0[:3, :3]
        T[:, :3, 3] = self.T_wo0[:3, 3] + off
        return T

    def T_wo(self, t: float) -> np.ndarray:
        """4x4 object -> world pose at time ``t``."""
        return self.poses(np.array([t]))[0]


def _bottom(T: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Lowest world z of the bounding boxes of ``extent`` at poses ``T`` (N,4,4)."""
    return T[:, 2, 3] - (np.abs(T[:, 2, :3]) * extent).sum(-1) / 2


def random_object_trajectory(
    rng: np.random.Generator,
    T_wo0: np.ndarray,
    extent: np.ndarray,
    profile: HeldProfile | str = "calm",
    duration: float = 10.0,
    obstacles: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    clearance: float = 0.01,
    max_shift: float = 0.0,
) -> ObjectTrajectory:
    """A held object's random trajectory from its resting pose ``T_wo0`` (bounding
    box ``extent``, m) over ``[0, duration]`` s.

    It is lifted (``profile.lift`` plus whatever it takes) so that its bounding box
    stays ``clearance`` above the table top (z = 0) and above the boxes of the
    ``obstacles`` ((T_wo, extent) pairs: the other objects) it passes over. Where
    that takes more than the profile's lift, its path moves up to ``max_shift`` m
    aside (away from the obstacles' centre) if that keeps it lower: a camera that
    looks at the table loses an object held high. Deterministic for ``rng``.
    """
    prof = HELD_PROFILES[profile] if isinstance(profile, str) else profile
    extent = np.asarray(extent, dtype=np.float64)

    def axis(amp: float, shake: float) -> Sinusoids:
        a = _sines(rng, 0.0, amp, prof.freq_lo, prof.freq_hi)
        b = _sines(rng, 0.0, shake, prof.shake_freq * 0.7, prof.shake_freq)
        return Sinusoids(0.0, 0.0, np.concatenate([a.amp, b.amp]),
                         np.concatenate([a.freq, b.freq]), np.concatenate([a.phase, b.phase]))

    ox, oy, oz = (axis(prof.trans_amp, prof.shake_amp), axis(prof.trans_amp, prof.shake_amp),
                  axis(prof.lift_amp, prof.shake_amp))
    rot = tuple(_sines(rng, 0.0, prof.rot_amp, prof.freq_lo, prof.freq_hi) for _ in range(3))
    lift = rng.uniform(*prof.lift)
    away = rng.uniform(0, 2 * np.pi)  # which way to move aside, when nothing tells
    T_wo0 = np.asarray(T_wo0, dtype=np.float64)
    t = np.linspace(0.0, duration, max(int(duration * 100), 2) + 1)
    reach = np.linalg.norm(extent) / 2  # horizontal radius, however it is turned
    boxes = []  # (xy, footprint radius, top z) of the obstacles
    for T_j, e_j in obstacles:
        e_j = np.asarray(e_j, dtype=np.float64)
        boxes.append((T_j[:2, 3], np.linalg.norm(e_j * (1 - np.abs(T_j[2, :3]))) / 2,
                      T_j[2, 3] + (np.abs(T_j[2, :3]) * e_j).sum() / 2))
    if boxes:  # aside = away from the obstacles' centre
        d = T_wo0[:2, 3] - np.mean([b[0] for b in boxes], axis=0)
        if np.linalg.norm(d) > 1e-3:
            away = float(np.arctan2(d[1], d[0]))
    aside = np.array([np.cos(away), np.sin(away)])

    def needed_lift(shift: float) -> float:
        """The least lift that keeps it clear when held ``shift`` m aside,
        checked densely over the whole recording."""
        probe = ObjectTrajectory(T_wo0, (ox, oy, oz), rot)  # type: ignore[arg-type]
        T = probe.poses(t)
        xy = T[:, :2, 3] + shift * aside
        need = np.full(len(t), clearance)  # the lowest its bottom may go, z
        for q, r_j, top in boxes:
            over = np.linalg.norm(xy - q, axis=-1) < reach + r_j + clearance
            need = np.where(over, np.maximum(need, top + clearance), need)
        return float((need - _bottom(T, extent)).max())

    # The least horizontal shift aside (up to max_shift, in 1 cm steps) that needs
    # no more than the profile's lift, else the shift that needs the least lift.
    shifts = np.arange(0.0, max_shift + 1e-9, 0.01)
    lifts = [needed_lift(x) for x in shifts]
    ok = [i for i, x in enumerate(lifts) if x <= prof.lift[1]]
    shift = float(shifts[ok[0] if ok else int(np.argmin(lifts))])
    lift = max(lift, needed_lift(shift))
    ox = Sinusoids(shift * aside[0], 0.0, ox.amp, ox.freq, ox.phase)
    oy = Sinusoids(shift * aside[1], 0.0, oy.amp, oy.freq, oy.phase)
    oz = Sinusoids(lift, 0.0, oz.amp, oz.freq, oz.phase)
    return ObjectTrajectory(T_wo0, (ox, oy, oz), rot)  # type: ignore[arg-type]
