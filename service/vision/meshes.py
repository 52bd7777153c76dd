"""Object meshes: loading, validation, render-size simplification, model points.

An :class:`ObjectModel` is everything the vision core needs about one rigid object:
the full mesh (for display and export), a render mesh small enough to draw every
frame (<= ``face_budget`` faces, coloured), the 3D bounding box that drives VIPose's
crop, the diameter and a fixed surface sample for ADD / ADD-S.

Frames and units: everything is in the object frame as given by the file, in metres
(multiplied by ``scale``). The origin is *not* moved: a pose ``T_co`` refers to the
mesh's own frame, so recentring here would silently change every pose.

What ``load_mesh`` accepts:

* a path (``str`` / ``Path``): OBJ (+ MTL + texture images beside it), PLY (vertex
  colours), GLB / GLTF, STL, or a ZIP holding any of those with their side files;
* ``bytes`` with ``file_type``: GLB (self-contained, textures included: the
  recommended way to send a textured mesh), PLY, STL, ZIP (an OBJ with its MTL and
  images), GLTF with embedded (data-URI) buffers, and bare OBJ. Bare OBJ bytes
  cannot reach their MTL or images, so they load as geometry only and get the
  procedural colouring below.

Meshes without colour information (no non-uniform texture, no vertex or face
colours) get a deterministic procedural colouring seeded by the content hash, so
that the tracker's network always has some texture to match, and a warning
(:data:`UNCOLOURED_HINT`). ``colour=`` (sRGB, ``InitRequest.colour``) gives any
mesh one uniform colour instead, replacing its own texture or colours: what an
untextured CAD mesh of a one-colour object should get.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

__all__ = [
    "COLOURINGS",
    "SUPPORTED_FILE_TYPES",
    "UNCOLOURED_HINT",
    "MeshError",
    "ObjectModel",
    "RenderArrays",
    "load_mesh",
    "model_from_trimesh",
    "recoloured",
    "render_arrays",
    "uniform_colour",
]

log = logging.getLogger(__name__)

SUPPORTED_FILE_TYPES: tuple[str, ...] = ("obj", "ply", "glb", "gltf", "stl", "zip")
_FORMATS_WITH_SIDE_FILES = ("obj", "gltf")

# A largest extent above this (in metres, after ``scale``) is almost certainly a
# file authored in millimetres or centimetres; hand-held YCB objects are < 0.3 m.
MM_WARNING_EXTENT_M = 5.0
# Colour samples per render-mesh vertex when carrying colour across simplification:
# enough that each vertex averages a patch of the original surface, not one texel.
_COLOUR_SAMPLES_PER_VERTEX = 24
# Bound on the hull vertices used for the exact diameter (pdist is O(n^2) memory).
_MAX_HULL_POINTS = 3000

#: How a model's render mesh is coloured (``ObjectModel.colouring``).
COLOURINGS: tuple[str, ...] = ("texture", "vertex", "face", "uniform", "procedural")
#: What to do about a mesh without colour; in the service log and the init reply.
UNCOLOURED_HINT = (
    "it is rendered with procedural colours, which a real object's image will not match: "
    "give the object's colour (InitRequest.colour, vipose-pose init --colour R G B, sRGB "
    "in [0, 1]) or send a mesh with its texture or vertex colours")


class MeshError(ValueError):
    """A mesh that cannot be used: unreadable, empty, degenerate or too large."""


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One rigid object, ready for rendering and metrics. Arrays are read-only.

    Attributes:
        name: a human-readable name (file stem, built-in name, or caller's choice).
        content_hash: sha256 hex of the source bytes. For a textured OBJ or GLTF
            loaded from a path (with MTL / image / buffer side files) the decoded
            texture pixels are hashed in too: the main file alone does not say
            what the object looks like.
        render_key: key under which renderers cache this object's GPU buffers:
            content_hash plus the load parameters that change the render mesh
            (scale, face budget). Equal keys mean interchangeable render meshes.
        mesh: the full mesh in metres with its visuals (texture or colours).
        render_mesh: at most ``face_budget`` faces; the full mesh itself (texture
            kept) when it already fits, else simplified with per-vertex colours.
        bbox_corners: (8, 3) corners of the axis-aligned bounding box, object frame, m.
        centre: (3,) centre of that box, object frame, m.
        extent: (3,) side lengths of that box, m.
        diameter: largest distance between two points of the mesh (exact, from the
            convex hull's vertices), m. Falls back to the bbox diagonal when the
            hull cannot be built.
        points: (n_points, 3) fixed, seeded, area-uniform surface sample for ADD/ADD-S.
        colouring: how ``render_mesh`` is coloured, one of :data:`COLOURINGS`:
            the mesh's own texture, vertex or face colours, a ``uniform`` colour
            asked for, or ``procedural`` (the mesh has no colour at all).
    """

    name: str
    content_hash: str
    render_key: str
    mesh: trimesh.Trimesh
    render_mesh: trimesh.Trimesh
    bbox_corners: np.ndarray
    centre: np.ndarray
    extent: np.ndarray
    diameter: float
    points: np.ndarray
    colouring: str = "procedural"

    @property
    def n_faces(self) -> int:
        """Faces of the render mesh."""
        return int(len(self.render_mesh.faces))


