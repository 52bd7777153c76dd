"""Typed field specs: one declaration per message field drives construction-time
validation, wire decoding, wire encoding and the JSON Schema, so the four cannot
drift apart.

A message is a frozen dataclass deriving from :class:`Record` whose fields are
declared with :func:`wire`, e.g. ``stamp_ns: int = wire(STAMP)``. Constructing
it validates and normalises every field (lists become read-only float64 arrays,
numpy scalars become Python scalars) and then runs the class's cross-field
``_validate``. Decoding first checks the *wire* form of each field (types, the
array map, size limits) and then constructs, so both paths share one set of rules.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from .arrays import decode_array, encode_array
from .errors import ProtocolError
from .keys import ID_PATTERN, validate_id
from .limits import Limits

__all__ = [
    "BYTES_SCHEMA",
    "Array",
    "Bool",
    "Bytes",
    "Dict",
    "Float",
    "Int",
    "Optional",
    "Record",
    "Records",
    "Scalar",
    "Spec",
    "Str",
    "UNKNOWN_FIELDS",
    "UnknownFields",
    "field_default",
    "field_docs",
    "record_from_wire",
    "record_schema",
    "record_to_wire",
    "wire",
]

INT64_MAX = 2**63 - 1

BYTES_SCHEMA: dict[str, Any] = {
    "type": "string",
    "contentEncoding": "base64",
    "description": "msgpack bin on the wire; base64 text in JSON views",
}


def _tname(value: object) -> str:
    return type(value).__name__


class Spec:
    """How one field is validated, read from and written to the wire, and described."""

    def check(self, value: Any, path: str) -> Any:
        """Validate ``value`` (construction time) and return its normalised form."""
        raise NotImplementedError

    def from_wire(self, obj: Any, path: str, limits: Limits) -> Any:
        """Check the wire form ``obj`` (types, sizes) and return a value for ``check``."""
        return obj

    def to_wire(self, value: Any) -> Any:
        """The msgpack-ready form of a checked ``value``."""
        return value

    def schema(self) -> dict[str, Any]:
        """JSON Schema (draft 2020-12) of the wire form."""
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class Int(Spec):
    """An int in ``[min, max]`` (bools are refused: they are ints in Python)."""

    min: int = 0
    max: int = INT64_MAX

    def check(self, value: Any, path: str) -> int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise ProtocolError(f"expected int, got {_tname(value)}", path)
        value = int(value)
        if not self.min <= value <= self.max:
            raise ProtocolError(f"expected int in [{self.min}, {self.max}], got {value}", path)
        return value

    def schema(self) -> dict[str, Any]:
        return {"type": "integer", "minimum": self.min, "maximum": self.max}


@dataclasses.dataclass(frozen=True)
class Float(Spec):
    """A finite float in ``[min, max]``; ints are accepted and converted."""

    min: float = -math.inf
    max: float = math.inf

    def check(self, value: Any, path: str) -> float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating)
        ):
            raise ProtocolError(f"expected float, got {_tname(value)}", path)
        value = float(value)
        if not math.isfinite(value):
            raise ProtocolError(f"expected a finite float, got {value}", path)
        if not self.min <= value <= self.max:
            raise ProtocolError(f"expected float in [{self.min}, {self.max}], got {value}", path)
        return value

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "number"}
        if math.isfinite(self.min):
            out["minimum"] = self.min
        if math.isfinite(self.max):
            out["maximum"] = self.max
        return out


@dataclasses.dataclass(frozen=True)
class Bool(Spec):
    """A bool."""

    def check(self, value: Any, path: str) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ProtocolError(f"expected bool, got {_tname(value)}", path)
        return bool(value)

    def schema(self) -> dict[str, Any]:
        return {"type": "boolean"}


@dataclasses.dataclass(frozen=True)
class Str(Spec):
    """A str; optionally one of ``choices``, or a key-safe id (``id=True``)."""

    choices: tuple[str, ...] | None = None
    id: bool = False
    nonempty: bool = False

    def check(self, value: Any, path: str) -> str:
        if self.id:
            return validate_id(value, path)
        if not isinstance(value, str):
            raise ProtocolError(f"expected str, got {_tname(value)}", path)
        if self.choices is not None and value not in self.choices:
            raise ProtocolError(f"expected one of {list(self.choices)}, got {value!r}", path)
        if self.nonempty and not value:
            raise ProtocolError("expected a non-empty str", path)
        return value

    def schema(self) -> dict[str, Any]:
        if self.id:
            return {"type": "string", "pattern": f"^{ID_PATTERN}$"}
        if self.choices is not None:
            return {"type": "string", "enum": list(self.choices)}
        return {"type": "string", "minLength": 1} if self.nonempty else {"type": "string"}


@dataclasses.dataclass(frozen=True)
class Bytes(Spec):
    """Opaque bytes (a msgpack bin): encoded images, mesh files."""

    nonempty: bool = True

    def check(self, value: Any, path: str) -> bytes:
        if isinstance(value, (bytearray, memoryview)):
            value = bytes(value)
        if not isinstance(value, bytes):
            raise ProtocolError(f"expected bytes, got {_tname(value)}", path)
        if self.nonempty and not value:
            raise ProtocolError("expected non-empty bytes", path)
        return value

    def from_wire(self, obj: Any, path: str, limits: Limits) -> Any:
        # A msgpack str here would be text, not the binary the sender meant.
        if not isinstance(obj, bytes):
            raise ProtocolError(f"expected bin, got {_tname(obj)}", path)
        return obj

    def schema(self) -> dict[str, Any]:
        return dict(BYTES_SCHEMA)


@dataclasses.dataclass(frozen=True)
class Array(Spec):
    """A numeric array of one wire ``dtype`` and ``shape``.

    ``shape`` holds ints (fixed sizes) and names (free sizes, e.g. ``"N"``; equal
    names across fields are checked by the message). Float arrays must be finite.
    Values are stored read-only and C-contiguous in exactly ``dtype``.
    """

    dtype: str
    shape: tuple[int | str, ...]

    def _shape_text(self) -> str:
        return "(" + ", ".join(map(str, self.shape)) + ("," if len(self.shape) == 1 else "") + ")"

    def check(self, value: Any, path: str) -> np.ndarray:
        target = np.dtype(self.dtype)
        if isinstance(value, np.ndarray):
            a = value
        else:
            if value is None or isinstance(value, (str, bytes, Mapping)):
                raise ProtocolError(f"expected an array of {self.dtype}, got {_tname(value)}", path)
            try:
                a = np.asarray(value)
            except (ValueError, TypeError) as exc:
                raise ProtocolError(f"expected a numeric array, got {exc}", path) from None
        # Safe casts only (int -> float, f4 -> f8): a float -> int cast would truncate.
        # An empty list comes out of np.asarray as float64; it has nothing to truncate.
        castable = a.size == 0 or np.can_cast(a.dtype, target, casting="safe")
        if a.dtype.kind not in "iuf" or not castable:
            raise ProtocolError(f"expected dtype {self.dtype}, got {a.dtype.str}", path)
        ok = a.ndim == len(self.shape) and all(
            isinstance(want, str) or got == want
            for got, want in zip(a.shape, self.shape, strict=True)
        )
        if not ok:
            raise ProtocolError(f"expected shape {self._shape_text()}, got {a.shape}", path)
        if target.kind == "f" and not np.isfinite(a).all():
            raise ProtocolError("expected finite values, got NaN or inf", path)
        if a.dtype == target and a.flags.c_contiguous and not a.flags.writeable:
            return a  # decoded arrays: zero-copy views of the payload, already read-only
        a = np.array(a, dtype=target, order="C")  # a private copy, so frozen means frozen
        a.setflags(write=False)
        return a

    def from_wire(self, obj: Any, path: str, limits: Limits) -> np.ndarray:
        return decode_array(obj, path=path, limits=limits, dtype=self.dtype)

    def to_wire(self, value: np.ndarray) -> dict[str, Any]:
        return encode_array(value)

    def schema(self) -> dict[str, Any]:
        dims = [
            {"type": "integer", "minimum": 0} if isinstance(d, str) else {"const": d}
            for d in self.shape
        ]
        return {
            "type": "object",
            "description": (
                f"numpy array, dtype {self.dtype}, shape {self._shape_text()}, "
                "C-order raw bytes in data"
            ),
            "properties": {
                "dtype": {"const": self.dtype},
                "shape": {
                    "type": "array",
                    "prefixItems": dims,
                    "items": False,
                    "minItems": len(dims),
                },
                "data": dict(BYTES_SCHEMA),
            },
            "required": ["dtype", "shape", "data"],
            "additionalProperties": False,
        }


@dataclasses.dataclass(frozen=True)
class Optional(Spec):
    """``None`` (msgpack nil) or a value of ``inner``."""

    inner: Spec

    def check(self, value: Any, path: str) -> Any:
        return None if value is None else self.inner.check(value, path)

    def from_wire(self, obj: Any, path: str, limits: Limits) -> Any:
        return None if obj is None else self.inner.from_wire(obj, path, limits)

    def to_wire(self, value: Any) -> Any:
        return None if value is None else self.inner.to_wire(value)

    def schema(self) -> dict[str, Any]:
        return {"anyOf": [self.inner.schema(), {"type": "null"}]}


@dataclasses.dataclass(frozen=True)
class Scalar(Spec):
    """A loosely typed value: nil, bool, int (int64 or uint64), finite float or str."""

    def check(self, value: Any, path: str) -> Any:
        if value is None or isinstance(value, (bool, np.bool_)):
            return None if value is None else bool(value)
        if isinstance(value, (int, np.integer)):
            value = int(value)
            if not -(2**63) <= value < 2**64:
                raise ProtocolError(f"expected an int within 64 bits, got {value}", path)
            return value
        if isinstance(value, (float, np.floating)):
            return Float().check(value, path)
        if isinstance(value, str):
            return value
        raise ProtocolError(f"expected None, bool, int, float or str, got {_tname(value)}", path)

    def schema(self) -> dict[str, Any]:
        return {"type": ["null", "boolean", "integer", "number", "string"]}


def _check_entries(value: Any, path: str, count_limit: int | None) -> Mapping[Any, Any]:
    if not isinstance(value, Mapping):
        raise ProtocolError(f"expected a map, got {_tname(value)}", path)
    if count_limit is not None and len(value) > count_limit:
        raise ProtocolError(f"{len(value)} entries exceed max_list_length={count_limit}", path)
    return value


@dataclasses.dataclass(frozen=True)
class Dict(Spec):
    """A map from key-safe ids to values of ``value``."""

    value: Spec

    def check(self, value: Any, path: str) -> dict[str, Any]:
        value = _check_entries(value, path, None)
        out = {}
        for k, v in value.items():
            validate_id(k, f"{path} key")
            out[k] = self.value.check(v, f"{path}.{k}")
        return out

    def from_wire(self, obj: Any, path: str, limits: Limits) -> dict[str, Any]:
        obj = _check_entries(obj, path, limits.max_list_length)
        return {
            k: self.value.from_wire(v, f"{path}.{validate_id(k, f'{path} key')}", limits)
            for k, v in obj.items()
        }

    def to_wire(self, value: dict[str, Any]) -> dict[str, Any]:
        return {k: self.value.to_wire(v) for k, v in value.items()}

    def schema(self) -> dict[str, Any]:
        return {
            "type": "object",
            "propertyNames": {"pattern": f"^{ID_PATTERN}$"},
            "additionalProperties": self.value.schema(),
        }


@dataclasses.dataclass(frozen=True)
class Records(Spec):
    """A list of nested records of type ``cls`` (a :class:`Record` subclass)."""

    cls: type[Record]

    def check(self, value: Any, path: str) -> tuple[Record, ...]:
        if not isinstance(value, (list, tuple)):
            raise ProtocolError(
                f"expected a list of {self.cls.__name__}, got {_tname(value)}", path
            )
        for i, item in enumerate(value):
            if not isinstance(item, self.cls):
                raise ProtocolError(
                    f"expected {self.cls.__name__}, got {_tname(item)}", f"{path}[{i}]"
                )
        return tuple(value)

    def from_wire(self, obj: Any, path: str, limits: Limits) -> tuple[Record, ...]:
        if not isinstance(obj, list):
            raise ProtocolError(f"expected a list, got {_tname(obj)}", path)
        if len(obj) > limits.max_list_length:
            raise ProtocolError(
                f"{len(obj)} items exceed max_list_length={limits.max_list_length}", path
            )
        return tuple(
            record_from_wire(self.cls, item, f"{path}[{i}]", limits) for i, item in enumerate(obj)
        )

    def to_wire(self, value: tuple[Record, ...]) -> list[dict[str, Any]]:
        return [record_to_wire(r) for r in value]

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": record_schema(self.cls)}


def wire(spec: Spec, **kwargs: Any) -> Any:
    """Declare a dataclass field carried on the wire as ``spec`` (kwargs: ``default``)."""
    return dataclasses.field(metadata={"spec": spec}, **kwargs)


@functools.cache
def _specs(cls: type) -> tuple[tuple[str, Spec], ...]:
    # Cached: it runs for every field of every decoded message.
    return tuple((f.name, f.metadata["spec"]) for f in dataclasses.fields(cls))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and np.array_equal(a, b)
        )
    return bool(a == b)


class Record:
    """Base of the wire dataclasses: validation on construction, exact equality
    (arrays compared element-wise with their dtype and shape) and a short repr
    (bytes fields shown by length, not content).
    """

    def __post_init__(self) -> None:
        name = type(self).__name__
        for field_name, spec in _specs(type(self)):
            value = spec.check(getattr(self, field_name), f"{name}.{field_name}")
            object.__setattr__(self, field_name, value)  # frozen: normalise in place once
        self._validate()

    def _validate(self) -> None:
        """Cross-field rules of the message (override); raise ProtocolError."""

    def _check_limits(self, limits: Limits) -> None:
        """Size rules beyond the generic ones, applied when decoding (override)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _same(getattr(self, n), getattr(other, n)) for n, _ in _specs(type(self))
        )

    def __repr__(self) -> str:
        def show(value: Any) -> str:
            # A frame or a mesh printed in full would flood any log line.
            if isinstance(value, bytes) and len(value) > 32:
                return f"<{len(value)} bytes>"
            return repr(value)

        parts = (f"{n}={show(getattr(self, n))}" for n, _ in _specs(type(self)))
        return f"{type(self).__name__}({', '.join(parts)})"


