"""NetworkPredictor: the traced forward equals the eager one; bad shapes refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.support.network import crops as _inputs
from tests.support.network import small_model
from vipose.service.vision import network
from vipose.service.vision.precision import fast_bfloat16, resolve_precision
from vipose.service.vision.refiner import NetworkPredictor as _Predictor


def NetworkPredictor(*args, **kwargs) -> _Predictor:  # noqa: N802 (the torch path's tests)
    """The predictor on the torch runtime (tests/vision/test_runtime.py: onnxruntime)."""
    return _Predictor(*args, runtime="torch", **kwargs)


@pytest.fixture(scope="module")
def model() -> network.VIPoseNet:
    return small_model()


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
        p(img, ren, np.concatenate([imu, imu])[:3])  # neither 1 nor B windows
    with pytest.raises(ValueError, match="imu must be"):
        p(img, ren, imu[:, :, :-1])
    with pytest.raises(ValueError, match="imu must be"):
        p(img, ren, imu[0])


@pytest.mark.parametrize("trace", [True, False])
def test_one_shared_imu_window_equals_it_repeated(model, trace):
    # The tracker passes the rig's one window for all its objects (1, 6, K).
    p = NetworkPredictor(model, trace=trace)
    img, ren, imu = _inputs(model.cfg, 5, seed=7)
    shared = p(img, ren, imu[:1])
    np.testing.assert_allclose(shared, p(img, ren, np.repeat(imu[:1], 5, 0)), atol=1e-6)
    assert not np.allclose(shared, p(img, ren, imu), atol=1e-4)  # the window matters


def test_a_trace_that_fails_falls_back_to_eager(model, monkeypatch, caplog):
    def broken(*_a, **_k):
        raise RuntimeError("no tracing today")

    monkeypatch.setattr(torch.jit, "trace", broken)
    p = NetworkPredictor(model)
    img, ren, imu = _inputs(model.cfg, 1, seed=3)
    out = p(img, ren, imu)
    assert not p.traced and "eager forward" in caplog.text
    np.testing.assert_allclose(out, NetworkPredictor(model, trace=False)(img, ren, imu))


@pytest.mark.parametrize("trace", [True, False])
def test_bfloat16_stays_close_to_float32(model, trace):
    f32 = NetworkPredictor(model, trace=False)
    bf16 = NetworkPredictor(model, trace=trace, precision="bfloat16")
    assert bf16.precision == "bfloat16"
    img, ren, imu = _inputs(model.cfg, 3, seed=5)
    a, b = f32(img, ren, imu), bf16(img, ren, imu)
    assert b.dtype == np.float64 and b.shape == (3, 6)
    scale = np.abs(a).max()
    assert scale > 0
    # bf16 keeps 8 mantissa bits: close, but not equal (the autocast did run)
    assert 0 < np.abs(b - a).max() <= 0.05 * scale + 1e-4


def test_precision_names():
    assert resolve_precision("float32") == "float32"
    assert resolve_precision("bfloat16") == "bfloat16"
    assert resolve_precision("auto") == ("bfloat16" if fast_bfloat16("cpu") else "float32")
    assert resolve_precision("auto", "meta") == "float32"  # nothing native there
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("float16")
    with pytest.raises(ValueError, match="precision must be one of"):
        NetworkPredictor(network.VIPoseNet(network.lite_config(in_h=48, in_w=64)),
                         precision="half")


def test_the_evaluator_defaults_to_the_service_precision():
    from vipose.evaluation.eval_cli import build_parser
    from vipose.service.node.config import ConfigError, ModelsConfig, parse_config

    args = build_parser().parse_args(["x.mcap"])
    assert args.precision == ModelsConfig().precision
    assert parse_config({"models": {"precision": "auto"}}).models.precision == "auto"
    with pytest.raises(ConfigError, match="models.precision"):
        parse_config({"models": {"precision": "fp8"}})


@pytest.mark.parametrize("runtime", ["torch", "onnxruntime"])
def test_a_visibility_head_runs_in_the_same_graph(runtime):
    """With the visibility head the predictor still returns (B, 6) poses (the same
    as without the head) and keeps the visible shares the eager model predicts."""
    torch.manual_seed(0)
    cfg = network.lite_config(in_h=48, in_w=64, imu_len=50)
    base = network.VIPoseNet(cfg).eval()
    head = network.fold_batchnorm(network.add_visibility_head(base, seed=3).eval())
    plain = _Predictor(network.fold_batchnorm(base), use_imu=True, runtime="torch")
    pred = _Predictor(head, use_imu=True, runtime=runtime)
    pred.prepare()
    assert pred.runtime == runtime and pred.traced
    for b in (1, 3):
        img, ren, imu = _inputs(cfg, b, seed=b)
        out = pred(img, ren, imu[:1])
        assert out.shape == (b, 6)
        np.testing.assert_allclose(out, plain(img, ren, imu[:1]), atol=1e-4)
        assert plain.last_visibility is None
        with torch.inference_mode():
            a = torch.from_numpy(img).permute(0, 3, 1, 2).float()
            r = torch.from_numpy(ren).permute(0, 3, 1, 2).float()
            want = torch.sigmoid(head.head_vis(head.visual(a, r))).squeeze(1).numpy()
        assert pred.last_visibility.shape == (b,)
        np.testing.assert_allclose(pred.last_visibility, want, atol=1e-4)


def test_visible_shares_are_kept_per_thread():
    """Rig threads share one predictor: each reads the shares of its own call."""
    import threading

    torch.manual_seed(0)
    cfg = network.lite_config(in_h=48, in_w=64, imu_len=50)
    head = network.fold_batchnorm(network.add_visibility_head(
        network.VIPoseNet(cfg).eval(), seed=3).eval())
    pred = _Predictor(head, use_imu=False, runtime="torch")
    seen, want = {}, {}
    for b in (1, 2, 3):
        img, ren, _ = _inputs(cfg, b, seed=b)
        pred(img, ren, None)
        want[b] = pred.last_visibility.copy()
    start = threading.Barrier(3)

    def run(b: int) -> None:
        img, ren, _ = _inputs(cfg, b, seed=b)
        start.wait()
        for _ in range(5):
            pred(img, ren, None)
        seen[b] = pred.last_visibility.copy()

    threads = [threading.Thread(target=run, args=(b,)) for b in (1, 2, 3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for b in (1, 2, 3):
        np.testing.assert_allclose(seen[b], want[b], atol=1e-6)
