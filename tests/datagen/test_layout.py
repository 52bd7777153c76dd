"""Object placement on the table."""

import numpy as np
import pytest

from vipose.datagen.layout import layout_objects, resting_rotation

EXTENTS = [np.array(e) for e in ([0.16, 0.21, 0.07], [0.09, 0.175, 0.045], [0.068, 0.068, 0.10],
                                 [0.095, 0.19, 0.06], [0.2, 0.12, 0.04])]


def _box_corners(ext):
    return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * ext / 2


@pytest.mark.parametrize("up", [0, 1, 2])
def test_resting_rotation_puts_axis_up(up):
    R = resting_rotation(up, 0.7)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ np.eye(3)[up], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(resting_rotation(up, 0.7, flip=True) @ np.eye(3)[up], [0, 0, -1],
                               atol=1e-12)


@pytest.mark.parametrize("occ", ["none", "medium", "heavy"])
def test_objects_rest_on_the_table_without_overlap(occ):
    for seed in range(20):
        pl = layout_objects(np.random.default_rng(seed), EXTENTS, occ)
        assert len(pl.T_wo) == 5
        xy = []
        for T, ext in zip(pl.T_wo, EXTENTS, strict=True):
            c = _box_corners(ext) @ T[:3, :3].T + T[:3, 3]
            assert c[:, 2].min() == pytest.approx(0.0, abs=1e-12)
            xy.append(T[:2, 3])
        d = [np.linalg.norm(a - b) for i, a in enumerate(xy) for b in xy[i + 1:]]
        assert min(d) > 0.03
        assert len(pl.distractor_T_wo) == (3 if occ == "heavy" else 0)
    spread = lambda o: np.mean([np.linalg.norm(T[:2, 3]) for s in range(10)  # noqa: E731
                                for T in layout_objects(np.random.default_rng(s), EXTENTS, o).T_wo])
    assert spread("none") > spread("medium") > 0.0


def test_layout_is_deterministic_and_validates():
    a = layout_objects(np.random.default_rng(7), EXTENTS, "heavy")
    b = layout_objects(np.random.default_rng(7), EXTENTS, "heavy")
    for x, y in zip(a.T_wo + a.distractor_T_wo, b.T_wo + b.distractor_T_wo, strict=True):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError):
        layout_objects(np.random.default_rng(0), EXTENTS, "extreme")
