"""Camera, projection, the paper's box, crop intrinsics and crops."""

import numpy as np
import pytest

from vipose.service.vision import geometry as g
from vipose.service.vision.camera import (
    CropBox,
    Intrinsics,
    crop_image,
    crop_intrinsics,
    enlarged_box,
    project,
    project_points,
)

INTR = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)


def box_corners(sx: float, sy: float, sz: float) -> np.ndarray:
    return np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2)
                     for z in (-sz / 2, sz / 2)])


def test_intrinsics_from_camera_info_and_validation():
    info = {"width": 640, "height": 480, "K": [600, 0, 320, 0, 610, 240, 0, 0, 1],
            "distortion_model": "plumb_bob", "D": [0.1, 0, 0, 0, 0]}
    i = Intrinsics.from_camera_info(info)
    assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height) == (600, 610, 320, 240, 640, 480)
    assert i.D[0] == 0.1
    np.testing.assert_array_equal(i.K, np.array(info["K"], dtype=float).reshape(3, 3))
    # numpy arrays (as decoded CameraInfo messages carry) work too, empty D included
    j = Intrinsics.from_camera_info({"width": 640, "height": 480, "K": np.array(info["K"]),
                                     "D": np.zeros(0)})
    assert j.D == () and j.fx == 600
    with pytest.raises(ValueError):
        Intrinsics(640, 480, -1.0, 600.0, 320, 240)
    with pytest.raises(ValueError):
        Intrinsics(0, 480, 600.0, 600.0, 320, 240)
    with pytest.raises(ValueError):
        Intrinsics(640, 480, float("nan"), 600.0, 320, 240)


def test_project_hand_case():
    uv = project(INTR.K, [[0.1, -0.05, 1.0], [0, 0, 2.0]])
    np.testing.assert_allclose(uv, [[379.5, 209.5], [319.5, 239.5]])


def test_scaled_keeps_pixel_centres():
    half = INTR.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    # the principal point at the image centre stays at the centre
    assert half.cx == pytest.approx(159.5) and half.cy == pytest.approx(119.5)


def test_enlarged_box_worked_example():
    # A 0.2 x 0.1 x 0.0 plate facing the camera at 1 m, centred on the axis.
    # Corners project to x in [259.5, 379.5] (x_size 120), y in [209.5, 269.5] (y_size 60).
    # r = 640/480 = 4/3; h = 1.4 max(120 / (4/3), 60) = 1.4 * 90 = 126;
    # w = 1.4 max(120, 60 * 4/3) = 168.
    corners = box_corners(0.2, 0.1, 0.0)
    T = g.make_pose(np.eye(3), [0, 0, 1.0])
    b = enlarged_box(INTR, T, corners, np.zeros(3))
    assert (b.u, b.v) == pytest.approx((319.5, 239.5))
    assert b.h == pytest.approx(126.0) and b.w == pytest.approx(168.0)
    assert b.w / b.h == pytest.approx(INTR.aspect)
    # tall object: y dominates. x_size 60, y_size 120 -> h = 168, w = 224
    b2 = enlarged_box(INTR, T, box_corners(0.1, 0.2, 0.0), np.zeros(3))
    assert b2.h == pytest.approx(168.0) and b2.w == pytest.approx(224.0)


def test_enlarged_box_centre_is_projected_model_centre():
    corners = box_corners(0.1, 0.1, 0.1) + [0.05, 0, 0]  # centre off the origin
    T = g.make_pose(g.axis_angle_to_matrix([0.3, 0.2, 0.1]), [0.1, 0.05, 0.8])
    b = enlarged_box(INTR, T, corners, np.array([0.05, 0, 0]))
    np.testing.assert_allclose([b.u, b.v], project_points(INTR.K, T, [[0.05, 0, 0]])[0])


def test_enlarged_box_behind_camera_raises():
    with pytest.raises(ValueError):
        enlarged_box(INTR, g.make_pose(np.eye(3), [0, 0, -1.0]), box_corners(.1, .1, .1),
                     np.zeros(3))


