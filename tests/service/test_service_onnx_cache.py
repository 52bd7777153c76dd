"""The ONNX export cache: a restart reads the export from ``<state_dir>/onnx``
instead of exporting again; other weights are another entry; a damaged or wrong
entry is exported again; the directory is pruned."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from tests.support.network import crops, small_model
from tests.support.service import running, service_config
from vipose.service.node.config import ModelsConfig
from vipose.service.vision import network, runtime
from vipose.service.vision.refiner import NetworkPredictor

pytestmark = [pytest.mark.timeout(120)]


@pytest.fixture(autouse=True)
def exports(monkeypatch) -> list[bool]:
    """Every export made (its head's with_imu), counted."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    made: list[bool] = []
    real = runtime.export_onnx

    def counted(model, with_imu):
        made.append(with_imu)
        return real(model, with_imu)

    monkeypatch.setattr(runtime, "export_onnx", counted)
    return made


def predictor(model, cache, use_imu=False) -> NetworkPredictor:
    p = NetworkPredictor(model, use_imu=use_imu, runtime="onnxruntime", onnx_cache=cache)
    p.prepare()
    assert p.runtime == "onnxruntime" and p.traced
    return p


def other_weights() -> network.VIPoseNet:
    model = small_model()
    with torch.no_grad():
        model.head_visual.fc_t.bias += 0.5
    return model


@pytest.mark.zenoh
def test_a_restart_reads_the_export_from_the_state_dir(tmp_path, still_model, exports):
    cfg = service_config(tmp_path, still_model,
                         models=ModelsConfig(default=str(still_model), runtime="onnxruntime"))
    with running(cfg) as (svc, _ep):
        first = svc.models.get(str(still_model)).predict
        assert exports == [False] and not first.onnx_cached
    assert len(list((tmp_path / "state" / "onnx").glob("*.onnx"))) == 1
    with running(cfg) as (svc, _ep):
        again = svc.models.get(str(still_model)).predict
        assert exports == [False] and again.onnx_cached and again.runtime == "onnxruntime"


@pytest.mark.parametrize("use_imu", [False, True])
def test_a_cached_head_gives_the_exported_output(tmp_path, exports, use_imu):
    model = small_model()
    fresh = predictor(model, tmp_path, use_imu)
    cached = predictor(small_model(), tmp_path, use_imu)
    assert exports == [use_imu] and cached.onnx_cached
    img, ren, imu = crops(model.cfg, 4, seed=3)
    out = cached(img, ren, imu)
    assert np.abs(out).max() > 0
    np.testing.assert_array_equal(out, fresh(img, ren, imu))


def test_other_weights_or_another_head_are_another_entry(tmp_path, exports):
    predictor(small_model(), tmp_path)
    predictor(other_weights(), tmp_path)
    predictor(small_model(), tmp_path, use_imu=True)
    assert exports == [False, False, True]
    assert len(list(tmp_path.glob("*.onnx"))) == 3
    assert len({runtime.onnx_cache_key(small_model(), False),
                runtime.onnx_cache_key(other_weights(), False),
                runtime.onnx_cache_key(small_model(), True)}) == 3


def test_a_damaged_entry_is_exported_again(tmp_path, exports, caplog):
    model = small_model()
    predictor(model, tmp_path)
    [entry] = tmp_path.glob("*.onnx")
    entry.write_bytes(b"not an onnx model")
    with caplog.at_level(logging.WARNING):
        p = predictor(model, tmp_path)
    assert exports == [False, False] and not p.onnx_cached
    assert "does not load" in caplog.text
    assert entry.read_bytes() != b"not an onnx model"
    assert predictor(model, tmp_path).onnx_cached


def test_an_entry_with_other_numbers_is_refused_by_the_check(tmp_path, exports, caplog):
    model = small_model()
    predictor(other_weights(), tmp_path)
    [wrong] = tmp_path.glob("*.onnx")
    entry = tmp_path / f"{runtime.onnx_cache_key(model, False)}.onnx"
    wrong.rename(entry)  # loads, but is another network's
    with caplog.at_level(logging.WARNING):
        p = predictor(model, tmp_path)
    assert exports == [False, False] and not p.onnx_cached
    assert "refused" in caplog.text
    img, ren, _ = crops(model.cfg, 2, seed=5)
    ref = NetworkPredictor(model, use_imu=False, trace=False, runtime="torch")
    np.testing.assert_allclose(p(img, ren, None), ref(img, ren, None), atol=1e-5)
    assert predictor(model, tmp_path).onnx_cached  # the entry was replaced


def test_the_cache_keeps_the_most_recently_used_entries(tmp_path, exports, monkeypatch):
    monkeypatch.setattr(runtime, "ONNX_CACHE_ENTRIES", 2)
    predictor(small_model(), tmp_path)
    predictor(other_weights(), tmp_path)
    predictor(small_model(), tmp_path)  # a hit: now the most recent
    predictor(small_model(), tmp_path, use_imu=True)
    keys = {p.stem for p in tmp_path.glob("*.onnx")}
    assert keys == {runtime.onnx_cache_key(small_model(), False),
                    runtime.onnx_cache_key(small_model(), True)}
