"""python -m vipose.training.quantize: the int8 graph of a checkpoint, beside it, tied
to its bytes, calibrated on rendered training pairs; clear exit codes."""

from __future__ import annotations

import json

import pytest
import torch

from vipose.service.vision import runtime
from vipose.service.vision.network import VIPoseNet, lite_config, save_checkpoint
from vipose.training import quantize

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")


@pytest.fixture()
def checkpoint(tmp_path):
    torch.manual_seed(0)
    model = VIPoseNet(lite_config(in_h=48, in_w=64, imu_len=50)).eval()
    path = tmp_path / "small.pt"
    save_checkpoint(path, model, {"object_mesh_hash": "generic:test", "training_command": "test",
                                  "stage": "test", "metrics": {}})
    return path


def test_writes_the_graph_beside_the_checkpoint(checkpoint, tmp_path):
    out = tmp_path / "report.json"
    rc = quantize.main([str(checkpoint), "--pairs", "8", "--check-pairs", "8",
                        "--objects", "procedural:0-1", "--json", str(out)])
    assert rc == 0
    report = json.loads(out.read_text())
    graph = runtime.int8_graph_path(checkpoint)
    assert report["out"] == str(graph) and graph.is_file()
    assert report["weights_sha256"] == runtime.file_sha256(checkpoint)
    assert report["ops"] == ["Conv"] and report["calibration_pairs"] == 8
    data = runtime.read_int8_graph(checkpoint)  # the service's check passes
    import onnx

    ops = {n.op_type for n in onnx.load_from_string(data).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops
    check = report["check"]
    assert check["runs_int8"] and check["pairs"] == 8
    assert 0 <= check["median_dt_m"] <= check["max_dt_m"] < 0.05


def test_bad_arguments_exit_2(checkpoint, tmp_path, capsys):
    assert quantize.main([str(tmp_path / "missing.pt")]) == 2
    assert "not found" in capsys.readouterr().err
    assert quantize.main([str(checkpoint), "--pairs", "2"]) == 2
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert quantize.main([str(bad)]) == 2
    assert "cannot load" in capsys.readouterr().err
    assert not runtime.int8_graph_path(checkpoint).exists()
