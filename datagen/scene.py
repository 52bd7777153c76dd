"""The room the synthetic objects stand in: a textured table, floor, walls, distractors.

World frame: z up, table top at z = 0 centred on the origin (1.2 x 0.8 m), the
floor 0.75 m below it, walls of a 5 x 5 x 2.8 m room around it. Textures are
procedural (numpy + OpenCV, seeded): wood grain on the table, tiles on the floor,
posters and blotches on the walls, printed-looking patterns on the distractor
boxes, so that the tracker never sees a uniform background.
"""

from __future__ import annotations

import hashlib

import numpy as np
import trimesh
from PIL import Image

from vipose.objects.textures import texture
from vipose.service.vision.meshes import ObjectModel, model_from_trimesh

__all__ = ["Environment", "build_environment", "distractor_box"]

TABLE_SIZE = (1.2, 0.8, 0.03)  # m
TABLE_HEIGHT = 0.75  # m, table top above the floor
ROOM = (5.0, 5.0, 2.8)  # m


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
                                  n_points=64, warn_uncoloured=False)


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
