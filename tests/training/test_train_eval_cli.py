"""vipose-train and vipose-eval end to end on tiny inputs (a smoke test of the
plumbing: no assertion on accuracy)."""

import json

import pytest

from vipose.datagen.synth import SynthConfig, synthesize
from vipose.evaluation.eval_cli import main as eval_main
from vipose.service.vision.network import load_checkpoint
from vipose.training.train_cli import main as train_main

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    p = tmp_path_factory.mktemp("off") / "tiny.mcap"
    synthesize(SynthConfig(seconds=0.4, objects=("sugar_box", "tomato_soup_can"), seed=9), p)
    return p


@pytest.fixture(scope="module")
def trained(rec, tmp_path_factory):
    out = tmp_path_factory.mktemp("w") / "w.pt"
    args = ["--out", str(out), "--objects", "sugar_box", "tomato_soup_can", "--recordings",
            str(rec), "--batch", "4", "--epoch-samples", "8", "--stage1-epochs", "2",
            "--stage2-epochs", "1", "--imu-pretrain-minutes", "0.02", "--workers", "0",
            "--val-pairs", "4", "--val-every", "2", "--optimizer", "adam", "--fp16", "--quiet",
            "--json", str(out.with_suffix(".json"))]
    assert train_main(args) == 0
    return out, args


def test_train_writes_a_loadable_checkpoint_with_its_story(trained):
    out, _ = trained
    model, meta = load_checkpoint(out)
    assert meta["preset"] == "lite" and meta["storage_dtype"] == "float16"
    assert meta["training_command"].startswith("vipose-train --out")
    assert meta["object_mesh_hash"] == "generic:sugar_box,tomato_soup_can"
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["stages"]["visual"]["samples"] == 16 and rep["stages"]["joint"]["samples"] == 8
    assert "recorded_rot_deg" in rep["stages"]["joint"]["val"]
    assert rep["imu_pretrain"]["steps"] >= 1


def test_train_resume_skips_finished_stages(trained, caplog):
    out, args = trained
    with caplog.at_level("INFO"):
        assert train_main(args + ["--resume"]) == 0
    assert "already done" in caplog.text


def test_train_stage2_prior_and_visual_weight(rec, tmp_path):
    """Stage 2 from the gyro prior with the heavier perturbation, and the visual
    head trained beside the fused one (--stage2-visual-weight)."""
    import torch

    out = tmp_path / "p.pt"
    args = ["--out", str(out), "--objects", "sugar_box", "tomato_soup_can", "--recordings",
            str(rec), "--batch", "4", "--epoch-samples", "8", "--stage1-epochs", "1",
            "--stage2-epochs", "1", "--imu-pretrain-minutes", "0", "--workers", "0",
            "--val-pairs", "4", "--val-every", "100", "--optimizer", "adam", "--quiet",
            "--prior", "--recorded-perturb", "tracking", "--min-visible", "0",
            "--stage2-visual-weight", "0.5"]
    assert train_main(args) == 0
    stage1, _ = load_checkpoint(out.with_suffix(".stage1.pt"))
    final, meta = load_checkpoint(out)
    assert "--prior" in meta["training_command"]
    moved = [not torch.equal(a, b) for a, b in zip(stage1.head_visual.parameters(),
                                                   final.head_visual.parameters(), strict=True)]
    assert any(moved)  # the visual head was trained in stage 2 too


def test_train_refuses_bad_inputs(tmp_path):
    assert train_main(["--out", str(tmp_path / "x.pt"), "--objects", "no_such_object"]) == 2
    assert train_main(["--out", str(tmp_path / "x.pt"), "--objects", "sugar_box"]) == 2  # no rec
    assert train_main(["--out", str(tmp_path / "x.pt"), "--recordings",
                       str(tmp_path / "missing.mcap")]) == 2


