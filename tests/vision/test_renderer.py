"""Offscreen renderer: pixel conventions, depth, masks, occlusion, caching, memory."""

from __future__ import annotations

import resource
import threading

import cv2
import numpy as np
import pytest
import trimesh

from vipose.service.vision.meshes import ObjectModel, load_mesh, model_from_trimesh, recoloured
from vipose.service.vision.renderer import Light, Renderer, RenderError

pytestmark = pytest.mark.render

W, H = 640, 480
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def _model(mesh: trimesh.Trimesh, key: str, rgb=None) -> ObjectModel:
    if rgb is not None:
        mesh.visual.vertex_colors = (*rgb, 255)
    return model_from_trimesh(mesh, name=key, content_hash=key.encode().hex().ljust(64, "0"))


def _pose(t=(0.0, 0.0, 0.5), rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64))[0]
    T[:3, 3] = t
    return T


def _project(points: np.ndarray, T: np.ndarray, K: np.ndarray = K) -> np.ndarray:
    cam = points @ T[:3, :3].T + T[:3, 3]
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:]



@pytest.fixture(scope="module")
def box() -> ObjectModel:
    return _model(trimesh.creation.box((0.1, 0.08, 0.06)), "box", rgb=(200, 200, 200))


@pytest.fixture(scope="module")
def red_sphere() -> ObjectModel:
    return _model(trimesh.creation.icosphere(3, radius=0.04), "red", rgb=(210, 20, 20))


# ---------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_mask_matches_projected_convex_hull(renderer: Renderer, shape: str) -> None:
    mesh = (trimesh.creation.box((0.1, 0.08, 0.06)) if shape == "box"
            else trimesh.creation.icosphere(3, radius=0.05))
    model = _model(mesh, f"hull-{shape}")
    T = _pose((0.03, -0.02, 0.45), (0.4, -0.7, 0.2))
    mask = renderer.render([(model, T)], K, W, H).masks[0]
    uv = _project(np.asarray(model.render_mesh.vertices), T)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    expected = np.zeros((H, W), np.uint8)
    # shift=4: sub-pixel vertices; pixel centres are at integer coordinates in both.
    cv2.fillConvexPoly(expected, hull, 1, lineType=cv2.LINE_8, shift=4)
    expected = expected.astype(bool)
    iou = (mask & expected).sum() / (mask | expected).sum()
    assert iou > 0.97, iou


def test_depth_of_face_on_box(renderer: Renderer, box: ObjectModel) -> None:
    d = 0.6
    result = renderer.render([(box, _pose((0.0, 0.0, d)))], K, W, H)
    # The box is 0.06 m deep along z: its front face is at d - 0.03.
    assert abs(result.depth[240, 320] - (d - 0.03)) < 1e-3
    assert result.depth.dtype == np.float32
    assert result.depth[0, 0] == 0.0
    assert np.all(result.depth[result.masks[0]] > 0)


def test_subpixel_convention_square_with_quarter_pixel_edges(renderer: Renderer) -> None:
    """A square whose projected edges sit at .25 / .75: with the OpenCV convention
    (pixel centres at integers) it covers columns 101..119 and rows 201..219, so its
    mask centroid is its projected centre. Half a pixel off would add a column."""
    side_px, centre = 19.5, (110.0, 210.0)
    z, f = 1.0, 600.0
    square = _model(trimesh.creation.box((side_px * z / f, side_px * z / f, 1e-3)), "square")
    T = _pose(((centre[0] - 319.5) * z / f, (centre[1] - 239.5) * z / f, z))
    mask = renderer.render_masks([(square, T)], K, W, H).masks[0]
    rows, cols = np.nonzero(mask)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (101, 119, 201, 219)
    assert abs(cols.mean() - centre[0]) < 0.25 and abs(rows.mean() - centre[1]) < 0.25


