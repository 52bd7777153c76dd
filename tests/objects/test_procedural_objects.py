"""Procedural objects: determinism, sizes, families, names, observability, and their
use by vipose-synth and vipose-train."""

from __future__ import annotations

import numpy as np
import pytest

from vipose.datagen.models import (
    builtin_model,
    named_model,
    plain_model,
    procedural_model,
    thin_model,
)
from vipose.objects.procedural import (
    PROCEDURAL_FAMILIES,
    expand_object_names,
    is_named_object,
    is_plain,
    is_procedural,
    is_thin,
    named_glb,
    plain_glb,
    procedural_family,
    procedural_glb,
    procedural_mesh,
    procedural_seed,
    thin_glb,
    thin_mesh,
)
from vipose.service.vision.geometry import axis_angle_to_matrix, make_pose
from vipose.service.vision.meshes import load_mesh
from vipose.service.vision.network import load_checkpoint
from vipose.service.vision.renderer import Renderer
from vipose.training.train_cli import main as train_main
from vipose.training.train_cli import scene_objects

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
SEEDS = range(30)


def _pose(rotvec, z: float = 0.45) -> np.ndarray:
    return make_pose(axis_angle_to_matrix(np.asarray(rotvec, float)), np.array([0.0, 0.0, z]))


def test_same_seed_same_bytes_other_seed_other_object() -> None:
    assert procedural_mesh(7).export(file_type="glb") == procedural_mesh(7).export(file_type="glb")
    hashes = {procedural_model(s).content_hash for s in SEEDS}
    assert len(hashes) == len(SEEDS)


def test_every_family_is_drawn_and_the_family_is_fixed_by_the_seed() -> None:
    families = [procedural_family(s) for s in SEEDS]
    assert set(families) == set(PROCEDURAL_FAMILIES)
    assert families == [procedural_family(s) for s in SEEDS]


@pytest.mark.parametrize("seed", SEEDS)
def test_hand_held_size_centred_and_textured(seed: int) -> None:
    model = procedural_model(seed)
    assert 0.05 <= model.extent.max() <= 0.25, model.extent
    assert model.extent.min() >= 0.01
    np.testing.assert_allclose(model.centre, 0.0, atol=1e-9)
    assert model.diameter <= np.linalg.norm(model.extent) + 1e-9
    # a texture travels in the GLB: the loaded mesh has UVs and an image
    assert model.mesh.visual.kind == "texture"


def test_loads_back_from_its_glb_with_the_same_hash() -> None:
    glb = procedural_glb(3)
    assert load_mesh(glb, file_type="glb").content_hash == procedural_model(3).content_hash


@pytest.mark.render
@pytest.mark.parametrize("seed", [0, 1, 2, 5, 9, 10])
def test_printed_and_the_pose_is_observable(renderer: Renderer, seed: int) -> None:
    """Textured (not flat colour), and a half turn changes the picture: the prints
    differ side to side."""
    model = procedural_model(seed)
    a = renderer.render([(model, _pose((0.4, 0.3, 0.0)))], K, 640, 480)
    b = renderer.render([(model, _pose((0.4, 0.3 + np.pi, 0.0)))], K, 640, 480)
    mask = a.masks[0]
    assert mask.sum() > 2000
    assert a.rgb[mask].std(axis=0).mean() > 15  # not one flat colour
    both = mask & b.masks[0]
    diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int))[both].mean()
    assert diff > 10  # a plain symmetric object gives a few levels of shading


def test_names_and_ranges() -> None:
    assert is_procedural("procedural:12") and procedural_seed("procedural:12") == 12
    assert not is_procedural("procedural:x") and not is_procedural("procedural:1-3")
    assert is_plain("plain:7") and procedural_seed("plain:7") == 7
    assert not is_plain("procedural:7") and not is_procedural("plain:7")
    assert expand_object_names(["sugar_box", "procedural:3-5", "a.ply", "plain:8-9"]) == [
        "sugar_box", "procedural:3", "procedural:4", "procedural:5", "a.ply",
        "plain:8", "plain:9"]
    for bad in ("procedural:5-2", "procedural:0-20000", "plain:3-1"):
        with pytest.raises(ValueError, match="bad procedural range"):
            expand_object_names([bad])
    with pytest.raises(ValueError):
        procedural_seed("sugar_box")


