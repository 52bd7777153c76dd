"""Codec: round trips, hand-checked bytes, envelope, limits, speed."""

from __future__ import annotations

import struct
import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from tests.support.protocol import STRATEGIES, examples
from vipose.protocol import DEFAULT_LIMITS, Limits, ProtocolError, decode, encode
from vipose.protocol import messages as m
from vipose.protocol.codec import MESSAGE_REGISTRY, message_type, unknown_fields

EX = examples()


def wire_map(msg: m.Message) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def assert_round_trip(msg: m.Message) -> None:
    data = encode(msg)
    back = decode(data, type(msg))
    assert type(back) is type(msg)
    assert back == msg
    # Byte-identical re-encoding: every array, float and string came back exactly.
    assert encode(back) == data


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
def test_round_trip_property(cls: type[m.Message]) -> None:
    @settings(
        max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow]
    )
    @given(msg=STRATEGIES[cls])
    def check(msg: m.Message) -> None:
        assert_round_trip(msg)

    check()


@pytest.mark.parametrize("cls", list(EX), ids=lambda c: c.__name__)
def test_round_trip_examples(cls: type[m.Message]) -> None:
    assert_round_trip(EX[cls])


def test_registry_is_every_message_type() -> None:
    assert set(MESSAGE_REGISTRY.values()) == set(m.MESSAGE_TYPES)
    assert message_type("ObjectPose") is m.ObjectPose
    with pytest.raises(ProtocolError, match="unknown message type 'Nope'"):
        message_type("Nope")


def test_hand_checked_error_reply_bytes() -> None:
    msg = m.ErrorReply(code="not_found", message="x")
    expected = (
        b"\x84"  # fixmap, 4 entries
        + b"\xa1v" + b"\x01"  # "v": 1
        + b"\xa4type" + b"\xaaErrorReply"  # "type": "ErrorReply"
        + b"\xa4code" + b"\xa9not_found"
        + b"\xa7message" + b"\xa1x"
    )
    assert encode(msg) == expected
    assert decode(expected) == msg


def test_hand_checked_array_encoding() -> None:
    pose = m.ObjectPose(
        rig="r", object="o", stamp_ns=7, frame_id="c", position=[0.0, 0.0, 0.5],
        orientation=[0.0, 0.0, 0.0, 1.0], status="lost", confidence=0.25,
    )
    data = encode(pose)
    # position: {"dtype": "<f8", "shape": [3], "data": bin8(24)} with 0.5 as <f8 last.
    position = (
        b"\xa8position\x83"
        + b"\xa5dtype\xa3<f8"
        + b"\xa5shape\x91\x03"
        + b"\xa4data\xc4\x18" + bytes(16) + struct.pack("<d", 0.5)
    )
    assert position in data
    assert b"\xa8stamp_ns\x07" in data
    assert b"\xaaconfidence\xcb" + struct.pack(">d", 0.25) in data  # msgpack float64 is BE
    assert wire_map(pose)["orientation"] == {
        "dtype": "<f8", "shape": [4], "data": struct.pack("<4d", 0, 0, 0, 1)
    }


def test_decoded_arrays_are_read_only_views() -> None:
    imu = decode(encode(EX[m.ImuBatch]), m.ImuBatch)
    assert not imu.accel.flags.writeable
    assert imu.accel.dtype == np.dtype("<f8") and imu.accel.shape == (3, 3)
    assert imu.stamp_ns.tolist() == [10, 20, 30]


def test_expected_type() -> None:
    data = encode(EX[m.ObjectPose])
    assert decode(data, (m.ObjectPose, m.GroundTruth)) == EX[m.ObjectPose]
    with pytest.raises(ProtocolError, match="expected a InitRequest payload, got ObjectPose"):
        decode(data, m.InitRequest)
    with pytest.raises(ProtocolError, match="expected a GroundTruth or Reply payload"):
        decode(data, (m.GroundTruth, m.Reply))


def test_decode_accepts_bytearray_and_memoryview() -> None:
    data = encode(EX[m.Reply])
    assert decode(bytearray(data)) == EX[m.Reply]
    assert decode(memoryview(data)) == EX[m.Reply]


def test_encode_rejects_non_messages_and_oversize() -> None:
    with pytest.raises(TypeError):
        encode({"v": 1})  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        encode(m.ObjectStatus(object="a", status="lost"))  # a record, not a message
    with pytest.raises(ProtocolError, match="max_payload_bytes=100"):
        encode(EX[m.CameraInfo], limits=Limits(max_payload_bytes=100))