def load_mesh(
    source: str | Path | bytes,
    *,
    file_type: str | None = None,
    name: str | None = None,
    face_budget: int = 4000,
    n_points: int = 2000,
    seed: int = 0,
    scale: float = 1.0,
    max_faces: int = 2_000_000,
    colour: tuple[float, float, float] | None = None,
    warn_uncoloured: bool = True,
) -> ObjectModel:
    """Load, validate and prepare a mesh (see the module docstring for formats).

    Args:
        source: a file path, or the file's bytes (then ``file_type`` is required).
        file_type: one of ``SUPPORTED_FILE_TYPES``; inferred from a path's suffix.
        name: defaults to the file stem, or ``mesh-<hash prefix>`` for bytes.
        face_budget: most faces in ``render_mesh``.
        n_points: size of the ADD / ADD-S surface sample.
        seed: seed of that sample (the same seed gives the same points).
        scale: multiplies all coordinates (e.g. 0.001 for a file in millimetres).
            Units are never guessed: a largest extent above 5 m only logs a warning.
        max_faces: meshes with more faces are rejected (memory and load time).
        colour: sRGB (r, g, b), each in [0, 1]: render the mesh in this one colour,
            replacing its texture or colours (both meshes of the model get it);
            None keeps the mesh's colours. It joins ``render_key``.
        warn_uncoloured: log a warning when the mesh has no colour (False for
            meshes made uncoloured on purpose, e.g. ``plain:<seed>``).

    Raises:
        MeshError: unreadable data, unsupported type, no faces, non-finite or
            degenerate geometry, more than ``max_faces`` faces, a bad ``colour``.
    """
    data, file_type, path = _read_source(source, file_type)
    if name is None:
        name = path.stem if path is not None else None
    mesh = _parse(data, file_type, path)
    mesh = _validate(mesh, scale=scale, max_faces=max_faces, label=name or file_type)
    image = _texture_image(mesh)
    # OBJ and GLTF files name side files (MTL, images, buffers) that the bytes hashed
    # here do not hold; fold the decoded texture in so that a new picture counts.
    external = path is not None and file_type in _FORMATS_WITH_SIDE_FILES
    content_hash = _content_hash(data, image if external else None)
    return _build_model(
        mesh,
        image,
        name=name or f"mesh-{content_hash[:8]}",
        content_hash=content_hash,
        face_budget=face_budget,
        n_points=n_points,
        seed=seed,
        key_extra=f"scale={scale!r}",
        warn_uncoloured=warn_uncoloured,
        colour=colour,
    )


