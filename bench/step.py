"""``vipose-bench``: every stage of a tracking step, fps per object count, and the
end-to-end latency through a running service, for each network preset.

One run measures, per preset (``--preset lite|paper|both``):

- **stages**, ms per frame or per object (median over ``--frames`` frames of a
  synthetic 640x480 recording of the built-in objects) of the service's default
  tracker (``models.use_imu``: the visual head from the gyro prior): JPEG decode,
  IMU (rotating a 40 ms batch into the gravity-aligned buffer + the K=200 window
  + the gyro's camera rotation), render (each object's start pose into its crop
  window at network size), crop (+ resize of the camera frame), network forward
  (one batched pass),
  pose update, msgpack encode of each pose, Zenoh publish of each pose (a
  loopback peer with a subscriber); and, apart, undistorting one frame of a
  camera with lens distortion (the service does it once per frame);
- **offline fps** for 1, 2, 5 and 8 objects on one rig (``--objects``): frames/s
  and object-frames/s of the whole step (decode .. publish), and the
  single-object fps as the issue counts it (render + crop + network + update);
  more than 5 objects repeat built-ins under new ids;
- **end to end** (skipped with ``--no-service``): ``vipose-bench-service``'s
  run, 1 object at 25 Hz through an in-process service on loopback with the
  replay in its own process: frames in / processed / dropped and frame-to-pose
  p50 / p95 / p99.

Every row names its inference runtime (``--runtime``: the service's
``models.runtime``; ``both``: torch and onnxruntime alternating per object count,
with the ratio) and the renderer's shader (``--shader``: one_light, the service's;
``both``: pyrender's own shader beside it, the same images), and the header the
CPU kernels torch uses and the load average.

The lite preset uses the shipped weights; the paper preset has no trained
weights, so it runs a random-init network (the same compute). Objects that the
tracker loses are re-initialised from ground truth so that every frame costs N
objects. A CUDA device is used when present (``--device``). Not a test: the
figures depend on the machine and its load (run it on an idle machine).
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vipose.protocol.cli_args import add_json_option, write_json
from vipose.service.vision.camera import JPEG_REDUCTIONS
from vipose.service.vision.precision import PRECISIONS
from vipose.service.vision.runtime import (
    RUNTIMES,
    Int8GraphError,
    onnxruntime_version,
    read_int8_graph,
)

from .common import loopback_endpoint, peer_config

__all__ = ["main", "offline_run"]

# The renderer's shaders (Renderer(lean_shader=...)): pyrender's mesh.frag and the
# project's one_light.frag, the same images.
SHADERS = ("pyrender", "one_light")
_STAGES = ("decode", "imu", "render", "crop", "network", "update", "encode", "publish")


def _median_ms(values: Sequence[float]) -> float:
    return round(float(np.median(values)) * 1e3, 3) if len(values) else float("nan")


def _models(seq, n: int) -> list[tuple[str, str]]:
    """(object id, source object) for ``n`` objects: the recording's, then repeats."""
    names = sorted(seq.models)
    return [(names[i % len(names)] + ("" if i < len(names) else f"-{i // len(names)}"),
             names[i % len(names)]) for i in range(n)]


