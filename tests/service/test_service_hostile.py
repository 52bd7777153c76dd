"""Hostile peers against a running service while a legitimate rig tracks.

Real Zenoh peers on 127.0.0.1 (multicast scouting off). Rig ``legit`` is a
FakeRig sending JPEG frames at 20 Hz with one object registered; every test
sends something hostile (bomb frames on its own key, frames stamped ahead,
oversized camera infos, churns of bogus rig ids, bad queries) and checks, by
counters, that the attack was dropped and counted and that the legitimate rig
went on being tracked. Bounded in count and time.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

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
    get,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.bench.hostile import PHASES, run_hostile
from vipose.clients.pose_client import PoseClient
from vipose.protocol import codec
from vipose.protocol.keys import (
    camera_image_key,
    camera_info_key,
    imu_key,
    init_key,
    pose_key,
    remove_key,
    service_attachment,
    stats_key,
)
from vipose.protocol.messages import (
    CameraImage,
    ErrorReply,
    ImuBatch,
    InitRequest,
    ObjectPose,
    RemoveRequest,
    ServiceStats,
)
from vipose.service.node.config import LimitsConfig
from vipose.service.node.service import Service

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(120)]

LEGIT, OBJ = "legit", "sugar_box"
SOI = b"\xff\xd8"
EMPTY_COM = b"\xff\xfe\x00\x02"


@dataclass
class Env:
    svc: Service
    s: zenoh.Session
    rig: FakeRig
    poses: Collector
    svc_endpoint: str

    def counter(self, name: str) -> int:
        return self.svc.stats.counter(name)

    def processed(self) -> int:
        return self.counter(f"frames_processed--{LEGIT}")


@contextlib.contextmanager
def legit_env(tmp: Path, still_model: Path, limits: LimitsConfig | None = None,
              imu_batch: int = 4) -> Iterator[Env]:
    """A service with rig ``legit`` tracking ``OBJ`` (``limits``: default max_rigs 8,
    rig_release_s 1 s; IMU at 200 Hz in batches of ``imu_batch``)."""
    cfg = service_config(tmp, still_model,
                         limits=limits or LimitsConfig(max_rigs=8, rig_release_s=1.0))
    with running(cfg) as (svc, ep), client(ep) as s, \
            FakeRig(s, LEGIT, fps=20, encoding="jpeg", imu_batch=imu_batch) as rig:
        poses = Collector()
        s.declare_subscriber(f"vipose/{LEGIT}/objects/*/pose", poses)
        wait_for(lambda: svc.registry.known(LEGIT), 5, "the legit rig heard")
        [(ok, rep)] = get(s, init_key(LEGIT, OBJ), init_request(OBJ, rig.now()))
        assert ok and rep.ok, rep
        e = Env(svc, s, rig, poses, ep)
        wait_for(lambda: e.processed() >= 5, 20, "the legit rig tracked")
        yield e


@pytest.fixture(scope="module")
def env(tmp_path_factory, still_model):
    """The service the module's tests share (each test checks by counter deltas)."""
    with legit_env(tmp_path_factory.mktemp("hostile"), still_model) as e:
        yield e


def still_tracked(env: Env, frames: int = 10, timeout: float = 20.0) -> None:
    """The legit rig gets ``frames`` more frames processed and its object tracking."""
    n = env.processed()
    wait_for(lambda: env.processed() >= n + frames, timeout, f"{frames} more legit frames")
    state = env.svc.registry.get(LEGIT)
    with state.lock:
        assert state.objects[OBJ].state == "tracking"


def frame(stamp: int, data: bytes, w: int = W, h: int = H) -> bytes:
    return codec.encode(CameraImage(stamp_ns=stamp, frame_id="cam", encoding="jpeg", width=w,
                                    height=h, data=data))


def test_comment_bomb_on_the_legit_key_is_dropped_at_once(env):
    """SOI + 8 MiB (then 1 MiB) of empty comment segments, stamped 2 s ahead, on the
    legit rig's own key: dropped before it reaches the rig's slot (over the byte
    budget; no frame header in the first markers), counted, and the rig goes on."""
    for reason, bomb in (("too_large", SOI + EMPTY_COM * (2 << 20)),  # 8 MiB: the bytes
                         ("decode", SOI + EMPTY_COM * (1 << 18))):  # 1 MiB: the markers
        n = env.counter(f"frames_dropped_{reason}--{LEGIT}")
        env.s.put(camera_image_key(LEGIT), frame(env.rig.now() + 2 * 10**9, bomb))
        wait_for(lambda r=reason, n=n: env.counter(f"frames_dropped_{r}--{LEGIT}") == n + 1,
                 10, f"the bomb counted ({reason})")
    still_tracked(env)


