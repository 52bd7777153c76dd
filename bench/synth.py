"""``vipose-bench-synth``: how fast synthetic recordings are made (a benchmark, not a test).

Prints frames per second at 640 x 480 with the five built-in objects, per
occlusion level, and the time split between rendering and the rest.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from vipose.protocol.cli_args import add_json_option, write_json


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    p = argparse.ArgumentParser(prog="vipose-bench-synth", description=__doc__)
    p.add_argument("--seconds", type=float, default=4.0, help="recording length per case")
    add_json_option(p, "the figures")
    args = p.parse_args(argv)
    from vipose.datagen.synth import SynthConfig, synthesize
    from vipose.replay import synth
    from vipose.service.vision.renderer import Renderer

    render_time = [0.0]
    orig = Renderer.render

    def timed(self, *a, **k):  # measure the render share without touching synth's code
        t = time.perf_counter()
        try:
            return orig(self, *a, **k)
        finally:
            render_time[0] += time.perf_counter() - t

    rows = []
    with tempfile.TemporaryDirectory() as d:
        Renderer.render = timed  # type: ignore[method-assign]
        try:
            for occ in ("none", "medium", "heavy"):
                render_time[0] = 0.0
                cfg = SynthConfig(seconds=args.seconds, occlusion=occ, motion="aggressive")
                t0 = time.perf_counter()
                s = synthesize(cfg, Path(d) / f"{occ}.mcap")
                wall = time.perf_counter() - t0
                rows.append({"occlusion": occ, "frames": s.frames, "wall_s": round(wall, 2),
                             "frames_per_s": round(s.frames / wall, 2),
                             "render_ms_per_frame": round(1e3 * render_time[0] / s.frames, 1),
                             "other_ms_per_frame": round(1e3 * (wall - render_time[0])
                                                         / s.frames, 1)})
        finally:
            Renderer.render = orig  # type: ignore[method-assign]
    print(f"vipose-synth speed, 640x480, 5 built-in objects + room, {synth.GENERATOR_VERSION=}")
    print(f"{'occlusion':<10}{'frames':>8}{'wall s':>9}{'frames/s':>10}{'render ms':>11}"
          f"{'other ms':>10}")
    for r in rows:
        print(f"{r['occlusion']:<10}{r['frames']:>8}{r['wall_s']:>9}{r['frames_per_s']:>10}"
              f"{r['render_ms_per_frame']:>11}{r['other_ms_per_frame']:>10}")
    write_json(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
