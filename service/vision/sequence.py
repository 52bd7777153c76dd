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

from vipose.protocol.image_header import encoded_size

from .camera import Intrinsics
from .meshes import ObjectModel
from .undistort import undistort_image

__all__ = ["Sequence", "decode_image"]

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