def test_subpixel_convention_random_positions(renderer: Renderer) -> None:
    square = _model(trimesh.creation.box((0.02, 0.02, 1e-3)), "square-2")
    rng = np.random.default_rng(3)
    errors = []
    for _ in range(30):
        u, v = rng.uniform(60, 580), rng.uniform(60, 420)
        T = _pose(((u - 319.5) / 600.0, (v - 239.5) / 600.0, 1.0))
        rows, cols = np.nonzero(renderer.render_masks([(square, T)], K, W, H).masks[0])
        errors.append((cols.mean() - u, rows.mean() - v))
    errors = np.asarray(errors)
    # Each 12 px square is quantised (|error| < 0.5); on average there is no bias.
    assert np.abs(errors).max() < 0.5
    assert np.abs(errors.mean(axis=0)).max() < 0.1, errors.mean(axis=0)


def test_render_into_crop_equals_crop_of_full_render(renderer: Renderer, box: ObjectModel) -> None:
    T = _pose((0.02, 0.01, 0.5), (0.3, 0.5, 0.1))
    full = renderer.render([(box, T)], K, W, H)
    x0, y0, w, h = 250, 170, 160, 120
    K_crop = K.copy()
    K_crop[0, 2] -= x0
    K_crop[1, 2] -= y0
    crop = renderer.render([(box, T)], K_crop, w, h)
    window = full.masks[0][y0:y0 + h, x0:x0 + w]
    assert (crop.masks[0] != window).sum() <= 2
    assert np.abs(crop.depth - full.depth[y0:y0 + h, x0:x0 + w]).max() < 1e-4


