"""The pipelined step (network of one half overlapping the render of the other)
gives exactly the poses of the one-batch step."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.service.vision.builtin_objects import BUILTIN_OBJECTS, builtin_model
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.renderer import Renderer
from vipose.service.vision.tracker import Tracker, TrackerConfig

pytestmark = pytest.mark.render


def _image_dependent(img_t, img_r, imu):
    """Each sample's delta depends on its own crops only (as a network's does)."""
    a = img_t.reshape(len(img_t), -1).mean(1) / 255.0
    b = img_r.reshape(len(img_r), -1).mean(1) / 255.0
    out = np.zeros((len(img_t), 6))
    out[:, 0] = 0.002 * (a - b)
    out[:, 4] = 0.01 * b
    out[:, 2] = 0.0 if imu is None else 1e-4 * imu[:, 0, -1]
    return out


def _run(pipeline: bool, n_objects: int) -> tuple[dict[str, np.ndarray], float]:
    intr = Intrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
    rng = np.random.default_rng(0)
    with Renderer() as r:
        t = Tracker(_image_dependent, r, intr, TrackerConfig(net_hw=(48, 64), pipeline=pipeline))
        for i, name in enumerate(BUILTIN_OBJECTS[:n_objects]):
            T = np.eye(4)
            T[:3, 3] = [0.12 * (i - 2), 0.02 * i, 0.7]
            t.init(name, builtin_model(name), T, 0)
        start = {o: tr.T_co.copy() for o, tr in t.tracks.items()}
        images = rng.integers(0, 256, (4, 240, 320, 3), dtype=np.uint8)
        imu = rng.standard_normal((6, 200)).astype(np.float32)
        wall = 0.0
        for k, img in enumerate(images, start=1):
            wall += t.step(img, k * 40_000_000, imu).wall_s
        t.close()
        return {o: (start[o], tr.T_co.copy()) for o, tr in t.tracks.items()}, wall


@pytest.mark.parametrize("n", [1, 2, 5])
def test_pipelined_step_equals_one_batch(n):
    piped, wall = _run(True, n)
    batched, _ = _run(False, n)
    assert set(piped) == set(batched) == set(BUILTIN_OBJECTS[:n])
    for o, (start, end) in piped.items():
        np.testing.assert_array_equal(end, batched[o][1])
        assert not np.allclose(end, start)  # the poses really moved
    assert wall > 0