def offline_run(seq, predictor, n_objects: int, frames: int, session=None,
                iterations: int = 1, lean_shader: bool = True) -> dict[str, Any]:
    """Time every stage of ``frames`` tracking steps of ``n_objects`` objects
    (``iterations`` network passes per frame: the tracker's test-time refinement;
    ``lean_shader`` False: pyrender's own shader and uniform calls, the same images,
    for comparison)."""
    from vipose.protocol import codec
    from vipose.protocol.keys import pose_key
    from vipose.service.node.config import TrackingConfig
    from vipose.service.node.replies import pose_message
    from vipose.service.vision.imu_propagation import gyro_camera_rotation
    from vipose.service.vision.imu_window import ImuBuffer
    from vipose.service.vision.renderer import Renderer
    from vipose.service.vision.tracker import Tracker, TrackerConfig, TrackStatus

    objs = _models(seq, n_objects)
    times: dict[str, list[float]] = {k: [] for k in _STAGES}
    totals: list[float] = []
    net_only: list[float] = []
    pubs = {o: session.declare_publisher(pose_key("bench", o)) for o, _ in objs} if session \
        else {}
    imu = ImuBuffer(capacity_s=2.0)
    # as the service's defaults: the gyro prior where the rig has an IMU
    trk = TrackingConfig()
    gyro_prior = trk.gyro_prior and len(seq.imu_stamps) > 0
    gap_ns = int(trk.imu_max_gap_s * 1e9)
    reinits = reduced = 0
    with Renderer(lean_shader=lean_shader) as renderer:
        tracker = Tracker(predictor, renderer, seq.intr,
                          TrackerConfig(net_hw=predictor.input_hw, iterations=iterations))
        for obj, src in objs:
            tracker.init(obj, seq.models[src], seq.gt[src][0], int(seq.frame_stamps[0]))
        prev = int(seq.frame_stamps[0])
        n = min(frames, seq.n_frames - 1)
        for i in range(1, n + 1):
            stamp = int(seq.frame_stamps[i])
            # as the service: 1/2, 1/4 where every crop allows
            scale = tracker.decode_reduction(seq.frame_encoding)
            reduced += scale > 1
            t0 = time.perf_counter()
            image = seq.image(i, reduced=scale)
            t1 = time.perf_counter()
            sel = (seq.imu_stamps > prev) & (seq.imu_stamps <= stamp)
            imu.add(seq.imu_stamps[sel], seq.imu_accel[sel], seq.imu_gyro[sel],
                    seq.imu_orientation[sel])
            window, _ = imu.window(stamp)
            rotation = None
            if gyro_prior:  # the gyro since the last step, as the service's rig worker
                lo, hi = np.searchsorted(seq.imu_stamps, [prev - gap_ns, stamp], "right")
                rotation = gyro_camera_rotation(seq.imu_stamps[lo:hi], seq.imu_gyro[lo:hi],
                                                seq.T_cam_imu, trk.imu_max_gap_s)
            t2 = time.perf_counter()
            tm = tracker.step(image, stamp, window, image_scale=scale, camera_rotation=rotation)
            t3 = time.perf_counter()
            payloads = [(o, codec.encode(pose_message("bench", o, tracker.tracks[o].T_co,
                                                      stamp, "cam", "tracking", 1.0)))
                        for o, _ in objs]
            t4 = time.perf_counter()
            for o, data in payloads:
                if o in pubs:
                    pubs[o].put(data)
            t5 = time.perf_counter()
            for stage, v in (("decode", t1 - t0), ("imu", t2 - t1), ("render", tm.render_s),
                             ("crop", tm.crop_s), ("network", tm.network_s),
                             ("update", tm.update_s), ("encode", t4 - t3),
                             ("publish", t5 - t4)):
                times[stage].append(v)
            totals.append(t5 - t0)
            net_only.append(tm.total())
            prev = stamp
            for obj, src in objs:  # keep n objects active: re-init a lost one from truth
                if tracker.tracks[obj].status is not TrackStatus.TRACKING and \
                        np.all(np.isfinite(seq.gt[src][i])):
                    tracker.init(obj, seq.models[src], seq.gt[src][i], stamp)
                    reinits += 1
    for p in pubs.values():
        p.undeclare()
    step_ms = _median_ms(totals)
    return {
        "objects": n_objects,
        "frames": len(totals),
        "stages_ms": {k: _median_ms(v) for k, v in times.items()},
        "step_ms": step_ms,
        "fps": round(1e3 / step_ms, 1),
        "object_fps": round(n_objects * 1e3 / step_ms, 1),
        "track_ms": _median_ms(net_only),  # render + crop + network + update
        "track_object_fps": round(n_objects * 1e3 / _median_ms(net_only), 1),
        "reinits": reinits,
        "reduced_decodes": reduced,
    }


