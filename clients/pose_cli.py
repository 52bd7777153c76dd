"""``vipose-pose``: list, get, watch, init, reset and remove objects of a vipose service."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

import numpy as np

from vipose.protocol import ObjectList, ObjectPose, ProtocolError, Reply, ServiceStats
from vipose.protocol.cli_args import JSON_STDOUT, add_json_option, append_json_line, positive
from vipose.protocol.keys import validate_id
from vipose.protocol.poses import quat_to_matrix
from vipose.protocol.session_options import add_zenoh_arguments

from .tokens import CONTROL_TOKEN_ENV, add_token_argument, token_from_args

__all__ = ["EXIT_CODES", "build_parser", "main", "pose_dict", "pose_line", "rpy_degrees",
           "stats_dict", "stats_text"]

PROG = "vipose-pose"
EXIT_OK, EXIT_SERVICE_ERROR, EXIT_USAGE, EXIT_NO_SERVICE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_CODES = {
    EXIT_OK: "ok",
    EXIT_SERVICE_ERROR: "the service answered with an error (or the session failed)",
    EXIT_USAGE: "bad arguments or input files",
    EXIT_NO_SERVICE: "no service answered within --timeout",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}

DESCRIPTION = """\
Talk to a running vipose tracking service (`vipose-service start`).

Poses are T_co (object -> camera) in the rig's camera optical frame (x right,
y down, z forward): position in metres, orientation as a quaternion
[qx, qy, qz, qw], also shown as roll / pitch / yaw in degrees (R = Rz(yaw)
Ry(pitch) Rx(roll)). Stamps are integer nanoseconds on the rig's sensor clock.
Positions and meshes are in metres: a mesh in millimetres (most CAD exports)
needs --mesh-scale 0.001. An untextured mesh (most CAD) of a one-colour object
tracks better with --colour R G B (sRGB, each in [0, 1]) than with the
procedural colours the service gives a mesh without any.
--json prints machine-readable output (watch: one JSON object per line).
"""

EPILOG = """\
examples:
  vipose-pose list drone1 --connect tcp/127.0.0.1:7447
  vipose-pose get drone1 mug --json
  vipose-pose get drone1 mug --at 1403636579763555584
  vipose-pose watch drone1 mug --count 10
  vipose-pose init drone1 mug --mesh mug.glb --pose 0 0 0.5 0 0 0 1
  vipose-pose init drone1 mug --mesh mug_mm.stl --mesh-scale 0.001 --pose 0 0 0.5 0 0 0 1
  vipose-pose init drone1 part --mesh part.stl --colour 0.8 0.1 0.1 --pose 0 0 0.5 0 0 0 1
  vipose-pose init drone1 box --catalogue cracker_box --pose 0.1 0 0.6 0 0 0 1 --model lite
  vipose-pose reset drone1 mug --pose 0 0.02 0.48 0 0 0 1
  vipose-pose remove drone1 mug
  vipose-pose stats --json