@pytest.mark.parametrize(
    ("envelope", "text"),
    [
        ({"type": "ErrorReply"}, "expected int schema version, got None"),
        ({"v": 2, "type": "ErrorReply"}, "unsupported schema version 2, this build reads 1"),
        ({"v": "1", "type": "ErrorReply"}, "expected int schema version"),
        ({"v": True, "type": "ErrorReply"}, "expected int schema version"),
        ({"v": 1}, "expected str message type, got None"),
        ({"v": 1, "type": "Pose"}, "unknown message type 'Pose'"),
        ({"v": 1, "type": "ObjectStatus"}, "unknown message type 'ObjectStatus'"),
        ({"v": 1, "type": b"ErrorReply"}, "expected str message type"),
    ],
)
def test_bad_envelope(envelope: dict, text: str) -> None:
    body = {**envelope, "code": "internal", "message": "m"}
    with pytest.raises(ProtocolError, match=text):
        decode(pack(body))


def test_a_required_field_left_out_is_refused() -> None:
    body = wire_map(EX[m.ObjectPose])
    del body["confidence"]
    with pytest.raises(ProtocolError, match=r"ObjectPose: missing fields \['confidence'\]"):
        decode(pack(body))
    body = wire_map(EX[m.ObjectList])
    del body["objects"][0]["status"]
    with pytest.raises(ProtocolError, match=r"ObjectList.objects\[0\]: missing fields"):
        decode(pack(body))


def test_a_defaulted_field_left_out_gets_its_default() -> None:
    # An init by catalogue name written from the docs: no mesh_bytes, mesh_format,
    # mesh_scale or model.
    body = {"v": 1, "type": "InitRequest", "object": "mug", "stamp_ns": 5,
            "position": {"dtype": "<f8", "shape": [3], "data": struct.pack("<3d", 0, 0, 0.5)},
            "orientation": {"dtype": "<f8", "shape": [4], "data": struct.pack("<4d", 0, 0, 0, 1)},
            "catalogue": "mug"}
    init = decode(pack(body), m.InitRequest)
    assert (init.mesh_bytes, init.mesh_format, init.mesh_scale, init.model, init.colour) == (
        None, None, 1.0, None, None)
    assert decode(pack({"v": 1, "type": "Reply", "ok": True}), m.Reply) == m.Reply(ok=True)
    info = wire_map(EX[m.CameraInfo])
    del info["T_cam_imu"]
    assert decode(pack(info), m.CameraInfo).T_cam_imu is None
    listing = decode(pack({"v": 1, "type": "ObjectList", "rig": "r",
                           "objects": [{"object": "a", "status": "lost"}]}), m.ObjectList)
    assert listing.objects == (m.ObjectStatus(object="a", status="lost", stamp_ns=None),)


def test_an_unknown_field_is_ignored_and_counted() -> None:
    before = unknown_fields()
    body = wire_map(EX[m.ObjectPose])
    body["speed"] = 1.0
    body["service"] = {"instance": "a", "nested": [1, 2]}
    assert decode(pack(body), m.ObjectPose) == EX[m.ObjectPose]
    body = wire_map(EX[m.ObjectList])
    for item in body["objects"]:
        item["extra"] = 1
    assert decode(pack(body)) == EX[m.ObjectList]
    after = unknown_fields()

    def grew(path: str) -> int:
        return after.get(path, 0) - before.get(path, 0)

    assert grew("ObjectPose.speed") == 1 and grew("ObjectPose.service") == 1
    assert grew("ObjectList.objects[].extra") == len(body["objects"])


def test_unknown_fields_never_excuse_a_bad_known_one() -> None:
    body = wire_map(EX[m.ObjectPose])
    body["extra"] = 1
    body["position"]["dtype"] = "<f4"
    with pytest.raises(ProtocolError, match="ObjectPose.position.dtype"):
        decode(pack(body))
    body = wire_map(EX[m.ObjectPose])
    body["confidence"] = None  # present: checked, even though a default would not apply
    with pytest.raises(ProtocolError, match="ObjectPose.confidence"):
        decode(pack(body))


def test_unknown_field_count_is_bounded() -> None:
    from vipose.protocol.fields import UnknownFields

    counter = UnknownFields(max_paths=2)
    counter.add("A", ["x", "y", "z", "x" * 100])
    counter.add("B[3]", ["q"])
    assert counter.snapshot() == {"A.x": 1, "A.y": 1, "<other>": 3}
    assert counter.total() == 5


def test_optional_fields_travel_as_nil() -> None:
    body = wire_map(EX[m.ObjectList])
    assert body["objects"][1]["stamp_ns"] is None
    init = wire_map(EX[m.InitRequest])
    assert init["catalogue"] is None and init["model"] is None


