"""The evaluator on a small synthetic recording, with oracle and broken predictors."""

import numpy as np
import pytest

from vipose.datagen.sequences import load_sequence
from vipose.datagen.synth import SynthConfig, synthesize
from vipose.evaluation.evaluate import evaluate, summarize
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.geometry import relative_label
from vipose.service.vision.renderer import Renderer
from vipose.service.vision.tracker import TrackerConfig

pytestmark = pytest.mark.render

#: The paper's loss criterion (a loss may be declared from the first residual on):
#: these 15-frame recordings are shorter than the service's default wait.
PAPER = TrackerConfig(loss_min_frames=1)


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
        res = evaluate([seq], ["fused", "constant", "imu", "prior"], {"fused": _oracle(seq)}, r,
                       PAPER)
    s = summarize(res)
    assert s["fused"]["pooled"]["add_auc"] > 99.9
    assert s["fused"]["pooled"]["reinits"] == 0
    assert s["fused"]["losses"] == {"declared": 0, "recovered": 0, "false": 0, "missed_frames": 0,
                                    "lost_frames": 0, "false_within_m": 0.02,
                                    "missed_beyond_m": 0.1}
    assert s["fused"]["pooled"]["frames"] == 2 * (seq.n_frames - 1)
    assert s["constant"]["pooled"]["add_auc"] < s["fused"]["pooled"]["add_auc"] - 5
    assert s["constant"]["pooled"]["reinits"] == 0
    # the IMU-only baselines follow the rig's rotation: better than standing still
    assert s["imu"]["pooled"]["adds_auc"] > s["constant"]["pooled"]["adds_auc"]
    assert s["prior"]["pooled"]["adds_auc"] > s["constant"]["pooled"]["adds_auc"]
    assert s["fused"]["fps"] > 0 and s["fused"]["ms_per_object_frame"]["render_s"] > 0
    for m in s.values():
        assert set(m["by_visibility"]) == {">75%", "25-75%", "<25%"}
        assert sum(b["frames"] for b in m["by_visibility"].values()) == m["pooled"]["frames"]


def test_a_diverging_predictor_is_reinitialised(seq):
    bad = np.array([0.0, 0.0, 0.0, np.deg2rad(15), 0.0, 0.0])  # 15 deg every frame
    shift = np.array([0.10, 0.0, 0.0, 0.0, 0.0, 0.0])  # 10 cm every frame
    with Renderer() as r:
        s = summarize(evaluate([seq], ["fused"], {"fused": _oracle(seq, bad)}, r, PAPER))
        far = summarize(evaluate([seq], ["fused"], {"fused": _oracle(seq, shift)}, r, PAPER))
    # every frame exceeds 10 deg: lost and re-initialised from ground truth each time
    n = 2 * (seq.n_frames - 1)
    assert s["fused"]["pooled"]["reinits"] == s["fused"]["losses"]["declared"] == n
    assert s["fused"]["pooled"]["reinits_per_1000"] == pytest.approx(1000.0)
    # 15 deg about the object's origin leaves these small objects within 2 cm ADD-S:
    # those losses are false (the estimate was still usable) ...
    assert 0 < s["fused"]["losses"]["false"] <= n
    # ... 10 cm off is a true loss every time
    assert far["fused"]["losses"]["declared"] == n and far["fused"]["losses"]["false"] == 0


def test_tracking_protocol_never_resets(seq):
    bad = np.array([0.0, 0.0, 0.0, np.deg2rad(15), 0.0, 0.0])
    with Renderer() as r:
        s = summarize(evaluate([seq], ["fused"], {"fused": _oracle(seq, bad)}, r, PAPER,
                               protocol="tracking"))["fused"]
    # lost on its first step, each object keeps that pose and is scored with it to the end
    assert s["protocol"] == "tracking"
    assert s["pooled"]["reinits"] == 0 and s["losses"]["declared"] == 2
    assert s["pooled"]["frames"] == 2 * (seq.n_frames - 1)
    assert s["losses"]["lost_frames"] == 2 * (seq.n_frames - 1)  # lost from the first step on


def test_camera_only_recording_runs_the_visual_method(seq):
    import copy

    blind = copy.copy(seq)
    blind.imu_stamps = seq.imu_stamps[:0]
    blind.imu_gyro, blind.imu_accel = seq.imu_gyro[:0], seq.imu_accel[:0]
    blind.imu_orientation = seq.imu_orientation[:0]
    calls = []

    def visual(img_t, img_r, imu):
        calls.append(imu)
        return np.zeros((len(img_t), 6))

    with Renderer() as r:
        res = evaluate([blind], ["vipose", "prior"], {"visual": visual, "fused": visual}, r)
    s = summarize(res)
    assert calls and all(c is None for c in calls)  # never an all-zero IMU window
    assert s["vipose"]["camera_only"] == [seq.name] and s["vipose"]["pooled"]["frames"] > 0
    assert s["prior"]["skipped"] == [seq.name] and s["prior"]["pooled"]["frames"] == 0


def test_unknown_method_or_missing_predictor(seq):
    with Renderer() as r:
        with pytest.raises(ValueError):
            evaluate([seq], ["deepim"], {}, r)
        with pytest.raises(ValueError):
            evaluate([seq], ["visual"], {}, r)
        with pytest.raises(ValueError):
            evaluate([seq], ["constant"], {}, r, protocol="no_such_protocol")


def test_loss_criterion_judges_motion_per_camera_period():
    """A 2 cm prediction over 4 skipped periods is 0.5 cm per period: still tracking;
    the same prediction one period after the last frame is lost."""
    from vipose.datagen.models import builtin_model
    from vipose.service.vision.geometry import make_pose
    from vipose.service.vision.tracker import Tracker, TrackStatus

    step = np.array([0.02, 0, 0, 0, 0, 0])
    tr = Tracker(lambda a, b, c: np.tile(step, (len(a), 1)), None,
                 Intrinsics(640, 480, 600, 600, 319.5, 239.5), PAPER)
    T = make_pose(np.eye(3), [0, 0, 0.6])
    a = tr.init("a", builtin_model("sugar_box"), T, 0)
    tr._update(a, step, 160_000_000)  # 4 periods of 40 ms later
    assert a.status is TrackStatus.TRACKING
    b = tr.init("b", builtin_model("sugar_box"), T, 0)
    tr._update(b, step, 40_000_000)
    assert b.status is TrackStatus.LOST


def test_loss_criterion_period_comes_from_the_stream():
    """At 50 Hz, a 0.6 cm prediction every frame is 0.6 cm per period (lost at the
    1 cm limit only above it); the same stream judged per fixed 40 ms would call a
    2-period gap 0.3 cm. The tracker learns the period from the stamps it steps."""
    from vipose.service.vision.tracker import Tracker

    tr = Tracker(lambda a, b, c: np.zeros((len(a), 6)), None,
                 Intrinsics(640, 480, 600, 600, 319.5, 239.5))
    assert tr.period_s == pytest.approx(0.04)  # the configured default before any frame
    for k in range(6):
        tr._observe_stamp(k * 20_000_000)
    assert tr.period_s == pytest.approx(0.02)
    tr._observe_stamp(60 * 20_000_000)  # a 1.1 s gap is one interval among several
    assert tr.period_s == pytest.approx(0.02)  # the median ignores one outlier
