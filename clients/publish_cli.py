"""``vipose-publish``: stream a rig's camera (and IMU) into Zenoh for the tracking service."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from typing import Any

from vipose.protocol import ProtocolError
from vipose.protocol.cli_args import (
    JSON_STDOUT,
    add_json_option,
    int_in,
    non_negative,
    positive,
    write_json,
)
from vipose.protocol.session_options import add_zenoh_arguments

from .camera_info import (
    CalibrationError,
    add_intrinsics_arguments,
    camera_info_from_args,
    imu_stamps_on_camera_clock,
    load_camera_info,
    load_timeshift,
)
from .image_codec import MissingDependency
from .sources import (
    CameraSource,
    FrameSource,
    ImageFolderSource,
    ImuSamples,
    SourceError,
    SourceUnavailable,
    VideoFileSource,
    imu_orientation,
    open_euroc,
    read_imu_csv,
    read_stamps_file,
)
from .tokens import RIG_TOKEN_ENV, add_token_argument, token_from_args

__all__ = ["build_parser", "main"]

PROG = "vipose-publish"
EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

log = logging.getLogger(PROG)

DESCRIPTION = """\
Publish one rig's camera frames, IMU samples and camera intrinsics on
<prefix>/<RIG>/camera/image, <prefix>/<RIG>/imu and <prefix>/<RIG>/camera/info
(also a queryable; re-published every --info-period seconds for late joiners).