def test_named_objects_cover_built_ins_and_procedural() -> None:
    assert is_named_object("cracker_box") and is_named_object("procedural:0")
    assert not is_named_object("./cracker_box.glb")
    assert named_model("cracker_box") is builtin_model("cracker_box")
    assert named_model("procedural:4") is procedural_model(4)
    assert named_glb("procedural:4") == procedural_glb(4)
    assert is_named_object("plain:4") and named_model("plain:4") is plain_model(4)
    assert named_glb("plain:4") == plain_glb(4)
    assert is_named_object("thin:4") and named_model("thin:4") is thin_model(4)
    assert named_glb("thin:4") == thin_glb(4) and is_thin("thin:4") and not is_thin("plain:4")
    assert expand_object_names(["thin:1-2"]) == ["thin:1", "thin:2"]
    with pytest.raises(KeyError, match="unknown object"):
        named_model("banana")


@pytest.mark.parametrize("seed", range(12))
def test_thin_objects_are_flat_elongated_printed_and_off_centre(seed: int) -> None:
    """thin:<seed>: 4-15 mm along y, the longest side x (7-27 cm), wider than thick;
    textured; origin within 3 cm of the box centre on each axis, off it;
    deterministic bytes; consistent outward winding (positive volume)."""
    mesh = thin_mesh(seed)
    ext = mesh.extents
    assert 0.004 <= ext[1] <= 0.015 and 0.07 <= ext[0] <= 0.27
    assert ext[0] > ext[2] > ext[1]
    centre = mesh.bounds.mean(axis=0)
    assert np.all(np.abs(centre) <= 0.03 + 1e-9) and np.linalg.norm(centre) > 1e-4
    assert mesh.visual.kind == "texture" and mesh.is_winding_consistent and mesh.volume > 0
    assert thin_glb(seed) == thin_mesh(seed).export(file_type="glb")
    assert thin_model(seed).colouring == "texture"


def test_plain_is_the_procedural_geometry_without_colour(caplog) -> None:
    """plain:<seed>: the same vertices and faces as procedural:<seed>, no texture or
    colour in its GLB, so it gets the procedural vertex colours of any uncoloured
    mesh (keyed by its content, so the same every time), and no warning."""
    import trimesh

    mesh = trimesh.load(trimesh.util.wrap_as_stream(plain_glb(6)), file_type="glb",
                        force="mesh", process=False)
    ref = procedural_mesh(6)
    assert np.allclose(mesh.vertices, ref.vertices) and np.array_equal(mesh.faces, ref.faces)
    assert mesh.visual.kind is None
    with caplog.at_level("WARNING"):
        model = plain_model.__wrapped__(6)
    assert model.colouring == "procedural" and "no colour" not in caplog.text
    again = load_mesh(plain_glb(6), file_type="glb")  # what a recording's reader gets
    assert again.content_hash == model.content_hash and again.colouring == "procedural"
    assert "no colour" in caplog.text  # a user's uncoloured mesh is still warned about
    assert plain_glb(6) != plain_glb(7)


def test_training_scenes_go_round_all_objects() -> None:
    few = ["a", "b", "c"]
    assert scene_objects(few, 0) == few and scene_objects(few, 5) == few
    many = [f"o{i}" for i in range(12)]
    scenes = [scene_objects(many, k) for k in range(3)]
    assert all(len(s) == 5 for s in scenes)
    assert scenes[0] == many[:5] and scenes[1] == many[5:10]
    assert scenes[2] == many[10:] + many[:3]
    assert set().union(*scenes) == set(many)


@pytest.mark.render
def test_synth_and_train_take_procedural_names(tmp_path) -> None:
    from vipose.datagen.sequences import load_sequences
    from vipose.datagen.synth import SynthConfig, resolve_objects, synthesize

    objs = resolve_objects(["procedural:2-3", "procedural:2", "plain:2"])
    assert [o.id for o in objs] == ["procedural_2", "procedural_3", "procedural_2_2",
                                    "plain_2"]
    assert objs[3].glb == plain_glb(2) and objs[3].model.colouring == "procedural"
    rec = tmp_path / "p.mcap"
    synthesize(SynthConfig(seconds=0.3, objects=("procedural:2-3",), seed=9), rec)
    seq = load_sequences([str(rec)])[0]
    assert sorted(seq.models) == ["procedural_2", "procedural_3"]
    assert seq.models["procedural_3"].content_hash == procedural_model(3).content_hash

    out = tmp_path / "g.pt"
    args = ["--out", str(out), "--objects", "procedural:0-2", "--batch", "4",
            "--epoch-samples", "8", "--stage1-epochs", "1", "--stage2-epochs", "0",
            "--workers", "0", "--val-pairs", "4", "--optimizer", "adam", "--quiet"]
    assert train_main(args) == 0
    _, meta = load_checkpoint(out)
    assert meta["object_mesh_hash"] == "generic:procedural:0-2"
    assert meta["objects"] == ["procedural:0", "procedural:1", "procedural:2"]
    assert train_main(["--out", str(out), "--objects", "procedural:3-1"]) == 2
