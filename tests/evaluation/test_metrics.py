"""Metrics: ADD, ADD-S, AUC on hand-computed cases and properties."""

import numpy as np
import pytest

from vipose.evaluation.metrics import accuracy_curve, add_error, adds_error, auc, auc_table
from vipose.service.vision import geometry as g


def cube_points(n: int = 500, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.05, 0.05, (n, 3))


def test_identical_poses_score_perfectly():
    pts = cube_points()
    T = g.make_pose(g.axis_angle_to_matrix([0.1, 0.2, 0.3]), [0, 0, 0.7])
    assert add_error(pts, T, T) == 0.0
    assert adds_error(pts, T, T) == 0.0
    assert auc([0.0] * 10) == pytest.approx(100.0)


def test_add_of_a_pure_translation_is_its_length():
    pts = cube_points()
    T = g.make_pose(np.eye(3), [0, 0, 1])
    T2 = g.make_pose(np.eye(3), [0.03, 0.04, 1])
    assert add_error(pts, T, T2) == pytest.approx(0.05)


def test_adds_never_above_add_and_zero_for_symmetry():
    rng = np.random.default_rng(3)
    pts = cube_points(300)
    for _ in range(50):
        A = g.make_pose(g.axis_angle_to_matrix(rng.normal(0, 1, 3)), rng.normal(0, 0.1, 3))
        B = g.apply_relative(A, g.sample_relative(rng))
        assert adds_error(pts, A, B) <= add_error(pts, A, B) + 1e-12
    # a ring of points rotated about its axis: ADD large, ADD-S ~ 0
    a = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    ring = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), np.zeros_like(a)], axis=1)
    T = g.make_pose(np.eye(3), [0, 0, 1])
    Tr = g.make_pose(g.axis_angle_to_matrix([0, 0, 1.0]), [0, 0, 1])
    assert add_error(ring, T, Tr) > 0.04
    assert adds_error(ring, T, Tr) < 1e-4


def test_auc_hand_integrated():
    # sorted errors 0.02, 0.05 (hits), 0.2 (miss, > 10 cm): accuracy 1/3, 2/3.
    # VOC steps over recall [0, .02, .05, .1] with running-max precision
    # [1/3, 2/3, 2/3]: (.02*1/3 + .03*2/3 + .05*2/3) / .1 = 0.6 -> 60.
    assert auc([0.05, 0.2, 0.02]) == pytest.approx(60.0)
    # all misses, empty, NaN
    assert auc([0.2, 0.5]) == 0.0
    assert auc([]) == 0.0
    assert auc([np.nan, 0.0]) == pytest.approx(50.0)
    # The toolbox's VOC step takes each interval at its right end: one hit at
    # exactly 10 cm counts for the whole range (a known quirk, kept for comparability).
    assert auc([0.1]) == pytest.approx(100.0)
    assert auc([0.0, 0.1]) == pytest.approx(100.0)
    # evenly spread hits: steps at .025/.05/.075/.1 with accuracy 1/4..1 -> 62.5
    assert auc([0.025, 0.05, 0.075, 0.1]) == pytest.approx(62.5)


def test_auc_monotone_in_errors():
    rng = np.random.default_rng(4)
    e = rng.uniform(0, 0.15, 200)
    assert auc(e * 0.5) >= auc(e) >= auc(e * 1.5)


def test_auc_table_pooled_and_curve():
    t = auc_table({"a": [0.0, 0.0], "b": [0.2, 0.2]})
    assert t["a"] == pytest.approx(100.0) and t["b"] == 0.0
    assert t["pooled"] == pytest.approx(50.0)
    with pytest.raises(ValueError):
        auc_table({"pooled": [0.0]})
    thr, acc = accuracy_curve([0.0, 0.05, 0.2], n=11)
    assert thr[-1] == pytest.approx(0.1)
    np.testing.assert_allclose(acc[[0, 4, 5, 10]], [1 / 3, 1 / 3, 2 / 3, 2 / 3])
