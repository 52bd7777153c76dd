"""Rig and control tokens (``[security]``, docs/security.md "Rig and control tokens").

Real Zenoh peers on 127.0.0.1 (multicast scouting off). A service with
``pin_rigs = "token"`` and a control token tracks rig ``legit`` (a FakeRig that
sends its token); a forger on the same network publishes frames, IMU and
CameraInfo on the rig's keys without the token (or with a wrong one) and sends
reset / remove / init queries without the control token. The forger's samples
must be dropped and counted, the rig's pose rate and accuracy (against its
static ground truth: the init pose) unaffected, the control queries refused with
``forbidden``; with the token they are accepted. ``pin_rigs = "first"`` pins a
rig to the token of its first sample (a SensorPublisher's). Config parsing and
the client-side token files are checked without Zenoh.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from tests.support.service import (
    Collector,
    FakeRig,
    H,
    W,
    camera_info,
    client,
    front_pose,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.clients.pose_cli import main as pose_cli
from vipose.clients.pose_client import PoseClient, ServiceError
from vipose.clients.sensor_publisher import SensorPublisher
from vipose.protocol import codec
from vipose.protocol.keys import (
    camera_image_key,
    camera_info_key,
    imu_key,
    init_key,
    remove_key,
    reset_key,
    service_attachment,
    token_attachment,
)
from vipose.protocol.messages import (
    CameraImage,
    ErrorReply,
    ImuBatch,
    RemoveRequest,
    Reply,
    ResetRequest,
)
from vipose.protocol.poses import quat_to_matrix
from vipose.service.node.auth import ControlAuth, RigAuth
from vipose.service.node.config import (
    ConfigError,
    SecurityConfig,
    ServiceConfig,
    TrackingConfig,
    load_config,
)

LEGIT, OBJ = "legit", "sugar_box"
RIG_TOKEN = "rig-token-0123456789abcdef"
CONTROL_TOKEN = "control-token-0123456789abcdef"
WRONG = "not-the-token-0123456789"


# --------------------------------------------------------------------------- config


def test_security_config_files_and_errors(tmp_path):
    (tmp_path / "rigs.toml").write_text(f'legit = "{RIG_TOKEN}"\n"*" = "{"d" * 20}"\n')
    (tmp_path / "rigs.json").write_text(json.dumps({"a": RIG_TOKEN}))
    (tmp_path / "control").write_text(f"# operators\n{CONTROL_TOKEN}\n\n")
    conf = tmp_path / "service.toml"
    conf.write_text('[security]\npin_rigs = "token"\nrig_tokens_file = "rigs.toml"\n'
                    'control_tokens_file = "control"\n')
    sec = load_config(conf).security
    assert sec.load_rig_tokens() == {"legit": RIG_TOKEN, "*": "d" * 20}
    assert sec.load_control_tokens() == (CONTROL_TOKEN,)
    assert RIG_TOKEN not in repr(sec) and CONTROL_TOKEN not in repr(load_config(conf))
    json_sec = SecurityConfig(pin_rigs="first", rig_tokens_file=str(tmp_path / "rigs.json"))
    assert json_sec.load_rig_tokens() == {"a": RIG_TOKEN}
    for bad, what in ((dict(pin_rigs="on"), "pin_rigs"),
                      (dict(pin_rigs="token"), "needs rig_tokens"),
                      (dict(rig_tokens={"a": RIG_TOKEN}), 'pin_rigs = "off"'),
                      (dict(pin_rigs="token", rig_tokens={"a": "short"}), "at least 16"),
                      (dict(pin_rigs="token", rig_tokens={"a/b": RIG_TOKEN}), "rig id"),
                      (dict(control_tokens=("has space in it 0123",)), "printable"),
                      (dict(pin_rigs="token", rig_tokens_file=str(tmp_path / "none")),
                       "cannot read")):
        with pytest.raises(ConfigError, match=what):
            ServiceConfig(security=SecurityConfig(**bad))


def test_rig_auth_modes_and_first_use_pins_expire():
    token = ServiceConfig(security=SecurityConfig(pin_rigs="token",
                                                  rig_tokens={LEGIT: RIG_TOKEN}))
    auth = RigAuth(token)
    assert auth.allow(LEGIT, token_attachment(RIG_TOKEN)) is None
    assert auth.allow(LEGIT, None) == "no_token"
    assert auth.allow(LEGIT, token_attachment(WRONG)) == "wrong_token"
    assert auth.allow(LEGIT, service_attachment("svc")) == "no_token"
    assert auth.allow("other", token_attachment(RIG_TOKEN)) == "no_rig_token"
    first = RigAuth(ServiceConfig(security=SecurityConfig(pin_rigs="first"),
                                  tracking=TrackingConfig(rig_idle_s=1.0)))
    assert first.allow("r", None, now=0.0) == "no_token"
    assert first.allow("r", token_attachment(RIG_TOKEN), now=0.0) is None  # pinned
    assert first.allow("r", token_attachment(WRONG), now=0.5) == "wrong_token"
    assert first.allow("r", token_attachment(RIG_TOKEN), now=0.9) is None  # refreshed
    assert first.allow("r", token_attachment(WRONG), now=1.5) == "wrong_token"
    assert first.allow("r", token_attachment(WRONG), now=3.0) is None  # idle: pinned anew
    limited = RigAuth(ServiceConfig(security=SecurityConfig(pin_rigs="first")))
    for i in range(limited._max_pins):
        assert limited.allow(f"r{i}", token_attachment(RIG_TOKEN), now=0.0) is None
    assert limited.allow("one-more", token_attachment(RIG_TOKEN), now=0.0) == "pin_limit"
    assert limited.allow("one-more", token_attachment(RIG_TOKEN), now=100.0) is None
    control = ControlAuth(ServiceConfig(security=SecurityConfig(
        control_tokens=(CONTROL_TOKEN, "x" * 16))))
    assert control.allow(token_attachment("x" * 16)) is None
    assert control.allow(None) == "no_token"
    assert control.allow(token_attachment(WRONG)) == "wrong_token"
    assert not ControlAuth(ServiceConfig()).enabled


# --------------------------------------------------------------------------- running


@dataclass
class Env:
    svc: object
    ep: str
    s: zenoh.Session
    rig: FakeRig
    poses: Collector
    tmp: object

    def counter(self, name: str) -> int:
        return self.svc.stats.counter(name)


@pytest.fixture(scope="module")
def env(tmp_path_factory, still_model):
    tmp = tmp_path_factory.mktemp("tokens")
    (tmp / "rigs.json").write_text(json.dumps({LEGIT: RIG_TOKEN}))
    (tmp / "control.token").write_text(CONTROL_TOKEN + "\n")
    cfg = service_config(tmp, still_model, security=SecurityConfig(
        pin_rigs="token", rig_tokens_file=str(tmp / "rigs.json"),
        control_tokens_file=str(tmp / "control.token")))
    with running(cfg) as (svc, ep), client(ep) as s, \
            FakeRig(s, LEGIT, fps=20, token=RIG_TOKEN) as rig:
        poses = Collector()
        s.declare_subscriber(f"vipose/{LEGIT}/objects/*/pose", poses)
        wait_for(lambda: svc.registry.known(LEGIT), 10, "the legit rig heard")
        pos, q = front_pose()
        with PoseClient(s, control_token=CONTROL_TOKEN) as pc:
            rep = pc.init(LEGIT, OBJ, catalogue=OBJ, position=pos, orientation=q,
                          stamp_ns=rig.now())
        assert rep.ok, rep
        e = Env(svc, ep, s, rig, poses, tmp)
        wait_for(lambda: e.counter(f"frames_processed--{LEGIT}") >= 5, 30, "legit tracked")
        yield e


def _pose_errors(poses) -> tuple[float, float]:
    """Largest position (m) and rotation (deg) error of ``poses`` against the init pose."""
    pos, _ = front_pose()
    dp = max(float(np.linalg.norm(p.position - pos)) for p in poses)
    da = max(float(np.degrees(np.arccos(np.clip((np.trace(quat_to_matrix(p.orientation)) - 1)
                                                 / 2, -1, 1)))) for p in poses)
    return dp, da


def _poses_between(env: Env, t0: float, t1: float) -> list:
    with env.poses.lock:
        return [m for _, m, t in env.poses.items if t0 <= t <= t1 and m.status == "tracking"]


def _forge(s: zenoh.Session, seconds: float, rig: str = LEGIT) -> dict[str, int]:
    """Frames (black, stamped now), IMU (3 rad/s about y, on the rig's clock) and
    CameraInfo (320x240) on ``rig``'s keys for ``seconds``: no attachment, a wrong
    token, a service's attachment in turn. Returns how many of each were sent."""
    atts = [None, token_attachment(WRONG), service_attachment("svc")]
    img = s.declare_publisher(camera_image_key(rig))
    imu = s.declare_publisher(imu_key(rig), congestion_control=zenoh.CongestionControl.BLOCK)
    info = s.declare_publisher(camera_info_key(rig),
                               congestion_control=zenoh.CongestionControl.BLOCK)
    black = bytes(W * H * 3)
    sent = {"frames": 0, "imu": 0, "camera_info": 0}
    i = 0
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            att = atts[i % 3]
            now = time.monotonic_ns()
            img.put(codec.encode(CameraImage(stamp_ns=now, frame_id="cam", encoding="rgb8",
                                             width=W, height=H, data=black)), attachment=att)
            stamps = now - np.arange(3, -1, -1, dtype=np.int64) * 5_000_000
            imu.put(codec.encode(ImuBatch(frame_id="imu", stamp_ns=stamps,
                                          accel=np.tile([0.0, -9.81, 0.0], (4, 1)),
                                          gyro=np.tile([0.0, 3.0, 0.0], (4, 1)),
                                          orientation=np.tile([0.0, 0, 0, 1], (4, 1)))),
                    attachment=att)
            sent["frames"] += 1
            sent["imu"] += 1
            if i % 10 == 0:
                info.put(codec.encode(camera_info(now, 320, 240)), attachment=att)
                sent["camera_info"] += 1
            i += 1
            time.sleep(0.05)
    finally:
        for p in (img, imu, info):
            p.undeclare()
    return sent


@pytest.mark.zenoh
@pytest.mark.render
@pytest.mark.timeout(90)
def test_forged_sensor_samples_on_a_pinned_rig_are_dropped_and_counted(env):
    names = {k: f"{k}_dropped_unauthenticated" for k in ("frames", "imu", "camera_info")}
    before = {k: env.counter(n) for k, n in names.items()}
    t0 = time.perf_counter()
    time.sleep(3.0)
    t1 = time.perf_counter()
    with client(env.ep) as forger:
        sent = _forge(forger, 3.0)
        t2 = time.perf_counter()
        for k, n in names.items():
            wait_for(lambda k=k, n=n: env.counter(n) - before[k] >= sent[k], 10,
                     f"{sent[k]} forged {k} counted")
        # a rig with no token configured (token mode): refused, never given a slot
        forger.put(camera_image_key("stranger"), b"x", attachment=token_attachment(RIG_TOKEN))
        wait_for(lambda: env.counter(names["frames"]) - before["frames"] >= sent["frames"] + 1,
                 10, "the stranger's frame counted")
    for k, n in names.items():
        assert env.counter(n) - before[k] == sent[k] + (k == "frames"), (k, sent)
    assert not env.svc.registry.known("stranger")
    assert "frames_dropped_unauthenticated--legit" not in env.svc.stats.counters()
    base, attack = _poses_between(env, t0, t1), _poses_between(env, t1 + 0.2, t2)
    rate_base, rate_attack = len(base) / (t1 - t0), len(attack) / (t2 - 0.2 - t1)
    assert rate_attack >= 0.7 * rate_base and rate_attack > 5, (rate_base, rate_attack)
    dp, da = _pose_errors(attack)
    assert dp < 1e-3 and da < 0.5, (dp, da)  # forged IMU (3 rad/s) would turn the gyro prior
    state = env.svc.registry.get(LEGIT)
    with state.lock:
        assert state.info.width == W and state.objects[OBJ].state == "tracking"


def _control(s: zenoh.Session, key: str, msg, attachment: bytes | None):
    replies = list(s.get(key, payload=codec.encode(msg), attachment=attachment, timeout=5.0))
    assert len(replies) == 1, replies
    rep = replies[0]
    if rep.ok is not None:
        return True, codec.decode(rep.ok.payload.to_bytes(), Reply)
    return False, codec.decode(rep.err.payload.to_bytes(), ErrorReply)


@pytest.mark.zenoh
@pytest.mark.render
@pytest.mark.timeout(90)
def test_control_queries_need_the_control_token(env, tmp_path):
    pos, q = front_pose()
    before = env.counter("queries_forbidden")
    sha = env.svc.registry.get(LEGIT).objects[OBJ].mesh.sha256
    reqs = ((reset_key(LEGIT, OBJ), ResetRequest(object=OBJ, stamp_ns=0, position=pos + 0.05,
                                                 orientation=q)),
            (remove_key(LEGIT, OBJ), RemoveRequest(object=OBJ, reason="forged")),
            (init_key(LEGIT, OBJ), init_request(OBJ, 0, catalogue="cracker_box")))
    n = 0
    with client(env.ep) as forger:
        for key, msg in reqs:
            for att in (None, token_attachment(WRONG), token_attachment(RIG_TOKEN)):
                ok, rep = _control(forger, key, msg, att)
                n += 1
                assert not ok and rep.code == "forbidden", (key, att, rep)
                assert "control token" in rep.message
    assert env.counter("queries_forbidden") - before == n
    state = env.svc.registry.get(LEGIT)
    with state.lock:
        entry = state.objects[OBJ]
        assert entry.mesh.sha256 == sha and entry.state == "tracking"
    k = env.counter(f"frames_processed--{LEGIT}")
    wait_for(lambda: env.counter(f"frames_processed--{LEGIT}") >= k + 5, 20, "still tracked")
    with PoseClient(env.s) as pc, pytest.raises(ServiceError) as err:
        pc.reset(LEGIT, OBJ, position=pos, orientation=q)
    assert err.value.code == "forbidden"
    # with the token: accepted (client API and vipose-pose --token-file)
    with PoseClient(env.s, control_token=CONTROL_TOKEN) as pc:
        assert pc.reset(LEGIT, OBJ, position=pos, orientation=q).ok
    token_file = tmp_path / "control.token"
    token_file.write_text(CONTROL_TOKEN + "\n")
    cli = ["reset", LEGIT, OBJ, "--pose", *map(str, (*pos, *q)), "--connect", env.ep,
           "--timeout", "5"]
    assert pose_cli(cli) == 1  # forbidden: the service answered with an error
    assert pose_cli([*cli, "--token-file", str(token_file)]) == 0
    with PoseClient(env.s, control_token=CONTROL_TOKEN) as pc:
        assert pc.remove(LEGIT, OBJ).ok
        assert OBJ not in state.objects
        assert pc.init(LEGIT, OBJ, catalogue=OBJ, position=pos, orientation=q,
                       stamp_ns=env.rig.now()).ok
    wait_for(lambda: env.counter(f"frames_processed--{LEGIT}") >= k + 10, 20, "tracked on")
    with state.lock:
        assert state.objects[OBJ].state == "tracking"


@pytest.mark.zenoh
@pytest.mark.render
@pytest.mark.timeout(90)
def test_first_use_pins_a_rig_to_its_publishers_token(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model,
                         security=SecurityConfig(pin_rigs="first"))
    with running(cfg) as (svc, ep), client(ep) as s, client(ep) as forger:
        with SensorPublisher(s, "r1", token=RIG_TOKEN) as pub:
            pub.publish_camera_info(K=camera_info().K, width=W, height=H)
            wait_for(lambda: svc.registry.known("r1"), 10, "r1 heard (and pinned)")
            assert svc.rig_auth.pinned("r1")
            stop = threading.Event()

            def frames() -> None:
                rgb = np.zeros((H, W, 3), np.uint8)
                while not stop.is_set():
                    pub.publish_frame(rgb, time.monotonic_ns(), encoding="raw")
                    time.sleep(0.05)

            t = threading.Thread(target=frames, daemon=True)
            t.start()
            try:
                with PoseClient(s) as pc:
                    pos, q = front_pose()
                    assert pc.init("r1", OBJ, catalogue=OBJ, position=pos, orientation=q).ok
                wait_for(lambda: svc.stats.counter("frames_processed--r1") >= 3, 30, "tracked")
                before = {k: svc.stats.counter(f"{k}_dropped_unauthenticated")
                          for k in ("frames", "imu", "camera_info")}
                sent = _forge(forger, 1.5, rig="r1")
                for k, v in sent.items():
                    wait_for(lambda k=k, v=v: svc.stats.counter(f"{k}_dropped_unauthenticated")
                             - before[k] >= v, 10, f"forged {k} on r1 counted")
                n = svc.stats.counter("frames_processed--r1")
                wait_for(lambda: svc.stats.counter("frames_processed--r1") >= n + 5, 20,
                         "r1 tracked on")
                with svc.registry.get("r1").lock:
                    assert svc.registry.get("r1").info.width == W
            finally:
                stop.set()
                t.join(2)
