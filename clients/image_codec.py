"""Turning a numpy frame into a CameraImage payload: JPEG, PNG or raw.

The encoders are imported lazily, on the first compressed frame, so that
``import vipose.clients...`` works with the base install:

- ``raw`` (rgb8 / bgr8) needs nothing;
- ``png``: OpenCV if installed, else a small zlib encoder here (lossless, slower
  and larger than OpenCV's: fine for tests and low rates);
- ``jpeg``: OpenCV (``opencv-python-headless``, the service's) if installed,
  else Pillow (the light ``jpeg`` extra: ``pip install 'vipose[jpeg]'``), else
  :class:`MissingDependency` naming both.

Channel order: OpenCV images are BGR, most other libraries give RGB. The
caller says which it passes (``bgr=``); raw frames keep their order (encoding
``bgr8`` or ``rgb8``: no copy), compressed ones are converted as the encoder
needs, so a decoder always gets a correct colour image.
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import Any

import numpy as np

__all__ = ["ENCODINGS", "MissingDependency", "encode_image", "import_cv2", "to_color"]

ENCODINGS = ("jpeg", "png", "raw", "rgb8", "bgr8")
"""Accepted ``encoding`` arguments: ``raw`` keeps the input's channel order."""


class MissingDependency(ImportError):
    """An optional package needed for this operation is not installed."""


_cv2: Any = None


def import_cv2(why: str = "this") -> Any:
    """The ``cv2`` module, imported on first use; :class:`MissingDependency` if absent."""
    global _cv2
    if _cv2 is None:
        try:
            import cv2
        except ImportError as exc:
            raise MissingDependency(
                f"{why} needs OpenCV: pip install opencv-python-headless ({exc})"
            ) from None
        _cv2 = cv2
    return _cv2


def to_color(image: np.ndarray) -> np.ndarray:
    """``image`` as a C-contiguous uint8 [H, W, 3] array; grey [H, W] / [H, W, 1] is
    repeated into 3 channels (the protocol's frames are colour). Raises ValueError."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) or (H, W) image, got shape {img.shape}")
    if not (1 <= img.shape[0] <= 65535 and 1 <= img.shape[1] <= 65535):
        raise ValueError(f"image size {img.shape[1]}x{img.shape[0]} outside 1..65535")
    return np.ascontiguousarray(img)


def _jpeg_pillow(rgb: np.ndarray, quality: int) -> bytes | None:
    """JPEG bytes of an RGB frame with Pillow; None if Pillow is not installed."""
    try:
        from PIL import Image
    except ImportError:
        return None
    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def _png_zlib(rgb: np.ndarray, level: int = 6) -> bytes:
    """A PNG (8-bit RGB, filter 0 on every row) with zlib only."""
    h, w, _ = rgb.shape
    rows = np.zeros((h, w * 3 + 1), dtype=np.uint8)  # leading 0 = filter "none"
    rows[:, 1:] = rgb.reshape(h, w * 3)

    def chunk(tag: bytes, body: bytes) -> bytes:
        return (struct.pack(">I", len(body)) + tag + body
                + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit, colour type 2 (RGB)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(rows.tobytes(), level)) + chunk(b"IEND", b""))


def encode_image(
    image: np.ndarray, encoding: str = "jpeg", *, bgr: bool = False, jpeg_quality: int = 90
) -> tuple[str, bytes, int, int]:
    """Encode one frame for :class:`~vipose.protocol.CameraImage`.

    Args:
        image: uint8 [H, W, 3] (or grey [H, W]) pixels, row-major.
        encoding: jpeg, png, raw (``bgr8`` if ``bgr`` else ``rgb8``: the input's
            order, no conversion), rgb8 or bgr8 (converted if needed).
        bgr: True if ``image`` is BGR (OpenCV's order), False if RGB.
        jpeg_quality: 1..100.

    Returns:
        (wire encoding, data bytes, width, height).

    Raises:
        ValueError: bad image or encoding. MissingDependency: jpeg without OpenCV
        or Pillow.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    img = to_color(image)
    h, w, _ = img.shape
    if encoding == "raw":
        encoding = "bgr8" if bgr else "rgb8"
    if encoding in ("rgb8", "bgr8"):
        if (encoding == "bgr8") != bgr:
            img = img[:, :, ::-1]
        return encoding, np.ascontiguousarray(img).tobytes(), w, h
    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
    if encoding == "png":
        try:
            cv2 = import_cv2("png")
        except MissingDependency:
            return "png", _png_zlib(img[:, :, ::-1] if bgr else img), w, h
        ok, buf = cv2.imencode(".png", img if bgr else np.ascontiguousarray(img[:, :, ::-1]))
    else:
        try:
            cv2 = import_cv2("jpeg encoding")
        except MissingDependency as exc:
            data = _jpeg_pillow(np.ascontiguousarray(img[:, :, ::-1]) if bgr else img,
                                jpeg_quality)
            if data is None:
                raise MissingDependency(
                    "jpeg encoding needs Pillow or OpenCV: pip install 'vipose[jpeg]' "
                    f"(Pillow), or opencv-python-headless ({exc})") from None
            return "jpeg", data, w, h
        params = [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)]
        ok, buf = cv2.imencode(".jpg", img if bgr else np.ascontiguousarray(img[:, :, ::-1]),
                               params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {w}x{h} image as {encoding}")
    return encoding, buf.tobytes(), w, h