def model_from_trimesh(
    mesh: trimesh.Trimesh,
    *,
    name: str,
    content_hash: str,
    face_budget: int = 4000,
    n_points: int = 2000,
    seed: int = 0,
    key_extra: str = "",
    warn_uncoloured: bool = True,
    colour: tuple[float, float, float] | None = None,
) -> ObjectModel:
    """Build an :class:`ObjectModel` from an in-memory mesh (metres, object frame).

    The mesh is validated like a loaded one, except that flat geometry (a floor
    quad for a synthetic scene) is allowed, and kept, not copied. The caller
    vouches that ``content_hash`` (any string; a sha256 hex by convention)
    identifies the mesh: renderers cache GPU buffers by it. ``key_extra`` joins
    the render cache key. ``warn_uncoloured=False`` is for clutter made on
    purpose without colour (procedural colours are what it wants). ``colour``
    as in :func:`load_mesh`.

    Raises:
        MeshError: as :func:`load_mesh`.
    """
    mesh = _validate(
        mesh, scale=1.0, max_faces=np.iinfo(np.int64).max, label=name, allow_flat=True
    )
    return _build_model(
        mesh,
        _texture_image(mesh),
        name=name,
        content_hash=content_hash,
        face_budget=face_budget,
        n_points=n_points,
        seed=seed,
        key_extra=key_extra,
        warn_uncoloured=warn_uncoloured,
        colour=colour,
    )


def _build_model(
    mesh: trimesh.Trimesh,
    image: np.ndarray | None,
    *,
    name: str,
    content_hash: str,
    face_budget: int,
    n_points: int,
    seed: int,
    key_extra: str,
    warn_uncoloured: bool = True,
    colour: tuple[float, float, float] | None = None,
) -> ObjectModel:
    if face_budget < 4:
        raise MeshError(f"face_budget must be >= 4, got {face_budget}")
    if n_points < 1:
        raise MeshError(f"n_points must be >= 1, got {n_points}")
    colour_seed = int.from_bytes(hashlib.sha256(content_hash.encode()).digest()[:8], "big")
    if colour is not None:
        rgba = _uniform_rgba(colour)
        key_extra = f"{key_extra}|colour={rgba.tolist()}"
        mesh, render_mesh = _uniform_meshes(mesh, face_budget, rgba)
        colouring = "uniform"
    elif _has_colour(mesh, image):
        render_mesh = _render_mesh(mesh, image, face_budget, colour_seed)
        colouring = "texture" if image is not None else str(mesh.visual.kind)
    else:
        if warn_uncoloured:
            log.warning("mesh %s has no colour (no texture, vertex or face colours): %s",
                        name, UNCOLOURED_HINT)
        mesh, render_mesh = _procedural_meshes(mesh, face_budget, colour_seed)
        colouring = "procedural"
    lo, hi = mesh.bounds
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])],
        dtype=np.float64,
    )
    points, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    render_key = hashlib.sha256(
        f"{content_hash}|budget={face_budget}|{key_extra}".encode()
    ).hexdigest()
    return ObjectModel(
        name=name,
        content_hash=content_hash,
        render_key=render_key,
        mesh=mesh,
        render_mesh=render_mesh,
        bbox_corners=_frozen(corners),
        centre=_frozen((lo + hi) / 2.0),
        extent=_frozen(hi - lo),
        diameter=_diameter(mesh),
        points=_frozen(np.asarray(points, dtype=np.float64)),
        colouring=colouring,
    )


def recoloured(
    model: ObjectModel,
    *,
    colour: tuple[float, float, float] | None = None,
    procedural_seed: int | None = None,
) -> ObjectModel:
    """The same object with another render appearance, for training: its render
    mesh's geometry in one sRGB ``colour``, or with the procedural colouring of
    ``procedural_seed`` (what another uncoloured object would get). Exactly one of
    the two. Geometry, box and points are shared; ``render_key`` differs, so a
    renderer uploads it once beside the original.

    Raises:
        MeshError: both or neither given, a bad ``colour``.
    """
    if (colour is None) == (procedural_seed is None):
        raise MeshError("recoloured needs exactly one of colour and procedural_seed")
    geometry = model.render_mesh
    budget = max(4, len(geometry.faces))
    if colour is not None:
        rgba = _uniform_rgba(colour)
        _, render = _uniform_meshes(geometry, budget, rgba)
        tag, colouring = f"colour={rgba.tolist()}", "uniform"
    else:
        bounds = np.asarray(model.mesh.bounds)
        if len(geometry.faces) < 1000:  # a coarse render mesh: procedural needs vertices
            geometry = _subdivide(geometry, 4000)
        render = trimesh.Trimesh(geometry.vertices, geometry.faces, process=False,
                                 vertex_colors=_procedural_colours(geometry.vertices, bounds,
                                                                   int(procedural_seed)))
        tag, colouring = f"procedural={int(procedural_seed)}", "procedural"
    key = hashlib.sha256(f"{model.render_key}|{tag}".encode()).hexdigest()
    return dataclasses.replace(model, render_mesh=render, render_key=key, colouring=colouring)