def _predictor(preset: str, device: str, precision: str, runtime: str | None = None):
    """(NetworkPredictor, model description) for a preset."""
    import torch

    from vipose.service.node.config import ModelsConfig
    from vipose.service.vision import network
    from vipose.service.vision.refiner import NetworkPredictor

    shipped = Path(ModelsConfig().default_path)
    int8 = None
    if preset == "lite" and shipped.is_file():
        model, _ = network.load_checkpoint(shipped)
        what = f"shipped {shipped.name}"
        if precision == "int8":
            try:
                int8 = read_int8_graph(shipped)
            except Int8GraphError as e:
                print(f"vipose-bench: {e}", file=sys.stderr)
    else:
        torch.manual_seed(0)
        cfg = network.paper_config() if preset == "paper" else network.lite_config()
        model = network.VIPoseNet(cfg).eval()
        what = "random init (no trained weights of this preset; same compute)"
    pred = NetworkPredictor(network.fold_batchnorm(model), use_imu=ModelsConfig().use_imu,
                            device=device, precision=precision, runtime=runtime,
                            int8_graph=int8)
    pred.prepare()
    return pred, what


def _e2e(preset: str, cache: Path, seconds: float, threads: int, precision: str,
         runtime: str | None = None) -> dict[str, Any]:
    import torch

    from vipose.service.node.config import ModelsConfig
    from vipose.service.vision import network

    from . import service as bench

    if preset == "lite" and Path(ModelsConfig().default_path).is_file():
        model = Path(ModelsConfig().default_path)
    else:
        model = cache / f"random-{preset}.pt"
        if not model.exists():
            torch.manual_seed(0)
            cfg = network.paper_config() if preset == "paper" else network.lite_config()
            network.save_checkpoint(model, network.VIPoseNet(cfg), {"stage": "bench-random"})
    rec = bench._recording(cache, 1, seconds, 640, 480)
    r = bench.run_once(rec, model, torch_threads=threads, precision=precision, runtime=runtime)
    return {k: r[k] for k in ("frames_sent", "frames_in", "frames_processed", "frames_dropped",
                              "dropped_by_reason", "frame_to_pose_ms", "cpu_cores")}


def jpeg_decode_ms(seq: Any, frames: int = 50) -> dict[str, float]:
    """Median ms to decode one of the recording's JPEG frames in full and at 1/2 and
    1/4 (``tracking.reduced_decode``), over its first ``frames`` frames."""
    out = {}
    for r in (1, *sorted(JPEG_REDUCTIONS)):
        times = []
        for i in range(min(frames, seq.n_frames)):
            t0 = time.perf_counter()
            seq.image(i, reduced=r)
            times.append(time.perf_counter() - t0)
        out[str(r)] = _median_ms(times)
    return out


def undistort_ms(seq: Any, frames: int = 20) -> dict[str, float]:
    """Median ms to undistort one frame (``tracking``'s per-frame cost for a camera
    with lens distortion: EuRoC's plumb_bob lens put on the recording's camera) at
    full size and at 1/2 and 1/4 (a reduced decode), maps cached as in the service."""
    from dataclasses import replace

    from vipose.service.vision.undistort import undistort_image

    lens = replace(seq.intr, distortion_model="plumb_bob",
                   D=(-0.28, 0.074, 0.0002, 0.00002, 0.0))
    out = {}
    for r in (1, *sorted(JPEG_REDUCTIONS)):
        images = [seq.image(i, reduced=r) for i in range(min(frames, seq.n_frames))]
        undistort_image(images[0], lens)  # the maps, once
        times = []
        for img in images:
            t0 = time.perf_counter()
            undistort_image(img, lens)
            times.append(time.perf_counter() - t0)
        out[str(r)] = _median_ms(times)
    return out