def test_camera_info_beyond_the_pixel_budget_is_refused(env):
    """A CameraInfo claiming 30000x30000: refused (camera_info_errors), no rig made;
    a frame claiming it: dropped as too_large before any decode."""
    errors = env.counter("camera_info_errors")
    env.s.put(camera_info_key("bomber"), codec.encode(camera_info(1, w=30000, h=30000)))
    wait_for(lambda: env.counter("camera_info_errors") == errors + 1, 10, "refused")
    assert env.svc.registry.get("bomber") is None
    big = env.counter("frames_dropped_too_large")
    header = SOI + b"\xff\xc0" + bytes([0, 17, 8, 117, 48, 117, 48, 3]) + b"\x01\x11\x00" * 3
    env.s.put(camera_image_key(LEGIT), frame(env.rig.now(), header, 30000, 30000))
    wait_for(lambda: env.counter("frames_dropped_too_large") == big + 1, 10, "too large")
    still_tracked(env)


def test_legit_poses_keep_their_rate_through_bombs(env):
    """Bombs at 10 Hz on the legit key for 2 s: the legit rig still processes most of
    its 20 Hz frames (counted, not timed: at least 20 of the 40 sent)."""
    bomb = SOI + EMPTY_COM * (1 << 18)
    n = env.processed()
    t_end = time.monotonic() + 2.0
    sent = 0
    while time.monotonic() < t_end:
        env.s.put(camera_image_key(LEGIT), frame(env.rig.now() + 10**9, bomb))
        sent += 1
        time.sleep(0.1)
    assert sent >= 10
    wait_for(lambda: env.processed() >= n + 20, 10, "legit frames through the bombs")
    with env.poses.lock:
        assert np.isfinite(env.poses.items[-1][1].position).all()


def test_frame_stamped_ahead_does_not_move_the_clock(env):
    """The rig's own (valid) image stamped 2 s ahead on its key: dropped as ahead,
    the rig's clock unmoved, so none of the camera's next frames is out of order."""
    ahead = env.counter(f"frames_dropped_ahead--{LEGIT}")
    order = env.counter(f"frames_dropped_out_of_order--{LEGIT}")
    env.s.put(camera_image_key(LEGIT), frame(env.rig.now() + 2 * 10**9, env.rig.image))
    wait_for(lambda: env.counter(f"frames_dropped_ahead--{LEGIT}") == ahead + 1, 10, "ahead")
    still_tracked(env)
    assert env.counter(f"frames_dropped_out_of_order--{LEGIT}") == order
    state = env.svc.registry.get(LEGIT)
    with state.lock:
        assert state.last_stamp <= env.rig.now()


def test_after_a_gap_the_track_is_stale_until_revalidated(env):
    """Frames pause 1.5 s (> stale_after_s): the first poses after the gap say stale,
    then, once the loss criterion has passed revalidate_frames frames, tracking."""
    env.rig.send_frames = False
    time.sleep(1.5)
    with env.poses.lock:
        n = len(env.poses.items)
    env.rig.send_frames = True
    wait_for(lambda: len(env.poses.messages()) >= n + 15, 20, "poses after the gap")
    statuses = [m.status for m in env.poses.messages()[n:]]
    assert statuses[0] == "stale", statuses
    first_ok = statuses.index("tracking")
    assert first_ok == env.svc.config.tracking.revalidate_frames - 1, statuses
    assert statuses[:first_ok] == ["stale"] * first_ok, statuses


