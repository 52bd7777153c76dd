"""Procedural objects: an endless, seeded family of textured meshes for a generic model.

``procedural:<seed>`` names one object; ``procedural:<a>-<b>`` (inclusive) names a
range, expanded by :func:`expand_object_names`. ``plain:<seed>`` (and
``plain:<a>-<b>``) is the same geometry without any colour: what an untextured
CAD mesh gives, which the service colours procedurally by its content (for
training and validating on such meshes). ``thin:<seed>`` (and ``thin:<a>-<b>``)
is a fourth family, kept apart so that no procedural seed changes: flat,
elongated, printed objects 4-15 mm thick (a spatula, scissors, a remote), their
origin off the bounding-box centre by up to 3 cm, as a scan's often is. The same
seed always gives the same mesh and texture, byte-identical GLB and therefore
the same content hash, so a recording, a training run and the service agree on
what an object is.

Three families, chosen by the seed, sized like hand-held objects (largest extent
5-22 cm):

- ``box``: a cuboid with six differently printed faces;
- ``revolved``: a can, jar, bottle or frustum: a stack of superellipse sections
  (round to rounded-square) with a random radius profile, a wrapped label and
  printed lids;
- ``assembly``: two to four overlapping boxes (an L, T or tool-like shape), each
  face drawn from a few printed swatches.

Every print is asymmetric (logos, text-like bars, barcodes and stripes at random
places on a procedural background from :mod:`.textures`), so the pose is
observable, as it is for the built-in objects. Object frame as for the built-in
objects: origin at the bounding-box centre, metres.

The geometry helpers are those of :mod:`.builtin` (one mesh-building kit);
this module only draws the random parameters.
"""

from __future__ import annotations

import functools
import re

import cv2
import numpy as np
import trimesh
from PIL import Image, ImageDraw

from . import builtin as kit
from .textures import TEXTURE_KINDS, texture

__all__ = [
    "PROCEDURAL_FAMILIES",
    "PROCEDURAL_PREFIX",
    "expand_object_names",
    "is_named_object",
    "is_procedural",
    "is_plain",
    "is_thin",
    "named_glb",
    "plain_glb",
    "thin_glb",
    "thin_mesh",
    "procedural_family",
    "procedural_glb",
    "procedural_mesh",
    "procedural_seed",
]

PROCEDURAL_PREFIX = "procedural:"
PLAIN_PREFIX = "plain:"
THIN_PREFIX = "thin:"
PROCEDURAL_FAMILIES = ("box", "revolved", "assembly")

_NAME = re.compile(r"^procedural:(\d{1,9})$")
_PLAIN = re.compile(r"^plain:(\d{1,9})$")
_THIN = re.compile(r"^thin:(\d{1,9})$")
_RANGE = re.compile(r"^(procedural|plain|thin):(\d{1,9})-(\d{1,9})$")
# Texels per metre: coarser than the built-ins' 4000 (a training run holds dozens
# of these at once); still about one texel per pixel at 0.25 m with fx = 600.
_PX_PER_M = 2500.0
_MAX_RANGE = 10_000


def is_procedural(name: str) -> bool:
    """True for ``procedural:<seed>``."""
    return bool(_NAME.match(name))


def is_plain(name: str) -> bool:
    """True for ``plain:<seed>``."""
    return bool(_PLAIN.match(name))


def is_thin(name: str) -> bool:
    """True for ``thin:<seed>``."""
    return bool(_THIN.match(name))


def procedural_seed(name: str) -> int:
    """The seed of ``procedural:<seed>``, ``plain:<seed>`` or ``thin:<seed>``;
    ValueError for anything else."""
    m = _NAME.match(name) or _PLAIN.match(name) or _THIN.match(name)
    if not m:
        raise ValueError(f"{name!r} is not a procedural object name (procedural:<seed>, "
                         "plain:<seed> or thin:<seed>)")
    return int(m.group(1))


def expand_object_names(names: list[str] | tuple[str, ...]) -> list[str]:
    """Expand ``procedural:<a>-<b>``, ``plain:<a>-<b>`` and ``thin:<a>-<b>`` ranges
    (inclusive); other names pass through.

    Raises:
        ValueError: an empty, reversed or over-long range.
    """
    out: list[str] = []
    for name in names:
        m = _RANGE.match(name)
        if not m:
            out.append(name)
            continue
        prefix, a, b = m.group(1) + ":", int(m.group(2)), int(m.group(3))
        if b < a or b - a + 1 > _MAX_RANGE:
            raise ValueError(f"bad procedural range {name!r}: need a <= b and at most "
                             f"{_MAX_RANGE} objects")
        out += [f"{prefix}{s}" for s in range(a, b + 1)]
    return out