def _table(res: dict[str, Any]) -> str:
    env = res["env"]
    lines = [f"vipose-bench: {env['cpu_count']} CPUs ({env['cpu_capability']}), torch "
             f"{env['torch']} ({env['threads']} threads), onnxruntime {env['onnxruntime']}, "
             f"device {env['device']}; load average {env['loadavg_start']} at the start, "
             f"{env.get('loadavg_end')} at the end"]
    for preset, r in res["presets"].items():
        lines.append(f"\n[{preset}] model: {r['model']}, {r['precision']}, runtime "
                     f"{r['runtime']}, shader {r.get('shader', 'one_light')}")
        head = "objects |     runtime | " + " | ".join(f"{s:>7}" for s in _STAGES) + \
            " |  step ms |  fps | obj-fps | track obj-fps"
        lines.append(head)
        lines.append("-" * len(head))
        for o in r["offline"]:
            st = o["stages_ms"]
            lines.append(f"{o['objects']:>7} | {r['runtime']:>11} | "
                         + " | ".join(f"{st[s]:7.2f}" for s in _STAGES)
                         + f" | {o['step_ms']:8.2f} | {o['fps']:4.0f} | {o['object_fps']:7.0f}"
                         f" | {o['track_object_fps']:7.0f}")
        lines.append("  (stages: decode/imu/step per frame; render, crop: all objects; network: "
                     "one batch; encode, publish: all poses)")
        e = r.get("e2e")
        if e:
            f = e["frame_to_pose_ms"] or {}
            lines.append(f"  end to end, 1 object at 25 Hz: sent {e['frames_sent']}, in "
                         f"{e['frames_in']}, processed {e['frames_processed']}, dropped "
                         f"{e['frames_dropped']} {e['dropped_by_reason'] or ''}; frame-to-pose "
                         f"p50 {f.get('p50')} / p95 {f.get('p95')} / p99 {f.get('p99')} ms; "
                         f"service CPU {e['cpu_cores']} cores")
    d = res.get("jpeg_decode_ms")
    if d:
        lines.append(f"\nJPEG decode, one {res['frame_size']} frame: full {d['1']:.2f} ms, "
                     + ", ".join(f"1/{r} {d[r]:.2f} ms ({d[r] / d['1']:.2f}x)"
                                 for r in d if r != "1")
                     + " (reduced where every crop window allows: tracking.reduced_decode)")
    u = res.get("undistort_ms")
    if u:
        lines.append(f"undistort, one {res['frame_size']} frame (a lens with distortion): "
                     + ", ".join(f"{'full' if r == '1' else '1/' + r} {u[r]:.2f} ms" for r in u))
    for a, b in _variant_pairs(res["presets"]):
        ra, rb = res["presets"][a]["offline"], res["presets"][b]["offline"]
        lines.append(f"\n{b} / {a} step time: " + ", ".join(
            f"{x['objects']} obj {y['step_ms'] / x['step_ms']:.2f}x (network "
            f"{y['stages_ms']['network'] / x['stages_ms']['network']:.2f}x)"
            for x, y in zip(ra, rb, strict=True)))
    if res.get("targets"):
        lines.append("\ntargets (2 CPU cores; on this machine, this run):")
        for t in res["targets"]:
            v = t["value"]
            shown = " / ".join(f"{x}" for x in v) if isinstance(v, list) else f"{v}"
            lines.append(f"  {'met    ' if t['met'] else 'MISSED '} {t['target']}: "
                         f"{t['preset']} {shown}")
    return "\n".join(lines)


#: The targets of the performance issue (2 CPU cores): single object offline fps,
#: 5 objects within a 25 Hz frame period, end-to-end p95 / p99 (1 object at 25 Hz),
#: paper preset fps.
TARGETS = {"single_fps": 100.0, "period_ms": 40.0, "e2e_p95_ms": 30.0, "e2e_p99_ms": 40.0,
           "paper_fps": 15.0}


