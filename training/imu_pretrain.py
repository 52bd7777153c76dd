"""Pre-training the inertial branch without RoNIN's weights (none can be downloaded).

RoNIN trains its 1D ResNet to regress the average velocity over an IMU window
in a heading-agnostic, gravity-aligned frame. We do the same on synthetic IMU
windows from the project's own hand-held trajectories (no rendering: thousands
of windows per second): input the (6, K) gravity-aligned window with
EuRoC-grade noise and the attitude filter's errors, target the rig's mean
velocity over the window (m/s, world frame). A linear head on the branch's
features is trained with it and thrown away; stage 2 starts from the branch.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from vipose.datagen.imu_synth import synthesize_imu
from vipose.datagen.trajectory import MOTION_PROFILES, random_trajectory
from vipose.service.vision import imu_window as imuw
from vipose.service.vision.network import VIPoseNet

log = logging.getLogger("vipose.train.imu")

__all__ = ["ImuWindowSource", "pretrain_inertial"]


class ImuWindowSource:
    """Random (window (6, K), mean velocity (3,)) pairs from random trajectories."""

    def __init__(self, seed: int, k: int = 200, rate: float = 200.0, seconds: float = 60.0,
                 n_trajectories: int = 8) -> None:
        rng = np.random.default_rng(seed)
        self.k, self.rate = k, rate
        self.windows: list[tuple[np.ndarray, np.ndarray]] = []
        profiles = tuple(MOTION_PROFILES)
        for i in range(n_trajectories):
            traj = random_trajectory(rng, profiles[i % len(profiles)])
            imu = synthesize_imu(traj, 0.0, seconds, rate, rng=rng)
            six = imuw.gravity_aligned(imu.accel, imu.gyro, imu.orientation)
            v = traj.state(imu.stamp_ns / 1e9).v_wb
            self.windows.append((six.astype(np.float32), v.astype(np.float32)))
        self.rng = rng

    def batch(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 6, K) windows and (n, 3) mean velocities over them."""
        xs, ys = [], []
        for _ in range(n):
            six, v = self.windows[self.rng.integers(len(self.windows))]
            s = int(self.rng.integers(0, len(six) - self.k))
            xs.append(six[s:s + self.k].T)
            ys.append(v[s:s + self.k].mean(axis=0))
        return np.stack(xs), np.stack(ys)


def pretrain_inertial(model: VIPoseNet, minutes: float, seed: int = 0, batch: int = 64,
                      lr: float = 1e-3, device: torch.device | str = "cpu") -> dict[str, float]:
    """Train ``model.inertial`` (+ a throw-away linear head) for ``minutes``.

    Returns the mean velocity error (m/s) on held-out windows before and after,
    and the error of always predicting the mean (the floor to beat).
    """
    dev = torch.device(device)
    train = ImuWindowSource(seed)
    val_x, val_y = ImuWindowSource(seed + 7919, n_trajectories=4).batch(512)
    head = torch.nn.Linear(model.cfg.inertial_dim, 3).to(dev)
    params = list(model.inertial.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    vx = torch.from_numpy(val_x).to(dev)
    vy = torch.from_numpy(val_y).to(dev)

    def val_err() -> float:
        model.inertial.eval()
        with torch.no_grad():
            e = (head(model.inertial(vx)) - vy).norm(dim=1).mean()
        model.inertial.train()
        return float(e)

    before = val_err()
    t0, steps = time.monotonic(), 0
    model.inertial.train()
    while time.monotonic() - t0 < 60 * minutes:
        x, y = train.batch(batch)
        pred = head(model.inertial(torch.from_numpy(x).to(dev)))
        loss = (pred - torch.from_numpy(y).to(dev)).norm(dim=1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        steps += 1
        if steps % 200 == 0:
            log.info("inertial pre-training step %d: loss %.4f m/s", steps, float(loss))
    after = val_err()
    floor = float((vy - vy.mean(0)).norm(dim=1).mean())
    log.info("inertial pre-training: %d steps, val mean velocity error %.3f -> %.3f m/s "
             "(predict-the-mean %.3f)", steps, before, after, floor)
    return {"steps": steps, "val_err_before": before, "val_err_after": after,
            "val_err_mean_predictor": floor}
