"""Budgets checked before work, and physical plausibility: small pure functions.

Everything here looks at sizes and numbers a message or a file *claims* (a
frame's width x height, a JPEG's header, a mesh's face count, an IMU reading)
and says whether the service may spend memory and time on it, before it
decodes, parses or tracks anything. The service's callbacks, workers and query
handlers call them and turn a "no" into a counted drop or an error reply.
"""

from __future__ import annotations

import base64
import json
import re
import struct
from dataclasses import dataclass

import numpy as np

from vipose.protocol.image_header import encoded_size, sniff_encoding

__all__ = [
    "LeadGuard",
    "MeshCounts",
    "frame_problem",
    "implausible_imu_rows",
    "max_encoded_bytes",
    "mesh_counts",
    "mesh_problem",
    "pixels_problem",
    "pose_problem",
    "sensor_clock_ns",
]

#: Bytes an encoded frame may carry beyond its raw pixel size: headers, EXIF, ICC.
ENCODED_SLACK_BYTES = 1 << 20


def max_encoded_bytes(width: int, height: int) -> int:
    """Most bytes a JPEG / PNG frame of ``width`` x ``height`` may take: its raw RGB
    size plus :data:`ENCODED_SLACK_BYTES` (a compressed camera image is smaller
    than its raw pixels; a "JPEG" far larger is padding, not an image)."""
    return 3 * int(width) * int(height) + ENCODED_SLACK_BYTES


def pixels_problem(width: int, height: int, max_pixels: int, what: str) -> str | None:
    """Why ``width`` x ``height`` is over the pixel budget, or None when it fits."""
    n = int(width) * int(height)
    if n > max_pixels:
        return (f"{what} is {width}x{height} = {n} pixels, above "
                f"limits.max_frame_pixels={max_pixels}")
    return None


def frame_problem(encoding: str, width: int, height: int, data: bytes,
                  max_pixels: int) -> tuple[str, str] | None:
    """Why a frame must not be decoded, as (drop reason, message); None: it may be.

    ``too_large``: over the pixel budget, or more bytes than
    :func:`max_encoded_bytes`; ``decode``: a JPEG / PNG header (read with a
    bounded scan) that is not one or does not say ``width`` x ``height``.
    """
    over = pixels_problem(width, height, max_pixels, "the frame")
    if over is not None:
        return "too_large", over
    if encoding not in ("jpeg", "png"):
        return None  # raw frames: the decoder checks len(data) == 3 * w * h
    limit = max_encoded_bytes(width, height)
    if len(data) > limit:
        return "too_large", (f"{len(data)} bytes of {encoding} for a {width}x{height} "
                             f"frame, above {limit} (its raw size + {ENCODED_SLACK_BYTES})")
    try:
        claimed = encoded_size(data, encoding)
    except ValueError as e:
        return "decode", str(e)
    if claimed != (width, height):
        return "decode", (f"{encoding} header says {claimed[0]}x{claimed[1]}, the message "
                          f"{width}x{height}")
    return None


def sensor_clock_ns(refs: list[tuple[int | None, float | None]], now: float) -> int | None:
    """The rig's sensor clock now, ns: each reference ``(sensor stamp ns, monotonic
    s when it arrived)`` carried forward by the wall time since, the latest of them;
    None without any reference. (A sensor clock runs at wall-clock rate.)"""
    best: int | None = None
    for stamp, at in refs:
        if stamp is None or at is None:
            continue
        t = int(stamp) + int(round(max(0.0, now - at) * 1e9))
        best = t if best is None else max(best, t)
    return best


