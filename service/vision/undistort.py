"""Lens undistortion: a distorted camera frame resampled into the pinhole frame of the
same camera matrix, before the tracker sees it.

The tracker's geometry (crops, renders, projections) is pinhole. A camera whose
CameraInfo carries distortion (``plumb_bob``, ``rational_polynomial``: OpenCV's
k1 k2 p1 p2 k3 [k4 k5 k6]; ``equidistant``: the fisheye model k1..k4) has each
decoded frame remapped once into the *rectified* image: same size, same K, no
rotation (R = I), so poses stay in the camera's optical frame and nothing
downstream changes. The maps (OpenCV's ``initUndistortRectifyMap``) are cached
per intrinsics and image size (a frame decoded at 1/2 or 1/4 gets maps of its
own, from the camera matrix scaled with pixel centres kept).

:func:`distort_maps` is the inverse direction, for synthesizing distorted frames
from pinhole renders.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import cv2
import numpy as np

from .camera import Intrinsics

__all__ = [
    "DISTORTION_MODELS",
    "distort_maps",
    "distortion_coefficients",
    "scaled_K",
    "undistort_image",
    "undistort_maps",
    "undistort_pixels",
]

#: Models undone here -> number of coefficients OpenCV takes for them.
DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}

_CACHE_SIZE = 8
_cache: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
_lock = threading.Lock()


def distortion_coefficients(intr: Intrinsics) -> np.ndarray | None:
    """The coefficients to undo (float64, OpenCV's length for the model), or None
    when the frames are already pinhole: model ``none``, no coefficients, all zero.

    Raises ValueError for an unknown model or a wrong number of coefficients.
    """
    D = np.asarray(intr.D, dtype=np.float64).reshape(-1)
    if intr.distortion_model in ("none", "") or not np.any(D):
        return None
    n = DISTORTION_MODELS.get(intr.distortion_model)
    if n is None:
        raise ValueError(f"distortion model {intr.distortion_model!r} cannot be undone; "
                         f"expected one of {sorted(DISTORTION_MODELS)} or none")
    if intr.distortion_model == "plumb_bob" and D.size == 4:
        D = np.append(D, 0.0)  # k3 left out
    if D.size != n:
        raise ValueError(f"{intr.distortion_model} takes {n} coefficients, got {D.size}")
    return D


def scaled_K(intr: Intrinsics, width: int, height: int) -> np.ndarray:
    """The camera matrix of ``intr`` for the same view sampled at ``width`` x ``height``
    (a reduced decode), pixel centres kept: ``c' = (c + 0.5) * s - 0.5``."""
    sx, sy = width / intr.width, height / intr.height
    return np.array([[intr.fx * sx, 0.0, (intr.cx + 0.5) * sx - 0.5],
                     [0.0, intr.fy * sy, (intr.cy + 0.5) * sy - 0.5],
                     [0.0, 0.0, 1.0]])


def undistort_maps(intr: Intrinsics, width: int | None = None, height: int | None = None
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """OpenCV remap maps (fixed point, CV_16SC2) from the rectified image of
    ``width`` x ``height`` (default: the camera's size) to the distorted frame; None
    when there is nothing to undo. Cached."""
    D = distortion_coefficients(intr)
    if D is None:
        return None
    w = intr.width if width is None else int(width)
    h = intr.height if height is None else int(height)
    key = (intr, w, h)
    with _lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
            return hit
    K = scaled_K(intr, w, h)
    if intr.distortion_model == "equidistant":
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, (w, h), cv2.CV_16SC2)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(K, D, None, K, (w, h), cv2.CV_16SC2)
    with _lock:
        _cache[key] = (m1, m2)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return m1, m2


def undistort_image(image: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """``image`` (H x W [x C], the camera's frame at any decode size) resampled into
    the pinhole frame of the same camera matrix (bilinear; parts with no source
    are black). Returned as is when the camera has no distortion."""
    h, w = image.shape[:2]
    maps = undistort_maps(intr, w, h)
    if maps is None:
        return image
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def undistort_pixels(intr: Intrinsics, pixels: np.ndarray, K_out: np.ndarray | None = None
                     ) -> np.ndarray:
    """Where the distorted pixels (N, 2) of the camera land in a pinhole image of camera
    matrix ``K_out`` (default the camera's own K): float64 (N, 2)."""
    pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    D = distortion_coefficients(intr)
    K_out = intr.K if K_out is None else np.asarray(K_out, dtype=np.float64)
    if D is None:
        norm = (pts.reshape(-1, 2) - intr.K[:2, 2]) / [intr.fx, intr.fy]
        return norm * [K_out[0, 0], K_out[1, 1]] + K_out[:2, 2]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
    if intr.distortion_model == "equidistant":
        out = cv2.fisheye.undistortPoints(pts, intr.K, D, R=np.eye(3), P=K_out, criteria=crit)
    else:
        out = cv2.undistortPoints(pts, intr.K, D, R=np.eye(3), P=K_out, criteria=crit)
    return out.reshape(-1, 2)


def distort_maps(intr: Intrinsics, K_src: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float32 maps (H x W each, the camera's size) giving, for every pixel of the
    camera's distorted frame, where to sample a pinhole image of camera matrix
    ``K_src`` (a render, possibly on a larger canvas): ``cv2.remap(render, *maps)``
    makes the frame the distorted camera would have seen."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64),
                       np.arange(intr.height, dtype=np.float64))
    src = undistort_pixels(intr, np.stack([u.ravel(), v.ravel()], axis=1), K_src)
    shape = (intr.height, intr.width)
    return (src[:, 0].reshape(shape).astype(np.float32),
            src[:, 1].reshape(shape).astype(np.float32))
