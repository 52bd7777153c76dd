"""A recorded sequence in memory: frames, IMU, ground truth, meshes (no file I/O).

The offline tools (training on recorded pairs, the evaluator) work on
:class:`Sequence` objects. Loading one from an MCAP recording is the job of
:func:`vipose.datagen.sequences.load_sequence`, so that the vision core never
imports the recordings package (datagen depends on the vision core and replay,
not the other way round).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import Intrinsics
from .meshes import ObjectModel
from .undistort import undistort_image

__all__ = ["JPEG_HEADER_MARKERS", "Sequence", "decode_image", "encoded_size"]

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
        if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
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


def decode_image(data: bytes, encoding: str, width: int, height: int,
                 reduced: int = 1) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a CameraImage payload (jpeg, png, rgb8, bgr8).

    ``reduced`` = 2 or 4 decodes a JPEG at 1/2 or 1/4 size (much faster; for
    crops that are smaller than the object's footprint anyway).
    Raises ValueError when the data does not decode to the stated size; a JPEG
    or PNG whose header states another size is refused before it is decoded.
    """
    if encoding in ("jpeg", "png"):
        claimed = encoded_size(data, encoding)
        if claimed != (width, height):
            raise ValueError(f"{encoding} header says {claimed[0]}x{claimed[1]}, expected "
                             f"{width}x{height}: not decoded")
        flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
                4: cv2.IMREAD_REDUCED_COLOR_4}[reduced]
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if bgr is None:
            raise ValueError(f"{encoding} data does not decode")
        want = (-(-height // reduced), -(-width // reduced))
        if bgr.shape[:2] != want:
            raise ValueError(f"decoded image is {bgr.shape[1]}x{bgr.shape[0]}, "
                             f"expected {want[1]}x{want[0]}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if encoding in ("rgb8", "bgr8"):
        if len(data) != width * height * 3:
            raise ValueError(f"raw image has {len(data)} bytes, expected {width * height * 3}")
        img = np.frombuffer(data, np.uint8).reshape(height, width, 3)
        img = img if encoding == "rgb8" else img[..., ::-1]
        return np.ascontiguousarray(img[::reduced, ::reduced])
    raise ValueError(f"unknown image encoding {encoding!r}")


@dataclass
class Sequence:
    """One rig's recording. Stamps are int64 ns on the sensor clock.

    Attributes:
        name: e.g. the file stem.
        intr: camera intrinsics.
        T_cam_imu: 4x4 IMU -> camera (x_cam = T x_imu), or None.
        frame_stamps: (F,) frame stamps.
        frames: F encoded images (``frame_encoding``), decoded on demand.
        imu_stamps, imu_accel, imu_gyro, imu_orientation: (N,), (N,3) m/s^2 with
            gravity, (N,3) rad/s, (N,4) xyzw body -> world; sorted by stamp.
        models: object id -> mesh model.
        gt: object id -> (F, 4, 4) ground-truth ``T_co`` per frame (NaN where none).
        visible: object id -> (F,) visible fraction per frame.
        undistort: :meth:`image` undoes the lens distortion of ``intr``.
    """

    name: str
    intr: Intrinsics
    T_cam_imu: np.ndarray | None
    frame_stamps: np.ndarray
    frames: list[bytes]
    frame_encoding: str
    imu_stamps: np.ndarray
    imu_accel: np.ndarray
    imu_gyro: np.ndarray
    imu_orientation: np.ndarray
    models: dict[str, ObjectModel]
    gt: dict[str, np.ndarray]
    visible: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)
    undistort: bool = True

    @property
    def n_frames(self) -> int:
        """Number of camera frames."""
        return len(self.frame_stamps)

    def image(self, i: int, reduced: int = 1) -> np.ndarray:
        """Frame ``i`` as RGB uint8 (H, W, 3), in the pinhole frame of ``intr.K``: a
        camera with lens distortion (``intr.distortion_model``, ``intr.D``) has it
        undone (:mod:`.undistort`), unless ``undistort`` is False."""
        img = decode_image(self.frames[i], self.frame_encoding, self.intr.width,
                           self.intr.height, reduced)
        return undistort_image(img, self.intr) if self.undistort else img