exit codes: 0 ok, 1 the service answered with an error, 2 bad arguments,
3 no service answered within --timeout (is `vipose-service start` running
with the same --prefix? do --connect / --listen reach it?), 130 Ctrl-C."""


def rpy_degrees(quat_xyzw: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of a quaternion, ZYX: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = quat_to_matrix(np.asarray(quat_xyzw, dtype=np.float64))
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def _vec(v: Any, fmt: str, decimals: int) -> str:
    # round first and add 0.0 so that -1e-17 prints as +0.0, not -0.0
    return "[" + ", ".join(format(round(float(x), decimals) + 0.0, fmt) for x in v) + "]"


def pose_line(pose: ObjectPose) -> str:
    """One human-readable line: stamp, status, confidence, position, quaternion, rpy."""
    r = rpy_degrees(pose.orientation)
    return (f"{pose.rig}/{pose.object}  stamp {pose.stamp_ns}  {pose.status}  "
            f"conf {pose.confidence:.2f}  pos {_vec(pose.position, '+.4f', 4)} m  "
            f"quat {_vec(pose.orientation, '+.4f', 4)}  rpy {_vec(r, '+.1f', 1)} deg")


def pose_dict(pose: ObjectPose) -> dict[str, Any]:
    """The pose as plain JSON data (with rpy in degrees and the 4x4 matrix)."""
    return {
        "rig": pose.rig,
        "object": pose.object,
        "stamp_ns": pose.stamp_ns,
        "frame_id": pose.frame_id,
        "status": pose.status,
        "confidence": pose.confidence,
        "position": [float(x) for x in pose.position],
        "orientation": [float(x) for x in pose.orientation],
        "rpy_deg": list(rpy_degrees(pose.orientation)),
        "matrix": pose.matrix().tolist(),
    }


def _list_dict(lst: ObjectList) -> dict[str, Any]:
    return {"rig": lst.rig,
            "objects": [{"object": o.object, "status": o.status, "stamp_ns": o.stamp_ns}
                        for o in lst.objects]}


def _reply_dict(reply: Reply) -> dict[str, Any]:
    return {"ok": reply.ok, "error": reply.error, "details": dict(reply.details)}


def _id(what: str) -> Any:
    def conv(text: str) -> str:
        try:
            return validate_id(text, what)
        except ProtocolError as exc:
            raise argparse.ArgumentTypeError(exc.reason) from None

    conv.__name__ = what
    return conv


def _unit(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(
            f"expected a number in [0, 1] (sRGB; 8-bit values / 255), got {text!r}")
    return value


def _stamp(text: str) -> int:
    if not text.isascii() or not text.isdigit() or int(text) >= 2**63:
        raise argparse.ArgumentTypeError(f"expected integer nanoseconds >= 0, got {text!r}")
    return int(text)




def build_parser() -> argparse.ArgumentParser:
    """The parser of ``vipose-pose`` (subcommands list, get, watch, init, reset, remove)."""
    p = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def command(name: str, help_: str, *, obj: str | None = "required",
                timeout: float | None = 2.0) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_, description=help_, epilog=EPILOG,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        sp.add_argument("rig", metavar="RIG", type=_id("rig"), help="rig id")
        if obj == "required":
            sp.add_argument("object", metavar="OBJECT", type=_id("object"), help="object id")
        elif obj == "optional":
            sp.add_argument("object", metavar="OBJECT", type=_id("object"), nargs="?",
                            default=None, help="object id (default: every object of the rig)")
        add_json_option(sp, "the answer (watch: one line per pose)")
        if timeout is None:
            sp.add_argument("--timeout", metavar="S", type=positive(float), default=None,
                            help="exit 3 if no pose arrives for S seconds (default: wait)")
        else:
            sp.add_argument("--timeout", metavar="S", type=positive(float), default=timeout,
                            help=f"seconds to wait for the service (default {timeout:g})")
        add_zenoh_arguments(sp)
        return sp

    command("list", "list the objects tracked on a rig, with their status", obj=None)
    g = command("get", "print the latest pose of an object (or the pose predicted at --at)")
    g.add_argument("--at", metavar="STAMP_NS", type=_stamp, default=None,
                   help="sensor time (integer ns) to predict the pose at")
    w = command("watch", "print poses as the service publishes them", obj="optional",
                timeout=None)
    w.add_argument("--count", metavar="N", type=positive(int), default=None,
                   help="stop after N poses (default: until Ctrl-C)")

    def pose_arg(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--pose", nargs=7, type=float, required=True,
                        metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                        help="T_co: position in metres and quaternion (normalised here)")
        sp.add_argument("--stamp", metavar="NS", type=_stamp, default=None,
                        help="frame time the pose holds at, ns (default 0: the next frame)")

    i = command("init", "start tracking an object from an initial pose", timeout=10.0)
    mesh = i.add_mutually_exclusive_group(required=True)
    mesh.add_argument("--mesh", metavar="FILE", help="mesh file (obj, ply, glb, gltf, stl)")
    mesh.add_argument("--catalogue", metavar="NAME", type=_id("catalogue"),
                      help="id of a mesh the service knows")
    i.add_argument("--mesh-scale", metavar="S", type=positive(float), default=1.0,
                   help="mesh units -> metres (0.001 for a mesh in mm; default 1)")
    i.add_argument("--model", metavar="M", type=_id("model"), default=None,
                   help="tracking network id (default: the service's)")
    i.add_argument("--colour", "--color", nargs=3, type=_unit, default=None,
                   metavar=("R", "G", "B"),
                   help="the object's uniform colour, sRGB each in [0, 1] (8-bit values / 255): "
                   "rendered instead of the mesh's texture or colours (default: the mesh's)")
    pose_arg(i)
    r = command("reset", "re-initialise a tracked object's pose")
    pose_arg(r)
    rm = command("remove", "stop tracking an object; the service forgets it")
    rm.add_argument("--reason", default="", help="why (in the service log and the event)")
    for sp in (i, r, rm):
        add_token_argument(sp, "control token (a service with security.control_tokens "
                           "answers forbidden without it)", CONTROL_TOKEN_ENV)
    st = sub.add_parser("stats", help=STATS_HELP, description=STATS_HELP, epilog=EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    st.add_argument("instance", metavar="INSTANCE", type=_id("instance"), nargs="?",
                    default=None, help="service instance id (default: every instance)")
    add_json_option(st, "the stats: a list of {instance, stamp_ns, counters, latencies}")
    st.add_argument("--timeout", metavar="S", type=positive(float), default=2.0,
                    help="seconds to wait for the service(s) (default 2)")
    add_zenoh_arguments(st)
    return p


STATS_HELP = ("print a running service's counters (frames in / dropped, IMU windows, "
              "inits, ...) and per-stage latencies")


def stats_dict(stats: ServiceStats) -> dict[str, Any]:
    """One service's stats as plain JSON data (latencies in seconds)."""
    return {"instance": stats.instance, "stamp_ns": stats.stamp_ns,
            "counters": dict(sorted(stats.counters.items())),
            "latencies": {k: dict(v) for k, v in sorted(stats.latencies.items())}}


