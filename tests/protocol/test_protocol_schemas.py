"""JSON Schemas: one per message type, generated from the fields, never drifting."""

from __future__ import annotations

import copy
import dataclasses
import json

import pytest
from hypothesis import given, settings

from tests.support.protocol import any_message, examples
from vipose.protocol import messages as m
from vipose.protocol import schemas
from vipose.protocol.codec import SCHEMA_VERSION
from vipose.protocol.fields import field_docs


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_every_field_is_in_the_schema_and_documented(cls: type[m.Message]) -> None:
    schema = schemas.message_schema(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["title"] == cls.__name__
    # Extra properties allowed (decoders ignore them); fields with a default optional.
    assert schema["type"] == "object" and "additionalProperties" not in schema
    assert list(schema["properties"]) == ["v", "type", *names]
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    assert schema["required"] == ["v", "type", *required]
    for name in set(names) - set(required):
        assert "default" in schema["properties"][name], name
    assert schema["properties"]["v"] == {"const": SCHEMA_VERSION, "description": "schema version"}
    assert schema["properties"]["type"]["const"] == cls.__name__
    # Every field's units / frame are written in the class docstring, and reach the schema.
    docs = field_docs(cls)
    assert set(docs) == set(names), f"{cls.__name__}: undocumented {set(names) - set(docs)}"
    for name in names:
        assert schema["properties"][name]["description"].startswith(docs[name])


def test_all_schemas_and_json_text() -> None:
    everything = schemas.all_schemas()
    assert set(everything) == {f"vipose.{c.__name__}" for c in m.MESSAGE_TYPES}
    for cls in m.MESSAGE_TYPES:
        text = schemas.schema_json(cls)
        assert json.loads(text) == everything[schemas.schema_name(cls)]
        assert text == schemas.schema_json(cls)  # deterministic
    assert schemas.SCHEMA_ENCODING == "jsonschema"


def test_array_and_bytes_fields_are_described_as_wire_maps() -> None:
    imu = schemas.message_schema(m.ImuBatch)["properties"]
    accel = imu["accel"]
    assert accel["properties"]["dtype"] == {"const": "<f8"}
    assert accel["properties"]["shape"]["prefixItems"] == [
        {"type": "integer", "minimum": 0},
        {"const": 3},
    ]
    assert accel["properties"]["data"]["contentEncoding"] == "base64"
    assert imu["stamp_ns"]["properties"]["dtype"] == {"const": "<i8"}
    img = schemas.message_schema(m.CameraImage)["properties"]
    assert img["data"]["type"] == "string" and img["data"]["contentEncoding"] == "base64"
    assert img["encoding"]["enum"] == ["jpeg", "png", "rgb8", "bgr8"]
    info = schemas.message_schema(m.CameraInfo)["properties"]
    assert {"type": "null"} in info["T_cam_imu"]["anyOf"]
    objects = schemas.message_schema(m.ObjectList)["properties"]["objects"]
    assert set(objects["items"]["properties"]) == {"object", "status", "stamp_ns"}


def test_message_schema_returns_a_fresh_copy() -> None:
    a = schemas.message_schema(m.ObjectPose)
    a["properties"].clear()
    assert schemas.message_schema(m.ObjectPose)["properties"]


def _validator(cls: type[m.Message]):
    jsonschema = pytest.importorskip("jsonschema")
    schema = schemas.message_schema(cls)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@settings(max_examples=60, deadline=None)
@given(msg=any_message)
def test_json_views_validate_against_their_schema(msg: m.Message) -> None:
    view = schemas.json_view(msg)
    json.dumps(view)  # JSON-compatible
    _validator(type(msg)).validate(view)


def test_schemas_reject_what_decode_rejects() -> None:
    validator = _validator(m.ObjectPose)
    good = schemas.json_view(examples()[m.ObjectPose])
    for change in [
        {"status": "flying"},
        {"confidence": 2.0},
        {"rig": "a/b"},
        {"stamp_ns": -1},
        {"v": 2},
    ]:
        bad = {**copy.deepcopy(good), **change}
        assert not validator.is_valid(bad), change
    bad = copy.deepcopy(good)
    bad["position"]["shape"] = [4]
    assert not validator.is_valid(bad)
    bad = copy.deepcopy(good)
    del bad["frame_id"]
    assert not validator.is_valid(bad)
    # what decode accepts, the schema accepts: an unknown field, a defaulted one left out
    assert validator.is_valid({**copy.deepcopy(good), "extra": 1})
    init = schemas.json_view(examples()[m.InitRequest])
    for name in ("mesh_scale", "model"):
        del init[name]
    assert _validator(m.InitRequest).is_valid(init)