def test_a_churn_of_bogus_rig_ids_leaves_bookkeeping_bounded(env, caplog):
    """3,000 bogus rig ids, each a valid CameraInfo and a garbage frame: the stats stay
    decodable by the project's codec (default limits) and small, the log does not
    get a line per id, slots free again once idle, and a new rig can then start."""
    before = len(env.svc.stats.counters())
    frames0, infos0 = env.counter("frames_in"), env.counter("camera_info_in")
    info = codec.encode(camera_info(1))
    n = 3000
    with caplog.at_level("INFO", logger="vipose"):
        for i in range(n):
            env.s.put(camera_info_key(f"bogus{i}"), info)
            env.s.put(camera_image_key(f"bogus{i}"), b"\x00garbage")
        # (legit's frames count too: at least n more)
        wait_for(lambda: env.counter("frames_in") >= frames0 + n, 30, "garbage counted")
        wait_for(lambda: env.counter("camera_info_in") >= infos0 + n, 30, "infos counted")
    # with every slot held, the rest were dropped before decoding
    assert env.counter("camera_info_dropped_rig_limit") > 0
    lines = [r for r in caplog.records if "bogus" in r.getMessage()]
    assert len(lines) < 50, len(lines)
    [(ok, stats)] = get(env.s, stats_key("svc"))
    assert ok and isinstance(stats, ServiceStats)  # get() decoded it with the codec
    assert len(stats.counters) < before + 8 * 40, len(stats.counters)
    assert env.counter("rigs_refused") > 0
    # the bogus rigs go quiet: their slots free (legit keeps its: it has an object)
    wait_for(lambda: len(env.svc.registry.rigs()) == 1, 15, "idle bogus rigs released")
    assert not [k for k in env.svc.stats.counters() if "--bogus" in k]
    assert env.svc.registry.get(LEGIT) is not None
    env.s.put(camera_info_key("late"), info)
    wait_for(lambda: env.svc.registry.known("late"), 5, "the late rig heard")
    [(ok, rep)] = get(env.s, init_key("late", OBJ), init_request(OBJ, 1))
    assert ok and rep.ok, rep
    still_tracked(env)


HOSTILE_AT = ["9" * 5000, "0" * 5000 + "1", "1" * 20, "18446744073709551616", "-1", "1e9",
              "", "+5", " 5", "1_000", "\u0661", "0x10", "9223372036854775807", "1", "nan"]


def test_hostile_pose_queries_get_bad_request_on_concrete_and_wildcard_keys(env):
    """Each bad ``at`` (5,000 digits, beyond 2**63, not decimal, far from the last
    pose): exactly one typed error, bad_request, never internal; the same answer
    on the concrete key and on a wildcard matching it."""
    keys = [pose_key(LEGIT, OBJ), f"vipose/{LEGIT}/objects/*/pose", "vipose/*/objects/*/pose"]
    internal = env.counter("query_internal_errors")
    for at in HOSTILE_AT:
        answers = []
        for key in keys:
            replies = get(env.s, f"{key}?at={at}", timeout=10)
            errors = [m for ok, m in replies if not ok]
            assert len(errors) == 1, (key, at, replies)
            assert isinstance(errors[0], ErrorReply) and errors[0].code == "bad_request"
            assert len(errors[0].message) < 1000
            answers.append(errors[0].code)
        assert len(set(answers)) == 1
    assert env.counter("query_internal_errors") == internal
    still_tracked(env, frames=3)


def test_implausible_imu_poses_and_meshes_are_refused(env):
    """Gyro 1e6 rad/s and accel 1e30 m/s^2 on the legit rig's IMU key: those samples
    dropped and counted (the plausible one of the batch kept), the track unharmed;
    an init 1e6 m away and a mesh 1e300 m across: refused, naming the limit."""
    t = env.rig.now()
    n = env.counter(f"imu_samples_implausible--{LEGIT}")
    batch = ImuBatch(frame_id="imu", stamp_ns=np.array([t - 2, t - 1, t], np.int64),
                     accel=np.array([[0, -9.81, 0], [0, 1e30, 0], [0, -9.81, 0]]),
                     gyro=np.array([[1e6, 0, 0], [0, 0, 0], [0, 0, 0]]),
                     orientation=np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)))
    env.s.put(imu_key(LEGIT), codec.encode(batch))
    wait_for(lambda: env.counter(f"imu_samples_implausible--{LEGIT}") == n + 2, 10, "counted")
    still_tracked(env)
    far = InitRequest(object="far", stamp_ns=t, position=np.array([0.0, 0.0, 1e6]),
                      orientation=np.array([0.0, 0.0, 0.0, 1.0]), catalogue="sugar_box")
    [(ok, rep)] = get(env.s, init_key(LEGIT, "far"), far)
    assert ok and not rep.ok and "limits.max_distance_m" in rep.error, rep
    huge = (b"v 0 0 0\nv 1e300 0 0\nv 0 1e300 0\nv 0 0 1e300\n"
            b"f 1 2 3\nf 1 3 4\nf 1 2 4\nf 2 3 4\n")
    [(ok, rep)] = get(env.s, init_key(LEGIT, "huge"),
                      init_request("huge", t, mesh=huge, fmt="obj"))
    assert ok and not rep.ok and "max_mesh_extent_m" in rep.error, rep
    state = env.svc.registry.get(LEGIT)
    with state.lock:
        assert set(state.objects) == {OBJ}


