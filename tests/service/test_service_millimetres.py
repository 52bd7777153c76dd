"""Millimetre mistakes at init: the pure hint, and the catalogue's extent refusal."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from vipose.service.node.catalogue import CatalogueError, MeshCatalogue
from vipose.service.node.units import MESH_SCALE_FIX, POSITION_FIX, millimetre_hint


def _T(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


@pytest.mark.parametrize("extent, pos", [(0.06, (0, 0, 0.5)), (0.2, (0.1, 0, 2.0)),
                                         (2.0, (0, 0, 5.0)), (0.05, (0, 0, 14.0)),
                                         (0.175, (0, 0, 0.12))])  # a close-up
def test_plausible_metres_get_no_hint(extent, pos):
    assert millimetre_hint(extent, _T(*pos)) is None


def test_a_mesh_in_millimetres_names_mesh_scale():
    # a 6 mm-ish cube sent in mm (6 "m") at 0.5 m: larger than its distance
    hint = millimetre_hint(6.0, _T(0, 0, 0.5))
    assert hint is not None and MESH_SCALE_FIX in hint and "--mesh-scale 0.001" in hint
    # 1.5 m across at 1.2 m depth, 1.2 m away: also larger than its distance
    assert MESH_SCALE_FIX in millimetre_hint(1.5, _T(0, 0, 1.2))


def test_a_position_in_millimetres_names_metres():
    # 60 mm cube at 500 mm depth sent as 500 (m): depth / size = 8333 > 300
    hint = millimetre_hint(0.06, _T(0, 0, 500.0))
    assert hint is not None and POSITION_FIX in hint
    # 300 x the size is the edge: 0.1 m at 30 m passes, at 30.1 m does not
    assert millimetre_hint(0.1, _T(0, 0, 30.0)) is None
    assert millimetre_hint(0.1, _T(0, 0, 30.1)) is not None


def test_non_finite_input_is_left_to_the_other_checks():
    assert millimetre_hint(float("nan"), _T(0, 0, 1)) is None
    assert millimetre_hint(0.1, _T(0, 0, float("inf"))) is None


def test_catalogue_refuses_a_huge_mesh_naming_mesh_scale(tmp_path):
    glb = trimesh.creation.box(extents=(60.0, 60.0, 60.0)).export(file_type="glb")
    cat = MeshCatalogue(tmp_path)
    with pytest.raises(CatalogueError, match="--mesh-scale 0.001"):
        cat.load_bytes(glb, "glb", 1.0, name="cube")
