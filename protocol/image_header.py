"""What a JPEG or PNG says of itself, read from its first bytes (no decoding).

The one reader of image headers: the protocol checks a ``CameraImage``'s
signature with it, the service refuses an image whose header claims another
size (or too many pixels) before decoding it, the ROS 2 adapter takes a
``CompressedImage``'s encoding and size from it. Pure Python, no codec.
"""

from __future__ import annotations

__all__ = ["JPEG_HEADER_MARKERS", "JPEG_MAGIC", "PNG_MAGIC", "encoded_size", "sniff_encoding"]

#: A JPEG starts with its start-of-image marker, then another marker.
JPEG_MAGIC = b"\xff\xd8\xff"
#: The PNG signature.
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def sniff_encoding(data: bytes) -> str | None:
    """``"jpeg"`` or ``"png"`` by the signature ``data`` starts with, else None."""
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(PNG_MAGIC):
        return "png"
    return None


# JPEG start-of-frame markers (baseline, progressive, lossless, ...): C0-CF except
# C4 (Huffman tables), C8 (reserved) and CC (arithmetic coding conditioning).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


#: Most JPEG markers (segments and fill bytes) read before the frame header is
#: given up on: encoders write it within the first dozen segments (APPn, DQT,
#: SOF), and the bound keeps the scan's cost fixed whatever the payload holds.
JPEG_HEADER_MARKERS = 64


def encoded_size(data: bytes, encoding: str,
                 max_markers: int = JPEG_HEADER_MARKERS) -> tuple[int, int]:
    """(width, height) a JPEG or PNG says it is, read from its header (no decoding).

    Lets a decoder refuse an image whose size is wrong *before* allocating it: a
    100 kB PNG can claim 6000x6000 pixels (108 MB decoded). A JPEG's segments are
    skipped by their lengths, at most ``max_markers`` of them (fill bytes count
    too), so a payload of millions of empty segments costs as little as a real
    header. Raises ValueError when the header is not a JPEG / PNG header or the
    JPEG frame header is not among its first ``max_markers`` markers.
    """
    if encoding == "png":
        if len(data) < 24 or data[:8] != PNG_MAGIC or data[12:16] != b"IHDR":
            raise ValueError("not a PNG (no PNG signature and IHDR chunk)")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if encoding == "jpeg":
        if data[:2] != b"\xff\xd8":
            raise ValueError("not a JPEG (no start-of-image marker)")
        i = 2
        for _ in range(max_markers):
            if i + 4 > len(data):
                raise ValueError("not a JPEG (no frame header before the data ends)")
            if data[i] != 0xFF:
                raise ValueError(f"not a JPEG (bad marker at byte {i})")
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x01, *range(0xD0, 0xD8)):  # stand-alone markers: no length
                i += 2
                continue
            length = int.from_bytes(data[i + 2:i + 4], "big")
            if marker in _SOF_MARKERS:
                if length < 7 or i + 9 > len(data):
                    raise ValueError("not a JPEG (truncated frame header)")
                h = int.from_bytes(data[i + 5:i + 7], "big")
                w = int.from_bytes(data[i + 7:i + 9], "big")
                return w, h
            if length < 2:
                raise ValueError(f"not a JPEG (bad segment length at byte {i})")
            i += 2 + length
        raise ValueError(f"not a JPEG (no frame header in its first {max_markers} markers)")
    raise ValueError(f"no header size for encoding {encoding!r}")
