"""``vipose-record``: record vipose keys from Zenoh into an MCAP file.

Ctrl-C (SIGINT) or SIGTERM is the normal way to end an open-ended recording:
the file is finished (valid MCAP with a summary) and the exit code is 0.
Exit codes: 0 done, 1 runtime failure (Zenoh, I/O), 2 usage error.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence

from vipose.protocol.cli_args import add_json_option, positive, write_json
from vipose.protocol.session_options import add_zenoh_arguments, make_zenoh_config

from .recorder import Recorder, RecordSummary

__all__ = ["build_parser", "main"]

log = logging.getLogger("vipose.record")

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2

_EXAMPLES = """\
examples:
  # everything under vipose/ until Ctrl-C, listening for a replay or a rig to connect
  vipose-record out.mcap --listen tcp/127.0.0.1:7448

  # 30 s of one rig's sensors, with Foxglove views, JSON summary on stdout
  vipose-record out.mcap --keys 'vipose/drone1/**' --duration 30 --foxglove \\
      --connect tcp/127.0.0.1:7447 --json -

The raw received bytes are written unchanged (log time = the message's stamp),
so the file replays byte for byte with vipose-replay. Undecodable payloads are
counted and skipped; a full queue is counted as drops, never silent.
"""



def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vipose-record``."""
    p = argparse.ArgumentParser(
        prog="vipose-record",
        description="Record vipose messages from Zenoh into a vipose MCAP recording "
        "(one channel per key, bytes as received), optionally with Foxglove views.",
        epilog=_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("output", metavar="OUT.mcap", help="file to write (overwritten)")
    p.add_argument("--keys", action="append", default=None, metavar="KEYEXPR",
                   help="key expression to record (repeatable; default '<prefix>/**')")
    p.add_argument("--duration", type=positive(float), default=None, metavar="S",
                   help="stop after S seconds")
    p.add_argument("--max-messages", type=positive(int), default=None, metavar="N",
                   help="stop after writing N messages")
    p.add_argument("--queue-size", type=positive(int), default=100_000, metavar="N",
                   help="messages buffered between Zenoh and the writer (default 100000)")
    p.add_argument("--foxglove", action="store_true",
                   help="also write Foxglove views (/<rig>/image, /<rig>/calibration, "
                   "/<rig>/<obj>/pose, /tf, /<rig>/<obj>/gt: the topics of vipose-view)")
    add_json_option(p, "the summary")
    p.add_argument("--quiet", "-q", action="store_true", help="warnings and errors only")
    add_zenoh_arguments(p)
    return p


def _report(summary: RecordSummary, target: str | None) -> None:
    if target != "-":
        print(summary.format())
    write_json(summary.to_dict(), target)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vipose-record``; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    import zenoh

    try:
        session = zenoh.open(make_zenoh_config(args, zenoh.Config))
    except Exception as e:  # zenoh raises ZError for bad configs and endpoints
        log.error("cannot open the Zenoh session: %s", e)
        return EXIT_FAILURE
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        recorder = Recorder(session, args.output, keys=args.keys, prefix=args.prefix,
                            duration=args.duration, max_messages=args.max_messages,
                            queue_size=args.queue_size, foxglove=args.foxglove)
        summary = recorder.run(stop)
    except (ValueError, zenoh.ZError) as e:  # bad key expression, output path...
        print(f"vipose-record: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:
        log.error("cannot write %s: %s", args.output, e)
        return EXIT_FAILURE
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        session.close()
    _report(summary, args.json)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
