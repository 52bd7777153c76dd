"""Helpers of the client tests: loopback Zenoh peers, a fake tracking service,
a small EuRoC-layout folder, running the CLIs as subprocesses.

The real service (service/node/) is not used: the fake answers the same keys
with protocol messages, so these tests pin the client side of the contract.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import zenoh

from vipose.bench.common import free_port as free_port
from vipose.bench.common import loopback_endpoint, wait_linked
from vipose.bench.common import peer_config as peer_config
from vipose.protocol import (
    ErrorReply,
    InitRequest,
    ObjectList,
    ObjectPose,
    ObjectStatus,
    ProtocolError,
    RemoveRequest,
    Reply,
    ResetRequest,
    codec,
)
from vipose.protocol.keys import AT_PARAMETER, parse_at, parse_key, pose_key

REPO = Path(__file__).resolve().parents[2]
T0 = 1_403_636_579_763_555_584  # an EuRoC-like sensor epoch, ns
FRAME_NS = 50_000_000  # 20 Hz, EuRoC's camera rate
IMU_NS = 5_000_000  # 200 Hz


@contextlib.contextmanager
def peers() -> Iterator[tuple[zenoh.Session, zenoh.Session, str]]:
    """(listening session, connecting session, endpoint), linked before yielding."""
    ep = loopback_endpoint()
    a = zenoh.open(peer_config(listen=ep))
    b = zenoh.open(peer_config(connect=ep))
    try:
        assert wait_linked(b, 5), "peers did not link within 5 s"
        yield a, b, ep
    finally:
        b.close()
        a.close()


def wait_for(cond, timeout: float = 5.0, what: str = "condition") -> None:
    """Poll ``cond()`` until true; fail the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


class Collector:
    """Subscriber callback keeping (key, payload bytes, perf_counter at arrival)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes, float]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(),
                                 time.perf_counter()))

    def of(self, suffix: str) -> list[tuple[object, float]]:
        """Decoded messages (and arrival times) of keys ending with ``suffix``."""
        with self.lock:
            return [(codec.decode(d), t) for k, d, t in self.samples if k.endswith(suffix)]


class FakeService:
    """Answers the service's queryables like the real one would (protocol messages).

    Behaviour: ``init`` registers an object (catalogue ``"nope"`` is refused with
    Reply(ok=False); an STL without ``colour`` gets a ``warning`` detail, as an
    uncoloured mesh does from the service); ``reset`` needs a registered object
    (else Reply(ok=False));
    ``remove`` forgets one (unknown: ``reply_err`` not_found, as the service);
    ``pose`` answers the stored pose (``?at=`` moves the stamp to ``at``), an
    unknown object gets ``reply_err`` ErrorReply(not_found); ``objects`` lists
    them. Requests are kept in ``requests`` for the tests to inspect.
    """

    def __init__(self, session: zenoh.Session, prefix: str = "vipose") -> None:
        self.session, self.prefix = session, prefix
        self.poses: dict[tuple[str, str], ObjectPose] = {}
        self.requests: list[tuple[str, str, object]] = []
        self.lock = threading.Lock()
        self._q = [
            session.declare_queryable(f"{prefix}/*/objects/*/pose", self._pose),
            session.declare_queryable(f"{prefix}/*/objects/*/init", self._init),
            session.declare_queryable(f"{prefix}/*/objects/*/reset", self._reset),
            session.declare_queryable(f"{prefix}/*/objects/*/remove", self._remove),
            session.declare_queryable(f"{prefix}/*/objects", self._objects),
        ]

    def close(self) -> None:
        for q in self._q:
            q.undeclare()

    def set_pose(self, rig: str, obj: str, stamp: int, position, quat, status="tracking",
                 confidence: float = 0.9) -> ObjectPose:
        pose = ObjectPose(rig=rig, object=obj, stamp_ns=stamp, frame_id=f"{rig}_camera",
                          position=position, orientation=quat, status=status,
                          confidence=confidence)
        with self.lock:
            self.poses[(rig, obj)] = pose
        return pose

    def publish(self, pose: ObjectPose) -> None:
        self.session.put(pose_key(pose.rig, pose.object, prefix=self.prefix), codec.encode(pose))

    def _err(self, query: zenoh.Query, code: str, message: str) -> None:
        query.reply_err(codec.encode(ErrorReply(code=code, message=message)))

    def _pose(self, query: zenoh.Query) -> None:
        with query:
            k = parse_key(str(query.key_expr), prefix=self.prefix)
            self.requests.append(("pose", str(query.selector), None))
            with self.lock:
                pose = self.poses.get((k.rig, k.obj))
            if pose is None:
                return self._err(query, "not_found", f"no object {k.obj} on rig {k.rig}")
            try:
                at = parse_at(query.parameters.get(AT_PARAMETER))
            except ProtocolError as exc:
                return self._err(query, "bad_request", exc.reason)
            if at is not None:
                pose = ObjectPose(rig=pose.rig, object=pose.object, stamp_ns=at,
                                  frame_id=pose.frame_id, position=pose.position,
                                  orientation=pose.orientation, status=pose.status,
                                  confidence=pose.confidence * 0.5)
            query.reply(query.key_expr, codec.encode(pose))

    def _init(self, query: zenoh.Query) -> None:
        with query:
            k = parse_key(str(query.key_expr), prefix=self.prefix)
            try:
                req = codec.decode(query.payload.to_bytes() if query.payload else b"",
                                   InitRequest)
            except ProtocolError as exc:
                return self._err(query, "bad_request", str(exc))
            self.requests.append(("init", str(query.key_expr), req))
            if req.catalogue == "nope":
                reply = Reply(ok=False, error="unknown catalogue id 'nope'")
            else:
                self.set_pose(k.rig, k.obj, req.stamp_ns, req.position, req.orientation,
                              status="tracking", confidence=1.0)
                size = len(req.mesh_bytes) if req.mesh_bytes is not None else 0
                details = {"mesh_bytes": size, "model": req.model or "lite"}
                if req.mesh_format == "stl" and req.colour is None:  # as the service does
                    details["warning"] = "mesh mug has no colour: give InitRequest.colour"
                reply = Reply(ok=True, details=details)
            query.reply(query.key_expr, codec.encode(reply))

    def _reset(self, query: zenoh.Query) -> None:
        with query:
            k = parse_key(str(query.key_expr), prefix=self.prefix)
            try:
                req = codec.decode(query.payload.to_bytes() if query.payload else b"",
                                   ResetRequest)
            except ProtocolError as exc:
                return self._err(query, "bad_request", str(exc))
            self.requests.append(("reset", str(query.key_expr), req))
            with self.lock:
                known = (k.rig, k.obj) in self.poses
            if not known:
                reply = Reply(ok=False, error=f"object {k.obj} is not tracked; init it first")
            else:
                self.set_pose(k.rig, k.obj, req.stamp_ns, req.position, req.orientation)
                reply = Reply(ok=True)
            query.reply(query.key_expr, codec.encode(reply))

    def _remove(self, query: zenoh.Query) -> None:
        with query:
            k = parse_key(str(query.key_expr), prefix=self.prefix)
            try:
                req = codec.decode(query.payload.to_bytes() if query.payload else b"",
                                   RemoveRequest)
            except ProtocolError as exc:
                return self._err(query, "bad_request", str(exc))
            self.requests.append(("remove", str(query.key_expr), req))
            with self.lock:
                pose = self.poses.pop((k.rig, k.obj), None)
            if pose is None:
                return self._err(query, "not_found", f"no object {k.obj} on rig {k.rig}")
            query.reply(query.key_expr, codec.encode(Reply(ok=True)))

    def _objects(self, query: zenoh.Query) -> None:
        with query:
            k = parse_key(str(query.key_expr), prefix=self.prefix)
            with self.lock:
                objs = tuple(ObjectStatus(object=o, status=p.status, stamp_ns=p.stamp_ns)
                             for (r, o), p in sorted(self.poses.items()) if r == k.rig)
            query.reply(query.key_expr, codec.encode(ObjectList(rig=k.rig, objects=objs)))


def run_cli(module: str, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    """``python -m vipose.clients.<module> args...`` with the test's interpreter."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", f"vipose.clients.{module}", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env)