def uniform_colour(colour: object) -> tuple[float, float, float]:
    """``colour`` checked as sRGB (r, g, b), each finite and in [0, 1].

    Raises:
        MeshError: not three numbers in [0, 1] (0-255 values need / 255).
    """
    try:
        c = np.asarray(colour, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        c = np.empty(0)
    if c.shape != (3,) or not np.all(np.isfinite(c)) or np.any((c < 0) | (c > 1)):
        raise MeshError(f"colour must be sRGB (r, g, b), each in [0, 1] (8-bit values / 255), "
                        f"got {colour!r}")
    return float(c[0]), float(c[1]), float(c[2])


def _uniform_rgba(colour: object) -> np.ndarray:
    """(4,) uint8 RGBA of an sRGB colour in [0, 1], opaque (what vertex colours hold)."""
    rgb = np.round(np.asarray(uniform_colour(colour)) * 255.0)
    return np.concatenate([rgb, [255.0]]).astype(np.uint8)


def _uniform_meshes(
    mesh: trimesh.Trimesh, face_budget: int, rgba: np.ndarray
) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """Full and render mesh in one colour: the geometry (simplified to the budget
    if need be) with every vertex ``rgba``; texture and own colours dropped."""
    full = trimesh.Trimesh(mesh.vertices, mesh.faces,
                           vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)), process=False)
    if len(mesh.faces) <= face_budget:
        return full, full
    geometry = _simplify(mesh, face_budget)
    render = trimesh.Trimesh(geometry.vertices, geometry.faces,
                             vertex_colors=np.tile(rgba, (len(geometry.vertices), 1)),
                             process=False)
    return full, render


@dataclass(frozen=True)
class RenderArrays:
    """A mesh unrolled into triangle corners (3 per face), as a renderer draws it.

    Attributes:
        positions: (3F, 3) float32 corner positions, object frame, metres.
        normals: (3F, 3) float32 unit normals, smooth across edges sharper than
            the crease angle only.
        uv: (3F, 2) float32 texture coordinates (v up), or None.
        colours: (3F, 4) uint8 sRGB vertex colours, or None.
        texture: the base-colour image (PIL), or None.
        colour_factor: (4,) RGBA in [0, 1] multiplying the texture or colours.
    """

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray | None
    colours: np.ndarray | None
    texture: Image.Image | None
    colour_factor: np.ndarray


def render_arrays(mesh: trimesh.Trimesh, crease_angle_deg: float = 45.0) -> RenderArrays:
    """Per-corner arrays of a mesh for drawing (see :class:`RenderArrays`).

    Normals are averaged over the faces around a vertex that meet the corner's
    face at less than ``crease_angle_deg``: a scan or a cylinder shades smoothly,
    a box keeps sharp edges (shared corner normals would shade its faces as if
    bent). trimesh's ``smooth_shaded`` does the same by splitting the mesh into
    submeshes, which copies the texture per part: gigabytes for a 4096^2 scan.
    """
    faces = mesh.faces
    uv = colours = texture = None
    factor = np.ones(4)
    visual = mesh.visual
    if getattr(visual, "kind", None) == "texture" and visual.uv is not None:
        material = visual.material
        texture = getattr(material, "baseColorTexture", None)
        if texture is None:
            texture = getattr(material, "image", None)
        if texture is not None:
            uv = np.asarray(visual.uv, dtype=np.float32)[faces].reshape(-1, 2)
            factor = _texture_factor(mesh)
    if texture is None and getattr(visual, "kind", None) in ("vertex", "face"):
        if visual.kind == "vertex":
            colours = np.asarray(visual.vertex_colors, dtype=np.uint8)[faces].reshape(-1, 4)
        else:
            colours = np.repeat(np.asarray(visual.face_colors, dtype=np.uint8), 3, axis=0)
    return RenderArrays(
        positions=np.asarray(mesh.vertices, dtype=np.float32)[faces].reshape(-1, 3),
        normals=_corner_normals(mesh, np.cos(np.radians(crease_angle_deg))).reshape(-1, 3),
        uv=uv,
        colours=colours,
        texture=texture,
        colour_factor=factor,
    )


