"""Zenoh key expressions of vipose: builders, wildcards and a parser.

Every key starts with a configurable prefix (default ``vipose``; one or more
key-safe chunks joined by ``/``, e.g. ``lab/vipose``). ``<rig>`` is one camera +
IMU device, ``<obj>`` one tracked object, ``<instance>`` one running service.
Ids match ``[A-Za-z0-9_-]{1,64}``, so an id can never be a wildcard (``*``,
``**``), a verbatim chunk (``@...``), an empty chunk or a path (``a/b``, ``..``).

Key table (payloads are the message types of :mod:`vipose.protocol.messages`,
encoded with :func:`vipose.protocol.codec.encode`; ``<p>`` is the prefix):

| key | kind | written by | payload |
|---|---|---|---|
| `<p>/<rig>/camera/image` | pub/sub | rig | `CameraImage` |
| `<p>/<rig>/camera/info` | pub/sub + queryable | rig | `CameraInfo` |
| `<p>/<rig>/imu` | pub/sub | rig | `ImuBatch` |
| `<p>/<rig>/objects/<obj>/pose` | pub/sub | service | `ObjectPose` |
| `<p>/<rig>/objects/<obj>/pose` | queryable | service | `ObjectPose`: latest, or `?at=<stamp_ns>` |
| `<p>/<rig>/objects/<obj>/init` | queryable | service | query `InitRequest`, reply `Reply` |
| `<p>/<rig>/objects/<obj>/reset` | queryable | service | query `ResetRequest`, reply `Reply` |
| `<p>/<rig>/objects/<obj>/remove` | queryable | service | query `RemoveRequest`, reply `Reply` |
| `<p>/<rig>/objects/<obj>/event` | pub/sub | service | `ObjectEvent` (lost, reset, ...) |
| `<p>/<rig>/objects/<obj>/gravity_pose` | pub/sub | service (opt.) | `ObjectPose`, z-up frame |
| `<p>/<rig>/objects/<obj>/gt` | pub/sub | replay | `GroundTruth` (recordings only) |
| `<p>/<rig>/objects` | queryable | service | `ObjectList` |
| `<p>/@service/<instance>/stats` | pub/sub + queryable | service | `ServiceStats` |
| `<p>/@service/<instance>` | liveliness token | service | none: presence, for discovery |

A query that cannot be answered (undecodable request, unknown object) gets
``query.reply_err`` with an ``ErrorReply`` payload; a request that was understood
but refused (bad mesh, object already tracked) gets a normal reply with
``Reply(ok=False, error=...)``.

Why ``@service``: Zenoh treats a chunk starting with ``@`` as *verbatim*; it is
only matched by itself, never by ``*`` or ``**``. So a subscription to
``<p>/*/imu`` or ``<p>/**`` never sees service keys, and no rig id (which cannot
contain ``@``) can collide with them.

Subscriptions use :func:`wildcard`, e.g. ``wildcard(KeyKind.CAMERA_IMAGE)`` ->
``vipose/*/camera/image`` (every rig's images) or
``wildcard(KeyKind.POSE, rig="drone1")`` -> ``vipose/drone1/objects/*/pose``.
A received key is turned back into its parts with :func:`parse_key`.
"""

from __future__ import annotations

import re
from enum import Enum
from typing import NamedTuple

from .errors import ProtocolError

__all__ = [
    "AT_PARAMETER",
    "DEFAULT_PREFIX",
    "ID_PATTERN",
    "KeyKind",
    "ParsedKey",
    "build_key",
    "camera_image_key",
    "camera_info_key",
    "event_key",
    "gravity_pose_key",
    "gt_key",
    "imu_key",
    "init_key",
    "is_valid_id",
    "objects_key",
    "parse_at",
    "parse_key",
    "pose_key",
    "pose_selector",
    "remove_key",
    "reset_key",
    "service_attachment",
    "attachment_instance",
    "attachment_token",
    "token_attachment",
    "validate_token",
    "service_token_key",
    "stats_key",
    "validate_id",
    "validate_prefix",
    "wildcard",
]

DEFAULT_PREFIX = "vipose"
"""Prefix of every key unless configured otherwise (``--prefix``)."""

ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
"""Regular expression an id (rig, object, instance) must match in full."""

AT_PARAMETER = "at"
"""Selector parameter of a pose query: sensor time in integer nanoseconds."""

_ID_RE = re.compile(ID_PATTERN)
_SERVICE_CHUNK = "@service"
_WILD = "*"


class KeyKind(str, Enum):
    """What a key is for; the value is the name used in logs and in MCAP channels."""

    CAMERA_IMAGE = "camera_image"
    CAMERA_INFO = "camera_info"
    IMU = "imu"
    OBJECTS = "objects"
    POSE = "pose"
    INIT = "init"
    RESET = "reset"
    REMOVE = "remove"
    EVENT = "event"
    GT = "gt"
    GRAVITY_POSE = "gravity_pose"
    STATS = "stats"
    SERVICE = "service"


