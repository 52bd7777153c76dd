"""Message construction: validation, normalisation, helpers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings

from tests.support.protocol import STRATEGIES, examples, rigid_transforms
from vipose.protocol import ProtocolError
from vipose.protocol import messages as m
from vipose.protocol.poses import quat_to_matrix

EX = examples()


def replace(msg: m.Message, **changes: object) -> m.Message:
    return dataclasses.replace(msg, **changes)


def test_strategies_and_examples_cover_every_message_type() -> None:
    assert set(STRATEGIES) == set(m.MESSAGE_TYPES)
    assert set(EX) == set(m.MESSAGE_TYPES)
    for cls in m.MESSAGE_TYPES:
        names = {f.name for f in dataclasses.fields(cls)}
        assert not names & {"v", "type"}, f"{cls.__name__} shadows the envelope"


def test_lists_become_read_only_float64_arrays() -> None:
    pose = EX[m.ObjectPose]
    assert pose.position.dtype == np.dtype("<f8") and pose.position.shape == (3,)
    assert not pose.position.flags.writeable
    with pytest.raises(ValueError):
        pose.position[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        pose.confidence = 0.1  # type: ignore[misc]
    imu = EX[m.ImuBatch]
    assert imu.stamp_ns.dtype == np.dtype("<i8") and len(imu) == 3


def test_construction_copies_writable_arrays() -> None:
    position = np.array([0.0, 0.0, 1.0])
    pose = replace(EX[m.ObjectPose], position=position)
    position[2] = 5.0
    assert pose.position[2] == 1.0


def test_numpy_scalars_are_accepted_and_normalised() -> None:
    pose = replace(EX[m.ObjectPose], stamp_ns=np.int64(7), confidence=np.float32(0.5))
    assert type(pose.stamp_ns) is int and pose.stamp_ns == 7
    assert type(pose.confidence) is float


@pytest.mark.parametrize(
    ("cls", "changes", "field", "text"),
    [
        (m.ObjectPose, {"stamp_ns": -1}, "ObjectPose.stamp_ns", "expected int in [0,"),
        (m.ObjectPose, {"stamp_ns": 1.0}, "ObjectPose.stamp_ns", "expected int, got float"),
        (m.ObjectPose, {"stamp_ns": True}, "ObjectPose.stamp_ns", "expected int, got bool"),
        (m.ObjectPose, {"rig": "a/b"}, "ObjectPose.rig", "expected an id"),
        (m.ObjectPose, {"object": ""}, "ObjectPose.object", "expected an id"),
        (m.ObjectPose, {"status": "ok"}, "ObjectPose.status", "expected one of"),
        (m.ObjectPose, {"confidence": 1.5}, "ObjectPose.confidence", "in [0.0, 1.0]"),
        (m.ObjectPose, {"confidence": float("nan")}, "ObjectPose.confidence", "finite"),
        (m.ObjectPose, {"position": [0, 0]}, "ObjectPose.position", "shape (3,)"),
        (m.ObjectPose, {"position": [0, 0, np.inf]}, "ObjectPose.position", "finite"),
        (m.ObjectPose, {"position": ["a", "b", "c"]}, "ObjectPose.position", "dtype"),
        (m.ObjectPose, {"position": None}, "ObjectPose.position", "expected an array"),
        (m.ObjectPose, {"orientation": [0, 0, 0, 2]}, "ObjectPose.orientation", "unit"),
        (m.ObjectPose, {"orientation": [0, 0, 0, 0]}, "ObjectPose.orientation", "unit"),
        (m.ObjectPose, {"frame_id": 3}, "ObjectPose.frame_id", "expected str"),
        (m.ImuBatch, {"stamp_ns": [1.5, 2, 3]}, "ImuBatch.stamp_ns", "dtype <i8"),
        (m.ImuBatch, {"stamp_ns": [-1, 2, 3]}, "ImuBatch.stamp_ns", "stamps >= 0"),
        (m.ImuBatch, {"accel": [[0, 0, 9.8]] * 2}, "ImuBatch.accel", "N=3"),
        (m.ImuBatch, {"gyro": [[0, 0]] * 3}, "ImuBatch.gyro", "shape (N, 3)"),
        (m.ImuBatch, {"orientation": [[0, 0, 0, 1.1]] * 3}, "ImuBatch.orientation", "unit"),
        (
            m.ImuBatch,
            {"stamp_ns": [], "accel": np.zeros((0, 3)), "gyro": np.zeros((0, 3)),
             "orientation": np.zeros((0, 4))},
            "ImuBatch.stamp_ns",
            "at least one",
        ),
        (m.CameraImage, {"data": bytes(35)}, "CameraImage.data", "expected 36 bytes"),
        (m.CameraImage, {"encoding": "yuv"}, "CameraImage.encoding", "expected one of"),
        (m.CameraImage, {"width": 0}, "CameraImage.width", "in [1, 65535]"),
        (m.CameraImage, {"encoding": "jpeg"}, "CameraImage.data", "jpeg signature"),
        (m.CameraImage, {"encoding": "png", "data": b"\xff\xd8\xff"}, "CameraImage.data", "png"),
        (m.CameraImage, {"data": "x" * 36}, "CameraImage.data", "expected bytes"),
        (m.CameraInfo, {"K": np.eye(3) * 2}, "CameraInfo.K", "last row"),
        (m.CameraInfo, {"K": np.diag([-1.0, 1.0, 1.0])}, "CameraInfo.K", "fx > 0"),
        (m.CameraInfo, {"D": [0.0] * 4}, "CameraInfo.D", "expected 5 coefficients"),
        (m.CameraInfo, {"distortion_model": "fisheye"}, "CameraInfo.distortion_model", "one of"),
        (m.CameraInfo, {"T_cam_imu": np.eye(4) * 2}, "CameraInfo.T_cam_imu", "last row"),
        (m.CameraInfo, {"T_cam_imu": np.diag([1.0, 1, -1, 1])}, "CameraInfo.T_cam_imu", "det"),
        (m.InitRequest, {"catalogue": "ycb_box"}, "InitRequest.mesh_bytes", "both"),
        (
            m.InitRequest,
            {"mesh_bytes": None, "mesh_format": None},
            "InitRequest.mesh_bytes",
            "neither",
        ),
        (m.InitRequest, {"mesh_format": None}, "InitRequest.mesh_format", "mesh_format"),
        (m.InitRequest, {"mesh_format": "fbx"}, "InitRequest.mesh_format", "one of"),
        (m.InitRequest, {"mesh_scale": 0.0}, "InitRequest.mesh_scale", "> 0"),
        (m.InitRequest, {"mesh_bytes": b""}, "InitRequest.mesh_bytes", "non-empty"),
        (m.InitRequest, {"model": "../net"}, "InitRequest.model", "expected an id"),
        (m.InitRequest, {"colour": [1.2, 0, 0]}, "InitRequest.colour", "in [0, 1]"),
        (m.InitRequest, {"colour": [255, 128, 0]}, "InitRequest.colour", "/ 255"),
        (m.InitRequest, {"colour": [-0.1, 0, 0]}, "InitRequest.colour", "in [0, 1]"),
        (m.InitRequest, {"colour": [0.5, 0.5]}, "InitRequest.colour", "shape (3,)"),
        (m.InitRequest, {"colour": [0.5, 0.5, np.nan]}, "InitRequest.colour", "finite"),
        (m.InitRequest, {"colour": "red"}, "InitRequest.colour", "expected an array"),
        (m.Reply, {"ok": False}, "Reply.error", "exactly when ok"),
        (m.Reply, {"error": "boom"}, "Reply.error", "exactly when ok"),
        (m.Reply, {"ok": 1}, "Reply.ok", "expected bool"),
        (m.Reply, {"details": {"a b": 1}}, "Reply.details key", "expected an id"),
        (m.Reply, {"details": {"x": [1, 2]}}, "Reply.details.x", "expected None, bool"),
        (m.Reply, {"details": {"x": float("inf")}}, "Reply.details.x", "finite"),
        (m.ErrorReply, {"code": "oops"}, "ErrorReply.code", "one of"),
        (m.ErrorReply, {"message": ""}, "ErrorReply.message", "non-empty"),
        (m.ObjectEvent, {"event": "found"}, "ObjectEvent.event", "one of"),
        (m.GroundTruth, {"visible_fraction": -0.1}, "GroundTruth.visible_fraction", "in [0.0"),
        (m.ServiceStats, {"counters": {"frames": -1}}, "ServiceStats.counters.frames", "in [0,"),
        (m.ServiceStats, {"counters": [1]}, "ServiceStats.counters", "expected a map"),
        (
            m.ServiceStats,
            {"latencies": {"step": {"p50": -1.0}}},
            "ServiceStats.latencies.step.p50",
            "in [0.0",
        ),
    ],
)
def test_invalid_fields_raise_protocol_error_naming_the_field(
    cls: type[m.Message], changes: dict[str, object], field: str, text: str
) -> None:
    with pytest.raises(ProtocolError) as info:
        replace(EX[cls], **changes)
    assert info.value.field == field, str(info.value)
    assert text in str(info.value)
    assert str(info.value).startswith(field + ": ")


def test_object_list_rejects_duplicates_and_non_records() -> None:
    box = m.ObjectStatus(object="box", status="tracking", stamp_ns=1)
    with pytest.raises(ProtocolError, match=r"duplicates \['box'\]"):
        m.ObjectList(rig="r", objects=[box, box])
    with pytest.raises(ProtocolError, match=r"ObjectList.objects\[0\]"):
        m.ObjectList(rig="r", objects=[{"object": "box", "status": "lost"}])  # type: ignore[list-item]


def test_equality_is_exact_and_typed() -> None:
    pose = EX[m.ObjectPose]
    assert pose == replace(pose)
    assert pose != replace(pose, position=[0.0, 0.0, 0.5 + 1e-12])
    assert pose != EX[m.GroundTruth]
    with pytest.raises(TypeError):
        hash(pose)


def test_raw_pixels_view() -> None:
    data = bytes(range(36))
    img = replace(EX[m.CameraImage], data=data)
    px = img.pixels()
    assert px.shape == (3, 4, 3) and px.dtype == np.uint8 and not px.flags.writeable
    assert px[0, 1].tolist() == [3, 4, 5]  # row-major, 3 bytes per pixel
    jpeg = replace(img, encoding="jpeg", data=b"\xff\xd8\xff\xe0")
    with pytest.raises(ProtocolError, match="raw encoding"):
        jpeg.pixels()


def test_repr_abbreviates_bytes() -> None:
    img = m.CameraImage(
        stamp_ns=1, frame_id="c", encoding="rgb8", width=64, height=64, data=bytes(64 * 64 * 3)
    )
    assert "data=<12288 bytes>" in repr(img)


@settings(max_examples=40, deadline=None)
@given(T=rigid_transforms())
def test_pose_matrix_round_trip(T: np.ndarray) -> None:
    pose = m.ObjectPose.from_matrix(
        T, rig="r", object="o", stamp_ns=5, frame_id="cam", status="tracking", confidence=1.0
    )
    np.testing.assert_allclose(pose.matrix(), T, atol=1e-9)
    assert pose.matrix().dtype == np.float64


def test_pose_convention_is_object_to_camera() -> None:
    # 90 degrees about z, object 0.5 m in front of the camera: x_cam = R x_obj + t.
    q = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]
    pose = replace(EX[m.ObjectPose], position=[0.0, 0.0, 0.5], orientation=q)
    x_obj = np.array([0.1, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(pose.matrix() @ x_obj, [0.0, 0.1, 0.5, 1.0], atol=1e-12)
    np.testing.assert_allclose(pose.matrix()[:3, :3], quat_to_matrix(q))
    np.testing.assert_allclose(EX[m.GroundTruth].matrix(), pose.matrix())
    np.testing.assert_allclose(EX[m.InitRequest].matrix(), pose.matrix())


@pytest.mark.parametrize(
    "T",
    [np.eye(3), np.diag([2.0, 1.0, 1.0, 1.0]), np.full((4, 4), np.nan), "eye"],
)
def test_from_matrix_rejects_non_rigid(T: object) -> None:
    with pytest.raises(ProtocolError, match="from_matrix.T_co"):
        m.ObjectPose.from_matrix(T, rig="r", object="o", stamp_ns=0, frame_id="c")
