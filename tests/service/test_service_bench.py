"""vipose-bench runs end to end on a tiny problem and reports every stage (no timing
assertions: figures depend on the machine)."""

from __future__ import annotations

import json
import math

import pytest

from vipose.bench import step as bench_all

pytestmark = [pytest.mark.render, pytest.mark.timeout(240)]


def test_bench_reports_every_stage_for_each_object_count(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = bench_all.main(["--preset", "lite", "--objects", "1", "6", "--frames", "3",
                         "--no-service", "--cache", str(tmp_path / "cache"),
                         "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    runs = res["presets"]["lite"]["offline"]
    assert [r["objects"] for r in runs] == [1, 6]  # 6 > the 5 built-ins: repeats
    for r in runs:
        assert r["frames"] == 3
        assert set(r["stages_ms"]) == set(bench_all._STAGES)
        assert all(math.isfinite(v) and v >= 0 for v in r["stages_ms"].values())
        assert r["fps"] > 0 and r["object_fps"] == pytest.approx(r["objects"] * r["fps"], 0.02)
    # the poses really went over Zenoh: 3 frames x (1 + 6) objects
    assert 0 < res["poses_received_by_subscriber"] <= 21
    table = capsys.readouterr().out
    assert "[lite] model:" in table and "obj-fps" in table
    # JPEG decode in full and reduced; each row says how many frames were reduced
    d = res["jpeg_decode_ms"]
    assert set(d) == {"1", "2", "4"} and all(v > 0 for v in d.values())
    assert res["frame_size"] == "640x480" and "JPEG decode, one 640x480 frame" in table
    assert all(0 <= r["reduced_decodes"] <= r["frames"] for r in runs)
    # undistortion of a frame of a lens with distortion, full and reduced
    u = res["undistort_ms"]
    assert set(u) == {"1", "2", "4"} and all(v > 0 for v in u.values())
    assert "undistort, one 640x480 frame" in table
    # the targets it measured, each met or not by its own figure
    (t,) = res["targets"]  # 1 object offline (no 5-object row, no service, no paper)
    assert t["preset"] == "lite" and t["value"] == runs[0]["fps"]
    assert t["met"] == (runs[0]["fps"] >= 100) and "single object >= 100 fps" in table


def test_targets_read_each_figure():
    presets = {
        "lite": {"offline": [{"objects": 1, "fps": 120.0, "step_ms": 8.3},
                             {"objects": 5, "fps": 24.0, "step_ms": 41.0}],
                 "e2e": {"frames_sent": 200, "frames_processed": 200,
                         "frame_to_pose_ms": {"p95": 20.0, "p99": 41.0}}},
        "paper": {"offline": [{"objects": 1, "fps": 16.0, "step_ms": 62.5}]},
    }
    met = [t["met"] for t in bench_all.targets(presets)]
    assert met == [True, False, False, True]  # single, 5 objects, end to end, paper
    presets["lite"]["e2e"]["frame_to_pose_ms"]["p99"] = 39.0
    assert bench_all.targets(presets)[2]["met"]
    presets["lite"]["e2e"]["frames_processed"] = 199  # a dropped frame misses it too
    assert not bench_all.targets(presets)[2]["met"]


def test_bench_precision_both_measures_each_and_the_ratio(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = bench_all.main(["--preset", "lite", "--objects", "1", "--frames", "2",
                         "--precision", "both", "--no-service",
                         "--cache", str(tmp_path / "cache"), "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert sorted(res["presets"]) == ["lite/bfloat16", "lite/float32"]
    assert res["presets"]["lite/bfloat16"]["precision"] == "bfloat16"
    assert res["presets"]["lite/float32"]["precision"] == "float32"
    assert "bfloat16 / lite/float32 step time: 1 obj" in capsys.readouterr().out


def test_bench_int8_beside_float32_times_the_service_default_head(tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    out = tmp_path / "bench.json"
    rc = bench_all.main(["--preset", "lite", "--objects", "1", "--frames", "2",
                         "--precision", "float32", "int8", "--no-service",
                         "--cache", str(tmp_path / "cache"), "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert sorted(res["presets"]) == ["lite/float32", "lite/int8"]
    assert [res["presets"][k]["precision"] for k in ("lite/float32", "lite/int8")] == \
        ["float32", "int8"]
    # the service's default: the visual head (from the gyro prior), not the fused one
    assert not any(res["presets"][k]["use_imu"] for k in res["presets"])
    assert "lite/int8 / lite/float32 step time: 1 obj" in capsys.readouterr().out


def test_bench_shader_both_measures_each_and_the_ratio(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = bench_all.main(["--preset", "lite", "--objects", "1", "--frames", "2",
                         "--shader", "both", "--no-service",
                         "--cache", str(tmp_path / "cache"), "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert sorted(res["presets"]) == ["lite/one_light", "lite/pyrender"]
    assert [res["presets"][k]["shader"] for k in sorted(res["presets"])] == \
        ["one_light", "pyrender"]
    assert all(res["presets"][k]["offline"][0]["stages_ms"]["render"] > 0
               for k in res["presets"])
    assert "one_light / lite/pyrender step time: 1 obj" in capsys.readouterr().out


def test_bench_refuses_bad_arguments():
    with pytest.raises(SystemExit) as e:
        bench_all.main(["--objects", "0"])
    assert e.value.code == 2


def test_service_bench_recording_of_eight_objects(tmp_path):
    """vipose-bench-service's rig beyond the five built-ins: procedural objects."""
    from vipose.bench import service as bench_service
    from vipose.datagen.sequences import load_sequence

    rec = bench_service._recording(tmp_path, 8, 0.2, 160, 120)
    names = sorted(load_sequence(rec).models)
    assert len(names) == 8
    assert sum(n.startswith("procedural") for n in names) == 3
    with pytest.raises(SystemExit) as e:
        bench_service.main(["--objects", "9", "--cache", str(tmp_path)])
    assert e.value.code == 2
