"""Hypothesis strategies producing valid vipose messages (shared by the protocol tests:
``from tests.support.protocol import ...``)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vipose.protocol import messages as m
from vipose.protocol.poses import quat_to_matrix

ID_ALPHABET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-"

ids = st.text(alphabet=ID_ALPHABET, min_size=1, max_size=64)
stamps = st.integers(min_value=0, max_value=2**63 - 1)
frame_ids = st.text(max_size=24)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
bounded = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
unit_interval = st.floats(min_value=0.0, max_value=1.0)


@st.composite
def unit_quaternions(draw: st.DrawFn, n: int | None = None) -> np.ndarray:
    shape = (4,) if n is None else (n, 4)
    q = draw(hnp.arrays(np.float64, shape, elements=st.floats(-1.0, 1.0)))
    q = q.reshape(-1, 4)
    # Degenerate draws (near zero) are replaced: their normalisation is ill-conditioned.
    norms = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norms < 0.1, np.array([0.0, 0.0, 0.0, 1.0]), q / np.maximum(norms, 0.1))
    return q.reshape(shape)


positions = hnp.arrays(np.float64, (3,), elements=bounded)


@st.composite
def rigid_transforms(draw: st.DrawFn) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(draw(unit_quaternions()))
    T[:3, 3] = draw(positions)
    return T


@st.composite
def camera_images(draw: st.DrawFn) -> m.CameraImage:
    encoding = draw(st.sampled_from(m.IMAGE_ENCODINGS))
    w, h = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    if encoding in ("rgb8", "bgr8"):
        data = draw(st.binary(min_size=w * h * 3, max_size=w * h * 3))
    else:
        magic = b"\xff\xd8\xff" if encoding == "jpeg" else b"\x89PNG\r\n\x1a\n"
        data = magic + draw(st.binary(max_size=64))
    return m.CameraImage(
        stamp_ns=draw(stamps), frame_id=draw(frame_ids), encoding=encoding,
        width=w, height=h, data=data,
    )


@st.composite
def camera_infos(draw: st.DrawFn) -> m.CameraInfo:
    focal = st.floats(1e-3, 1e5)
    K = np.array(
        [
            [draw(focal), draw(bounded), draw(bounded)],
            [0.0, draw(focal), draw(bounded)],
            [0.0, 0.0, 1.0],
        ]
    )
    model = draw(st.sampled_from(sorted(m.DISTORTION_MODELS)))
    D = draw(hnp.arrays(np.float64, (m.DISTORTION_MODELS[model],), elements=bounded))
    return m.CameraInfo(
        stamp_ns=draw(stamps), frame_id=draw(frame_ids),
        width=draw(st.integers(1, 65535)), height=draw(st.integers(1, 65535)),
        K=K, distortion_model=model, D=D,
        T_cam_imu=draw(st.none() | rigid_transforms()),
    )


@st.composite
def imu_batches(draw: st.DrawFn) -> m.ImuBatch:
    n = draw(st.integers(1, 16))
    return m.ImuBatch(
        frame_id=draw(frame_ids),
        stamp_ns=draw(hnp.arrays(np.int64, (n,), elements=stamps)),
        accel=draw(hnp.arrays(np.float64, (n, 3), elements=finite)),
        gyro=draw(hnp.arrays(np.float64, (n, 3), elements=finite)),
        orientation=draw(unit_quaternions(n)),
    )


@st.composite
def object_poses(draw: st.DrawFn) -> m.ObjectPose:
    return m.ObjectPose(
        rig=draw(ids), object=draw(ids), stamp_ns=draw(stamps), frame_id=draw(frame_ids),
        position=draw(hnp.arrays(np.float64, (3,), elements=finite)),
        orientation=draw(unit_quaternions()),
        status=draw(st.sampled_from(m.POSE_STATUSES)), confidence=draw(unit_interval),
    )


@st.composite
def init_requests(draw: st.DrawFn) -> m.InitRequest:
    inline = draw(st.booleans())
    return m.InitRequest(
        object=draw(ids), stamp_ns=draw(stamps), position=draw(positions),
        orientation=draw(unit_quaternions()),
        mesh_bytes=draw(st.binary(min_size=1, max_size=200)) if inline else None,
        mesh_format=draw(st.sampled_from(m.MESH_FORMATS)) if inline else None,
        catalogue=None if inline else draw(ids),
        mesh_scale=draw(st.floats(1e-6, 1e6)),
        model=draw(st.none() | ids),
        colour=draw(st.none() | st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3)),
    )


@st.composite
def reset_requests(draw: st.DrawFn) -> m.ResetRequest:
    return m.ResetRequest(
        object=draw(ids), stamp_ns=draw(stamps), position=draw(positions),
        orientation=draw(unit_quaternions()),
    )


@st.composite
def remove_requests(draw: st.DrawFn) -> m.RemoveRequest:
    return m.RemoveRequest(object=draw(ids), reason=draw(st.text(max_size=40)))


scalars = (
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | finite | st.text(max_size=20)
)


@st.composite
def replies(draw: st.DrawFn) -> m.Reply:
    ok = draw(st.booleans())
    return m.Reply(
        ok=ok,
        error=None if ok else draw(st.text(min_size=1, max_size=40)),
        details=draw(st.dictionaries(ids, scalars, max_size=5)),
    )


@st.composite
def error_replies(draw: st.DrawFn) -> m.ErrorReply:
    return m.ErrorReply(
        code=draw(st.sampled_from(m.ERROR_CODES)), message=draw(st.text(min_size=1, max_size=40))
    )


object_statuses = st.builds(
    m.ObjectStatus,
    object=ids,
    status=st.sampled_from(m.POSE_STATUSES),
    stamp_ns=st.none() | stamps,
)


@st.composite
def object_lists(draw: st.DrawFn) -> m.ObjectList:
    items = draw(st.lists(object_statuses, max_size=6, unique_by=lambda o: o.object))
    return m.ObjectList(rig=draw(ids), objects=items)


@st.composite
def object_events(draw: st.DrawFn) -> m.ObjectEvent:
    return m.ObjectEvent(
        rig=draw(ids), object=draw(ids), stamp_ns=draw(stamps),
        event=draw(st.sampled_from(m.EVENT_KINDS)), reason=draw(st.text(max_size=40)),
    )


@st.composite
def ground_truths(draw: st.DrawFn) -> m.GroundTruth:
    return m.GroundTruth(
        rig=draw(ids), object=draw(ids), stamp_ns=draw(stamps), frame_id=draw(frame_ids),
        position=draw(positions), orientation=draw(unit_quaternions()),
        visible_fraction=draw(unit_interval),
    )


@st.composite
def service_stats(draw: st.DrawFn) -> m.ServiceStats:
    nonneg = st.floats(0.0, 1e3)
    return m.ServiceStats(
        instance=draw(ids), stamp_ns=draw(stamps),
        counters=draw(st.dictionaries(ids, st.integers(0, 2**63 - 1), max_size=5)),
        latencies=draw(
            st.dictionaries(ids, st.dictionaries(ids, nonneg, max_size=4), max_size=4)
        ),
    )


STRATEGIES = {
    m.CameraImage: camera_images(),
    m.CameraInfo: camera_infos(),
    m.ImuBatch: imu_batches(),
    m.ObjectPose: object_poses(),
    m.InitRequest: init_requests(),
    m.ResetRequest: reset_requests(),
    m.RemoveRequest: remove_requests(),
    m.Reply: replies(),
    m.ErrorReply: error_replies(),
    m.ObjectList: object_lists(),
    m.ObjectEvent: object_events(),
    m.GroundTruth: ground_truths(),
    m.ServiceStats: service_stats(),
}
"""One strategy per message type; a test checks it covers MESSAGE_TYPES."""

any_message = st.one_of(*STRATEGIES.values())


def examples() -> dict[type[m.Message], m.Message]:
    """One small, hand-written valid instance per message type."""
    q = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.03]
    return {
        m.CameraImage: m.CameraImage(
            stamp_ns=1_000, frame_id="cam", encoding="rgb8", width=4, height=3, data=bytes(36)
        ),
        m.CameraInfo: m.CameraInfo(
            stamp_ns=0, frame_id="cam", width=640, height=480,
            K=[[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]],
            distortion_model="plumb_bob", D=[0.1, -0.2, 0.0, 0.0, 0.01], T_cam_imu=T,
        ),
        m.ImuBatch: m.ImuBatch(
            frame_id="imu", stamp_ns=[10, 20, 30],
            accel=[[0.0, 0.0, 9.81]] * 3, gyro=[[0.01, 0.0, 0.0]] * 3, orientation=[q] * 3,
        ),
        m.ObjectPose: m.ObjectPose(
            rig="drone1", object="box", stamp_ns=42, frame_id="cam", position=[0.0, 0.0, 0.5],
            orientation=q, status="tracking", confidence=0.75,
        ),
        m.InitRequest: m.InitRequest(
            object="box", stamp_ns=42, position=[0.0, 0.0, 0.5], orientation=q,
            mesh_bytes=b"solid box\nendsolid box\n", mesh_format="stl", mesh_scale=0.001,
            colour=[1.0, 0.5, 0.0],
        ),
        m.ResetRequest: m.ResetRequest(
            object="box", stamp_ns=43, position=[0.0, 0.1, 0.5], orientation=q
        ),
        m.RemoveRequest: m.RemoveRequest(object="box", reason="left the table"),
        m.Reply: m.Reply(ok=True, details={"mesh_faces": 12, "hash": "ab12"}),
        m.ErrorReply: m.ErrorReply(code="not_found", message="no object 'mug' on rig 'r1'"),
        m.ObjectList: m.ObjectList(
            rig="drone1",
            objects=[
                m.ObjectStatus(object="box", status="tracking", stamp_ns=42),
                m.ObjectStatus(object="mug", status="uninitialised"),
            ],
        ),
        m.ObjectEvent: m.ObjectEvent(
            rig="drone1", object="box", stamp_ns=44, event="lost", reason="mean motion 12 deg"
        ),
        m.GroundTruth: m.GroundTruth(
            rig="drone1", object="box", stamp_ns=42, frame_id="cam", position=[0.0, 0.0, 0.5],
            orientation=q, visible_fraction=0.9,
        ),
        m.ServiceStats: m.ServiceStats(
            instance="svc-1", stamp_ns=1_700_000_000_000_000_000,
            counters={"frames_in": 100, "frames_dropped": 2},
            latencies={"step": {"p50": 0.012, "p99": 0.031}},
        ),
    }