def stats_text(stats: ServiceStats) -> str:
    """Human-readable stats: one counter a line, then a latency table in ms."""
    lines = [f"service {stats.instance}  (stats taken at {stats.stamp_ns} ns, wall clock)",
             "counters:"]
    width = max((len(k) for k in stats.counters), default=0)
    lines += [f"  {k:<{width}}  {v}" for k, v in sorted(stats.counters.items())]
    if stats.latencies:
        cols = sorted({c for v in stats.latencies.values() for c in v})
        sw = max(len(k) for k in stats.latencies)
        lines.append("latencies (ms):")
        lines.append("  " + " " * sw + "".join(f"  {c:>9}" for c in cols))
        for stage, vals in sorted(stats.latencies.items()):
            cells = "".join(f"  {vals[c] * 1e3:9.2f}" if c in vals else f"  {'-':>9}"
                            for c in cols)
            lines.append(f"  {stage:<{sw}}{cells}")
    return "\n".join(lines)


def _emit(args: argparse.Namespace, human: str, data: Any) -> None:
    if args.json != JSON_STDOUT:
        print(human, flush=True)
    append_json_line(data, args.json)


def main(argv: list[str] | None = None) -> int:
    """Run ``vipose-pose``; returns the exit code (see ``--help``)."""
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _fail(args: argparse.Namespace, code: int, kind: str, message: str) -> int:
    print(f"{PROG}: {message}", file=sys.stderr)
    append_json_line({"ok": False, "code": kind, "error": message}, args.json)
    return code


