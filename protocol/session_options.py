"""The Zenoh options every vipose command takes, with one meaning everywhere.

    --connect EP        endpoint to connect to, repeatable (``tcp/127.0.0.1:7447``)
    --listen EP         endpoint to listen on, repeatable
    --zenoh-config FILE a zenoh config file (JSON5), the base the options apply to
    --prefix P          key prefix (default ``vipose``)
    --mode M            peer (default), client or router

Rules:

- The config file, if any, is the base; the options override it key by key.
- ``--connect`` / ``--listen`` *replace* ``connect/endpoints`` /
  ``listen/endpoints`` and switch multicast scouting off, so the given
  endpoints are the only way in: deterministic, and it works on loopback and in
  containers where multicast does not.
- ``--mode`` sets ``mode``; without it the file's mode holds, else peer.
- In client mode the session keeps trying to reach a router instead of failing
  (``connect/timeout_ms: -1``, ``connect/exit_on_failure: false``): with zenoh
  1.10 ``zenoh.open`` then blocks until a router answers, rather than raising at
  once (zenoh's client default). A peer opens at once either way and
  connects in the background when its endpoints come up. When the mode comes
  from the config file, the file's connect settings are left alone.

This module never imports zenoh. A command builds its config with::

    import zenoh
    from vipose.protocol.session_options import make_zenoh_config
    session = zenoh.open(make_zenoh_config(args, zenoh.Config))

which is equivalent to, for callers that want the steps::

    path, overrides = zenoh_config_plan(args)
    conf = zenoh.Config.from_file(path) if path else zenoh.Config()
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))

Zenoh parses the file itself (JSON5, JSON or YAML by extension), so no JSON5
parser is needed here. :func:`zenoh_config_json` gives the whole config as one
JSON text for ``zenoh.Config.from_json5`` when there is no file or the file is
plain JSON.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from .errors import ProtocolError
from .keys import DEFAULT_PREFIX, validate_prefix

__all__ = [
    "MODES",
    "ZenohOptions",
    "add_zenoh_arguments",
    "make_zenoh_config",
    "zenoh_config_json",
    "zenoh_config_overrides",
    "zenoh_config_plan",
    "zenoh_options",
]

MODES = ("peer", "client", "router")
DEFAULT_MODE = "peer"


def _check_endpoint(value: object, what: str) -> str:
    # Minimal shape check (<protocol>/<address>); zenoh validates the rest on open.
    if not isinstance(value, str):
        raise ProtocolError(f"expected an endpoint string, got {type(value).__name__}", what)
    proto, sep, address = value.partition("/")
    # Protocols are short names: tcp, udp, tls, quic, ws, unixsock-stream, ...
    proto_ok = proto.replace("-", "").isalnum() and proto.isascii()
    if not sep or not proto_ok or not address or any(c.isspace() for c in value):
        raise ProtocolError(
            f"expected an endpoint like tcp/127.0.0.1:7447, got {value!r}", what
        )
    return value


@dataclass(frozen=True)
class ZenohOptions:
    """The common options, parsed.

    Attributes:
        connect: endpoints to connect to (``tcp/host:port``).
        listen: endpoints to listen on.
        config_file: path of a zenoh config file (JSON5), or None.
        prefix: key prefix of every vipose key.
        mode: peer, client or router; None means the config file's, else peer.
    """

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    prefix: str = DEFAULT_PREFIX
    mode: str | None = None

    def __post_init__(self) -> None:
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, (list, tuple)):
                raise ProtocolError(
                    f"expected a list of endpoints, got {type(value).__name__}", name
                )
            object.__setattr__(self, name, tuple(_check_endpoint(v, name) for v in value))
        validate_prefix(self.prefix)
        if self.mode is not None and self.mode not in MODES:
            raise ProtocolError(f"expected one of {list(MODES)}, got {self.mode!r}", "mode")
        if self.config_file is not None and not isinstance(self.config_file, str):
            object.__setattr__(self, "config_file", str(self.config_file))

    @property
    def effective_mode(self) -> str | None:
        """The mode the session will run in, if known here (None: decided by the file)."""
        if self.mode is not None:
            return self.mode
        return None if self.config_file else DEFAULT_MODE


def _argtype(check: Any, name: str) -> Any:
    """argparse ``type=`` wrapper: argparse prints ArgumentTypeError's text verbatim."""

    def convert(value: str) -> str:
        try:
            return check(value)
        except ProtocolError as exc:
            raise argparse.ArgumentTypeError(exc.reason) from None

    convert.__name__ = name  # argparse names the option's type in some messages
    return convert


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """Add ``--connect``, ``--listen``, ``--zenoh-config``, ``--prefix``, ``--mode``.

    Returns the argument group (titled "zenoh"). Read the result with
    :func:`zenoh_options` or pass the namespace straight to
    :func:`make_zenoh_config`.
    """
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        type=_argtype(lambda v: _check_endpoint(v, "connect"), "endpoint"),
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable); "
        "turns multicast scouting off",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="EP",
        type=_argtype(lambda v: _check_endpoint(v, "listen"), "endpoint"),
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable); "
        "turns multicast scouting off",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="zenoh config file (JSON5); the other options override it",
    )
    group.add_argument(
        "--prefix",
        default=DEFAULT_PREFIX,
        type=_argtype(validate_prefix, "prefix"),
        help=f"key prefix (default {DEFAULT_PREFIX})",
    )
    group.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="zenoh mode (default: the config file's, else peer); "
        "a client waits for a router instead of exiting",
    )
    return group


