"""``vipose-import``: a vipose recording (MCAP) from your own frames, intrinsics, meshes
and ground-truth poses, for ``vipose-eval`` and ``vipose-replay``."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vipose.protocol.cli_args import add_json_option, positive, write_json

__all__ = ["build_parser", "main"]

PROG = "vipose-import"
EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

log = logging.getLogger(PROG)

DESCRIPTION = """\
Build a vipose recording (MCAP: camera info, JPEG frames, ground-truth poses,
the meshes attached, IMU if given) from a folder of images or a video, the
camera's intrinsics, the objects' meshes and their ground-truth poses, so that
`vipose-eval` scores the tracker on it (methods that need no IMU run on a
recording without IMU) and `vipose-replay` plays it into a service.

Ground truth (T_co: object -> camera, OpenCV optical frame, metres):
  --poses FILE --poses-format rt   one line per frame: a 3x4 [R|t] row major
                                   (12 numbers, KITTI's layout) or a 4x4 (16),
                                   optionally after a frame index
  --poses FILE --poses-format tum  'stamp tx ty tz qx qy qz qw' (seconds),
                                   matched to the nearest frame in time; with
                                   --object-in-world it is the camera's
                                   trajectory T_wc and T_co = inv(T_wc) T_wo
  --bop-scene DIR                  a BOP scene: scene_gt.json, scene_camera.json
                                   (K), rgb/ (frames), scene_gt_info.json (visible
                                   fractions); --object OBJ_ID=MESH per object,
                                   meshes in mm as BOP's (--mesh-scale 0.001)
--pose-units mm scales translations given in millimetres.

Frame stamps: --fps (default 30), --stamps FILE (one per frame), or the file
names with --stamps-from-names (integer ns). The IMU CSV (EuRoC layout) must be
on the frames' clock; a Kalibr camchain's T_cam_imu and timeshift_cam_imu are
applied.
"""

EPILOG = """\
examples:
  vipose-import mine.mcap --images frames/ --fps 30 --K 615 615 320 240 --size 640 480
      --object part=part_mm.stl --mesh-scale 0.001 --poses poses.txt --poses-format rt
  vipose-import scene.mcap --bop-scene ycbv/test/000048 --fps 30
      --object 1=ycbv/models/obj_000001.ply --object 14=ycbv/models/obj_000014.ply
      --mesh-scale 0.001
  vipose-import drone.mcap --video flight.mp4 --camera-info camchain.yaml
      --imu-csv imu.csv --object box=box.glb --poses gt.tum --poses-format tum
then:
  vipose-eval mine.mcap --protocol tracking --methods visual

exit codes: 0 written, 1 failure, 2 bad arguments or input files (the message
names the fix), 130 interrupted."""


def _object_arg(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected ID=MESH_FILE, got {text!r}")
    return name, path


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vipose-import``."""
    from vipose.clients.camera_info import add_intrinsics_arguments

    p = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", metavar="OUT.mcap", help="the recording to write")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", metavar="DIR", help="folder of frames (natural name order)")
    src.add_argument("--video", metavar="FILE", help="video file")
    src.add_argument("--bop-scene", metavar="DIR", help="BOP scene folder (frames in rgb/)")
    add_intrinsics_arguments(p)
    p.add_argument("--object", metavar="ID=MESH", type=_object_arg, action="append",
                   required=True, help="an object id and its mesh (OBJ, PLY, GLB, STL); "
                   "repeat for several (BOP: ID is the obj_id)")
    p.add_argument("--mesh-scale", metavar="S", type=positive(float), default=1.0,
                   help="mesh units -> metres (0.001 for meshes in mm; default 1)")
    p.add_argument("--poses", metavar="FILE", help="ground-truth poses of the (one) object")
    p.add_argument("--poses-format", choices=("rt", "tum"), default="rt",
                   help="layout of --poses (default rt)")
    p.add_argument("--pose-units", choices=("m", "mm"), default="m",
                   help="units of the translations in --poses (default m)")
    p.add_argument("--object-in-world", metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                   nargs=7, type=float, default=None,
                   help="tum: the poses are the camera's trajectory T_wc; the object's "
                   "fixed pose T_wo in that world (metres, quaternion xyzw)")
    st = p.add_argument_group("frame stamps (one way)")
    st.add_argument("--fps", metavar="F", type=positive(float), default=None,
                    help="frame rate (default 30; a video's own)")
    st.add_argument("--stamps", metavar="FILE", default=None,
                    help="one stamp per frame (integer ns, or seconds with a decimal point)")
    st.add_argument("--stamps-from-names", action="store_true",
                    help="--images: the file names are integer ns stamps")
    st.add_argument("--start-ns", metavar="NS", type=int, default=0,
                    help="stamp of the first frame with --fps (default 0)")
    p.add_argument("--imu-csv", metavar="FILE", help="IMU samples, EuRoC layout, frames' clock")
    p.add_argument("--attitude", choices=("integrate", "identity"), default="integrate",
                   help="IMU orientation when the CSV has none (default integrate)")
    p.add_argument("--rig", default="rig0", help="rig id in the keys (default rig0)")
    p.add_argument("--jpeg-quality", metavar="Q", type=int, default=95,
                   help="JPEG quality of the stored frames (default 95)")
    p.add_argument("--max-frames", metavar="N", type=positive(int), default=None,
                   help="only the first N frames")
    add_json_option(p, "a summary")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``vipose-import``; returns the exit code (see ``--help``)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format=f"{PROG}: %(message)s")
    from vipose.clients.camera_info import CalibrationError
    from vipose.clients.sources import SourceError, SourceUnavailable
    from vipose.protocol import ProtocolError

    from .importer import ImportInputError

    try:
        summary = _run(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; {args.out} is incomplete", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ImportInputError, SourceError, CalibrationError, ProtocolError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (SourceUnavailable, OSError) as exc:
        print(f"{PROG}: failed: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    write_json(summary, args.json)
    if not args.quiet:
        print(f"{PROG}: wrote {args.out}: {summary['frames']} frames, "
              f"{summary['ground_truth']} ground-truth poses of {', '.join(summary['objects'])}, "
              f"{summary['imu_samples']} IMU samples", file=sys.stderr)
    return EXIT_OK


def _frames_source(args: argparse.Namespace, folder: str | None) -> Any:
    from vipose.clients.sources import (
        ImageFolderSource,
        SourceError,
        VideoFileSource,
        read_stamps_file,
    )

    given = sum([args.fps is not None, args.stamps is not None, args.stamps_from_names])
    if given > 1:
        raise SourceError("--fps, --stamps and --stamps-from-names: give the stamps one way")
    if folder is not None:
        return ImageFolderSource(folder, fps=args.fps, start_ns=args.start_ns,
                                 stamps_from_names=args.stamps_from_names,
                                 stamps_ns=read_stamps_file(args.stamps) if args.stamps
                                 else None)
    if args.stamps_from_names or args.stamps:
        raise SourceError("--stamps / --stamps-from-names go with --images or --bop-scene")
    return VideoFileSource(args.video, fps=args.fps, start_ns=args.start_ns)


def _run(args: argparse.Namespace) -> dict[str, Any]:
    from vipose.clients.camera_info import (
        camera_info_from_args,
        camera_info_from_intrinsics,
        imu_stamps_on_camera_clock,
        load_timeshift,
    )
    from vipose.clients.sources import imu_orientation, read_imu_csv
    from vipose.protocol.keys import validate_id
    from vipose.protocol.poses import matrix_from_pose

    from . import importer as imp

    validate_id(args.rig, "rig")
    bop = args.bop_scene is not None
    if bop and args.poses:
        raise imp.ImportInputError("--bop-scene carries its poses: leave out --poses")
    if not bop and not args.poses:
        raise imp.ImportInputError("no ground truth: give --poses FILE (or --bop-scene DIR)")
    if args.poses and len(args.object) != 1:
        raise imp.ImportInputError("--poses holds one object's poses: give one --object")
    if args.object_in_world is not None and args.poses_format != "tum":
        raise imp.ImportInputError("--object-in-world goes with --poses-format tum")
    ids = [validate_id(name if not bop else _bop_name(name), "object") for name, _ in args.object]
    if len(set(ids)) != len(ids):
        raise imp.ImportInputError(f"an object id given twice: {ids}")
    scale = 0.001 if args.pose_units == "mm" else 1.0
    folder = args.images
    if bop:
        folder = str(Path(args.bop_scene) / "rgb")
        if not Path(folder).is_dir() and (Path(args.bop_scene) / "gray").is_dir():
            folder = str(Path(args.bop_scene) / "gray")
    src = _frames_source(args, folder)
    info = camera_info_from_args(args)
    frames = list(_take(src.frames(), args.max_frames))
    if not frames:
        raise imp.ImportInputError("no frames to import")
    stamps = np.asarray([f.stamp_ns for f in frames], dtype=np.int64)
    n = len(frames)
    h, w = frames[0].image.shape[:2]

    meshes = [imp.mesh_glb(path, args.mesh_scale) for _, path in args.object]
    objects: list[imp.ImportedObject] = []
    if bop:
        obj_ids = [int(name) for name, _ in args.object]
        img_ids, T, vis, K = imp.read_bop_scene(args.bop_scene, obj_ids)
        stems = [int(p.stem) for p in src.files[:n]] if all(
            p.stem.isdigit() for p in src.files[:n]) else None
        if stems != img_ids[:n]:
            raise imp.ImportInputError(f"{folder}: image names do not match scene_gt.json's "
                                       "image ids (000000.png ... for ids 0 ...)")
        if info is None:
            info = camera_info_from_intrinsics((K[0, 0], K[1, 1], K[0, 2], K[1, 2]), (w, h))
        for oid, o, glb in zip(ids, obj_ids, meshes, strict=True):
            objects.append(imp.ImportedObject(oid, glb, T[o][:n], vis[o][:n]))
    else:
        if info is None:
            raise imp.ImportInputError("no intrinsics: give --camera-info FILE or --K fx fy cx "
                                       "cy --size W H")
        if args.poses_format == "rt":
            T = imp.read_rt_poses(args.poses, scale)
            if len(T) < n:
                raise imp.ImportInputError(f"{args.poses}: {len(T)} poses for {n} frames: one "
                                           "line per frame (or --max-frames)")
            T = T[:n]
        else:
            pst, P = imp.read_tum(args.poses, scale)
            if args.object_in_world is not None:
                v = args.object_in_world
                T_wo = matrix_from_pose(np.asarray(v[:3]), np.asarray(v[3:]) /
                                        np.linalg.norm(v[3:]))
                P = np.linalg.inv(P) @ T_wo
            period = float(np.median(np.diff(stamps))) if n > 1 else 1e9
            idx = imp.match_stamps(stamps, pst, int(period / 2))
            if not np.any(idx >= 0):
                raise imp.ImportInputError(
                    f"{args.poses}: no pose stamp within half a frame of any frame (poses "
                    f"{pst[0] / 1e9:.3f}..{pst[-1] / 1e9:.3f} s, frames {stamps[0] / 1e9:.3f}.."
                    f"{stamps[-1] / 1e9:.3f} s): put the frames on the poses' clock (--stamps "
                    "or --start-ns)")
            T = np.where((idx >= 0)[:, None, None], P[np.maximum(idx, 0)], np.nan)
        objects.append(imp.ImportedObject(ids[0], meshes[0], T, np.ones(n)))
    for o in objects:
        problem = imp.translation_units_problem(o.T_co)
        if problem is not None:
            raise imp.ImportInputError(f"object {o.id}: {problem}")

    imu = None
    if args.imu_csv:
        samples = read_imu_csv(args.imu_csv)
        if args.camera_info:
            shift = load_timeshift(args.camera_info, camera=args.camera_name)
            samples = replace(samples, stamp_ns=imu_stamps_on_camera_clock(samples.stamp_ns,
                                                                           shift))
        if info.T_cam_imu is None:
            log.warning("IMU without T_cam_imu (a Kalibr camchain gives it): the IMU is taken "
                        "as aligned with the camera")
        imu = (samples.stamp_ns, samples.accel, samples.gyro,
               imu_orientation(samples, args.attitude))

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="frame", desc="importing", file=sys.stderr)
    try:
        return imp.write_recording(
            args.out, ((f.stamp_ns, f.image) for f in frames), info, objects, rig=args.rig,
            imu=imu, jpeg_quality=args.jpeg_quality,
            progress=(lambda k: bar.update(k - bar.n)) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()


def _bop_name(name: str) -> str:
    from .importer import ImportInputError

    if not name.isdigit():
        raise ImportInputError(f"--bop-scene: --object takes OBJ_ID=MESH with the "
                                         f"integer BOP obj_id, got {name!r}")
    return f"obj_{int(name):06d}"


def _take(it: Any, n: int | None) -> Any:
    for i, x in enumerate(it):
        if n is not None and i >= n:
            return
        yield x


if __name__ == "__main__":
    sys.exit(main())
