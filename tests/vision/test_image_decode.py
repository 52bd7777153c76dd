"""encoded_size reads JPEG / PNG headers; decode_image refuses a wrong size before
decoding (an image bomb is never allocated)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vipose.protocol.image_header import encoded_size
from vipose.service.vision.sequence import decode_image


def _enc(w: int, h: int, ext: str, params: list[int] | None = None) -> bytes:
    img = np.random.default_rng(w * 1000 + h).integers(0, 256, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img, params or [])
    assert ok
    return buf.tobytes()


@settings(max_examples=25, deadline=None)
@given(w=st.integers(1, 700), h=st.integers(1, 500),
       kind=st.sampled_from(["jpeg", "jpeg-progressive", "png"]))
def test_header_size_is_the_encoded_size(w, h, kind):
    params = [cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if kind == "jpeg-progressive" else None
    data = _enc(w, h, ".png" if kind == "png" else ".jpg", params)
    enc = "png" if kind == "png" else "jpeg"
    assert encoded_size(data, enc) == (w, h)
    assert decode_image(data, enc, w, h).shape == (h, w, 3)


@pytest.mark.parametrize("data,enc", [
    (b"", "jpeg"), (b"\xff\xd8\xff", "jpeg"), (b"\xff\xd8" + b"\0" * 50, "jpeg"),
    (b"\xff\xd8\xff\xe0\x00\x01", "jpeg"),  # segment length < 2
    (b"GIF89a" + b"\0" * 30, "png"), (b"\x89PNG\r\n\x1a\n" + b"\0" * 8, "png"),
    (b"\0" * 40, "rgb8"),
])
def test_not_a_header_is_a_value_error(data, enc):
    with pytest.raises(ValueError):
        encoded_size(data, enc)


def test_wrong_size_refused_before_decoding(monkeypatch):
    big = _enc(1200, 900, ".png")
    called = []
    monkeypatch.setattr(cv2, "imdecode", lambda *a: called.append(1))
    with pytest.raises(ValueError, match="header says 1200x900, expected 160x120"):
        decode_image(big, "png", 160, 120)
    assert not called


def test_truncated_jpeg_with_a_good_header_still_fails_cleanly():
    data = _enc(64, 48, ".jpg")
    with pytest.raises(ValueError):
        decode_image(data[: len(data) // 3], "jpeg", 64, 48)