def record_to_wire(record: Record) -> dict[str, Any]:
    """The msgpack-ready map of ``record``'s fields (no envelope)."""
    return {n: spec.to_wire(getattr(record, n)) for n, spec in _specs(type(record))}


@functools.cache
def _names(cls: type) -> frozenset[str]:
    """Names of ``cls``'s wire fields."""
    return frozenset(n for n, _ in _specs(cls))


@functools.cache
def _required(cls: type) -> frozenset[str]:
    """Fields without a default: the ones a wire map must carry."""
    return frozenset(
        f.name
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    )


def field_default(cls: type, name: str) -> Any:
    """The default of field ``name`` of ``cls`` (a fresh one for factories); KeyError if none."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
            break
    raise KeyError(name)


class UnknownFields:
    """Thread-safe count of the wire fields that decoding ignored, by ``Type.field`` path.

    At most ``max_paths`` distinct paths are kept (names cut to 64 characters), so a
    sender inventing names cannot grow it; further ones count under ``"<other>"``.
    """

    def __init__(self, max_paths: int = 64) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._max_paths = max_paths

    def add(self, path: str, names: list[str]) -> None:
        """Count each of ``names`` (unknown keys of the map at ``path``) once."""
        with self._lock:
            path = _INDEX.sub("[]", path)  # list items share one path
            for name in names:
                key = f"{path}.{name[:64]}"
                if key not in self._counts and len(self._counts) >= self._max_paths:
                    key = "<other>"
                self._counts[key] = self._counts.get(key, 0) + 1

    def snapshot(self) -> dict[str, int]:
        """Path -> times ignored, since start."""
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        """Fields ignored in all, since start."""
        with self._lock:
            return sum(self._counts.values())


_INDEX = re.compile(r"\[\d+\]")

UNKNOWN_FIELDS = UnknownFields()
"""Every unknown field :func:`record_from_wire` ignored in this process."""


def record_from_wire(cls: type[Record], obj: Any, path: str, limits: Limits) -> Record:
    """Build ``cls`` from its wire map, forward-compatibly, then check limits.

    A field with a default may be absent (the default applies); a field without
    one must be present. Keys that are not fields of ``cls`` (added by a newer
    sender) are ignored and counted in :data:`UNKNOWN_FIELDS`. Every present
    field is checked as strictly as ever (type, shape, dtype, size, finiteness).
    """
    if not isinstance(obj, dict):
        raise ProtocolError(f"expected a map, got {_tname(obj)}", path)
    specs = _specs(cls)
    missing = _required(cls) - obj.keys()
    if missing:
        raise ProtocolError(f"missing fields {sorted(missing)}", path)
    unknown = [str(k) for k in obj if k not in _names(cls)]
    if unknown:
        UNKNOWN_FIELDS.add(path, sorted(unknown))
    values = {n: spec.from_wire(obj[n], f"{path}.{n}", limits) for n, spec in specs if n in obj}
    record = cls(**values)
    record._check_limits(limits)
    return record


_ATTR_LINE = re.compile(r"^ {4}(\w+):\s*(.*)$")


def field_docs(cls: type) -> dict[str, str]:
    """Field descriptions from the ``Attributes:`` section of ``cls``'s docstring.

    The docstring is the single place a field's units and frame are written; the
    JSON Schema takes its descriptions from here.
    """
    doc = (cls.__doc__ or "").expandtabs()
    lines = doc.splitlines()
    # Dedent everything after the summary line (inspect.cleandoc-like, kept local).
    body = [ln for ln in lines[1:] if ln.strip()]
    indent = min((len(ln) - len(ln.lstrip()) for ln in body), default=0)
    lines = [lines[0].strip()] + [ln[indent:] for ln in lines[1:]]
    docs: dict[str, str] = {}
    current: str | None = None
    inside = False
    for ln in lines:
        if ln.strip() == "Attributes:":
            inside, current = True, None
            continue
        if not inside:
            continue
        if ln and not ln.startswith(" "):
            break  # next section
        m = _ATTR_LINE.match(ln)
        if m:
            current = m.group(1)
            docs[current] = m.group(2).strip()
        elif current and ln.strip():
            docs[current] += " " + ln.strip()
    return docs


def record_schema(cls: type[Record]) -> dict[str, Any]:
    """JSON Schema of ``cls``'s wire map (fields only, no envelope).

    Fields with a default are not required and carry it as ``"default"``; other
    properties are allowed (and ignored by decoders), as in :func:`record_from_wire`.
    """
    docs = field_docs(cls)
    props = {}
    for n, spec in _specs(cls):
        schema = spec.schema()
        if n in docs:
            # The docstring's text comes first; a spec's own note (arrays) follows it.
            extra = schema.pop("description", None)
            text = f"{docs[n]} ({extra})" if extra else docs[n]
            schema = {"description": text, **schema}
        if n not in _required(cls):
            default = spec.to_wire(field_default(cls, n))
            if isinstance(default, tuple):
                default = list(default)
            schema["default"] = default
        props[n] = schema
    summary = (cls.__doc__ or cls.__name__).strip().splitlines()[0]
    # No "additionalProperties": false: decoders ignore fields a newer sender adds.
    return {
        "title": cls.__name__,
        "description": summary,
        "type": "object",
        "properties": props,
        "required": [n for n, _ in _specs(cls) if n in _required(cls)],
    }
