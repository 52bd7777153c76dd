"""A client written from docs/protocol.md alone, against a running service.

The client side of this test uses zenoh, msgpack and struct only (no vipose
code): it publishes a rig (camera info, IMU batches, rgb8 frames), inits an
object with an inline OBJ mesh in a uniform colour (leaving the defaulted fields
out and adding one the service does not know), receives its poses, asks
``?at=``, lists, removes, and provokes error replies. Every payload the service sends (published or
replied) is validated against the schemas ``vipose-protocol schemas`` writes.
"""

from __future__ import annotations

import base64
import json
import struct
import threading
import time

import msgpack
import pytest
import zenoh

from tests.support.service import client, running, service_config, wait_for
from vipose.protocol.cli import main as protocol_main

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(90)]

W, H, FX = 160, 120, 150.0
RIG, OBJ = "docrig", "cube"

# An 8 cm cube as OBJ text: 8 vertices, 12 triangles, centred on its origin.
CUBE_OBJ = "\n".join(
    [f"v {x} {y} {z}" for x in (-0.04, 0.04) for y in (-0.04, 0.04) for z in (-0.04, 0.04)]
    + [f"f {a} {b} {c}" for a, b, c in (
        (1, 3, 4), (1, 4, 2), (5, 6, 8), (5, 8, 7), (1, 2, 6), (1, 6, 5),
        (3, 7, 8), (3, 8, 4), (1, 5, 7), (1, 7, 3), (2, 4, 8), (2, 8, 6))]
).encode() + b"\n"


def f8(*values: float) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def array(dtype: str, shape: list[int], data: bytes) -> dict:
    return {"dtype": dtype, "shape": shape, "data": data}


def pack(type_name: str, **fields) -> bytes:
    return msgpack.packb({"v": 1, "type": type_name, **fields}, use_bin_type=True)


def camera_info(stamp_ns: int) -> bytes:
    cx, cy = (W - 1) / 2, (H - 1) / 2
    return pack("CameraInfo", stamp_ns=stamp_ns, frame_id="cam", width=W, height=H,
                K=array("<f8", [3, 3], f8(FX, 0, cx, 0, FX, cy, 0, 0, 1)),
                distortion_model="none", D=array("<f8", [0], b""),
                T_cam_imu=array("<f8", [4, 4], f8(1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0,
                                                  0, 0, 0, 1)))


def imu_batch(stamps: list[int]) -> bytes:
    n = len(stamps)
    return pack("ImuBatch", frame_id="imu",
                stamp_ns=array("<i8", [n], struct.pack(f"<{n}q", *stamps)),
                accel=array("<f8", [n, 3], f8(*[0.0, -9.81, 0.0] * n)),
                gyro=array("<f8", [n, 3], f8(*[0.0] * 3 * n)),
                orientation=array("<f8", [n, 4], f8(*[0.0, 0.0, 0.0, 1.0] * n)))


def frame(stamp_ns: int) -> bytes:
    pixels = bytes((x * 7 + y * 13) % 251 for y in range(H) for x in range(W) for _ in "rgb")
    return pack("CameraImage", stamp_ns=stamp_ns, frame_id="cam", encoding="rgb8",
                width=W, height=H, data=pixels)


