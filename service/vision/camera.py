"""Pinhole camera, projection, the paper's enlarged crop box, crop intrinsics.

Pixel convention (OpenCV): pixel ``(u, v)`` has its centre at integer
coordinates, column ``u`` right, row ``v`` down; the image spans
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. Camera frame: x right, y down, z forward.

The tracker crops the new frame and renders the object straight into the same
window at network resolution: :func:`crop_intrinsics` gives the intrinsics of
that window, :func:`crop_image` resamples a real image into it, and both map a
3D point to the same crop pixel.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

__all__ = [
    "JPEG_REDUCTIONS",
    "CropBox",
    "Intrinsics",
    "decode_reduction",
    "crop_affine",
    "crop_image",
    "crop_intrinsics",
    "enlarged_box",
    "project",
    "project_points",
]

PAPER_LAMBDA = 1.4


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, with the image size.

    ``distortion_model`` and ``D`` follow sensor_msgs/CameraInfo; the geometry
    here is pinhole: frames are undistorted into the frame of ``K`` before use
    (:mod:`.undistort`).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "plumb_bob"
    D: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be finite and positive, got fx={self.fx}, "
                             f"fy={self.fy}, cx={self.cx}, cy={self.cy}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def aspect(self) -> float:
        """Width / height (the paper's ``r``)."""
        return self.width / self.height

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> Intrinsics:
        """From a 3x3 camera matrix (skew must be zero)."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        if abs(K[0, 1]) > 1e-9:
            raise ValueError("camera matrix with skew is not supported")
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]),
                   float(K[0, 2]), float(K[1, 2]))

    @classmethod
    def from_camera_info(cls, info: Mapping[str, Any] | Any) -> Intrinsics:
        """From a CameraInfo-like mapping or object: ``width``, ``height``, ``K``
        (9 numbers, row major, or 3x3), optional ``distortion_model`` and ``D``."""
        get = info.get if isinstance(info, Mapping) else lambda k, d=None: getattr(info, k, d)
        K = np.asarray(get("K"), dtype=np.float64).reshape(3, 3)
        base = cls.from_K(K, int(get("width")), int(get("height")))
        D_raw = get("D", None)  # may be a numpy array: no truth-value test
        D = () if D_raw is None else tuple(float(x) for x in np.asarray(D_raw).reshape(-1))
        return cls(base.width, base.height, base.fx, base.fy, base.cx, base.cy,
                   str(get("distortion_model", "plumb_bob") or "plumb_bob"), D)

    def scaled(self, s: float) -> Intrinsics:
        """The same camera sampled at ``s`` times the resolution (pixel centres kept)."""
        w, h = round(self.width * s), round(self.height * s)
        sx, sy = w / self.width, h / self.height
        return Intrinsics(w, h, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, self.distortion_model, self.D)


def project(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3); points need ``z > 0``."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    uvw = P @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def project_points(K: np.ndarray, T_co: np.ndarray, points_obj: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of object-frame points under pose ``T_co``."""
    T = np.asarray(T_co, dtype=np.float64)
    P = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    return project(K, P)


@dataclass(frozen=True)
class CropBox:
    """An axis-aligned window of the image, in pixels (OpenCV convention).

    ``(u, v)`` is the window's centre, ``w`` x ``h`` its size; it may extend
    past the image borders.
    """

    u: float
    v: float
    w: float
    h: float

    @property
    def left(self) -> float:
        """Left edge (continuous pixel coordinates: pixel centres at integers)."""
        return self.u - self.w / 2.0

    @property
    def top(self) -> float:
        """Top edge (continuous pixel coordinates)."""
        return self.v - self.h / 2.0


def enlarged_box(
    intr: Intrinsics,
    T_co: np.ndarray,
    bbox_corners: np.ndarray,
    centre: np.ndarray,
    lam: float = PAPER_LAMBDA,
    min_size: float = 8.0,
) -> CropBox:
    """The paper's crop box from the pose ``xi_{t-1}``.

    Project the 8 corners of the model's 3D bounding box; ``x_size`` and
    ``y_size`` are their pixel extents; the centre is the projection of the
    model's 3D centre; with ``r`` = width / height of the image,
    ``h = lam * max(x_size / r, y_size)`` and ``w = lam * max(x_size, y_size * r)``
    (so ``w / h = r``: crops keep the image's aspect). ``min_size`` (pixels)
    keeps a far-away object from collapsing the window to nothing.
    Raises ValueError when the object is not in front of the camera.
    """
    T = np.asarray(T_co, dtype=np.float64)
    corners_cam = np.asarray(bbox_corners, dtype=np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    centre_cam = T[:3, :3] @ np.asarray(centre, dtype=np.float64).reshape(3) + T[:3, 3]
    if np.any(corners_cam[:, 2] <= 1e-6) or centre_cam[2] <= 1e-6:
        raise ValueError("object is behind or at the camera plane: no crop box")
    p = project(intr.K, corners_cam)
    c = project(intr.K, centre_cam)[0]
    x_size = float(p[:, 0].max() - p[:, 0].min())
    y_size = float(p[:, 1].max() - p[:, 1].min())
    r = intr.aspect
    h = max(lam * max(x_size / r, y_size), min_size)
    w = max(lam * max(x_size, y_size * r), min_size * r)
    return CropBox(float(c[0]), float(c[1]), w, h)


#: JPEG decode reductions (libjpeg's DCT scaling: OpenCV's IMREAD_REDUCED_COLOR_4
#: and _2), largest first.
JPEG_REDUCTIONS: tuple[int, ...] = (4, 2)


def decode_reduction(windows: Iterable[tuple[CropBox, int, int]],
                     choices: Sequence[int] = JPEG_REDUCTIONS) -> int:
    """The largest reduction ``r`` of ``choices`` at which every crop still shrinks.

    ``windows`` are (box in full-resolution pixels, out_w, out_h) of the crops a
    frame will give. A frame decoded at 1/r still has at least one pixel per crop
    pixel in every window when ``box.w >= r * out_w`` and ``box.h >= r * out_h``
    for all of them: the crops lose nothing a full decode would have given them,
    and a 640x480 JPEG decodes in about 0.6x the time at 1/2 (docs/performance.md).
    1 when no reduction qualifies, or there are no crops.
    """
    windows = list(windows)
    if not windows:
        return 1
    for r in sorted(choices, reverse=True):
        if all(box.w >= r * w and box.h >= r * h for box, w, h in windows):
            return int(r)
    return 1


def crop_affine(box: CropBox, out_w: int, out_h: int) -> np.ndarray:
    """2x3 affine map from full-image pixels to crop pixels (both OpenCV convention).

    The window's continuous extent ``[left, left + w]`` maps onto the crop's
    ``[-0.5, out_w - 0.5]``: ``x' = (x - left) * s - 0.5`` with ``s = out_w / w``.
    """
    sx, sy = out_w / box.w, out_h / box.h
    return np.array([[sx, 0.0, -box.left * sx - 0.5], [0.0, sy, -box.top * sy - 0.5]])


def crop_intrinsics(intr: Intrinsics, box: CropBox, out_w: int, out_h: int) -> Intrinsics:
    """Intrinsics of the crop window resampled to ``out_w`` x ``out_h`` pixels.

    A renderer given these draws straight into the crop: the same 3D point lands
    on the same crop pixel as projecting it into the full image and applying
    :func:`crop_affine`.
    """
    A = crop_affine(box, out_w, out_h)
    return Intrinsics(out_w, out_h, intr.fx * A[0, 0], intr.fy * A[1, 1],
                      intr.cx * A[0, 0] + A[0, 2], intr.cy * A[1, 1] + A[1, 2])


def crop_image(
    image: np.ndarray,
    box: CropBox,
    out_w: int,
    out_h: int,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Resample the window ``box`` of ``image`` (H x W [x C]) to ``out_h`` x ``out_w``.

    Parts of the window outside the image are black. Never fails for a window
    that leaves the image partly or entirely.
    """
    A = crop_affine(box, out_w, out_h)
    return cv2.warpAffine(image, A, (out_w, out_h), flags=interpolation,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
