"""``vipose-bench-service``: the service against a replay at 25 Hz, per object count.

For each ``--objects N``: a synthetic recording of N objects (the built-ins, then
procedural ones beyond five; ``vipose-synth``'s generator, cached under
``--cache``), an in-process service on an embedded peer (127.0.0.1, its own
port) and a replaying peer linked to it over TCP loopback, ``--init-from-gt``.
Reported:

- frames in / processed / dropped (by reason) from the service's counters;
- frame-to-pose latency: receive time of each object's pose at the replaying
  peer minus the publish time of the camera frame with the same stamp
  (``time.perf_counter`` of this one process: same clock, same host), ms;
- the service's own per-stage latencies (decode, render, network, ...), ms;
- CPU use of the process (service + replay + the subscriber) in cores
  (``getrusage`` user + system over wall time).

Default network: the configured default checkpoint; ``--untrained`` uses a
random-init lite network with zeroed output layers instead (it predicts no
motion, so every object keeps tracking and every frame costs what a trained
network costs). Not a test: the figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vipose.protocol.cli_args import add_json_option, write_json
from vipose.service.vision.precision import PRECISIONS
from vipose.service.vision.runtime import RUNTIMES

from .common import loopback_endpoint, peer_config, percentiles, wait_linked

__all__ = ["main", "run_once"]


#: Most objects on one rig a run tracks (the performance target's 8).
MAX_BENCH_OBJECTS = 8


def _untrained_model(path: Path) -> Path:
    import torch

    from vipose.service.vision import network

    torch.manual_seed(0)
    model = network.VIPoseNet(network.lite_config())
    with torch.no_grad():
        for head in (model.head_visual, model.head_fused):
            for fc in (head.fc_t, head.fc_w):
                fc.weight.zero_()
                fc.bias.zero_()
    network.save_checkpoint(path, model, {"stage": "bench-untrained"})
    return path


def _recording(cache: Path, n_objects: int, seconds: float, width: int, height: int) -> Path:
    from vipose.datagen.synth import SynthConfig, synthesize
    from vipose.objects.builtin import BUILTIN_OBJECTS

    path = cache / f"bench-{n_objects}obj-{seconds:g}s-{width}x{height}.mcap"
    if not path.exists():
        # the built-ins, then procedural objects beyond five
        objs = tuple(BUILTIN_OBJECTS[:n_objects]) + tuple(
            f"procedural:{i}" for i in range(max(0, n_objects - len(BUILTIN_OBJECTS))))
        print(f"synthesizing {path.name} ({', '.join(objs)}) ...", file=sys.stderr)
        scale = width / 640
        synthesize(SynthConfig(objects=objs, seconds=seconds, width=width, height=height,
                               fx=610.0 * scale, fy=610.0 * scale), path)
    return path


def _ms(values: Sequence[float]) -> dict[str, float] | None:
    if not len(values):
        return None
    return {**percentiles(values, scale=1e3, ndigits=2), "n": len(values)}


def _drive(recording: str, ep: str, speed: float, out: str) -> None:
    """The load, in its own process: replay ``recording`` into ``ep`` and time poses.

    Its own process so that the replayer's Python work (pacing, MCAP reads) does
    not compete with the service for the GIL, as a real rig's publisher does not.
    Writes ``{"summary", "latency_s", "objects", "poses", "cpu_s", "wall_s"}`` to ``out``.
    """
    import zenoh

    from vipose.protocol import codec
    from vipose.replay.replayer import Replayer
    from vipose.replay.sources import open_source

    received: list[tuple[int, str, float]] = []
    lock = threading.Lock()

    def on_pose(sample: zenoh.Sample) -> None:
        t = time.perf_counter()  # before decoding: the receipt time
        stamp = codec.decode(sample.payload.to_bytes()).stamp_ns
        with lock:
            received.append((stamp, str(sample.key_expr), t))

    session = zenoh.open(peer_config(connect=ep))
    try:
        wait_linked(session, 5)
        sub = session.declare_subscriber("vipose/*/objects/*/pose", on_pose)
        ru0, w0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        replayer = Replayer(session, open_source(Path(recording)), speed=speed,
                            init_from_gt=True, wait_subscribers=5, keep_trace=True)
        summary = replayer.run()
        time.sleep(0.5)  # the last frame's step
        ru1, w1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        sub.undeclare()
    finally:
        session.close()
    published = {r.time_ns: r.actual_s for r in replayer.trace if r.kind == "camera_image"}
    with lock:
        lat = [t - published[st] for st, _k, t in received if st in published]
        keys = {k for _st, k, _t in received}
        posed = {st for st, _k, _t in received}
    order = sorted(published)
    Path(out).write_text(json.dumps({
        "inits": [r.status for r in summary.init],
        "frames_sent": summary.messages.get("camera_image", 0),
        "latency_s": lat, "objects": len(keys), "poses": len(received),
        "unposed_frames": [i for i, st in enumerate(order) if st not in posed],
        "cpu_s": ru1.ru_utime - ru0.ru_utime + ru1.ru_stime - ru0.ru_stime,
        "wall_s": w1 - w0,
    }))


def run_once(recording: Path, model: Path, *, speed: float = 1.0, torch_threads: int = 1,
             trace: bool = True, frame_queue: int | None = None,
             state_dir: Path | None = None, precision: str | None = None,
             runtime: str | None = None) -> dict[str, Any]:
    """One replay of ``recording`` into a fresh in-process service; the figures.

    The service runs in this process (its counters and CPU use are read
    directly); the replayer and the pose subscriber run in a child process.
    """
    import subprocess

    from vipose.service.node.config import (
        ModelsConfig,
        ServiceConfig,
        ThreadsConfig,
        TrackingConfig,
    )
    from vipose.service.node.service import Service

    tracking = TrackingConfig() if frame_queue is None else TrackingConfig(frame_queue=frame_queue)
    ep = loopback_endpoint()
    cfg = ServiceConfig(instance="bench", persist=state_dir is not None,
                        state_dir=str(state_dir) if state_dir else None, stats_interval_s=0,
                        models=ModelsConfig(default=str(model), trace=trace,
                                            precision=precision or ModelsConfig().precision,
                                            runtime=runtime or ModelsConfig().runtime),
                        threads=ThreadsConfig(torch=torch_threads), tracking=tracking)
    svc = Service(cfg, listen=[ep])
    svc.start()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "load.json"
        try:
            ru0, w0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
            # a fresh interpreter (not multiprocessing: its spawn re-runs the caller's
            # __main__), bounded in time like every load this bench makes
            code = ("import sys; from vipose.bench.service import _drive; "
                    "_drive(sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4])")
            child = subprocess.run([sys.executable, "-c", code, str(recording), ep, str(speed),
                                    str(out)], timeout=600, check=False)
            ru1, w1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
            stats = svc.stats_snapshot()
        finally:
            svc.stop()
        if child.returncode != 0 or not out.is_file():
            raise RuntimeError(f"the replay process failed (exit code {child.returncode})")
        load = json.loads(out.read_text())
    c = stats.counters
    cpu = (ru1.ru_utime - ru0.ru_utime + ru1.ru_stime - ru0.ru_stime) / (w1 - w0)
    drops = {k[len("frames_dropped_"):]: v for k, v in c.items()
             if k.startswith("frames_dropped_") and "--" not in k}
    return {
        "recording": str(recording),
        "trace": trace,
        "precision": cfg.models.precision,
        "runtime": cfg.models.runtime,
        "torch_threads": torch_threads,
        "frame_queue": tracking.frame_queue,
        "objects": load["objects"],
        "inits": load["inits"],
        "frames_sent": load["frames_sent"],
        "frames_in": c.get("frames_in", 0),
        "frames_processed": c.get("frames_processed", 0),
        "frames_dropped": c.get("frames_dropped", 0),
        "dropped_by_reason": drops,
        "poses_received": load["poses"],
        "unposed_frames": load["unposed_frames"],  # indices of frames no pose came for
        "frame_to_pose_ms": _ms(load["latency_s"]),
        "stages_ms": {k: {s: round(v[s] * 1e3, 2) for s in ("p50", "p95", "p99")}
                      for k, v in stats.latencies.items() if k != "fps"},
        "fps": stats.latencies.get("fps", {}),
        "cpu_cores": round(cpu, 2),  # the service's process (start-up excluded)
        "load_cpu_cores": round(load["cpu_s"] / max(load["wall_s"], 1e-9), 2),
        "wall_s": round(w1 - w0, 2),
    }


def _format(res: dict[str, Any]) -> str:
    f2p = res["frame_to_pose_ms"] or {}
    st = res["stages_ms"]
    lines = [
        f"objects {res['objects']}: frames in {res['frames_in']} / processed "
        f"{res['frames_processed']} / dropped {res['frames_dropped']} "
        f"{res['dropped_by_reason'] or ''}; frames without a pose: "
        f"{res['unposed_frames'][:12]}{' ...' if len(res['unposed_frames']) > 12 else ''}",
        f"  frame-to-pose ms: p50 {f2p.get('p50')}  p95 {f2p.get('p95')}  p99 {f2p.get('p99')}"
        f"  (n={f2p.get('n', 0)})",
        "  stages ms p50/p95: " + ", ".join(
            f"{k} {v['p50']}/{v['p95']}" for k, v in st.items()
            if k in ("decode", "crop", "render", "network", "publish", "step")),
        f"  fps {', '.join(f'{k} {v:.1f}' for k, v in res['fps'].items())}; "
        f"CPU: service {res['cpu_cores']}, replay {res['load_cpu_cores']} cores over "
        f"{res['wall_s']} s (trace {'on' if res['trace'] else 'off'}, "
        f"torch threads {res['torch_threads']}, frame queue {res['frame_queue']})",
    ]
    return "\n".join(lines)


def _ratios(new: dict[str, Any], old: dict[str, Any]) -> str:
    """``new / old`` of the p50 network stage and frame-to-pose p50 / p95."""
    parts = []
    for name, a, b in (
        ("network p50", new["stages_ms"].get("network", {}).get("p50"),
         old["stages_ms"].get("network", {}).get("p50")),
        ("frame-to-pose p50", (new["frame_to_pose_ms"] or {}).get("p50"),
         (old["frame_to_pose_ms"] or {}).get("p50")),
        ("frame-to-pose p95", (new["frame_to_pose_ms"] or {}).get("p95"),
         (old["frame_to_pose_ms"] or {}).get("p95")),
    ):
        if a and b:
            parts.append(f"{name} {a / b:.2f}x")
    parts.append(f"processed {new['frames_processed']} vs {old['frames_processed']}")
    return ", ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vipose-bench-service``."""
    p = argparse.ArgumentParser(prog="vipose-bench-service", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, nargs="+", default=[1, 5], metavar="N",
                   help="object counts to run on one rig (1..8: the built-in objects, "
                   "then procedural ones)")
    p.add_argument("--seconds", type=float, default=10.0, help="recording length, s")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--speed", type=float, default=1.0, help="replay speed (1 = 25 Hz)")
    p.add_argument("--model", help="network checkpoint (default: the configured default)")
    p.add_argument("--untrained", action="store_true",
                   help="random-init lite network predicting no motion (compute stand-in)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1, the service's default)")
    p.add_argument("--trace", choices=("on", "off", "both"), default="on",
                   help="TorchScript-traced network (models.trace); both: each object "
                        "count off then on, with the ratio")
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="models.precision (default: the config's)")
    p.add_argument("--runtime", choices=RUNTIMES, default=None,
                   help="models.runtime (default: the config's)")
    p.add_argument("--frame-queue", type=int, default=None, metavar="N",
                   help="tracking.frame_queue: frames waiting per rig (default: the config's)")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "vipose-bench"),
                   help="where synthesized recordings are kept")
    add_json_option(p, "the figures too")
    args = p.parse_args(argv)
    if any(not 1 <= n <= MAX_BENCH_OBJECTS for n in args.objects):
        p.error(f"--objects: 1 to {MAX_BENCH_OBJECTS}")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    if args.untrained:
        model = _untrained_model(cache / "untrained-lite.pt")
    else:
        from vipose.service.node.config import ModelsConfig

        model = Path(args.model or ModelsConfig().default_path)
        if not model.is_file():
            print(f"vipose-bench-service: model {model} not found; pass --model PT or "
                  "--untrained", file=sys.stderr)
            return 2
    results = []
    for n in args.objects:
        rec = _recording(cache, n, args.seconds, args.width, args.height)
        pair = []
        for trace in {"on": (True,), "off": (False,), "both": (False, True)}[args.trace]:
            res = run_once(rec, model, speed=args.speed, torch_threads=args.threads,
                           trace=trace, frame_queue=args.frame_queue,
                           precision=args.precision, runtime=args.runtime)
            res["model"] = str(model)
            results.append(res)
            pair.append(res)
            print(_format(res), flush=True)
        if len(pair) == 2:
            print("  trace on / off: " + _ratios(pair[1], pair[0]), flush=True)
    write_json(results, args.json, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