# Per kind: which ids it takes and the chunks after the prefix, as a template.
_RIG_KINDS = {
    KeyKind.CAMERA_IMAGE: ("camera", "image"),
    KeyKind.CAMERA_INFO: ("camera", "info"),
    KeyKind.IMU: ("imu",),
    KeyKind.OBJECTS: ("objects",),
}
_OBJECT_KINDS = {
    KeyKind.POSE: "pose",
    KeyKind.INIT: "init",
    KeyKind.RESET: "reset",
    KeyKind.REMOVE: "remove",
    KeyKind.EVENT: "event",
    KeyKind.GT: "gt",
    KeyKind.GRAVITY_POSE: "gravity_pose",
}
_OBJECT_LEAVES = {leaf: kind for kind, leaf in _OBJECT_KINDS.items()}
_INSTANCE_KINDS = (KeyKind.STATS, KeyKind.SERVICE)


class ParsedKey(NamedTuple):
    """The parts of a received key. Ids that the kind does not have are ``None``.

    Attributes:
        kind: what the key is for.
        rig: rig id (``None`` for ``@service`` keys).
        obj: object id (only for ``.../objects/<obj>/...`` keys).
        instance: service instance id (only for ``@service`` keys).
    """

    kind: KeyKind
    rig: str | None
    obj: str | None
    instance: str | None = None


