"""What the benchmarks, the soak and the tests share: loopback Zenoh peers and
percentile summaries.

Every session here is a peer on 127.0.0.1 with multicast scouting off, so a
benchmark never reaches past the machine it runs on.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from vipose.protocol.session_options import make_zenoh_config

__all__ = ["free_port", "loopback_endpoint", "peer_config", "percentiles", "wait_linked"]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint() -> str:
    """A fresh ``tcp/127.0.0.1:PORT`` endpoint."""
    return f"tcp/127.0.0.1:{free_port()}"


def peer_config(listen: str | None = None, connect: str | Sequence[str] | None = None
                ) -> Any:
    """A ``zenoh.Config``: a peer listening on ``listen`` and connecting to
    ``connect`` (one endpoint or several), multicast scouting off (even with neither)."""
    import zenoh

    targets = [connect] if isinstance(connect, str) else list(connect or ())
    conf = make_zenoh_config({"mode": "peer", "listen": [listen] if listen else [],
                              "connect": targets}, zenoh.Config)
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def wait_linked(session: Any, timeout: float) -> bool:
    """Wait up to ``timeout`` s for ``session`` to see a peer; whether it did."""
    deadline = time.monotonic() + timeout
    while not list(session.info.peers_zid()):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def percentiles(values: Sequence[float] | np.ndarray, qs: Sequence[float] = (50, 95, 99), *,
                scale: float = 1.0, ndigits: int | None = None) -> dict[str, float]:
    """``{"p50": ..., "p95": ..., "p99": ...}`` of ``values * scale`` (``qs`` the
    percentiles, rounded to ``ndigits`` when given)."""
    a = np.asarray(values, dtype=np.float64) * scale
    out = {}
    for q, v in zip(qs, np.percentile(a, list(qs)), strict=True):
        out[f"p{q:g}"] = float(v) if ndigits is None else round(float(v), ndigits)
    return out
