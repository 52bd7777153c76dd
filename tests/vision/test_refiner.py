"""NetworkPredictor: the traced forward equals the eager one; bad shapes refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vipose.service.vision import network
from vipose.service.vision.refiner import NetworkPredictor


@pytest.fixture(scope="module")
def model() -> network.VIPoseNet:
    torch.manual_seed(0)
    cfg = network.lite_config(in_h=48, in_w=64, imu_len=50)
    return network.fold_batchnorm(network.VIPoseNet(cfg).eval())


def _inputs(cfg: network.NetConfig, b: int, seed: int):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
    ren = rng.integers(0, 256, (b, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
    imu = rng.standard_normal((b, 6, cfg.imu_len)).astype(np.float32)
    return img, ren, imu


@pytest.mark.parametrize("use_imu", [True, False])
def test_traced_equals_eager_at_every_batch_size(model, use_imu):
    eager = NetworkPredictor(model, use_imu=use_imu, trace=False)
    traced = NetworkPredictor(model, use_imu=use_imu, trace=True)
    traced.prepare()
    assert traced.traced and not eager.traced
    for b in (1, 4):  # neither is the batch size the trace was made at (2)
        img, ren, imu = _inputs(model.cfg, b, seed=b)
        a, t = eager(img, ren, imu), traced(img, ren, imu)
        assert t.shape == (b, 6)
        np.testing.assert_allclose(t, a, atol=1e-5)
        assert np.abs(a).max() > 0  # not a trivially equal zero output


def test_shapes_are_checked_before_the_traced_graph(model):
    p = NetworkPredictor(model)
    img, ren, imu = _inputs(model.cfg, 2, seed=0)
    with pytest.raises(ValueError, match="images must be"):
        p(img[:, :-1], ren[:, :-1], imu)
    with pytest.raises(ValueError, match="imu must be"):
        p(img, ren, imu[:1])


def test_a_trace_that_fails_falls_back_to_eager(model, monkeypatch, caplog):
    def broken(*_a, **_k):
        raise RuntimeError("no tracing today")

    monkeypatch.setattr(torch.jit, "trace", broken)
    p = NetworkPredictor(model)
    img, ren, imu = _inputs(model.cfg, 1, seed=3)
    out = p(img, ren, imu)
    assert not p.traced and "eager forward" in caplog.text
    np.testing.assert_allclose(out, NetworkPredictor(model, trace=False)(img, ren, imu))
