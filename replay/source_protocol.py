"""What the :class:`~vipose.replay.replayer.Replayer` reads: the :class:`ReplaySource`
protocol (a vipose recording or a ROS 2 bag) and the :class:`SourceMessage` it yields.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from vipose.protocol import Message, codec
from vipose.protocol.keys import KeyKind

__all__ = ["ReplaySource", "SourceMessage"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceMessage:
    """One message to publish, as a source yields it.

    Attributes:
        key: vipose key in the recording's own rig naming.
        kind: what the key is for.
        type_name: vipose message type name (``CameraImage``...).
        time_ns: pacing time, integer ns (MCAP log time).
        data: encoded vipose payload.
        msg: the decoded message when the source already has it (ROS 2), else None.
    """

    key: str
    kind: KeyKind
    type_name: str
    time_ns: int
    data: bytes
    msg: Message | None = None

    def decoded(self) -> Message:
        """The message (decoded from ``data`` unless already at hand)."""
        if self.msg is not None:
            return self.msg
        return codec.decode(self.data, codec.message_type(self.type_name))


class ReplaySource(Protocol):
    """What the :class:`~vipose.replay.replayer.Replayer` reads from: a vipose recording
    or a ROS 2 bag."""

    path: Path
    profile: str
    skipped: dict[str, int]

    def keys(self) -> dict[str, str]:
        """Key -> vipose type name of every key the source yields."""

    def messages(self, start_ns: int | None = None,
                 keys: Iterable[str] | None = None) -> Iterator[SourceMessage]:
        """Messages with ``time_ns >= start_ns`` (of ``keys``, default all) in time order."""

    def time_range(self) -> tuple[int, int]:
        """(first, last) message time, integer ns."""

    def attachments(self) -> dict[str, bytes]:
        """Attachments by name (meshes: ``objects/<obj>.glb``)."""

    def message_count(self) -> int | None:
        """Number of messages one pass yields, if known."""

    def close(self) -> None:
        """Release the file."""


def _count_skip(skipped: dict[str, int], reason: str, where: str) -> None:
    """Count a skipped message; log the first occurrence of each reason."""
    if reason not in skipped:
        log.warning("skipping %s: %s (further ones counted in the summary)", where, reason)
    skipped[reason] = skipped.get(reason, 0) + 1

