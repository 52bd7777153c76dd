"""Object meshes for the service: inline bytes or catalogue names, cached by content hash.

Sources:

- inline: the ``mesh_bytes`` of an ``InitRequest`` (any format
  :func:`vipose.service.vision.meshes.load_mesh` reads from bytes);
- catalogue: a name, looked up first as ``<catalogue_dir>/<name>.glb|.ply|.obj|.stl``
  (the operator's files win), then among the built-in objects
  (:data:`~vipose.service.vision.builtin_objects.BUILTIN_OBJECTS`).

Names are key-safe ids (no ``/``, no ``..``), and every candidate path is
resolved (symlinks followed) and must still lie inside the catalogue directory:
a symlink pointing elsewhere is refused, not followed; so is anything that is not a
regular file (a FIFO would block the reader, a device never end). Files are read
at most ``max_bytes`` (+1, to tell that a file grew past the limit after its size
was checked).

Loaded models are kept in a bounded LRU keyed by (sha256 of the file bytes,
format, scale, face budget): the same mesh sent by two clients, or for two rigs,
is parsed and simplified once. Thread-safe.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from vipose.protocol.keys import is_valid_id
from vipose.service.vision.builtin_objects import BUILTIN_OBJECTS, builtin_glb
from vipose.service.vision.meshes import MeshError, ObjectModel, load_mesh

__all__ = ["CATALOGUE_SUFFIXES", "CatalogueError", "LoadedMesh", "MeshCatalogue"]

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
    """

    model: ObjectModel
    sha256: str
    file_type: str
    scale: float
    catalogue: str | None
    data: bytes


class MeshCatalogue:
    """Mesh lookup and loading with a bounded cache (see the module docstring).

    Args:
        directory: catalogue directory, or None for built-ins only.
        face_budget: faces of each render mesh.
        max_bytes: largest mesh file accepted, bytes.
        max_faces: most faces of a mesh accepted.
        cache_size: loaded meshes kept (LRU).
    """

    def __init__(self, directory: str | Path | None, *, face_budget: int = 4000,
                 max_bytes: int = 32 * 1024 * 1024, max_faces: int = 500_000,
                 cache_size: int = 32) -> None:
        self.directory = Path(directory).expanduser().resolve() if directory else None
        if self.directory is not None and not self.directory.is_dir():
            log.warning("catalogue_dir %s is not a directory: only the built-in objects "
                        "can be named in init requests until it exists", self.directory)
        self.face_budget = int(face_budget)
        self.max_bytes = int(max_bytes)
        self.max_faces = int(max_faces)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[tuple, ObjectModel] = OrderedDict()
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

    def lookup(self, name: str, scale: float = 1.0) -> LoadedMesh:
        """The mesh named ``name`` (catalogue directory first, then built-ins).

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
            return self.load_bytes(data, suffix, scale, name=name, catalogue=name)
        if name in BUILTIN_OBJECTS:
            return self.load_bytes(builtin_glb(name), "glb", scale, name=name, catalogue=name)
        where = f" or in {self.directory}" if self.directory is not None else ""
        raise CatalogueError(
            f"no mesh named {name!r} in the catalogue{where}; known: {', '.join(self.names())}. "
            "Send the mesh bytes instead, or add <name>.glb to catalogue_dir")

    # ------------------------------------------------------------------ loading

    def load_bytes(self, data: bytes, file_type: str, scale: float = 1.0, *,
                   name: str | None = None, catalogue: str | None = None) -> LoadedMesh:
        """Load (or fetch from the cache) a mesh file's bytes.

        Raises :class:`CatalogueError` for oversized data and
        :class:`~vipose.service.vision.meshes.MeshError` for a mesh that does not load.
        """
        if len(data) > self.max_bytes:
            raise CatalogueError(
                f"mesh is {len(data)} bytes, above limits.max_mesh_bytes={self.max_bytes}; "
                "send a simplified mesh (the service renders at most "
                f"{self.face_budget} faces anyway) or raise the limit")
        sha = hashlib.sha256(data).hexdigest()
        key = (sha, file_type, float(scale), self.face_budget)
        with self._lock:
            model = self._cache.get(key)
            if model is not None:
                self._cache.move_to_end(key)
                self.hits += 1
        if model is None:
            # Parsing and simplifying take milliseconds to seconds: not under the lock
            # (a rare concurrent load of the same mesh just loads it twice).
            model = load_mesh(data, file_type=file_type, name=name, scale=float(scale),
                              face_budget=self.face_budget, max_faces=self.max_faces)
            with self._lock:
                self.loads += 1
                self._cache[key] = model
                self._cache.move_to_end(key)
                while len(self._cache) > self.cache_size:
                    self._cache.popitem(last=False)
        return LoadedMesh(model, sha, file_type, float(scale), catalogue, data)

    @property
    def cached(self) -> int:
        """Meshes currently held in the cache."""
        with self._lock:
            return len(self._cache)


__all__ += ["MeshError"]
