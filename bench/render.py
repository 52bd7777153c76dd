"""Micro-benchmark of the renderer: ``vipose-bench-render``.

Renders 1 and 5 built-in objects at 640x480 (a camera frame) and at the
network's crop resolutions 240x320 and 120x160 (intrinsics scaled from the
frame's), shaded (``render``) and unshaded (``render_masks``), with and without
visibility masks, and prints the median and 90th percentile time per call.
A benchmark, not a test: numbers depend on the machine (Mesa llvmpipe on CPU).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from vipose.datagen.models import builtin_model
from vipose.objects.builtin import BUILTIN_OBJECTS
from vipose.protocol.cli_args import add_json_option, write_json
from vipose.service.vision.camera import Intrinsics, crop_intrinsics, enlarged_box
from vipose.service.vision.renderer import Renderer

from .common import percentiles

# VIPose's camera: 640x480; fx = fy = 600 is close to the YCB-Video cameras.
FRAME_K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
SIZES = ((640, 480, "frame"), (320, 240, "crop"), (160, 120, "crop"))


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """K for the same view resampled by ``scale`` (pixel centres at integers)."""
    out = K.astype(np.float64).copy()
    out[0, 0] *= scale
    out[1, 1] *= scale
    out[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
    return out


def scene(n_objects: int) -> list[tuple[object, np.ndarray]]:
    """Built-in objects in a row 0.6-0.8 m in front of the camera, turned to show
    two faces each; with 5 they overlap a little, as on a table."""
    objects = []
    for i, name in enumerate(BUILTIN_OBJECTS[:n_objects]):
        angle = 2.6 + 0.4 * i
        c, s = np.cos(angle), np.sin(angle)
        T = np.eye(4)
        T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
        x = 0.0 if n_objects == 1 else -0.24 + 0.12 * i
        T[:3, 3] = (x, 0.02 * (i % 2), 0.6 + 0.05 * i)
        objects.append((builtin_model(name), T))
    return objects


def crop_views(n_objects: int, width: int, height: int
               ) -> list[tuple[object, np.ndarray, np.ndarray]]:
    """The tracker's renders for :func:`scene`'s objects (5 at most, repeated beyond):
    (model, T_co, K of the object's enlarged crop window at width x height)."""
    intr = Intrinsics(width=640, height=480, fx=FRAME_K[0, 0], fy=FRAME_K[1, 1],
                      cx=FRAME_K[0, 2], cy=FRAME_K[1, 2])
    objects = scene(min(n_objects, len(BUILTIN_OBJECTS)))
    views = []
    for i in range(n_objects):
        model, T = objects[i % len(objects)]
        box = enlarged_box(intr, T, model.bbox_corners, model.centre, 1.4)
        views.append((model, T, crop_intrinsics(intr, box, width, height).K))
    return views


def time_calls(fn: Callable[[], object], repeats: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - start
    return times * 1e3


def run(repeats: int, warmup: int) -> tuple[list[dict], dict]:
    rows: list[dict] = []
    with Renderer() as renderer:
        info = renderer.gl_info()
        for width, height, kind in SIZES:
            K = scaled_intrinsics(FRAME_K, width / 640)
            for n in (1, 5):
                objects = scene(n)
                for mode in ("render", "render_masks"):
                    for visibility in (False, True):
                        call = getattr(renderer, mode)

                        def fn(call=call, objects=objects, K=K, w=width, h=height,
                               v=visibility) -> object:
                            return call(objects, K, w, h, visibility=v)

                        ms = time_calls(fn, repeats, warmup)
                        rows.append({
                            "size": f"{width}x{height}", "kind": kind, "objects": n,
                            "mode": mode, "visibility": visibility,
                            "median_ms": float(np.median(ms)),
                            "p90_ms": percentiles(ms, (90,))["p90"],
                            "repeats": repeats,
                        })
        with Renderer(lean_shader=False) as reference:
            rows.extend(_crop_rows(renderer, reference, repeats, warmup))
    meta = {
        "gl": info, "python": sys.version.split()[0], "machine": platform.machine(),
        "cpus": os.cpu_count(), "faces": {m.name: m.n_faces for m, _ in scene(5)},
    }
    return rows, meta


def _crop_rows(renderer: Renderer, reference: Renderer, repeats: int, warmup: int
               ) -> list[dict]:
    """The tracker's per-object crops: one ``render`` per crop against one
    ``render_crops`` pass, and that pass shaded by pyrender's own ``mesh.frag`` and
    uniform calls (``reference``, the same images), timed in alternating blocks so
    drift hits all alike."""
    rows = []
    for width, height, _ in SIZES[1:]:
        for n in (1, 5, 8):
            views = crop_views(n, width, height)
            calls = {
                "render x N": lambda v=views, w=width, h=height: [
                    renderer.render([(m, T)], Kc, w, h).rgb for m, T, Kc in v],
                "render_crops": lambda v=views, w=width, h=height: renderer.render_crops(v, w, h),
                "pyrender.frag": lambda v=views, w=width, h=height: reference.render_crops(
                    v, w, h),
            }
            times: dict[str, list[np.ndarray]] = {k: [] for k in calls}
            block = max(1, repeats // 5)
            for _ in range(0, repeats, block):
                for mode, fn in calls.items():
                    times[mode].append(time_calls(fn, block, warmup))
            per_crop = float(np.median(np.concatenate(times["render x N"])))
            for mode, blocks in times.items():
                ms = np.concatenate(blocks)
                rows.append({
                    "size": f"{width}x{height}", "kind": "crops", "objects": n, "mode": mode,
                    "visibility": False, "median_ms": float(np.median(ms)),
                    "p90_ms": percentiles(ms, (90,))["p90"], "repeats": len(ms),
                    "ratio": float(np.median(ms)) / per_crop,
                })
    return rows


def format_table(rows: Sequence[dict]) -> str:
    header = f"{'size':>8} {'kind':>5} {'obj':>3} {'mode':>13} {'vis':>3} " \
             f"{'median ms':>9} {'p90 ms':>7} {'calls/s':>7} {'ratio':>5}"
    lines = [header, "-" * len(header)]
    for r in rows:
        lines.append(
            f"{r['size']:>8} {r['kind']:>5} {r['objects']:>3} {r['mode']:>13} "
            f"{'yes' if r['visibility'] else 'no':>3} {r['median_ms']:9.2f} {r['p90_ms']:7.2f} "
            f"{1000.0 / r['median_ms']:7.0f}"
            + (f" {r['ratio']:5.2f}" if "ratio" in r else "")
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="vipose-bench-render",
        description="Time the renderer on built-in objects: frame and crop sizes, "
        "1 and 5 objects, shaded or masks only, with and without visibility; then the "
        "tracker's crops (kind 'crops': 1, 5, 8 objects, each in its own crop window), "
        "one render per crop against one render_crops pass, and that pass with pyrender's "
        "own shader and uniform calls (pyrender.frag: the same images; ratio = to one "
        "render per crop).",
    )
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per row")
    parser.add_argument("--warmup", type=int, default=5, help="untimed calls per row first")
    add_json_option(parser, "the results too")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0:
        parser.error("--repeats must be >= 1 and --warmup >= 0")
    rows, meta = run(args.repeats, args.warmup)
    gl = meta["gl"]
    print(f"renderer: {gl['renderer']} ({gl['version']}), {meta['cpus']} CPUs; "
          f"faces per object: {meta['faces']}")
    print(format_table(rows))
    write_json({"meta": meta, "rows": rows}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