def procedural_family(seed: int) -> str:
    """Which family the seed draws (fixed by the seed alone)."""
    return PROCEDURAL_FAMILIES[int(np.random.default_rng([seed, 7]).integers(3))]


def procedural_mesh(seed: int) -> trimesh.Trimesh:
    """A freshly generated UV-textured mesh for ``seed`` (metres, centred)."""
    if not 0 <= seed < 10**9:
        raise ValueError(f"procedural seed must be in [0, 1e9), got {seed}")
    rng = np.random.default_rng([seed, 11])
    family = procedural_family(seed)
    if family == "box":
        mesh = _box(rng)
    elif family == "revolved":
        mesh = _revolved(rng)
    else:
        mesh = _assembly(rng)
    # Centre on the bounding box, as the built-ins are.
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    return mesh


@functools.lru_cache(maxsize=256)
def procedural_glb(seed: int) -> bytes:
    """The object as GLB bytes (texture embedded): how it travels as a mesh."""
    return procedural_mesh(seed).export(file_type="glb")


@functools.lru_cache(maxsize=256)
def plain_glb(seed: int) -> bytes:
    """``plain:<seed>`` as GLB bytes: the procedural geometry, no texture or colour."""
    mesh = procedural_mesh(seed)
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(file_type="glb")


def thin_mesh(seed: int) -> trimesh.Trimesh:
    """``thin:<seed>``: a flat, elongated, printed object (metres), 4-15 mm thick
    along y, 7-27 cm long along x; its outline a random star-shaped polygon; its
    origin up to 3 cm off the bounding-box centre on each axis."""
    if not 0 <= seed < 10**9:
        raise ValueError(f"thin seed must be in [0, 1e9), got {seed}")
    rng = np.random.default_rng([seed, 13])
    half_length = float(rng.uniform(0.04, 0.11))
    half_width = half_length * float(rng.uniform(0.12, 0.45))
    thickness = float(rng.uniform(0.004, 0.015))  # at most half the width, below
    n = 64
    theta = 2 * np.pi * np.arange(n) / n
    radius = np.ones(n)
    for k in range(2, 7):  # a lumpy outline: low harmonics, random phases
        radius += rng.uniform(0.0, 0.4 / k) * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
    radius = np.clip(radius, 0.35, None)
    # Points (x, z) counter-clockwise seen from +y from +z, as kit._superellipse.
    ring = np.stack([half_length * radius * np.sin(theta),
                     half_width * radius * np.cos(theta)], axis=1)
    span = ring.max(axis=0) - ring.min(axis=0)
    thickness = max(0.004, min(thickness, float(span[1]) / 2))
    sections = [(-thickness / 2, ring), (thickness / 2, ring)]
    perimeter = float(np.linalg.norm(np.diff(np.vstack([ring, ring[:1]]), axis=0),
                                      axis=1).sum())
    side_w, side_h = _px(perimeter), _px(thickness)
    face_w, face_h = _px(float(span[0])), _px(float(span[1]))
    atlas = _side_and_caps_atlas((side_w, side_h), (face_w, face_h), rng)
    aw, ah = atlas.size
    side = kit._ring_mesh(sections, (1 - side_h / ah, 1.0), (0.0, side_w / aw))
    half = float(max(span) / 2)
    # The caps' texture: the outline's extent over its tile, 0.9 of it so that a fan
    # centred on the outline's mean (not its box centre) stays inside the tile.
    uv_radius = (0.45 * face_w / aw * half / (span[0] / 2),
                 0.45 * face_h / ah * half / (span[1] / 2))
    v_face = 1 - (side_h + face_h / 2) / ah
    top = kit._cap(thickness / 2, ring, True, (0.5 * face_w / aw, v_face), uv_radius, half)
    bottom = kit._cap(-thickness / 2, ring, False, (1.5 * face_w / aw, v_face), uv_radius, half)
    mesh = kit._textured(*kit._merge([side, top, bottom]), atlas)
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2 + rng.uniform(-0.03, 0.03, 3))
    return mesh


