"""Object meshes for the service: inline bytes or catalogue names, cached by content hash.

Sources:

- inline: the ``mesh_bytes`` of an ``InitRequest`` (any format
  :func:`vipose.service.vision.meshes.load_mesh` reads from bytes);
- catalogue: a name, looked up first as ``<catalogue_dir>/<name>.glb|.ply|.obj|.stl``
  (the operator's files win), then among the built-in objects
  (:data:`~vipose.objects.builtin.BUILTIN_OBJECTS`).

Names are key-safe ids (no ``/``, no ``..``), and every candidate path is
resolved (symlinks followed) and must still lie inside the catalogue directory:
a symlink pointing elsewhere is refused, not followed; so is anything that is not a
regular file (a FIFO would block the reader, a device never end). Files are read
at most ``max_bytes`` (+1, to tell that a file grew past the limit after its size
was checked).

Before a mesh is parsed, what its file states (faces, vertices, texture pixels:
:func:`.budgets.mesh_counts`) is checked against the limits, so a 4-million-face
OBJ is refused in milliseconds instead of parsed into gigabytes; after parsing
the counts and the bounding box (a plausible size in metres) are checked again.

Loaded models are kept in a bounded LRU keyed by (sha256 of the file bytes,
format, scale, face budget), bounded in count and in bytes (:func:`model_bytes`):
the same mesh sent by two clients, or for two rigs, is parsed and simplified
once. Thread-safe.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vipose.objects.builtin import BUILTIN_OBJECTS, builtin_glb
from vipose.protocol.keys import is_valid_id
from vipose.service.vision.meshes import MeshError, ObjectModel, load_mesh, uniform_colour

from .budgets import mesh_counts, mesh_problem
from .units import MESH_SCALE_FIX

__all__ = ["CATALOGUE_SUFFIXES", "CatalogueError", "LoadedMesh", "MeshCatalogue", "model_bytes"]

log = logging.getLogger(__name__)

#: File suffixes looked up in the catalogue directory, in this order.
CATALOGUE_SUFFIXES: tuple[str, ...] = ("glb", "ply", "obj", "stl")


class CatalogueError(ValueError):
    """A mesh that cannot be had: unknown name, unsafe path, too large, unreadable."""


@dataclass(frozen=True)
class LoadedMesh:
    """A mesh ready for tracking, with where it came from (for the state store).

    Attributes:
        model: the loaded object model (metres, object frame).
        sha256: hex digest of the file bytes.
        file_type: the bytes' format (glb, ply, obj, stl, gltf).
        scale: factor applied to turn file units into metres.
        catalogue: the catalogue name it was looked up by, or None for inline bytes.
        data: the file bytes (kept so that an inline mesh can be persisted).
        colour: the uniform sRGB colour it is rendered in (``InitRequest.colour``),
            or None for the mesh's own colours.
    """

    model: ObjectModel
    sha256: str
    file_type: str
    scale: float
    catalogue: str | None
    data: bytes
    colour: tuple[float, float, float] | None = None


def model_bytes(model: ObjectModel) -> int:
    """Memory an object model holds, bytes (estimate): the full and render meshes'
    vertex and face arrays, their texture images (RGBA), the surface sample."""
    total = int(np.asarray(model.points).nbytes)
    for mesh in {id(m): m for m in (model.mesh, model.render_mesh)}.values():
        total += int(np.asarray(mesh.vertices).nbytes) + int(np.asarray(mesh.faces).nbytes)
        material = getattr(getattr(mesh, "visual", None), "material", None)
        for attr in ("image", "baseColorTexture"):  # simple and PBR materials
            size = getattr(getattr(material, attr, None), "size", None)
            if isinstance(size, tuple) and len(size) == 2:
                total += 4 * int(size[0]) * int(size[1])
    return total


class MeshCatalogue:
    """Mesh lookup and loading with a bounded cache (see the module docstring).

    Args:
        directory: catalogue directory, or None for built-ins only.
        face_budget: faces of each render mesh.
        max_bytes: largest mesh file accepted, bytes.
        max_faces: most faces of a mesh accepted.
        cache_size: loaded meshes kept (LRU).
        max_vertices: most vertices of a mesh accepted.
        max_texture_pixels: largest texture accepted, pixels.
        max_extent_m: largest bounding-box side accepted, metres (after scaling).
        max_cache_bytes: most memory the cached models may hold (:func:`model_bytes`).
    """

    def __init__(self, directory: str | Path | None, *, face_budget: int = 4000,
                 max_bytes: int = 32 * 1024 * 1024, max_faces: int = 500_000,
                 cache_size: int = 32, max_vertices: int = 1_000_000,
                 max_texture_pixels: int = 4096 * 4096, max_extent_m: float = 10.0,
                 max_cache_bytes: int = 512 * 1024 * 1024) -> None:
        self.directory = Path(directory).expanduser().resolve() if directory else None
        if self.directory is not None and not self.directory.is_dir():
            log.warning("catalogue_dir %s is not a directory: only the built-in objects "
                        "can be named in init requests until it exists", self.directory)
        self.face_budget = int(face_budget)
        self.max_bytes = int(max_bytes)
        self.max_faces = int(max_faces)
        self.cache_size = int(cache_size)
        self.max_vertices = int(max_vertices)
        self.max_texture_pixels = int(max_texture_pixels)
        self.max_extent_m = float(max_extent_m)
        self.max_cache_bytes = int(max_cache_bytes)
        self._cache: OrderedDict[tuple, tuple[ObjectModel, int]] = OrderedDict()
        self._cache_bytes = 0
        self._lock = threading.Lock()
        self.loads = 0  # cache misses (meshes parsed), for stats and tests
        self.hits = 0

    # ------------------------------------------------------------------ lookup

    def names(self) -> list[str]:
        """Every name an init request may use: the directory's files, then built-ins."""
        found: list[str] = []
        if self.directory is not None and self.directory.is_dir():
            for p in sorted(self.directory.iterdir()):
                suffix = p.suffix[1:].lower()
                if suffix in CATALOGUE_SUFFIXES and is_valid_id(p.stem) and p.stem not in found:
                    found.append(p.stem)
        return found + [n for n in BUILTIN_OBJECTS if n not in found]

    def _checked(self, candidate: Path) -> Path | str | None:
        """The resolved path of a usable entry; a str saying why it is refused; None
        if there is no such entry (or a dangling link)."""
        assert self.directory is not None
        if not candidate.exists():
            return None
        real = candidate.resolve()
        # A symlink (or anything else) leading out of the directory is refused.
        if not real.is_relative_to(self.directory):
            return (f"catalogue entry {candidate} resolves to {real}, outside the catalogue "
                    f"directory {self.directory}: refused (copy the file into the directory)")
        if not real.is_file():  # a FIFO would block the reader, a device never end
            return f"catalogue entry {candidate} is not a regular file"
        return real

    def _find_file(self, name: str) -> tuple[Path, str] | None:
        if self.directory is None or not self.directory.is_dir():
            return None
        for suffix in CATALOGUE_SUFFIXES:
            checked = self._checked(self.directory / f"{name}.{suffix}")
            if isinstance(checked, str):
                raise CatalogueError(checked)
            if checked is not None:
                return checked, suffix
        return None

    def lookup(self, name: str, scale: float = 1.0,
               colour: tuple[float, float, float] | None = None) -> LoadedMesh:
        """The mesh named ``name`` (catalogue directory first, then built-ins), in
        its own colours or the uniform sRGB ``colour``.

        Raises :class:`CatalogueError` (unknown name, unsafe or oversized file) or
        :class:`~vipose.service.vision.meshes.MeshError` (the file does not load).
        """
        if not is_valid_id(name):
            raise CatalogueError(f"catalogue name {name!r} is not an id ([A-Za-z0-9_-]{{1,64}})")
        hit = self._find_file(name)
        if hit is not None:
            path, suffix = hit
            try:
                size = path.stat().st_size
                if size > self.max_bytes:
                    raise CatalogueError(f"catalogue mesh {path} is {size} bytes, above "
                                         f"limits.max_mesh_bytes={self.max_bytes}")
                with path.open("rb") as f:  # bounded even if the file grew since stat
                    data = f.read(self.max_bytes + 1)
            except OSError as e:
                raise CatalogueError(f"cannot read catalogue mesh {path}: {e}") from None
            if len(data) > self.max_bytes:
                raise CatalogueError(f"catalogue mesh {path} is above "
                                     f"limits.max_mesh_bytes={self.max_bytes}")
            return self.load_bytes(data, suffix, scale, name=name, catalogue=name, colour=colour)
        if name in BUILTIN_OBJECTS:
            return self.load_bytes(builtin_glb(name), "glb", scale, name=name, catalogue=name,
                                   colour=colour)
        where = f" or in {self.directory}" if self.directory is not None else ""
        raise CatalogueError(
            f"no mesh named {name!r} in the catalogue{where}; known: {', '.join(self.names())}. "
            "Send the mesh bytes instead, or add <name>.glb to catalogue_dir")

    # ------------------------------------------------------------------ loading

    def load_bytes(self, data: bytes, file_type: str, scale: float = 1.0, *,
                   name: str | None = None, catalogue: str | None = None,
                   colour: tuple[float, float, float] | None = None) -> LoadedMesh:
        """Load (or fetch from the cache) a mesh file's bytes; ``colour``: a uniform
        sRGB colour to render it in (it keys the cache: one mesh, two colours, two
        models), None for the mesh's own.

        Raises :class:`CatalogueError` for oversized data or a mesh over a limit
        (checked before parsing where the file states it) and
        :class:`~vipose.service.vision.meshes.MeshError` for a mesh that does not load.
        """
        if len(data) > self.max_bytes:
            raise CatalogueError(
                f"mesh is {len(data)} bytes, above limits.max_mesh_bytes={self.max_bytes}; "
                "send a simplified mesh (the service renders at most "
                f"{self.face_budget} faces anyway) or raise the limit")
        sha = hashlib.sha256(data).hexdigest()
        colour = None if colour is None else uniform_colour(colour)
        key = (sha, file_type, float(scale), self.face_budget, colour)
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                self.hits += 1
        if hit is not None:
            return LoadedMesh(hit[0], sha, file_type, float(scale), catalogue, data, colour)
        self._check_counts(data, file_type)
        # Parsing and simplifying take milliseconds to seconds: not under the lock
        # (a rare concurrent load of the same mesh just loads it twice).
        model = load_mesh(data, file_type=file_type, name=name, scale=float(scale),
                          face_budget=self.face_budget, max_faces=self.max_faces, colour=colour)
        self._check_model(model)
        size = model_bytes(model)
        with self._lock:
            self.loads += 1
            old = self._cache.pop(key, None)
            self._cache_bytes += size - (old[1] if old else 0)
            self._cache[key] = (model, size)
            while len(self._cache) > 1 and (len(self._cache) > self.cache_size
                                            or self._cache_bytes > self.max_cache_bytes):
                self._cache_bytes -= self._cache.popitem(last=False)[1][1]
        return LoadedMesh(model, sha, file_type, float(scale), catalogue, data, colour)

    def _check_counts(self, data: bytes, file_type: str) -> None:
        """Refuse, before parsing, a mesh whose file states more than the limits."""
        try:
            counts = mesh_counts(data, file_type)
        except ValueError as e:
            raise MeshError(str(e)) from None
        problem = mesh_problem(counts, max_faces=self.max_faces, max_vertices=self.max_vertices,
                               max_texture_pixels=self.max_texture_pixels)
        if problem is not None:
            raise CatalogueError(f"mesh refused before parsing: {problem}; send a simplified "
                                 f"mesh (the service renders at most {self.face_budget} faces)")

    def _check_model(self, model: ObjectModel) -> None:
        """Refuse a parsed mesh over the vertex limit or of implausible size."""
        n = len(model.mesh.vertices)
        if n > self.max_vertices:
            raise CatalogueError(f"mesh has {n} vertices, above limits.max_mesh_vertices="
                                 f"{self.max_vertices}")
        side = float(np.max(model.extent))
        if not side <= self.max_extent_m:
            raise CatalogueError(f"mesh is {side:.4g} m across, above limits.max_mesh_extent_m="
                                 f"{self.max_extent_m}: {MESH_SCALE_FIX}")

    @property
    def cached(self) -> int:
        """Meshes currently held in the cache."""
        with self._lock:
            return len(self._cache)

    @property
    def cached_bytes(self) -> int:
        """Memory of the cached models (:func:`model_bytes`), bytes."""
        with self._lock:
            return self._cache_bytes


__all__ += ["MeshError"]
