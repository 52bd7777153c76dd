"""The service's ``zenoh.Config``: the ``[zenoh]`` table of the config over an optional
zenoh file, with the common command-line options on top.

Precedence, lowest first: zenoh's defaults; the zenoh config file
(``--zenoh-config``, else ``zenoh.config_file``); every leaf of the ``[zenoh]``
table (``connect.endpoints = [...]`` is inserted as ``connect/endpoints``);
``--mode`` (else ``zenoh.mode``, else the file's, else peer), ``--connect`` and
``--listen`` (which also switch multicast scouting off), as
:func:`vipose.protocol.session_options.make_zenoh_config` applies them. In client
mode zenoh keeps trying to reach a router instead of failing
(``connect/timeout_ms = -1``, ``connect/exit_on_failure = false``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import zenoh

from vipose.protocol.session_options import make_zenoh_config

from .config import ConfigError, ZenohConfig

__all__ = ["build_zenoh_config", "flatten_settings"]


def flatten_settings(tree: Mapping[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    """(zenoh config path ``a/b/c``, JSON-able value) for every leaf of a nested table.
    Lists are leaves (endpoint lists, ACL rules)."""
    for key, value in tree.items():
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            yield from flatten_settings(value, path)
        else:
            yield path, value


def _insert(conf: zenoh.Config, leaves: Sequence[tuple[str, Any]]) -> zenoh.Config:
    for path, value in leaves:
        try:
            conf.insert_json5(path, json.dumps(value))
        except Exception as e:  # zenoh raises its own ZError for unknown keys and bad values
            raise ConfigError(f"zenoh.{path.replace('/', '.')}: zenoh refused {value!r}: {e}"
                              ) from None
    return conf


def build_zenoh_config(
    zc: ZenohConfig,
    *,
    prefix: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    mode: str | None = None,
) -> zenoh.Config:
    """The session config (see the module docstring for the precedence).

    Raises :class:`ConfigError` when zenoh refuses a file or a value.
    """
    leaves = [(p, v) for p, v in flatten_settings(zc.settings) if p != "mode"]

    class _Base:
        """``make_zenoh_config`` builds on this: zenoh.Config plus the table's leaves."""

        def __new__(cls) -> zenoh.Config:  # type: ignore[misc]
            return _insert(zenoh.Config(), leaves)

        @staticmethod
        def from_file(path: str) -> zenoh.Config:
            try:
                conf = zenoh.Config.from_file(path)
            except Exception as e:
                raise ConfigError(f"zenoh config file {path}: {e}") from None
            return _insert(conf, leaves)

    values = {
        "connect": list(connect),
        "listen": list(listen),
        "zenoh_config": config_file or zc.config_file,
        "mode": mode or zc.mode,
        "prefix": prefix,
    }
    return make_zenoh_config(values, _Base)
