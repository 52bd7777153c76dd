"""msgpack codec of vipose messages.

Every payload is one msgpack map: the envelope ``"v"`` (schema version, an int,
currently :data:`SCHEMA_VERSION`) and ``"type"`` (the message class name, e.g.
``"ObjectPose"``), plus the message's fields, each under its field name.
``encode`` writes every field. ``decode`` is forward-compatible within one ``v``:
a field with a default may be absent (the default applies), a key that is not a
field (added by a newer sender) is ignored and counted (:func:`unknown_fields`).
Field values are msgpack nil/bool/int/float/str/bin, maps and lists; numpy
arrays are maps ``{"dtype": "<f8", "shape": [N, 3], "data": <bin>}``
(:mod:`vipose.protocol.arrays`).

:func:`decode` raises :class:`ProtocolError` and nothing else, whatever the
bytes: a receiver turns that into a counted drop or an error reply.

Example::

    data = encode(ObjectPose(...))          # bytes, ready for session.put
    pose = decode(data, ObjectPose)         # ProtocolError if not a valid ObjectPose
"""

from __future__ import annotations

from typing import Any, TypeVar, overload

import msgpack

from .errors import ProtocolError
from .fields import UNKNOWN_FIELDS, record_from_wire, record_to_wire
from .limits import DEFAULT_LIMITS, Limits
from .messages import MESSAGE_TYPES, Message

__all__ = [
    "MESSAGE_REGISTRY",
    "SCHEMA_VERSION",
    "decode",
    "encode",
    "message_type",
    "unknown_fields",
]

SCHEMA_VERSION = 1
"""Version written into every payload's ``"v"``; decode accepts exactly this one.

Within one version, a newer sender may add fields (receivers ignore them) and
new message types on new keys; a field only ever gets added with a default, so
older senders stay valid. Removing or retyping a field, or a new enum value in
an existing field, takes a new version."""

MESSAGE_REGISTRY: dict[str, type[Message]] = {cls.__name__: cls for cls in MESSAGE_TYPES}
"""Wire ``type`` name -> message class."""

_ENVELOPE = ("v", "type")
_BUG = "unexpected error while decoding (a bug in vipose.protocol)"

M = TypeVar("M", bound=Message)


def unknown_fields() -> dict[str, int]:
    """``Type.field`` -> times that unknown field was ignored by :func:`decode`, this process.

    Nested records count under their path (``ObjectList.objects[].extra``); at
    most 64 distinct paths are kept, the rest under ``"<other>"``.
    """
    return UNKNOWN_FIELDS.snapshot()


def message_type(name: str) -> type[Message]:
    """The message class of a wire ``type`` name; raises :class:`ProtocolError`."""
    try:
        return MESSAGE_REGISTRY[name]
    except (KeyError, TypeError):
        raise ProtocolError(
            f"unknown message type {name!r}, expected one of {sorted(MESSAGE_REGISTRY)}", "type"
        ) from None


def encode(msg: Message, *, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """msgpack bytes of ``msg`` (a validated message) with the ``v``/``type`` envelope.

    Raises :class:`TypeError` for an object that is not a message, and
    :class:`ProtocolError` if the payload would exceed ``limits.max_payload_bytes``
    (the receiver would refuse it).
    """
    cls = type(msg)
    if MESSAGE_REGISTRY.get(cls.__name__) is not cls:
        raise TypeError(f"not a vipose message type: {cls.__name__}")
    body: dict[str, Any] = {"v": SCHEMA_VERSION, "type": cls.__name__}
    body.update(record_to_wire(msg))
    data = msgpack.packb(body, use_bin_type=True)
    if len(data) > limits.max_payload_bytes:
        raise ProtocolError(
            f"encoded {cls.__name__} is {len(data)} bytes, above "
            f"max_payload_bytes={limits.max_payload_bytes}"
        )
    return data


def _unpack(data: object, limits: Limits) -> object:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected bytes, got {type(data).__name__}", "payload")
    size = memoryview(data).nbytes
    if size > limits.max_payload_bytes:
        raise ProtocolError(
            f"{size} bytes exceed max_payload_bytes={limits.max_payload_bytes}", "payload"
        )
    try:
        return msgpack.unpackb(
            data,
            raw=False,  # str must be valid UTF-8
            strict_map_key=True,  # map keys str or bytes only
            use_list=True,
            max_bin_len=limits.max_payload_bytes,
            max_str_len=limits.max_string_length,
            max_array_len=limits.max_list_length,
            max_map_len=limits.max_list_length,
            max_ext_len=0,  # no ext types (timestamps included) in this protocol
        )
    # msgpack raises ValueError subclasses (ExtraData, FormatError, StackError),
    # UnicodeDecodeError, TypeError for unhashable keys, and RecursionError from
    # its pure-Python fallback; none of them may escape.
    except Exception as exc:
        raise ProtocolError(f"not a valid msgpack payload: {exc}", "payload") from None


@overload
def decode(data: bytes, expected_type: type[M], *, limits: Limits = ...) -> M: ...
@overload
def decode(
    data: bytes, expected_type: tuple[type[Message], ...] | None = None, *, limits: Limits = ...
) -> Message: ...


def decode(
    data: bytes,
    expected_type: type[Message] | tuple[type[Message], ...] | None = None,
    *,
    limits: Limits = DEFAULT_LIMITS,
) -> Message:
    """Decode and fully validate one payload (bytes, bytearray or memoryview).

    ``expected_type`` (a message class or a tuple of them) rejects any other type.
    Arrays in the result are read-only views of ``data``'s copy made by msgpack
    (no per-element work, so a raw 921,600-byte frame decodes in microseconds).
    Raises :class:`ProtocolError` only, for any input.
    """
    try:
        return _decode(data, expected_type, limits)
    except ProtocolError:
        raise
    # Validation is meant to raise ProtocolError only; if a case slipped through,
    # the receiver must still see a bad payload, not crash. The cause is chained.
    except Exception as exc:
        raise ProtocolError(f"{_BUG}: {type(exc).__name__}: {exc}", "payload") from exc


def _decode(
    data: object,
    expected_type: type[Message] | tuple[type[Message], ...] | None,
    limits: Limits,
) -> Message:
    obj = _unpack(data, limits)
    if not isinstance(obj, dict):
        raise ProtocolError(f"expected a msgpack map, got {type(obj).__name__}", "payload")
    version = obj.get("v")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ProtocolError(f"expected int schema version, got {version!r}", "v")
    if version != SCHEMA_VERSION:
        raise ProtocolError(
            f"unsupported schema version {version}, this build reads {SCHEMA_VERSION}", "v"
        )
    name = obj.get("type")
    if not isinstance(name, str):
        raise ProtocolError(f"expected str message type, got {name!r}", "type")
    cls = message_type(name)
    if expected_type is not None:
        wanted = expected_type if isinstance(expected_type, tuple) else (expected_type,)
        if cls not in wanted:
            names = " or ".join(t.__name__ for t in wanted)
            raise ProtocolError(f"expected a {names} payload, got {name}", "type")
    fields = {k: v for k, v in obj.items() if k not in _ENVELOPE}
    return record_from_wire(cls, fields, name, limits)
