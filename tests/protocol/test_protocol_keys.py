"""Key expressions: builders, wildcards, parser, id safety."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.support.protocol import ID_ALPHABET, ids
from vipose.protocol import ProtocolError
from vipose.protocol import keys as k

UNSAFE_IDS = [
    "", "../x", "..", "a/b", "*", "**", "$*", "a b", "é", "箱", "a?b", "a#b", "@service",
    "a\x00", "x" * 65, " a", "a\n",
]

prefixes = st.lists(ids, min_size=1, max_size=3).map("/".join)


def test_default_keys_match_the_table() -> None:
    assert k.camera_image_key("r1") == "vipose/r1/camera/image"
    assert k.camera_info_key("r1") == "vipose/r1/camera/info"
    assert k.imu_key("r1") == "vipose/r1/imu"
    assert k.objects_key("r1") == "vipose/r1/objects"
    assert k.pose_key("r1", "box") == "vipose/r1/objects/box/pose"
    assert k.init_key("r1", "box") == "vipose/r1/objects/box/init"
    assert k.reset_key("r1", "box") == "vipose/r1/objects/box/reset"
    assert k.event_key("r1", "box") == "vipose/r1/objects/box/event"
    assert k.gt_key("r1", "box") == "vipose/r1/objects/box/gt"
    assert k.stats_key("svc-1") == "vipose/@service/svc-1/stats"
    assert k.service_token_key("svc-1") == "vipose/@service/svc-1"
    assert k.imu_key("r1", prefix="lab/v2") == "lab/v2/r1/imu"


def test_wildcards() -> None:
    assert k.wildcard(k.KeyKind.CAMERA_IMAGE) == "vipose/*/camera/image"
    assert k.wildcard("imu", prefix="lab") == "lab/*/imu"
    assert k.wildcard(k.KeyKind.POSE) == "vipose/*/objects/*/pose"
    assert k.wildcard(k.KeyKind.POSE, rig="r1") == "vipose/r1/objects/*/pose"
    assert k.wildcard(k.KeyKind.INIT, obj="box") == "vipose/*/objects/box/init"
    assert k.wildcard(k.KeyKind.SERVICE) == "vipose/@service/*"
    assert k.wildcard(k.KeyKind.STATS) == "vipose/@service/*/stats"
    with pytest.raises(ProtocolError, match="rig"):
        k.wildcard(k.KeyKind.IMU, rig="a/b")
    with pytest.raises(ProtocolError, match="kind"):
        k.wildcard("images")


def test_wildcards_match_their_keys_in_zenoh() -> None:
    zenoh = pytest.importorskip("zenoh")
    for kind in k.KeyKind:
        concrete = k.build_key(
            kind,
            rig="r1" if kind not in (k.KeyKind.STATS, k.KeyKind.SERVICE) else None,
            obj="box" if kind in (k.KeyKind.POSE, k.KeyKind.INIT, k.KeyKind.RESET,
                                  k.KeyKind.REMOVE, k.KeyKind.EVENT, k.KeyKind.GT,
                                  k.KeyKind.GRAVITY_POSE) else None,
            instance="s1" if kind in (k.KeyKind.STATS, k.KeyKind.SERVICE) else None,
        )
        pattern = zenoh.KeyExpr(k.wildcard(kind))
        assert pattern.intersects(zenoh.KeyExpr(concrete)), (kind, concrete)
        # Every built key is a canonical zenoh key expression.
        assert str(zenoh.KeyExpr(concrete)) == concrete
    # Rig wildcards never reach the verbatim @service chunk.
    assert not zenoh.KeyExpr("vipose/*/camera/image").intersects(
        zenoh.KeyExpr("vipose/@service/camera/image")
    )


@settings(max_examples=80, deadline=None)
@given(rig=ids, obj=ids, instance=ids, prefix=prefixes)
def test_build_parse_round_trip(rig: str, obj: str, instance: str, prefix: str) -> None:
    cases = {
        k.KeyKind.CAMERA_IMAGE: k.camera_image_key(rig, prefix=prefix),
        k.KeyKind.CAMERA_INFO: k.camera_info_key(rig, prefix=prefix),
        k.KeyKind.IMU: k.imu_key(rig, prefix=prefix),
        k.KeyKind.OBJECTS: k.objects_key(rig, prefix=prefix),
    }
    for kind, key in cases.items():
        assert k.parse_key(key, prefix=prefix) == (kind, rig, None, None)
    for kind, fn in [
        (k.KeyKind.POSE, k.pose_key), (k.KeyKind.INIT, k.init_key),
        (k.KeyKind.RESET, k.reset_key), (k.KeyKind.REMOVE, k.remove_key),
        (k.KeyKind.EVENT, k.event_key),
        (k.KeyKind.GT, k.gt_key), (k.KeyKind.GRAVITY_POSE, k.gravity_pose_key),
    ]:
        parsed = k.parse_key(fn(rig, obj, prefix=prefix), prefix=prefix)
        assert parsed == (kind, rig, obj, None)
        assert parsed.kind is kind and parsed.rig == rig and parsed.obj == obj
    assert k.parse_key(k.stats_key(instance, prefix=prefix), prefix=prefix) == (
        k.KeyKind.STATS, None, None, instance,
    )
    assert k.parse_key(k.service_token_key(instance, prefix=prefix), prefix=prefix) == (
        k.KeyKind.SERVICE, None, None, instance,
    )


@pytest.mark.parametrize("bad", UNSAFE_IDS)
def test_unsafe_ids_are_rejected_everywhere(bad: str) -> None:
    assert not k.is_valid_id(bad)
    with pytest.raises(ProtocolError, match="rig"):
        k.imu_key(bad)
    with pytest.raises(ProtocolError, match="obj"):
        k.pose_key("r1", bad)
    with pytest.raises(ProtocolError, match="instance"):
        k.stats_key(bad)
    if bad != "@service":  # vipose/@service/imu is the liveliness key of instance "imu"
        with pytest.raises(ProtocolError):
            k.parse_key(f"vipose/{bad}/imu")
    with pytest.raises(ProtocolError):
        k.parse_key(f"vipose/r1/objects/{bad}/pose")
    with pytest.raises(ProtocolError):
        k.parse_key(f"vipose/@service/{bad}")


@pytest.mark.parametrize("bad", [None, 3, b"r1", ["r1"]])
def test_non_str_ids_are_rejected(bad: object) -> None:
    with pytest.raises(ProtocolError, match="expected a str id"):
        k.validate_id(bad, "rig")


@pytest.mark.parametrize("prefix", ["", "/vipose", "vipose/", "a//b", "a/*", "vi pose", "@x"])
def test_bad_prefixes(prefix: str) -> None:
    with pytest.raises(ProtocolError, match="prefix"):
        k.imu_key("r1", prefix=prefix)
    with pytest.raises(ProtocolError, match="prefix"):
        k.validate_prefix(prefix)


@pytest.mark.parametrize(
    "key",
    [
        "other/r1/imu",                    # wrong prefix
        "vipose",                          # prefix only
        "vipose/r1",                       # rig only
        "vipose/r1/camera",                # incomplete
        "vipose/r1/camera/depth",          # unknown leaf
        "vipose/r1/imu/extra",             # extra chunk
        "vipose/r1/objects/box",           # no leaf
        "vipose/r1/objects/box/pose/x",    # extra chunk
        "vipose/r1/objects/box/velocity",  # unknown leaf
        "vipose/*/imu",                    # wildcard is not a received key
        "vipose/r1/objects/**/pose",
        "vipose/r1/imu?at=1",              # parameters are not part of a key
        "vipose/@service",
        "vipose/@service/s1/stats/x",
        "vipose/@service/s1/status",
        "viposer/r1/imu",                  # prefix must end at a chunk boundary
    ],
)
def test_parse_rejects(key: str) -> None:
    with pytest.raises(ProtocolError):
        k.parse_key(key)


def test_parse_accepts_keyexpr_like_objects() -> None:
    class FakeKeyExpr:
        def __str__(self) -> str:
            return "vipose/r1/objects/box/pose"

    assert k.parse_key(FakeKeyExpr()) == (k.KeyKind.POSE, "r1", "box", None)


def test_build_key_checks_which_ids_a_kind_has() -> None:
    assert k.build_key("pose", rig="r", obj="o") == "vipose/r/objects/o/pose"
    with pytest.raises(ProtocolError, match="obj"):
        k.build_key(k.KeyKind.IMU, rig="r", obj="o")
    with pytest.raises(ProtocolError, match="rig"):
        k.build_key(k.KeyKind.POSE, obj="o")
    with pytest.raises(ProtocolError, match="instance"):
        k.build_key(k.KeyKind.SERVICE)


def test_pose_selector_and_at_parameter() -> None:
    assert k.pose_selector("r1", "box") == "vipose/r1/objects/box/pose"
    assert k.pose_selector("r1", "box", 123) == "vipose/r1/objects/box/pose?at=123"
    assert k.parse_at(None) is None
    assert k.parse_at("0") == 0
    assert k.parse_at(str(2**63 - 1)) == 2**63 - 1
    for bad in ["", "-1", "+1", " 1", "1.5", "1e9", "1_000", "abc", "١", str(2**63)]:
        with pytest.raises(ProtocolError, match="at"):
            k.parse_at(bad)
    for bad_at in [-1, 2**63, 1.5, True]:
        with pytest.raises(ProtocolError, match="at"):
            k.pose_selector("r1", "box", bad_at)  # type: ignore[arg-type]


def test_id_alphabet_is_the_documented_one() -> None:
    assert k.is_valid_id(ID_ALPHABET[:64])
    assert k.is_valid_id("x" * 64)
    assert k.ID_PATTERN == r"[A-Za-z0-9_-]{1,64}"


def test_module_docstring_lists_every_key_shape() -> None:
    doc = k.__doc__ or ""
    for shape in [
        "<p>/<rig>/camera/image", "<p>/<rig>/camera/info", "<p>/<rig>/imu",
        "<p>/<rig>/objects/<obj>/pose", "<p>/<rig>/objects/<obj>/init",
        "<p>/<rig>/objects/<obj>/reset", "<p>/<rig>/objects/<obj>/event",
        "<p>/<rig>/objects/<obj>/gt", "<p>/<rig>/objects`", "<p>/@service/<instance>/stats",
        "<p>/@service/<instance>`",
    ]:
        assert shape in doc, shape