def is_valid_id(value: object) -> bool:
    """True if ``value`` is a str matching :data:`ID_PATTERN` (ASCII only)."""
    return isinstance(value, str) and _ID_RE.fullmatch(value) is not None


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a key-safe id, else raise :class:`ProtocolError`.

    ``what`` names the id in the message (``"rig"``, ``"ObjectPose.object"``).
    """
    if not isinstance(value, str):
        raise ProtocolError(f"expected a str id, got {type(value).__name__}", what)
    if _ID_RE.fullmatch(value) is None:
        raise ProtocolError(f"expected an id matching {ID_PATTERN}, got {value!r}", what)
    return value


def validate_prefix(prefix: object) -> str:
    """Return ``prefix`` if it is one or more ids joined by ``/``, else raise."""
    if not isinstance(prefix, str):
        raise ProtocolError(f"expected a str, got {type(prefix).__name__}", "prefix")
    chunks = prefix.split("/")
    if not all(_ID_RE.fullmatch(c) for c in chunks):
        raise ProtocolError(
            f"expected ids matching {ID_PATTERN} joined by '/', got {prefix!r}", "prefix"
        )
    return prefix


def _id_or_wild(value: str | None, what: str) -> str:
    if value is None or value == _WILD:
        return _WILD
    return validate_id(value, what)


def _compose(
    kind: KeyKind, prefix: str, rig: str | None, obj: str | None, instance: str | None
) -> str:
    # ``rig``/``obj``/``instance`` are already validated ids or "*".
    if kind in _RIG_KINDS:
        return "/".join((prefix, str(rig), *_RIG_KINDS[kind]))
    if kind in _OBJECT_KINDS:
        return "/".join((prefix, str(rig), "objects", str(obj), _OBJECT_KINDS[kind]))
    if kind is KeyKind.STATS:
        return f"{prefix}/{_SERVICE_CHUNK}/{instance}/stats"
    return f"{prefix}/{_SERVICE_CHUNK}/{instance}"


def _kind(kind: KeyKind | str) -> KeyKind:
    try:
        return KeyKind(kind)
    except ValueError:
        names = ", ".join(k.value for k in KeyKind)
        raise ProtocolError(f"expected one of {names}, got {kind!r}", "kind") from None


def build_key(
    kind: KeyKind | str,
    *,
    rig: str | None = None,
    obj: str | None = None,
    instance: str | None = None,
    prefix: str = DEFAULT_PREFIX,
) -> str:
    """The concrete key of ``kind`` for the given ids (no wildcards allowed).

    Raises :class:`ProtocolError` if an id the kind needs is missing or unsafe, or
    if an id the kind does not have is given (a likely mix-up).
    """
    kind = _kind(kind)
    prefix = validate_prefix(prefix)
    needs = {
        "rig": kind in _RIG_KINDS or kind in _OBJECT_KINDS,
        "obj": kind in _OBJECT_KINDS,
        "instance": kind in _INSTANCE_KINDS,
    }
    given = {"rig": rig, "obj": obj, "instance": instance}
    for name, needed in needs.items():
        if needed:
            validate_id(given[name], name)
        elif given[name] is not None:
            raise ProtocolError(f"a {kind.value} key has no {name}, got {given[name]!r}", name)
    return _compose(kind, prefix, rig, obj, instance)


def wildcard(
    kind: KeyKind | str,
    *,
    rig: str | None = None,
    obj: str | None = None,
    instance: str | None = None,
    prefix: str = DEFAULT_PREFIX,
) -> str:
    """Key expression matching every key of ``kind``; ids left ``None`` become ``*``.

    ``wildcard(KeyKind.IMU)`` -> ``vipose/*/imu``;
    ``wildcard(KeyKind.POSE, rig="r1")`` -> ``vipose/r1/objects/*/pose``;
    ``wildcard(KeyKind.SERVICE)`` -> ``vipose/@service/*`` (liveliness).
    """
    kind = _kind(kind)
    prefix = validate_prefix(prefix)
    return _compose(
        kind,
        prefix,
        _id_or_wild(rig, "rig"),
        _id_or_wild(obj, "obj"),
        _id_or_wild(instance, "instance"),
    )


def camera_image_key(rig: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/camera/image``: the rig's frames (``CameraImage``)."""
    return build_key(KeyKind.CAMERA_IMAGE, rig=rig, prefix=prefix)


def camera_info_key(rig: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/camera/info``: the rig's intrinsics (``CameraInfo``)."""
    return build_key(KeyKind.CAMERA_INFO, rig=rig, prefix=prefix)


def imu_key(rig: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/imu``: batches of IMU samples (``ImuBatch``)."""
    return build_key(KeyKind.IMU, rig=rig, prefix=prefix)


def objects_key(rig: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects``: queryable listing the rig's objects (``ObjectList``)."""
    return build_key(KeyKind.OBJECTS, rig=rig, prefix=prefix)


def pose_key(rig: str, obj: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects/<obj>/pose``: pose stream and queryable (``ObjectPose``)."""
    return build_key(KeyKind.POSE, rig=rig, obj=obj, prefix=prefix)


def init_key(rig: str, obj: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects/<obj>/init``: queryable taking an ``InitRequest``."""
    return build_key(KeyKind.INIT, rig=rig, obj=obj, prefix=prefix)


def reset_key(rig: str, obj: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects/<obj>/reset``: queryable taking a ``ResetRequest``."""
    return build_key(KeyKind.RESET, rig=rig, obj=obj, prefix=prefix)


def remove_key(rig: str, obj: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects/<obj>/remove``: queryable taking a ``RemoveRequest``."""
    return build_key(KeyKind.REMOVE, rig=rig, obj=obj, prefix=prefix)


def event_key(rig: str, obj: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects/<obj>/event``: state changes (``ObjectEvent``)."""
    return build_key(KeyKind.EVENT, rig=rig, obj=obj, prefix=prefix)


def gt_key(rig: str, obj: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects/<obj>/gt``: ground truth of recordings (``GroundTruth``)."""
    return build_key(KeyKind.GT, rig=rig, obj=obj, prefix=prefix)


def gravity_pose_key(rig: str, obj: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<rig>/objects/<obj>/gravity_pose``: the pose in a z-up frame (``ObjectPose``)."""
    return build_key(KeyKind.GRAVITY_POSE, rig=rig, obj=obj, prefix=prefix)


def stats_key(instance: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/@service/<instance>/stats``: service counters (``ServiceStats``)."""
    return build_key(KeyKind.STATS, instance=instance, prefix=prefix)


def service_token_key(instance: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/@service/<instance>``: the service's liveliness token."""
    return build_key(KeyKind.SERVICE, instance=instance, prefix=prefix)


SERVICE_ATTACHMENT = b"vipose-service="
"""Start of the Zenoh attachment a service puts on its poses and events."""


def service_attachment(instance: str) -> bytes:
    """The attachment of a service's poses and events: names its instance (the one
    of its liveliness token), so a client can tell them from other peers' samples."""
    return SERVICE_ATTACHMENT + validate_id(instance, "instance").encode()


def attachment_instance(attachment: bytes | None) -> str | None:
    """The instance a sample's attachment names, or None (no attachment, or not a
    service's). Zenoh does not authenticate it: see docs/security.md."""
    if not attachment or not attachment.startswith(SERVICE_ATTACHMENT):
        return None
    try:
        return validate_id(attachment[len(SERVICE_ATTACHMENT):].decode("ascii"), "instance")
    except (UnicodeDecodeError, ProtocolError):
        return None


TOKEN_ATTACHMENT = b"vipose-token="
"""Start of the Zenoh attachment that carries a rig token or a control token."""

TOKEN_MAX_LEN = 256
"""Longest token, characters (printable ASCII, no whitespace)."""

_TOKEN_RE = re.compile(rf"[!-~]{{1,{TOKEN_MAX_LEN}}}")


def validate_token(value: object, what: str = "token") -> str:
    """Return ``value`` if it is a usable token (1..256 printable ASCII characters,
    no whitespace), else raise :class:`ProtocolError` (the message never shows it)."""
    if not isinstance(value, str) or _TOKEN_RE.fullmatch(value) is None:
        raise ProtocolError(f"expected 1..{TOKEN_MAX_LEN} printable ASCII characters without "
                            "whitespace", what)
    return value


def token_attachment(token: str) -> bytes:
    """The attachment of a sample (rig token) or a query (control token) that carries
    ``token`` (docs/security.md, "Rig and control tokens")."""
    return TOKEN_ATTACHMENT + validate_token(token).encode("ascii")


def attachment_token(attachment: bytes | None) -> bytes | None:
    """The token an attachment carries (bytes, to compare with
    ``hmac.compare_digest``), or None (no attachment, or not a token's). Zenoh does
    not protect it: anyone who receives the sample can read it (docs/security.md)."""
    if not attachment or not attachment.startswith(TOKEN_ATTACHMENT):
        return None
    token = attachment[len(TOKEN_ATTACHMENT):]
    return token if 0 < len(token) <= TOKEN_MAX_LEN else None


def pose_selector(
    rig: str, obj: str, at_ns: int | None = None, *, prefix: str = DEFAULT_PREFIX
) -> str:
    """Selector of a pose query: the pose key, plus ``?at=<at_ns>`` when given.

    ``at_ns`` is a sensor time in integer nanoseconds (same clock as ``stamp_ns``).
    """
    key = pose_key(rig, obj, prefix=prefix)
    if at_ns is None:
        return key
    if isinstance(at_ns, bool) or not isinstance(at_ns, int) or not 0 <= at_ns < 2**63:
        raise ProtocolError(f"expected an int in [0, 2**63), got {at_ns!r}", AT_PARAMETER)
    return f"{key}?{AT_PARAMETER}={at_ns}"


def parse_at(value: str | None) -> int | None:
    """The ``at`` parameter of a pose query (``query.parameters.get("at")``) as int ns.

    ``None`` (parameter absent) gives ``None``: the latest pose is wanted.
    """
    if value is None:
        return None
    shown = repr(value[:32] + "..." if isinstance(value, str) and len(value) > 32 else value)
    # Plain decimal digits only: int() would also take "+1", " 1", "1_000", "١".
    if not isinstance(value, str) or not value.isascii() or not value.isdigit():
        raise ProtocolError(f"expected decimal integer nanoseconds, got {shown}", AT_PARAMETER)
    digits = value.lstrip("0") or "0"
    if len(digits) > 19:  # 2**63 has 19 digits; int() of thousands of them is refused
        raise ProtocolError(f"expected a value below 2**63, got {len(value)} digits {shown}",
                            AT_PARAMETER)
    at = int(digits)
    if at >= 2**63:
        raise ProtocolError(f"expected a value below 2**63, got {value}", AT_PARAMETER)
    return at


def parse_key(key: object, *, prefix: str = DEFAULT_PREFIX) -> ParsedKey:
    """Split a received key (``str`` or ``zenoh.KeyExpr``) into its kind and ids.

    Raises :class:`ProtocolError` for a key outside ``prefix``, of unknown shape,
    with an unsafe id, or with wildcards or parameters in it.
    """
    prefix = validate_prefix(prefix)
    text = key if isinstance(key, str) else str(key)
    head = prefix + "/"
    if not text.startswith(head):
        raise ProtocolError(f"expected a key under {head!r}, got {text!r}", "key")
    parts = text[len(head) :].split("/")
    if parts[0] == _SERVICE_CHUNK:
        if len(parts) == 2:
            return ParsedKey(KeyKind.SERVICE, None, None, validate_id(parts[1], "instance"))
        if len(parts) == 3 and parts[2] == "stats":
            return ParsedKey(KeyKind.STATS, None, None, validate_id(parts[1], "instance"))
        raise ProtocolError(f"unknown service key {text!r}", "key")
    rig = validate_id(parts[0], "rig")
    rest = tuple(parts[1:])
    for kind, tail in _RIG_KINDS.items():
        if rest == tail:
            return ParsedKey(kind, rig, None)
    if len(rest) == 3 and rest[0] == "objects" and rest[2] in _OBJECT_LEAVES:
        return ParsedKey(_OBJECT_LEAVES[rest[2]], rig, validate_id(rest[1], "obj"))
    raise ProtocolError(
        f"unknown key {text!r}: expected <prefix>/<rig>/camera/image|camera/info|imu|objects, "
        "<prefix>/<rig>/objects/<obj>/pose|init|reset|remove|event|gt|gravity_pose or "
        "<prefix>/@service/<instance>",
        "key",
    )
