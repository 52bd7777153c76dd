"""The tracking step's state machine: loss, recovery, the gyro prior's start pose."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.datagen.models import builtin_model
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.geometry import apply_relative, axis_angle_to_matrix, make_pose
from vipose.service.vision.imu_propagation import DEFAULT_VISIBILITY_GATE, rotation_prior
from vipose.service.vision.tracker import (
    Tracker,
    TrackerConfig,
    TrackStatus,
    clamp_step,
    prior_gain,
    prior_settings,
    smoothed_velocity,
    velocity_step,
    visibility_share,
)

pytestmark = pytest.mark.render

INTR = Intrinsics(320, 240, 300, 300, 159.5, 119.5)
PERIOD = 40_000_000  # ns


class Scripted:
    """A predictor returning ``big`` for the frames in ``bad`` (by call), else zero."""

    def __init__(self, bad: set[int], big: float = 0.05) -> None:
        self.bad, self.big, self.calls = bad, big, 0

    def __call__(self, img_t, img_r, imu):
        k, self.calls = self.calls, self.calls + 1
        out = np.zeros((len(img_t), 6))
        if k in self.bad:
            out[:, 0] = self.big  # 5 cm a frame: over the 1 cm limit
        return out


def _run(tracker: Tracker, frames: int) -> list[TrackStatus]:
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    out = []
    for f in range(1, frames + 1):
        tracker.step(img, f * PERIOD)
        out.append(tracker.tracks["box"].status)
    return out


def test_a_lost_track_recovers_after_a_full_window_that_passes(renderer):
    predict = Scripted(bad={0, 1})
    tracker = Tracker(predict, renderer, INTR, TrackerConfig(recover_s=1.0, loss_min_frames=1))
    tracker.init("box", builtin_model("sugar_box"), make_pose(np.eye(3), [0, 0, 0.6]), 0)
    status = _run(tracker, 14)
    assert status[0] is TrackStatus.LOST  # 5 cm in one frame
    # stepped on while lost: its window starts afresh with the 2nd (bad) frame; once
    # it is full (frames 2..11: a mean of 0.5 cm, under the limit) the track is back
    assert predict.calls == 14
    assert all(s is TrackStatus.LOST for s in status[:10])
    assert status[10] is TrackStatus.TRACKING and tracker.tracks["box"].recoveries == 1
    assert tracker.tracks["box"].lost_reason == ""


def test_recovery_gives_up_after_recover_s_and_zero_holds_at_once(renderer):
    model = builtin_model("sugar_box")
    T = make_pose(np.eye(3), [0, 0, 0.6])
    late = Tracker(Scripted(bad=set(range(12))), renderer, INTR,
                   TrackerConfig(recover_s=0.2, loss_min_frames=1))  # 5 periods
    late.init("box", model, T, 0)
    _run(late, 20)
    assert late.tracks["box"].status is TrackStatus.LOST
    assert late.predict.calls == 6  # the loss frame + 5 frames of recovery, then held
    held = Tracker(Scripted(bad={0}), renderer, INTR,
                   TrackerConfig(recover_s=0.0, loss_min_frames=1))
    held.init("box", model, T, 0)
    assert _run(held, 12)[-1] is TrackStatus.LOST and held.predict.calls == 1


def test_the_step_starts_from_the_gyro_prior(renderer):
    """A zero residual leaves the object at the prior: orientation turned by the
    camera rotation, position kept; the render is made there too."""
    seen = []

    def predict(img_t, img_r, imu):
        seen.append(img_r.copy())
        return np.zeros((len(img_t), 6))

    R = axis_angle_to_matrix([0.0, 0.3, 0.0])
    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    model = builtin_model("sugar_box")
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    with_prior = Tracker(predict, renderer, INTR)
    with_prior.init("box", model, T, 0)
    with_prior.step(img, PERIOD, camera_rotation=lambda t0, t1: R)
    np.testing.assert_allclose(with_prior.tracks["box"].T_co, rotation_prior(T, R), atol=1e-12)
    without = Tracker(predict, renderer, INTR)
    without.init("box", model, T, 0)
    without.step(img, PERIOD, camera_rotation=lambda t0, t1: None)  # gyro does not cover it
    np.testing.assert_allclose(without.tracks["box"].T_co, T)
    assert not np.array_equal(seen[0], seen[1])  # rendered at the prior, not at T


def test_iterations_render_again_at_the_estimate_and_compose(renderer):
    """Two passes: the second renders at the first estimate and its correction is
    composed on top; the loss criterion judges the total."""
    calls = []

    def predict(img_t, img_r, imu):
        calls.append(imu)
        out = np.zeros((len(img_t), 6))
        out[:, 0] = 0.002  # 2 mm along x each pass
        return out

    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    tracker = Tracker(predict, renderer, INTR, TrackerConfig(iterations=2))
    tracker.init("box", builtin_model("sugar_box"), T, 0)
    tracker.step(img, PERIOD, imu=np.zeros((6, 200), np.float32))
    np.testing.assert_allclose(tracker.tracks["box"].T_co[:3, 3], [0.004, 0.0, 0.6], atol=1e-12)
    np.testing.assert_allclose(tracker.tracks["box"].last_delta[:3], [0.004, 0, 0], atol=1e-12)
    assert calls[0] is not None and calls[1] is None  # the IMU only in the first pass


def test_prior_gain_scales_the_residual_by_hand():
    d = np.array([0.01, -0.02, 0.03, 0.1, 0.2, -0.3])
    assert prior_gain(d, 1.0, 1.0) is d
    np.testing.assert_allclose(prior_gain(d, 0.5, 0.25),
                               [0.005, -0.01, 0.015, 0.025, 0.05, -0.075])


def test_prior_gains_apply_from_the_prior_only(renderer):
    """The gains scale the network's residual when the step starts from the gyro
    prior; without a prior the network's whole prediction is applied."""
    d = np.array([0.004, 0.0, 0.0, 0.0, 0.02, 0.0])

    def predict(img_t, img_r, imu):
        return np.tile(d, (len(img_t), 1))

    R = axis_angle_to_matrix([0.0, 0.1, 0.0])
    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    cfg = TrackerConfig(prior_rotation_gain=0.5, prior_translation_gain=0.25)
    gained = Tracker(predict, renderer, INTR, cfg)
    gained.init("box", builtin_model("sugar_box"), T, 0)
    gained.step(img, PERIOD, camera_rotation=lambda t0, t1: R)
    want = apply_relative(rotation_prior(T, R), [0.001, 0, 0, 0, 0.01, 0])
    np.testing.assert_allclose(gained.tracks["box"].T_co, want, atol=1e-12)
    plain = Tracker(predict, renderer, INTR, cfg)
    plain.init("box", builtin_model("sugar_box"), T, 0)
    plain.step(img, PERIOD)  # no gyro: the whole prediction
    np.testing.assert_allclose(plain.tracks["box"].T_co, apply_relative(T, d), atol=1e-12)