def targets(presets: dict[str, Any]) -> list[dict[str, Any]]:
    """Each performance target against this run's figures: [{target, preset,
    value, met}], for the rows the run measured (5 objects offline is the proxy
    for "every frame at 25 Hz": ``vipose-bench-service --objects 5`` is the test)."""
    out = []
    for key, r in presets.items():
        rows = {o["objects"]: o for o in r["offline"]}
        lite = key.startswith("lite")
        if lite and 1 in rows:
            out.append({"target": f"single object >= {TARGETS['single_fps']:.0f} fps",
                        "preset": key, "value": rows[1]["fps"],
                        "met": rows[1]["fps"] >= TARGETS["single_fps"]})
        if lite and 5 in rows:
            out.append({"target": f"5 objects: step <= {TARGETS['period_ms']:.0f} ms (25 Hz)",
                        "preset": key, "value": rows[5]["step_ms"],
                        "met": rows[5]["step_ms"] <= TARGETS["period_ms"]})
        f = (r.get("e2e") or {}).get("frame_to_pose_ms") or {}
        if lite and f.get("p95") is not None:
            ok = f["p95"] <= TARGETS["e2e_p95_ms"] and f["p99"] <= TARGETS["e2e_p99_ms"]
            ok = ok and r["e2e"]["frames_processed"] == r["e2e"]["frames_sent"]
            out.append({"target": f"end to end p95 <= {TARGETS['e2e_p95_ms']:.0f} ms, p99 <= "
                        f"{TARGETS['e2e_p99_ms']:.0f} ms, every frame",
                        "preset": key, "value": [f["p95"], f["p99"]], "met": ok})
        if not lite and 1 in rows:
            out.append({"target": f"paper preset >= {TARGETS['paper_fps']:.0f} fps",
                        "preset": key, "value": rows[1]["fps"],
                        "met": rows[1]["fps"] >= TARGETS["paper_fps"]})
    return out