def test_eval_reports_every_method(trained, rec, tmp_path, capsys):
    out, _ = trained
    js = tmp_path / "e.json"
    assert eval_main([str(rec), "--model", str(out), "--json", str(js), "--plots",
                      str(tmp_path / "plots"), "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "ADD-S AUC" in table and "constant" in table
    assert table.index("tracking protocol") < table.index("paper protocol")  # headline first
    protocols = json.loads(js.read_text())["protocols"]
    assert set(protocols) == {"tracking", "paper"}
    for protocol, res in protocols.items():
        assert set(res) == {"vipose", "visual", "prior", "imu", "constant"}
        for m in res.values():
            assert m["protocol"] == protocol
            for o in m["objects"].values():
                assert {"add_auc", "adds_auc", "reinits", "losses"} <= set(o)
            assert "fps" in m and "reinits_per_1000" in m["pooled"]
        assert all(m["pooled"]["reinits"] == 0 for m in protocols["tracking"].values())
    for f in ("accuracy_add.png", "accuracy_adds.png", "contact_sheet.png"):
        assert (tmp_path / "plots" / f).stat().st_size > 1000


def test_eval_refuses_bad_inputs(tmp_path, rec):
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    assert eval_main([str(tmp_path / "junk.mcap"), "--quiet"]) == 2
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert eval_main([str(rec), "--model", str(tmp_path / "junk.pt"), "--quiet"]) == 2
    assert eval_main([str(rec), "--methods", "constant", "imu", "--quiet"]) == 0
    with pytest.raises(SystemExit) as e:
        eval_main([str(rec), "--methods", "prior", "--translation-filter", "0.5", "-4", "10"])
    assert e.value.code == 2


def test_eval_int8_needs_the_checkpoints_graph(trained, rec, tmp_path, capsys):
    """--precision int8 without <stem>.int8.onnx beside --model: exit 2, saying how to
    make it (python -m vipose.training.quantize)."""
    out, _ = trained
    assert eval_main([str(rec), "--model", str(out), "--precision", "int8", "--methods",
                      "vipose", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no int8 graph" in err and "vipose.training.quantize" in err


def test_eval_runs_the_translation_filter_and_records_it(tmp_path, rec):
    """--translation-filter reaches the tracker (the gyro prior's method here, no
    weights) and the JSON report says which filter ran."""
    js = tmp_path / "e.json"
    assert eval_main([str(rec), "--methods", "prior", "--protocol", "tracking",
                      "--translation-filter", "0.5", "4", "10", "--filter-gate", "9",
                      "--filter-visibility", "0.3", "0.6", "--filter-in-view-tau", "0.25",
                      "--json", str(js), "--quiet"]) == 0
    f = json.loads(js.read_text())["tracker"]["translation_filter"]
    assert f == {"accel_sigma": 0.5, "lateral_mm": pytest.approx(4.0),
                 "depth_mm": pytest.approx(10.0), "gate": 9.0, "filtered": True,
                 "visibility_ramp": [0.3, 0.6], "in_view_tau_s": 0.25}


@pytest.fixture(scope="module")
def rollouts(trained, rec, tmp_path_factory):
    """vipose-eval --poses on the tiny recording: (npz path, its JSON report)."""
    out, _ = trained
    d = tmp_path_factory.mktemp("roll")
    poses, js = d / "r.npz", d / "e.json"
    assert eval_main([str(rec), "--model", str(out), "--methods", "vipose", "--protocol",
                      "tracking", "--poses", str(poses), "--json", str(js), "--quiet"]) == 0
    return poses, json.loads(js.read_text())


def test_eval_writes_the_tracker_estimates(rollouts):
    """vipose-eval --poses writes the tracker's estimates per recording/object,
    with the service's tracker settings."""
    import numpy as np

    poses, report = rollouts
    assert report["tracker"]["prior_gain"] == [0.25, 1.0]  # the service's
    with np.load(poses) as z:
        assert sorted(z.files) == ["tiny/sugar_box", "tiny/tomato_soup_can"]
        arr = z["tiny/sugar_box"]
    assert arr.shape[1:] == (4, 4) and np.isnan(arr[0]).all()  # frame 0 is the GT start
    assert np.isfinite(arr[1:]).all()


def test_train_starts_recorded_pairs_from_rollouts(trained, rec, rollouts, tmp_path):
    """vipose-train --rollouts starts recorded pairs from the estimates; bad
    values and missing files are refused with exit code 2."""
    out, _ = trained
    poses, _ = rollouts
    w = tmp_path / "d.pt"
    args = ["--out", str(w), "--init", str(out), "--objects", "sugar_box", "tomato_soup_can",
            "--recordings", str(rec), "--rollouts", str(poses), "--rollout-prob", "1",
            "--stage1-recorded-fraction", "0.5", "--prior", "--batch", "4",
            "--epoch-samples", "8", "--stage1-epochs", "1", "--stage2-epochs", "0",
            "--workers", "0", "--val-pairs", "4", "--val-every", "100", "--quiet"]
    assert train_main(args) == 0
    assert "--rollouts" in load_checkpoint(w)[1]["training_command"]
    bad = list(args)
    bad[bad.index("--rollout-prob") + 1] = "2"
    assert train_main(bad) == 2
    assert train_main([a if a != str(poses) else str(tmp_path / "none.npz") for a in args]) == 2


def test_train_a_visibility_head_alone_then_gate_with_it(trained, rec, tmp_path):
    """--visibility-minutes from --init with no stage: the head is added and trained,
    every other weight stays as it was; vipose-eval gates with it and says so."""
    import torch

    init, _ = trained
    out = tmp_path / "vis.pt"
    args = ["--out", str(out), "--init", str(init), "--objects", "sugar_box",
            "--recordings", str(rec), "--stage1-epochs", "0", "--stage2-epochs", "0",
            "--visibility-minutes", "0.03", "--batch", "4", "--workers", "0", "--val-pairs",
            "4", "--val-every", "2", "--quiet", "--json", str(tmp_path / "vis.json")]
    assert train_main(args) == 0
    base, _ = load_checkpoint(init)
    model, meta = load_checkpoint(out)
    assert model.cfg.visibility_head and meta["stage"] == "visibility"
    for (k, a), b in zip(base.state_dict().items(), model.state_dict().values(), strict=False):
        assert torch.equal(a, b), k  # the pose network untouched
    rep = json.loads((tmp_path / "vis.json").read_text())
    assert rep["visibility"]["steps"] >= 1
    assert "recorded_vis_mae" in rep["visibility"]["val"]
    js = tmp_path / "e.json"
    assert eval_main([str(rec), "--model", str(out), "--methods", "vipose", "--protocol",
                      "tracking", "--visibility-gate", "0.1", "0.3", "--json", str(js),
                      "--quiet"]) == 0
    assert json.loads(js.read_text())["tracker"]["visibility_gate"] == [0.1, 0.3]
    with pytest.raises(SystemExit):
        eval_main([str(rec), "--visibility-gate", "0.5", "0.2", "--quiet"])
    assert train_main(["--out", str(tmp_path / "x.pt"), "--objects", "sugar_box",
                       "--recordings", str(rec), "--stage1-epochs", "0", "--stage2-epochs",
                       "0", "--quiet"]) == 2  # nothing to run