def test_init_colour_on_the_wire() -> None:
    # Written from docs/protocol.md: sRGB orange, 8-bit (255, 128, 0) / 255, as an
    # array map of three little-endian float64.
    body = {"v": 1, "type": "InitRequest", "object": "mug", "stamp_ns": 5,
            "position": {"dtype": "<f8", "shape": [3], "data": struct.pack("<3d", 0, 0, 0.5)},
            "orientation": {"dtype": "<f8", "shape": [4], "data": struct.pack("<4d", 0, 0, 0, 1)},
            "catalogue": "mug",
            "colour": {"dtype": "<f8", "shape": [3], "data": struct.pack("<3d", 1, 128 / 255, 0)}}
    init = decode(pack(body), m.InitRequest)
    assert init.colour.tolist() == [1.0, 128 / 255, 0.0]
    assert wire_map(init)["colour"] == body["colour"]
    assert_round_trip(init)
    for bad in ([1.0, 2.0, 0.0], [255.0, 128.0, 0.0]):
        body["colour"]["data"] = struct.pack("<3d", *bad)
        with pytest.raises(ProtocolError, match=r"InitRequest.colour: expected sRGB values"):
            decode(pack(body))
    body["colour"] = {"dtype": "<f8", "shape": [4], "data": struct.pack("<4d", 1, 1, 1, 1)}
    with pytest.raises(ProtocolError, match="InitRequest.colour"):
        decode(pack(body))
    body["colour"] = [1.0, 0.5, 0.0]  # a bare list is not an array map
    with pytest.raises(ProtocolError, match="InitRequest.colour"):
        decode(pack(body))


# --- limits ---------------------------------------------------------------------------


def test_payload_size_limit() -> None:
    data = encode(EX[m.CameraInfo])
    with pytest.raises(ProtocolError, match=r"payload: \d+ bytes exceed max_payload_bytes=64"):
        decode(data, limits=Limits(max_payload_bytes=64))


def test_string_length_limit() -> None:
    msg = m.ObjectEvent(rig="r", object="o", stamp_ns=1, event="lost", reason="x" * 5000)
    with pytest.raises(ProtocolError, match="max_str_len"):
        decode(encode(msg))
    assert decode(encode(msg), limits=Limits(max_string_length=5000)) == msg


def test_list_length_limit() -> None:
    items = [m.ObjectStatus(object=f"o{i}", status="lost") for i in range(20)]
    data = encode(m.ObjectList(rig="r", objects=items))
    with pytest.raises(ProtocolError):
        decode(data, limits=Limits(max_list_length=10))
    assert len(decode(data, m.ObjectList).objects) == 20


def test_array_element_limit() -> None:
    n = 100
    imu = m.ImuBatch(
        frame_id="imu", stamp_ns=np.arange(n), accel=np.zeros((n, 3)), gyro=np.zeros((n, 3)),
        orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
    )
    with pytest.raises(ProtocolError, match="ImuBatch.accel.shape: 300 elements exceed"):
        decode(encode(imu), limits=Limits(max_array_elements=200))
    with pytest.raises(ProtocolError, match="100 samples exceed max_imu_samples=50"):
        decode(encode(imu), limits=Limits(max_imu_samples=50))
    assert len(decode(encode(imu), m.ImuBatch)) == n


def test_huge_declared_shape_is_rejected_before_allocating() -> None:
    body = wire_map(EX[m.ImuBatch])
    body["accel"]["shape"] = [2**40, 3]
    with pytest.raises(ProtocolError, match="exceeds max_array_elements"):
        decode(pack(body))


def test_limits_must_be_positive_ints() -> None:
    with pytest.raises(ProtocolError, match="Limits.max_list_length"):
        Limits(max_list_length=0)
    with pytest.raises(ProtocolError, match="Limits.max_payload_bytes"):
        Limits(max_payload_bytes=1.5)  # type: ignore[arg-type]
    assert DEFAULT_LIMITS.max_payload_bytes == 64 * 1024 * 1024


# --- speed ------------------------------------------------------------------------------


def _best_seconds(fn, repeat: int = 30) -> float:
    """The fastest of ``repeat`` calls: a loaded host (other jobs, preemption) slows
    some calls, not the best one, so a bound on it does not flake; for timings, see
    the benchmarks (bench/)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def test_image_decode_is_fast() -> None:
    rng = np.random.default_rng(0)
    jpeg = m.CameraImage(
        stamp_ns=1, frame_id="cam", encoding="jpeg", width=640, height=480,
        data=b"\xff\xd8\xff" + rng.bytes(70_000),
    )
    raw = m.CameraImage(
        stamp_ns=1, frame_id="cam", encoding="rgb8", width=640, height=480,
        data=rng.bytes(640 * 480 * 3),
    )
    for msg, budget in ((jpeg, 0.5e-3), (raw, 2e-3)):
        data = encode(msg)
        # A sanity bound, not a benchmark: ~10-20x the measured times (tens of
        # microseconds), far below a per-pixel copy or a decode of the image.
        assert _best_seconds(lambda d=data: decode(d, m.CameraImage)) < budget
    imu = m.ImuBatch(
        frame_id="imu", stamp_ns=np.arange(200), accel=rng.normal(size=(200, 3)),
        gyro=rng.normal(size=(200, 3)), orientation=np.tile([0.0, 0.0, 0.0, 1.0], (200, 1)),
    )
    data = encode(imu)
    assert _best_seconds(lambda: decode(data, m.ImuBatch)) < 1e-3
