"""``vipose-synth``: write a VIYCB-like synthetic recording (MCAP).

Exit codes: 0 written, 2 bad arguments (unknown object, unreadable mesh), 1 failure.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import asdict

from vipose.datagen.layout import OCCLUSION_LEVELS
from vipose.datagen.trajectory import MOTION_PROFILES
from vipose.protocol.cli_args import add_json_option, write_json

log = logging.getLogger("vipose.synth")

EXAMPLES = """\
examples:
  vipose-synth --out scene.mcap                      # 10 s, the 5 built-in objects
  vipose-synth --out hard.mcap --occlusion heavy --motion aggressive --seconds 30 --seed 7
  vipose-synth --out mine.mcap --objects cracker_box ./my_part.ply --seconds 5
  vipose-synth --out lens.mcap --seed 1 --distortion -0.28 0.074 0.0002 0.00002 0
  vipose-synth --out held.mcap --moving 1 --motion aggressive   # cracker_box held and moved
"""


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    from vipose.objects.builtin import BUILTIN_OBJECTS

    p = argparse.ArgumentParser(
        prog="vipose-synth",
        description="Synthesize a recording like the paper's VIYCB: objects close together on "
        "a textured table, a hand-held camera + IMU rig moving around them; 640x480 JPEG "
        "frames at 25 Hz, 200 Hz IMU with EuRoC-grade noise, ground-truth poses and visible "
        "fractions, the meshes attached. Deterministic for a given --seed.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="output MCAP file")
    p.add_argument("--objects", nargs="+", default=list(BUILTIN_OBJECTS),
                   metavar="NAME_OR_MESH_PATH",
                   help=f"built-in names ({', '.join(BUILTIN_OBJECTS)}), procedural objects "
                   "(procedural:<seed>, or a range procedural:<a>-<b>; plain:<seed> is that "
                   "geometry without colour, as an untextured CAD mesh; thin:<seed> a flat, "
                   "elongated printed object) or mesh files "
                   "(OBJ, PLY, GLB/GLTF, STL in metres; ID=PATH names the object ID, else it "
                   "is named after the file); default: the five built-ins")
    p.add_argument("--seconds", type=float, default=10.0, help="camera seconds (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--occlusion", choices=OCCLUSION_LEVELS, default="medium",
                   help="how close the objects stand; heavy adds tall distractors (default medium)")
    p.add_argument("--motion", choices=tuple(MOTION_PROFILES), default="calm",
                   help="hand-held motion profile (default calm)")
    p.add_argument("--moving", type=int, default=0, metavar="N",
                   help="the first N of --objects are held: each is lifted off the table and "
                   "moved along its own smooth random path (~10-15 cm, turning by ~20-45 deg "
                   "over 10 s, at a hand's pace for --motion); the IMU stays the rig's, so the "
                   "gyro does not see that motion. The metadata lists them (default 0: every "
                   "object static)")
    p.add_argument("--distortion", nargs=5, type=float, default=None,
                   metavar=("K1", "K2", "P1", "P2", "K3"),
                   help="lens distortion of the frames (plumb_bob, OpenCV order; EuRoC's "
                   "cam0: -0.28 0.074 0.0002 0.00002 0); the camera info carries it")
    p.add_argument("--distortion-not-in-info", action="store_true",
                   help="with --distortion: the camera info claims no distortion (what an "
                   "uncalibrated lens looks like to the tracker)")
    p.add_argument("--rig", default="rig0", help="rig id in the keys (default rig0)")
    p.add_argument("--prefix", default="vipose", help="key prefix (default vipose)")
    p.add_argument("--foxglove", action="store_true",
                   help="also write Foxglove views (/<rig>/image, /<rig>/calibration, "
                   "/<rig>/<obj>/gt: the topics of vipose-view); needs foxglove-sdk")
    add_json_option(p, "a summary")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vipose-synth``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # "no OpenGL_accelerate" chatter
    from tqdm import tqdm

    from vipose.datagen.synth import SynthConfig, resolve_objects, synthesize
    from vipose.protocol.keys import validate_id, validate_prefix
    from vipose.service.vision.meshes import MeshError

    try:
        validate_id(args.rig, "rig")
        validate_prefix(args.prefix)
        if args.seconds <= 0 or args.seconds > 3600:
            raise ValueError("--seconds must be in (0, 3600]")
        n_objects = len(resolve_objects(args.objects))  # fail early, before any rendering
        if not 0 <= args.moving <= n_objects:
            raise ValueError(f"--moving must be in [0, {n_objects}] (the number of objects)")
        if args.distortion_not_in_info and not args.distortion:
            raise ValueError("--distortion-not-in-info goes with --distortion K1 K2 P1 P2 K3")
    except (ValueError, MeshError) as e:
        print(f"vipose-synth: error: {e}", file=sys.stderr)
        return 2
    cfg = SynthConfig(objects=tuple(args.objects), seconds=args.seconds, seed=args.seed,
                      occlusion=args.occlusion, motion=args.motion, rig=args.rig,
                      prefix=args.prefix, distortion=tuple(args.distortion or ()),
                      distortion_in_info=not args.distortion_not_in_info, moving=args.moving)
    t0 = time.perf_counter()
    bar = tqdm(total=int(cfg.seconds * cfg.fps), unit="frame", desc="synthesizing",
               disable=args.quiet, file=sys.stderr)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    try:
        summary = synthesize(cfg, args.out, progress, foxglove=args.foxglove)
    except KeyboardInterrupt:
        bar.close()
        print("vipose-synth: interrupted; the output file is incomplete", file=sys.stderr)
        return 130
    bar.close()
    wall = time.perf_counter() - t0
    out = asdict(summary) | {"wall_s": round(wall, 3),
                             "frames_per_s": round(summary.frames / wall, 2)}
    log.info("wrote %s: %d frames, %d IMU samples, %s, in %.1f s (%.1f frames/s)", args.out,
             summary.frames, summary.imu_samples, ", ".join(summary.objects), wall,
             out["frames_per_s"])
    for k, v in summary.mean_visible_fraction.items():
        log.info("  %-18s mean visible %.2f, min %.2f%s", k, v, summary.min_visible_fraction[k],
                 ", held (moving)" if k in summary.moving else "")
    write_json(out, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