def test_imu_batch_stamped_off_the_clock_is_dropped(env):
    """One IMU batch stamped 4 s ahead (it would make every real sample 'too old' for
    4 s) and one stamped 0 (it would be taken as a restarted IMU clock) on the legit
    rig's key: both dropped and counted; the real IMU goes on into the buffer."""
    t = env.rig.now()
    n = env.counter(f"imu_dropped_off_clock--{LEGIT}")
    resets = env.svc.stats_snapshot().counters.get(f"imu_clock_resets--{LEGIT}", 0)
    for stamp in (t + 4 * 10**9, 0):
        env.s.put(imu_key(LEGIT), codec.encode(env.rig._imu_batch(np.array([stamp]))))
    wait_for(lambda: env.counter(f"imu_dropped_off_clock--{LEGIT}") == n + 2, 10, "counted")
    c0 = env.svc.stats_snapshot().counters
    wait_for(lambda: env.svc.stats_snapshot().counters[f"imu_added--{LEGIT}"]
             >= c0[f"imu_added--{LEGIT}"] + 40, 10, "real IMU still added")
    c = env.svc.stats_snapshot().counters
    assert c[f"imu_too_old--{LEGIT}"] == c0[f"imu_too_old--{LEGIT}"]
    assert c.get(f"imu_clock_resets--{LEGIT}", 0) == resets
    still_tracked(env)


def test_pose_client_rejects_forged_poses(env):
    """Poses put on the legit rig's pose key by another peer, 4.7 m off, without an
    attachment or naming an instance that is not live: a watch with
    require_service counts them untrusted and keeps taking the service's poses."""
    forged = codec.encode(ObjectPose(rig=LEGIT, object=OBJ, stamp_ns=env.rig.now(),
                                     frame_id="cam", position=[4.7, 0.0, 0.5],
                                     orientation=[0.0, 0.0, 0.0, 1.0], status="tracking",
                                     confidence=1.0))
    with client(env.svc_endpoint) as forger, PoseClient(env.s) as pc:
        w = pc.watch(LEGIT, OBJ, require_service=True, queue_size=1000)
        wait_for(lambda: w.received >= 3, 10, "the service's poses through the watch")
        for i in range(50):
            forger.put(pose_key(LEGIT, OBJ), forged,
                       attachment=None if i % 2 else service_attachment("evil"))
        wait_for(lambda: w.untrusted == 50, 10, "the forged poses counted")
        n = w.received
        wait_for(lambda: w.received >= n + 3, 10, "the service's poses still taken")
        taken = []
        while (p := w.get(0)) is not None:
            taken.append(p)
        assert taken and all(abs(p.position[0]) < 1.0 for p in taken)


def test_reinit_of_a_tracking_object_only_when_allowed(tmp_path, still_model):
    """limits.reinit_tracking = false: an init with another mesh on a tracking object
    is refused (the object keeps its mesh and tracks on); after a remove it is taken."""
    cfg = service_config(tmp_path, still_model, limits=LimitsConfig(reinit_tracking=False))
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s, "r", fps=20) as rig:
        wait_for(lambda: svc.registry.known("r"), 5, "rig heard")
        [(ok, rep)] = get(s, init_key("r", "box"), init_request("box", rig.now(),
                                                                catalogue="sugar_box"))
        assert ok and rep.ok, rep
        wait_for(lambda: svc.stats.counter("frames_processed--r") >= 3, 20, "tracking")
        sha = rep.details["mesh_sha256"]
        [(ok, rep)] = get(s, init_key("r", "box"), init_request("box", rig.now(),
                                                                catalogue="cracker_box"))
        assert ok and not rep.ok and "reinit_tracking" in rep.error, rep
        with svc.registry.get("r").lock:
            assert svc.registry.get("r").objects["box"].mesh.sha256 == sha
        [(ok, rep)] = get(s, remove_key("r", "box"), RemoveRequest(object="box"))
        assert ok and rep.ok, rep
        [(ok, rep)] = get(s, init_key("r", "box"), init_request("box", rig.now(),
                                                                catalogue="cracker_box"))
        assert ok and rep.ok, rep


