"""``vipose-replay``: publish a recording (vipose MCAP or ROS 2 bag) into Zenoh.

Exit codes: 0 done, 1 runtime failure (Zenoh, I/O), 2 usage error or a file
that cannot be replayed, 130 interrupted (Ctrl-C / SIGTERM; the session is
closed cleanly and the partial summary printed).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
from collections.abc import Iterable, Sequence
from typing import Any

from vipose.clients.camera_info import add_intrinsics_arguments, camera_info_from_args
from vipose.clients.tokens import (
    CONTROL_TOKEN_ENV,
    RIG_TOKEN_ENV,
    add_token_argument,
    token_from_args,
)
from vipose.protocol import ProtocolError
from vipose.protocol.cli_args import add_json_option, non_negative, positive, write_json
from vipose.protocol.session_options import add_zenoh_arguments, make_zenoh_config

from .recording import RecordingError
from .replay_summary import ReplaySummary
from .replayer import Replayer, key_filter
from .ros2_source import ROS2_KINDS
from .sources import open_source

__all__ = ["build_parser", "main"]

log = logging.getLogger("vipose.replay")

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

_EXAMPLES = """\
examples:
  # replay in real time to a service on this machine (peer on loopback)
  vipose-replay scene.mcap --connect tcp/127.0.0.1:7447

  # twice as fast, forever, initialising the tracker from ground truth
  vipose-replay scene.mcap --speed 2 --loop --init-from-gt --connect tcp/127.0.0.1:7447

  # 10 s starting 5 s in, IMU and images only, rig renamed, JSON summary on stdout
  vipose-replay scene.mcap --start 5 --duration 10 --keys 'vipose/*/imu' \\
      --keys 'vipose/*/camera/**' --rig-map rig0=drone1 --json - --quiet

  # a ROS 2 bag (EuRoC-style topics) as rig "euroc"
  vipose-replay bag.mcap --rig euroc --topic-map /cam0/image_raw=image \\
      --topic-map /imu0=imu --topic-map /cam0/camera_info=info

  # a bag directory (SQLite .db3 or MCAP storage) with the camera's Kalibr calibration
  vipose-replay rosbag2_2024_05_01/ --camera-info camchain.yaml --connect tcp/127.0.0.1:7447

ROS 2 bags: an MCAP file, a bag directory or one of its .db3 files. T_cam_imu
comes from --camera-info (a Kalibr camchain), else from the bag's /tf_static
(camera info frame <- IMU frame); Imu messages without an orientation
(orientation_covariance[0] == -1) get a gravity-aligned one.

