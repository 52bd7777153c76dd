"""``vipose-view RIG``: watch a rig's video with its tracked objects in the Foxglove app."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from vipose.protocol import ProtocolError
from vipose.protocol.cli_args import (
    JSON_STDOUT,
    add_json_option,
    int_in,
    positive,
    write_json,
)
from vipose.protocol.keys import validate_id
from vipose.protocol.session_options import add_zenoh_arguments

__all__ = ["EXIT_CODES", "build_parser", "main"]

PROG = "vipose-view"
EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
EXIT_CODES = {
    EXIT_OK: "ok (--duration reached)",
    EXIT_RUNTIME: "runtime failure (Zenoh session, WebSocket port in use, foxglove-sdk missing)",
    EXIT_USAGE: "bad arguments or mesh files",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}

DESCRIPTION = """\
Serve a rig's camera frames, calibration and object poses (with each object's
mesh) to the Foxglove app over a WebSocket, live from Zenoh.

In Foxglove: "Open connection" -> "Foxglove WebSocket" -> ws://HOST:PORT (the
default ws://localhost:8765 matches). Topics: /RIG/image, /RIG/calibration,
/RIG/OBJ/pose (PoseInFrame in the camera frame), /tf (camera -> RIG/OBJ) and
/RIG/scene (each object's mesh, or a cube). In an Image panel on /RIG/image,
with /RIG/calibration as its calibration, enable /RIG/scene to see the objects
over the video; or use a 3D panel with the camera frame as display frame.

Meshes: the protocol carries no mesh query, so give them here (--mesh OBJ=FILE;
glb, stl, obj, dae pass through, other formats are converted with trimesh), or
name a built-in object (--catalogue OBJ=NAME; an object id that is a built-in
name, e.g. cracker_box, gets it by itself). Built-in objects need the service
extra. Objects without a mesh are drawn as cubes of --cube-size metres.
"""

EPILOG = """\
examples:
  vipose-view drone1 --connect tcp/127.0.0.1:7447
  vipose-view drone1 --mesh mug=mug.glb --mesh-scale 0.001
  vipose-view rig0 --catalogue box=cracker_box --port 8766 --duration 60 --json
  vipose-view drone1 --host 0.0.0.0      # let other machines connect (serves the video!)

exit codes: 0 ok (--duration reached), 1 runtime failure (Zenoh session,
WebSocket port in use, foxglove-sdk missing: pip install 'vipose[view]'),
2 bad arguments or mesh files, 130 Ctrl-C (the summary is still printed)."""


def _id(what: str) -> Any:
    def conv(text: str) -> str:
        try:
            return validate_id(text, what)
        except ProtocolError as exc:
            raise argparse.ArgumentTypeError(exc.reason) from None

    conv.__name__ = what
    return conv


def _pair(what: str) -> Any:
    def conv(text: str) -> tuple[str, str]:
        obj, sep, value = text.partition("=")
        if not sep or not value:
            raise argparse.ArgumentTypeError(f"expected OBJ={what}, got {text!r}")
        try:
            return validate_id(obj, "object"), value
        except ProtocolError as exc:
            raise argparse.ArgumentTypeError(exc.reason) from None

    conv.__name__ = f"OBJ={what}"
    return conv




def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vipose-view``."""
    p = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rig", metavar="RIG", type=_id("rig"), help="rig id")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the WebSocket server binds to (default 127.0.0.1: this "
                   "machine only; 0.0.0.0 serves the video to the network)")
    p.add_argument("--port", type=int_in(0, 65535), default=8765,
                   help="WebSocket port (default 8765, the app's default; 0: any free port)")
    p.add_argument("--mesh", metavar="OBJ=FILE", type=_pair("FILE"), action="append",
                   default=[], help="mesh of an object (repeatable)")
    p.add_argument("--mesh-scale", metavar="S", type=positive(float), default=1.0,
                   help="mesh units -> metres for the --mesh files (0.001 for mm; default 1)")
    p.add_argument("--catalogue", metavar="OBJ=NAME", type=_pair("NAME"), action="append",
                   default=[], help="show object OBJ as the built-in object NAME (repeatable)")
    p.add_argument("--no-builtin", action="store_true",
                   help="do not give objects named like a built-in object its mesh")
    p.add_argument("--cube-size", metavar="M", type=positive(float), default=0.1,
                   help="side of the cube drawn for objects without a mesh, metres (default 0.1)")
    p.add_argument("--duration", metavar="S", type=positive(float), default=None,
                   help="stop after S seconds (default: until Ctrl-C)")
    add_json_option(p, "a summary at exit (counters per kind, objects)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``vipose-view``; returns the exit code (see ``--help``)."""
    args = build_parser().parse_args(argv)
    try:
        # foxglove-sdk is the view extra, imported only now so --help always works.
        from . import view as view_mod
    except ImportError as exc:
        print(f"{PROG}: needs foxglove-sdk ({exc}); pip install 'vipose[view]'", file=sys.stderr)
        return EXIT_RUNTIME
    meshes = {}
    for obj, path in args.mesh:
        try:
            meshes[obj] = view_mod.load_mesh_file(path, args.mesh_scale)
        except (OSError, ValueError) as exc:
            print(f"{PROG}: --mesh {obj}={path}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    catalogue = dict(args.catalogue)
    known = view_mod.builtin_mesh_names() if catalogue else ()
    for obj, name in catalogue.items():
        if known is None:
            print(f"{PROG}: --catalogue needs the built-in objects: pip install "
                  "'vipose[service]'", file=sys.stderr)
            return EXIT_USAGE
        if name not in known:
            print(f"{PROG}: --catalogue {obj}={name}: unknown built-in object; known: "
                  f"{', '.join(known)}", file=sys.stderr)
            return EXIT_USAGE
    try:
        return _serve(args, view_mod, meshes, catalogue)
    except KeyboardInterrupt:  # e.g. while a client-mode session waits for its router
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _serve(args: argparse.Namespace, view_mod: Any, meshes: dict[str, Any],
           catalogue: dict[str, str]) -> int:
    import zenoh  # here, so that --help and usage errors stay fast

    t0 = time.monotonic()
    try:
        view = view_mod.LiveView(args.rig, args, host=args.host, port=args.port, meshes=meshes,
                                 catalogue=catalogue, builtin=not args.no_builtin,
                                 cube_size=args.cube_size)
    except ProtocolError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except zenoh.ZError as exc:
        print(f"{PROG}: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except RuntimeError as exc:  # foxglove raises RuntimeError when it cannot bind
        print(f"{PROG}: cannot start the WebSocket server on {args.host}:{args.port}: {exc}",
              file=sys.stderr)
        return EXIT_RUNTIME
    code = EXIT_OK
    url = view.url  # read now: a stopped server reports port 0
    with view:
        print(f"{PROG}: serving rig {args.rig} on {url} (Foxglove: Open connection -> "
              "Foxglove WebSocket); Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            deadline = None if args.duration is None else t0 + args.duration
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.1 if deadline is None else
                           max(0.0, min(0.1, deadline - time.monotonic())))
        except KeyboardInterrupt:
            print(f"{PROG}: interrupted", file=sys.stderr)
            code = EXIT_INTERRUPTED
    summary = {"rig": args.rig, "url": url, "seconds": round(time.monotonic() - t0, 3),
               "interrupted": code == EXIT_INTERRUPTED, **view.snapshot()}
    write_json(summary, args.json, indent=None)
    if args.json != JSON_STDOUT:
        r, lg = summary["received"], summary["logged"]
        print(f"{PROG}: {summary['seconds']:.1f} s: received {r['image']} frames, "
              f"{r['info']} camera infos, {r['pose']} poses; logged {lg['image']} + "
              f"{lg['raw_image']} raw images, {lg['pose']} poses, {lg['scene']} scene updates; "
              f"{summary['bad_payloads']} bad payloads, {summary['dropped']} dropped; "
              f"objects: {', '.join(summary['objects']) or 'none'}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
