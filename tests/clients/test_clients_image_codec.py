"""JPEG through Pillow (the light ``jpeg`` extra) when OpenCV is absent."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from vipose.clients import image_codec
from vipose.clients.image_codec import MissingDependency, encode_image

# Left half red, right half blue: channel order errors show at once.
RGB = np.zeros((32, 48, 3), np.uint8)
RGB[:, :24, 0] = 255
RGB[:, 24:, 2] = 255


def _no_cv2(why: str = "this"):
    raise MissingDependency(f"{why} needs OpenCV")


def _decoded(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


@pytest.mark.parametrize("bgr", [False, True])
def test_jpeg_without_opencv_uses_pillow(monkeypatch, bgr: bool) -> None:
    monkeypatch.setattr(image_codec, "import_cv2", _no_cv2)
    enc, data, w, h = encode_image(RGB[:, :, ::-1] if bgr else RGB, "jpeg", bgr=bgr)
    assert (enc, w, h) == ("jpeg", 48, 32) and data.startswith(b"\xff\xd8\xff")
    back = _decoded(data)
    assert np.abs(back[4:-4, 4:20].astype(int) - [255, 0, 0]).max() < 24  # red stays red
    assert np.abs(back[4:-4, 28:-4].astype(int) - [0, 0, 255]).max() < 24


def test_jpeg_quality_reaches_pillow(monkeypatch) -> None:
    monkeypatch.setattr(image_codec, "import_cv2", _no_cv2)
    noise = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    small = encode_image(noise, "jpeg", jpeg_quality=10)[1]
    large = encode_image(noise, "jpeg", jpeg_quality=95)[1]
    assert len(small) < len(large)


def test_jpeg_without_either_names_the_extra(monkeypatch) -> None:
    monkeypatch.setattr(image_codec, "import_cv2", _no_cv2)
    monkeypatch.setattr(image_codec, "_jpeg_pillow", lambda rgb, quality: None)
    with pytest.raises(MissingDependency, match=r"vipose\[jpeg\].*opencv-python-headless"):
        encode_image(RGB, "jpeg")
