"""Where the objects stand on the table: resting poses and non-intersecting placement.

World frame: z up, the table top is the plane z = 0 around the origin. An
object's frame has its origin at its bounding-box centre (as the vision core's
meshes do), so an object resting on the table with axis ``k`` vertical has its
origin at height ``extent[k] / 2``.

How close together the objects stand sets how much they occlude each other:

- ``none``:   spread on a ring, gaps between their footprints.
- ``medium``: a tight cluster, footprints may nearly touch.
- ``heavy``:  a tighter cluster plus tall distractor blocks standing around it,
              so that from many viewpoints objects hide each other, some fully.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["OCCLUSION_LEVELS", "Placement", "layout_objects", "resting_rotation"]

OCCLUSION_LEVELS = ("none", "medium", "heavy")


@dataclass(frozen=True)
class Placement:
    """``T_wo`` poses (object -> world, 4x4) of the tracked objects, and the
    distractors' sizes (m, boxes) and poses (heavy occlusion only)."""

    T_wo: list[np.ndarray]
    distractor_extents: list[np.ndarray]
    distractor_T_wo: list[np.ndarray]


def resting_rotation(up_axis: int, yaw: float, flip: bool = False) -> np.ndarray:
    """Rotation (object -> world) that puts object axis ``up_axis`` along world z
    (or -z when ``flip``), then turns the object by ``yaw`` (rad) about z."""
    perm = {0: [1, 2, 0], 1: [2, 0, 1], 2: [0, 1, 2]}[up_axis]
    R0 = np.zeros((3, 3))
    for world_axis, obj_axis in enumerate(perm):
        R0[world_axis, obj_axis] = 1.0  # obj axis perm[i] -> world axis i; up_axis -> z
    if flip:
        R0 = np.diag([1.0, -1.0, -1.0]) @ R0
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ R0


def _footprint_radius(extent: np.ndarray, up_axis: int) -> float:
    horiz = np.delete(extent, up_axis)
    return float(np.hypot(*horiz) / 2)


def layout_objects(
    rng: np.random.Generator,
    extents: list[np.ndarray],
    occlusion: str = "medium",
    max_tries: int = 2000,
) -> Placement:
    """Random resting poses for objects of the given bounding-box ``extents`` (m).

    Footprints (discs of half the horizontal bounding-box diagonal) never
    intersect, so no two objects interpenetrate. Deterministic for ``rng``.
    """
    if occlusion not in OCCLUSION_LEVELS:
        raise ValueError(f"occlusion must be one of {OCCLUSION_LEVELS}, got {occlusion!r}")
    gap = {"none": 0.06, "medium": 0.005, "heavy": 0.0}[occlusion]
    spread = {"none": 0.0, "medium": 0.12, "heavy": 0.09}[occlusion]
    placed: list[tuple[np.ndarray, float]] = []  # (xy, radius)
    T_wo: list[np.ndarray] = []
    n = len(extents)
    for i, ext in enumerate(extents):
        ext = np.asarray(ext, dtype=np.float64)
        # upright (longest axis up) more often than lying flat (shortest axis up)
        up = int(np.argmax(ext)) if rng.random() < 0.6 else int(np.argmin(ext))
        r = _footprint_radius(ext, up)
        for _ in range(max_tries):
            if occlusion == "none":
                ring = 0.18 + 0.04 * n
                ang = 2 * np.pi * i / max(n, 1) + rng.normal(0, 0.15)
                xy = ring * np.array([np.cos(ang), np.sin(ang)]) + rng.normal(0, 0.01, 2)
            else:
                xy = rng.uniform(-spread, spread, 2)
            if all(np.linalg.norm(xy - q) >= r + rq + gap for q, rq in placed):
                break
            spread *= 1.002  # let a crowded cluster grow instead of failing
        else:
            raise RuntimeError("could not place the objects without overlap")
        placed.append((xy, r))
        T = np.eye(4)
        T[:3, :3] = resting_rotation(up, rng.uniform(0, 2 * np.pi), flip=rng.random() < 0.2)
        T[:3, 3] = [xy[0], xy[1], ext[up] / 2]
        T_wo.append(T)

    d_ext: list[np.ndarray] = []
    d_T: list[np.ndarray] = []
    if occlusion == "heavy":
        centre = np.mean([q for q, _ in placed], axis=0)
        cluster_r = max(np.linalg.norm(q - centre) + rq for q, rq in placed)
        for k in range(3):
            ext = np.array([rng.uniform(0.05, 0.12), rng.uniform(0.03, 0.08),
                            rng.uniform(0.18, 0.30)])
            r = _footprint_radius(ext, 2)
            ang = 2 * np.pi * k / 3 + rng.uniform(0, 2 * np.pi / 3)
            xy = centre + (cluster_r + r + 0.03) * np.array([np.cos(ang), np.sin(ang)])
            T = np.eye(4)
            T[:3, :3] = resting_rotation(2, rng.uniform(0, 2 * np.pi))
            T[:3, 3] = [xy[0], xy[1], ext[2] / 2]
            d_ext.append(ext)
            d_T.append(T)
    return Placement(T_wo, d_ext, d_T)