@pytest.mark.timeout(300)
def test_bounded_hostile_run(tmp_path, still_model):
    """Every phase of vipose-soak --hostile, 40 cases each (360 in all), while
    rig 'legit2' (25 Hz) and 'legit' track: no internal reply, the stats decode,
    both rigs got poses in every phase (each phase lasts until legit2 has 5 poses
    in it, 10 s more at most: counts, not a 0.5 s window on a loaded host), the
    newcomer started during the churn, and the attacks were counted. On a service
    of its own (its rigs and attackers would otherwise stay in the shared one's
    bookkeeping, e.g. the bogus-rig churn test's)."""
    with legit_env(tmp_path, still_model) as env:
        before = {k: env.counter(k) for k in ("frames_dropped_ahead", "imu_samples_implausible",
                                              "frames_dropped_too_large", "camera_info_errors")}
        n = env.processed()
        res = run_hostile(env.svc, env.svc_endpoint, cases_per_phase=40, legit="legit2",
                          timeout_s=200, calm_s=1.0, min_legit_poses=5,
                          max_phase_wait_s=10.0)
        assert res.internal_replies == 0 and "error:internal" not in res.answers
        assert res.stats_decodes and res.stats_counters < 2000
        assert set(res.phases) == set(PHASES)
        assert sum(res.cases.values()) == 40 * (len(PHASES) - 1)  # (calm: none)
        for phase, fig in res.phases.items():
            assert fig["legit_pose_hz"] > 0, (phase, fig)
            assert fig["legit_poses"] >= 5, (phase, fig)
        assert res.phases["churn"]["newcomer_init_s"] is not None  # the newcomer started
        assert res.phases["churn"]["newcomer_poses"] > 0
        assert 0 < res.state_bytes < env.svc.config.limits.max_state_bytes
        for name, value in before.items():
            assert env.counter(name) > value, name
        assert env.processed() > n
        still_tracked(env)


class Churn(threading.Thread):
    """Bogus rig ids, each a valid CameraInfo, a valid frame and an IMU batch, from
    a session of its own at up to ``rate`` ids a second: ``n`` ids or ``seconds``,
    whichever ends first (``ids`` counts the ids sent so far)."""

    def __init__(self, endpoint: str, n: int, rate: float, seconds: float,
                 image: bytes) -> None:
        super().__init__(daemon=True, name="churn")
        self.endpoint, self.n, self.rate, self.seconds = endpoint, n, rate, seconds
        self.info = codec.encode(camera_info(1))
        self.image = image
        self.ids = 0
        self.stop_now = threading.Event()

    def run(self) -> None:
        with client(self.endpoint) as s:
            t0 = time.monotonic()
            for i in range(self.n):
                if self.stop_now.is_set() or time.monotonic() - t0 > self.seconds:
                    break
                rig, now = f"churn{i}", time.monotonic_ns()
                s.put(camera_info_key(rig), self.info)
                s.put(camera_image_key(rig), frame(now, self.image))
                s.put(imu_key(rig), codec.encode(ImuBatch(
                    frame_id="imu", stamp_ns=np.array([now], np.int64),
                    accel=np.array([[0.0, -9.81, 0.0]]), gyro=np.zeros((1, 3)),
                    orientation=np.array([[0.0, 0.0, 0.0, 1.0]]))))
                self.ids = i + 1
                time.sleep(max(0.0, t0 + self.ids / self.rate - time.monotonic()))


def test_a_new_rig_starts_during_a_churn_of_bogus_rig_ids(tmp_path, still_model, caplog):
    """While bogus rig ids churn (each a valid CameraInfo, frame and IMU batch; up to
    4,000 ids at 300 a second, every slot of max_rigs = 8 taken within a second;
    rig_release_s the default 30 s, so no slot frees by idleness), a new real rig
    starts: it takes a churned id's slot, its init is accepted and it gets poses
    before the churn ends; the legit rig keeps tracking, the log gets no line per
    bogus id and the stats stay decodable."""
    with legit_env(tmp_path, still_model, LimitsConfig(max_rigs=8)) as env, \
            caplog.at_level("INFO", logger="vipose"):
        churn = Churn(env.svc_endpoint, n=4000, rate=300.0, seconds=40.0,
                      image=env.rig.image)
        churn.start()
        try:
            wait_for(lambda: env.counter("rigs_refused") > 0, 10, "every slot taken")
            with FakeRig(env.s, "newcomer", fps=20, encoding="jpeg") as rig:
                wait_for(lambda: env.svc.registry.known("newcomer"), 15, "newcomer heard")
                deadline = time.monotonic() + 15
                while True:
                    [(ok, rep)] = get(env.s, init_key("newcomer", OBJ),
                                      init_request(OBJ, rig.now()))
                    if ok and rep.ok or time.monotonic() > deadline:
                        break
                    time.sleep(0.2)
                assert ok and rep.ok, rep
                wait_for(lambda: env.counter("frames_processed--newcomer") >= 20, 20,
                         "newcomer tracked")
                assert churn.is_alive() and churn.ids < churn.n, churn.ids  # still churning
                wait_for(lambda: len(env.poses.messages()) > 0, 5, "legit poses")
                still_tracked(env)
        finally:
            churn.stop_now.set()
            churn.join(10)
        assert churn.ids > 300
        assert env.counter("rigs_evicted") > 0 and env.counter("rigs_released") == 0
        lines = [r for r in caplog.records if "churn" in r.getMessage()]
        assert len(lines) < 50, (len(lines), [r.getMessage() for r in lines[:5]])
        # decodable is the point, not how fast a host loaded by the churn answers
        [(ok, stats)] = get(env.s, stats_key("svc"), timeout=30.0)
        assert ok and isinstance(stats, ServiceStats)


