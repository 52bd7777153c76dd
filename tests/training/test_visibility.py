"""The visibility head's training and its figures (no rendering: random crops)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vipose.service.vision import network
from vipose.training.loop import train_visibility, visibility_metrics


def test_visibility_metrics_by_hand():
    got = visibility_metrics(np.array([0.1, 0.5, 0.2, 0.9]), np.array([0.0, 0.1, 0.6, 1.0]))
    assert got["mae"] == pytest.approx((0.1 + 0.4 + 0.4 + 0.1) / 4)
    # truly under 25 %: #0, #1; predicted under: #0, #2 -> one hit of two each way
    assert got["low_recall"] == pytest.approx(0.5) and got["low_precision"] == pytest.approx(0.5)
    assert got["low_share"] == pytest.approx(0.5)
    none_low = visibility_metrics(np.array([0.9]), np.array([0.8]))
    assert none_low["low_recall"] is None and none_low["low_precision"] is None  # undefined


def _batches(cfg: network.NetConfig, n: int = 8):
    """Endless batches whose visible share is what the crop's mean brightness says."""
    rng = np.random.default_rng(0)
    while True:
        share = rng.uniform(0, 1, n).astype(np.float32)
        img = (rng.uniform(0, 1, (n, cfg.in_h, cfg.in_w, 3)) * 255 * share[:, None, None, None])
        yield {"img_t": img.astype(np.uint8), "img_r": np.zeros_like(img, np.uint8),
               "label": np.zeros((n, 6), np.float32), "visible_fraction": share}


def test_train_visibility_moves_the_head_only_and_learns():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = network.lite_config(in_h=48, in_w=64, imu_len=50)
    base = network.VIPoseNet(cfg).eval()
    with pytest.raises(ValueError, match="no visibility head"):
        train_visibility(base, _batches(cfg), torch.device("cpu"), 0.01)
    model = network.add_visibility_head(base, seed=1)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fixed = next(_batches(cfg, 32))

    def bce() -> float:
        a = torch.from_numpy(fixed["img_t"]).permute(0, 3, 1, 2).float()
        r = torch.from_numpy(fixed["img_r"]).permute(0, 3, 1, 2).float()
        with torch.no_grad():
            p = model(a, r)[:, 6]
        return float(torch.nn.functional.binary_cross_entropy(
            p, torch.from_numpy(fixed["visible_fraction"])))

    loss0 = bce()
    rep = train_visibility(model, _batches(cfg), torch.device("cpu"), 5.0, lr=3e-3,
                           max_samples=8 * 60)
    after = model.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("head_vis.") for k in moved)
    model.eval()
    assert rep["steps"] == 60 and bce() < loss0 - 0.01
    assert all(p.requires_grad for p in model.parameters())  # given back as found
