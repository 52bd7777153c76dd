"""Atomic persistence of the service's state in its state directory.

Layout::

    <state_dir>/lock              held (flock) while a service uses the directory
    <state_dir>/objects.json      registered objects and their last poses
    <state_dir>/meshes/<sha256>.<type>   inline meshes, content-addressed
    <state_dir>/onnx/<key>.onnx   the network's ONNX exports (service/vision/runtime.py)

Every file is written to a temporary name in the same directory, flushed,
fsync'ed and moved over the old one with ``os.replace`` (then the directory is
fsync'ed): a crash at any moment leaves either the old or the new file, never a
torn one. Mesh files are named by the sha256 of their bytes, written once and
checked when read back.

``objects.json``: ``{"version": 1, "saved_ns": <time.time_ns()>, "objects": [...]}``,
one record per object (see :class:`ObjectRecord`). A file that does not parse is
moved aside to ``objects.json.corrupt-<ns>`` (logged) and the service starts empty.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import threading
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vipose.protocol.keys import is_valid_id

__all__ = ["STATE_VERSION", "ObjectRecord", "QuotaError", "StateError", "StateStore",
           "atomic_write"]

log = logging.getLogger(__name__)

STATE_VERSION = 1
_SHA_RE = re.compile(r"[0-9a-f]{64}")
_FILE_TYPES = ("glb", "gltf", "ply", "obj", "stl", "zip")


class StateError(RuntimeError):
    """The state directory cannot be used (locked by another service, not writable)."""


class QuotaError(ValueError):
    """A mesh file would take the state directory past its byte quota."""


@dataclass
class ObjectRecord:
    """One registered object as persisted.

    Attributes:
        rig, object: ids.
        mesh: ``{"sha256", "file_type", "scale"}`` for an inline mesh (file under
            ``meshes/``) or ``{"catalogue", "scale"}`` for a catalogue name; plus
            ``"colour"`` ([r, g, b] sRGB in [0, 1]) when the init gave one.
        model: the init request's model id, or None for the default network.
        T_co: last pose, 4x4 nested lists, object -> camera, metres.
        stamp_ns: sensor time of that pose, integer ns.
        status: tracking, lost or uninitialised (the state before the restart).
        confidence: 0..1.
        frame_id: camera frame of the pose.
    """

    rig: str
    object: str
    mesh: dict[str, Any]
    model: str | None
    T_co: list[list[float]]
    stamp_ns: int
    status: str
    confidence: float = 0.0
    frame_id: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: Any) -> ObjectRecord:
        """Validate one record read back; raises ValueError naming the problem."""
        if not isinstance(d, dict):
            raise ValueError(f"expected an object, got {type(d).__name__}")
        rec = cls(**{k: d[k] for k in ("rig", "object", "mesh", "model", "T_co", "stamp_ns",
                                       "status")},
                  confidence=float(d.get("confidence", 0.0)), frame_id=str(d.get("frame_id", "")))
        if not (is_valid_id(rec.rig) and is_valid_id(rec.object)):
            raise ValueError(f"bad ids {rec.rig!r}/{rec.object!r}")
        if rec.model is not None and not is_valid_id(rec.model):
            raise ValueError(f"bad model id {rec.model!r}")
        if rec.status not in ("tracking", "lost", "uninitialised"):
            raise ValueError(f"bad status {rec.status!r}")
        # Types checked here so that a damaged record is skipped with a message
        # instead of failing the start where it is used (float("x"), int("x")).
        if isinstance(rec.stamp_ns, bool) or not isinstance(rec.stamp_ns, int):
            raise ValueError(f"stamp_ns: expected an integer, got {rec.stamp_ns!r}")
        T = rec.T_co
        if not (isinstance(T, list) and len(T) == 4 and all(
                isinstance(row, list) and len(row) == 4 and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in row)
                for row in T)):
            raise ValueError("T_co: expected a 4x4 list of numbers")
        m = rec.mesh
        if not isinstance(m, dict):
            raise ValueError("mesh: expected an object")
        if "sha256" in m:
            if not (_SHA_RE.fullmatch(str(m["sha256"])) and m.get("file_type") in _FILE_TYPES):
                raise ValueError(f"mesh: bad sha256/file_type {m}")
        elif not is_valid_id(m.get("catalogue")):
            raise ValueError(f"mesh: expected sha256 or catalogue, got {m}")
        scale = m.get("scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise ValueError(f"mesh: scale: expected a number, got {scale!r}")
        colour = m.get("colour")
        if colour is not None and not (
                isinstance(colour, list) and len(colour) == 3 and all(
                    isinstance(c, (int, float)) and not isinstance(c, bool) and 0 <= c <= 1
                    for c in colour)):
            raise ValueError(f"mesh: colour: expected [r, g, b] in [0, 1], got {colour!r}")
        return rec


def _fsync_dir(path: Path) -> None:
    # Makes the rename itself durable; not every filesystem allows opening a dir.
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temp file + fsync + os.replace + dir fsync."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    _fsync_dir(path.parent)


class StateStore:
    """The state directory of one service (see the module docstring). Thread-safe.

    :meth:`open` takes an exclusive lock on the directory; a second service
    pointed at the same directory fails with :class:`StateError`.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory).expanduser()
        self.meshes_dir = self.directory / "meshes"
        self.objects_file = self.directory / "objects.json"
        self._lock = threading.Lock()
        self._lock_fd: int | None = None
        self.writes = 0

    def open(self) -> None:
        """Create the directory if needed and lock it. Raises :class:`StateError`."""
        try:
            self.meshes_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.directory / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise StateError(f"state directory {self.directory} is not usable: {e}; set "
                             "state_dir (or --state-dir) to a writable directory") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise StateError(
                f"state directory {self.directory} is in use by another vipose-service "
                f"({other or 'pid unknown'}); give each instance its own state_dir "
                "(or its own instance id)") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        # Temporaries of a writer killed between write and rename (SIGKILL, power
        # loss): never read, so only litter; we hold the lock, nobody writes them now.
        for d in (self.directory, self.meshes_dir):
            for p in d.glob(".*.tmp-*"):
                with contextlib.suppress(OSError):
                    p.unlink()
                    log.info("removed %s (left by a writer that did not finish)", p)

    def close(self) -> None:
        """Release the directory lock. Idempotent."""
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    # ------------------------------------------------------------------ meshes

    def mesh_path(self, sha256: str, file_type: str) -> Path:
        """Where an inline mesh with this digest lives."""
        if not _SHA_RE.fullmatch(sha256) or file_type not in _FILE_TYPES:
            raise ValueError(f"bad mesh reference {sha256!r}.{file_type!r}")
        return self.meshes_dir / f"{sha256}.{file_type}"

    def save_mesh(self, sha256: str, file_type: str, data: bytes,
                  quota: int | None = None) -> None:
        """Store mesh bytes under their digest (no-op when already there).

        ``quota``: most bytes the mesh files may take together; a new file that
        would pass it raises :class:`QuotaError` (nothing written).
        """
        path = self.mesh_path(sha256, file_type)
        if hashlib.sha256(data).hexdigest() != sha256:
            raise ValueError("mesh bytes do not match their sha256")
        with self._lock:
            if path.exists():
                return
            if quota is not None:
                used = self._mesh_bytes()
                if used + len(data) > quota:
                    raise QuotaError(f"the state directory's meshes take {used} bytes; "
                                     f"{len(data)} more would pass limits.max_state_bytes="
                                     f"{quota}")
            atomic_write(path, data)
            self.writes += 1

    def _mesh_bytes(self) -> int:
        total = 0
        for p in self.meshes_dir.glob("*.*"):
            with contextlib.suppress(OSError):
                total += p.stat().st_size
        return total

    def mesh_bytes(self) -> int:
        """Bytes the mesh files take together."""
        with self._lock:
            return self._mesh_bytes()

    def read_mesh(self, sha256: str, file_type: str) -> bytes:
        """Mesh bytes by digest; raises ValueError when missing or not matching."""
        path = self.mesh_path(sha256, file_type)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ValueError(f"mesh file {path} unreadable: {e}") from None
        if hashlib.sha256(data).hexdigest() != sha256:
            raise ValueError(f"mesh file {path} does not match its name (corrupt)")
        return data

    def prune_meshes(self, keep: Iterable[tuple[str, str]]) -> int:
        """Delete mesh files no record refers to; returns how many were removed."""
        wanted = {f"{sha}.{ft}" for sha, ft in keep}
        removed = 0
        with self._lock:
            for p in self.meshes_dir.glob("*.*"):
                if p.name not in wanted and not p.name.startswith("."):
                    with contextlib.suppress(OSError):
                        p.unlink()
                        removed += 1
        return removed

    # ------------------------------------------------------------------ objects

    def save_objects(self, records: Iterable[ObjectRecord]) -> None:
        """Replace ``objects.json`` with ``records`` atomically."""
        doc = {"version": STATE_VERSION, "saved_ns": time.time_ns(),
               "objects": [asdict(r) for r in records]}
        data = json.dumps(doc, indent=1).encode()
        with self._lock:
            atomic_write(self.objects_file, data)
            self.writes += 1

    def load_objects(self) -> list[ObjectRecord]:
        """The records of ``objects.json`` ([] when absent). Bad records are skipped
        and logged; an unparsable file is moved aside and logged."""
        try:
            data = self.objects_file.read_bytes()
        except FileNotFoundError:
            return []
        except OSError as e:
            log.error("cannot read %s (%s): starting with no registered objects",
                      self.objects_file, e)
            return []
        try:
            # Decoded here, not by read_text: bytes that are not UTF-8 (a garbled
            # file) are a corrupt state file like any other (UnicodeDecodeError is a
            # ValueError), not a crash of the start.
            doc = json.loads(data.decode("utf-8"))
            if not isinstance(doc, dict) or doc.get("version") != STATE_VERSION:
                raise ValueError(f"expected version {STATE_VERSION}")
            items = doc["objects"]
            if not isinstance(items, list):
                raise ValueError("objects: expected a list")
        except (ValueError, KeyError) as e:
            aside = self.objects_file.with_name(f"objects.json.corrupt-{time.time_ns()}")
            with contextlib.suppress(OSError):
                os.replace(self.objects_file, aside)
            log.error("%s is not a valid state file (%s); moved it to %s and starting with no "
                      "registered objects (re-send the init requests)", self.objects_file, e,
                      aside)
            return []
        out = []
        for i, item in enumerate(items):
            try:
                out.append(ObjectRecord.from_json(item))
            except (ValueError, KeyError, TypeError) as e:
                log.error("%s: record %d skipped (%s)", self.objects_file, i, e)
        return out
