"""vipose-bench-network runs and reports every figure it promises (no timing
assertions: figures depend on the machine)."""

from __future__ import annotations

import json

import pytest

from vipose.bench import network as bench_network


def test_network_bench_with_predictor_and_profile(tmp_path, capsys):
    out = tmp_path / "net.json"
    rc = bench_network.main(["--presets", "lite", "--batch", "1", "--reps", "1", "--warmup",
                             "0", "--train-reps", "0", "--threads", "1", "--predictor",
                             "--profile", "--gemm-max", "256", "--json", str(out)])
    assert rc == 0
    (r,) = json.loads(out.read_text())["results"]
    assert set(r["predictor"]["b1"]) == {"float32/contiguous", "float32/channels_last",
                                         "bfloat16/contiguous", "bfloat16/channels_last"}
    assert all(v > 0 for v in r["predictor"]["b1"].values())
    for precision in ("float32", "bfloat16"):
        rows = r["profile"][precision]
        assert rows[0]["op"] == "(all ops)" and rows[0]["self_ms"] > 0
        # oneDNN names its kernel mkldnn_convolution; ATen's fallback _slow_conv2d_forward
        assert any("conv" in row["op"] for row in rows[1:])
    text = capsys.readouterr().out
    assert "predictor b1:" in text and "== profile: lite, bfloat16" in text
    # compute: lite's fused forward is ~0.4 GFLOP; both GEMM rates measured
    assert 0.1 < r["fused_b1_gflop"] < 2.0
    assert r["forward"]["fused_b1_bnfold"]["gflops"] > 0
    env = json.loads(out.read_text())["env"]
    assert set(env["gemm_gflops"]["cpu"]) == {"float32", "bfloat16"}
    assert min(env["gemm_gflops"]["cpu"].values()) > 0
    assert set(env["gemm_n"]["cpu"].values()) == {256}  # --gemm-max caps the size


def test_gemm_size_grows_while_a_product_is_quick():
    # a product of n costs (n / 256)^3 * 10 ms: 256 -> 10 ms, 512 -> 80 ms (over 50 ms)
    cost = lambda n: (n / 256) ** 3 * 0.010  # noqa: E731
    assert bench_network.gemm_size(cost) == 512
    # an emulated dtype, 40x slower: stays at the smallest size
    assert bench_network.gemm_size(lambda n: 40 * cost(n)) == 256
    # a fast device stops at the cap, and never asks for a size above it
    asked = []
    assert bench_network.gemm_size(lambda n: asked.append(n) or 1e-6, n_max=1024) == 1024
    assert max(asked) <= 512  # 1024 itself is never timed: nothing larger could follow


def test_gemm_size_rejects_bad_bounds():
    with pytest.raises(ValueError):
        bench_network.gemm_size(lambda n: 0.0, n_min=512, n_max=256)
