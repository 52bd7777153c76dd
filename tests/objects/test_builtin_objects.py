"""Built-in procedural objects: sizes, textures, determinism, observability."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from vipose.datagen.models import builtin_model
from vipose.objects.builtin import (
    BUILTIN_EXTENTS,
    BUILTIN_OBJECTS,
    builtin_glb,
    builtin_hash,
    builtin_mesh,
    export_builtin,
)
from vipose.service.vision.meshes import load_mesh
from vipose.service.vision.renderer import Renderer

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _pose(rotvec=(0.0, 0.0, 0.0), z: float = 0.5) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64))[0]
    T[:3, 3] = (0.0, 0.0, z)
    return T



def test_the_paper_five() -> None:
    assert BUILTIN_OBJECTS == (
        "cracker_box", "sugar_box", "tomato_soup_can", "mustard_bottle", "large_clamp",
    )
    with pytest.raises(KeyError, match="unknown built-in"):
        builtin_mesh("banana")


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_extents_and_centre(name: str) -> None:
    mesh = builtin_mesh(name)
    model = builtin_model(name)
    np.testing.assert_allclose(mesh.extents, BUILTIN_EXTENTS[name], atol=1e-3)
    np.testing.assert_allclose(model.extent, BUILTIN_EXTENTS[name], atol=1e-3)
    np.testing.assert_allclose(model.centre, 0.0, atol=1e-3)  # origin at the bbox centre
    # Farthest two points: no more than the box diagonal, no less than its longest side.
    assert max(BUILTIN_EXTENTS[name]) <= model.diameter <= np.linalg.norm(model.extent) + 1e-9


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_closed_outward_and_textured(name: str) -> None:
    mesh = builtin_mesh(name)
    # Merging coincident vertices (UV seams) gives closed shells facing outwards.
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    assert merged.is_watertight
    assert merged.volume > 0
    assert mesh.visual.kind == "texture"
    image = np.asarray(mesh.visual.material.image.convert("RGB"))[::4, ::4]
    assert len(np.unique(image.reshape(-1, 3), axis=0)) >= 5
    model = builtin_model(name)
    assert model.n_faces <= 4000
    assert model.render_mesh.visual.kind == "texture"  # under budget: texture kept


@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_deterministic(name: str) -> None:
    first = builtin_mesh(name).export(file_type="glb")
    second = builtin_mesh(name).export(file_type="glb")
    assert hashlib.sha256(first).digest() == hashlib.sha256(second).digest()
    assert builtin_model(name).content_hash == builtin_hash(name)
    assert builtin_model(name) is builtin_model(name)  # cached


def test_export_travels_as_bytes(tmp_path: Path) -> None:
    path = export_builtin("mustard_bottle", tmp_path / "mustard.glb")
    assert path.read_bytes() == builtin_glb("mustard_bottle")
    assert len(path.read_bytes()) < 1_000_000
    from_file = load_mesh(path)
    from_bytes = load_mesh(path.read_bytes(), file_type="glb")
    assert from_bytes.content_hash == builtin_hash("mustard_bottle") == from_file.content_hash
    assert from_bytes.render_key == builtin_model("mustard_bottle").render_key


@pytest.mark.render
@pytest.mark.parametrize("name", BUILTIN_OBJECTS)
def test_renders_coloured_and_pose_observable(renderer: Renderer, name: str) -> None:
    model = builtin_model(name)
    # Identity looks at the object's back (+z_obj points away); rotate to see the front.
    front = renderer.render([(model, _pose((0.0, np.pi, 0.0)))], K, W, H)
    mask = front.masks[0]
    assert mask.sum() > 2000
    pixels = front.rgb[mask].astype(float)
    assert pixels.std(axis=0).max() > 25  # textured, not a flat colour
    assert len(np.unique(pixels.astype(np.uint8), axis=0)) > 50
    # Turning the object a quarter turn about its vertical axis changes what is seen
    # inside the (nearly) same silhouette: the texture makes rotation observable.
    turned = renderer.render([(model, _pose((0.0, np.pi + np.pi / 2, 0.0)))], K, W, H)
    back = renderer.render([(model, _pose())], K, W, H)
    for other in (turned, back):
        both = mask & other.masks[0]
        diff = np.abs(front.rgb[both].astype(float) - other.rgb[both].astype(float)).mean()
        assert diff > 15, (name, diff)