def _corner_normals(mesh: trimesh.Trimesh, cos_crease: float) -> np.ndarray:
    """(F, 3, 3) float32: per face corner, the area-weighted mean normal of the
    faces around that vertex within the crease angle of the corner's face."""
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    around = np.asarray(mesh.vertex_faces)[mesh.faces]  # (F, 3, K), -1 padded
    valid = around >= 0
    around = np.where(valid, around, 0)
    neighbours = face_normals[around]  # (F, 3, K, 3)
    cos = np.einsum("fd,fckd->fck", face_normals, neighbours)
    weight = np.where(valid & (cos >= cos_crease), area[around], 0.0)
    normals = np.einsum("fck,fckd->fcd", weight, neighbours)
    length = np.linalg.norm(normals, axis=-1, keepdims=True)
    fallback = np.broadcast_to(face_normals[:, None, :], normals.shape)
    normals = np.where(length > 1e-12, normals / np.maximum(length, 1e-12), fallback)
    return normals.astype(np.float32)


# --------------------------------------------------------------------------- loading


def _read_source(
    source: str | Path | bytes, file_type: str | None
) -> tuple[bytes, str, Path | None]:
    path: Path | None = None
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        if file_type is None:
            raise MeshError("file_type is required when the mesh is given as bytes")
    elif isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise MeshError(f"mesh file not found: {path}")
        data = path.read_bytes()
        if file_type is None:
            file_type = path.suffix.lstrip(".")
    else:
        raise MeshError(f"mesh source must be a path or bytes, got {type(source).__name__}")
    file_type = file_type.lower().lstrip(".")
    if file_type not in SUPPORTED_FILE_TYPES:
        raise MeshError(
            f"unsupported mesh type {file_type!r}; supported: {', '.join(SUPPORTED_FILE_TYPES)}"
        )
    if not data:
        raise MeshError("mesh data is empty (0 bytes)")
    return data, file_type, path


def _parse(data: bytes, file_type: str, path: Path | None) -> trimesh.Trimesh:
    """Parse into one mesh; a scene's parts are concatenated with their visuals."""
    try:
        # From a path trimesh resolves the MTL / images / buffers beside the file.
        file_obj = str(path) if path is not None else io.BytesIO(data)
        # process=False: trimesh's processing silently drops faces with NaN
        # vertices; check the raw data first, then process (merge vertices) below.
        scene = trimesh.load(file_obj, file_type=file_type, force="scene", process=False)
        parts = _scene_parts(scene)
    except MeshError:
        raise
    except Exception as exc:  # trimesh raises anything from IndexError to KeyError
        raise MeshError(f"could not parse the data as {file_type}: {exc}") from exc
    if not parts:
        raise MeshError(f"the {file_type} data holds no triangle faces")
    for part in parts:
        if not np.all(np.isfinite(part.vertices)):
            raise MeshError(f"the {file_type} data has non-finite (NaN / inf) vertex coordinates")
        part.process()
    if len(parts) == 1:
        return parts[0]
    try:
        return trimesh.util.concatenate(parts)
    except Exception as exc:
        raise MeshError(f"could not merge the {len(parts)} parts of the scene: {exc}") from exc


