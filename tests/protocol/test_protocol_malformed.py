"""Malformed payloads: decode raises ProtocolError and nothing else, for any input."""

from __future__ import annotations

import copy
import math
import os
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.support.protocol import examples
from vipose.protocol import Limits, ProtocolError, decode, encode
from vipose.protocol import fields as f
from vipose.protocol import messages as m
from vipose.protocol.codec import _BUG

EX = examples()
# VIPOSE_FUZZ_EXAMPLES=5000 for a long fuzzing run; the default keeps the suite quick.
FUZZ = settings(
    max_examples=int(os.environ.get("VIPOSE_FUZZ_EXAMPLES", "150")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def wire_map(msg: m.Message) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def decode_or_protocol_error(data: object, **kwargs: object) -> m.Message | ProtocolError:
    """Decode; a ProtocolError is returned, anything else propagates and fails the test."""
    try:
        return decode(data, **kwargs)  # type: ignore[arg-type]
    except ProtocolError as exc:
        # The catch-all in decode marks a validation gap; it must never be reached.
        assert _BUG not in str(exc), str(exc)
        return exc


def assert_rejected(data: object, field: str | None = None, **kwargs: object) -> ProtocolError:
    result = decode_or_protocol_error(data, **kwargs)
    assert isinstance(result, ProtocolError), f"accepted: {result!r}"
    if field is not None:
        assert result.field is not None and result.field.startswith(field), str(result)
    return result


# --- arbitrary bytes and structures -------------------------------------------------------


@FUZZ
@given(data=st.binary(max_size=300))
def test_random_bytes(data: bytes) -> None:
    decode_or_protocol_error(data)


@FUZZ
@given(prefix=st.sampled_from([b"\x80", b"\x81", b"\x82\xa1v\x01", b"\xde\x00\x10"]),
       tail=st.binary(max_size=200))
def test_random_bytes_after_map_headers(prefix: bytes, tail: bytes) -> None:
    decode_or_protocol_error(prefix + tail)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
    | st.floats(width=64) | st.text(max_size=10) | st.binary(max_size=10),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


@FUZZ
@given(name=st.sampled_from(sorted(c.__name__ for c in m.MESSAGE_TYPES)),
       fields=st.dictionaries(st.text(max_size=12), msgpack_values, max_size=8))
def test_random_structures_with_a_valid_envelope(name: str, fields: dict) -> None:
    decode_or_protocol_error(pack({"v": 1, "type": name, **fields}))


@FUZZ
@given(
    cls=st.sampled_from(list(EX)),
    field_index=st.integers(0, 20),
    value=msgpack_values,
)
def test_one_field_replaced_by_anything(cls: type[m.Message], field_index: int, value) -> None:
    body = wire_map(EX[cls])
    names = [k for k in body if k not in ("v", "type")]
    body[names[field_index % len(names)]] = value
    decode_or_protocol_error(pack(body))


def test_deep_nesting_and_odd_msgpack() -> None:
    for data in [
        b"\x91" * 100_000,  # 100k nested arrays
        b"\x81\xa1a" * 50_000,  # 50k nested maps
        b"\xc1",  # reserved byte
        b"\x81\x01\x02",  # int map key
        b"\x81\x90\x01",  # unhashable map key
        b"\xd6\xff\x00\x00\x00\x01",  # timestamp ext
        b"\xc7\x01\x05\x00",  # ext type 5
        b"\xa2\xff\xfe",  # invalid UTF-8 str
        pack(EX[m.Reply].__class__.__name__) + b"\x00",  # extra data after the object
        encode(EX[m.Reply]) + b"\x00",
        b"",
    ]:
        assert_rejected(data, "payload")


@pytest.mark.parametrize("obj", [[1, 2], 3, "ObjectPose", None, b"bin", 1.5])
def test_top_level_not_a_map(obj: object) -> None:
    assert_rejected(pack(obj), "payload")


@pytest.mark.parametrize("data", ["text", 123, None, [b"\x80"], np.zeros(3)])
def test_non_bytes_input(data: object) -> None:
    assert_rejected(data, "payload")


# --- truncations --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cls", [m.ObjectPose, m.ImuBatch, m.CameraImage, m.InitRequest, m.ObjectList, m.Reply],
    ids=lambda c: c.__name__,
)
def test_every_truncation_is_rejected(cls: type[m.Message]) -> None:
    data = encode(EX[cls])
    for n in range(len(data)):
        assert_rejected(data[:n])


# --- wrong types per field ----------------------------------------------------------------


def _category(value: object) -> str:
    if value is None:
        return "nil"
    for name, types in [("bool", bool), ("int", int), ("float", float), ("str", str),
                        ("bin", bytes), ("list", list), ("map", dict)]:
        if isinstance(value, types):
            return name
    raise AssertionError(value)


CANDIDATES = [None, True, -3, 2.5, "x", b"\x00", [1], {"a": 1}]


def _wire_categories(spec: f.Spec) -> set[str]:
    """msgpack categories a field of ``spec`` may legitimately hold."""
    if isinstance(spec, f.Optional):
        return {"nil"} | _wire_categories(spec.inner)
    table = {f.Int: {"int"}, f.Float: {"int", "float"}, f.Bool: {"bool"}, f.Str: {"str"},
             f.Bytes: {"bin"}, f.Array: {"map"}, f.Dict: {"map"}, f.Records: {"list"}}
    return table[type(spec)]


def _field_specs(cls: type[m.Message]) -> dict:
    import dataclasses

    return {f.name: f.metadata["spec"] for f in dataclasses.fields(cls)}


@pytest.mark.parametrize("cls", list(EX), ids=lambda c: c.__name__)
def test_wrong_type_in_each_field_names_the_field(cls: type[m.Message]) -> None:
    base = wire_map(EX[cls])
    specs = _field_specs(cls)
    checked = 0
    for name, spec in specs.items():
        allowed = _wire_categories(spec)
        assert _category(base[name]) in allowed
        for bad in CANDIDATES:
            if _category(bad) in allowed:
                continue
            body = copy.deepcopy(base)
            body[name] = bad
            # A well-typed but inconsistent value (catalogue="x" beside mesh_bytes) is
            # reported by the cross-field rule, which names both fields in its text.
            error = assert_rejected(pack(body), cls.__name__)
            assert name in str(error), str(error)
            checked += 1
    assert checked >= len(specs) * 5


# --- arrays: dtype, shape, length, finiteness ---------------------------------------------


ARRAY_FIELDS = [
    (cls, name)
    for cls in EX
    for name, spec in _field_specs(cls).items()
    if isinstance(getattr(spec, "inner", spec), f.Array)
]


@pytest.mark.parametrize(
    ("cls", "name"), ARRAY_FIELDS, ids=[f"{c.__name__}.{n}" for c, n in ARRAY_FIELDS]
)
def test_array_field_corruptions(cls: type[m.Message], name: str) -> None:
    base = wire_map(EX[cls])
    good = base[name]
    path = f"{cls.__name__}.{name}"

    def with_array(**changes: object) -> bytes:
        body = copy.deepcopy(base)
        body[name] = {**good, **changes}
        return pack(body)

    def without(key: str) -> bytes:
        body = copy.deepcopy(base)
        body[name] = {k: v for k, v in good.items() if k != key}
        return pack(body)

    itemsize = 8
    count = len(good["data"]) // itemsize
    assert_rejected(with_array(dtype="<f4", data=good["data"][: count * 4]), f"{path}.dtype")
    assert_rejected(with_array(dtype=">f8"), f"{path}.dtype")
    assert_rejected(with_array(dtype="|O"), f"{path}.dtype")
    assert_rejected(with_array(dtype="float64"), f"{path}.dtype")
    assert_rejected(with_array(dtype=8), f"{path}.dtype")
    assert_rejected(with_array(shape=[*good["shape"], 1], data=good["data"]), path)
    assert_rejected(with_array(shape=[count]) if len(good["shape"]) > 1 else
                    with_array(shape=[count, 1]), path)
    assert_rejected(with_array(shape=[-1]), f"{path}.shape")
    assert_rejected(with_array(shape=[1.0] * len(good["shape"])), f"{path}.shape")
    assert_rejected(with_array(shape="3"), f"{path}.shape")
    assert_rejected(with_array(data=good["data"][:-1]), f"{path}.data")
    assert_rejected(with_array(data=good["data"] + b"\x00" * itemsize), f"{path}.data")
    assert_rejected(with_array(data=list(good["data"])), f"{path}.data")
    assert_rejected(with_array(data=good["data"].decode("latin-1")), f"{path}.data")
    assert_rejected(with_array(extra=1), path)
    for key in ("dtype", "shape", "data"):
        assert_rejected(without(key), path)
    body = copy.deepcopy(base)
    body[name] = list(np.frombuffer(good["data"]))  # a plain list is not an array map
    assert_rejected(pack(body), path)
    if good["dtype"] == "<f8":
        for bad in (math.nan, math.inf, -math.inf):
            data = bytearray(good["data"])
            data[:8] = struct.pack("<d", bad)
            assert_rejected(with_array(data=bytes(data)), path)


@pytest.mark.parametrize(
    ("cls", "name", "value"),
    [
        (m.ObjectPose, "confidence", math.nan),
        (m.ObjectPose, "confidence", math.inf),
        (m.GroundTruth, "visible_fraction", -math.inf),
        (m.InitRequest, "mesh_scale", math.nan),
        (m.Reply, "details", {"x": math.nan}),
        (m.ServiceStats, "latencies", {"step": {"p50": math.inf}}),
    ],
)
def test_non_finite_scalars(cls: type[m.Message], name: str, value: object) -> None:
    body = wire_map(EX[cls])
    body[name] = value
    assert_rejected(pack(body), f"{cls.__name__}.{name}")


# --- semantic rules enforced on decode ----------------------------------------------------


SEMANTIC = [
    (m.ObjectPose, "stamp_ns", -1),
    (m.ObjectPose, "stamp_ns", 2**63),
    (m.ObjectPose, "rig", "../x"),
    (m.ObjectPose, "object", "a/b"),
    (m.ObjectPose, "object", "*"),
    (m.ObjectPose, "object", ""),
    (m.ObjectPose, "object", "ü"),
    (m.ObjectEvent, "rig", "x" * 65),
    (m.ServiceStats, "instance", "a b"),
    (m.ServiceStats, "counters", {"../x": 1}),
    (m.InitRequest, "catalogue", "**"),
    (m.ObjectPose, "status", "TRACKING"),
    (m.CameraImage, "width", 5, "CameraImage.data"),  # raw data length no longer matches
    (m.CameraImage, "encoding", "jpeg", "CameraImage.data"),  # no JPEG signature
    (m.InitRequest, "catalogue", "ycb", "InitRequest.mesh_bytes"),  # both mesh sources
]


@pytest.mark.parametrize(("cls", "name", "value", "field"), [(*c, None)[:4] for c in SEMANTIC])
def test_semantic_violations(
    cls: type[m.Message], name: str, value: object, field: str | None
) -> None:
    body = wire_map(EX[cls])
    body[name] = value
    assert_rejected(pack(body), field or f"{cls.__name__}.{name}")


def test_imu_stamp_and_quaternion_rules_on_decode() -> None:
    body = wire_map(EX[m.ImuBatch])
    body["stamp_ns"]["data"] = struct.pack("<3q", 10, -5, 30)
    assert_rejected(pack(body), "ImuBatch.stamp_ns")
    body = wire_map(EX[m.ImuBatch])
    body["orientation"]["data"] = struct.pack("<12d", *([0.0, 0.0, 0.0, 1.01] * 3))
    assert_rejected(pack(body), "ImuBatch.orientation")
    # Mismatched N between arrays.
    body = wire_map(EX[m.ImuBatch])
    body["gyro"] = {"dtype": "<f8", "shape": [2, 3], "data": bytes(48)}
    assert_rejected(pack(body), "ImuBatch.gyro")


def test_limits_are_enforced_inside_nested_records() -> None:
    body = wire_map(EX[m.ObjectList])
    body["objects"] = body["objects"] * 6
    assert_rejected(pack(body), limits=Limits(max_list_length=5))
    body = wire_map(EX[m.ServiceStats])
    body["counters"] = {f"c{i}": i for i in range(6)}
    assert_rejected(pack(body), limits=Limits(max_list_length=5))
