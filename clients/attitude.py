"""A gravity-aligned attitude for IMUs that report none (EuRoC, bare accel + gyro CSVs).

The service rotates every IMU sample into a gravity-aligned world frame with
the sample's ``orientation`` (``q_wb``: body -> world, xyzw; world z up,
against gravity; heading arbitrary): see ``service/vision/imu_window.py``. A
device without its own attitude filter has no such quaternion, and the
identity would be wrong for any rig not held level (EuRoC's IMU has x up). So
this module makes one:

1. **Start**: the mean of the first ``init_samples`` accelerometer samples is
   taken as "up" in the body frame (a rig at rest measures the specific force
   +g, pointing up); ``q_wb`` starts as the smallest rotation taking it to world
   +z. Heading starts at 0 (the world's x/y follow the body's initial heading);
   it is never observed and drifts with the gyro bias, which the service
   tolerates (its windows are heading-agnostic).
2. **Propagate**: ``q <- q ⊗ exp(ω dt / 2)`` with the body-frame gyro rate,
   averaged over each sample interval (trapezoid); gaps longer than
   ``max_gap_s`` are not integrated across (the attitude holds).
3. **Correct tilt** (a Mahony-style complementary filter, no bias state): while
   ``| |a| - g |`` is below ``accel_gate`` * g, the rate gets ``kp * (â × v)``,
   where ``â`` is the measured up direction and ``v = R_wbᵀ e_z`` the
   predicted one. With ``kp = 0.1`` 1/s the tilt follows the accelerometer with
   a ~10 s time constant: slow enough that hand-held motion (linear
   acceleration) averages out, fast enough that a gyro bias of 2 mrad/s leaves
   only ~1 degree of tilt error instead of a drift without bound.
   ``kp = 0`` gives pure gyro integration.

Units: stamps integer nanoseconds, gyro rad/s, accel m/s^2 (gravity included),
quaternions xyzw (unit, w >= 0 sign not enforced along the way).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["GravityAttitude", "gravity_attitude", "quat_from_up"]

STANDARD_GRAVITY = 9.80665  # m/s^2


def quat_from_up(up_body: np.ndarray) -> np.ndarray:
    """``q_wb`` (xyzw) of the smallest rotation taking the body vector ``up_body`` to +z."""
    u = np.asarray(up_body, dtype=np.float64).reshape(3)
    n = np.linalg.norm(u)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"cannot find 'up' from a zero or non-finite vector {u.tolist()}")
    u = u / n
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c < -1.0 + 1e-12:  # upside down: any horizontal axis, here x
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = np.cross(u, z)
    # half-angle formula without trig: q = [axis, 1 + c] normalised
    q = np.array([axis[0], axis[1], axis[2], 1.0 + c])
    return q / np.linalg.norm(q)


class GravityAttitude:
    """Streaming gravity-aligned attitude ``q_wb`` from accel + gyro (module docstring).

    Feed samples in time order with :meth:`update`; it returns one quaternion per
    sample. The first call initialises from its first ``init_samples`` samples.
    """

    def __init__(
        self,
        *,
        init_samples: int = 20,
        kp: float = 0.1,
        accel_gate: float = 0.2,
        gravity: float = STANDARD_GRAVITY,
        max_gap_s: float = 0.1,
    ) -> None:
        """
        Args:
            init_samples: accelerometer samples averaged for the initial "up"
                (20 = 0.1 s at 200 Hz: the rig should be still then).
            kp: tilt-correction gain, 1/s (0: gyro only).
            accel_gate: correct only while ``| |a| - g | < accel_gate * g``.
            gravity: local gravity magnitude, m/s^2.
            max_gap_s: longest interval integrated, seconds.
        """
        if init_samples < 1:
            raise ValueError("init_samples must be >= 1")
        self.init_samples = int(init_samples)
        self.kp = float(kp)
        self.accel_gate = float(accel_gate)
        self.gravity = float(gravity)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self._q: list[float] | None = None  # x, y, z, w
        self._last: tuple[int, float, float, float] | None = None  # stamp, gyro of last sample

    @property
    def initialised(self) -> bool:
        """True once the first samples have set the initial attitude."""
        return self._q is not None

    def update(self, stamp_ns: np.ndarray, accel: np.ndarray, gyro: np.ndarray) -> np.ndarray:
        """Attitudes of ``N`` new samples.

        Args:
            stamp_ns: int [N] sample times, ns, increasing (a sample not after
                the previous one is given the previous attitude).
            accel: float [N, 3] specific force in the body frame, m/s^2.
            gyro: float [N, 3] angular velocity in the body frame, rad/s.

        Returns:
            float64 [N, 4] ``q_wb`` (xyzw, unit).
        """
        st = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
        a = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
        g = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
        if not len(st) == len(a) == len(g):
            raise ValueError(f"stamp_ns, accel and gyro need the same N: {len(st)}, "
                             f"{len(a)}, {len(g)}")
        out = np.empty((len(st), 4))
        if len(st) == 0:
            return out
        if self._q is None:
            self._q = [float(v) for v in quat_from_up(a[: self.init_samples].mean(axis=0))]
        qx, qy, qz, qw = self._q
        kp, g0, gate = self.kp, self.gravity, self.accel_gate * self.gravity
        # Plain floats in the loop: ~10x faster than per-sample numpy calls.
        for k in range(len(st)):
            t = int(st[k])
            wx, wy, wz = (float(v) for v in g[k])
            if self._last is not None:
                t0, px, py, pz = self._last
                dt_ns = t - t0
                if 0 < dt_ns <= self.max_gap_ns:
                    dt = dt_ns * 1e-9
                    rx, ry, rz = 0.5 * (px + wx), 0.5 * (py + wy), 0.5 * (pz + wz)
                    ax, ay, az = (float(v) for v in a[k])
                    na = math.sqrt(ax * ax + ay * ay + az * az)
                    if kp > 0 and na > 0 and abs(na - g0) < gate:
                        # v = R^T e_z = third row of R(q): the predicted up in the body
                        vx = 2 * (qx * qz - qw * qy)
                        vy = 2 * (qy * qz + qw * qx)
                        vz = 1 - 2 * (qx * qx + qy * qy)
                        ax, ay, az = ax / na, ay / na, az / na
                        rx += kp * (ay * vz - az * vy)
                        ry += kp * (az * vx - ax * vz)
                        rz += kp * (ax * vy - ay * vx)
                    th = math.sqrt(rx * rx + ry * ry + rz * rz) * dt
                    if th > 0:
                        s = math.sin(th / 2) / (th / dt)
                        dx, dy, dz, dw = rx * s, ry * s, rz * s, math.cos(th / 2)
                        qx, qy, qz, qw = (
                            qw * dx + qx * dw + qy * dz - qz * dy,
                            qw * dy - qx * dz + qy * dw + qz * dx,
                            qw * dz + qx * dy - qy * dx + qz * dw,
                            qw * dw - qx * dx - qy * dy - qz * dz,
                        )
                        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
                        qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
            if self._last is None or t > self._last[0]:
                self._last = (t, wx, wy, wz)
            out[k] = (qx, qy, qz, qw)
        self._q = [qx, qy, qz, qw]
        return out


def gravity_attitude(
    stamp_ns: np.ndarray, accel: np.ndarray, gyro: np.ndarray, **kwargs: float
) -> np.ndarray:
    """``q_wb`` [N, 4] for a whole recording at once (:class:`GravityAttitude` options)."""
    return GravityAttitude(**kwargs).update(stamp_ns, accel, gyro)  # type: ignore[arg-type]