def _scene_parts(scene: trimesh.Scene) -> list[trimesh.Trimesh]:
    """The scene's triangle meshes in the scene's base frame.

    Like ``Scene.dump`` but without copying parts whose transform is the identity
    (a copy deep-copies the texture image: 0.3 s for a 4096^2 scan texture).
    """
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry.get(geometry_name)
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        if not np.allclose(transform, np.eye(4)):
            geometry = geometry.copy()
            geometry.apply_transform(transform)
        parts.append(geometry)
    return parts


def _validate(
    mesh: trimesh.Trimesh, *, scale: float, max_faces: int, label: str, allow_flat: bool = False
) -> trimesh.Trimesh:
    n_faces = len(mesh.faces)
    if n_faces == 0 or len(mesh.vertices) == 0:
        raise MeshError(f"mesh {label!r} has no faces")
    if n_faces > max_faces:
        raise MeshError(f"mesh {label!r} has {n_faces} faces, more than max_faces={max_faces}")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeshError(f"mesh {label!r} has non-finite (NaN / inf) vertex coordinates")
    if not (np.isfinite(scale) and scale > 0):
        raise MeshError(f"scale must be a positive finite number, got {scale!r}")
    if scale != 1.0:
        mesh = mesh.copy()
        mesh.apply_scale(scale)
    # Only the vertices used by faces define the object (files may carry strays).
    used = mesh.vertices[np.unique(mesh.faces)]
    extent = used.max(axis=0) - used.min(axis=0)
    if not allow_flat and np.any(extent <= 1e-9):
        raise MeshError(
            f"mesh {label!r} is degenerate: its bounding box has zero volume (extent {extent} m)"
        )
    if mesh.area <= 0:
        raise MeshError(f"mesh {label!r} is degenerate: its faces have zero area")
    largest = float(extent.max())
    if largest > MM_WARNING_EXTENT_M:
        factor = 0.001 if largest > 50 else 0.01
        unit = "millimetres" if factor == 0.001 else "centimetres"
        log.warning(
            "mesh %r: largest extent is %.4g (units taken as metres); this looks like %s: "
            "pass scale=%g to load it in metres",
            label, largest, unit, factor,
        )
    return mesh


def _content_hash(data: bytes, image: np.ndarray | None) -> str:
    digest = hashlib.sha256(data)
    if image is not None:
        digest.update(np.ascontiguousarray(image).tobytes())
    return digest.hexdigest()


# --------------------------------------------------------------------------- colour


