"""Size limits applied while decoding, so a hostile or broken payload cannot make a
receiver allocate without bound. Pass your own :class:`Limits` to ``decode``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from .errors import ProtocolError

__all__ = ["DEFAULT_LIMITS", "Limits"]


@dataclass(frozen=True)
class Limits:
    """Upper bounds checked by :func:`vipose.protocol.codec.decode` (and ``encode``).

    The defaults admit a raw 4K RGB frame, a 10 s IMU batch at 1 kHz and a large
    mesh, and nothing a hundred times bigger.

    Attributes:
        max_payload_bytes: whole encoded payload, bytes (also bounds every bin
            field: images, meshes, array data).
        max_string_length: any one string (ids, frame_id, messages), UTF-8 bytes.
        max_list_length: any one list or map (object lists, D, dict fields).
        max_array_elements: elements of any one numeric array.
        max_imu_samples: samples in one ``ImuBatch``.
    """

    max_payload_bytes: int = 64 * 1024 * 1024
    max_string_length: int = 4096
    max_list_length: int = 10_000
    max_array_elements: int = 4_000_000
    max_imu_samples: int = 10_000

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ProtocolError(f"expected a positive int, got {value!r}", f"Limits.{f.name}")


DEFAULT_LIMITS = Limits()
"""The limits used when none are given."""