class LeadGuard:
    """Frames stamped off the rig's clock (:func:`sensor_clock_ns`): more than
    ``lead_s`` ahead of it, or more than ``behind_s`` behind it.

    Such a frame is dropped, so one forged or broken frame cannot move the rig's
    clock (and turn the camera's real frames into out-of-order drops, or take a
    restart of the sensor clock for granted). A sensor clock that really stepped
    (forward, or back to zero after a restart) shows as off-clock frames that
    agree with each other (each no further ahead of the one before than the wall
    time between them allows) with no frame on the old clock between them:
    ``confirm`` of them spanning ``confirm_s`` of wall time are taken as the new
    clock (the last one is accepted). A live camera on the old clock breaks the
    chain with every frame, so a forger cannot confirm one while the camera runs.
    """

    def __init__(self, lead_s: float, confirm: int = 3, confirm_s: float = 1.0,
                 behind_s: float | None = None) -> None:
        self.lead_ns = int(round(lead_s * 1e9))
        self.behind_ns = None if behind_s is None else int(round(behind_s * 1e9))
        self.confirm = int(confirm)
        self.confirm_s = float(confirm_s)
        # (last stamp, its time, frames in the chain, the chain's first time)
        self._candidate: tuple[int, float, int, float] | None = None

    def check(self, stamp: int, clock_ns: int | None, now: float,
              latest_ns: int | None = None) -> str:
        """``ok`` (on the clock), ``ahead`` / ``behind`` (drop it) or ``jump`` (the
        clock stepped: accept it) for a frame stamped ``stamp`` when the rig's clock
        reads ``clock_ns`` (None: no reference yet) at monotonic time ``now``, s.

        ``latest_ns``: the newest stamp actually received, which ``behind`` is
        measured from (default ``clock_ns``): a source that paused (a replay held
        up) resumes behind the carried-forward clock but not behind its own data.
        """
        ahead = clock_ns is not None and stamp - clock_ns > self.lead_ns
        back_ref = clock_ns if latest_ns is None else latest_ns
        behind = (back_ref is not None and self.behind_ns is not None
                  and back_ref - stamp > self.behind_ns)
        if not (ahead or behind):
            self._candidate = None
            return "ok"
        n, first = 1, now
        if self._candidate is not None:
            last, at, count, since = self._candidate
            if 0 < stamp - last <= (now - at) * 1e9 + self.lead_ns:
                n, first = count + 1, since
        if n >= self.confirm and now - first >= self.confirm_s:
            self._candidate = None
            return "jump"
        self._candidate = (stamp, now, n, first)
        return "ahead" if ahead else "behind"


def implausible_imu_rows(accel: np.ndarray, gyro: np.ndarray, max_accel: float,
                         max_gyro: float) -> np.ndarray:
    """(N,) bool: samples with an axis beyond the plausible range (|a| > max_accel
    m/s^2 or |w| > max_gyro rad/s on any axis). Non-finite rows are not flagged
    here: the IMU buffer counts those itself."""
    a = np.abs(np.asarray(accel, np.float64).reshape(-1, 3))
    g = np.abs(np.asarray(gyro, np.float64).reshape(-1, 3))
    with np.errstate(invalid="ignore"):
        return ((a > max_accel) | (g > max_gyro)).any(axis=1)


def pose_problem(T_co: np.ndarray, max_distance_m: float) -> str | None:
    """Why an object pose is not physically plausible (None: it is): non-finite, or
    the object further than ``max_distance_m`` metres from the camera."""
    T = np.asarray(T_co, np.float64)
    if not np.all(np.isfinite(T)):
        return "the pose is not finite"
    d = float(np.linalg.norm(T[:3, 3]))
    if d > max_distance_m:
        return f"the object is {d:.4g} m from the camera, beyond limits.max_distance_m=" \
               f"{max_distance_m:g}"
    return None


# --------------------------------------------------------------------------- meshes


@dataclass(frozen=True)
class MeshCounts:
    """What a mesh file claims before it is parsed (upper estimates where the format
    states them, line counts otherwise).

    Attributes:
        vertices, faces: counts (faces as stated: a polygon counts once).
        texture_pixels: the largest embedded texture's width x height (0: none seen).
    """

    vertices: int
    faces: int
    texture_pixels: int = 0


_PLY_ELEMENT = re.compile(rb"^element\s+(\w+)\s+(\d+)", re.M)
_PLY_HEADER_BYTES = 65536
_GLB_MAGIC = b"glTF"


def _obj_counts(data: bytes) -> MeshCounts:
    """Lines starting ``v`` / ``f`` + a blank (numpy: its comparisons leave the GIL
    to the rig workers while a 30 MB file is counted)."""
    a = np.frombuffer(b"\n" + data + b"\n\n", np.uint8)
    starts = np.flatnonzero(a[:-2] == 10) + 1
    first, second = a[starts], a[starts + 1]
    blank = (second == 32) | (second == 9)
    return MeshCounts(vertices=int(np.count_nonzero((first == ord("v")) & blank)),
                      faces=int(np.count_nonzero((first == ord("f")) & blank)))


def _ply_counts(data: bytes) -> MeshCounts:
    head = data[:_PLY_HEADER_BYTES]
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise ValueError(f"not a PLY (no 'ply' ... 'end_header' in its first "
                         f"{_PLY_HEADER_BYTES} bytes)")
    counts = {name: int(n) for name, n in _PLY_ELEMENT.findall(head[:end])}
    return MeshCounts(vertices=counts.get(b"vertex", 0), faces=counts.get(b"face", 0))