timing: messages are published at their recorded spacing divided by --speed;
--loop shifts stamps by the replayed span plus one frame period per pass, so
they keep increasing. QoS: images CongestionControl.DROP (may drop when the
link is congested); IMU, camera info and ground truth BLOCK + reliable; IMU has
the highest priority.
"""



def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if math.isnan(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected >= 0 (0 or inf: as fast as possible), "
                                         f"got {text!r}")
    return value




def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vipose-replay``."""
    p = argparse.ArgumentParser(
        prog="vipose-replay",
        description="Publish a recording into Zenoh with its recorded timing: a vipose MCAP "
        "recording (byte for byte) or a ROS 2 MCAP bag (sensor_msgs Image, CompressedImage, "
        "Imu, CameraInfo converted to vipose messages).",
        epilog=_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", metavar="FILE.mcap", help="recording to replay, or a ROS 2 bag (an "
                   "MCAP file, a bag directory or one of its .db3 files)")
    g = p.add_argument_group("timing")
    g.add_argument("--speed", type=_speed, default=1.0, metavar="X",
                   help="speed factor (default 1 = real time; 0 or inf = as fast as possible)")
    g.add_argument("--loop", action="store_true",
                   help="start over at the end, shifting stamps forward (runs until Ctrl-C "
                   "or --duration)")
    g.add_argument("--start", type=non_negative(float), default=0.0, metavar="S",
                   help="start S seconds into the recording (default 0)")
    g.add_argument("--duration", type=positive(float), default=None, metavar="S",
                   help="stop after S seconds of recording time")
    g.add_argument("--max-messages", type=positive(int), default=None, metavar="N",
                   help="stop after publishing N messages")
    g.add_argument("--wait-subscribers", type=non_negative(float), default=2.0, metavar="S",
                   help="wait up to S seconds for a subscriber before publishing (default 2; "
                   "0: do not wait)")
    g = p.add_argument_group("selection")
    g.add_argument("--keys", action="append", default=None, metavar="GLOB",
                   help="replay only keys matching this Zenoh key expression, e.g. "
                   "'vipose/*/imu' (repeatable; matched before --rig-map)")
    g.add_argument("--rig-map", action="append", default=[], metavar="OLD=NEW",
                   help="publish rig OLD as NEW (repeatable)")
    g = p.add_argument_group("initialisation")
    g.add_argument("--init-from-gt", action="store_true",
                   help="before each rig's first frame, send an init query per object with "
                   "its ground-truth pose and mesh (needs a running vipose-service)")
    g.add_argument("--init-timeout", type=positive(float), default=5.0, metavar="S",
                   help="seconds to wait for each init reply (default 5)")
    g = p.add_argument_group("tokens (docs/security.md; never on the command line)")
    add_token_argument(g, "rig token, sent with every frame, IMU batch and camera info "
                       "(a service with security.pin_rigs drops them without it)",
                       RIG_TOKEN_ENV)
    add_token_argument(g, "control token, sent with --init-from-gt's init queries",
                       CONTROL_TOKEN_ENV, flag="--control-token-file")
    g = p.add_argument_group("ROS 2 bags")
    g.add_argument("--topic-map", action="append", default=[], metavar="TOPIC=KIND",
                   help=f"map a topic to a kind ({', '.join(ROS2_KINDS)}); kinds left out "
                   "are auto-mapped when exactly one topic has a matching type (repeatable)")
    g.add_argument("--rig", default="rig0", help="rig id to publish a ROS 2 bag as "
                   "(default rig0)")
    g.add_argument("--ros-images", choices=("jpeg", "raw"), default="jpeg",
                   help="raw sensor_msgs/Image frames are sent as JPEG (default) or raw")
    g.add_argument("--imu-batch", type=positive(int), default=4, metavar="N",
                   help="IMU samples per ImuBatch (default 4)")
    add_intrinsics_arguments(p)  # ROS 2 bags: replaces (or supplies) the bag's CameraInfo
    g = p.add_argument_group("output")
    add_json_option(g, "the summary")
    g.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bar, warnings and errors only")
    add_zenoh_arguments(p)
    return p


def _setup_logging(quiet: bool) -> None:
    logging.basicConfig(level=logging.WARNING if quiet else logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")


def _progress(total: int | None, quiet: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="msg", file=sys.stderr, dynamic_ncols=True,
                disable=quiet or not sys.stderr.isatty())


def _report(summary: ReplaySummary, args: argparse.Namespace) -> None:
    if args.json != "-":
        print(summary.format())
    write_json(summary.to_dict(), args.json)


def parse_assignments(items: Iterable[str], what: str) -> dict[str, str]:
    """``["A=B", ...]`` -> ``{"A": "B"}``; raises ValueError naming ``what``."""
    out: dict[str, str] = {}
    for item in items:
        left, sep, right = item.partition("=")
        if not sep or not left or not right:
            raise ValueError(f"{what}: expected NAME=VALUE, got {item!r}")
        out[left] = right
    return out


def _open(args: argparse.Namespace) -> Any:
    topic_map = parse_assignments(args.topic_map, "--topic-map")
    return open_source(args.file, prefix=args.prefix, rig=args.rig, topic_map=topic_map,
                       image_encoding=args.ros_images, imu_batch=args.imu_batch,
                       camera_info=camera_info_from_args(args, frame_id=f"{args.rig}_camera"))


def _replay(args: argparse.Namespace, source: Any) -> int:
    import zenoh

    try:
        session = zenoh.open(make_zenoh_config(args, zenoh.Config))
    except Exception as e:  # zenoh raises ZError for bad configs and endpoints
        log.error("cannot open the Zenoh session: %s", e)
        return EXIT_FAILURE
    bounded = args.loop or args.start or args.duration or args.max_messages or args.keys
    bar = _progress(None if bounded else source.message_count(), args.quiet)
    try:
        replayer = Replayer(
            session, source, speed=args.speed, loop=args.loop, start=args.start,
            duration=args.duration, max_messages=args.max_messages, keys=args.keys,
            rig_map=args.rig_map_dict, prefix=args.prefix,
            init_from_gt=args.init_from_gt, init_timeout=args.init_timeout,
            wait_subscribers=args.wait_subscribers, on_publish=lambda _k, _n: bar.update(1),
            token=args.token, control_token=args.control_token)
        previous = {sig: signal.signal(sig, lambda *_: replayer.stop())
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            summary = replayer.run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    finally:
        bar.close()
        session.close()
    _report(summary, args)
    if summary.interrupted:
        log.warning("interrupted")
        return EXIT_INTERRUPTED
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vipose-replay``; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.quiet)
    try:
        for k in args.keys or ():
            key_filter(k, "--keys")
        args.rig_map_dict = parse_assignments(args.rig_map, "--rig-map")
        args.token = token_from_args(args.token_file, RIG_TOKEN_ENV)
        args.control_token = token_from_args(args.control_token_file, CONTROL_TOKEN_ENV)
        source = _open(args)
    except (RecordingError, ValueError, OSError) as e:
        print(f"vipose-replay: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return _replay(args, source)
    except (ValueError, ProtocolError) as e:  # bad option values found late (key filter...)
        print(f"vipose-replay: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except Exception as e:
        log.exception("replay failed: %s", e)
        return EXIT_FAILURE
    finally:
        source.close()


if __name__ == "__main__":
    sys.exit(main())
