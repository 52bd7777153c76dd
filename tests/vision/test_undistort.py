"""Lens undistortion (service/vision/undistort.py) against hand-computed and OpenCV-projected
cases: which cameras need it, the maps, the image, and the inverse maps of the synthesizer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.undistort import (
    distort_maps,
    distortion_coefficients,
    scaled_K,
    undistort_image,
    undistort_maps,
    undistort_pixels,
)

EUROC = (-0.28, 0.074, 0.0002, 0.00002, 0.0)
CAMERAS = {
    "plumb_bob": EUROC,
    "rational_polynomial": (-0.28, 0.074, 0.0002, 0.00002, 0.0, 0.01, 0.0, 0.0),
    "equidistant": (0.05, -0.01, 0.002, 0.0),
}


def _intr(model: str = "plumb_bob", D=EUROC) -> Intrinsics:
    return Intrinsics(640, 480, 610.0, 610.0, 319.5, 239.5, model, tuple(D))


def test_which_cameras_need_undistortion():
    assert distortion_coefficients(_intr("none", ())) is None
    assert distortion_coefficients(_intr("plumb_bob", (0.0,) * 5)) is None
    assert distortion_coefficients(_intr("plumb_bob", ())) is None  # Intrinsics' default
    np.testing.assert_array_equal(distortion_coefficients(_intr("plumb_bob", EUROC[:4])),
                                  [*EUROC[:4], 0.0])  # k3 left out
    with pytest.raises(ValueError, match="takes 8"):
        distortion_coefficients(_intr("rational_polynomial", EUROC))
    with pytest.raises(ValueError, match="cannot be undone"):
        distortion_coefficients(_intr("kannala", (0.1,)))
    img = np.zeros((480, 640, 3), np.uint8)
    assert undistort_image(img, _intr("none", ())) is img  # nothing to do: the same array


def test_scaled_K_keeps_pixel_centres():
    # 1/2 decode of 640x480: fx/2, and the centre of pixel 319.5 -> (319.5+0.5)/2-0.5 = 159.5
    np.testing.assert_allclose(scaled_K(_intr(), 320, 240),
                               [[305, 0, 159.5], [0, 305, 119.5], [0, 0, 1]])


@pytest.mark.parametrize("model", sorted(CAMERAS))
def test_undistort_pixels_inverts_opencv_projection(model):
    intr = _intr(model, CAMERAS[model])
    P = np.array([[0.1, 0.05, 1.0], [-0.3, 0.2, 1.0], [0.35, -0.25, 1.0], [0.0, 0.0, 2.0]])
    if model == "equidistant":
        dist, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                            intr.K, np.array(CAMERAS[model]))
    else:
        dist, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), intr.K,
                                    np.array(CAMERAS[model]))
    ideal = P[:, :2] / P[:, 2:] * 610.0 + [319.5, 239.5]  # the pinhole projection
    assert np.abs(dist.reshape(-1, 2) - ideal).max() > 5  # the lens moves them visibly
    np.testing.assert_allclose(undistort_pixels(intr, dist.reshape(-1, 2)), ideal, atol=1e-4)


def test_the_maps_point_at_the_distorted_pixels():
    intr = _intr()
    m1, m2 = undistort_maps(intr)
    assert undistort_maps(intr) is not None and undistort_maps(intr)[0] is m1  # cached
    # a rectified pixel's map entry is where OpenCV projects its ray through the lens
    fx = cv2.convertMaps(m1, m2, cv2.CV_32FC1)
    for u, v in [(100, 80), (600, 400), (319, 239)]:
        ray = np.array([[(u - 319.5) / 610.0, (v - 239.5) / 610.0, 1.0]])
        d, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), intr.K, np.array(EUROC))
        np.testing.assert_allclose([fx[0][v, u], fx[1][v, u]], d.reshape(2), atol=0.05)


@pytest.mark.parametrize("model", sorted(CAMERAS))
def test_distort_then_undistort_gives_the_pinhole_image_back(model):
    intr = _intr(model, CAMERAS[model])
    yy, xx = np.indices((480, 640))
    pinhole = cv2.GaussianBlur((((xx // 16 + yy // 16) % 2) * 255).astype(np.uint8), (7, 7), 2)
    distorted = cv2.remap(pinhole, *distort_maps(intr, intr.K), cv2.INTER_LINEAR)
    back = undistort_image(distorted, intr)
    c = (slice(100, 380), slice(120, 520))
    err_raw = np.abs(distorted[c].astype(float) - pinhole[c]).mean()
    err = np.abs(back[c].astype(float) - pinhole[c]).mean()
    assert err_raw > 10 and err < 3, (err_raw, err)
    # a frame decoded at 1/2 is undistorted with maps of its own size
    half = cv2.resize(distorted, (320, 240), interpolation=cv2.INTER_AREA)
    back2 = undistort_image(half, intr)
    ref = cv2.resize(pinhole, (320, 240), interpolation=cv2.INTER_AREA)
    c2 = (slice(50, 190), slice(60, 260))
    assert back2.shape == (240, 320) and np.abs(back2[c2].astype(float) - ref[c2]).mean() < 6