def test_a_flood_on_one_rigs_keys_is_throttled_without_starving_others(tmp_path, still_model):
    """Bursts of valid frames, IMU batches and camera infos (ten times each per-rig
    rate) and 50 inits (5 s at most) on rig ``flooder``'s keys: the excess is
    dropped and counted per rig (throttled inits answered unavailable), the legit
    rig's messages (under the same per-rig rates) are never throttled and it keeps
    tracking."""
    # the shared budget of ids without a slot low too: should the flooder lose its slot,
    # its messages are judged by that one. Each rate is twice the legit rig's (20 frames,
    # 20 IMU batches of 10 samples, 1 camera info a second) and well under what a loaded
    # host's callbacks take in (about 100 IMU batches a second measured on a loaded CI
    # host, where a limit of 100 was not reached in 30 s of bursts)
    limits = LimitsConfig(max_rigs=8, rig_frames_per_s=40, rig_imu_batches_per_s=40,
                          rig_camera_infos_per_s=10, rig_control_queries_per_s=5,
                          unknown_rig_messages_per_s=10)
    with legit_env(tmp_path, still_model, limits, imu_batch=10) as env, \
            client(env.svc_endpoint) as s:
        s.put(camera_info_key("flooder"), codec.encode(camera_info(1)))
        wait_for(lambda: env.svc.registry.known("flooder"), 5, "the flooder heard")
        n = env.processed()
        img = frame(env.rig.now(), env.rig.image)
        imu = codec.encode(env.rig._imu_batch(np.array([env.rig.now()])))
        info = codec.encode(camera_info(1))
        # bursts of 10x each bucket's one-second worth, again until the limit shows (a
        # host slowed by the previous test may deliver one burst slower than the rate)
        for kind, key, payload, n in (
                ("frames_dropped_throttled", camera_image_key("flooder"), img, 400),
                ("imu_dropped_throttled", imu_key("flooder"), imu, 1000),
                ("camera_info_dropped_throttled", camera_info_key("flooder"), info, 100)):
            deadline = time.monotonic() + 30.0
            while env.counter(kind) == 0:  # (the flooder's per-rig copy exists only while
                # it is live; the legit rig's copy stays 0, checked below)
                assert time.monotonic() < deadline, f"{kind}: not throttled after bursts"
                for _ in range(n):
                    s.put(key, payload)
                time.sleep(0.5)
        answers = []
        t_end = time.monotonic() + 5.0
        for i in range(50):
            if time.monotonic() > t_end:
                break
            # (naming another object than its key: a cheap bad_request when let through)
            answers += get(s, init_key("flooder", f"o{i}"), init_request(OBJ, 1))
        for kind in ("frames_dropped_throttled", "imu_dropped_throttled",
                     "camera_info_dropped_throttled", "queries_throttled"):
            wait_for(lambda k=kind: env.counter(k) > 0, 10, kind)
            assert env.counter(f"{kind}--{LEGIT}") == 0, kind
        unavailable = [m for ok, m in answers if not ok and m.code == "unavailable"]
        assert unavailable and "rig_control_queries_per_s" in unavailable[0].message
        codes = [m.code for ok, m in answers if not ok]
        assert len(codes) == len(answers) and set(codes) == {"bad_request", "unavailable"}
        wait_for(lambda: env.processed() >= n + 20, 20, "legit frames through the flood")
        still_tracked(env)
