"""models.precision = "int8": the graph beside its checkpoint, tied to its bytes; the
predictor runs it on ONNX Runtime and falls back to float32 when it cannot."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from tests.support.network import crops, small_model
from vipose.service.vision import network, runtime
from vipose.service.vision.refiner import NetworkPredictor


def test_the_graph_lives_beside_its_checkpoint():
    assert runtime.int8_graph_path("service/weights/lite.pt") == \
        Path("service/weights/lite.int8.onnx")
    assert runtime.int8_graph_path("/a/b.c.pt") == Path("/a/b.c.int8.onnx")


def _graph_bytes(weights_sha: str | None) -> bytes:
    """A one-node ONNX graph, with the checkpoint key when given."""
    pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    m = helper.make_model(g)
    if weights_sha is not None:
        prop = m.metadata_props.add()
        prop.key, prop.value = runtime.INT8_WEIGHTS_KEY, weights_sha
    return m.SerializeToString()


def test_read_refuses_a_missing_damaged_or_foreign_graph(tmp_path):
    ckpt = tmp_path / "w.pt"
    ckpt.write_bytes(b"the checkpoint's bytes")
    with pytest.raises(runtime.Int8GraphError, match="no int8 graph .*quantize"):
        runtime.read_int8_graph(ckpt)
    graph = runtime.int8_graph_path(ckpt)
    graph.write_bytes(b"\x00not a protobuf\xff" * 3)
    with pytest.raises(runtime.Int8GraphError, match="cannot be read"):
        runtime.read_int8_graph(ckpt)
    graph.write_bytes(_graph_bytes("0" * 64))
    with pytest.raises(runtime.Int8GraphError, match="other weights"):
        runtime.read_int8_graph(ckpt)
    graph.write_bytes(_graph_bytes(None))  # no key at all
    with pytest.raises(runtime.Int8GraphError, match="other weights"):
        runtime.read_int8_graph(ckpt)
    data = _graph_bytes(runtime.file_sha256(ckpt))
    graph.write_bytes(data)
    assert runtime.read_int8_graph(ckpt) == data
    ckpt.write_bytes(b"retrained")  # the weights changed: the graph is refused again
    with pytest.raises(runtime.Int8GraphError, match="other weights"):
        runtime.read_int8_graph(ckpt)


def test_file_sha256_is_the_hash_of_the_bytes(tmp_path):
    import hashlib

    p = tmp_path / "f"
    p.write_bytes(b"x" * 3_000_000)  # more than one read block
    assert runtime.file_sha256(p) == hashlib.sha256(b"x" * 3_000_000).hexdigest()


def test_the_shipped_int8_graph_runs_close_to_float32():
    pytest.importorskip("onnxruntime")
    from vipose.service.node.config import ModelsConfig

    path = ModelsConfig().default_path
    graph = runtime.read_int8_graph(path)  # made from the shipped weights as they are
    m = network.fold_batchnorm(network.load_checkpoint(path)[0])
    img, ren, _ = crops(m.cfg, 3, seed=3)
    f32 = NetworkPredictor(m, use_imu=False, runtime="onnxruntime")
    i8 = NetworkPredictor(m, use_imu=False, precision="int8", runtime="torch",
                          int8_graph=graph)
    assert (i8.precision, i8.runtime) == ("int8", "onnxruntime")  # whatever runtime says
    a, b = f32(img, ren, None), i8(img, ren, None)
    assert b.shape == (3, 6) and np.all(np.isfinite(b))
    # m / rad: int8 rounding, not another answer (1e-3 here on a CPU with VNNI; the
    # bound leaves room for the saturating products of CPUs without it)
    assert np.abs(a - b).max() < 5e-2
    assert not np.array_equal(a, b)  # and it is another graph
    assert i8.last_visibility is not None and i8.last_visibility.shape == (3,)


def test_cpu_has_vnni_reads_the_flags(monkeypatch, tmp_path):
    import vipose.service.vision.runtime as rt

    real = Path.read_text
    for flags, expect in (("fpu avx2 avx512f avx512_vnni", True), ("fpu avx2 avx_vnni", True),
                          ("fpu avx2 avx512f", False)):
        text = f"processor\t: 0\nflags\t\t: {flags}\n"
        monkeypatch.setattr(Path, "read_text", lambda self, *a, _t=text, **k:
                            _t if str(self) == "/proc/cpuinfo" else real(self, *a, **k))
        assert rt.cpu_has_vnni() is expect


def test_without_a_graph_int8_runs_float32_with_one_log_line(caplog):
    model = small_model()
    with caplog.at_level(logging.WARNING, logger="vipose.service.vision.refiner"):
        p = NetworkPredictor(model, use_imu=False, precision="int8", runtime="torch")
    assert p.precision == "float32" and p.runtime == "torch"
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "no int8 graph" in lines[0] and "using float32" in lines[0]
    img, ren, _ = crops(model.cfg, 2, seed=0)
    ref = NetworkPredictor(model, use_imu=False, trace=False, runtime="torch")
    np.testing.assert_allclose(p(img, ren, None), ref(img, ren, None), atol=1e-5)


def test_a_graph_that_does_not_run_falls_back_to_float32(caplog):
    pytest.importorskip("onnxruntime")
    model = small_model()
    p = NetworkPredictor(model, use_imu=False, precision="int8", int8_graph=b"not onnx")
    assert p.precision == "int8"
    img, ren, _ = crops(model.cfg, 1, seed=0)
    with caplog.at_level(logging.WARNING, logger="vipose.service.vision.refiner"):
        out = p(img, ren, None)
    assert out.shape == (1, 6)
    assert p.precision == "float32" and p.runtime == "torch"
    assert any("using torch in float32" in r.getMessage() for r in caplog.records)


def test_the_config_accepts_int8():
    from vipose.service.node.config import ConfigError, ModelsConfig

    assert ModelsConfig(precision="int8").precision == "int8"
    with pytest.raises(ConfigError, match="int8"):
        ModelsConfig(precision="int4").validate()


def test_the_service_loads_the_graph_beside_each_checkpoint(tmp_path, caplog):
    """ModelCache with models.precision = "int8": the shipped weights run their graph;
    a checkpoint without one runs float32, with a log line saying how to make it."""
    pytest.importorskip("onnxruntime")
    import shutil

    from vipose.service.node.config import ModelsConfig
    from vipose.service.node.model_cache import ModelCache

    shipped = ModelsConfig().default_path
    other = tmp_path / "copy.pt"  # the same weights, but no graph beside this file
    shutil.copy(shipped, other)
    cache = ModelCache(ModelsConfig(precision="int8", named={"copy": str(other)}))
    assert cache.get(cache.resolve(None)).predict.precision == "int8"
    with caplog.at_level(logging.WARNING):
        net = cache.get(cache.resolve("copy"))
    assert net.predict.precision == "float32"
    assert any("no int8 graph" in r.getMessage() and "quantize" in r.getMessage()
               for r in caplog.records)


def test_without_vnni_int8_still_runs_and_says_why(monkeypatch, caplog):
    pytest.importorskip("onnxruntime")
    import vipose.service.vision.refiner as refiner

    monkeypatch.setattr(refiner, "cpu_has_vnni", lambda: False)
    monkeypatch.setattr(runtime, "_warned", set())  # said once per process
    with caplog.at_level(logging.WARNING, logger="vipose.service.vision.runtime"):
        p = NetworkPredictor(small_model(), use_imu=False, precision="int8", int8_graph=b"g")
    assert p.precision == "int8"  # as asked
    assert any("without VNNI" in r.getMessage() for r in caplog.records)