@functools.lru_cache(maxsize=256)
def thin_glb(seed: int) -> bytes:
    """``thin:<seed>`` as GLB bytes (texture embedded)."""
    return thin_mesh(seed).export(file_type="glb")


# --------------------------------------------------------------------------- painting


def _px(metres: float) -> int:
    return max(16, int(round(metres * _PX_PER_M)))


def _colour(rng: np.random.Generator) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(0, 256, 3))


def _paint(img: Image.Image, rng: np.random.Generator) -> None:
    """A random asymmetric print: a background (flat, or a procedural texture),
    then logos, text-like bars, a barcode and stripes at random places."""
    w, h = img.size
    if rng.random() < 0.45:
        bg = texture(TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))], rng, 256)
        img.paste(Image.fromarray(cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)))
    else:
        img.paste(_colour(rng), (0, 0, w, h))
    d = ImageDraw.Draw(img)
    if rng.random() < 0.5:  # a band of another colour
        y0, y1 = sorted(rng.uniform(0, h, 2))
        d.rectangle((0, y0, w, y1), fill=_colour(rng))
    for _ in range(int(rng.integers(1, 4))):
        r = rng.uniform(0.08, 0.3) * min(w, h)
        c = (rng.uniform(r, w - r), rng.uniform(r, h - r)) if min(w, h) > 2 * r else (w / 2, h / 2)
        kit._blob(d, c, (r * rng.uniform(0.6, 1.6), r), rng, _colour(rng),
                  wobble=rng.uniform(0.05, 0.3))
    for _ in range(int(rng.integers(1, 3))):
        x0, y0 = rng.uniform(0, 0.6) * w, rng.uniform(0, 0.7) * h
        box = (int(x0), int(y0), int(x0 + rng.uniform(0.2, 0.4) * w),
               int(y0 + rng.uniform(0.1, 0.3) * h))
        kit._words(d, box, rng, _colour(rng), max(6, int(rng.uniform(0.03, 0.08) * h)))
    if rng.random() < 0.4 and w > 60 and h > 60:
        x0, y0 = rng.uniform(0, 0.8) * w, rng.uniform(0, 0.8) * h
        kit._barcode(d, (int(x0), int(y0), int(x0 + 0.15 * w) + 20, int(y0 + 0.15 * h) + 20),
                     rng)


def _tile(size: tuple[int, int], rng: np.random.Generator) -> Image.Image:
    img = Image.new("RGB", size, (128, 128, 128))
    _paint(img, rng)
    return img


def _side_and_caps_atlas(side: tuple[int, int], cap: tuple[int, int],
                         rng: np.random.Generator) -> Image.Image:
    """A printed atlas for an extruded or revolved object: the side strip (w, h px)
    on top, the two caps' tiles (w, h px each) side by side below it."""
    atlas = Image.new("RGB", (max(side[0], 2 * cap[0]), side[1] + cap[1]), (0, 0, 0))
    atlas.paste(_tile(side, rng), (0, 0))
    atlas.paste(_tile(cap, rng), (0, side[1]))
    atlas.paste(_tile(cap, rng), (cap[0], side[1]))
    return atlas


# --------------------------------------------------------------------------- families


def _box(rng: np.random.Generator) -> trimesh.Trimesh:
    size = tuple(float(s) for s in rng.uniform([0.05, 0.03, 0.02], [0.22, 0.22, 0.12]))
    size = tuple(rng.permutation(size))
    return kit._box_object(size, dict.fromkeys(kit._BOX_FACES, _paint),
                           int(rng.integers(2**31)), px=_px)


