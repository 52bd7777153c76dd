"""Mesh loading, validation, simplification with colour transfer, model points."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from vipose.service.vision.meshes import (
    MeshError,
    ObjectModel,
    load_mesh,
    model_from_trimesh,
    recoloured,
    render_arrays,
)

# ---------------------------------------------------------------------------- fixtures


def _quadrant_image(size: int = 64) -> Image.Image:
    """Four distinct colours, so any UV mix-up shows in the sampled colours."""
    a = np.zeros((size, size, 3), np.uint8)
    h = size // 2
    a[:h, :h] = (220, 30, 30)
    a[:h, h:] = (30, 200, 40)
    a[h:, :h] = (30, 40, 210)
    a[h:, h:] = (240, 230, 40)
    return Image.fromarray(a)


def _write_textured_obj(folder: Path, size=(0.1, 0.06, 0.04)) -> Path:
    """A box as OBJ + MTL + PNG, each face mapped to the whole texture."""
    box = trimesh.creation.box(size)
    lines = ["mtllib box.mtl", "usemtl skin"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in box.vertices]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    for i, (a, b, c) in enumerate(box.faces):
        t = (1, 2, 3) if i % 2 == 0 else (1, 3, 4)
        lines.append(f"f {a + 1}/{t[0]} {b + 1}/{t[1]} {c + 1}/{t[2]}")
    (folder / "box.obj").write_text("\n".join(lines) + "\n")
    (folder / "box.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
    _quadrant_image().save(folder / "skin.png")
    return folder / "box.obj"


def _coloured_sphere(subdivisions: int = 4) -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions, radius=0.05)
    v = sphere.vertices
    colours = np.zeros((len(v), 4), np.uint8)
    colours[:, 3] = 255
    colours[v[:, 0] >= 0, :3] = (230, 40, 40)
    colours[v[:, 0] < 0, :3] = (40, 60, 220)
    colours[v[:, 2] > 0.03, :3] = (250, 240, 60)
    sphere.visual.vertex_colors = colours
    return sphere


def _textured_sphere(subdivisions: int = 5) -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions, radius=0.05)
    v = sphere.vertices / 0.05
    uv = np.stack([0.5 + np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi), 0.5 + 0.5 * v[:, 2]], 1)
    sphere.visual = trimesh.visual.TextureVisuals(
        uv=uv,
        material=trimesh.visual.material.SimpleMaterial(
            image=_quadrant_image(), diffuse=(255, 255, 255, 255)
        ),
    )
    return sphere


def _mean_surface_colour(mesh: trimesh.Trimesh, n: int = 30000) -> np.ndarray:
    """Area-weighted mean RGB of a mesh's surface (texture or vertex colours)."""
    _, faces, bary = trimesh.sample.sample_surface(mesh, n, return_barycentric=True, seed=7)
    if mesh.visual.kind == "texture":
        uv = np.einsum("nk,nkj->nj", bary, mesh.visual.uv[mesh.faces[faces]])
        colours = trimesh.visual.color.uv_to_color(uv, mesh.visual.material.image)
    else:
        vc = mesh.visual.vertex_colors[mesh.faces[faces]].astype(float)
        colours = np.einsum("nk,nkj->nj", bary, vc)
    return np.asarray(colours, float)[:, :3].mean(axis=0)


# ---------------------------------------------------------------------------- formats


def test_obj_with_mtl_and_texture_from_file(tmp_path: Path) -> None:
    path = _write_textured_obj(tmp_path)
    model = load_mesh(path)
    assert isinstance(model, ObjectModel)
    assert model.name == "box"
    assert model.mesh.visual.kind == "texture"
    # Under the face budget the render mesh is the mesh itself, texture included.
    assert model.render_mesh is model.mesh
    np.testing.assert_allclose(model.extent, [0.1, 0.06, 0.04], atol=1e-6)


def test_obj_hash_includes_texture(tmp_path: Path) -> None:
    first = load_mesh(_write_textured_obj(tmp_path))
    Image.fromarray(np.full((64, 64, 3), 90, np.uint8)).save(tmp_path / "skin.png")
    # Same OBJ bytes, another picture: a renderer must not mistake one for the other.
    second = load_mesh(tmp_path / "box.obj")
    assert first.content_hash != second.content_hash


