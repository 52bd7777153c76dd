"""The one error type of the wire contract.

Everything in :mod:`vipose.protocol` that rejects input (a key, a message field,
a payload, a command-line option) raises :class:`ProtocolError` and nothing else,
so a Zenoh callback can wrap decoding in a single ``except ProtocolError`` and
turn it into a counted drop (streams) or an error reply (queries).
"""

from __future__ import annotations

__all__ = ["ProtocolError"]


class ProtocolError(ValueError):
    """A key, message or payload that does not follow the wire contract.

    The message says exactly what was wrong: the field (``"ImuBatch.accel"``), what
    was expected and what was received, e.g.
    ``ImuBatch.accel: expected shape (N, 3), got (5, 2)``.

    Attributes:
        field: dotted path of the offending field (``"ObjectPose.orientation"``),
            or ``None`` when the problem is the payload as a whole.
        reason: the message without the field prefix.
    """

    def __init__(self, reason: str, field: str | None = None) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}" if field else reason)