def _revolved(rng: np.random.Generator) -> trimesh.Trimesh:
    height = float(rng.uniform(0.06, 0.22))
    a = float(rng.uniform(0.025, 0.06))
    b = a * float(rng.uniform(0.6, 1.0)) if rng.random() < 0.4 else a
    p = 2.0 if rng.random() < 0.6 else float(rng.uniform(2.5, 5.0))
    n = 48
    # Radius profile: 4-6 knots along the height, a possible neck at the top.
    k = int(rng.integers(4, 7))
    t = np.linspace(0.0, 1.0, k)
    scale = rng.uniform(0.6, 1.0, k)
    if rng.random() < 0.35:  # bottle: narrow the top fifth to a neck
        scale[-1] = scale[-2] = rng.uniform(0.25, 0.45)
    t_fine = np.linspace(0.0, 1.0, 12)
    s_fine = np.interp(t_fine, t, scale)
    sections = [(-height / 2 + ti * height,
                 np.roll(kit._superellipse(a * si, b * si, p, n), -n // 2, axis=0))
                for ti, si in zip(t_fine, s_fine, strict=True)]
    circumference = 2 * np.pi * np.sqrt((a ** 2 + b ** 2) / 2) * float(s_fine.max())
    side_w, side_h, lid = _px(circumference), _px(height), _px(2 * max(a, b))
    atlas = _side_and_caps_atlas((side_w, side_h), (lid, lid), rng)
    aw, ah = atlas.size
    side = kit._ring_mesh(sections, (1 - side_h / ah, 1.0), (0.0, side_w / aw))
    lid_r = (0.5 * lid / aw, 0.5 * lid / ah)
    v_lid = 1 - (side_h + lid / 2) / ah
    s_top, s_bot = float(s_fine[-1]), float(s_fine[0])
    top = kit._cap(sections[-1][0], sections[-1][1], True, (0.5 * lid / aw, v_lid),
                   (lid_r[0] * s_top, lid_r[1] * s_top), a * s_top)
    bottom = kit._cap(sections[0][0], sections[0][1], False, (1.5 * lid / aw, v_lid),
                      (lid_r[0] * s_bot, lid_r[1] * s_bot), a * s_bot)
    return kit._textured(*kit._merge([side, top, bottom]), atlas)


def _assembly(rng: np.random.Generator) -> trimesh.Trimesh:
    s = 192
    n_swatches = 3
    atlas = Image.new("RGB", (s * n_swatches, s))
    swatch_rects = []
    for i in range(n_swatches):
        atlas.paste(_tile((s, s), rng), (i * s, 0))
        swatch_rects.append((i * s + 1, 1, (i + 1) * s - 1, s - 1))  # 1 px in: no bleeding
    # A main bar, then 1-3 parts attached to it at random places along it.
    length = float(rng.uniform(0.10, 0.22))
    thick = rng.uniform([0.02, 0.015], [0.05, 0.04])
    boxes = [(np.array([-length / 2, -thick[0] / 2, -thick[1] / 2]),
              np.array([length / 2, thick[0] / 2, thick[1] / 2]))]
    for _ in range(int(rng.integers(1, 4))):
        w = float(rng.uniform(0.015, 0.05))
        tall = float(rng.uniform(0.03, 0.10))
        deep = float(rng.uniform(0.015, 0.05))
        x = float(rng.uniform(-length / 2 + w / 2, length / 2 - w / 2))
        up = 1.0 if rng.random() < 0.6 else -1.0
        y0 = up * thick[0] / 2 * 0.5  # overlaps the bar
        y1 = y0 + up * tall
        boxes.append((np.array([x - w / 2, min(y0, y1), -deep / 2]),
                      np.array([x + w / 2, max(y0, y1), deep / 2])))
    parts = []
    for lo, hi in boxes:
        rects = {face: swatch_rects[int(rng.integers(n_swatches))] for face in kit._BOX_FACES}
        parts.append(kit._box_part(tuple(lo), tuple(hi), rects, atlas.size))
    return kit._textured(*kit._merge(parts), atlas)


# --------------------------------------------------------------------------- names


def is_named_object(name: str) -> bool:
    """True for a built-in name, ``procedural:<seed>``, ``plain:<seed>`` or
    ``thin:<seed>``: objects that need no file."""
    return (name in kit.BUILTIN_OBJECTS or is_procedural(name) or is_plain(name)
            or is_thin(name))


def named_glb(name: str) -> bytes:
    """GLB bytes of a built-in or procedural object name.

    Raises:
        KeyError: neither a built-in name, ``procedural:<seed>``, ``plain:<seed>`` nor
            ``thin:<seed>``.
    """
    if name in kit.BUILTIN_OBJECTS:
        return kit.builtin_glb(name)
    if is_procedural(name):
        return procedural_glb(procedural_seed(name))
    if is_plain(name):
        return plain_glb(procedural_seed(name))
    if is_thin(name):
        return thin_glb(procedural_seed(name))
    raise KeyError(f"unknown object {name!r}: not a built-in ({', '.join(kit.BUILTIN_OBJECTS)}), "
                   f"procedural:<seed>, plain:<seed> nor thin:<seed>")
