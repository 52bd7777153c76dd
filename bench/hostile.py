"""``vipose-soak --hostile``: hostile peers against a service while a legitimate rig tracks.

A service runs in this process (its counters and memory read directly); a
child process runs a legitimate rig (``legit``: 25 Hz JPEG frames, 200 Hz IMU,
one object) and an attacker session, over Zenoh on loopback, which sends
phases of hostile cases (:data:`PHASES`): first ``calm`` (no attack: the
baseline pose rate on the same host), then random bytes and mutated messages on
every sensor key, the legitimate rig's included; bomb frames, camera infos and
meshes; frames stamped ahead on the legitimate key; a churn of bogus rig ids,
during which a second real rig (``newcomer``) starts and asks for an init;
implausible IMU; bad queries on concrete and wildcard keys; a burst of inits; a
flood of valid frames, IMU, camera infos and inits on one other rig's keys
(``flooder``, per-key rate limits).

Reported per phase: cases sent by kind, query answers (error reply by code,
refused reply, ok, silence), resident memory (``VmRSS``) at its end, the
legitimate rig's poses per second during it (the newcomer's too, and how long
its init took to be accepted), and at the end whether the
service's ``ServiceStats`` still decodes with the project's codec. Targets
(``--min-pose-hz``, ``--max-rss-mb``): the legitimate rig keeps its rate through
every phase, memory stays inside the budget, no ``internal`` reply. The suite
runs a short version (``tests/service/test_service_hostile.py``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from vipose.protocol.cli_args import add_json_option, write_json

from .common import loopback_endpoint, peer_config, wait_linked

__all__ = ["PHASES", "HostileResult", "main", "mutate", "run_hostile"]

PHASES = ("calm", "random", "mutated", "bombs", "ahead", "churn", "imu", "queries", "inits",
          "flood")
LEGIT, OBJ, NEWCOMER, FLOODER = "legit", "sugar_box", "newcomer", "flooder"
W, H, FPS = 160, 120, 25.0


def mutate(doc: dict, rng: np.random.Generator, n_fields: int = 1) -> dict:
    """A copy of a message's wire map with ``n_fields`` fields replaced by hostile
    values (wrong types, huge / negative / NaN numbers, long strings, nesting)."""
    out = dict(doc)
    values: list[Any] = [None, -1, 2**63, 2**64 - 1, float("nan"), float("inf"), 1e300, "",
                         "x" * 5000, b"", b"\xff" * 64, [1, 2, 3], {"a": 1}, True, 0,
                         {"dtype": "<f8", "shape": [10**9, 3], "data": b""}]
    for key in rng.choice(sorted(out), size=min(n_fields, len(out)), replace=False):
        out[str(key)] = values[int(rng.integers(len(values)))]
    return out


@dataclass
class HostileResult:
    """What one hostile run saw (see the module docstring)."""

    phases: dict[str, dict[str, Any]] = field(default_factory=dict)
    answers: Counter = field(default_factory=Counter)
    cases: Counter = field(default_factory=Counter)
    stats_decodes: bool = False
    stats_counters: int = 0
    internal_replies: int = 0
    state_bytes: int = 0
    counters: dict[str, int] = field(default_factory=dict)

    def figures(self) -> dict[str, Any]:
        """Everything as plain JSON values."""
        return {"phases": self.phases, "answers": dict(self.answers), "cases": dict(self.cases),
                "total_cases": sum(self.cases.values()), "stats_decodes": self.stats_decodes,
                "stats_counters": self.stats_counters,
                "internal_replies": self.internal_replies, "state_bytes": self.state_bytes,
                "counters": self.counters}


class _LegitRig:
    """The legitimate rig: camera info every second, 200 Hz IMU in batches of 4,
    JPEG frames of a fixed random texture at 25 Hz, stamps on the monotonic clock."""

    def __init__(self, session: Any, rig: str = LEGIT) -> None:
        import cv2

        from vipose.protocol import codec
        from vipose.protocol.keys import camera_image_key, camera_info_key, imu_key
        from vipose.protocol.messages import CameraImage, CameraInfo, ImuBatch

        self._codec, self._image_cls, self._imu_cls = codec, CameraImage, ImuBatch
        tex = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
        self.jpeg = cv2.imencode(".jpg", tex)[1].tobytes()
        K = np.array([[150.0, 0, (W - 1) / 2], [0, 150.0, (H - 1) / 2], [0, 0, 1]])
        self.info = codec.encode(CameraInfo(stamp_ns=0, frame_id="cam", width=W, height=H,
                                            K=K, distortion_model="none", D=np.zeros(0),
                                            T_cam_imu=np.eye(4)))
        self.session = session
        self.rig = rig
        self.keys = (camera_image_key(rig), imu_key(rig), camera_info_key(rig))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="legit-rig")

    def frame(self, stamp: int) -> bytes:
        return self._codec.encode(self._image_cls(stamp_ns=stamp, frame_id="cam",
                                                  encoding="jpeg", width=W, height=H,
                                                  data=self.jpeg))

    def imu(self, stamps: np.ndarray) -> bytes:
        n = len(stamps)
        return self._codec.encode(self._imu_cls(
            frame_id="imu", stamp_ns=stamps, accel=np.tile([0.0, -9.81, 0.0], (n, 1)),
            gyro=np.zeros((n, 3)), orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))))

    def _run(self) -> None:
        img, imu, info = self.keys
        next_imu = next_frame = next_info = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_info:
                self.session.put(info, self.info)
                next_info = now + 1.0
            if now >= next_imu:
                t = time.monotonic_ns()
                self.session.put(imu, self.imu(t - np.arange(3, -1, -1, dtype=np.int64)
                                               * 5_000_000))
                next_imu += 0.02
            if now >= next_frame:
                self.session.put(img, self.frame(time.monotonic_ns()))
                next_frame += 1.0 / FPS
            self._stop.wait(max(0.0, min(next_imu, next_frame) - time.monotonic()))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)


#: Counters of the final ServiceStats kept in the result (totals and per rig).
_REPORTED = ("throttled", "rigs_", "dropped_rig_limit", "frames_in", "frames_processed",
             "frames_dropped", "queries_dropped", "query_internal_errors")

Case = tuple[str, str, bytes, bool]  # kind, key (selector), payload, is a query


def _cases(phase: str, n: int, rng: np.random.Generator, rig: _LegitRig) -> Iterator[Case]:
    """``n`` hostile cases of ``phase`` (see :data:`PHASES`)."""
    from vipose.protocol import codec
    from vipose.protocol.keys import (
        camera_image_key,
        camera_info_key,
        imu_key,
        init_key,
        pose_key,
        reset_key,
    )
    from vipose.protocol.messages import InitRequest, ResetRequest

    now = time.monotonic_ns
    img_doc = msgpack.unpackb(rig.frame(now()), raw=False)
    imu_doc = msgpack.unpackb(rig.imu(np.array([now()], np.int64)), raw=False)
    info_doc = msgpack.unpackb(rig.info, raw=False)
    pose0 = (np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.0, 1.0]))
    init = InitRequest(object=OBJ, stamp_ns=1, position=pose0[0], orientation=pose0[1],
                       catalogue=OBJ)
    init_doc = msgpack.unpackb(codec.encode(init), raw=False)
    reset_doc = msgpack.unpackb(codec.encode(ResetRequest(
        object=OBJ, stamp_ns=1, position=pose0[0], orientation=pose0[1])), raw=False)
    stream_keys = (camera_image_key, imu_key, camera_info_key)
    docs = (img_doc, imu_doc, info_doc)
    legit = rig.rig
    for i in range(n):
        target = legit if i % 2 else f"h{int(rng.integers(50))}"
        if phase == "random":
            k = int(rng.integers(3))
            yield ("random bytes", stream_keys[k](target),
                   rng.bytes(int(rng.integers(0, 2000))), False)
        elif phase == "mutated":
            k = int(rng.integers(3))
            doc = mutate(docs[k], rng, int(rng.integers(1, 4)))
            yield ("mutated " + ("image", "imu", "info")[k], stream_keys[k](target),
                   msgpack.packb(doc, use_bin_type=True), False)
        elif phase == "bombs":
            j = i % 4
            if j == 0:
                yield ("comment bomb frame", camera_image_key(legit), codec.encode(
                    rig._image_cls(stamp_ns=now() + 2 * 10**9, frame_id="cam", encoding="jpeg",
                                   width=W, height=H,
                                   data=b"\xff\xd8" + b"\xff\xfe\x00\x02" * (1 << 18))), False)
            elif j == 1:
                doc = dict(info_doc, width=30000, height=30000)
                yield ("30000x30000 camera info", camera_info_key(f"bomb{i}"),
                       msgpack.packb(doc, use_bin_type=True), False)
            elif j == 2:
                obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 600_000
                req = InitRequest(object=f"big{i}", stamp_ns=1, position=pose0[0],
                                  orientation=pose0[1], mesh_bytes=obj, mesh_format="obj")
                yield ("600k-face OBJ init", init_key(legit, f"big{i}"), codec.encode(req), True)
            else:
                doc = dict(img_doc, width=30000, height=30000)
                yield ("frame claiming 30000x30000", camera_image_key(legit),
                       msgpack.packb(doc, use_bin_type=True), False)
        elif phase == "ahead":
            yield ("legit frame stamped 2 s ahead", camera_image_key(legit),
                   rig.frame(now() + int(rng.integers(1, 5)) * 10**9), False)
        elif phase == "churn":
            yield ("bogus rig id churn", camera_info_key(f"churn{i}"), rig.info, False)
        elif phase == "flood":
            k = i % 8
            if k == 0:
                yield ("flood: init on one rig", init_key(FLOODER, f"f{i}"),
                       codec.encode(init), True)
            elif k == 1:
                yield ("flood: camera info on one rig", camera_info_key(FLOODER), rig.info,
                       False)
            elif k < 5:
                yield ("flood: frames on one rig", camera_image_key(FLOODER),
                       rig.frame(now()), False)
            else:
                yield ("flood: IMU on one rig", imu_key(FLOODER),
                       rig.imu(np.array([now()], np.int64)), False)
        elif phase == "imu":
            doc = dict(imu_doc)
            bad = np.array([[0.0, 1e30, 0.0]]) if i % 2 else np.array([[1e6, 0.0, 0.0]])
            doc["accel" if i % 2 else "gyro"] = {"dtype": "<f8", "shape": [1, 3],
                                                 "data": bad.tobytes()}
            yield ("implausible IMU", imu_key(target), msgpack.packb(doc, use_bin_type=True),
                   False)
        elif phase == "queries":
            at = ("9" * 5000, "1" * 20, "-1", "", "1e9", "9223372036854775807")[i % 6]
            j = i % 5
            if j == 0:
                yield ("pose ?at= concrete", f"{pose_key(legit, OBJ)}?at={at}", b"", True)
            elif j == 1:
                yield ("pose ?at= wildcard", f"vipose/*/objects/*/pose?at={at}", b"", True)
            elif j == 2:
                yield ("init random bytes", init_key(legit, OBJ),
                       rng.bytes(int(rng.integers(1, 500))), True)
            elif j == 3:
                yield ("reset mutated", reset_key(legit, OBJ), msgpack.packb(
                    mutate(reset_doc, rng, 2), use_bin_type=True), True)
            else:
                yield ("init mutated", init_key(legit, OBJ), msgpack.packb(
                    mutate(init_doc, rng, 2), use_bin_type=True), True)
        elif phase == "inits":
            req = InitRequest(object=f"x{i}", stamp_ns=1, position=pose0[0],
                              orientation=pose0[1], catalogue=OBJ)
            yield ("init burst on a bogus rig", init_key(f"nobody{i % 7}", f"x{i}"),
                   codec.encode(req), True)


def _answer(session: Any, selector: str, payload: bytes) -> str:
    """One query's outcome: ``error:<code>``, ``refused``, ``ok``, ``silence`` or
    ``timeout`` (Zenoh's own error reply: a queryable did not finish in 5 s)."""
    from vipose.protocol import codec
    from vipose.protocol.errors import ProtocolError
    from vipose.protocol.messages import ErrorReply, Reply

    kw = {"payload": payload} if payload else {}
    outcome = "silence"
    for rep in session.get(selector, timeout=5.0, **kw):
        if rep.ok is None:
            try:
                outcome = "error:" + codec.decode(rep.err.payload.to_bytes(), ErrorReply).code
            except ProtocolError:
                outcome = "timeout"
        else:
            msg = codec.decode(rep.ok.payload.to_bytes())
            outcome = "refused" if isinstance(msg, Reply) and not msg.ok else \
                outcome if outcome.startswith("error") else "ok"
    return outcome


def _session(endpoint: str) -> Any:
    """A loopback peer linked to ``endpoint``, multicast scouting off."""
    import zenoh

    session = zenoh.open(peer_config(connect=endpoint))
    if not wait_linked(session, 10):
        raise RuntimeError(f"no link to {endpoint}")
    return session


def _init(session: Any, rig: str, timeout_s: float) -> float | None:
    """Ask for ``OBJ``'s init on ``rig`` until accepted: seconds it took, None if it
    was refused for ``timeout_s`` (an init is refused while the rig is not heard)."""
    from vipose.protocol import codec
    from vipose.protocol.keys import init_key
    from vipose.protocol.messages import InitRequest

    t0 = time.monotonic()
    while True:
        req = InitRequest(object=OBJ, stamp_ns=time.monotonic_ns(),
                          position=np.array([0.0, 0.0, 0.5]),
                          orientation=np.array([0.0, 0.0, 0.0, 1.0]), catalogue=OBJ)
        if _answer(session, init_key(rig, OBJ), codec.encode(req)) == "ok":
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout_s:
            return None
        time.sleep(0.2)


class _Newcomer(threading.Thread):
    """A second legitimate rig started during the churn, asking for its init (on a
    session of its own) until accepted; ``init_s``: how long that took;
    ``posed`` is set at its first pose (a loaded host may take seconds more)."""

    def __init__(self, endpoint: str, timeout_s: float) -> None:
        super().__init__(daemon=True, name="newcomer")
        self.endpoint, self.timeout_s = endpoint, timeout_s
        self.init_s: float | None = None
        self.done = threading.Event()
        self.posed = threading.Event()
        self.stop_rig = threading.Event()

    def run(self) -> None:
        session = _session(self.endpoint)
        sub = session.declare_subscriber(f"vipose/{NEWCOMER}/objects/*/pose",
                                         lambda _s: self.posed.set())
        rig = _LegitRig(session, NEWCOMER)
        rig.start()
        try:
            self.init_s = _init(session, NEWCOMER, self.timeout_s)
            self.done.set()
            self.stop_rig.wait(self.timeout_s + 60)
        finally:
            self.done.set()
            rig.stop()
            sub.undeclare()
            session.close()


def _attack(endpoint: str, phases: Sequence[str], cases_per_phase: int, seed: int,
            legit: str, conn: Any, rate_hz: float = 0.0, calm_s: float = 5.0,
            wait_parent: bool = False) -> None:
    """The child process: the legitimate rig and the attacker, reporting each phase's
    start and end to the parent through ``conn`` (a multiprocessing pipe end);
    ``wait_parent``: each phase ends only when the parent answers its ``sent``."""
    from vipose.protocol.keys import camera_info_key

    phase = "start"
    try:
        session = _session(endpoint)
        rig = _LegitRig(session, legit)
        rig.start()
        if _init(session, legit, 15.0) is None:
            raise RuntimeError("the legitimate rig's init was refused for 15 s")
        time.sleep(1.0)
        rng = np.random.default_rng(seed)
        newcomer = None
        for phase in phases:
            conn.send(("start", phase))
            kinds: Counter = Counter()
            answers: Counter = Counter()
            extra: dict[str, Any] = {}
            t_phase = time.monotonic()
            if phase == "calm":
                time.sleep(calm_s)
            if phase == "flood":
                session.put(camera_info_key(FLOODER), rig.info)  # a live rig to flood
                time.sleep(0.2)
            for i, (kind, key, payload, query) in enumerate(
                    _cases(phase, cases_per_phase, rng, rig)):
                if rate_hz > 0:  # paced: case i not before i / rate_hz into the phase
                    time.sleep(max(0.0, t_phase + i / rate_hz - time.monotonic()))
                if phase == "churn" and newcomer is None and i >= cases_per_phase // 2:
                    newcomer = _Newcomer(endpoint, timeout_s=30.0)
                    newcomer.start()
                kinds[kind] += 1
                if query:
                    answers[_answer(session, key, payload)] += 1
                else:
                    session.put(key, payload)
                    if phase == "bombs":
                        time.sleep(0.01)  # a bomb per 10 ms at most: a flood is "random"
            if newcomer is not None and phase == "churn":
                # tracked for 2 s from its first pose, then stopped: the later phases
                # measure one rig again
                extra["newcomer_init_during_churn"] = newcomer.init_s is not None
                newcomer.done.wait(35.0)
                extra["newcomer_init_s"] = (None if newcomer.init_s is None
                                            else round(newcomer.init_s, 2))
                if newcomer.init_s is not None:
                    newcomer.posed.wait(20.0)
                time.sleep(2.0)
                newcomer.stop_rig.set()
                newcomer.join(5)
            time.sleep(0.5)  # the last cases handled
            if wait_parent:
                conn.send(("sent", phase))
                conn.recv()
            conn.send(("end", phase, dict(kinds), dict(answers), extra))
        rig.stop()
        session.close()
        conn.send(("done",))
    except Exception as e:  # reported, not raised: the parent says what failed
        where = traceback.extract_tb(e.__traceback__)[-3:]
        conn.send(("error", f"{type(e).__name__}: {e} (in phase {phase!r}, at "
                   + "; ".join(f"{f.name}:{f.lineno}" for f in where) + ")"))


def run_hostile(svc: Any, endpoint: str, *, cases_per_phase: int = 200,
                phases: Sequence[str] = PHASES, seed: int = 0, legit: str = LEGIT,
                rss_mb: Callable[[], float] | None = None,
                progress: Callable[[str], None] | None = None,
                timeout_s: float = 3600.0, rate_hz: float = 0.0,
                calm_s: float = 5.0, min_legit_poses: int = 0,
                max_phase_wait_s: float = 10.0) -> HostileResult:
    """Run the phases against ``svc`` (a started
    :class:`~vipose.service.node.service.Service` in this process, listening on
    ``endpoint``) and report (see the module docstring). The legitimate rig and the
    attacker run in a child process, so that their Python work does not compete
    with the service for this process's GIL; the legitimate rig's poses, the
    memory and the stats are measured here. ``rate_hz`` > 0 paces the cases
    (per second); 0 sends them as fast as the attacker can. ``calm_s``: the
    length of the ``calm`` phase (no attack), seconds. ``min_legit_poses`` > 0:
    a phase whose cases are sent goes on (the legitimate rig tracking) until the
    legitimate rig has that many poses in it, or ``max_phase_wait_s`` more seconds
    (a short phase on a loaded host may otherwise see none)."""
    import multiprocessing

    from vipose.protocol import codec
    from vipose.protocol.keys import stats_key
    from vipose.protocol.messages import ServiceStats

    if rss_mb is None:
        from .soak import _rss_mb as rss_mb
    res = HostileResult()
    session = _session(endpoint)
    poses: list[float] = []
    new_poses: list[float] = []
    subs = [session.declare_subscriber(f"vipose/{r}/objects/*/pose",
                                       lambda _s, got=got: got.append(time.monotonic()))
            for r, got in ((legit, poses), (NEWCOMER, new_poses))]
    ctx = multiprocessing.get_context("spawn")
    here, there = ctx.Pipe()
    child = ctx.Process(target=_attack, args=(endpoint, list(phases), cases_per_phase, seed,
                                              legit, there, rate_hz, calm_s,
                                              min_legit_poses > 0), daemon=True)
    child.start()
    deadline = time.monotonic() + timeout_s
    try:
        t0, n0, m0 = time.monotonic(), 0, 0
        while True:
            if not here.poll(max(0.0, deadline - time.monotonic())):
                raise RuntimeError(f"the hostile run did not finish within {timeout_s:g} s")
            msg = here.recv()
            if msg[0] == "error":
                raise RuntimeError(f"the hostile run failed: {msg[1]}")
            if msg[0] == "done":
                break
            if msg[0] == "start":
                t0, n0, m0 = time.monotonic(), len(poses), len(new_poses)
                continue
            if msg[0] == "sent":
                until = min(deadline, time.monotonic() + max_phase_wait_s)
                while len(poses) - n0 < min_legit_poses and time.monotonic() < until:
                    time.sleep(0.05)
                here.send(("go",))
                continue
            _, phase, kinds, answers, extra = msg
            now = time.monotonic()
            dt = now - t0
            rate = (len(poses) - n0) / dt if dt > 0 else 0.0
            res.phases[phase] = {"cases": kinds, "answers": answers, "seconds": round(dt, 2),
                                 "legit_poses": len(poses) - n0, "legit_pose_hz": round(rate, 1),
                                 "rss_mb": round(rss_mb(), 1),
                                 **extra}
            got = new_poses[m0:]
            if got:  # the newcomer's poses in this phase, and the legit rig's beside them
                fig = res.phases[phase]
                a, b = got[0], got[-1]
                fig["newcomer_poses"] = len(got)
                fig["newcomer_pose_hz"] = round((len(got) - 1) / (b - a), 1) if b > a else 0.0
                inside = sum(a <= t <= b for t in poses[n0:])
                fig["legit_pose_hz_beside_newcomer"] = round(inside / (b - a), 1) \
                    if b > a else 0.0
                # the attack's effect alone: outside the two rigs' shared CPU time
                alone = dt - (b - a)
                fig["legit_pose_hz_alone"] = round((len(poses) - n0 - inside) / alone, 1) \
                    if alone > 0 else 0.0
            res.cases.update(kinds)
            res.answers.update(answers)
            res.internal_replies += answers.get("error:internal", 0)
            if progress:
                newcomer = {k: v for k, v in res.phases[phase].items() if "newcomer" in k}
                progress(f"{phase}: {sum(kinds.values())} cases in {dt:.1f} s, legit "
                         f"{rate:.1f} poses/s, RSS {rss_mb():.0f} MB, answers {answers}"
                         + (f", {newcomer}" if newcomer else ""))
        for rep in session.get(stats_key(svc.instance), timeout=5.0):
            if rep.ok is not None:
                stats = codec.decode(rep.ok.payload.to_bytes(), ServiceStats)
                res.stats_decodes = True
                res.stats_counters = len(stats.counters)
                res.counters = {k: v for k, v in sorted(stats.counters.items())
                                if any(w in k for w in _REPORTED) and (
                                    "--" not in k or k.split("--")[1] in (legit, NEWCOMER,
                                                                          FLOODER))}
        if svc.store is not None:
            res.state_bytes = sum(f.stat().st_size for f in Path(svc.store.directory).rglob("*")
                                  if f.is_file())
    finally:
        child.join(5)
        if child.is_alive():
            child.terminate()
        for sub in subs:
            sub.undeclare()
        session.close()
    return res


def main(argv: Sequence[str] | None = None) -> int:
    """``vipose-soak --hostile``: exit 0 when every target holds, 1 otherwise."""
    p = argparse.ArgumentParser(prog="vipose-soak --hostile", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases-per-phase", type=int, default=2500,
                   help="hostile cases per attack phase (default 2500: 22,500 in all)")
    p.add_argument("--phases", default=",".join(PHASES), help="comma-separated subset")
    p.add_argument("--min-pose-hz", type=float, default=20.0,
                   help="legitimate rig's pose rate target in every phase (default 20)")
    p.add_argument("--max-rss-mb", type=float, default=2500.0,
                   help="resident memory budget of this process (default 2500 MB)")
    p.add_argument("--model", help="network checkpoint (default: the shipped weights)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=0.0,
                   help="cases per second (default 0: as fast as the attacker can)")
    p.add_argument("--calm-s", type=float, default=5.0,
                   help="seconds of the calm phase (no attack: the baseline rate)")
    add_json_option(p, "every figure")
    args = p.parse_args(argv)
    phases = [x for x in args.phases.split(",") if x]
    if args.cases_per_phase < 1 or not set(phases) <= set(PHASES):
        p.error(f"--cases-per-phase >= 1; --phases from {','.join(PHASES)}")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from vipose.service.node.config import ModelsConfig, ServiceConfig
    from vipose.service.node.service import Service

    with tempfile.TemporaryDirectory(prefix="vipose-hostile-") as tmp:
        # the shipped limits (rig_release_s 30 s: churned slots turn over by eviction)
        cfg = ServiceConfig(instance="hostile", state_dir=str(Path(tmp) / "state"),
                            models=ModelsConfig(default=args.model))
        ep = loopback_endpoint()
        with Service(cfg, listen=[ep]) as svc:
            res = run_hostile(svc, ep, cases_per_phase=args.cases_per_phase,
                              phases=phases, seed=args.seed, rate_hz=args.rate,
                              calm_s=args.calm_s,
                              progress=lambda line: print(line, flush=True))
    fig = res.figures()
    worst = min(ph.get("legit_pose_hz_alone", ph["legit_pose_hz"])
                for name, ph in res.phases.items() if name != "calm")
    peak = max(ph["rss_mb"] for ph in res.phases.values())
    targets = {"legit pose rate in every phase >= min": worst >= args.min_pose_hz,
               "resident memory <= budget": peak <= args.max_rss_mb,
               "state directory <= limits.max_state_bytes":
                   res.state_bytes <= cfg.limits.max_state_bytes,
               "no internal reply": res.internal_replies == 0,
               "ServiceStats decodes": res.stats_decodes}
    if "churn" in res.phases:
        targets["newcomer's init accepted during the churn"] = bool(
            res.phases["churn"].get("newcomer_init_during_churn"))
    for what, ok in targets.items():
        print(f"{'PASS' if ok else 'FAIL'}  {what}", flush=True)
    calm = res.phases.get("calm", {}).get("legit_pose_hz")
    print(f"{fig['total_cases']} cases; worst legit rate {worst:.1f} poses/s (calm phase, no "
          f"attack: {calm}); peak RSS {peak:.0f} MB; state {res.state_bytes} bytes; stats "
          f"{res.stats_counters} counters", flush=True)
    write_json({**fig, "targets": targets, "min_pose_hz": args.min_pose_hz,
                "max_rss_mb": args.max_rss_mb}, args.json, indent=1)
    return 0 if all(targets.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
