"""``vipose-service``: run the tracking service, or print its default configuration.

Exit codes: 0 stopped normally (SIGINT / SIGTERM included: that is how a service
is stopped), 1 runtime failure (state directory in use, Zenoh refused to open),
2 bad arguments or configuration.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence

from vipose.protocol.session_options import add_zenoh_arguments

from .config import DEFAULT_CONFIG_TOML, ConfigError, ServiceConfig, load_config
from .logs import setup_logging

__all__ = ["build_parser", "main"]

log = logging.getLogger("vipose.service")

_EPILOG = """\
examples:
  vipose-service start                                  # embedded peer, default config
  vipose-service start --listen tcp/0.0.0.0:7447        # rigs and clients connect here
  vipose-service start --connect tcp/10.0.0.2:7447      # join a router (retried while down)
  vipose-service start --config /etc/vipose/service.toml --rig drone1 --rig drone2
  vipose-service config > service.toml                  # the documented default config
  vipose-service config --check service.toml            # validate a config file
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (``start`` and ``config`` subcommands)."""
    parser = argparse.ArgumentParser(
        prog="vipose-service", description="Real-time visual-inertial 6D object pose tracking "
        "(VIPose) over Zenoh.", epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    start = sub.add_parser("start", help="run the service until SIGINT / SIGTERM",
                           epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    start.add_argument("--config", metavar="FILE", help="TOML config (see `vipose-service config`)")
    add_zenoh_arguments(start)
    # None = not given: the config file's prefix holds (the group's default is "vipose").
    start.set_defaults(prefix=None)
    own = start.add_argument_group("overrides of the config file")
    own.add_argument("--instance", help="instance id (liveliness token, stats key)")
    own.add_argument("--state-dir", metavar="DIR", help="state directory")
    own.add_argument("--no-persist", action="store_true", help="keep no state")
    own.add_argument("--rig", action="append", default=[], metavar="RIG",
                     help="own this rig (repeatable); default: the config's rigs (all)")
    own.add_argument("--object", action="append", default=[], metavar="OBJ",
                     help="own this object only (repeatable)")
    own.add_argument("--model", metavar="PT", help="default network checkpoint")
    own.add_argument("--catalogue-dir", metavar="DIR", help="mesh catalogue directory")
    own.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    own.add_argument("--log-format", choices=("text", "json"))
    conf = sub.add_parser("config", help="print the default config (TOML, commented)")
    conf.add_argument("--check", metavar="FILE", help="validate FILE instead and print "
                      "the values in force")
    return parser


def _config_from_args(args: argparse.Namespace) -> ServiceConfig:
    cfg = load_config(args.config)
    top: dict[str, object] = {}
    if args.prefix is not None:
        top["prefix"] = args.prefix
    for name in ("instance", "state_dir", "catalogue_dir", "log_level", "log_format"):
        value = getattr(args, name)
        if value is not None:
            top[name] = value
    if args.no_persist:
        top["persist"] = False
    if args.rig:
        top["rigs"] = tuple(args.rig)
    if args.object:
        top["objects"] = tuple(args.object)
    if args.model:
        top["models"] = dataclasses.replace(cfg.models, default=args.model)
    try:
        return cfg.replace(**top) if top else cfg
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e)) from None


def _cmd_config(args: argparse.Namespace) -> int:
    if not args.check:
        sys.stdout.write(DEFAULT_CONFIG_TOML)
        return 0
    try:
        cfg = load_config(args.check)
    except ConfigError as e:
        print(f"vipose-service: {e}", file=sys.stderr)
        return 2
    print(f"{args.check}: ok")
    for f in dataclasses.fields(cfg):
        print(f"{f.name} = {getattr(cfg, f.name)!r}")
    return 0


def _cmd_start(args: argparse.Namespace) -> int:
    try:
        cfg = _config_from_args(args)
    except ConfigError as e:
        print(f"vipose-service: bad configuration: {e}", file=sys.stderr)
        return 2
    setup_logging(cfg.log_level, cfg.log_format)
    # Imported here: torch and the renderer take seconds to load; `config` needs neither.
    from .service import Service, ServiceError

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("%s received: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    service = Service(cfg, connect=args.connect, listen=args.listen,
                      zenoh_config_file=args.zenoh_config, mode=args.mode)
    failure: list[BaseException] = []

    def run_start() -> None:
        try:
            service.start()
        except BaseException as e:  # reported by the main thread
            failure.append(e)

    # Started on a thread so that a signal is handled even while zenoh.open waits
    # for a router (client mode keeps trying instead of failing).
    starter = threading.Thread(target=run_start, name="vipose-start", daemon=True)
    starter.start()
    while starter.is_alive() and not stop.wait(0.1):
        pass
    if starter.is_alive():
        starter.join(0.5)
        if starter.is_alive():
            log.warning("stopped while still starting (waiting for a Zenoh router?); exiting")
            logging.shutdown()
            os._exit(0)  # the starter is blocked in zenoh.open: nothing to clean up yet
    if failure:
        e = failure[0]
        if isinstance(e, (ServiceError, ConfigError)):
            log.error("cannot start: %s", e)
            return 2 if isinstance(e, ConfigError) else 1
        log.error("cannot start", exc_info=e)
        return 1
    while not stop.wait(0.5):
        pass
    t = time.monotonic()
    service.stop(timeout=1.5)
    log.info("stopped in %.2f s", time.monotonic() - t)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vipose-service``; returns the exit code."""
    args = build_parser().parse_args(argv)
    if args.command == "config":
        return _cmd_config(args)
    return _cmd_start(args)


if __name__ == "__main__":
    sys.exit(main())