def test_clamp_step_shortens_only_what_is_too_long():
    d = np.array([0.003, 0.004, 0.0, 0.0, 0.0, 0.2])  # 5 mm, 0.2 rad
    out = clamp_step(d, max_rotation=0.1, max_translation=0.01)
    np.testing.assert_allclose(out, [0.003, 0.004, 0.0, 0.0, 0.0, 0.1])  # rotation halved
    out = clamp_step(d, max_rotation=1.0, max_translation=0.0025)
    np.testing.assert_allclose(out, [0.0015, 0.002, 0.0, 0.0, 0.0, 0.2])  # 5 mm -> 2.5 mm
    np.testing.assert_array_equal(clamp_step(d, 1.0, 1.0), d)


def test_prior_settings_from_user_units():
    got = prior_settings(0.5, 1.0, 2.0, 5.0)
    assert got["prior_rotation_gain"] == 0.5 and got["prior_translation_gain"] == 1.0
    assert got["prior_max_step"] == pytest.approx((np.deg2rad(2.0), 0.005))
    assert prior_settings(1.0, 1.0, 0.0, 5.0)["prior_max_step"] is None  # 0 = no limit
    TrackerConfig(**got)  # the keywords are the config's


def test_smoothed_velocity_and_step_by_hand():
    v = smoothed_velocity(np.zeros(3), [0.0, 0.0, 0.5], [0.004, 0.0, 0.5], 0.04, 0.5)
    np.testing.assert_allclose(v, [0.05, 0.0, 0.0])  # half of 4 mm / 40 ms
    v = smoothed_velocity(v, [0.004, 0.0, 0.5], [0.008, 0.0, 0.5], 0.04, 0.5)
    np.testing.assert_allclose(v, [0.075, 0.0, 0.0])
    np.testing.assert_array_equal(smoothed_velocity(v, [0, 0, 0], [1, 1, 1], 0.0, 0.5), v)
    np.testing.assert_allclose(velocity_step([0.1, 0.0, -0.2], 0.04, 0.5), [0.002, 0, -0.004])
    np.testing.assert_array_equal(velocity_step([0.1, 0.0, 0.0], -1.0, 1.0), np.zeros(3))


