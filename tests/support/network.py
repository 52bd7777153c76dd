"""A small BN-folded network and random crops, for the predictor's tests."""

from __future__ import annotations

import numpy as np
import torch

from vipose.service.vision import network


def small_model() -> network.VIPoseNet:
    """The lite preset at 48x64 with a 50-sample IMU window, seeded, BN folded."""
    torch.manual_seed(0)
    cfg = network.lite_config(in_h=48, in_w=64, imu_len=50)
    return network.fold_batchnorm(network.VIPoseNet(cfg).eval())


def crops(cfg: network.NetConfig, b: int, seed: int):
    """``b`` random (camera crop, render, IMU window) triples for ``cfg``: uint8
    (b, H, W, 3) twice and float32 (b, 6, K)."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
    ren = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
    imu = rng.standard_normal((b, 6, cfg.imu_len)).astype(np.float32)
    return img, ren, imu