def write_png(path: Path, image: np.ndarray) -> None:
    """A PNG written without OpenCV (so the helpers need only numpy)."""
    from vipose.clients.image_codec import _png_zlib

    img = image if image.ndim == 3 else np.repeat(image[:, :, None], 3, axis=2)
    path.write_bytes(_png_zlib(np.ascontiguousarray(img)))


EUROC_CAM_YAML = """\
%YAML:1.0
---
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [64, 48]
camera_model: pinhole
intrinsics: [45.8654, 45.7296, 32.7215, 24.8375] #fu, fv, cu, cv
distortion_model: radtan
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""

EUROC_IMU_YAML = """\
#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
"""


def make_euroc(root: Path, n_frames: int = 5, imu_lead_ns: int = 200_000_000) -> Path:
    """An EuRoC / ASL folder: ``root/mav0/{cam0,imu0}`` with grey 64x48 PNGs at
    20 Hz from T0 and 200 Hz IMU from ``T0 - imu_lead_ns`` to the last frame + 20 ms.
    The IMU is still with x up (as EuRoC's), turning about x at 0.2 rad/s."""
    mav = root / "mav0"
    (mav / "cam0" / "data").mkdir(parents=True)
    (mav / "imu0").mkdir(parents=True)
    lines = ["#timestamp [ns],filename"]
    for i in range(n_frames):
        stamp = T0 + i * FRAME_NS
        img = np.full((48, 64), (40 + 40 * i) % 256, dtype=np.uint8)
        img[10:20, (10 + 5 * i) % 40 : (20 + 5 * i) % 40 + 1] = 255
        write_png(mav / "cam0" / "data" / f"{stamp}.png", img)
        lines.append(f"{stamp},{stamp}.png")
    (mav / "cam0" / "data.csv").write_text("\n".join(lines) + "\n")
    (mav / "cam0" / "sensor.yaml").write_text(EUROC_CAM_YAML)
    (mav / "imu0" / "sensor.yaml").write_text(EUROC_IMU_YAML)
    rows = ["#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"]
    t = T0 - imu_lead_ns
    end = T0 + (n_frames - 1) * FRAME_NS + 20_000_000
    while t <= end:
        rows.append(f"{t},0.2,0.0,0.0,9.80665,0.0,0.0")
        t += IMU_NS
    (mav / "imu0" / "data.csv").write_text("\n".join(rows) + "\n")
    return root