def test_half_resolution_intrinsics(renderer: Renderer, box: ObjectModel) -> None:
    T = _pose((0.0, 0.0, 0.5), (0.2, 0.3, 0.0))
    full = renderer.render([(box, T)], K, W, H).masks[0].sum()
    K_half = K.copy()
    K_half[:2] *= 0.5
    K_half[:2, 2] = (K[:2, 2] + 0.5) * 0.5 - 0.5  # pixel-centre-aware rescale
    half = renderer.render([(box, T)], K_half, W // 2, H // 2).masks[0].sum()
    assert half * 4 == pytest.approx(full, rel=0.03)


# ---------------------------------------------------------------------------- colour


def test_background_black_and_red_mesh_red(renderer: Renderer, red_sphere: ObjectModel) -> None:
    result = renderer.render([(red_sphere, _pose())], K, W, H)
    rgb, mask = result.rgb, result.masks[0]
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    assert rgb.flags.writeable and result.depth.flags.writeable  # callers own them
    assert np.all(rgb[~mask] == 0)
    r, g, b = rgb[240, 320].astype(int)
    assert r > 150 and g < 60 and b < 60
    # A face-on surface renders close to its own colour by default.
    assert abs(r - 210) < 30


def test_light_changes_shading(renderer: Renderer, box: ObjectModel) -> None:
    T = _pose((0.0, 0.0, 0.5))
    base = renderer.render([(box, T)], K, W, H).rgb[240, 320].astype(int)
    dim = renderer.render([(box, T)], K, W, H, light=Light(intensity=0.5)).rgb[240, 320]
    side = renderer.render(
        [(box, T)], K, W, H, light=Light(direction=(1.0, 0.0, 0.05), ambient=0.1)
    ).rgb[240, 320]
    tinted = renderer.render([(box, T)], K, W, H, light=Light(colour=(1.0, 0.2, 0.2))).rgb
    assert dim.astype(int).sum() < base.sum() - 60
    assert side.astype(int).sum() < base.sum() - 60  # grazing light on the front face
    assert tinted[240, 320, 0] > tinted[240, 320, 1] + 40


@pytest.mark.parametrize("colour", [(0.8, 0.4, 0.2), (0.2, 0.6, 0.9)])
def test_uniform_colour_cube_shows_its_colour(renderer: Renderer, colour: tuple) -> None:
    # A cube loaded with colour=, face-on under the default (reference) light: the
    # face shows that sRGB colour within shading (the light is set so a face-on
    # surface renders close to its albedo), every face pixel the same.
    stl = trimesh.creation.box((0.08, 0.08, 0.08)).export(file_type="stl")
    cube = load_mesh(stl, file_type="stl", colour=colour)
    result = renderer.render([(cube, _pose((0.0, 0.0, 0.5)))], K, W, H)
    face = result.rgb[200:280, 280:360].reshape(-1, 3).astype(float)  # inside the front face
    assert face.std(axis=0).max() < 1.0  # one colour
    np.testing.assert_allclose(face.mean(axis=0), np.asarray(colour) * 255, atol=15)


def test_tint_draws_a_white_model_as_a_coloured_one(renderer: Renderer) -> None:
    stl = trimesh.creation.icosphere(3, radius=0.05).export(file_type="stl")
    colour = (0.8, 0.4, 0.2)
    baked = load_mesh(stl, file_type="stl", colour=colour)
    white = recoloured(load_mesh(stl, file_type="stl"), colour=(1.0, 1.0, 1.0))
    T = _pose((0.01, 0.0, 0.4), (0.3, 0.2, 0.0))
    uploads = renderer.uploads
    tinted = renderer.render([(white, T)], K, W, H, tints=[colour]).rgb
    want = renderer.render([(baked, T)], K, W, H).rgb
    assert np.abs(tinted.astype(int) - want.astype(int)).max() <= 1  # same shading, 8-bit colour
    # The tint lasts one render; another tint needs no upload.
    plain = renderer.render([(white, T)], K, W, H).rgb
    assert plain[240, 320].min() > 200
    renderer.render([(white, T)], K, W, H, tints=[(0.1, 0.9, 0.1)])
    assert renderer.uploads == uploads + 2  # white and baked, once each
    with pytest.raises(RenderError, match="one tint"):
        renderer.render([(white, T), (white, _pose((0.1, 0, 0.5)))], K, W, H,
                        tints=[colour, None])
    with pytest.raises(RenderError, match=r"in \[0, 1\]"):
        renderer.render([(white, T)], K, W, H, tints=[(2.0, 0, 0)])
    with pytest.raises(RenderError, match="expected 1 entries"):
        renderer.render([(white, T)], K, W, H, tints=[])


# ---------------------------------------------------------------------------- masks


def test_object_behind_another_is_hidden(renderer: Renderer, box: ObjectModel) -> None:
    small = _model(trimesh.creation.box((0.04, 0.04, 0.04)), "small", rgb=(20, 200, 20))
    front, behind = _pose((0.0, 0.0, 0.4)), _pose((0.02, 0.0, 0.7))
    alone = renderer.render([(small, behind)], K, W, H, visibility=True)
    assert alone.visible_fraction == [1.0]
    both = renderer.render([(box, front), (small, behind)], K, W, H, visibility=True)
    assert both.masks[1].sum() == 0  # wholly behind the box
    assert both.visible_fraction[1] == 0.0
    np.testing.assert_array_equal(both.full_masks[1], alone.masks[0])
    assert both.visible_fraction[0] == 1.0
    # Shift it half out from behind the box's edge: part shows.
    partly = _pose((0.092, 0.0, 0.7))  # its centre projects onto the box edge
    half = renderer.render([(box, front), (small, partly)], K, W, H, visibility=True)
    solo = renderer.render([(small, partly)], K, W, H).masks[0]
    assert 0.2 < half.visible_fraction[1] < 0.8
    assert half.visible_fraction[1] == pytest.approx(half.masks[1].sum() / solo.sum())
    np.testing.assert_array_equal(half.full_masks[1], solo)
    assert not (half.masks[0] & half.masks[1]).any()
    np.testing.assert_array_equal(half.labels == 2, half.masks[1])


def test_out_of_view_object_has_zero_visibility(renderer: Renderer, box: ObjectModel) -> None:
    result = renderer.render(
        [(box, _pose((5.0, 0.0, 0.5))), (box, _pose((0.0, 0.0, -1.0)))], K, W, H,
        visibility=True,
    )
    assert result.visible_fraction == [0.0, 0.0]
    assert not result.masks[0].any() and not result.full_masks[1].any()


def test_same_model_twice_and_masks_only_path(renderer: Renderer, box: ObjectModel) -> None:
    objects = [(box, _pose((-0.08, 0.0, 0.5))), (box, _pose((0.08, 0.0, 0.5)))]
    shaded = renderer.render(objects, K, W, H, visibility=True)
    fast = renderer.render_masks(objects, K, W, H, visibility=True)
    assert fast.rgb is None
    for a, b in zip(shaded.masks, fast.masks, strict=True):
        assert a.sum() > 1000
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(shaded.depth, fast.depth, atol=1e-5)
    assert fast.visible_fraction == [1.0, 1.0]
    assert not (shaded.masks[0] & shaded.masks[1]).any()


def test_many_objects_visibility_beyond_one_union_pass(renderer: Renderer) -> None:
    cube = _model(trimesh.creation.box((0.02, 0.02, 0.02)), "cube", rgb=(100, 100, 250))
    poses = [_pose((-0.3 + 0.02 * i, 0.0, 1.0 + 0.01 * i)) for i in range(30)]
    result = renderer.render_masks([(cube, T) for T in poses], K, W, H, visibility=True)
    for i, T in enumerate(poses):
        solo = renderer.render_masks([(cube, T)], K, W, H).masks[0]
        np.testing.assert_array_equal(result.full_masks[i], solo)


def test_empty_scene(renderer: Renderer) -> None:
    result = renderer.render([], K, 64, 48, visibility=True)
    assert result.masks == [] and result.visible_fraction == []
    assert not result.rgb.any() and not result.depth.any()


# ---------------------------------------------------------------------------- lifecycle


def test_mesh_cache_is_bounded_lru() -> None:
    models = [_model(trimesh.creation.box((0.05, 0.05, 0.05)), f"lru{i}") for i in range(3)]
    with Renderer(mesh_cache_size=2) as r:
        for m in models:
            r.render_masks([(m, _pose())], K, 64, 48)
        assert r.cached_meshes == 2 and r.uploads == 3
        r.render_masks([(models[2], _pose())], K, 64, 48)
        assert r.uploads == 3  # still cached: no re-upload
        r.render_masks([(models[0], _pose())], K, 64, 48)
        assert r.uploads == 4  # evicted earlier, uploaded again


def test_memory_flat_over_200_renders(renderer: Renderer, box: ObjectModel) -> None:
    objects = [(box, _pose((0.0, 0.0, 0.5), (0.1, 0.2, 0.0)))]
    for _ in range(30):  # warm up: shader compilation, framebuffers, allocator pools
        renderer.render(objects, K, W, H, visibility=True)
        renderer.render(objects, K, 320, 240)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    for i in range(200):
        renderer.render(objects if i % 2 else objects * 2, K, W, H, visibility=bool(i % 3))
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 8, grown_mib


def test_render_from_another_thread(box: ObjectModel) -> None:
    with Renderer() as r:
        main = r.render_masks([(box, _pose())], K, 64, 48).masks[0]
        out: list = []
        worker = threading.Thread(
            target=lambda: out.append(r.render_masks([(box, _pose())], K, 64, 48).masks[0])
        )
        worker.start()
        worker.join(timeout=30)
        np.testing.assert_array_equal(out[0], main)


def test_closed_renderer_and_bad_inputs(box: ObjectModel) -> None:
    r = Renderer()
    with pytest.raises(RenderError, match="K"):
        r.render([(box, _pose())], np.eye(2), 64, 48)
    with pytest.raises(RenderError, match="pose"):
        r.render([(box, np.full((4, 4), np.nan))], K, 64, 48)
    with pytest.raises(RenderError, match="width"):
        r.render([(box, _pose())], K, 0, 48)
    r.render([(box, _pose())], K, 64, 48)
    r.close()
    r.close()  # idempotent
    with pytest.raises(RenderError, match="closed"):
        r.render([(box, _pose())], K, 64, 48)


def test_closing_one_renderer_keeps_others_working(renderer: Renderer, box: ObjectModel) -> None:
    import gc

    before = renderer.render_masks([(box, _pose())], K, 64, 48).masks[0]
    other = Renderer()
    other.render_masks([(box, _pose())], K, 64, 48)
    other.close()
    del other
    gc.collect()  # EGL's display is shared: tearing one context down must not end it
    np.testing.assert_array_equal(renderer.render_masks([(box, _pose())], K, 64, 48).masks[0],
                                  before)


# ---------------------------------------------------------------------------- crops in one call


def _crop_views(n: int) -> list[tuple[ObjectModel, np.ndarray, np.ndarray]]:
    """Built-in (textured) objects, each with the intrinsics of its own crop window."""
    from vipose.bench.render import crop_views

    return crop_views(n, 160, 120)


def test_render_crops_equal_one_render_per_crop(renderer: Renderer) -> None:
    views = _crop_views(5)
    want = np.stack([renderer.render([(m, T)], Kc, 160, 120).rgb for m, T, Kc in views])
    got = renderer.render_crops(views, 160, 120)
    assert got.shape == (5, 120, 160, 3) and got.dtype == np.uint8
    for tile in got:
        assert np.count_nonzero(tile.any(axis=2)) > 2000  # each object is in its image
    np.testing.assert_array_equal(got, want)
    # Fewer objects after more: every image is cleared before it is drawn.
    np.testing.assert_array_equal(renderer.render_crops(views[3:], 160, 120), want[3:])


def test_render_crops_same_model_twice_light_and_empty(renderer: Renderer,
                                                       box: ObjectModel) -> None:
    poses = [_pose((0.0, 0.0, 0.5)), _pose((0.01, 0.0, 0.4), (0.3, 0.2, 0.0))]
    light = Light(intensity=1.0, direction=(0.3, 0.2, 1.0), ambient=0.1)
    Kq = np.array([[150.0, 0.0, 39.5], [0.0, 150.0, 29.5], [0.0, 0.0, 1.0]])
    got = renderer.render_crops([(box, T, Kq) for T in poses], 80, 60, light=light)
    for tile, T in zip(got, poses, strict=True):
        assert np.count_nonzero(tile.any(axis=2)) > 500
        want = renderer.render([(box, T)], Kq, 80, 60, light=light).rgb
        np.testing.assert_array_equal(tile, want)
    assert not np.array_equal(got[0], got[1])
    assert renderer.render_crops([], 160, 120).shape == (0, 120, 160, 3)


def test_render_crops_bad_inputs(box: ObjectModel) -> None:
    with Renderer() as r:
        with pytest.raises(RenderError, match="K"):
            r.render_crops([(box, _pose(), K), (box, _pose(), np.eye(2))], 64, 48)
        with pytest.raises(RenderError, match="pose"):
            r.render_crops([(box, np.full((4, 4), np.inf), K)], 64, 48)
        with pytest.raises(RenderError, match="width"):
            r.render_crops([(box, _pose(), K)], 64, 0)
        Ks = np.array([[150.0, 0.0, 31.5], [0.0, 150.0, 23.5], [0.0, 0.0, 1.0]])
        assert r.render_crops([(box, _pose(), Ks)], 64, 48).any()
    with pytest.raises(RenderError, match="closed"):
        r.render_crops([(box, _pose(), K)], 64, 48)


# ---------------------------------------------------------------------------- the lean shader


def test_one_light_applies_only_where_it_shades_like_pyrender() -> None:
    from vipose.service.vision.renderer import one_light_applies

    plain = {"USE_METALLIC_MATERIAL": 1, "NORMAL_LOC": 1, "MAX_DIRECTIONAL_LIGHTS": 4}
    assert one_light_applies(plain, 1, 0, 0)
    assert one_light_applies({**plain, "HAS_BASE_COLOR_TEX": 1, "COLOR_0_LOC": 3}, 1, 0, 0)
    assert not one_light_applies(plain, 2, 0, 0)  # two lights
    assert not one_light_applies(plain, 1, 1, 0)  # a spot light beside
    assert not one_light_applies(plain, 1, 0, 1)  # a point light beside
    assert not one_light_applies(plain, 0, 0, 0)  # no light: pyrender shades ambient only
    for extra in ("HAS_NORMAL_TEX", "HAS_EMISSIVE_TEX", "DIRECTIONAL_LIGHT_SHADOWS"):
        assert not one_light_applies({**plain, extra: 1}, 1, 0, 0)
    assert not one_light_applies({"USE_GLOSSY_MATERIAL": 1}, 1, 0, 0)


def test_lean_shader_gives_pyrenders_images_bit_for_bit(renderer: Renderer, box: ObjectModel,
                                                       red_sphere: ObjectModel) -> None:
    """Textured built-ins, vertex colours, a uniform colour, a tint, another light, the
    crops pass: what the network was trained on must not change by one level."""
    from vipose.bench.render import FRAME_K, scene
    from vipose.datagen.models import builtin_model

    uniform = recoloured(red_sphere, colour=(0.3, 0.7, 0.2))
    white = recoloured(builtin_model("sugar_box"), colour=(1.0, 1.0, 1.0))
    light = Light(intensity=2.0, direction=(0.4, -0.3, 1.0), ambient=0.25,
                  colour=(1.0, 0.9, 0.7))
    objects = [*scene(5), (box, _pose((0.05, 0.05, 0.3), (0.3, 0.5, 0.1))),
               (red_sphere, _pose((-0.06, 0.04, 0.35))), (uniform, _pose((0.0, -0.06, 0.4)))]
    views = _crop_views(5)
    with Renderer(lean_shader=False) as reference:
        assert renderer.lean_shader and not reference.lean_shader
        for kwargs in ({}, {"light": light}):
            want = reference.render(objects, FRAME_K, W, H, **kwargs)
            got = renderer.render(objects, FRAME_K, W, H, **kwargs)
            np.testing.assert_array_equal(got.rgb, want.rgb)
            np.testing.assert_array_equal(got.depth, want.depth)
            np.testing.assert_array_equal(renderer.render_crops(views, 160, 120, **kwargs),
                                          reference.render_crops(views, 160, 120, **kwargs))
        tinted = [(white, _pose((0.0, 0.0, 0.4), (0.2, 0.9, 0.0)))]
        np.testing.assert_array_equal(
            renderer.render(tinted, K, W, H, tints=[(0.9, 0.5, 0.1)]).rgb,
            reference.render(tinted, K, W, H, tints=[(0.9, 0.5, 0.1)]).rgb)
        # ... and the two really ran different programs.
        names = {n for key in renderer._ctx.gl._program_cache._program_cache
                 for n, _ in key[1:]}
        ref_names = {n for key in reference._ctx.gl._program_cache._program_cache
                     for n, _ in key[1:]}
        programs = list(renderer._ctx.gl._program_cache._program_cache.values())
        ref_programs = list(reference._ctx.gl._program_cache._program_cache.values())
    assert "one_light.frag" in names and "mesh.frag" not in names
    assert "mesh.frag" in ref_names and "one_light.frag" not in ref_names
    # the lean path's programs looked their uniforms up once; pyrender's ask GL each call
    assert all(p.__dict__.get("_locations") for p in programs)
    assert not any("_locations" in p.__dict__ for p in ref_programs)
