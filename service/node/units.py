"""Millimetre mistakes at init / reset: a mesh or a position given in millimetres.

Meshes from CAD tools are often in millimetres and a position copied from them
too; the service takes metres (``InitRequest.mesh_scale`` turns mesh units into
metres). These pure functions say, from the mesh's size and the pose, whether a
refused or implausible pose looks like such a mistake, and name the fix.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_DEPTH_PER_SIZE", "MESH_SCALE_FIX", "POSITION_FIX", "millimetre_hint"]

MESH_SCALE_FIX = ("is the mesh in millimetres? send mesh_scale = 0.001 "
                  "(vipose-pose init --mesh-scale 0.001)")
POSITION_FIX = "is the position in millimetres? give it in metres (divide by 1000)"

#: Depth over the object's size above which it spans only a few pixels at any
#: usual focal length (600 px: 0.2 m at 60 m is 2 px): not a trackable object.
MAX_DEPTH_PER_SIZE = 300.0


def millimetre_hint(extent_m: float, T_co: np.ndarray) -> str | None:
    """Why the pose with a mesh ``extent_m`` across (largest side, metres after
    mesh_scale) looks like a millimetre mistake, and the fix; None when it does not.

    - the mesh is over 1 m across and larger than its distance from the camera
      (a hand-held object in mm is tens to hundreds of "metres"; a real close-up
      of a small object, 0.17 m at 0.12 m, is fine): a mesh in mm;
    - the object's depth is over ``MAX_DEPTH_PER_SIZE`` times its size (a few
      pixels in the image): a position in mm.
    """
    T = np.asarray(T_co, np.float64)
    depth = float(T[2, 3])
    dist = float(np.linalg.norm(T[:3, 3]))
    extent = float(extent_m)
    if not (np.isfinite(depth) and np.isfinite(extent)) or extent <= 0:
        return None
    if extent > max(dist, 1.0):
        return (f"the mesh is {extent:.4g} m across at {dist:.4g} m from the camera: "
                + MESH_SCALE_FIX)
    if depth > MAX_DEPTH_PER_SIZE * extent:
        return (f"the object is {extent:.4g} m across at {depth:.4g} m depth (a speck in the "
                f"image): " + POSITION_FIX)
    return None

