"""Wire contract of vipose: keys, messages, codec, validation. numpy + msgpack only.

Modules: :mod:`.keys` (key expressions and the key table), :mod:`.messages`
(message dataclasses), :mod:`.codec` (msgpack ``encode``/``decode``),
:mod:`.schemas` (JSON Schemas for MCAP), :mod:`.session_options` (common Zenoh
command-line options), :mod:`.poses` (quaternion / matrix conversions),
:mod:`.errors` (:class:`ProtocolError`, the only error raised on bad input),
:mod:`.cli` (``vipose-protocol``: schemas, payload check). The contract for
other languages is docs/protocol.md.
"""

from .codec import SCHEMA_VERSION, decode, encode
from .errors import ProtocolError
from .keys import DEFAULT_PREFIX, KeyKind, ParsedKey, parse_key, wildcard
from .limits import DEFAULT_LIMITS, Limits
from .messages import (
    MESSAGE_TYPES,
    CameraImage,
    CameraInfo,
    ErrorReply,
    GroundTruth,
    ImuBatch,
    InitRequest,
    Message,
    ObjectEvent,
    ObjectList,
    ObjectPose,
    ObjectStatus,
    RemoveRequest,
    Reply,
    ResetRequest,
    ServiceStats,
)

__all__ = [
    "DEFAULT_LIMITS",
    "DEFAULT_PREFIX",
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "CameraImage",
    "CameraInfo",
    "ErrorReply",
    "GroundTruth",
    "ImuBatch",
    "InitRequest",
    "KeyKind",
    "Limits",
    "Message",
    "ObjectEvent",
    "ObjectList",
    "ObjectPose",
    "ObjectStatus",
    "ParsedKey",
    "ProtocolError",
    "Reply",
    "RemoveRequest",
    "ResetRequest",
    "ServiceStats",
    "decode",
    "encode",
    "parse_key",
    "wildcard",
]
