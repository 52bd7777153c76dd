"""``vipose-view``: Zenoh -> Foxglove WebSocket bridge (clients/view.py, view_cli.py).

The end-to-end test runs a publisher session (listening on a loopback
endpoint, scouting off), the view in-process (connecting to it, WebSocket
server on a free port) and a WebSocket client speaking the Foxglove protocol:
it checks the advertised topics and schemas, subscribes, and compares the
received message bytes with the Foxglove messages built from what was published
(the JPEG passes through untouched; the pose is T_co in the camera frame).
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time

import numpy as np
import pytest
import zenoh

from tests.support.clients import FRAME_NS, T0, free_port, wait_for

foxglove = pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
cv2 = pytest.importorskip("cv2")

from foxglove.messages import (  # noqa: E402  (after the skips)
    CompressedImage,
    Pose,
    PoseInFrame,
    Quaternion,
    Timestamp,
    Vector3,
)

from vipose.clients import view as view_mod  # noqa: E402
from vipose.clients import view_cli  # noqa: E402
from vipose.protocol import CameraImage, CameraInfo, ObjectPose, codec  # noqa: E402
from vipose.protocol.keys import camera_image_key, camera_info_key, pose_key  # noqa: E402
from vipose.protocol.session_options import make_zenoh_config  # noqa: E402

RIG = "rig0"
CAM = "rig0_camera"
# Foxglove WebSocket subprotocols: the SDK's current one first, the classic one after.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])
# An ASCII STL triangle: a mesh file that passes through as model/stl.
STL = b"solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 0.1 0 0\n" \
      b"vertex 0 0.1 0\nendloop\nendfacet\nendsolid t\n"


def _ts(stamp_ns: int) -> Timestamp:
    return Timestamp(*divmod(stamp_ns, 1_000_000_000))


def _jpegs(n: int) -> list[bytes]:
    out = []
    for i in range(n):
        img = np.zeros((48, 64, 3), np.uint8)
        img[10:30, 5 + 5 * i : 25 + 5 * i] = (0, 0, 255)
        ok, buf = cv2.imencode(".jpg", img)
        assert ok
        out.append(buf.tobytes())
    return out


def _pose(obj: str, i: int) -> ObjectPose:
    return ObjectPose(rig=RIG, object=obj, stamp_ns=T0 + i * FRAME_NS, frame_id=CAM,
                      position=np.array([0.01 * i, -0.02, 0.5]),
                      orientation=np.array([0.0, 0.0, np.sin(0.05 * i), np.cos(0.05 * i)]),
                      status="tracking", confidence=0.9)


def _fox_pose(p: ObjectPose) -> bytes:
    return PoseInFrame(timestamp=_ts(p.stamp_ns), frame_id=p.frame_id, pose=Pose(
        position=Vector3(x=float(p.position[0]), y=float(p.position[1]),
                         z=float(p.position[2])),
        orientation=Quaternion(x=float(p.orientation[0]), y=float(p.orientation[1]),
                               z=float(p.orientation[2]), w=float(p.orientation[3])))).encode()


class Publisher:
    """Puts a CameraInfo, JPEG frames, poses of ``box`` and ``mug`` and one bad pose
    payload, round after round (every 50 ms) until stopped, so the test does not
    depend on when the view's session links up."""

    def __init__(self, session: zenoh.Session, n_frames: int = 4) -> None:
        self.session, self.jpegs = session, _jpegs(n_frames)
        self.info = CameraInfo(stamp_ns=T0, frame_id=CAM, width=64, height=48, K=K,
                               distortion_model="plumb_bob", D=np.zeros(5))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def frames(self) -> list[CameraImage]:
        return [CameraImage(stamp_ns=T0 + i * FRAME_NS, frame_id=CAM, encoding="jpeg",
                            width=64, height=48, data=d) for i, d in enumerate(self.jpegs)]

    def _run(self) -> None:
        s = self.session
        while not self.stop.is_set():
            s.put(camera_info_key(RIG), codec.encode(self.info))
            s.put(pose_key(RIG, "box"), b"\x00not msgpack")  # counted, never a crash
            for i, frame in enumerate(self.frames()):
                s.put(camera_image_key(RIG), codec.encode(frame))
                for obj in ("box", "mug"):
                    s.put(pose_key(RIG, obj), codec.encode(_pose(obj, i)))
                if self.stop.wait(0.05):
                    return

    def __enter__(self) -> Publisher:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)


