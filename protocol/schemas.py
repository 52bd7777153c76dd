"""JSON Schemas (draft 2020-12) of the message types, for MCAP channels.

A channel of key ``K`` carrying message type ``T`` is written with message
encoding ``msgpack`` and a schema named ``vipose.T`` of encoding ``jsonschema``
whose data is :func:`schema_json` ``(T)``. The schema describes the msgpack map
of :mod:`vipose.protocol.codec` with msgpack types read as JSON types; a msgpack
bin (image data, mesh bytes, array data) is described as a base64 string, which
is what it becomes in a JSON view (:func:`json_view`).

The schemas are generated from the same field specs that validate and decode
the messages, and the field descriptions from the messages' docstrings, so they
cannot drift from the code.
"""

from __future__ import annotations

import base64
import json
from functools import cache
from typing import Any

from .codec import MESSAGE_REGISTRY, SCHEMA_VERSION
from .fields import record_schema, record_to_wire
from .messages import Message

__all__ = [
    "SCHEMA_ENCODING",
    "all_schemas",
    "json_view",
    "message_schema",
    "schema_json",
    "schema_name",
]

SCHEMA_ENCODING = "jsonschema"
"""MCAP schema encoding of these schemas."""

_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def schema_name(cls: type[Message]) -> str:
    """MCAP schema name of a message type: ``vipose.<TypeName>``."""
    return f"vipose.{cls.__name__}"


@cache
def _schema(cls: type[Message]) -> dict[str, Any]:
    if MESSAGE_REGISTRY.get(cls.__name__) is not cls:
        raise TypeError(f"not a vipose message type: {cls!r}")
    body = record_schema(cls)
    props = {
        "v": {"const": SCHEMA_VERSION, "description": "schema version"},
        "type": {"const": cls.__name__, "description": "message type name"},
        **body["properties"],
    }
    return {
        "$schema": _DIALECT,
        "$id": f"urn:vipose:{cls.__name__}:v{SCHEMA_VERSION}",
        **body,
        "properties": props,
        "required": ["v", "type", *body["required"]],
    }


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema of ``cls``'s payload, as a fresh dict."""
    return json.loads(schema_json(cls))


def schema_json(cls: type[Message]) -> str:
    """The JSON Schema of ``cls``'s payload as compact JSON text (fields in wire order)."""
    return json.dumps(_schema(cls), separators=(",", ":"))


def all_schemas() -> dict[str, dict[str, Any]]:
    """Schema name -> JSON Schema, for every message type."""
    return {schema_name(cls): message_schema(cls) for cls in MESSAGE_REGISTRY.values()}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, bytes):
        return base64.b64encode(obj).decode("ascii")
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def json_view(msg: Message) -> dict[str, Any]:
    """The payload map of ``msg`` as JSON-compatible data (bins as base64 text).

    It validates against :func:`message_schema` of its type; useful for logs,
    debugging tools and JSON-only consumers.
    """
    body = {"v": SCHEMA_VERSION, "type": type(msg).__name__, **record_to_wire(msg)}
    return _jsonable(body)
