"""vipose-bench-render runs and reports every row it promises, the tracker's crops
(one render per crop against render_crops, and pyrender's own shader) included. No
timing assertions."""

from __future__ import annotations

import json

import pytest

from vipose.bench import render as bench_render

pytestmark = pytest.mark.render


def test_render_bench_reports_frames_crops_and_ratios(tmp_path, capsys):
    out = tmp_path / "render.json"
    assert bench_render.main(["--repeats", "2", "--warmup", "0", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    crops = [r for r in rows if r["kind"] == "crops"]
    assert {(r["size"], r["objects"], r["mode"]) for r in crops} == {
        (size, n, mode) for size in ("320x240", "160x120") for n in (1, 5, 8)
        for mode in ("render x N", "render_crops", "pyrender.frag")
    }
    assert all(r["median_ms"] > 0 and r["ratio"] > 0 for r in crops)
    assert all(r["ratio"] == 1.0 for r in crops if r["mode"] == "render x N")
    assert len(rows) - len(crops) == 3 * 2 * 2 * 2  # sizes x objects x modes x visibility
    assert "render_crops" in capsys.readouterr().out
