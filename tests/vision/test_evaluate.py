"""The evaluator on a small synthetic recording, with oracle and broken predictors."""

import numpy as np
import pytest

from vipose.replay.sequences import load_sequence
from vipose.replay.synth import SynthConfig, synthesize
from vipose.service.vision.evaluate import evaluate, summarize
from vipose.service.vision.geometry import relative_label
from vipose.service.vision.renderer import Renderer

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    p = tmp_path_factory.mktemp("ev") / "s.mcap"
    synthesize(SynthConfig(seconds=0.6, objects=("sugar_box", "tomato_soup_can"),
                           motion="aggressive", seed=5), p)
    return load_sequence(p)


def _oracle(seq, offset=None):
    """Predicts the true motion between consecutive ground-truth poses (+ offset)."""
    offset = np.zeros(6) if offset is None else offset
    ids = list(seq.models)
    calls = {"k": 0}

    def predict(img_t, img_r, imu):
        f = calls["k"] + 1
        calls["k"] += 1
        assert img_t.shape == img_r.shape == (len(ids), 120, 160, 3)
        assert img_t.dtype == np.uint8 and img_r.max() > 0  # the render is not empty
        return np.stack([relative_label(seq.gt[o][f - 1], seq.gt[o][f]) + offset for o in ids])

    return predict


def test_oracle_scores_perfectly_and_baselines_do_not(seq):
    with Renderer() as r:
        res = evaluate([seq], ["vipose", "constant", "imu"], {"vipose": _oracle(seq)}, r)
    s = summarize(res)
    assert s["vipose"]["pooled"]["add_auc"] > 99.9
    assert s["vipose"]["pooled"]["reinits"] == 0
    assert s["vipose"]["pooled"]["frames"] == 2 * (seq.n_frames - 1)
    assert s["constant"]["pooled"]["add_auc"] < s["vipose"]["pooled"]["add_auc"] - 5
    assert s["constant"]["pooled"]["reinits"] == 0
    # the IMU-only baseline follows the rig's rotation: better than standing still
    assert s["imu"]["pooled"]["adds_auc"] > s["constant"]["pooled"]["adds_auc"]
    assert s["vipose"]["fps"] > 0 and s["vipose"]["ms_per_object_frame"]["render_s"] > 0
    for m in s.values():
        assert set(m["by_visibility"]) == {">75%", "25-75%", "<25%"}
        assert sum(b["frames"] for b in m["by_visibility"].values()) == m["pooled"]["frames"]


def test_a_diverging_predictor_is_reinitialised(seq):
    bad = np.array([0.0, 0.0, 0.0, np.deg2rad(15), 0.0, 0.0])  # 15 deg every frame
    with Renderer() as r:
        s = summarize(evaluate([seq], ["vipose"], {"vipose": _oracle(seq, bad)}, r))
    # every frame exceeds 10 deg: lost and re-initialised from ground truth each time
    assert s["vipose"]["pooled"]["reinits"] == 2 * (seq.n_frames - 1)


def test_unknown_method_or_missing_predictor(seq):
    with Renderer() as r:
        with pytest.raises(ValueError):
            evaluate([seq], ["deepim"], {}, r)
        with pytest.raises(ValueError):
            evaluate([seq], ["visual"], {}, r)


def test_loss_criterion_judges_motion_per_camera_period():
    """A 2 cm prediction over 4 skipped periods is 0.5 cm per period: still tracking;
    the same prediction one period after the last frame is lost."""
    from vipose.service.vision.builtin_objects import builtin_model
    from vipose.service.vision.camera import Intrinsics
    from vipose.service.vision.geometry import make_pose
    from vipose.service.vision.tracker import Tracker, TrackStatus

    step = np.array([0.02, 0, 0, 0, 0, 0])
    tr = Tracker(lambda a, b, c: np.tile(step, (len(a), 1)), None,
                 Intrinsics(640, 480, 600, 600, 319.5, 239.5))
    T = make_pose(np.eye(3), [0, 0, 0.6])
    a = tr.init("a", builtin_model("sugar_box"), T, 0)
    tr._update(a, step, 160_000_000)  # 4 periods of 40 ms later
    assert a.status is TrackStatus.TRACKING
    b = tr.init("b", builtin_model("sugar_box"), T, 0)
    tr._update(b, step, 40_000_000)
    assert b.status is TrackStatus.LOST