def test_ply_with_vertex_colours_file_and_bytes(tmp_path: Path) -> None:
    sphere = _coloured_sphere(3)
    data = sphere.export(file_type="ply")
    (tmp_path / "ball.ply").write_bytes(data)
    for model in (load_mesh(tmp_path / "ball.ply"), load_mesh(data, file_type="ply")):
        assert model.mesh.visual.kind == "vertex"
        colours = model.mesh.visual.vertex_colors[:, :3]
        assert len(np.unique(colours, axis=0)) == 3  # kept as given, not procedural
    assert load_mesh(data, file_type="ply").content_hash == hashlib.sha256(data).hexdigest()


def test_glb_keeps_texture_from_file_and_bytes(tmp_path: Path) -> None:
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    box.visual = trimesh.visual.TextureVisuals(
        uv=np.random.default_rng(0).random((8, 2)), image=_quadrant_image()
    )
    data = box.export(file_type="glb")
    (tmp_path / "box.glb").write_bytes(data)
    for model in (load_mesh(tmp_path / "box.glb"), load_mesh(data, file_type="glb")):
        assert model.render_mesh.visual.kind == "texture"
        assert model.render_mesh.visual.material.baseColorTexture is not None


def test_glb_scene_with_two_parts_is_concatenated() -> None:
    a = trimesh.creation.box((0.02, 0.02, 0.02))
    b = trimesh.creation.box((0.02, 0.02, 0.02))
    b.apply_translation((0.1, 0, 0))
    a.visual.vertex_colors = (255, 0, 0, 255)
    b.visual.vertex_colors = (0, 0, 255, 255)
    data = trimesh.Scene([a, b]).export(file_type="glb")
    model = load_mesh(data, file_type="glb")
    assert len(model.mesh.faces) == 24
    np.testing.assert_allclose(model.extent, [0.12, 0.02, 0.02], atol=1e-6)


def test_stl_gets_deterministic_procedural_colours(tmp_path: Path, caplog) -> None:
    data = trimesh.creation.box((0.1, 0.08, 0.05)).export(file_type="stl")
    (tmp_path / "plain.stl").write_bytes(data)
    with caplog.at_level("WARNING", logger="vipose.service.vision.meshes"):
        one = load_mesh(tmp_path / "plain.stl")
    assert "has no colour" in caplog.text  # the user is told, with the fix
    assert "InitRequest.colour" in caplog.text and "--colour" in caplog.text
    assert one.colouring == "procedural"
    caplog.clear()
    with caplog.at_level("WARNING", logger="vipose.service.vision.meshes"):
        load_mesh(_coloured_sphere(3).export(file_type="ply"), file_type="ply")
    assert "has no colour" not in caplog.text
    two = load_mesh(data, file_type="stl")
    assert one.content_hash == two.content_hash
    for model in (one, two):
        assert model.render_mesh.visual.kind == "vertex"
        colours = model.render_mesh.visual.vertex_colors[:, :3].astype(float)
        assert colours.std(axis=0).min() > 10  # a pattern, not a flat colour
    # Same bytes, same colours; the 12-face box is subdivided to carry them.
    np.testing.assert_array_equal(
        one.render_mesh.visual.vertex_colors, two.render_mesh.visual.vertex_colors
    )
    assert 12 < one.n_faces <= 4000


def test_obj_bytes_without_mtl_get_procedural_colours(tmp_path: Path) -> None:
    data = _write_textured_obj(tmp_path).read_bytes()
    model = load_mesh(data, file_type="obj")
    assert model.render_mesh.visual.kind == "vertex"
    assert model.render_mesh.visual.vertex_colors[:, :3].astype(float).std() > 10


def test_zip_bytes_with_obj_mtl_texture(tmp_path: Path) -> None:
    import zipfile

    _write_textured_obj(tmp_path)
    archive = tmp_path / "box.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for name in ("box.obj", "box.mtl", "skin.png"):
            z.write(tmp_path / name, name)
    model = load_mesh(archive.read_bytes(), file_type="zip")
    assert model.mesh.visual.kind == "texture"