def _stl_counts(data: bytes) -> MeshCounts:
    if len(data) >= 84:
        n = struct.unpack_from("<I", data, 80)[0]
        if len(data) == 84 + 50 * n:  # binary
            return MeshCounts(vertices=3 * n, faces=n)
    n = data.count(b"endfacet")  # ASCII
    return MeshCounts(vertices=3 * n, faces=n)


def _gltf_image_pixels(doc: dict, blob: bytes) -> int:
    """Largest width x height among a glTF's images, from their headers."""
    largest = 0
    views = doc.get("bufferViews") or []
    for image in doc.get("images") or []:
        data = b""
        if isinstance(image.get("bufferView"), int) and 0 <= image["bufferView"] < len(views):
            view = views[image["bufferView"]]
            start = int(view.get("byteOffset", 0))
            data = blob[start:start + int(view.get("byteLength", 0))]
        elif str(image.get("uri", "")).startswith("data:"):
            b64 = str(image["uri"]).partition(",")[2]
            # the header is at the start: 1 MiB of base64 (a multiple of 4) is plenty
            data = base64.b64decode(b64[:1 << 20], validate=False)
        if not data:
            continue
        enc = sniff_encoding(data)
        if enc is None:
            continue  # another codec: the image loader's own pixel limit applies
        w, h = encoded_size(data, enc)
        largest = max(largest, w * h)
    return largest


def _gltf_counts(doc: dict, blob: bytes) -> MeshCounts:
    accessors = doc.get("accessors") or []

    def count(i: object) -> int:
        if isinstance(i, int) and 0 <= i < len(accessors):
            return int(accessors[i].get("count", 0))
        return 0

    vertices = faces = 0
    for mesh in doc.get("meshes") or []:
        for prim in mesh.get("primitives") or []:
            n = count((prim.get("attributes") or {}).get("POSITION"))
            vertices += n
            faces += (count(prim["indices"]) if "indices" in prim else n) // 3
    return MeshCounts(vertices=vertices, faces=faces,
                      texture_pixels=_gltf_image_pixels(doc, blob))


def _glb_counts(data: bytes) -> MeshCounts:
    if len(data) < 20 or data[:4] != _GLB_MAGIC:
        raise ValueError("not a GLB (no glTF magic)")
    length, kind = struct.unpack_from("<I4s", data, 12)
    if kind != b"JSON" or 20 + length > len(data):
        raise ValueError("not a GLB (no JSON chunk first)")
    doc = json.loads(data[20:20 + length])
    blob = b""
    at = 20 + length + (-length % 4)
    if at + 8 <= len(data):
        blen, bkind = struct.unpack_from("<I4s", data, at)
        if bkind == b"BIN\x00":
            blob = data[at + 8:at + 8 + blen]
    return _gltf_counts(doc, blob)


def mesh_counts(data: bytes, file_type: str) -> MeshCounts:
    """What a mesh file of ``file_type`` (obj, ply, stl, glb, gltf) claims, read
    without parsing it (line counts, header counts, glTF accessors and image
    headers). Raises ValueError when the file's header is not of that type."""
    try:
        if file_type == "obj":
            return _obj_counts(data)
        if file_type == "ply":
            return _ply_counts(data)
        if file_type == "stl":
            return _stl_counts(data)
        if file_type == "glb":
            return _glb_counts(data)
        if file_type == "gltf":
            return _gltf_counts(json.loads(data), b"")
    except (ValueError, KeyError, TypeError, AttributeError, struct.error) as e:
        raise ValueError(f"{file_type} header unreadable: {e}") from None
    return MeshCounts(vertices=0, faces=0)


def mesh_problem(counts: MeshCounts, *, max_faces: int, max_vertices: int,
                 max_texture_pixels: int) -> str | None:
    """Why a mesh with ``counts`` must not be parsed, or None when it fits."""
    if counts.faces > max_faces:
        return f"it states {counts.faces} faces, above limits.max_mesh_faces={max_faces}"
    if counts.vertices > max_vertices:
        return (f"it states {counts.vertices} vertices, above "
                f"limits.max_mesh_vertices={max_vertices}")
    if counts.texture_pixels > max_texture_pixels:
        return (f"its texture has {counts.texture_pixels} pixels, above "
                f"limits.max_texture_pixels={max_texture_pixels}")
    return None
