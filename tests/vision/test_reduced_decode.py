"""Reduced JPEG decoding for the tracker's crops: what a 1/2 or 1/4 decode gives
the crop equals what the full decode gives, where the policy allows it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vipose.service.vision.camera import CropBox, Intrinsics, crop_image
from vipose.service.vision.meshes import model_from_trimesh
from vipose.service.vision.sequence import decode_image
from vipose.service.vision.tracker import (
    Tracker,
    TrackerConfig,
    _scale_box,
    frame_decode_reduction,
)

INTR = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)


def _smooth_jpeg(seed: int = 0) -> tuple[bytes, np.ndarray]:
    """A 640x480 JPEG of smooth structure (blurred noise + gradients): the content a
    crop at 1/2 or 1/4 of the frame's resolution keeps."""
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (480 // 16, 640 // 16, 3)).astype(np.float32)
    img = cv2.resize(noise, (640, 480), interpolation=cv2.INTER_CUBIC)
    img += np.linspace(0, 60, 640, dtype=np.float32)[None, :, None]
    img = np.clip(img, 0, 255).astype(np.uint8)
    ok, data = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return data.tobytes(), img


@pytest.mark.parametrize("r", [2, 4])
def test_crop_of_reduced_decode_matches_crop_of_full_decode(r):
    data, _ = _smooth_jpeg()
    full = decode_image(data, "jpeg", 640, 480)
    small = decode_image(data, "jpeg", 640, 480, reduced=r)
    assert small.shape == (480 // r, 640 // r, 3)
    for box in (CropBox(300.2, 250.7, 4.3 * 160, 4.3 * 120), CropBox(200.0, 180.5, 660, 500),
                CropBox(600.0, 50.0, 700, 525)):  # the last leaves the frame
        want = crop_image(full, box, 160, 120).astype(np.int16)
        got = crop_image(small, _scale_box(box, r), 160, 120).astype(np.int16)
        diff = np.abs(got - want).mean()
        # The same window, up to the decoder's smoothing (and the full path's own
        # aliasing at 4x): 0.3-0.7 levels at 1/2, 0.8-2.5 at 1/4. Mapping the
        # window by u / r instead (a (r - 1) / 2 pixel shift) is 4x worse.
        naive = CropBox(box.u / r, box.v / r, box.w / r, box.h / r)
        shifted = np.abs(crop_image(small, naive, 160, 120).astype(np.int16) - want).mean()
        assert diff < {2: 1.0, 4: 3.0}[r], (r, box, diff)
        assert diff < 0.5 * shifted, (r, box, diff, shifted)


def test_scaled_box_maps_pixel_centres():
    # reduced pixel i covers full pixels r*i .. r*i + r - 1: its centre is r*i + (r-1)/2
    b = _scale_box(CropBox(3.5, 1.5, 8.0, 4.0), 2)
    assert (b.u, b.v, b.w, b.h) == (1.5, 0.5, 4.0, 2.0)


def _box_model():
    import trimesh

    mesh = trimesh.creation.box((0.2, 0.15, 0.1))
    return model_from_trimesh(mesh, name="b", content_hash="ab" * 32)


def _pose(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def test_frame_decode_reduction_follows_distance_and_skips_objects_behind():
    m = _box_model()
    near, mid, far = _pose(0.25), _pose(0.5), _pose(2.0)
    def red(*crops, encoding="jpeg"):
        return frame_decode_reduction(INTR, crops, encoding)

    assert red((m, near, (120, 160))) == 4
    assert red((m, mid, (120, 160))) == 2
    assert red((m, far, (120, 160))) == 1
    assert red((m, near, (120, 160)), (m, far, (120, 160))) == 1
    assert red((m, mid, (240, 320))) == 1  # the paper's size needs twice the window
    assert red((m, near, (120, 160)), (m, _pose(-1.0), (120, 160))) == 4  # behind: no crop
    # raw and PNG frames are never reduced (striding a raw frame would alias)
    assert red((m, near, (120, 160)), encoding="rgb8") == 1
    assert red((m, near, (120, 160)), encoding="png") == 1


def test_tracker_decode_reduction_uses_tracking_objects_and_can_be_off():
    m = _box_model()
    noop = lambda a, b, c: np.zeros((len(a), 6))  # noqa: E731
    for on, want in ((True, 2), (False, 1)):
        tr = Tracker(noop, renderer=None, intr=INTR, config=TrackerConfig(reduced_decode=on))
        tr.init("a", m, _pose(0.5), 0)
        tr.init("b", m, _pose(2.0), 0)
        assert tr.decode_reduction("jpeg", ["a"]) == want
        assert tr.decode_reduction("jpeg") == 1  # b's crop needs the full frame
        tr.tracks["b"].status = tr.tracks["b"].status.LOST
        assert tr.decode_reduction("jpeg") == want  # a lost object is not cropped
        assert tr.decode_reduction("bgr8") == 1