# ---------------------------------------------------------------------------- units


def test_millimetre_mesh_warns_with_factor(caplog: pytest.LogCaptureFixture) -> None:
    data = trimesh.creation.box((160.0, 210.0, 70.0)).export(file_type="stl")
    with caplog.at_level(logging.WARNING, logger="vipose.service.vision.meshes"):
        model = load_mesh(data, file_type="stl", name="big")
    assert "millimetres" in caplog.text and "scale=0.001" in caplog.text
    np.testing.assert_allclose(model.extent, [160, 210, 70])  # warned, not rescaled


def test_scale_rescales_and_silences_warning(caplog: pytest.LogCaptureFixture) -> None:
    data = trimesh.creation.box((160.0, 210.0, 70.0)).export(file_type="stl")
    with caplog.at_level(logging.WARNING):
        model = load_mesh(data, file_type="stl", scale=0.001)
    assert "millimetres" not in caplog.text  # (the no-colour warning stays: an STL)
    np.testing.assert_allclose(model.extent, [0.16, 0.21, 0.07])
    # Scale changes the render mesh, so it must change the render cache key.
    assert model.render_key != load_mesh(data, file_type="stl").render_key


# ---------------------------------------------------------------------------- rejects


@pytest.mark.parametrize("file_type", ["obj", "ply", "glb", "stl"])
@pytest.mark.parametrize("data", [b"", b"not a mesh at all \x00\x01\x02", b"solid x\nendsolid x\n"])
def test_non_mesh_bytes_raise_mesh_error(file_type: str, data: bytes) -> None:
    with pytest.raises(MeshError):
        load_mesh(data, file_type=file_type)


def test_obj_without_faces_is_rejected() -> None:
    with pytest.raises(MeshError, match="no (triangle )?faces"):
        load_mesh(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", file_type="obj")


def test_flat_mesh_is_rejected() -> None:
    flat = b"v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0.1 0.1 0\nf 1 2 3\nf 2 4 3\n"
    with pytest.raises(MeshError, match="zero volume"):
        load_mesh(flat, file_type="obj")


def test_non_finite_vertices_are_rejected() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    vertices = box.vertices.copy()
    vertices[0, 0] = np.nan
    bad = trimesh.Trimesh(vertices, box.faces, process=False)
    with pytest.raises(MeshError, match="non-finite"):
        load_mesh(bad.export(file_type="ply"), file_type="ply")


def test_over_limit_mesh_is_rejected() -> None:
    data = trimesh.creation.icosphere(3).export(file_type="stl")
    with pytest.raises(MeshError, match="max_faces"):
        load_mesh(data, file_type="stl", max_faces=100)


def test_bad_arguments_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(MeshError, match="file_type"):
        load_mesh(b"abc")
    with pytest.raises(MeshError, match="unsupported"):
        load_mesh(b"abc", file_type="fbx")
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "missing.obj")
    with pytest.raises(MeshError, match="scale"):
        load_mesh(trimesh.creation.box().export(file_type="stl"), file_type="stl", scale=-1)


# ---------------------------------------------------------------------------- simplification


def test_simplification_respects_budget_and_keeps_vertex_colours() -> None:
    sphere = _coloured_sphere(5)  # 20480 faces
    model = model_from_trimesh(sphere, name="ball", content_hash="0" * 64, face_budget=1000)
    assert model.n_faces <= 1000
    assert model.render_mesh.visual.kind == "vertex"
    diff = np.abs(_mean_surface_colour(model.render_mesh) - _mean_surface_colour(sphere))
    assert diff.max() < 6.0, diff
    assert len(model.mesh.faces) == 20480  # the full mesh is kept


