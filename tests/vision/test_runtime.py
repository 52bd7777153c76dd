"""models.runtime: ONNX Runtime gives the torch path's outputs; torch when it cannot run."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tests.support.network import crops as _inputs
from tests.support.network import small_model
from vipose.service.vision import network, runtime
from vipose.service.vision.refiner import NetworkPredictor


@pytest.fixture(scope="module")
def model() -> network.VIPoseNet:
    return small_model()


@pytest.mark.parametrize("use_imu", [False, True])
def test_onnxruntime_equals_torch_at_every_batch_size(model, use_imu):
    pytest.importorskip("onnxruntime")
    ref = NetworkPredictor(model, use_imu=use_imu, trace=False, runtime="torch")
    ort = NetworkPredictor(model, use_imu=use_imu, runtime="onnxruntime")
    ort.prepare()
    assert ort.runtime == "onnxruntime" and ort.traced
    for b in (1, 5):  # neither is the batch size of the export (2)
        img, ren, imu = _inputs(model.cfg, b, seed=b)
        a, o = ref(img, ren, imu), ort(img, ren, imu)
        assert o.shape == (b, 6) and o.dtype == np.float64
        np.testing.assert_allclose(o, a, atol=1e-5)
        assert np.abs(a).max() > 0
    if use_imu:  # one window shared by all crops of a rig
        img, ren, imu = _inputs(model.cfg, 3, seed=9)
        np.testing.assert_allclose(ort(img, ren, imu[:1]), ref(img, ren, imu[:1]), atol=1e-5)


def test_the_shipped_weights_match_under_onnxruntime():
    pytest.importorskip("onnxruntime")
    from vipose.service.node.config import ModelsConfig

    m, _ = network.load_checkpoint(ModelsConfig().default_path)
    m = network.fold_batchnorm(m)
    img, ren, _ = _inputs(m.cfg, 2, seed=3)
    ref = NetworkPredictor(m, use_imu=False, trace=False, runtime="torch")(img, ren, None)
    out = NetworkPredictor(m, use_imu=False, runtime="onnxruntime")(img, ren, None)
    np.testing.assert_allclose(out, ref, atol=1e-5)


def test_falls_back_to_torch_with_one_log_line(model, monkeypatch, caplog):
    monkeypatch.setattr(runtime, "onnxruntime_version", lambda: None)
    monkeypatch.setattr(runtime, "_warned", set())
    with caplog.at_level(logging.WARNING, logger=runtime.__name__):
        p = NetworkPredictor(model, use_imu=False, runtime="onnxruntime")
        NetworkPredictor(model, use_imu=False, runtime="onnxruntime")
    assert p.runtime == "torch"
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "not installed" in lines[0] and "using torch" in lines[0]
    img, ren, _ = _inputs(model.cfg, 1, seed=0)
    assert p(img, ren, None).shape == (1, 6)


def test_resolve_runtime():
    assert runtime.resolve_runtime("torch") == "torch"
    assert runtime.resolve_runtime("onnxruntime", precision="bfloat16") == "torch"
    assert runtime.resolve_runtime("onnxruntime", device="cuda") == "torch"
    with pytest.raises(ValueError, match="runtime must be one of"):
        runtime.resolve_runtime("tensorrt")


def test_the_config_and_the_evaluator_share_the_default():
    from vipose.evaluation.eval_cli import build_parser
    from vipose.service.node.config import ConfigError, ModelsConfig

    assert ModelsConfig().runtime == runtime.DEFAULT_RUNTIME
    assert build_parser().parse_args(["x.mcap"]).runtime == runtime.DEFAULT_RUNTIME
    with pytest.raises(ConfigError, match="models.runtime"):
        ModelsConfig(runtime="tensorrt")