def _texture_image(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """The base-colour texture as an (h, w, 4) uint8 array, or None if there is none."""
    visual = mesh.visual
    if getattr(visual, "kind", None) != "texture" or visual.uv is None:
        return None
    material = visual.material
    image = getattr(material, "baseColorTexture", None)
    if image is None:
        image = getattr(material, "image", None)
    return None if image is None else np.asarray(image.convert("RGBA"))


def _texture_factor(mesh: trimesh.Trimesh) -> np.ndarray:
    """RGBA factor in [0, 1] that renderers multiply the texture by: a PBR
    baseColorFactor, or an MTL's diffuse Kd (pyrender uses it the same way)."""
    material = mesh.visual.material
    factor = getattr(material, "baseColorFactor", None)
    if factor is None:
        factor = getattr(material, "diffuse", None)
    if factor is None:
        return np.ones(4)
    raw = np.asarray(factor).reshape(-1)
    factor = raw.astype(np.float64)
    if raw.dtype.kind in "ui" or factor.max() > 1.0:  # trimesh keeps uint8 0-255
        factor = factor / 255.0
    return np.concatenate([factor, np.ones(4)])[:4]


def _has_colour(mesh: trimesh.Trimesh, image: np.ndarray | None) -> bool:
    """True when the mesh carries colour worth keeping.

    A uniform texture counts as no texture: trimesh gives OBJ data whose MTL is
    missing a 2x2 grey placeholder image, which would render as a flat grey blob.
    """
    if getattr(mesh.visual, "kind", None) in ("vertex", "face"):
        return True
    return image is not None and bool((image[..., :3] != image[0, 0, :3]).any())


def _surface_colours(
    mesh: trimesh.Trimesh, image: np.ndarray | None, faces: np.ndarray, bary: np.ndarray
) -> np.ndarray:
    """RGBA uint8 colour of the surface points given by face index + barycentrics."""
    if image is not None:
        uv = np.einsum("nk,nkj->nj", bary, mesh.visual.uv[mesh.faces[faces]])
        texels = _sample_texture(image, uv) * _texture_factor(mesh)
        return np.clip(texels + 0.5, 0, 255).astype(np.uint8)
    visual = mesh.visual
    if visual.kind == "vertex":
        vc = visual.vertex_colors[mesh.faces[faces]].astype(np.float64)
        return np.clip(np.einsum("nk,nkj->nj", bary, vc) + 0.5, 0, 255).astype(np.uint8)
    return visual.face_colors[faces]


def _sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel at each UV, with wrap-around, GL conventions (v = 0 at the bottom)."""
    height, width = image.shape[:2]
    col = np.floor(uv[:, 0] * width).astype(np.int64) % width
    row = np.floor((1.0 - uv[:, 1]) * height).astype(np.int64) % height
    return image[row, col]


def _procedural_colours(vertices: np.ndarray, bounds: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic smooth colour noise (RGBA uint8 per vertex) over the object.

    A sum of random plane waves per channel, 1.5-8 cycles across the object, with
    random phases: features at several scales and no symmetry the pose could hide in.
    A function of position only, so the full and the render mesh agree.
    """
    rng = np.random.default_rng(seed)
    size = float(np.max(bounds[1] - bounds[0]))
    n_waves = 6
    directions = rng.normal(size=(3, n_waves, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    cycles = rng.uniform(1.5, 8.0, size=(3, n_waves, 1))
    freqs = directions * cycles / size
    phases = rng.uniform(0.0, 2 * np.pi, size=(3, n_waves))
    x = np.asarray(vertices, dtype=np.float64) - bounds.mean(axis=0)
    waves = np.sin(2 * np.pi * np.einsum("vd,cwd->vcw", x, freqs) + phases)
    value = waves.sum(axis=-1) / np.sqrt(n_waves / 2.0)  # ~unit variance per channel
    rgb = 0.5 + 0.45 * np.tanh(1.2 * value)
    rgba = np.empty((len(x), 4), dtype=np.uint8)
    rgba[:, :3] = np.round(rgb * 255)
    rgba[:, 3] = 255
    return rgba


# --------------------------------------------------------------------------- render mesh


def _render_mesh(
    mesh: trimesh.Trimesh, image: np.ndarray | None, face_budget: int, colour_seed: int
) -> trimesh.Trimesh:
    """The render mesh of a coloured mesh: itself if it fits, else simplified + recoloured."""
    if len(mesh.faces) <= face_budget:
        render = mesh
    else:
        render = _simplify(mesh, face_budget)
        render.visual = trimesh.visual.ColorVisuals(
            render, vertex_colors=_transfer_colours(mesh, image, render.vertices, colour_seed)
        )
    if render.visual.kind == "face":
        # pyrender draws per-vertex attributes only: give each face its own
        # vertices so face colours survive as vertex colours, exactly.
        colours = np.asarray(render.visual.face_colors)
        render = trimesh.Trimesh(
            render.vertices[render.faces].reshape(-1, 3),
            np.arange(3 * len(render.faces)).reshape(-1, 3),
            vertex_colors=np.repeat(colours, 3, axis=0),
            process=False,
        )
    return render


def _procedural_meshes(
    mesh: trimesh.Trimesh, face_budget: int, colour_seed: int
) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """Full and render mesh of an uncoloured mesh, both with procedural vertex colours.

    Vertex colours are only as fine as the vertices, so a coarse mesh (a 12-face
    STL box) is subdivided for rendering, to about a quarter of the face budget
    or more, else it would show a few smooth gradients and nothing to track.
    """
    bounds = np.asarray(mesh.bounds)
    full = trimesh.Trimesh(
        mesh.vertices,
        mesh.faces,
        vertex_colors=_procedural_colours(mesh.vertices, bounds, colour_seed),
        process=False,
    )
    if len(mesh.faces) > face_budget:
        geometry = _simplify(mesh, face_budget)
    elif len(mesh.faces) < face_budget // 4:
        geometry = _subdivide(mesh, face_budget)
    else:
        geometry = mesh
    render = trimesh.Trimesh(
        geometry.vertices,
        geometry.faces,
        vertex_colors=_procedural_colours(geometry.vertices, bounds, colour_seed),
        process=False,
    )
    return full, render


def _subdivide(mesh: trimesh.Trimesh, face_budget: int) -> trimesh.Trimesh:
    """Midpoint-subdivide (same surface) to as many faces as fit in the budget."""
    # Edge length of an equilateral triangle if the area were split into the budget.
    edge = float(np.sqrt(4.0 * mesh.area / (np.sqrt(3.0) * face_budget)))
    best = mesh
    for _ in range(8):
        vertices, faces = trimesh.remesh.subdivide_to_size(
            mesh.vertices, mesh.faces, max_edge=edge, max_iter=12
        )
        if len(faces) <= face_budget:
            if len(faces) > len(best.faces):
                best = trimesh.Trimesh(vertices, faces, process=False)
            break
        edge *= 1.5
    return best


def _simplify(mesh: trimesh.Trimesh, face_budget: int) -> trimesh.Trimesh:
    # Vertices split at UV seams would be simplified as open boundaries (cracks):
    # simplify the geometry with coincident vertices merged (process=True does it).
    geometry = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    target = face_budget
    for _ in range(6):
        simplified = geometry.simplify_quadric_decimation(face_count=target)
        if 0 < len(simplified.faces) <= face_budget:
            return simplified
        # fast-simplification may overshoot the target slightly: aim lower.
        target = max(4, int(target * 0.9))
    raise MeshError(f"could not simplify the mesh to {face_budget} faces")


def _transfer_colours(
    source: trimesh.Trimesh, image: np.ndarray | None, vertices: np.ndarray, seed: int
) -> np.ndarray:
    """Per-vertex RGBA for a simplified mesh, sampled back from the original surface.

    fast-simplification drops all visuals. Dense colour samples of the original
    surface (the texture looked up at the interpolated UV, or interpolated vertex
    colours) each go to the nearest new vertex, and every vertex takes the mean of
    its samples: a box filter over the patch it stands for, which keeps the mean
    colour. Vertices that got no sample take the nearest sample's colour.
    """
    n = max(20_000, _COLOUR_SAMPLES_PER_VERTEX * len(vertices))
    samples, faces, bary = trimesh.sample.sample_surface(
        source, n, return_barycentric=True, seed=seed
    )
    colours = _surface_colours(source, image, faces, bary).astype(np.float64)
    owner = cKDTree(vertices).query(samples)[1]
    counts = np.bincount(owner, minlength=len(vertices))
    sums = np.stack(
        [np.bincount(owner, weights=colours[:, c], minlength=len(vertices)) for c in range(4)],
        axis=1,
    )
    out = np.empty((len(vertices), 4), dtype=np.float64)
    has = counts > 0
    out[has] = sums[has] / counts[has, None]
    if not has.all():
        out[~has] = colours[cKDTree(samples).query(vertices[~has])[1]]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- metrics


def _diameter(mesh: trimesh.Trimesh) -> float:
    lo, hi = mesh.bounds
    try:
        hull = np.asarray(mesh.convex_hull.vertices)
    except Exception:  # qhull refuses (near-)flat inputs
        return float(np.linalg.norm(hi - lo))
    if len(hull) > _MAX_HULL_POINTS:
        rng = np.random.default_rng(0)
        hull = hull[rng.choice(len(hull), _MAX_HULL_POINTS, replace=False)]
    if len(hull) < 2:
        return float(np.linalg.norm(hi - lo))
    return float(pdist(hull).max())


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=np.float64)
    array.setflags(write=False)
    return array
