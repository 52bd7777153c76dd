"""Helpers of the service tests: ports, client sessions, a synthetic live rig, collectors."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import msgpack
import numpy as np
import torch
import zenoh

from vipose.bench.common import free_port as free_port
from vipose.bench.common import loopback_endpoint as endpoint
from vipose.bench.common import peer_config
from vipose.protocol import codec
from vipose.protocol.errors import ProtocolError
from vipose.protocol.keys import camera_image_key, camera_info_key, imu_key, token_attachment
from vipose.protocol.messages import (
    CameraImage,
    CameraInfo,
    ErrorReply,
    ImuBatch,
    InitRequest,
    Message,
)
from vipose.service.node.config import ModelsConfig, ServiceConfig
from vipose.service.node.service import Service
from vipose.service.vision import network

W, H, FX = 160, 120, 150.0
Z = 0.5  # object distance in the fake rig's scenes, metres


@contextlib.contextmanager
def client(*connect: str, timeout: float = 5.0) -> Iterator[zenoh.Session]:
    """A session linked to the peer(s) at ``connect`` (waits for every link)."""
    s = zenoh.open(peer_config(connect=connect))
    try:
        deadline = time.monotonic() + timeout
        while len(list(s.info.peers_zid())) < len(connect):
            assert time.monotonic() < deadline, f"no link to {connect} within {timeout} s"
            time.sleep(0.01)
        yield s
    finally:
        s.close()


def wait_for(cond, timeout: float = 5.0, what: str = "condition", step: float = 0.01) -> None:
    """Poll ``cond()`` until true or fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(step)


def wait_matching(session: zenoh.Session, key: str, timeout: float = 5.0) -> None:
    """Until a subscriber of ``key`` is known to ``session``."""
    pub = session.declare_publisher(key)
    try:
        wait_for(lambda: pub.matching_status.matching, timeout, f"a subscriber of {key}")
    finally:
        pub.undeclare()


def make_model(path: Path, still: bool = True) -> Path:
    """A random-init lite checkpoint; ``still`` zeroes the output layers so that it
    always predicts no motion (objects stay 'tracking': the tests check the plumbing,
    not tracking quality); otherwise both heads also add 3 cm along x every frame,
    so that whichever head the service runs trips the loss criterion (1 cm)."""
    torch.manual_seed(0)
    model = network.VIPoseNet(network.lite_config())
    with torch.no_grad():
        for head in (model.head_visual, model.head_fused):
            if still:
                for fc in (head.fc_t, head.fc_w):
                    fc.weight.zero_()
                    fc.bias.zero_()
            else:
                head.fc_t.bias[0] += 0.03 / model.cfg.t_scale
    network.save_checkpoint(path, model, {"stage": "test"})
    return path


def service_config(tmp: Path, model: Path, **over) -> ServiceConfig:
    """A test config: own state dir, the given model, fast stats."""
    base = dict(instance="svc", state_dir=str(tmp / "state"), stats_interval_s=0.5,
                models=ModelsConfig(default=str(model)))
    base.update(over)
    return ServiceConfig(**base)


@contextlib.contextmanager
def running(config: ServiceConfig, listen: str | None = None, connect: str | None = None
            ) -> Iterator[tuple[Service, str]]:
    """A started in-process service listening on a fresh (or the given) endpoint."""
    ep = listen or endpoint()
    svc = Service(config, listen=[ep], connect=[connect] if connect else [])
    svc.start()
    try:
        yield svc, ep
    finally:
        svc.stop()


def camera_info(stamp: int = 0, w: int = W, h: int = H) -> CameraInfo:
    """Intrinsics of the fake rig."""
    K = np.array([[FX, 0, (w - 1) / 2], [0, FX, (h - 1) / 2], [0, 0, 1]])
    return CameraInfo(stamp_ns=stamp, frame_id="cam", width=w, height=h, K=K,
                      distortion_model="none", D=np.zeros(0), T_cam_imu=np.eye(4))


