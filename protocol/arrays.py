"""numpy arrays on the wire: ``{"dtype": "<f8", "shape": [N, 3], "data": <bin>}``.

``dtype`` is numpy's explicit little-endian type string (``|u1`` for bytes),
``shape`` the C-order shape, ``data`` the raw C-order bytes as a msgpack bin.
Any language decodes it without numpy (e.g. ``new Float64Array(buf)`` in JS).
Decoding is zero-copy: ``np.frombuffer`` over the received bytes, which also
makes the array read-only.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import ProtocolError
from .limits import DEFAULT_LIMITS, Limits

__all__ = ["ALLOWED_DTYPES", "decode_array", "encode_array"]

ALLOWED_DTYPES = frozenset({"<f8", "<f4", "<i8", "<i4", "<u2", "|u1"})
"""Wire dtypes accepted at all (explicit little-endian; no objects, no strings)."""

_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """The wire map of ``a``; its dtype must already be one of :data:`ALLOWED_DTYPES`.

    Callers convert first (``Array`` fields do): converting here would hide a
    dtype mix-up that the receiver then rejects.
    """
    a = np.asarray(a)
    if a.dtype.str not in ALLOWED_DTYPES:
        raise ProtocolError(f"dtype {a.dtype.str!r} is not one of {sorted(ALLOWED_DTYPES)}")
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes(order="C")}


def _shape_of(obj: object, path: str, limits: Limits) -> tuple[int, ...]:
    if not isinstance(obj, list):
        raise ProtocolError(f"expected a list of ints, got {type(obj).__name__}", path)
    if len(obj) > 8:
        raise ProtocolError(f"expected at most 8 dimensions, got {len(obj)}", path)
    shape = []
    for d in obj:
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            raise ProtocolError(f"expected non-negative int dimensions, got {obj!r}", path)
        if d > limits.max_array_elements:
            raise ProtocolError(
                f"dimension {d} exceeds max_array_elements={limits.max_array_elements}", path
            )
        shape.append(d)
    return tuple(shape)


def decode_array(
    obj: object,
    *,
    path: str = "array",
    limits: Limits = DEFAULT_LIMITS,
    dtype: str | None = None,
) -> np.ndarray:
    """Read-only array from its wire map; raises :class:`ProtocolError` if malformed.

    Checks the map's keys, the dtype (whitelisted, and equal to ``dtype`` if
    given), the shape (ints >= 0, element count within ``limits``) and that the
    byte length is exactly ``prod(shape) * itemsize``. Values (finiteness, ranges)
    are the caller's to check.
    """
    if not isinstance(obj, dict):
        raise ProtocolError(
            f"expected an array map {{dtype, shape, data}}, got {type(obj).__name__}", path
        )
    keys = set(obj)
    if keys != _ARRAY_KEYS:
        missing, extra = sorted(_ARRAY_KEYS - keys), sorted(map(str, keys - _ARRAY_KEYS))
        raise ProtocolError(f"array map keys: missing {missing}, unexpected {extra}", path)
    wire_dtype = obj["dtype"]
    if not isinstance(wire_dtype, str) or wire_dtype not in ALLOWED_DTYPES:
        raise ProtocolError(
            f"expected dtype in {sorted(ALLOWED_DTYPES)}, got {wire_dtype!r}", f"{path}.dtype"
        )
    if dtype is not None and wire_dtype != dtype:
        raise ProtocolError(f"expected dtype {dtype!r}, got {wire_dtype!r}", f"{path}.dtype")
    shape = _shape_of(obj["shape"], f"{path}.shape", limits)
    count = math.prod(shape)
    if count > limits.max_array_elements:
        raise ProtocolError(
            f"{count} elements exceed max_array_elements={limits.max_array_elements}",
            f"{path}.shape",
        )
    data = obj["data"]
    if not isinstance(data, bytes):
        raise ProtocolError(f"expected bin, got {type(data).__name__}", f"{path}.data")
    dt = np.dtype(wire_dtype)
    if len(data) != count * dt.itemsize:
        raise ProtocolError(
            f"expected {count * dt.itemsize} bytes for shape {list(shape)} of {wire_dtype}, "
            f"got {len(data)}",
            f"{path}.data",
        )
    return np.frombuffer(data, dtype=dt).reshape(shape)