Sources (exactly one):
  --camera INDEX  live camera (OpenCV); stamps = time.time_ns() at grab
                  (--clock device: the driver's CAP_PROP_POS_MSEC)
  --video FILE    video file; stamps = --start-ns + frame index / fps
  --images DIR    image folder in name order; stamps = --start-ns + index / --fps
                  (default 30), or --stamps FILE, or the file names with
                  --stamps-from-names (integer ns, EuRoC style)
  --euroc DIR     EuRoC / ASL sequence (mav0/cam0/data.csv + data/*.png,
                  mav0/imu0/data.csv, mav0/cam0/sensor.yaml for intrinsics)
  --ros2          live ROS 2 topics bridged into Zenoh (zenoh-bridge-ros2dds:
                  topic /a/b on key a/b), CDR: sensor_msgs Image (--image-topic)
                  or CompressedImage (--compressed-topic), Imu (--imu-topic),
                  CameraInfo (--info-topic); stamps = the headers'; T_cam_imu
                  from --camera-info (a Kalibr camchain), else none. Needs
                  rosbags (pip install 'vipose[ros2]'). Runs until Ctrl-C,
                  --max-frames or --duration.

Files are published at the pace of their stamps (--speed), each frame after the
IMU samples up to its stamp. IMU without an attitude (EuRoC) gets a
gravity-aligned one: gyro integration started from gravity in the first
accelerometer samples, with a slow accelerometer tilt correction (--attitude).
Images travel as JPEG by default (--encoding), QoS DROP; IMU and camera info
are reliable (BLOCK), IMU at high priority.
"""

EPILOG = """\
examples:
  vipose-publish drone1 --euroc ~/data/MH_01_easy --connect tcp/127.0.0.1:7447
  vipose-publish cam0 --camera 0 --camera-info ost.yaml --jpeg-quality 85
  vipose-publish rig0 --images frames/ --fps 25 --imu-csv imu.csv --camera-info camchain.yaml
  vipose-publish rig0 --images frames/ --fps 10 --K 615.2 615.0 320.1 240.3 --size 640 480
      --D -0.28 0.07 0.0002 0.00002 0
  vipose-publish rig0 --video clip.mp4 --camera-info cam.yaml --speed 0 --max-frames 100 --json
  vipose-publish drone1 --ros2 --image-topic /camera/image_raw --imu-topic /imu/data
      --info-topic /camera/camera_info --connect tcp/127.0.0.1:7447

camera info files: ROS camera_info YAML (image_width, camera_matrix, ...),
Kalibr camchain YAML (cam0: intrinsics, resolution, distortion_coeffs,
T_cam_imu, timeshift_cam_imu: applied to the IMU stamps) or EuRoC
sensor.yaml; or the numbers: --K fx fy cx cy --size W H [--D k1 k2 p1 p2 k3].
IMU CSV: EuRoC columns: timestamp [ns], gyro x y z [rad/s], accel x y z
[m/s^2], optionally qx qy qz qw (the device's attitude, IMU -> world, z up).

exit codes: 0 done, 1 runtime failure (camera, Zenoh, missing OpenCV),
2 bad arguments or input files, 130 interrupted (Ctrl-C)."""





def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vipose-publish``."""
    p = argparse.ArgumentParser(
        prog=PROG, description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("rig", metavar="RIG", help="rig id ([A-Za-z0-9_-]{1,64})")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--camera", metavar="INDEX", type=int, help="live camera device index")
    src.add_argument("--video", metavar="FILE", help="video file")
    src.add_argument("--images", metavar="DIR", help="folder of images")
    src.add_argument("--euroc", metavar="DIR", help="EuRoC / ASL sequence folder")
    src.add_argument("--ros2", action="store_true", help="relay bridged ROS 2 sensor topics")
    ros = p.add_argument_group("--ros2 topics")
    for kind, what in (("image", "sensor_msgs/Image"), ("compressed", "sensor_msgs/"
                       "CompressedImage"), ("imu", "sensor_msgs/Imu"),
                       ("info", "sensor_msgs/CameraInfo")):
        ros.add_argument(f"--{kind}-topic", metavar="TOPIC", help=f"{what} topic")
    ros.add_argument("--duration", metavar="S", type=positive(float), default=None,
                     help="--ros2: stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--imu-csv", metavar="FILE",
                   help="IMU samples (EuRoC CSV layout) on the frames' clock; "
                   "default for --euroc: mav0/imu0/data.csv")
    add_intrinsics_arguments(p)
    p.add_argument("--encoding", choices=("jpeg", "png", "raw"), default="jpeg",
                   help="image encoding on the wire (default jpeg)")
    p.add_argument("--jpeg-quality", metavar="Q", type=int_in(1, 100), default=90,
                   help="JPEG quality 1..100 (default 90)")
    p.add_argument("--fps", metavar="F", type=positive(float), default=None,
                   help="frame rate: of --images (default 30), a --video without one, "
                   "or to ask a --camera for")
    p.add_argument("--stamps-from-names", action="store_true",
                   help="--images: the file names are integer ns stamps (EuRoC style)")
    p.add_argument("--stamps", metavar="FILE", default=None,
                   help="--images: one stamp per image in name order (integer ns, or "
                   "seconds with a decimal point; first field of each line)")
    p.add_argument("--start-ns", metavar="NS", type=int, default=0,
                   help="stamp of the first frame when stamps come from --fps (default 0)")
    p.add_argument("--speed", metavar="X", type=non_negative(float), default=1.0,
                   help="playback speed of files: 1 real time (default), 0 as fast as possible")
    p.add_argument("--loop", action="store_true",
                   help="restart files at the end (stamps keep increasing)")
    p.add_argument("--max-frames", metavar="N", type=positive(int), default=None,
                   help="stop after N frames")
    p.add_argument("--attitude", choices=("integrate", "identity"), default="integrate",
                   help="IMU orientation when the CSV has none (default integrate)")
    p.add_argument("--clock", choices=("wall", "device"), default="wall",
                   help="--camera stamps: wall (time.time_ns at grab, default) or device")
    p.add_argument("--imu-batch", metavar="S", type=positive(float), default=0.01,
                   help="IMU batch duration in seconds (default 0.01)")
    p.add_argument("--info-period", metavar="S", type=non_negative(float), default=1.0,
                   help="seconds between camera info re-publications (0: only once)")
    p.add_argument("--wait-subscribers", metavar="S", type=non_negative(float), default=0.0,
                   help="wait up to S seconds for an image subscriber before starting")
    add_json_option(p, "a summary")
    add_token_argument(p, "rig token (a service with security.pin_rigs drops the rig's "
                       "samples without it)", RIG_TOKEN_ENV)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    add_zenoh_arguments(p)
    return p


def _source(args: argparse.Namespace) -> tuple[FrameSource, ImuSamples | None, Any]:
    imu = None
    info = None
    if args.camera is not None:
        src: FrameSource = CameraSource(args.camera, fps=args.fps, clock=args.clock)
        if args.imu_csv:
            raise SourceError("--imu-csv cannot go with a live --camera (the file's clock is "
                              "not the camera's); publish live IMU with "
                              "SensorPublisher.publish_imu")
    elif args.video is not None:
        src = VideoFileSource(args.video, fps=args.fps, start_ns=args.start_ns)
    elif args.images is not None:
        src = ImageFolderSource(args.images, fps=args.fps, start_ns=args.start_ns,
                                stamps_from_names=args.stamps_from_names,
                                stamps_ns=read_stamps_file(args.stamps) if args.stamps else None)
    else:
        ds = open_euroc(args.euroc)
        src, imu, info = ds.frames, ds.imu, ds.camera_info
    if args.images is None and (args.stamps_from_names or args.stamps):
        raise SourceError("--stamps-from-names / --stamps go with --images")
    if args.imu_csv:
        imu = read_imu_csv(args.imu_csv)
    info = camera_info_from_args(args) or info
    if imu is not None and args.camera_info:
        shift = load_timeshift(args.camera_info, camera=args.camera_name)
        if shift:
            log.info("IMU stamps moved onto the camera clock by Kalibr's timeshift_cam_imu "
                     "= %+.6f s", shift)
            imu = replace(imu, stamp_ns=imu_stamps_on_camera_clock(imu.stamp_ns, shift))
    return src, imu, info


def _progress(summary: Any) -> None:
    rate = summary.frames / summary.wall_s if summary.wall_s > 0 else 0.0
    late = f", late p50 {summary.late_ms['p50']:.1f} ms" if summary.late_ms else ""
    print(f"{PROG}: {summary.frames} frames ({rate:.1f}/s), {summary.imu_samples} IMU samples"
          f"{late}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    """Run ``vipose-publish``; returns the exit code (see ``--help``)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format=f"{PROG}: %(message)s")
    try:
        return _run(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _ros2_topics(args: argparse.Namespace) -> dict[str, str]:
    topics = {k: getattr(args, f"{k}_topic") for k in ("image", "compressed", "imu", "info")}
    topics = {k: t for k, t in topics.items() if t}
    if "image" in topics and "compressed" in topics:
        raise SourceError("--image-topic and --compressed-topic: give one image topic")
    if not topics:
        raise SourceError("--ros2 needs topics: --image-topic or --compressed-topic, "
                          "--imu-topic, --info-topic")
    return topics


def _open_publisher(args: argparse.Namespace) -> Any:
    """The rig's SensorPublisher, or the exit code saying why it could not open."""
    import zenoh

    from .sensor_publisher import SensorPublisher

    try:
        token = token_from_args(args.token_file, RIG_TOKEN_ENV)
        return SensorPublisher(args, args.rig, jpeg_quality=args.jpeg_quality,
                               info_period=args.info_period, token=token)
    except ProtocolError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except zenoh.ZError as exc:
        print(f"{PROG}: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return EXIT_FAILURE


def _run_ros2(args: argparse.Namespace) -> int:
    import time

    from .ros2_bridge import Ros2SensorRelay

    try:
        topics = _ros2_topics(args)
        if args.K is not None:
            raise SourceError("--ros2 takes the intrinsics from --info-topic; --K / --size "
                              "are for file and camera sources (--camera-info gives T_cam_imu)")
        extr = None
        if args.camera_info:
            extr = load_camera_info(args.camera_info, camera=args.camera_name).T_cam_imu
    except (SourceError, CalibrationError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    pub = _open_publisher(args)
    if isinstance(pub, int):
        return pub
    code = EXIT_OK
    with pub:
        try:
            relay = Ros2SensorRelay(pub, topics, encoding="jpeg" if args.encoding == "jpeg"
                                    else "raw", T_cam_imu=extr,
                                    max_frames=args.max_frames)
        except (ValueError, MissingDependency) as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return EXIT_USAGE if isinstance(exc, ValueError) else EXIT_FAILURE
        if not args.quiet:
            print(f"{PROG}: ROS 2 {', '.join(topics.values())} -> {pub.image_key}",
                  file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            while not relay.done.wait(0.05) and not (
                    args.duration and time.monotonic() - t0 >= args.duration):
                pass
        except KeyboardInterrupt:
            code = EXIT_INTERRUPTED
        relay.close()
        summary = {"rig": args.rig, "topics": topics, "frames": relay.frames,
                   "errors": relay.errors, "publisher": pub.stats.as_dict(),
                   "wall_s": time.monotonic() - t0}
    write_json(summary, args.json)
    if code == EXIT_INTERRUPTED:
        print(f"{PROG}: interrupted", file=sys.stderr)
    return code


def _run(args: argparse.Namespace) -> int:
    if args.ros2:
        return _run_ros2(args)
    # zenoh is imported here, after argument parsing, so --help stays fast.
    import zenoh

    from .streamer import stream

    try:
        src, imu, info = _source(args)
        orientation = imu_orientation(imu, args.attitude) if imu is not None else None
    except (SourceError, CalibrationError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if info is None:
        log.warning("no camera info (--camera-info): the service cannot track without "
                    "intrinsics from this rig")
    pub = _open_publisher(args)
    if isinstance(pub, int):
        return pub
    with pub:
        try:
            if info is not None:
                pub.publish_camera_info(info)
            if args.wait_subscribers > 0 and not pub.wait_for_subscribers(args.wait_subscribers):
                log.warning("no subscriber to %s after %.1f s; publishing anyway",
                            pub.image_key, args.wait_subscribers)
            if not args.quiet:
                print(f"{PROG}: {src.describe()} -> {pub.image_key}"
                      f"{' + IMU' if imu is not None else ''}", file=sys.stderr, flush=True)
            summary = stream(
                pub, src, imu, orientation, speed=args.speed, loop=args.loop,
                max_frames=args.max_frames, encoding=args.encoding,
                imu_batch_s=args.imu_batch, progress=None if args.quiet else _progress,
            )
        except (SourceError, ProtocolError, ValueError) as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        except (SourceUnavailable, MissingDependency, zenoh.ZError, OSError) as exc:
            print(f"{PROG}: failed: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        stats = pub.stats.as_dict()
        keys = {"image": pub.image_key, "imu": pub.imu_key, "info": pub.info_key}
    if args.json:
        write_json({"rig": args.rig, "keys": keys, **summary.as_dict(), "publisher": stats,
                    "camera_info": info is not None}, args.json)
    if args.json != JSON_STDOUT and not args.quiet:
        _progress(summary)
    if summary.stop_reason == "interrupted":
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
