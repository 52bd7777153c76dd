"""The room the synthetic objects stand in: a textured table, floor, walls, distractors.

World frame: z up, table top at z = 0 centred on the origin (1.2 x 0.8 m), the
floor 0.75 m below it, walls of a 5 x 5 x 2.8 m room around it. Textures are
procedural (numpy + OpenCV, seeded): wood grain on the table, tiles on the floor,
posters and blotches on the walls, printed-looking patterns on the distractor
boxes, so that the tracker never sees a uniform background.
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import trimesh
from PIL import Image

from vipose.service.vision.meshes import ObjectModel, model_from_trimesh

__all__ = ["Environment", "build_environment", "distractor_box", "texture"]

TABLE_SIZE = (1.2, 0.8, 0.03)  # m
TABLE_HEIGHT = 0.75  # m, table top above the floor
ROOM = (5.0, 5.0, 2.8)  # m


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


def _quads_mesh(quads: list[tuple[np.ndarray, float, float]], image: np.ndarray) -> trimesh.Trimesh:
    """One mesh of textured quads; each quad is (4 corners CCW seen from its front,
    UV repeats along u, along v). Repeats > 1 tile the texture (sampler wraps)."""
    verts, faces, uvs = [], [], []
    for i, (c, ru, rv) in enumerate(quads):
        verts.append(np.asarray(c, dtype=np.float64))
        uvs.append(np.array([[0, 0], [ru, 0], [ru, rv], [0, rv]], dtype=np.float64))
        b = 4 * i
        faces += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
    visual = trimesh.visual.TextureVisuals(
        uv=np.concatenate(uvs), image=Image.fromarray(image),
    )
    return trimesh.Trimesh(np.concatenate(verts), np.array(faces), visual=visual, process=False)


def _box_quads(ext: np.ndarray, centre: np.ndarray, repeat: float = 1.0) -> list:
    """The 6 outward faces of an axis-aligned box as quads."""
    hx, hy, hz = np.asarray(ext) / 2
    cx, cy, cz = centre
    P = lambda x, y, z: np.array([cx + x * hx, cy + y * hy, cz + z * hz])  # noqa: E731
    r = repeat
    return [
        (np.array([P(-1, -1, 1), P(1, -1, 1), P(1, 1, 1), P(-1, 1, 1)]), r, r),  # +z
        (np.array([P(-1, 1, -1), P(1, 1, -1), P(1, -1, -1), P(-1, -1, -1)]), r, r),  # -z
        (np.array([P(1, -1, -1), P(1, 1, -1), P(1, 1, 1), P(1, -1, 1)]), r, r),  # +x
        (np.array([P(-1, 1, -1), P(-1, -1, -1), P(-1, -1, 1), P(-1, 1, 1)]), r, r),  # -x
        (np.array([P(1, 1, -1), P(-1, 1, -1), P(-1, 1, 1), P(1, 1, 1)]), r, r),  # +y
        (np.array([P(-1, -1, -1), P(1, -1, -1), P(1, -1, 1), P(-1, -1, 1)]), r, r),  # -y
    ]


def _model(mesh: trimesh.Trimesh, name: str, seed: int) -> ObjectModel:
    h = hashlib.sha256(f"vipose-scene/{name}/{seed}".encode()).hexdigest()
    # open surfaces (a floor quad) have no volume: trimesh's mass properties divide by 0
    with np.errstate(invalid="ignore", divide="ignore"):
        return model_from_trimesh(mesh, name=name, content_hash=h, face_budget=100_000,
                                  n_points=64)


def distractor_box(extent: np.ndarray, rng: np.random.Generator, seed: int, i: int
                   ) -> ObjectModel:
    """A box-shaped clutter object (origin at its centre) with a printed texture."""
    mesh = _quads_mesh(_box_quads(extent, np.zeros(3)), texture("print", rng, 256))
    return _model(mesh, f"distractor{i}", seed)


class Environment:
    """Static scene parts with their ``T_wo`` (object -> world) poses."""

    def __init__(self, parts: list[tuple[ObjectModel, np.ndarray]]) -> None:
        self.parts = parts


def build_environment(rng: np.random.Generator, seed: int) -> Environment:
    """Table, floor and walls, each textured from ``rng``."""
    tx, ty, tz = TABLE_SIZE
    table = _quads_mesh(_box_quads(np.array([tx, ty, tz]), np.array([0, 0, -tz / 2]), 1.0),
                        texture("wood", rng, 512))
    rx, ry, rz = ROOM
    f = -TABLE_HEIGHT
    floor = _quads_mesh([(np.array([[-rx / 2, -ry / 2, f], [rx / 2, -ry / 2, f],
                                    [rx / 2, ry / 2, f], [-rx / 2, ry / 2, f]]), 8.0, 8.0)],
                        texture("tiles", rng, 512))
    top = f + rz
    walls = []
    for k in range(4):  # inward-facing quads
        a = k * np.pi / 2
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        quad = np.array([[rx / 2, ry / 2, f], [rx / 2, -ry / 2, f], [rx / 2, -ry / 2, top],
                         [rx / 2, ry / 2, top]]) @ R.T
        walls.append(_quads_mesh([(quad, 2.0, 1.0)], texture("wall", rng, 512)))
    parts = [(_model(table, "table", seed), np.eye(4)), (_model(floor, "floor", seed), np.eye(4))]
    parts += [(_model(w, f"wall{k}", seed), np.eye(4)) for k, w in enumerate(walls)]
    # legs so that the space under the table is not empty
    leg_img = texture("wood", rng, 128)
    for k, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        leg = _quads_mesh(_box_quads(np.array([0.05, 0.05, TABLE_HEIGHT - tz]),
                                     np.array([sx * (tx / 2 - 0.06), sy * (ty / 2 - 0.06),
                                               -tz - (TABLE_HEIGHT - tz) / 2])), leg_img)
        parts.append((_model(leg, f"leg{k}", seed), np.eye(4)))
    return Environment(parts)