def test_simplification_samples_texture_colours() -> None:
    sphere = _textured_sphere(5)
    model = model_from_trimesh(sphere, name="ball", content_hash="1" * 64, face_budget=2000)
    assert model.n_faces <= 2000
    assert model.render_mesh.visual.kind == "vertex"
    diff = np.abs(_mean_surface_colour(model.render_mesh) - _mean_surface_colour(sphere))
    assert diff.max() < 6.0, diff
    # All four texture colours survive somewhere on the simplified mesh.
    colours = model.render_mesh.visual.vertex_colors[:, :3].astype(int)
    for target in [(220, 30, 30), (30, 200, 40), (30, 40, 210), (240, 230, 40)]:
        assert np.min(np.abs(colours - target).sum(axis=1)) < 30


# ---------------------------------------------------------------------------- geometry


def test_bbox_centre_extent_and_diameter() -> None:
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    box.apply_translation((1.0, 2.0, 3.0))  # origins are not moved
    model = model_from_trimesh(box, name="b", content_hash="2" * 64)
    np.testing.assert_allclose(model.centre, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(model.extent, [0.1, 0.2, 0.3], atol=1e-12)
    assert model.bbox_corners.shape == (8, 3)
    np.testing.assert_allclose(model.bbox_corners.min(0), [0.95, 1.9, 2.85])
    np.testing.assert_allclose(model.bbox_corners.max(0), [1.05, 2.1, 3.15])
    assert model.diameter == pytest.approx(np.sqrt(0.01 + 0.04 + 0.09), rel=1e-9)


@settings(max_examples=25, deadline=None)
@given(
    size=st.tuples(*[st.floats(0.01, 0.5)] * 3),
    offset=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
)
def test_bbox_of_any_box(size: tuple[float, float, float], offset: tuple[float, ...]) -> None:
    box = trimesh.creation.box(size)
    box.apply_translation(offset)
    model = model_from_trimesh(box, name="b", content_hash="3" * 64, n_points=50)
    np.testing.assert_allclose(model.extent, size, atol=1e-9)
    np.testing.assert_allclose(model.centre, offset, atol=1e-9)
    assert np.all(model.points >= model.bbox_corners.min(0) - 1e-9)
    assert np.all(model.points <= model.bbox_corners.max(0) + 1e-9)


def test_model_points_deterministic_per_seed() -> None:
    data = trimesh.creation.icosphere(3, radius=0.05).export(file_type="stl")
    a = load_mesh(data, file_type="stl", n_points=500, seed=1)
    b = load_mesh(data, file_type="stl", n_points=500, seed=1)
    c = load_mesh(data, file_type="stl", n_points=500, seed=2)
    assert a.points.shape == (500, 3)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    # On the surface: the icosphere's faces lie within 1 mm inside its radius.
    r = np.linalg.norm(a.points, axis=1)
    assert r.max() <= 0.05 + 1e-9 and r.min() > 0.049


def test_model_arrays_are_read_only() -> None:
    model = model_from_trimesh(trimesh.creation.box(), name="b", content_hash="4" * 64)
    with pytest.raises(ValueError):
        model.points[0, 0] = 1.0
    with pytest.raises(ValueError):
        model.centre[0] = 1.0


def test_render_arrays_keep_box_edges_sharp_and_spheres_smooth() -> None:
    box = render_arrays(trimesh.creation.box((0.1, 0.1, 0.1)))
    assert box.positions.shape == (36, 3) and box.normals.shape == (36, 3)
    # Every corner normal is an axis: no averaging across the 90-degree edges.
    assert np.allclose(np.abs(box.normals).max(axis=1), 1.0, atol=1e-6)
    sphere = trimesh.creation.icosphere(3)
    arrays = render_arrays(sphere)
    radial = arrays.positions / np.linalg.norm(arrays.positions, axis=1, keepdims=True)
    assert np.einsum("nd,nd->n", radial, arrays.normals).min() > 0.99


def test_obj_with_a_latin1_comment_loads():
    """A mesh exported by a tool that writes Latin-1 comments (trimesh needs
    charset-normalizer to decode non-UTF-8 text)."""
    obj = (b"# caf\xe9 cr\xe8me\nv 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\n"
           b"f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    model = load_mesh(obj, file_type="obj")
    assert model.n_faces >= 4


# ---------------------------------------------------------------------------- uniform colour


def test_colour_gives_a_uniform_render_mesh_and_its_own_key(caplog) -> None:
    stl = trimesh.creation.box((0.1, 0.08, 0.05)).export(file_type="stl")
    plain = load_mesh(stl, file_type="stl")
    caplog.clear()
    with caplog.at_level("WARNING", logger="vipose.service.vision.meshes"):
        orange = load_mesh(stl, file_type="stl", colour=(1.0, 0.5, 0.0))
    assert "has no colour" not in caplog.text  # a colour was given: nothing to warn about
    assert orange.colouring == "uniform" and plain.colouring == "procedural"
    for mesh in (orange.mesh, orange.render_mesh):
        np.testing.assert_array_equal(np.unique(mesh.visual.vertex_colors, axis=0),
                                      [[255, 128, 0, 255]])  # round(0.5 * 255) = 128
    # Same bytes, another colour: another render key (renderers cache by it), same hash.
    green = load_mesh(stl, file_type="stl", colour=(0.0, 1.0, 0.0))
    assert len({plain.render_key, orange.render_key, green.render_key}) == 3
    assert orange.content_hash == plain.content_hash
    assert load_mesh(stl, file_type="stl", colour=(1.0, 0.5, 0.0)).render_key == orange.render_key
    np.testing.assert_allclose(orange.extent, plain.extent)


def test_colour_overrides_a_texture() -> None:
    glb = _textured_sphere(3).export(file_type="glb")
    assert load_mesh(glb, file_type="glb").colouring == "texture"
    grey = load_mesh(glb, file_type="glb", colour=(0.5, 0.5, 0.5))
    assert grey.colouring == "uniform" and grey.render_mesh.visual.kind == "vertex"
    assert np.unique(grey.render_mesh.visual.vertex_colors, axis=0).tolist() == [
        [128, 128, 128, 255]]
    assert load_mesh(_coloured_sphere(3).export(file_type="ply"),
                     file_type="ply").colouring == "vertex"


def test_colour_with_a_mesh_over_the_budget() -> None:
    sphere = trimesh.creation.icosphere(5, radius=0.05)  # 20480 faces
    model = load_mesh(sphere.export(file_type="stl"), file_type="stl", face_budget=1000,
                      colour=(0.2, 0.4, 0.6))
    assert model.n_faces <= 1000 and len(model.mesh.faces) == len(sphere.faces)
    assert np.unique(model.render_mesh.visual.vertex_colors, axis=0).tolist() == [
        [51, 102, 153, 255]]


@pytest.mark.parametrize("colour", [(1.2, 0, 0), (255, 128, 0), (-0.1, 0, 0), (0.5, 0.5),
                                    (np.nan, 0, 0), "red"])
def test_bad_colours_are_refused(colour: object) -> None:
    stl = trimesh.creation.box((0.1, 0.08, 0.05)).export(file_type="stl")
    with pytest.raises(MeshError, match=r"sRGB \(r, g, b\), each in \[0, 1\]"):
        load_mesh(stl, file_type="stl", colour=colour)


def test_recoloured_keeps_geometry_and_changes_the_key() -> None:
    model = load_mesh(_textured_sphere(3).export(file_type="glb"), file_type="glb")
    white = recoloured(model, colour=(1.0, 1.0, 1.0))
    other = recoloured(model, procedural_seed=7)
    assert len({model.render_key, white.render_key, other.render_key}) == 3
    assert white.colouring == "uniform" and other.colouring == "procedural"
    assert white.points is model.points and white.mesh is model.mesh
    assert np.unique(white.render_mesh.visual.vertex_colors, axis=0).tolist() == [
        [255, 255, 255, 255]]
    colours = other.render_mesh.visual.vertex_colors[:, :3].astype(float)
    assert colours.std(axis=0).min() > 10  # a pattern
    again = recoloured(model, procedural_seed=7)
    assert again.render_key == other.render_key
    np.testing.assert_array_equal(again.render_mesh.visual.vertex_colors,
                                  other.render_mesh.visual.vertex_colors)
    with pytest.raises(MeshError, match="exactly one"):
        recoloured(model)
