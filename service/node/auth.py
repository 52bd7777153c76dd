"""Rig and control tokens: who may feed a rig, who may init / reset / remove.

Shared secrets carried in the Zenoh attachment (``vipose-token=<token>``,
:func:`vipose.protocol.keys.token_attachment`) of a rig's samples and of control
queries (``[security]``, docs/security.md "Rig and control tokens"). Compared with
``hmac.compare_digest``. Zenoh neither encrypts nor authenticates attachments:
the tokens stop peers that do not know them; on an untrusted network they must
travel under TLS, and an ACL must keep other peers from subscribing to the rigs'
sensor keys (a subscriber receives the attachment).

Bookkeeping is bounded: ``first`` pins at most :data:`MAX_PINS_PER_RIG_SLOT` x
``limits.max_rigs`` rigs; a pin with no sample carrying its token for
``tracking.rig_idle_s`` is forgotten (the next first sample pins again).
"""

from __future__ import annotations

import hmac
import threading
import time

from vipose.protocol.keys import attachment_token

from .config import ALL, ServiceConfig

__all__ = ["ControlAuth", "RigAuth"]

MAX_PINS_PER_RIG_SLOT = 4


def _matches(token: bytes | None, expected: bytes) -> bool:
    return token is not None and hmac.compare_digest(token, expected)


class RigAuth:
    """Decides whether a sample on a rig's sensor keys is the rig's (thread-safe).

    :meth:`allow` returns None for an accepted sample, else the reason it is not
    (``"no_token"``, ``"wrong_token"``, ``"no_rig_token"`` (token mode, a rig with
    no configured token), ``"pin_limit"``).
    """

    def __init__(self, config: ServiceConfig) -> None:
        sec = config.security
        self.mode = sec.pin_rigs
        self.enabled = self.mode != "off"
        tokens = sec.load_rig_tokens() if self.enabled else {}
        self._tokens = {rig: t.encode("ascii") for rig, t in tokens.items() if rig != ALL}
        self._default = tokens[ALL].encode("ascii") if ALL in tokens else None
        self._idle_s = config.tracking.rig_idle_s
        self._max_pins = MAX_PINS_PER_RIG_SLOT * config.limits.max_rigs
        self._pins: dict[str, tuple[bytes, float]] = {}
        self._lock = threading.Lock()

    def allow(self, rig: str | None, attachment: bytes | None,
              now: float | None = None) -> str | None:
        """None if the sample (its attachment's bytes) may feed ``rig``, else why not."""
        if not self.enabled:
            return None
        token = attachment_token(attachment)
        if rig is None:
            return None  # not a rig's key: refused later as a bad key
        expected = self._tokens.get(rig, self._default)
        if expected is not None:
            if token is None:
                return "no_token"
            return None if _matches(token, expected) else "wrong_token"
        if self.mode == "token":
            return "no_rig_token"
        # first: trust on first use
        if token is None:
            return "no_token"
        now = time.monotonic() if now is None else now
        with self._lock:
            pin = self._pins.get(rig)
            if pin is not None and now - pin[1] > self._idle_s:
                pin = None  # idle: forgotten
            if pin is None:
                if rig not in self._pins and len(self._pins) >= self._max_pins:
                    self._prune(now)
                    if len(self._pins) >= self._max_pins:
                        return "pin_limit"
                self._pins[rig] = (token, now)
                return None
            if not _matches(token, pin[0]):
                return "wrong_token"
            self._pins[rig] = (pin[0], now)
            return None

    def pinned(self, rig: str) -> bool:
        """Whether ``rig`` is pinned now (``first`` mode)."""
        with self._lock:
            pin = self._pins.get(rig)
            return pin is not None and time.monotonic() - pin[1] <= self._idle_s

    def _prune(self, now: float) -> None:
        for rig in [r for r, (_, t) in self._pins.items() if now - t > self._idle_s]:
            del self._pins[rig]


class ControlAuth:
    """Decides whether an init / reset / remove query carries a control token."""

    def __init__(self, config: ServiceConfig) -> None:
        self._tokens = [t.encode("ascii") for t in config.security.load_control_tokens()]
        self.enabled = bool(self._tokens)

    def allow(self, attachment: bytes | None) -> str | None:
        """None if allowed, else ``"no_token"`` / ``"wrong_token"``."""
        if not self.enabled:
            return None
        token = attachment_token(attachment)
        if token is None:
            return "no_token"
        ok = False
        for expected in self._tokens:  # every one compared: no early exit on a match
            ok |= hmac.compare_digest(token, expected)
        return None if ok else "wrong_token"