async def _watch(port: int, want: dict[str, str], wanted_msgs: set[str],
                 timeout: float) -> tuple[str, dict[str, str], dict[str, list[bytes]]]:
    """Connect, wait for ``want`` (topic -> schema) to be advertised, subscribe to
    ``wanted_msgs`` topics, collect message payloads until each has one."""
    deadline = time.monotonic() + timeout
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                  max_size=None) as ws:
        channels: dict[int, tuple[str, str]] = {}
        subs: dict[int, str] = {}
        got: dict[str, list[bytes]] = {t: [] for t in wanted_msgs}
        while time.monotonic() < deadline:
            try:
                raw = await asyncio.wait_for(ws.recv(), max(0.05, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["id"]] = (ch["topic"], ch["schemaName"])
                    new = [(cid, t) for cid, (t, _) in channels.items()
                           if t in wanted_msgs and t not in subs.values()]
                    if new:
                        sub = [{"id": 100 + cid, "channelId": cid} for cid, _ in new]
                        subs.update({100 + cid: t for cid, t in new})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": sub}))
                continue
            # Binary "message data": opcode 0x01, subscription id u32, log time u64, payload.
            assert raw[0] == 0x01, raw[:1]
            sub_id, _log_time = struct.unpack_from("<IQ", raw, 1)
            got[subs[sub_id]].append(bytes(raw[13:]))
            advertised = {t: s for t, s in channels.values()}
            if all(got.values()) and all(advertised.get(t) == s for t, s in want.items()):
                break
        return ws.subprotocol, {t: s for t, s in channels.values()}, got


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_view_bridges_zenoh_to_foxglove_websocket(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    stl = tmp_path / "box.stl"
    stl.write_bytes(STL)
    pub_session = zenoh.open(make_zenoh_config({"listen": [ep]}, zenoh.Config))
    try:
        view = view_mod.LiveView(RIG, {"connect": [ep]}, port=0, builtin=False,
                                 meshes={"box": view_mod.load_mesh_file(stl)})
        with view, Publisher(pub_session) as pub:
            assert view.port > 0 and view.url == f"ws://127.0.0.1:{view.port}"
            want = view_mod.topics(RIG, ("box", "mug"))
            wanted_msgs = {f"/{RIG}/image", f"/{RIG}/box/pose", f"/{RIG}/scene",
                           f"/{RIG}/calibration"}
            proto, advertised, got = asyncio.run(_watch(view.port, want, wanted_msgs, 30.0))
            # the bad payload leads each publishing round: wait for the next round's
            wait_for(lambda: view.snapshot()["bad_payloads"] >= 1, 10, "a bad payload counted")
            stats = view.snapshot()
    finally:
        pub_session.close()

    assert proto in SUBPROTOCOLS
    for topic, schema in want.items():
        assert advertised.get(topic) == schema, (topic, advertised)
    assert all(got.values()), {t: len(v) for t, v in got.items()}
    # JPEG passthrough: exactly the Foxglove CompressedImage of a published frame.
    frames = {CompressedImage(timestamp=_ts(f.stamp_ns), frame_id=CAM, data=f.data,
                              format="jpeg").encode() for f in pub.frames()}
    assert set(got[f"/{RIG}/image"]) <= frames
    poses = {_fox_pose(_pose("box", i)) for i in range(len(pub.jpegs))}
    assert set(got[f"/{RIG}/box/pose"]) <= poses
    # The scene carries the STL bytes of box (mug has no mesh: a cube).
    assert any(STL in m for m in got[f"/{RIG}/scene"])
    assert stats["bad_payloads"] >= 1
    assert stats["objects"]["box"]["mesh"] == str(stl)
    assert stats["objects"]["mug"]["mesh"] == "cube"
    assert stats["logged"]["image"] >= 1 and stats["logged"]["tf"] >= 2


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_view_cli_duration_json_and_interrupt(capsys, monkeypatch):
    ep = f"tcp/127.0.0.1:{free_port()}"
    argv = [RIG, "--port", "0", "--listen", ep, "--json", "--no-builtin"]
    assert view_cli.main([*argv, "--duration", "0.3"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["rig"] == RIG and summary["interrupted"] is False
    assert not summary["url"].endswith(":0"), summary["url"]
    assert summary["received"] == {"image": 0, "info": 0, "pose": 0}

    def interrupt(_s: float) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(view_cli.time, "sleep", interrupt)
    assert view_cli.main(argv) == 130
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["interrupted"] is True


def test_view_cli_usage_errors(capsys, tmp_path):
    assert view_cli.main([RIG, "--mesh", f"box={tmp_path / 'missing.glb'}"]) == 2
    assert "missing.glb" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        view_cli.main([RIG, "--mesh", "not an id=x.glb"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        view_cli.main(["--help"])
    assert exc.value.code == 0 and "exit codes" in capsys.readouterr().out


def test_calibration_message_from_camera_info():
    info = CameraInfo(stamp_ns=T0, frame_id=CAM, width=64, height=48, K=K,
                      distortion_model="none", D=np.zeros(0))
    msg = view_mod.calibration_message(info)
    want = foxglove.messages.CameraCalibration(
        timestamp=_ts(T0), frame_id=CAM, width=64, height=48, distortion_model="plumb_bob",
        D=[0.0] * 5, K=K.reshape(-1).tolist(), R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
        P=[50.0, 0, 32.0, 0, 0, 50.0, 24.0, 0, 0, 0, 1.0, 0])
    assert msg.encode() == want.encode()


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_view_raw_frames_and_builtin_meshes():
    """Raw frames become RawImage on /<rig>/image; a second kind gets its own topic.
    An object named like a built-in object gets its GLB (when the service extra is
    installed), an unknown one a cube."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with view_mod.LiveView(RIG, {"listen": [ep]}, port=0) as view:
        raw = CameraImage(stamp_ns=T0, frame_id=CAM, encoding="rgb8", width=4, height=2,
                          data=bytes(24))
        view._handle("image", codec.encode(raw))
        jpeg = CameraImage(stamp_ns=T0, frame_id=CAM, encoding="jpeg", width=64, height=48,
                           data=_jpegs(1)[0])
        view._handle("image", codec.encode(jpeg))
        topics = {k: ch.topic() for k, ch in view._image_channels.items()}
        assert topics == {"raw": f"/{RIG}/image", "compressed": f"/{RIG}/image/compressed"}
        assert view._image_channels["raw"].schema_name() == "foxglove.RawImage"
        view._handle("pose", codec.encode(_pose("whatever", 0)))
        mesh = view._objects["whatever"].mesh
        assert mesh is None
        if view_mod.builtin_mesh_names():
            assert view._mesh_for("cracker_box").data[:4] == b"glTF"
        stats = view.snapshot()
    assert stats["logged"]["raw_image"] == 1 and stats["logged"]["image"] == 1
    assert stats["objects"]["whatever"]["mesh"] == "cube"