def _variant_pairs(presets: dict[str, Any]) -> list[tuple[str, str]]:
    """(first key, second key) of the runs of one preset that differ in precision
    alone (float32 against bfloat16 or int8), in runtime alone (torch, onnxruntime) or
    in shader alone (pyrender, one_light)."""
    out = []
    for k in presets:
        parts = k.split("/")
        for a, b in (("float32", "bfloat16"), ("float32", "int8"), ("torch", "onnxruntime"),
                     ("pyrender", "one_light")):
            if a in parts:
                other = "/".join(b if x == a else x for x in parts)
                if other in presets:
                    out.append((k, other))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vipose-bench``; 0 measured, 2 bad arguments."""
    p = argparse.ArgumentParser(prog="vipose-bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("lite", "paper", "both"), default="both")
    p.add_argument("--iterations", type=int, default=1, metavar="N",
                   help="network passes per frame, as the service's tracking.iterations "
                   "(default 1)")
    p.add_argument("--objects", type=int, nargs="+", default=[1, 2, 5, 8], metavar="N",
                   help="object counts on one rig (default 1 2 5 8)")
    p.add_argument("--frames", type=int, default=60, help="tracking steps per count")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1, the service's default)")
    p.add_argument("--device", default="auto", help="auto (cuda when present), cpu or cuda")
    p.add_argument("--precision", choices=(*PRECISIONS, "both"), nargs="+",
                   default=None, help="network precision(s), alternating per object count "
                   "(default: the service's models.precision); both: float32 then bfloat16; "
                   "int8: the shipped weights' int8 graph (python -m vipose.training.quantize)")
    p.add_argument("--runtime", choices=(*RUNTIMES, "both"), default=None,
                   help="inference runtime (default: the service's models.runtime); both: "
                   "torch and onnxruntime, alternating per object count, with the ratio")
    p.add_argument("--shader", choices=(*SHADERS, "both"), default="one_light",
                   help="the renderer's shader (default one_light, the service's); both: "
                   "pyrender's own mesh.frag (the same images) and one_light, alternating "
                   "per object count, with the ratio; the end-to-end run is one_light's")
    p.add_argument("--no-service", action="store_true", help="skip the end-to-end run")
    p.add_argument("--e2e-seconds", type=float, default=8.0,
                   help="length of the end-to-end replay, s")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "vipose-bench"),
                   help="where synthesized recordings are kept")
    add_json_option(p, "every figure too")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.objects) or args.frames < 2 or args.threads < 1 \
            or args.iterations < 1:
        p.error("--objects, --frames and --threads must be positive (--frames >= 2)")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from vipose.service.vision.renderer import rasterize_inline

    rasterize_inline()  # as the service does
    import torch
    import zenoh

    from vipose.datagen.sequences import load_sequence
    from vipose.service.node.heap import settle

    from . import service as bench

    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" \
        else args.device
    if device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device")
    torch.set_num_threads(args.threads)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    rec = bench._recording(cache, 5, max(4.0, (args.frames + 2) / 25), 640, 480)
    seq = load_sequence(rec)
    ep = loopback_endpoint()
    pub_session = zenoh.open(peer_config(listen=ep))
    sub_session = zenoh.open(peer_config(connect=ep))
    received = [0]
    sub = sub_session.declare_subscriber("vipose/bench/objects/*/pose",
                                         lambda _s: received.__setitem__(0, received[0] + 1))
    res: dict[str, Any] = {
        "env": {"torch": torch.__version__, "threads": torch.get_num_threads(),
                "cpu_count": os.cpu_count(), "device": device,
                "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                "onnxruntime": onnxruntime_version(),
                "loadavg_start": [round(x, 2) for x in os.getloadavg()],
                "machine": platform.machine(), "python": platform.python_version()},
        "presets": {},
    }
    from vipose.service.node.config import ModelsConfig

    presets = ("lite", "paper") if args.preset == "both" else (args.preset,)
    precisions = tuple(dict.fromkeys(
        q for v in (args.precision or [ModelsConfig().precision])
        for q in (("float32", "bfloat16") if v == "both" else (v,))))
    runtimes = RUNTIMES if args.runtime == "both" else (args.runtime or ModelsConfig().runtime,)
    shaders = SHADERS if args.shader == "both" else (args.shader,)
    try:
        for preset in presets:
            # the variants of a preset alternate per object count (a loaded machine
            # drifts between runs; what is compared should run side by side)
            preds = {}
            for precision in precisions:
                for runtime, shader in itertools.product(runtimes, shaders):
                    key = "/".join([preset] + [precision] * (len(precisions) > 1)
                                   + [runtime] * (len(runtimes) > 1)
                                   + [shader] * (len(shaders) > 1))
                    pred, what = _predictor(preset, device, precision, runtime)
                    if pred.runtime != runtime and len(runtimes) > 1:
                        print(f"[{key}] skipped: runs on {pred.runtime}", file=sys.stderr)
                        continue
                    if precision == "int8" and pred.precision != "int8":
                        print(f"[{key}] skipped: no int8 graph of {what} runs here",
                              file=sys.stderr)
                        continue
                    preds[key] = pred, precision, runtime, shader
                    res["presets"][key] = {"model": what, "precision": pred.precision,
                                           "runtime": pred.runtime, "shader": shader,
                                           "use_imu": pred.use_imu,
                                           "offline": []}
            settle(f"bench {preset}")
            for n in args.objects:
                for key, (pred, _, _, shader) in preds.items():
                    print(f"[{key}] {n} object(s), {args.frames} frames ...", file=sys.stderr,
                          flush=True)
                    res["presets"][key]["offline"].append(
                        offline_run(seq, pred, n, args.frames, pub_session, args.iterations,
                                    lean_shader=shader == "one_light"))
            for key, (_, precision, runtime, shader) in preds.items():
                if not args.no_service and shader == "one_light":
                    print(f"[{key}] end to end through the service ...", file=sys.stderr,
                          flush=True)
                    res["presets"][key]["e2e"] = _e2e(preset, cache, args.e2e_seconds,
                                                      args.threads, precision, runtime)
    finally:
        sub.undeclare()
        sub_session.close()
        pub_session.close()
    res["env"]["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    res["poses_received_by_subscriber"] = received[0]
    res["frame_size"] = f"{seq.intr.width}x{seq.intr.height}"
    res["jpeg_decode_ms"] = jpeg_decode_ms(seq)
    res["undistort_ms"] = undistort_ms(seq)
    res["targets"] = targets(res["presets"])
    print(_table(res), flush=True)
    write_json(res, args.json, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
