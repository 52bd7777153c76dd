"""Synthetic IMU samples from a rig trajectory, with a real drone IMU's noise.

Accelerometer: specific force in the body (IMU) frame, gravity included,
``f_b = R_wb^T (a_w - g_w)`` (a rig at rest reads +9.81 on its up axis).
Gyroscope: body angular rate ``omega_b`` (rad/s). Each gets continuous-time
white noise (density ``sigma``, per-sample std ``sigma * sqrt(rate)``) and a
bias random walk (density ``sigma_b``, per-step std ``sigma_b * sqrt(dt)``), as
Kalibr models them. Defaults are EuRoC MAV's ADIS16448 figures.

Orientation: what the device's own attitude filter reports, ``q_wb`` (xyzw) in
the gravity-aligned world frame, with a small white error and a slow heading
drift (a magnetometer-free filter cannot observe yaw).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vipose.datagen.trajectory import GRAVITY, Trajectory
from vipose.protocol.poses import quat_normalize

__all__ = ["EUROC_ADIS16448", "ImuNoise", "ImuSamples", "synthesize_imu"]


@dataclass(frozen=True)
class ImuNoise:
    """IMU noise densities (Kalibr names and units) and attitude-filter error."""

    gyro_noise_density: float = 1.6968e-4  # rad/s/sqrt(Hz)
    gyro_random_walk: float = 1.9393e-5  # rad/s^2/sqrt(Hz)
    accel_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    accel_random_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)
    orientation_noise: float = np.deg2rad(0.1)  # rad, white, per axis
    heading_drift: float = np.deg2rad(0.5)  # rad/sqrt(s), yaw random walk

    def as_dict(self) -> dict[str, float]:
        """Plain dict (for recording metadata)."""
        return {k: float(v) for k, v in asdict(self).items()}


EUROC_ADIS16448 = ImuNoise()
NOISE_FREE = ImuNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ImuSamples:
    """``stamp_ns`` (N,) int64, ``accel``/``gyro`` (N,3) float64 body frame,
    ``orientation`` (N,4) xyzw body -> world."""

    stamp_ns: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    orientation: np.ndarray


def synthesize_imu(
    traj: Trajectory,
    t0: float,
    duration: float,
    rate: float = 200.0,
    noise: ImuNoise = EUROC_ADIS16448,
    rng: np.random.Generator | None = None,
    stamp0_ns: int = 0,
) -> ImuSamples:
    """IMU samples at ``rate`` Hz over ``[t0, t0 + duration]`` (trajectory time, s).

    Stamps are ``stamp0_ns + round((t - t0) * 1e9)``.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    n = int(np.floor(duration * rate + 1e-9)) + 1
    t = t0 + np.arange(n) / rate
    st = traj.state(t)
    dt = 1.0 / rate
    f_b = np.einsum("nji,nj->ni", st.R_wb, st.a_wb - GRAVITY)
    w_b = st.omega_b.copy()

    def walk(density: float) -> np.ndarray:
        steps = rng.normal(0.0, density * np.sqrt(dt), (n, 3))
        return np.cumsum(steps, axis=0) + rng.normal(0.0, density * 10, 3)  # turn-on bias

    accel = f_b + walk(noise.accel_random_walk) + rng.normal(
        0.0, noise.accel_noise_density * np.sqrt(rate), (n, 3))
    gyro = w_b + walk(noise.gyro_random_walk) + rng.normal(
        0.0, noise.gyro_noise_density * np.sqrt(rate), (n, 3))

    yaw = np.cumsum(rng.normal(0.0, noise.heading_drift * np.sqrt(dt), n))
    err = rng.normal(0.0, noise.orientation_noise, (n, 3))
    err[:, 2] += yaw  # world z is up: heading drift is about world z
    R_err = Rotation.from_rotvec(err).as_matrix()
    q = quat_normalize(Rotation.from_matrix(R_err @ st.R_wb).as_quat())  # xyzw, w >= 0
    stamps = stamp0_ns + np.round((t - t0) * 1e9).astype(np.int64)
    return ImuSamples(stamps, accel, gyro, q)