class DocRig:
    """The rig: camera info every second, IMU at 200 Hz in batches of 4, frames at 10 Hz."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        block = zenoh.CongestionControl.BLOCK
        self.pubs = {
            "info": session.declare_publisher(f"vipose/{RIG}/camera/info",
                                              congestion_control=block),
            "imu": session.declare_publisher(f"vipose/{RIG}/imu", congestion_control=block),
            "image": session.declare_publisher(f"vipose/{RIG}/camera/image"),
        }

    def _run(self) -> None:
        next_info = next_frame = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            t = time.monotonic_ns()
            if now >= next_info:
                self.pubs["info"].put(camera_info(t))
                next_info = now + 1.0
            self.pubs["imu"].put(imu_batch([t - k * 5_000_000 for k in (3, 2, 1, 0)]))
            if now >= next_frame:
                self.pubs["image"].put(frame(t))
                next_frame = now + 0.1
            self._stop.wait(0.02)

    def __enter__(self) -> DocRig:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2)
        for pub in self.pubs.values():
            pub.undeclare()


def jsonable(obj):
    """A received msgpack value as JSON data: bins as base64 text (docs/protocol.md)."""
    if isinstance(obj, bytes):
        return base64.b64encode(obj).decode("ascii")
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [jsonable(v) for v in obj]
    return obj


def test_a_client_from_the_docs_alone(tmp_path, still_model):
    jsonschema = pytest.importorskip("jsonschema")
    assert protocol_main(["schemas", "--out", str(tmp_path / "schemas")]) == 0
    validators = {}
    for path in (tmp_path / "schemas").glob("vipose.*.json"):
        schema = json.loads(path.read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        validators[schema["title"]] = jsonschema.Draft202012Validator(schema)

    seen: list[tuple[str, dict]] = []  # (key, decoded map) of everything the service sent
    lock = threading.Lock()

    def keep(key: str, payload: bytes) -> dict:
        body = msgpack.unpackb(payload, raw=False)
        with lock:
            seen.append((key, body))
        return body

    def ask(s: zenoh.Session, selector: str, payload: bytes | None = None,
            timeout: float = 10.0) -> list[tuple[bool, dict]]:
        kwargs = {"payload": payload} if payload is not None else {}
        out = []
        for rep in s.get(selector, timeout=timeout, **kwargs):
            if rep.ok is not None:
                out.append((True, keep(str(rep.ok.key_expr), rep.ok.payload.to_bytes())))
            else:
                out.append((False, keep(selector, rep.err.payload.to_bytes())))
        return out

    cfg = service_config(tmp_path, still_model, rigs=[RIG])
    with running(cfg) as (svc, ep), client(ep) as s, DocRig(s):
        for expr in ("vipose/**", "vipose/@service/*/stats"):
            s.declare_subscriber(
                expr, lambda sample: keep(str(sample.key_expr), sample.payload.to_bytes()))

        def of_type(name: str, key_end: str = "") -> list[dict]:
            with lock:
                return [b for k, b in seen if b.get("type") == name and k.endswith(key_end)]

        wait_for(lambda: svc.registry.known(RIG), 10, "the rig heard")
        # init with an inline mesh in a uniform sRGB colour (8-bit (255, 128, 0) / 255):
        # mesh_scale and model left out (defaults), and a field this service does not
        # know (a newer client's)
        stamp = time.monotonic_ns()
        init = pack("InitRequest", object=OBJ, stamp_ns=stamp,
                    position=array("<f8", [3], f8(0.0, 0.0, 0.5)),
                    orientation=array("<f8", [4], f8(0.0, 0.0, 0.0, 1.0)),
                    mesh_bytes=CUBE_OBJ, mesh_format="obj",
                    colour=array("<f8", [3], f8(1.0, 128 / 255, 0.0)),
                    surface_finish="matte")
        [(ok, reply)] = ask(s, f"vipose/{RIG}/objects/{OBJ}/init", init)
        assert ok and reply["type"] == "Reply" and reply["ok"] is True, reply
        assert reply["details"]["mesh_faces"] > 0
        assert reply["details"]["colouring"] == "uniform", reply["details"]
        wait_for(lambda: sum(p["status"] == "tracking"
                             for p in of_type("ObjectPose", f"/{OBJ}/pose")) >= 5,
                 20, "tracked poses of the cube")
        pose = of_type("ObjectPose", f"/{OBJ}/pose")[-1]
        assert (pose["rig"], pose["object"], pose["frame_id"]) == (RIG, OBJ, "cam")
        assert pose["position"]["dtype"] == "<f8" and pose["position"]["shape"] == [3]
        x, y, z = struct.unpack("<3d", pose["position"]["data"])
        assert abs(z - 0.5) < 0.05

        [(ok, latest)] = ask(s, f"vipose/{RIG}/objects/{OBJ}/pose")
        assert ok and latest["type"] == "ObjectPose"
        at = latest["stamp_ns"] + 20_000_000
        [(ok, ahead)] = ask(s, f"vipose/{RIG}/objects/{OBJ}/pose?at={at}")
        assert ok and ahead["stamp_ns"] == at
        [(ok, listing)] = ask(s, f"vipose/{RIG}/objects")
        assert ok and [o["object"] for o in listing["objects"]] == [OBJ]
        stats = ask(s, "vipose/@service/svc/stats")
        assert stats[0][0] and stats[0][1]["counters"]["unknown_fields"] >= 1

        # errors: an unknown object, a bad `at`, an undecodable request
        [(ok, err)] = ask(s, f"vipose/{RIG}/objects/ghost/pose")
        assert not ok and err["type"] == "ErrorReply" and err["code"] == "not_found"
        [(ok, err)] = ask(s, f"vipose/{RIG}/objects/{OBJ}/pose?at=soon")
        assert not ok and err["code"] == "bad_request"
        [(ok, err)] = ask(s, f"vipose/{RIG}/objects/{OBJ}/reset", b"\xc1")
        assert not ok and err["code"] == "bad_request"

        [(ok, reply)] = ask(s, f"vipose/{RIG}/objects/{OBJ}/remove",
                            pack("RemoveRequest", object=OBJ))
        assert ok and reply["ok"] is True
        wait_for(lambda: any(e["event"] == "removed" for e in of_type("ObjectEvent")), 5,
                 "the removed event")
        wait_for(lambda: of_type("ServiceStats"), 5, "published stats")

    with lock:
        sent = [(k, b) for k, b in seen if not k.endswith(("/camera/info", "/imu", "/image"))]
    kinds = {b["type"] for _, b in sent}
    assert kinds == {"Reply", "ErrorReply", "ObjectPose", "ObjectEvent", "ObjectList",
                     "ServiceStats"}, kinds
    for key, body in sent:
        errors = list(validators[body["type"]].iter_errors(jsonable(body)))
        assert not errors, f"{key}: {errors[0].message}"
