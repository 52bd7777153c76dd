"""Pictures for people: accuracy-threshold curves and frames with the tracked model
drawn over them. OpenCV only (no plotting library needed)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from vipose.service.vision.camera import project_points
from vipose.service.vision.meshes import ObjectModel

__all__ = ["PALETTE", "contact_sheet", "draw_model", "plot_curves"]

# Distinct BGR colours (Okabe-Ito), for methods and objects.
PALETTE = [(0, 159, 230), (233, 180, 86), (115, 158, 0), (66, 228, 240), (178, 114, 0),
           (0, 94, 213), (167, 121, 204), (0, 0, 0)]


def plot_curves(curves: dict[str, tuple[np.ndarray, np.ndarray]], title: str,
                size: tuple[int, int] = (640, 420), x_label: str = "threshold (cm)",
                x_scale: float = 100.0) -> np.ndarray:
    """A BGR image of accuracy-vs-threshold curves: ``label -> (thresholds, accuracy)``."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 170, 40, 50
    pw, ph = w - left - right, h - top - bottom
    xmax = max(float(t.max()) for t, _ in curves.values()) * x_scale if curves else 1.0
    cv2.putText(img, title, (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for k in range(6):  # grid and ticks
        y = top + ph - int(ph * k / 5)
        cv2.line(img, (left, y), (left + pw, y), (225, 225, 225), 1)
        cv2.putText(img, f"{k * 20}%", (15, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1)
        x = left + int(pw * k / 5)
        cv2.line(img, (x, top), (x, top + ph), (225, 225, 225), 1)
        cv2.putText(img, f"{xmax * k / 5:g}", (x - 8, top + ph + 18), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (60, 60, 60), 1)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    cv2.putText(img, x_label, (left + pw // 2 - 50, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    for i, (label, (thr, acc)) in enumerate(curves.items()):
        col = PALETTE[i % len(PALETTE)]
        pts = np.stack([left + thr * x_scale / xmax * pw, top + ph - np.asarray(acc) * ph], 1)
        cv2.polylines(img, [pts.astype(np.int32)], False, col, 2, cv2.LINE_AA)
        y = top + 15 + 20 * i
        cv2.line(img, (left + pw + 10, y - 4), (left + pw + 30, y - 4), col, 3)
        cv2.putText(img, label[:20], (left + pw + 35, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return img


def draw_model(img_bgr: np.ndarray, K: np.ndarray, T_co: np.ndarray, model: ObjectModel,
               colour: tuple[int, int, int], label: str | None = None) -> np.ndarray:
    """Draw the model's 3D bounding box and axes at ``T_co`` onto a BGR image (in place)."""
    c = model.bbox_corners
    if (np.asarray(T_co)[:3, :3] @ c.T + np.asarray(T_co)[:3, 3:4])[2].min() <= 0.01:
        return img_bgr
    uv = project_points(K, T_co, c).astype(np.int32)
    # box edges join the corners that differ in exactly one coordinate
    same = np.isclose(c[:, None, :], c[None, :, :])
    for i, j in zip(*np.nonzero(same.sum(axis=2) == 2), strict=True):
        if j > i:
            cv2.line(img_bgr, tuple(uv[i]), tuple(uv[j]), colour, 2, cv2.LINE_AA)
    ax = np.vstack([model.centre, model.centre + np.eye(3) * model.extent.max() * 0.5])
    a = project_points(K, T_co, ax).astype(np.int32)
    for k, col in enumerate([(0, 0, 255), (0, 200, 0), (255, 0, 0)]):
        cv2.line(img_bgr, tuple(a[0]), tuple(a[k + 1]), col, 2, cv2.LINE_AA)
    if label:
        cv2.putText(img_bgr, label, tuple(uv.min(axis=0) + [0, -4]), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, colour, 1, cv2.LINE_AA)
    return img_bgr


def contact_sheet(tiles: Sequence[np.ndarray], cols: int = 3, tile_w: int = 320) -> np.ndarray:
    """Tiles (BGR, same aspect) resized to ``tile_w`` and arranged in a grid."""
    if not tiles:
        return np.full((10, 10, 3), 255, np.uint8)
    h0, w0 = tiles[0].shape[:2]
    th = int(round(h0 * tile_w / w0))
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * th, cols * tile_w, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * th:(r + 1) * th, c * tile_w:(c + 1) * tile_w] = cv2.resize(t, (tile_w, th))
    return sheet