def test_the_prior_carries_the_velocity_of_the_estimates(renderer):
    """With ``prior_velocity`` the gyro prior's position moves on by that fraction
    of the smoothed velocity of the previous estimates; off (0) it stays put; a
    loss forgets the velocity."""
    step = np.array([0.004, 0.0, 0.0, 0.0, 0.0, 0.0])  # the network moves it 4 mm a frame

    def predict(img_t, img_r, imu):
        return np.tile(step, (len(img_t), 1))

    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    R = np.eye(3)
    trk = Tracker(predict, renderer, INTR, TrackerConfig(prior_velocity=0.5))
    tr = trk.init("box", builtin_model("sugar_box"), T, 0)
    np.testing.assert_allclose(trk.start_pose(tr, PERIOD, lambda t0, t1: R), T)  # no motion yet
    trk.step(img, PERIOD, camera_rotation=lambda t0, t1: R)
    np.testing.assert_allclose(tr.velocity, [0.05, 0.0, 0.0])  # EMA of 0.1 m/s from rest
    start = trk.start_pose(tr, 2 * PERIOD, lambda t0, t1: R)
    np.testing.assert_allclose(start[:3, 3] - tr.T_co[:3, 3], [0.001, 0, 0])  # 0.5 * 0.05 * 0.04
    off = Tracker(predict, renderer, INTR, TrackerConfig(prior_velocity=0.0))
    tr_off = off.init("box", builtin_model("sugar_box"), T, 0)
    off.step(img, PERIOD, camera_rotation=lambda t0, t1: R)
    np.testing.assert_allclose(off.start_pose(tr_off, 2 * PERIOD, lambda t0, t1: R), tr_off.T_co)
    trk._lose(tr, "test")
    np.testing.assert_array_equal(tr.velocity, np.zeros(3))


def test_loss_min_frames_waits_for_a_fuller_window(renderer):
    """The paper's criterion judges whatever the window holds (one wild first
    residual declares a loss); with ``loss_min_frames`` it waits for that many."""
    paper = Tracker(Scripted({0}), renderer, INTR,
                    TrackerConfig(recover_s=0.0, loss_min_frames=1))
    paper.init("box", builtin_model("sugar_box"), make_pose(np.eye(3), [0.0, 0.0, 0.6]), 0)
    assert _run(paper, 1) == [TrackStatus.LOST]
    patient = Tracker(Scripted({0}), renderer, INTR,
                      TrackerConfig(recover_s=0.0, loss_min_frames=3))
    patient.init("box", builtin_model("sugar_box"), make_pose(np.eye(3), [0.0, 0.0, 0.6]), 0)
    # 5 cm then nothing: the mean over 3 frames is 1.7 cm, still over 1 cm at the 3rd
    assert _run(patient, 4) == [TrackStatus.TRACKING, TrackStatus.TRACKING,
                                TrackStatus.LOST, TrackStatus.LOST]


def test_visibility_share_by_hand():
    assert visibility_share(0.05, 0.1, 0.3) == 0.0
    assert visibility_share(0.2, 0.1, 0.3) == pytest.approx(0.5)
    assert visibility_share(0.3, 0.1, 0.3) == 1.0
    assert visibility_share(0.9, 0.1, 0.3) == 1.0
    assert visibility_share(0.19, 0.2, 0.2) == 0.0 and visibility_share(0.2, 0.2, 0.2) == 1.0
    assert visibility_share(float("nan"), 0.1, 0.3) == 1.0  # nothing known: applied
    assert visibility_share(0.0, 0.0, 0.0) == 1.0  # (0, 0): off


class SeesPart:
    """A predictor of a fixed residual that also reports a visible share per call."""

    def __init__(self, d: np.ndarray, shares: list[float]) -> None:
        self.d, self.shares, self.last_visibility = d, shares, None

    def __call__(self, img_t, img_r, imu):
        self.last_visibility = np.full(len(img_t), self.shares.pop(0))
        return np.tile(self.d, (len(img_t), 1))


