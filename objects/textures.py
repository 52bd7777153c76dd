"""Procedural RGB textures (numpy + OpenCV, seeded): backgrounds and clutter.

Used by the synthetic scenes (table, floor, walls, distractors) and by the
training-pair generator (random backgrounds behind the object), so both draw
from one set of looks.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["TEXTURE_KINDS", "texture"]

TEXTURE_KINDS = ("wood", "tiles", "wall", "print")


def _smooth_noise(rng: np.random.Generator, size: int, scale: int) -> np.ndarray:
    """Value noise in [0, 1] of ``size`` x ``size`` with features ~``size/scale``."""
    small = rng.random((scale + 1, scale + 1)).astype(np.float32)
    return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def texture(kind: str, rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A procedural RGB uint8 texture: ``wood``, ``tiles``, ``wall`` or ``print``."""
    if kind == "wood":
        y = np.linspace(0, 1, size, dtype=np.float32)[:, None]
        warp = _smooth_noise(rng, size, 6) * 6.0
        rings = 0.5 + 0.5 * np.sin((y * 40.0 + warp) * np.pi)
        base = np.array(rng.uniform([120, 70, 30], [170, 110, 60]), np.float32)
        img = base * (0.7 + 0.3 * rings[..., None]) * (0.9 + 0.2 * _smooth_noise(
            rng, size, 40)[..., None])
    elif kind == "tiles":
        n = int(rng.integers(4, 9))
        yy, xx = np.mgrid[0:size, 0:size]
        cell = ((yy * n // size) + (xx * n // size)) % 2
        c1, c2 = rng.uniform(60, 220, 3), rng.uniform(60, 220, 3)
        img = np.where(cell[..., None] == 1, c1, c2).astype(np.float32)
        grout = ((yy * n) % size < 4) | ((xx * n) % size < 4)
        img[grout] = 40
        img *= (0.85 + 0.3 * _smooth_noise(rng, size, 20))[..., None]
    elif kind == "wall":
        base = rng.uniform(120, 230, 3).astype(np.float32)
        img = np.ones((size, size, 3), np.float32) * base
        img *= (0.8 + 0.4 * _smooth_noise(rng, size, 8))[..., None]
        for _ in range(int(rng.integers(2, 6))):  # posters / frames / shelves
            x0, y0 = rng.integers(0, size - 60, 2)
            w, h = rng.integers(40, size // 3, 2)
            col = tuple(float(c) for c in rng.uniform(0, 255, 3))
            cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), col, -1)
            for _ in range(int(rng.integers(1, 4))):
                cc = tuple(float(c) for c in rng.uniform(0, 255, 3))
                cv2.circle(img, (int(x0 + rng.integers(0, w)), int(y0 + rng.integers(0, h))),
                           int(rng.integers(5, 25)), cc, -1)
    elif kind == "print":
        img = np.ones((size, size, 3), np.float32) * rng.uniform(30, 240, 3)
        for _ in range(int(rng.integers(6, 14))):
            col = tuple(float(c) for c in rng.uniform(0, 255, 3))
            p = rng.integers(0, size, 2)
            if rng.random() < 0.5:
                q = p + rng.integers(20, size // 2, 2)
                cv2.rectangle(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col, -1)
            else:
                cv2.circle(img, (int(p[0]), int(p[1])), int(rng.integers(10, size // 5)), col, -1)
        for k in range(int(rng.integers(3, 8))):  # text-like stripes
            y = int(rng.integers(0, size))
            cv2.line(img, (int(rng.integers(0, size // 4)), y), (int(rng.integers(size // 2, size)),
                     y), (20, 20, 20), int(rng.integers(2, 6)) + k % 2)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    return img.clip(0, 255).astype(np.uint8)