ArgsOrValues = argparse.Namespace | Mapping[str, Any] | ZenohOptions


def zenoh_options(args_or_values: ArgsOrValues) -> ZenohOptions:
    """:class:`ZenohOptions` from a parsed namespace, a mapping with the same names
    (``connect``, ``listen``, ``zenoh_config``, ``prefix``, ``mode``; all optional)
    or a :class:`ZenohOptions`. Raises :class:`ProtocolError` for bad values.
    """
    if isinstance(args_or_values, ZenohOptions):
        return args_or_values
    if isinstance(args_or_values, argparse.Namespace):
        values: Mapping[str, Any] = vars(args_or_values)
    elif isinstance(args_or_values, Mapping):
        values = args_or_values
    else:
        raise ProtocolError(
            f"expected an argparse.Namespace or a mapping, got {type(args_or_values).__name__}",
            "args",
        )
    return ZenohOptions(
        connect=tuple(values.get("connect") or ()),
        listen=tuple(values.get("listen") or ()),
        config_file=values.get("zenoh_config"),
        prefix=values.get("prefix") or DEFAULT_PREFIX,
        mode=values.get("mode"),
    )


def zenoh_config_overrides(opts: ZenohOptions) -> dict[str, Any]:
    """Zenoh config path -> JSON value that the options impose, in insertion order."""
    out: dict[str, Any] = {}
    if opts.mode is not None or opts.config_file is None:
        out["mode"] = opts.mode or DEFAULT_MODE
    if opts.connect:
        out["connect/endpoints"] = list(opts.connect)
    if opts.listen:
        out["listen/endpoints"] = list(opts.listen)
    if opts.connect or opts.listen:
        out["scouting/multicast/enabled"] = False
    if opts.mode == "client":
        out["connect/timeout_ms"] = -1
        out["connect/exit_on_failure"] = False
    return out


def zenoh_config_plan(
    args_or_values: ArgsOrValues,
) -> tuple[str | None, dict[str, Any]]:
    """(config file path or None, overrides) for ``Config.from_file`` + ``insert_json5``.

    Each override value is plain data; insert it as ``json.dumps(value)``.
    """
    opts = zenoh_options(args_or_values)
    return opts.config_file, zenoh_config_overrides(opts)


class _ZenohConfigLike(Protocol):
    def insert_json5(self, key: str, value: str) -> None: ...


def make_zenoh_config(
    args_or_values: ArgsOrValues, config_cls: Any
) -> Any:
    """A ready ``zenoh.Config``; pass ``zenoh.Config`` as ``config_cls``.

    Taking the class as an argument keeps zenoh out of the protocol package.
    """
    path, overrides = zenoh_config_plan(args_or_values)
    conf: _ZenohConfigLike = config_cls.from_file(path) if path else config_cls()
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _set_path(tree: dict[str, Any], path: str, value: Any) -> None:
    node = tree
    *parents, leaf = path.split("/")
    for name in parents:
        child = node.get(name)
        if not isinstance(child, dict):
            child = node[name] = {}
        node = child
    node[leaf] = value


def zenoh_config_json(args_or_values: ArgsOrValues) -> str:
    """The whole config as JSON text for ``zenoh.Config.from_json5``.

    Works without a config file or with a plain-JSON one; a JSON5 file (comments,
    unquoted keys) raises :class:`ProtocolError`: use :func:`make_zenoh_config`,
    which lets zenoh read the file.
    """
    path, overrides = zenoh_config_plan(args_or_values)
    tree: dict[str, Any] = {}
    if path:
        text = Path(path).read_text(encoding="utf-8")
        try:
            tree = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ProtocolError(
                f"{path} is not plain JSON ({exc.msg}); use make_zenoh_config or "
                "zenoh_config_plan, which hand the file to zenoh",
                "zenoh_config",
            ) from None
        if not isinstance(tree, dict):
            raise ProtocolError(f"{path}: expected a JSON object at top level", "zenoh_config")
    for key, value in overrides.items():
        _set_path(tree, key, value)
    return json.dumps(tree)