def test_the_visibility_gate_holds_the_prior_for_a_hidden_object(renderer):
    """From the prior, a residual is applied as the gate says for the visible share
    the network reported: none under lo, half midway, all above hi; from the
    previous pose (no gyro) the gate does not apply."""
    d = np.array([0.004, 0.0, 0.0, 0.0, 0.0, 0.0])
    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    R = np.eye(3)
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    cfg = TrackerConfig(prior_velocity=0.0, prior_rotation_gain=1.0, visibility_gate=(0.1, 0.3))
    predict = SeesPart(d, [0.05, 0.2, 0.8])
    tracker = Tracker(predict, renderer, INTR, cfg)
    tracker.init("box", builtin_model("sugar_box"), T, 0)
    xs = []
    for f in (1, 2, 3):
        tracker.step(img, f * PERIOD, camera_rotation=lambda t0, t1: R)
        xs.append(tracker.tracks["box"].T_co[0, 3])
    np.testing.assert_allclose(xs, [0.0, 0.002, 0.006], atol=1e-12)
    assert tracker.tracks["box"].visibility == pytest.approx(0.8)
    plain = Tracker(SeesPart(d, [0.0]), renderer, INTR, cfg)
    plain.init("box", builtin_model("sugar_box"), T, 0)
    plain.step(img, PERIOD)  # no gyro: the visual head's whole prediction
    np.testing.assert_allclose(plain.tracks["box"].T_co[0, 3], 0.004, atol=1e-12)
    off = Tracker(SeesPart(d, [0.0]), renderer, INTR,
                  TrackerConfig(prior_velocity=0.0, visibility_gate=(0.0, 0.0)))
    off.init("box", builtin_model("sugar_box"), T, 0)
    off.step(img, PERIOD, camera_rotation=lambda t0, t1: R)  # (0, 0): off
    np.testing.assert_allclose(off.tracks["box"].T_co[0, 3], 0.004, atol=1e-12)


def test_prior_settings_carry_the_visibility_gate():
    got = prior_settings(0.25, 1.0, 0.0, 0.0, 0.5, (0.1, 0.3))
    assert got["visibility_gate"] == (0.1, 0.3)
    assert TrackerConfig(**got).visibility_gate == (0.1, 0.3)
    assert prior_settings(0.25, 1.0, 0.0, 0.0)["visibility_gate"] == DEFAULT_VISIBILITY_GATE


def test_the_inertial_filter_predicts_the_prior_position(renderer):
    """With ``translation_filter`` and the accelerometer's terms, a new track's
    filter starts with the velocity that keeps the object in view (the first prior
    is the plain gyro prior), later priors are the filter's prediction (``p + w dt
    - D``, turned by the camera rotation), and the filter's state follows; without
    the terms the step falls back to the velocity model and the filter starts
    afresh; a loss forgets it."""
    from vipose.service.vision.translation_filter import TranslationFilter, filter_predict

    T = make_pose(np.eye(3), [0.0, 0.0, 0.6])
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    R = axis_angle_to_matrix([0.0, 0.1, 0.0])
    D = np.array([0.002, -0.001, 0.003])  # the camera moved on by D beyond v0 dt

    def terms(t0, t1):
        return np.zeros(3), D

    cfg = TranslationFilter()
    trk = Tracker(lambda a, b, c: np.zeros((len(a), 6)), renderer, INTR,
                  TrackerConfig(translation_filter=cfg))
    tr = trk.init("box", builtin_model("sugar_box"), T, 0)
    start = trk.start_pose(tr, PERIOD, lambda t0, t1: R, terms)
    np.testing.assert_allclose(start[:3, 3], T[:3, 3], atol=1e-12)  # kept in view
    np.testing.assert_allclose(start[:3, :3], R, atol=1e-12)
    trk.step(img, PERIOD, camera_rotation=lambda t0, t1: R, camera_translation=terms)
    np.testing.assert_allclose(tr.T_co, start, atol=1e-12)
    assert tr.position_filter is not None
    np.testing.assert_allclose(tr.position_filter.position, start[:3, 3], atol=1e-12)
    expected = filter_predict(tr.position_filter, PERIOD * 1e-9, R, np.zeros(3), D, cfg)
    second = trk.start_pose(tr, 2 * PERIOD, lambda t0, t1: R, terms)
    np.testing.assert_allclose(second[:3, 3], expected.position, atol=1e-12)
    assert np.linalg.norm(second[:3, 3] - start[:3, 3]) > 1e-3  # the filter moved it
    trk.step(img, 2 * PERIOD, camera_rotation=lambda t0, t1: np.eye(3),
             camera_translation=lambda t0, t1: None)  # no accelerometer this frame
    assert tr.position_filter is None
    trk.step(img, 3 * PERIOD, camera_rotation=lambda t0, t1: np.eye(3), camera_translation=terms)
    assert tr.position_filter is not None
    trk._lose(tr, "test")
    assert tr.position_filter is None