def front_pose(z: float = Z, x: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion xyzw) of an object straight ahead of the camera."""
    return np.array([x, 0.0, z]), np.array([0.0, 0.0, 0.0, 1.0])


def init_request(obj: str, stamp: int, *, catalogue: str | None = None,
                 mesh: bytes | None = None, fmt: str = "glb", z: float = Z,
                 x: float = 0.0, model: str | None = None) -> InitRequest:
    """An InitRequest for an object in front of the camera."""
    pos, q = front_pose(z, x)
    if mesh is not None:
        return InitRequest(object=obj, stamp_ns=stamp, position=pos, orientation=q,
                           mesh_bytes=mesh, mesh_format=fmt, model=model)
    return InitRequest(object=obj, stamp_ns=stamp, position=pos, orientation=q,
                       catalogue=catalogue or obj, model=model)


def get(session: zenoh.Session, selector: str, payload: bytes | Message | None = None,
        timeout: float = 5.0, all_replies: bool = False) -> list[tuple[bool, Message | bytes]]:
    """Replies of one query: (ok, decoded message) per reply (ErrorReply when not ok).

    An error reply that is not an ErrorReply is Zenoh's own (a query that timed out
    on a loaded host): no answer from the service, so it is left out.
    ``all_replies``: no consolidation (Zenoh's default keeps one reply per key, so two
    instances answering ``<p>/<rig>/objects`` would show as one)."""
    if isinstance(payload, Message):  # (bytes pass through as they are)
        payload = codec.encode(payload)
    out = []
    kwargs: dict = {"payload": payload} if payload is not None else {}
    if all_replies:
        kwargs["consolidation"] = zenoh.ConsolidationMode.NONE
    for rep in session.get(selector, timeout=timeout, **kwargs):
        if rep.ok is not None:
            out.append((True, codec.decode(rep.ok.payload.to_bytes())))
        else:
            try:
                out.append((False, codec.decode(rep.err.payload.to_bytes(), ErrorReply)))
            except ProtocolError:
                continue
    return out


def get_one(session: zenoh.Session, selector: str, payload=None, timeout: float = 5.0):
    """The single reply of a query (fails if not exactly one)."""
    replies = get(session, selector, payload, timeout)
    assert len(replies) == 1, f"{selector}: expected one reply, got {replies}"
    return replies[0]


def nan_pose(msg: Message) -> bytes:
    """``msg`` encoded, then its position's float64 data replaced by NaNs on the wire
    (the constructors refuse NaN, a hostile or broken sender does not)."""
    doc = msgpack.unpackb(codec.encode(msg), raw=False)
    doc["position"]["data"] = np.full(3, np.nan).tobytes()
    return msgpack.packb(doc, use_bin_type=True)


class Collector:
    """Subscriber callback keeping decoded messages with their receive time."""

    def __init__(self) -> None:
        self.items: list[tuple[str, Message, float]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        msg = codec.decode(sample.payload.to_bytes())
        with self.lock:
            self.items.append((str(sample.key_expr), msg, time.perf_counter()))

    def messages(self, key_suffix: str = "") -> list[Message]:
        with self.lock:
            return [m for k, m, _ in self.items if k.endswith(key_suffix)]


class FakeRig:
    """A live rig on its own thread: camera info once (and again every second), IMU
    at 200 Hz in batches of ``imu_batch`` (default 4; still, rotating about the camera's
    y axis at ``yaw_rate``),
    raw rgb8 frames of a fixed random texture at ``fps`` (``encoding="jpeg"``: the
    same texture as a JPEG). Stamps: the monotonic clock in ns (sensor clock).
    ``send_frames`` / ``send_imu`` = False pause a stream. ``token``: the rig token,
    in the attachment of every sample (``security.pin_rigs``)."""

    def __init__(self, session: zenoh.Session, rig: str = "rig0", *, fps: float = 20.0,
                 info: bool = True, yaw_rate: float = 0.0, prefix: str = "vipose",
                 encoding: str = "rgb8", imu: bool = True, token: str | None = None,
                 imu_batch: int = 4) -> None:
        self.session = session
        self.imu_batch = imu_batch
        self.rig = rig
        self.attachment = token_attachment(token) if token is not None else None
        self.fps = fps
        self.info = info
        self.yaw_rate = yaw_rate
        self.prefix = prefix
        rng = np.random.default_rng(1)
        texture = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        self.encoding = encoding
        if encoding == "jpeg":
            ok, jpeg = cv2.imencode(".jpg", texture[..., ::-1])
            assert ok
            self.image = jpeg.tobytes()
        else:
            self.image = texture.tobytes()
        self.frames_sent = 0
        self.last_frame_ns = 0
        # Set False to pause that stream (a sensor gap); the schedule runs on meanwhile.
        self.send_frames = True
        self.send_imu = imu  # imu=False: a camera-only rig from its first frame
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"fake-{rig}")
        self._img = session.declare_publisher(camera_image_key(rig, prefix=prefix))
        self._imu = session.declare_publisher(imu_key(rig, prefix=prefix),
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self._info = session.declare_publisher(camera_info_key(rig, prefix=prefix),
                                               congestion_control=zenoh.CongestionControl.BLOCK)

    def now(self) -> int:
        """The sensor clock, ns."""
        return time.monotonic_ns()

    def start(self) -> FakeRig:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for p in (self._img, self._imu, self._info):
            p.undeclare()

    def __enter__(self) -> FakeRig:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def publish_info(self) -> None:
        self._info.put(codec.encode(camera_info(self.now())), attachment=self.attachment)

    def publish_frame(self, stamp: int | None = None) -> int:
        stamp = self.now() if stamp is None else stamp
        self._img.put(codec.encode(CameraImage(stamp_ns=stamp, frame_id="cam",
                                               encoding=self.encoding, width=W, height=H,
                                               data=self.image)),
                      attachment=self.attachment)
        self.frames_sent += 1
        self.last_frame_ns = stamp
        return stamp

    def _imu_batch(self, stamps: np.ndarray) -> ImuBatch:
        n = len(stamps)
        gyro = np.tile([0.0, self.yaw_rate, 0.0], (n, 1))
        accel = np.tile([0.0, -9.81, 0.0], (n, 1))
        return ImuBatch(frame_id="imu", stamp_ns=stamps, accel=accel, gyro=gyro,
                        orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))

    def _run(self) -> None:
        period_imu = 0.005 * self.imu_batch  # samples of 5 ms
        next_imu = next_frame = next_info = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self.info and now >= next_info:
                self.publish_info()
                next_info = now + 1.0
            if now >= next_imu:
                if self.send_imu:
                    t = self.now()
                    stamps = t - np.arange(self.imu_batch - 1, -1, -1,
                                           dtype=np.int64) * 5_000_000
                    self._imu.put(codec.encode(self._imu_batch(stamps)),
                                  attachment=self.attachment)
                next_imu += period_imu
            if now >= next_frame:
                if self.send_frames:
                    self.publish_frame()
                next_frame += 1.0 / self.fps
            self._stop.wait(max(0.0, min(next_imu, next_frame) - time.monotonic()))


def start_cli(args: list[str]) -> tuple[subprocess.Popen, list[str]]:
    """``python -m vipose.service.node.cli start ARGS`` as a subprocess; its stderr
    lines are collected (by a reader thread) into the returned list."""
    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    proc = subprocess.Popen([sys.executable, "-m", "vipose.service.node.cli", "start", *args],
                            stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    return proc, lines
