"""Zenoh session plumbing shared by the clients (not public API)."""

from __future__ import annotations

from typing import Any

import zenoh

from vipose.protocol.keys import DEFAULT_PREFIX, validate_prefix
from vipose.protocol.session_options import make_zenoh_config, zenoh_options

SessionOrOptions = Any
"""A ``zenoh.Session`` (borrowed), or what :func:`zenoh_options` takes: a parsed
argparse namespace, a mapping (``connect``, ``listen``, ``zenoh_config``,
``prefix``, ``mode``) or a ``ZenohOptions`` (a session is opened and owned)."""


def open_session(
    session_or_options: SessionOrOptions, prefix: str | None
) -> tuple[zenoh.Session, bool, str]:
    """(session, owned, prefix).

    A given session is borrowed (the caller closes it); options open a new one
    that the client owns. ``prefix`` None takes the options' prefix, else
    ``vipose``. Raises ProtocolError for bad options, zenoh.ZError if zenoh
    cannot open the session (bad endpoint, port in use).
    """
    if isinstance(session_or_options, zenoh.Session):
        return session_or_options, False, validate_prefix(prefix or DEFAULT_PREFIX)
    opts = zenoh_options(session_or_options)
    pfx = validate_prefix(prefix or opts.prefix)
    return zenoh.open(make_zenoh_config(opts, zenoh.Config)), True, pfx


def matching(entity: Any) -> bool:
    """Whether a publisher / querier has a matching subscriber / queryable now."""
    status = entity.matching_status
    # zenoh-python 1.x returns a MatchingStatus (its stubs say bool): accept both.
    return bool(getattr(status, "matching", status))