def _blob_image(u: float, v: float, w: int = 640, h: int = 480, sigma: float = 2.0):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img: np.ndarray) -> np.ndarray:
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    m = img.sum()
    return np.array([(xx * img).sum() / m, (yy * img).sum() / m])


@pytest.mark.parametrize("out", [(320, 240), (160, 120)])
def test_crop_intrinsics_agree_with_cropping_the_full_image(out):
    rng = np.random.default_rng(5)
    for _ in range(10):
        T = g.make_pose(g.axis_angle_to_matrix(rng.normal(0, 0.5, 3)),
                        [rng.uniform(-.1, .1), rng.uniform(-.1, .1), rng.uniform(.5, 1.0)])
        corners = box_corners(0.16, 0.21, 0.07)
        box = enlarged_box(INTR, T, corners, np.zeros(3))
        ci = crop_intrinsics(INTR, box, *out)
        assert (ci.width, ci.height) == out
        p_obj = rng.uniform(-0.05, 0.05, (1, 3))
        u, v = project_points(INTR.K, T, p_obj)[0]
        uc, vc = project_points(ci.K, T, p_obj)[0]
        # crop a blob drawn at the full-image projection; sigma large enough to
        # survive the down-sampling
        sigma = 3.0 * box.w / out[0]
        crop = crop_image(_blob_image(u, v, sigma=sigma), box, *out)
        np.testing.assert_allclose(_centroid(crop), [uc, vc], atol=0.1)


def test_crop_of_identity_box_is_identity():
    img = np.random.default_rng(6).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    box = CropBox(319.5, 239.5, 640, 480)
    np.testing.assert_array_equal(crop_image(img, box, 640, 480), img)
    ci = crop_intrinsics(INTR, box, 640, 480)
    np.testing.assert_allclose(ci.K, INTR.K)
    half = crop_intrinsics(INTR, box, 320, 240)
    np.testing.assert_allclose(half.K, INTR.scaled(0.5).K)


def test_crop_leaving_the_image_fills_black_and_never_fails():
    img = np.full((480, 640, 3), 200, np.uint8)
    # half outside on the right
    c = crop_image(img, CropBox(639.5, 239.5, 200, 150), 160, 120)
    assert c.shape == (120, 160, 3)
    assert c[:, :70].min() == 200 and c[:, 90:].max() == 0
    # entirely outside, huge, tiny
    assert crop_image(img, CropBox(-5000, -5000, 100, 75), 160, 120).max() == 0
    assert crop_image(img, CropBox(320, 240, 1e5, 7.5e4), 160, 120).shape == (120, 160, 3)
    assert crop_image(img, CropBox(320, 240, 0.5, 0.375), 160, 120).shape == (120, 160, 3)
    # grayscale works too
    assert crop_image(img[..., 0], CropBox(320, 240, 100, 75), 32, 24).shape == (24, 32)


def test_decode_reduction_hand_cases():
    from vipose.service.vision.camera import decode_reduction

    def win(w, h, out=(160, 120)):
        return (CropBox(320.0, 240.0, w, h), *out)

    assert decode_reduction([]) == 1  # nothing to crop
    assert decode_reduction([win(640, 480)]) == 4  # exactly 4x the network input
    assert decode_reduction([win(639.9, 480)]) == 2
    assert decode_reduction([win(320, 240)]) == 2
    assert decode_reduction([win(320, 239.9)]) == 1
    assert decode_reduction([win(100, 75)]) == 1
    # every crop must allow it: the smallest window decides
    assert decode_reduction([win(900, 700), win(330, 250)]) == 2
    assert decode_reduction([win(900, 700), win(330, 250), win(200, 150)]) == 1
    # per-crop output sizes (a paper-size network needs twice the window)
    assert decode_reduction([win(640, 480, (320, 240))]) == 2
    assert decode_reduction([win(640, 480)], choices=(2,)) == 2
    assert decode_reduction([win(640, 480)], choices=()) == 1
