"""``vipose-soak``: the service under sustained load, looking for leaks, growing queues
and lost data.

Scenarios (``--scenario a|b|both``; both: one after the other, each for
``--minutes`` after ``--warmup-s``):

- ``a``: 5 objects on one rig (``soak_a``), 25 Hz camera (640x480 JPEG) + 200 Hz IMU;
- ``b``: 3 rigs at once (``soak_b0``: 2 objects, ``soak_b1``: 2, ``soak_b2``: 1), the
  same synthetic recording replayed under 3 rig ids.

The load loops one synthetic recording (``vipose-synth``'s generator, cached
under ``--cache``; its IMU-only lead-in is skipped after the first 0.1 s, so
frames keep coming at 25 Hz across loops; stamps keep increasing) for the whole
run. As in ``vipose-bench-service``, the service runs in this process (its
counters, queues and memory are read directly) and the load in a child process
(so that the replayers' Python work does not compete with the service for the
GIL): one :class:`~vipose.replay.replayer.Replayer` per rig (``rig_map`` renames
the recorded rig, ``init_from_gt`` registers the objects), a pose-query client
(``--query-hz`` raw Zenoh gets on the objects' pose keys, round robin, timed from
the get to the first reply) and a re-initialiser: a ``lost`` event is answered
with a reset to the recording's latest ground truth of that object (as a detector
would), so the tracking load stays the same for the whole run.

Sampled every ``--sample-s`` seconds in the service process: resident memory
(``VmRSS`` of ``/proc/self/status``), the frame slot depth of every rig (bound:
``tracking.frame_queue``), the pending queries (``queries_pending``; bound: the
control + read queues, 2 x ``limits.query_queue``), the IMU buffer and gyro ring
sizes of every rig (bound: their ``max_samples``) and the stats counters.

Reported per scenario (table; ``--json OUT`` writes every figure), with a
PASS/FAIL line per target:

- memory: RSS after the warm-up and at the end; growth < 50 MB (``--max-growth-mb``);
- queues: the largest length seen of each, never above its bound;
- frames: sent by the load = ``frames_in`` (else the difference was lost between
  the processes: the image publisher uses DROP congestion control, a loss the
  service cannot see); ``frames_in = frames_processed + frames_dropped`` (by reason);
- IMU: every sample sent is accepted by a rig's IMU buffer (``imu_received`` =
  ``imu_added + imu_duplicates + imu_too_old + imu_nonfinite``) or in a counted
  drop (``imu_samples_dropped_rig_limit``); none lost silently;
- pose queries: every one answered; latency p50 / p95 / p99 / max <= 50 ms
  (``--max-query-ms``; after the warm-up).

Exit code 0: every target passed; 1: one failed; 2: bad arguments. Not a test:
the figures depend on the machine and its load.

``vipose-soak --hostile [--cases-per-phase N ...]``: hostile peers instead
(:mod:`vipose.bench.hostile`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vipose.protocol.cli_args import add_json_option, write_json

from .common import loopback_endpoint, peer_config, wait_linked
from .service import _ms, _recording, _untrained_model

__all__ = ["main", "run_scenario"]

SCENARIOS = ("a", "b")
_RECORDED_OBJECTS = 5  # the recording holds the first 5 built-in objects
_LEAD_KEPT_S = 0.1  # IMU kept before each pass's first frame (the rest of the lead-in skipped)


def _layout(name: str, objects: Sequence[str]) -> dict[str, list[str]]:
    """Rig -> objects of a scenario (``objects``: the recording's object ids)."""
    objs = list(objects)
    if name == "a":
        return {"soak_a": objs[:5]}
    return {"soak_b0": objs[0:2], "soak_b1": objs[2:4], "soak_b2": objs[4:5]}


def _rss_mb() -> float:
    """Resident memory of this process, MB (VmRSS of /proc/self/status)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # peak: a fallback


def _stats_ms(values: Sequence[float]) -> dict[str, float] | None:
    """:func:`bench._ms` plus max and mean (ms)."""
    out = _ms(values)
    if out is not None:
        a = np.asarray(values, dtype=np.float64) * 1e3
        out["max"] = round(float(a.max()), 2)
        out["mean"] = round(float(a.mean()), 2)
    return out


# ----------------------------------------------------------------------- the load


class _LoadSource:
    """A replay source showing only some objects' ground truth, and counting.

    Hiding the other objects' GT keys makes ``init_from_gt`` register only the
    objects of this rig. While the replayer iterates it, it remembers the IMU
    sample count of the message just handed out (the replayer publishes each
    message before it asks for the next, so ``on_publish`` adds exactly what was
    put) and the latest ground truth of each object (for resets after a loss).
    """

    def __init__(self, inner: Any, objects: Iterable[str], prefix: str) -> None:
        from vipose.protocol.keys import KeyKind, parse_key

        self.inner = inner
        self.path = inner.path
        self.profile = inner.profile
        self.skipped = inner.skipped
        self._kinds = {k: parse_key(k, prefix=prefix) for k in inner.keys()}
        keep = set(objects)
        self._hidden = {k for k, p in self._kinds.items()
                        if p.kind is KeyKind.GT and p.obj not in keep}
        self._imu = KeyKind.IMU
        self._gt = KeyKind.GT
        self.rig = next(p.rig for p in self._kinds.values() if p.kind is KeyKind.CAMERA_IMAGE)
        self.last_imu_samples = 0
        self.latest_gt: dict[str, Any] = {}

    def keys(self) -> dict[str, str]:
        return {k: t for k, t in self.inner.keys().items() if k not in self._hidden}

    def messages(self, start_ns: int | None = None,
                 keys: Iterable[str] | None = None) -> Iterator[Any]:
        import dataclasses

        for sm in self.inner.messages(start_ns, keys):
            if sm.key in self._hidden:
                continue
            if sm.kind is self._imu or sm.kind is self._gt:
                msg = sm.decoded()
                sm = dataclasses.replace(sm, msg=msg)  # decoded once: the replayer reuses it
                if sm.kind is self._imu:
                    self.last_imu_samples = len(msg)
                else:
                    self.latest_gt[self._kinds[sm.key].obj] = msg
            yield sm

    def time_range(self) -> tuple[int, int]:
        return self.inner.time_range()

    def attachments(self) -> dict[str, bytes]:
        return self.inner.attachments()

    def message_count(self) -> int | None:
        return None

    def close(self) -> None:
        self.inner.close()

    def lead_s(self) -> float:
        """Seconds from the first message to the first camera frame, less what is kept."""
        from vipose.protocol.keys import KeyKind

        first = self.time_range()[0]
        image = [k for k, p in self._kinds.items() if p.kind is KeyKind.CAMERA_IMAGE]
        for sm in self.inner.messages(None, image):
            return max(0.0, (sm.time_ns - first) / 1e9 - _LEAD_KEPT_S)
        return 0.0


def _load(spec_path: str) -> None:
    """The load, in its own process (see the module docstring); ``spec_path``: a JSON
    file ``{ep, recording, rigs: {rig: [obj]}, duration_s, progress_s, prefix, out}``.
    Writes its figures to ``out``."""
    import queue

    import zenoh

    from vipose.protocol import codec
    from vipose.protocol.keys import reset_key, wildcard
    from vipose.protocol.messages import ObjectEvent, Reply, ResetRequest
    from vipose.replay.replayer import Replayer
    from vipose.replay.sources import open_source

    spec = json.loads(Path(spec_path).read_text())
    prefix = spec["prefix"]
    session = zenoh.open(peer_config(connect=spec["ep"]))
    t_start: list[float] = []  # perf_counter of the first message published
    stop = threading.Event()
    resets = {"lost_events": 0, "sent": 0, "ok": 0, "failed": 0, "no_gt": 0}
    loss_q: queue.Queue = queue.Queue()
    rigs: dict[str, list[str]] = spec["rigs"]
    try:
        wait_linked(session, 10)
        loads = []
        for rig, objs in rigs.items():
            src = _LoadSource(open_source(Path(spec["recording"]), prefix=prefix), objs, prefix)
            counts = {"imu_samples": 0, "imu_batches": 0, "frames": 0}

            def on_publish(kind: str, _n: int, src=src, counts=counts) -> None:
                if not t_start:
                    t_start.append(time.perf_counter())
                if kind == "imu":
                    counts["imu_batches"] += 1
                    counts["imu_samples"] += src.last_imu_samples
                elif kind == "camera_image":
                    counts["frames"] += 1

            rep = Replayer(session, src, loop=True, start=src.lead_s(),
                           duration=spec["duration_s"], rig_map={src.rig: rig}, prefix=prefix,
                           init_from_gt=True, init_timeout=30.0, wait_subscribers=10,
                           on_publish=on_publish)
            loads.append({"rig": rig, "src": src, "counts": counts, "replayer": rep,
                          "summary": None, "error": None})

        def on_event(sample: zenoh.Sample) -> None:
            try:
                ev = codec.decode(sample.payload.to_bytes(), ObjectEvent)
            except Exception:
                return
            if ev.event == "lost":
                resets["lost_events"] += 1
                loss_q.put((ev.rig, ev.object))

        sub = session.declare_subscriber(wildcard("event", prefix=prefix), on_event)

        def reinit() -> None:  # answer a loss with the latest ground truth (a "detector")
            srcs = {ld["rig"]: ld["src"] for ld in loads}
            while not stop.is_set():
                try:
                    rig, obj = loss_q.get(timeout=0.1)
                except queue.Empty:
                    continue
                gt = srcs[rig].latest_gt.get(obj) if rig in srcs else None
                if gt is None:
                    resets["no_gt"] += 1
                    continue
                req = ResetRequest(object=obj, stamp_ns=0, position=gt.position,
                                   orientation=gt.orientation)
                resets["sent"] += 1
                ok = False
                for reply in session.get(reset_key(rig, obj, prefix=prefix),
                                         payload=codec.encode(req), timeout=5.0):
                    if reply.ok is not None:
                        ok = bool(codec.decode(reply.ok.payload.to_bytes(), Reply).ok)
                resets["ok" if ok else "failed"] += 1

        def replay(ld: dict) -> None:
            try:
                ld["summary"] = ld["replayer"].run()
            except Exception as e:  # reported; the soak fails on it
                ld["error"] = f"{type(e).__name__}: {e}"

        threads = [threading.Thread(target=replay, args=(ld,), name=f"replay-{ld['rig']}")
                   for ld in loads]
        helpers = [threading.Thread(target=f, name=f.__name__, daemon=True)
                   for f in (reinit,)]
        for t in [*threads, *helpers]:
            t.start()
        for t in threads:
            t.join()
        stop.set()
        for t in helpers:
            t.join(6.0)
        time.sleep(1.0)  # reliable IMU and the last frames reach the service
        sub.undeclare()
    finally:
        session.close()
    Path(spec["out"]).write_text(json.dumps({
        "rigs": {ld["rig"]: {
            "frames_sent": ld["counts"]["frames"],
            "imu_batches_sent": ld["counts"]["imu_batches"],
            "imu_samples_sent": ld["counts"]["imu_samples"],
            "summary_messages": ld["summary"].messages if ld["summary"] else None,
            "passes": ld["summary"].passes if ld["summary"] else None,
            "stop_reason": ld["summary"].stop_reason if ld["summary"] else None,
            "publish_error_ms": ld["summary"].publish_error_ms if ld["summary"] else None,
            "inits": [r.status for r in ld["summary"].init] if ld["summary"] else [],
            "error": ld["error"],
        } for ld in loads},
        "resets": resets,
        "wall_s": (time.perf_counter() - t_start[0]) if t_start else 0.0,
    }))


def _client(spec_path: str) -> None:
    """The AR-side client, in a process of its own (so that neither the service nor the
    replayers' threads delay its replies): pose queries at ``query_hz``, round robin
    over the objects, each timed from the get to its first reply. It starts once every
    object has answered once, and stops when the ``stop`` file exists. Writes
    ``{"queries": [[t since start, latency s or None, outcome]]}`` to ``out``."""
    import zenoh

    from vipose.protocol import codec
    from vipose.protocol.keys import pose_key
    from vipose.protocol.messages import ObjectPose

    spec = json.loads(Path(spec_path).read_text())
    prefix = spec["prefix"]
    stop = Path(spec["stop"])
    session = zenoh.open(peer_config(connect=spec["ep"]))
    queries: list[tuple[float, float | None, str]] = []

    def ask(rig: str, obj: str) -> tuple[float | None, str]:
        t0 = time.perf_counter()
        lat, outcome = None, "no_reply"
        for reply in session.get(pose_key(rig, obj, prefix=prefix), timeout=2.0):
            if lat is None:
                lat = time.perf_counter() - t0
                if reply.ok is None:
                    outcome = "error"
                else:
                    try:
                        codec.decode(reply.ok.payload.to_bytes(), ObjectPose)
                        outcome = "ok"
                    except Exception:
                        outcome = "bad_reply"
        return (lat if outcome == "ok" else None), outcome

    targets = [(rig, obj) for rig, objs in spec["rigs"].items() for obj in objs]
    try:
        waiting = set(targets)  # registered once it answers with a pose
        while waiting and not stop.exists():
            waiting = {t for t in waiting if ask(*t)[1] != "ok"}
            time.sleep(0.2)
        period = 1.0 / spec["query_hz"]
        t_start = next_t = time.perf_counter()
        next_report = t_start + spec["progress_s"]
        i = 0
        while not stop.exists():
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            t0 = time.perf_counter()
            lat, outcome = ask(*targets[i % len(targets)])
            i += 1
            queries.append((t0 - t_start, lat, outcome))
            if t0 >= next_report:
                next_report += spec["progress_s"]
                s = _stats_ms([q[1] for q in queries[-2000:] if q[1] is not None]) or {}
                print(f"  [client] pose queries {len(queries)} (not answered "
                      f"{sum(q[2] != 'ok' for q in queries)}), recent p50 {s.get('p50')} "
                      f"p99 {s.get('p99')} max {s.get('max')} ms", file=sys.stderr, flush=True)
    finally:
        session.close()
    Path(spec["out"]).write_text(json.dumps(
        {"queries": [[round(t, 4), lat, o] for t, lat, o in queries]}))


# ---------------------------------------------------------------------- scenario


def _sample(svc: Any, t: float) -> dict[str, Any]:
    """One sample of memory, queues and counters of the running service."""
    c = svc.stats_snapshot().counters
    rigs = {}
    for state in svc.registry.rigs():
        with state.lock:
            imu, gyro = len(state.imu), len(state.gyro)
            span = ((state.imu.newest_ns - state.imu.oldest_ns) / 1e9) if imu else 0.0
        # FrameSlot keeps its frames in a deque (len is atomic); read, never changed here
        rigs[state.rig] = {"slot": len(state.slot._frames), "imu": imu, "gyro": gyro,
                           "imu_span_s": round(span, 3)}
    return {"t": round(t, 2), "rss_mb": round(_rss_mb(), 2),
            "queries_pending": c.get("queries_pending", 0),
            "frames_in": c.get("frames_in", 0), "frames_processed": c.get("frames_processed", 0),
            "frames_dropped": c.get("frames_dropped", 0), "rigs": rigs}


def run_scenario(name: str, recording: Path, model: Path, *, minutes: float, warmup_s: float,
                 sample_s: float = 1.0, query_hz: float = 10.0, progress_s: float = 30.0,
                 objects: Sequence[str] | None = None, max_growth_mb: float = 50.0,
                 max_query_ms: float = 50.0) -> dict[str, Any]:
    """Run scenario ``name`` (``a`` or ``b``) against a fresh in-process service."""
    import subprocess

    from vipose.objects.builtin import BUILTIN_OBJECTS
    from vipose.service.node.config import ModelsConfig, ServiceConfig
    from vipose.service.node.service import Service

    objs = list(objects or BUILTIN_OBJECTS[:_RECORDED_OBJECTS])
    rigs = _layout(name, objs)
    duration_s = warmup_s + minutes * 60.0
    ep = loopback_endpoint()
    samples: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="vipose-soak-") as tmp:
        # A service as deployed (state persisted, stats published), on its own port.
        cfg = ServiceConfig(instance=f"soak-{name}", state_dir=str(Path(tmp) / "state"),
                            models=ModelsConfig(default=str(model)))
        svc = Service(cfg, listen=[ep])
        svc.start()
        spec, cspec = Path(tmp) / "load-spec.json", Path(tmp) / "client-spec.json"
        out, cout, stop = Path(tmp) / "load.json", Path(tmp) / "client.json", Path(tmp) / "stop"
        common = {"ep": ep, "rigs": rigs, "progress_s": progress_s, "prefix": cfg.prefix}
        spec.write_text(json.dumps({**common, "recording": str(recording),
                                    "duration_s": duration_s, "out": str(out)}))
        cspec.write_text(json.dumps({**common, "query_hz": query_hz, "stop": str(stop),
                                     "out": str(cout)}))
        print(f"scenario {name}: {len(rigs)} rig(s) "
              + ", ".join(f"{r} [{', '.join(o)}]" for r, o in rigs.items())
              + f"; {warmup_s:g} s warm-up + {minutes:g} min", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        # fresh interpreters (not multiprocessing: its spawn re-runs the caller's __main__)
        code = ("import sys; from vipose.bench import soak; "
                "getattr(soak, sys.argv[1])(sys.argv[2])")
        child = subprocess.Popen([sys.executable, "-c", code, "_load", str(spec)])
        client = subprocess.Popen([sys.executable, "-c", code, "_client", str(cspec)])
        t_load: float | None = None
        next_report = t0 + progress_s
        try:
            while True:
                done = child.poll() is not None
                now = time.monotonic()
                s = _sample(svc, now - t0)
                samples.append(s)
                if t_load is None and s["frames_in"] > 0:
                    t_load = now
                if now >= next_report or done:
                    next_report = now + progress_s
                    print(_progress(name, s, samples, t_load, t0, warmup_s, duration_s),
                          file=sys.stderr, flush=True)
                if done:
                    break
                if now - t0 > duration_s + 300:
                    child.kill()
                    raise RuntimeError("the load process did not finish in time")
                time.sleep(max(0.0, sample_s - (time.monotonic() - now)))
            end_rss = samples[-1]["rss_mb"]
            stop.touch()
            try:
                client.wait(15.0)
            except subprocess.TimeoutExpired:
                client.kill()
            # the last frames: slots empty and every frame_in accounted for
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                c = svc.stats_snapshot().counters
                busy = any(state.slot.pending() for state in svc.registry.rigs())
                if not busy and c.get("frames_in", 0) == (c.get("frames_processed", 0)
                                                          + c.get("frames_dropped", 0)):
                    break
                time.sleep(0.05)
            stats = svc.stats_snapshot()
            bounds = {state.rig: {"imu": state.imu.max_samples, "gyro": state.gyro.max_samples,
                                  "imu_capacity_s": state.imu.capacity_ns / 1e9}
                      for state in svc.registry.rigs()}
        finally:
            for proc in (child, client):
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            svc.stop()
        for what, proc, path in (("load", child, out), ("client", client, cout)):
            if proc.returncode != 0 or not path.is_file():
                raise RuntimeError(f"the {what} process failed (exit code {proc.returncode})")
        load = json.loads(out.read_text())
        load["queries"] = json.loads(cout.read_text())["queries"]
    return _figures(name, cfg, rigs, samples, t_load, t0, warmup_s, duration_s, end_rss, stats,
                    bounds, load, max_growth_mb, max_query_ms)


def _progress(name: str, s: dict[str, Any], samples: list[dict[str, Any]], t_load: float | None,
              t0: float, warmup_s: float, duration_s: float) -> str:
    el = s["t"] - ((t_load - t0) if t_load is not None else 0.0)
    warm = next((x["rss_mb"] for x in samples
                 if t_load is not None and x["t"] >= t_load - t0 + warmup_s), None)
    growth = f" ({s['rss_mb'] - warm:+.1f} since warm-up)" if warm is not None else " (warm-up)"
    slot = max((r["slot"] for x in samples for r in x["rigs"].values()), default=0)
    imu = max((r["imu"] for x in samples for r in x["rigs"].values()), default=0)
    qp = max((x["queries_pending"] for x in samples), default=0)
    return (f"[{name} {el:6.0f}/{duration_s:.0f} s] rss {s['rss_mb']:.1f} MB{growth} | frames in "
            f"{s['frames_in']} processed {s['frames_processed']} dropped {s['frames_dropped']} | "
            f"max slot {slot}, imu {imu}, queries pending {qp}")


def _figures(name: str, cfg: Any, rigs: dict[str, list[str]], samples: list[dict[str, Any]],
             t_load: float | None, t0: float, warmup_s: float, duration_s: float,
             end_rss: float, stats: Any, bounds: dict[str, dict[str, float]],
             load: dict[str, Any], max_growth_mb: float, max_query_ms: float) -> dict[str, Any]:
    c = stats.counters
    t_warm = (t_load - t0 + warmup_s) if t_load is not None else float("inf")
    after = [s for s in samples if s["t"] >= t_warm]
    warm_rss = after[0]["rss_mb"] if after else None
    slope = None
    if len(after) >= 3:
        ts = np.array([s["t"] for s in after]) / 60.0
        slope = round(float(np.polyfit(ts, [s["rss_mb"] for s in after], 1)[0]), 3)
    memory = {
        "start_mb": samples[0]["rss_mb"] if samples else None,
        "after_warmup_mb": warm_rss,
        "end_mb": end_rss,
        "max_mb": max((s["rss_mb"] for s in samples), default=None),
        "growth_mb": round(end_rss - warm_rss, 2) if warm_rss is not None else None,
        "slope_mb_per_min": slope,  # least-squares over the samples after the warm-up
    }
    depth = cfg.tracking.frame_queue
    qbound = 2 * cfg.limits.query_queue
    queues: dict[str, Any] = {"frame_slot": {}, "imu_buffer": {}, "gyro_ring": {}}
    for rig in sorted({r for s in samples for r in s["rigs"]}):
        seen = [s["rigs"][rig] for s in samples if rig in s["rigs"]]
        b = bounds.get(rig, {})
        queues["frame_slot"][rig] = {"max": max(x["slot"] for x in seen), "bound": depth}
        queues["imu_buffer"][rig] = {"max": max(x["imu"] for x in seen), "bound": b.get("imu"),
                                     "max_span_s": max(x["imu_span_s"] for x in seen),
                                     "capacity_s": b.get("imu_capacity_s")}
        queues["gyro_ring"][rig] = {"max": max(x["gyro"] for x in seen), "bound": b.get("gyro")}
    queues["queries_pending"] = {"max": max((s["queries_pending"] for s in samples), default=0),
                                 "bound": qbound}

    def rc(key: str, rig: str | None = None) -> int:
        return int(c.get(f"{key}--{rig}" if rig else key, 0))

    frames_sent = sum(r["frames_sent"] for r in load["rigs"].values())
    drops = {k[len("frames_dropped_"):]: v for k, v in c.items()
             if k.startswith("frames_dropped_") and "--" not in k}
    frames = {
        "sent": frames_sent, "in": rc("frames_in"), "processed": rc("frames_processed"),
        "dropped": rc("frames_dropped"), "dropped_by_reason": drops,
        "lost_between_processes": frames_sent - rc("frames_in"),
        "unaccounted_in_service": rc("frames_in") - rc("frames_processed") - rc("frames_dropped"),
        "per_rig": {rig: {"sent": load["rigs"][rig]["frames_sent"], "in": rc("frames_in", rig),
                          "processed": rc("frames_processed", rig),
                          "dropped": rc("frames_dropped", rig)} for rig in rigs},
    }
    imu: dict[str, Any] = {"per_rig": {}}
    for rig in rigs:
        sent = load["rigs"][rig]["imu_samples_sent"]
        r = {k: rc(f"imu_{k}", rig) for k in ("received", "added", "duplicates", "out_of_order",
                                                "too_old", "nonfinite", "evicted", "gaps",
                                                "windows_empty", "windows_partial")}
        r.update({
            "samples_sent": sent, "batches_sent": load["rigs"][rig]["imu_batches_sent"],
            "batches_in": rc("imu_batches_in", rig), "decode_errors": rc("imu_decode_errors", rig),
            "batches_dropped_rig_limit": rc("imu_dropped_rig_limit", rig),
            "samples_dropped_rig_limit": rc("imu_samples_dropped_rig_limit", rig),
            "callback_errors": rc("imu_callback_errors", rig),
        })
        counted = (r["added"] + r["duplicates"] + r["too_old"] + r["nonfinite"]
                   + r["samples_dropped_rig_limit"])
        r["lost_silently"] = sent - counted  # samples neither accepted nor in a counted drop
        r["buffer_identity_ok"] = r["received"] == (r["added"] + r["duplicates"] + r["too_old"]
                                                    + r["nonfinite"])
        imu["per_rig"][rig] = r
    for k in ("samples_sent", "received", "added", "duplicates", "too_old", "nonfinite",
              "samples_dropped_rig_limit", "lost_silently", "decode_errors", "callback_errors"):
        imu[k] = sum(r[k] for r in imu["per_rig"].values())
    qs = load["queries"]
    warm_q = [q for q in qs if q[0] >= warmup_s]
    lat = [q[1] for q in warm_q if q[1] is not None]
    outcomes: dict[str, int] = {}
    for q in warm_q:
        outcomes[q[2]] = outcomes.get(q[2], 0) + 1
    queries = {"n": len(warm_q), "outcomes": outcomes, "during_warmup": len(qs) - len(warm_q),
               "latency_ms": _stats_ms(lat),
               "latency_ms_all": _stats_ms([q[1] for q in qs if q[1] is not None])}
    lats = stats.latencies
    # the service's own share: read thread, dequeued -> answered (last 2048 queries)
    queries["service_handling_ms"] = {k: round(v * 1e3, 2) for k, v in
                                      lats.get("query_pose", {}).items() if k != "n"}
    tracking = {
        "objects": {rig: rc("objects", rig) for rig in rigs},
        "inits": {rig: load["rigs"][rig]["inits"] for rig in rigs},
        "objects_lost": rc("objects_lost"), "resets": load["resets"],
        "poses_published": rc("poses_published"),
        "fps": {k: round(v, 2) for k, v in lats.get("fps", {}).items()},
        "stages_ms": {k: {s: round(v[s] * 1e3, 2) for s in ("p50", "p95", "p99")}
                      for k, v in lats.items() if k != "fps"},
        "load": {rig: {k: load["rigs"][rig][k] for k in ("passes", "stop_reason",
                                                        "publish_error_ms", "error")}
                 for rig in rigs},
    }
    res = {"scenario": name, "rigs": rigs, "warmup_s": warmup_s,
           "duration_s": duration_s, "load_wall_s": round(load["wall_s"], 2),
           "memory": memory, "queues": queues, "frames": frames, "imu": imu,
           "queries": queries, "tracking": tracking, "samples": samples}
    res["targets"] = _targets(res, max_growth_mb, max_query_ms)
    res["pass"] = all(t["pass"] for t in res["targets"])
    return res


def _targets(res: dict[str, Any], max_growth_mb: float, max_query_ms: float) -> list[dict]:
    out = []

    def target(what: str, ok: bool, value: Any, limit: Any) -> None:
        out.append({"target": what, "pass": bool(ok), "value": value, "limit": limit})

    g = res["memory"]["growth_mb"]
    target("RSS growth after warm-up (MB)", g is not None and g < max_growth_mb, g,
           f"< {max_growth_mb:g}")
    q = res["queues"]
    over = [f"{kind} {rig} {v['max']}/{v['bound']}" for kind in ("frame_slot", "imu_buffer",
                                                                 "gyro_ring")
            for rig, v in q[kind].items() if v["bound"] is not None and v["max"] > v["bound"]]
    if q["queries_pending"]["max"] > q["queries_pending"]["bound"]:
        over.append(f"queries_pending {q['queries_pending']['max']}")
    target("queues within their bounds", not over, over or "all", "max <= bound")
    f = res["frames"]
    target("frames: in = processed + dropped", f["unaccounted_in_service"] == 0,
           f"{f['in']} = {f['processed']} + {f['dropped']}", "equal")
    target("frames: sent = in (lost between the processes)", f["lost_between_processes"] == 0,
           f"{f['sent']} sent, {f['in']} in", "equal")
    i = res["imu"]
    ident = all(r["buffer_identity_ok"] for r in i["per_rig"].values())
    target("IMU: no sample lost silently",
           i["lost_silently"] == 0 and ident and i["decode_errors"] == 0
           and i["callback_errors"] == 0,
           f"{i['samples_sent']} sent, {i['added']} added + {i['duplicates']} duplicates + "
           f"{i['too_old']} too old + {i['nonfinite']} non-finite + "
           f"{i['samples_dropped_rig_limit']} rig limit; lost {i['lost_silently']}", "0 lost")
    qu = res["queries"]
    unanswered = qu["n"] - qu["outcomes"].get("ok", 0)
    target("pose queries: all answered", qu["n"] > 0 and unanswered == 0,
           f"{qu['n'] - unanswered}/{qu['n']}", "all")
    lat = qu["latency_ms"] or {}
    worst = max((lat.get(k, float("inf")) for k in ("p50", "p95", "p99", "max")),
                default=float("inf")) if lat else None
    target("pose query latency p50/p95/p99/max (ms)",
           worst is not None and worst <= max_query_ms and unanswered == 0,
           f"{lat.get('p50')}/{lat.get('p95')}/{lat.get('p99')}/{lat.get('max')}",
           f"<= {max_query_ms:g}")
    return out


def _format(res: dict[str, Any]) -> str:
    m, f, i, q, tr = res["memory"], res["frames"], res["imu"], res["queries"], res["tracking"]
    lat = q["latency_ms"] or {}
    qs = res["queues"]
    rows = [
        ("RSS after warm-up / end / max (MB)",
         f"{m['after_warmup_mb']} / {m['end_mb']} / {m['max_mb']}"),
        ("RSS growth (MB); slope (MB/min)", f"{m['growth_mb']}; {m['slope_mb_per_min']}"),
        ("frame slot max / bound", ", ".join(f"{r} {v['max']}/{v['bound']}"
                                             for r, v in qs["frame_slot"].items())),
        ("IMU buffer max / bound (span s)", ", ".join(
            f"{r} {v['max']}/{v['bound']} ({v['max_span_s']}/{v['capacity_s']:g})"
            for r, v in qs["imu_buffer"].items())),
        ("gyro ring max / bound", ", ".join(f"{r} {v['max']}/{v['bound']}"
                                            for r, v in qs["gyro_ring"].items())),
        ("queries pending max / bound",
         f"{qs['queries_pending']['max']}/{qs['queries_pending']['bound']}"),
        ("frames sent / in / processed / dropped",
         f"{f['sent']} / {f['in']} / {f['processed']} / {f['dropped']} {f['dropped_by_reason']}"),
        ("IMU samples sent / received / added",
         f"{i['samples_sent']} / {i['received']} / {i['added']} (dup {i['duplicates']}, too old "
         f"{i['too_old']}, non-finite {i['nonfinite']}, rig limit "
         f"{i['samples_dropped_rig_limit']}; lost silently {i['lost_silently']})"),
        ("pose queries n / p50 / p95 / p99 / max (ms)",
         f"{q['n']} / {lat.get('p50')} / {lat.get('p95')} / {lat.get('p99')} / {lat.get('max')} "
         f"{q['outcomes']}"),
        ("  of which in the service p50 / p95 / p99",
         "/".join(str(q["service_handling_ms"].get(k)) for k in ("p50", "p95", "p99"))),
        ("fps per rig", ", ".join(f"{k} {v}" for k, v in tr["fps"].items())),
        ("frame-to-pose p50 / p95 / p99 (ms)",
         "/".join(str(tr["stages_ms"].get("frame_to_pose", {}).get(k)) for k in
                  ("p50", "p95", "p99"))),
        ("objects lost / resets ok", f"{tr['objects_lost']} / {tr['resets']['ok']}"),
    ]
    w = max(len(k) for k, _ in rows)
    lines = [f"scenario {res['scenario']}: {len(res['rigs'])} rig(s), "
             f"{sum(len(o) for o in res['rigs'].values())} object(s), load {res['load_wall_s']} s"]
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    lines += [f"  {'PASS' if t['pass'] else 'FAIL'}  {t['target']}: {t['value']} ({t['limit']})"
              for t in res["targets"]]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vipose-soak`` (``--hostile``: :mod:`.hostile` instead)."""
    args_in = list(sys.argv[1:] if argv is None else argv)
    if "--hostile" in args_in:
        from .hostile import main as hostile_main

        return hostile_main([a for a in args_in if a != "--hostile"])
    p = argparse.ArgumentParser(prog="vipose-soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0,
                   help="measured time per scenario, after the warm-up (default 10)")
    p.add_argument("--warmup-s", type=float, default=60.0,
                   help="load before the measurement starts, s (default 60)")
    p.add_argument("--scenario", choices=("a", "b", "both"), default="both",
                   help="a: 5 objects on one rig; b: 3 rigs, 1-2 objects each; both: a then b")
    p.add_argument("--model", help="network checkpoint (default: the shipped weights)")
    p.add_argument("--untrained", action="store_true",
                   help="random-init lite network predicting no motion (compute stand-in)")
    p.add_argument("--recording-s", type=float, default=8.0,
                   help="length of the looped synthetic recording, s (default 8)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--sample-s", type=float, default=1.0,
                   help="period of the memory / queue samples, s (default 1)")
    p.add_argument("--query-hz", type=float, default=10.0,
                   help="pose queries per second from the client (default 10)")
    p.add_argument("--progress-s", type=float, default=30.0,
                   help="period of the progress lines, s (default 30)")
    p.add_argument("--max-growth-mb", type=float, default=50.0,
                   help="RSS growth target, MB (default 50)")
    p.add_argument("--max-query-ms", type=float, default=50.0,
                   help="pose query latency target, ms (default 50)")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "vipose-bench"),
                   help="where synthesized recordings are kept (shared with vipose-bench-service)")
    add_json_option(p, "every figure")
    args = p.parse_args(argv)
    for name, v, lo in (("--minutes", args.minutes, 0.0), ("--recording-s", args.recording_s, 1.0),
                        ("--sample-s", args.sample_s, 0.0), ("--progress-s", args.progress_s, 0.0)):
        if not v > lo:
            p.error(f"{name}: expected > {lo:g}, got {v:g}")
    if args.warmup_s < 0 or args.query_hz <= 0 or args.width < 32 or args.height < 32:
        p.error("--warmup-s >= 0, --query-hz > 0, --width/--height >= 32")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    if args.untrained:
        model = _untrained_model(cache / "untrained-lite.pt")
    else:
        from vipose.service.node.config import ModelsConfig

        model = Path(args.model or ModelsConfig().default_path)
        if not model.is_file():
            print(f"vipose-soak: model {model} not found; pass --model PT or --untrained",
                  file=sys.stderr)
            return 2
    rec = _recording(cache, _RECORDED_OBJECTS, args.recording_s, args.width, args.height)
    names = SCENARIOS if args.scenario == "both" else (args.scenario,)
    results = []
    for name in names:
        res = run_scenario(name, rec, model, minutes=args.minutes, warmup_s=args.warmup_s,
                           sample_s=args.sample_s, query_hz=args.query_hz,
                           progress_s=args.progress_s, max_growth_mb=args.max_growth_mb,
                           max_query_ms=args.max_query_ms)
        results.append(res)
        print(_format(res), flush=True)
    ok = all(r["pass"] for r in results)
    print(f"vipose-soak: {'PASS' if ok else 'FAIL'} "
          f"({sum(t['pass'] for r in results for t in r['targets'])}/"
          f"{sum(len(r['targets']) for r in results)} targets)", flush=True)
    write_json({
        "model": str(model), "untrained": args.untrained, "recording": str(rec),
        "minutes": args.minutes, "warmup_s": args.warmup_s, "query_hz": args.query_hz,
        "targets": {"max_growth_mb": args.max_growth_mb, "max_query_ms": args.max_query_ms},
        "pass": ok, "scenarios": {r["scenario"]: r for r in results}}, args.json, indent=1)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