def _run(args: argparse.Namespace) -> int:
    # zenoh is imported here so that --help and usage errors stay fast.
    import zenoh

    from .pose_client import NoServiceError, PoseClient, ServiceError

    try:
        token = token_from_args(args.token_file, CONTROL_TOKEN_ENV) \
            if args.command in ("init", "reset", "remove") else None
        client = PoseClient(args, timeout=args.timeout or 2.0,
                            init_timeout=args.timeout or 10.0, control_token=token)
    except ProtocolError as exc:
        return _fail(args, EXIT_USAGE, "usage", str(exc))
    except zenoh.ZError as exc:
        return _fail(args, EXIT_SERVICE_ERROR, "session", f"cannot open the Zenoh session: {exc}")
    with client:
        try:
            return _command(args, client)
        except NoServiceError as exc:
            return _fail(args, EXIT_NO_SERVICE, "no_service", str(exc))
        except ServiceError as exc:
            return _fail(args, EXIT_SERVICE_ERROR, exc.code, str(exc))
        except (ValueError, ProtocolError) as exc:
            return _fail(args, EXIT_USAGE, "usage", str(exc))


def _command(args: argparse.Namespace, client: Any) -> int:
    if args.command == "stats":
        found = client.service_stats(args.instance, timeout=args.timeout)
        _emit(args, "\n\n".join(stats_text(x) for x in found), [stats_dict(x) for x in found])
        return EXIT_OK
    if args.command == "list":
        lst = client.list_objects(args.rig)
        lines = [f"rig {lst.rig}: {len(lst.objects)} object(s)"]
        lines += [f"  {o.object}  {o.status}  stamp {o.stamp_ns if o.stamp_ns is not None else '-'}"
                  for o in lst.objects]
        _emit(args, "\n".join(lines), _list_dict(lst))
        return EXIT_OK
    if args.command == "get":
        pose = client.get_pose(args.rig, args.object, args.at)
        _emit(args, pose_line(pose), pose_dict(pose))
        return EXIT_OK
    if args.command == "watch":
        return _watch(args, client)
    if args.command == "remove":
        reply = client.remove(args.rig, args.object, reason=args.reason)
        _emit(args, f"remove {args.rig}/{args.object}: ok", _reply_dict(reply))
        return EXIT_OK
    pose = np.asarray(args.pose, dtype=np.float64)
    if args.command == "init":
        reply = client.init(args.rig, args.object, args.mesh, catalogue=args.catalogue,
                            pose=pose, stamp_ns=args.stamp, model=args.model,
                            mesh_scale=args.mesh_scale, colour=args.colour)
        if reply.details.get("warning") and args.json != JSON_STDOUT:
            print(f"{PROG}: warning: {reply.details['warning']}", file=sys.stderr)
    else:
        reply = client.reset(args.rig, args.object, pose, stamp_ns=args.stamp)
    details = "".join(f" {k}={v}" for k, v in reply.details.items())
    _emit(args, f"{args.command} {args.rig}/{args.object}: ok{details}", _reply_dict(reply))
    return EXIT_OK


def _watch(args: argparse.Namespace, client: Any) -> int:
    watch = client.watch(args.rig, args.object)
    target = f"{args.rig}/{args.object or '*'}"
    if args.json != JSON_STDOUT:
        print(f"{PROG}: watching {watch.key} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    n = 0
    with watch:
        while args.count is None or n < args.count:
            pose = watch.get(timeout=args.timeout)
            if pose is None:
                return _fail(args, EXIT_NO_SERVICE, "no_service",
                             f"no pose of {target} for {args.timeout:g} s: is the service "
                             "running and tracking it? (`vipose-service start`, --connect)")
            _emit(args, pose_line(pose), pose_dict(pose))
            n += 1
        if watch.dropped and args.json != JSON_STDOUT:
            print(f"{PROG}: {watch.dropped} pose(s) dropped (output too slow)", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
