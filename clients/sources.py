"""Frame and IMU sources for the sensor publisher: live camera, video file, image
folder, EuRoC / ASL dataset folder, IMU CSV.

Every frame source yields :class:`Frame` objects (BGR uint8 [H, W, 3], OpenCV's
order, with an integer-nanosecond ``stamp_ns``) from :meth:`frames`; calling it
again restarts a file source (for ``--loop``). OpenCV is imported on first use,
so importing this module needs only the base install.

Where the stamps come from:

- :class:`CameraSource`: ``clock="wall"``: ``time.time_ns()`` right after
  ``grab()`` returns (the frame is complete then; an IMU must use the same wall
  clock); ``clock="device"``: ``CAP_PROP_POS_MSEC`` when the backend reports it
  (V4L2's buffer time), else the wall clock.
- :class:`VideoFileSource`: ``start_ns + round(i * 1e9 / fps)``, fps from the
  file or ``fps=``.
- :class:`ImageFolderSource`: ``start_ns + i / fps`` in natural name order;
  the file names (integer ns, as EuRoC's ``1403636579763555584.png``) only
  when asked (``stamps_from_names``), or a stamps file (:func:`read_stamps_file`).
- :class:`EurocSource`: the ``#timestamp [ns]`` column of ``mav0/cam0/data.csv``.

File sources are not paced here: :mod:`vipose.clients.streamer` publishes them
at the pace of their stamps (``speed``).

IMU: :func:`read_imu_csv` reads EuRoC's ``mav0/imu0/data.csv`` layout
(``timestamp [ns], w_RS_S_x, w_RS_S_y, w_RS_S_z [rad/s], a_RS_S_x, a_RS_S_y,
a_RS_S_z [m/s^2]``) and the same with four more columns ``qx, qy, qz, qw``
(an attitude ``q_wb`` from the device's filter). EuRoC has no attitude: then
:func:`imu_orientation` makes a gravity-aligned one (gyro integration started
from gravity in the first accelerometer samples, with a slow accelerometer
tilt correction; :mod:`vipose.clients.attitude`), or, if asked, the identity,
with a warning (only right for a rig held level).
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vipose.protocol import CameraInfo

from .attitude import GravityAttitude
from .camera_info import CalibrationError, load_body_transform, load_camera_info
from .image_codec import import_cv2

__all__ = [
    "IMAGE_SUFFIXES",
    "CameraSource",
    "EurocDataset",
    "EurocSource",
    "Frame",
    "FrameSource",
    "ImageFolderSource",
    "ImuSamples",
    "SourceError",
    "SourceUnavailable",
    "VideoFileSource",
    "find_euroc",
    "fps_stamps",
    "imu_orientation",
    "name_stamp_problem",
    "name_stamps",
    "open_euroc",
    "read_imu_csv",
    "read_stamps_file",
]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")


class SourceError(ValueError):
    """A source's input is missing or malformed (a usage error: exit code 2)."""


class SourceUnavailable(RuntimeError):
    """A source that exists cannot deliver (camera busy, video unreadable): exit code 1."""


@dataclass(frozen=True)
class Frame:
    """One frame of a source.

    Attributes:
        stamp_ns: capture time, integer ns on the source's clock.
        image: uint8 [H, W, 3], BGR.
        index: position in the source (0-based, per pass).
    """

    stamp_ns: int
    image: np.ndarray
    index: int


@dataclass(frozen=True)
class ImuSamples:
    """IMU samples sorted by time (sensor_msgs/Imu semantics, IMU body frame).

    Attributes:
        stamp_ns: int64 [N], ns.
        accel: float64 [N, 3], m/s^2 including gravity.
        gyro: float64 [N, 3], rad/s.
        orientation: float64 [N, 4] ``q_wb`` xyzw, or None when the file had none.
    """

    stamp_ns: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    orientation: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


class FrameSource(Protocol):
    """What the streamer needs from a source."""

    live: bool
    """True for a camera (published as it comes), False for files (paced by stamp)."""

    def frames(self) -> Iterator[Frame]:
        """A fresh iterator over the frames (restarts a file source)."""
        ...

    def describe(self) -> str:
        """One line for logs."""
        ...


# ----------------------------------------------------------------- live camera


class CameraSource:
    """A live camera through ``cv2.VideoCapture(index)``; stamps as in the module table."""

    live = True

    def __init__(self, index: int, *, fps: float | None = None, clock: str = "wall") -> None:
        """
        Args:
            index: OpenCV device index (0 = /dev/video0).
            fps: frame rate to ask the driver for (None: its default).
            clock: ``wall`` (time.time_ns at grab) or ``device`` (CAP_PROP_POS_MSEC).
        """
        if clock not in ("wall", "device"):
            raise SourceError(f"clock must be 'wall' or 'device', got {clock!r}")
        self.index, self.fps, self.clock = int(index), fps, clock

    def describe(self) -> str:
        return f"camera {self.index}"

    def frames(self) -> Iterator[Frame]:
        cv2 = import_cv2("a live camera source")
        cap = cv2.VideoCapture(self.index)
        if not cap.isOpened():
            raise SourceUnavailable(f"cannot open camera {self.index} (cv2.VideoCapture)")
        try:
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, float(self.fps))
            i = 0
            while True:
                if not cap.grab():
                    return
                stamp = time.time_ns()  # right after the frame arrived
                if self.clock == "device":
                    msec = cap.get(cv2.CAP_PROP_POS_MSEC)
                    if msec and msec > 0:
                        stamp = int(round(msec * 1e6))
                ok, img = cap.retrieve()
                if not ok or img is None:
                    return
                yield Frame(stamp, img, i)
                i += 1
        finally:
            cap.release()


# ------------------------------------------------------------------ video file


class VideoFileSource:
    """A video file read with OpenCV; stamps ``start_ns + round(i * 1e9 / fps)``."""

    live = False

    def __init__(self, path: str | Path, *, fps: float | None = None, start_ns: int = 0) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"{self.path}: no such video file")
        self._fps = fps
        self.start_ns = int(start_ns)

    def describe(self) -> str:
        return f"video {self.path}"

    def frames(self) -> Iterator[Frame]:
        cv2 = import_cv2("a video file source")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SourceUnavailable(f"{self.path}: OpenCV cannot open this video")
        try:
            fps = self._fps or cap.get(cv2.CAP_PROP_FPS)
            if not fps or not np.isfinite(fps) or fps <= 0:
                raise SourceError(f"{self.path}: the file has no frame rate; pass --fps")
            i = 0
            while True:
                ok, img = cap.read()
                if not ok or img is None:
                    return
                yield Frame(self.start_ns + int(round(i * 1e9 / fps)), img, i)
                i += 1
        finally:
            cap.release()


# ---------------------------------------------------------------- image folder


def _natural_key(name: str) -> list[Any]:
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def _read_image(path: Path) -> np.ndarray:
    cv2 = import_cv2("reading image files")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)  # grey files come back as 3 channels
    if img is None:
        raise SourceError(f"{path}: not a readable image")
    return img


def name_stamps(stems: list[str]) -> list[int]:
    """File names (without suffix) read as integer nanosecond stamps.

    Raises SourceError naming the first name that is not an integer.
    """
    bad = next((st for st in stems if not (st.isascii() and st.isdigit())), None)
    if bad is not None:
        raise SourceError(f"--stamps-from-names: file name {bad!r} is not an integer stamp "
                          "in ns; give --fps (or a stamps file) instead")
    return [int(st) for st in stems]


def name_stamp_problem(stamps: list[int]) -> str | None:
    """Why integer name stamps (ns, sorted) do not look like capture times; None if they do.

    Consecutive frames of a camera are 1 ms .. 10 s apart: a median gap below
    that (``0000.png``, ``0001.png``: 1 ns) means the names are frame indices.
    """
    if len(stamps) < 2:
        return None
    gap = float(np.median(np.diff(np.asarray(stamps, dtype=np.float64))))
    if 1e6 <= gap <= 1e10:
        return None
    return (f"file names as ns stamps put frames a median {gap:.4g} ns apart ("
            f"{1e9 / gap if gap > 0 else float('inf'):.4g} fps): they look like frame "
            "numbers, not stamps; drop --stamps-from-names and give --fps")


def fps_stamps(n: int, fps: float, start_ns: int = 0) -> list[int]:
    """``n`` stamps ``start_ns + round(i * 1e9 / fps)``, integer ns."""
    if not fps > 0:
        raise SourceError(f"--fps must be > 0, got {fps}")
    return [int(start_ns) + int(round(i * 1e9 / fps)) for i in range(int(n))]


def read_stamps_file(path: str | Path) -> list[int]:
    """Frame stamps from a text / CSV file, one a line (first field), in integer ns.

    A field with a decimal point or exponent is seconds (TUM, ``1403636579.7635``);
    ``#`` lines and a header that is not a number are skipped. Raises SourceError.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"{path}: cannot read stamps: {exc}") from None
    out: list[int] = []
    for n, line in enumerate(lines, 1):
        field = re.split(r"[,\s]+", line.strip())[0] if line.strip() else ""
        if not field or field.startswith("#"):
            continue
        try:
            out.append(int(field) if field.isdigit() else int(round(float(field) * 1e9)))
        except ValueError:
            if out:  # a header before the first stamp is skipped
                raise SourceError(f"{path}:{n}: {field!r} is not a stamp (integer ns, "
                                  "or seconds with a decimal point)") from None
    if not out:
        raise SourceError(f"{path}: no stamps in it")
    if np.any(np.diff(np.asarray(out, dtype=np.int64)) <= 0):
        raise SourceError(f"{path}: stamps must increase strictly")
    return out


class ImageFolderSource:
    """Images of a folder in natural name order; stamps from ``fps`` (default), a
    list of stamps, or integer file names (ns) when asked."""

    live = False

    def __init__(
        self, folder: str | Path, *, fps: float | None = None, start_ns: int = 0,
        stamps_from_names: bool = False, stamps_ns: list[int] | None = None,
    ) -> None:
        """
        Args:
            folder: directory with image files (:data:`IMAGE_SUFFIXES`).
            fps: frame rate (default 30, with a warning), always honoured.
            start_ns: stamp of the first image when stamps come from ``fps``.
            stamps_from_names: take integer file names as ns stamps (EuRoC's
                ``1403636579763555584.png``); warns when they make no sense.
            stamps_ns: one stamp per image, in name order (a stamps file).

        Raises SourceError: no folder or images, or options that do not go together.
        """
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise SourceError(f"{self.folder}: no such directory")
        files = [p for p in self.folder.iterdir()
                 if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
        if not files:
            raise SourceError(f"{self.folder}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        given = [w for w, on in (("--fps", fps is not None), ("--stamps-from-names",
                 stamps_from_names), ("a stamps file", stamps_ns is not None)) if on]
        if len(given) > 1:
            raise SourceError(f"{' and '.join(given)}: give the frame stamps one way")
        files.sort(key=lambda p: _natural_key(p.name))
        if stamps_from_names:
            stamps = name_stamps([p.stem for p in files])
            order = np.argsort(stamps, kind="stable")
            files, stamps = [files[k] for k in order], [stamps[k] for k in order]
            problem = name_stamp_problem(stamps)
            if problem is not None:
                log.warning("%s: %s", self.folder, problem)
            self.stamps_from = "names"
        elif stamps_ns is not None:
            if len(stamps_ns) != len(files):
                raise SourceError(f"{len(stamps_ns)} stamps for {len(files)} images in "
                                  f"{self.folder}: give one stamp per image")
            stamps = [int(t) for t in stamps_ns]
            self.stamps_from = "file"
        else:
            if fps is None:
                hint = ""
                if all(p.stem.isdigit() for p in files) and name_stamp_problem(
                        name_stamps([p.stem for p in files])) is None:
                    hint = " (the names look like ns stamps: --stamps-from-names uses them)"
                log.warning("%s: no --fps given: using 30 fps%s", self.folder, hint)
                fps = 30.0
            stamps = fps_stamps(len(files), fps, start_ns)
            self.stamps_from = f"{fps:g} fps"
        self.files = files
        self.stamps = stamps

    def describe(self) -> str:
        return f"images {self.folder} ({len(self.files)} files, stamps from {self.stamps_from})"

    def frames(self) -> Iterator[Frame]:
        for i, (path, stamp) in enumerate(zip(self.files, self.stamps, strict=True)):
            yield Frame(stamp, _read_image(path), i)


# ----------------------------------------------------------------------- EuRoC


class EurocSource:
    """Frames of one camera of an EuRoC / ASL folder (``mav0/<cam>/data.csv`` + data/)."""

    live = False

    def __init__(self, cam_dir: str | Path) -> None:
        self.cam_dir = Path(cam_dir)
        csv = self.cam_dir / "data.csv"
        if not csv.is_file():
            raise SourceError(f"{csv}: missing (not an EuRoC camera folder)")
        self.stamps: list[int] = []
        self.files: list[Path] = []
        for no, line in enumerate(csv.read_text(encoding="utf-8").splitlines(), start=1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = [p.strip() for p in line.split(",")]
            if len(parts) < 2 or not parts[0].isdigit():
                raise SourceError(f"{csv}:{no}: expected 'timestamp_ns,filename', got {line!r}")
            self.stamps.append(int(parts[0]))
            self.files.append(self.cam_dir / "data" / parts[1])
        if not self.files:
            raise SourceError(f"{csv}: no frames listed")
        order = np.argsort(np.asarray(self.stamps, dtype=np.int64), kind="stable")
        self.stamps = [self.stamps[i] for i in order]
        self.files = [self.files[i] for i in order]
        missing = [p for p in self.files if not p.is_file()]
        if missing:
            raise SourceError(f"{len(missing)} image(s) listed in {csv} are missing, "
                              f"e.g. {missing[0]}")

    def describe(self) -> str:
        return f"EuRoC {self.cam_dir} ({len(self.files)} frames)"

    def frames(self) -> Iterator[Frame]:
        for i, (path, stamp) in enumerate(zip(self.files, self.stamps, strict=True)):
            yield Frame(stamp, _read_image(path), i)


@dataclass(frozen=True)
class EurocDataset:
    """What :func:`open_euroc` found.

    Attributes:
        root: the ``mav0`` folder.
        frames: the camera's frame source.
        imu: the IMU samples (orientation None: EuRoC has none), or None.
        camera_info: from ``<cam>/sensor.yaml`` (T_cam_imu from both sensors'
            T_BS), or None if the file is missing.
    """

    root: Path
    frames: EurocSource
    imu: ImuSamples | None
    camera_info: CameraInfo | None


def find_euroc(path: str | Path) -> Path:
    """The ``mav0`` folder of an EuRoC sequence given it, its parent, or a parent
    holding exactly one sequence. Raises :class:`SourceError`."""
    p = Path(path)
    if not p.is_dir():
        raise SourceError(f"{p}: no such directory")
    if p.name == "mav0" or (p / "cam0").is_dir():
        return p
    if (p / "mav0").is_dir():
        return p / "mav0"
    raise SourceError(f"{p}: not an EuRoC / ASL folder (expected mav0/cam0/data.csv)")


def open_euroc(
    path: str | Path, *, camera: str = "cam0", imu: str = "imu0", frame_id: str = "camera"
) -> EurocDataset:
    """Open an EuRoC / ASL sequence: frames, IMU CSV and camera calibration."""
    root = find_euroc(path)
    frames = EurocSource(root / camera)
    imu_csv = root / imu / "data.csv"
    samples = read_imu_csv(imu_csv) if imu_csv.is_file() else None
    if samples is None:
        log.warning("%s: missing: publishing frames without IMU", imu_csv)
    info = None
    cam_yaml = root / camera / "sensor.yaml"
    if cam_yaml.is_file():
        T_body_imu = None
        imu_yaml = root / imu / "sensor.yaml"
        if imu_yaml.is_file():
            T_body_imu = load_body_transform(imu_yaml)
        try:
            info = load_camera_info(cam_yaml, frame_id=frame_id, T_body_imu=T_body_imu)
        except CalibrationError as exc:
            raise SourceError(str(exc)) from None
    return EurocDataset(root, frames, samples, info)


# ------------------------------------------------------------------------- IMU


def read_imu_csv(path: str | Path) -> ImuSamples:
    """IMU samples of an EuRoC-layout CSV (module docstring), sorted by stamp.

    Lines starting with ``#`` and a first line that is not numbers (a header)
    are skipped. 7 columns: t_ns, gyro xyz, accel xyz; 11 columns: + qx qy qz qw.
    Stamps are parsed as integers (a float64 would round 19-digit nanoseconds).
    Raises :class:`SourceError`.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SourceError(f"{path}: cannot read: {exc.strerror or exc}") from None
    stamps: list[int] = []
    rows: list[list[float]] = []
    ncol = None
    for no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if not parts[0].lstrip("-").isdigit():
            if not stamps:
                continue  # a header line
            raise SourceError(f"{path}:{no}: expected an integer ns stamp, got {parts[0]!r}")
        if ncol is None:
            ncol = len(parts)
            if ncol not in (7, 11):
                raise SourceError(f"{path}:{no}: expected 7 columns (t, gyro xyz, accel xyz) "
                                  f"or 11 (+ qx qy qz qw), got {ncol}")
        if len(parts) != ncol:
            raise SourceError(f"{path}:{no}: expected {ncol} columns, got {len(parts)}")
        try:
            rows.append([float(v) for v in parts[1:]])
        except ValueError:
            raise SourceError(f"{path}:{no}: not numbers: {line!r}") from None
        stamps.append(int(parts[0]))
    if not stamps:
        raise SourceError(f"{path}: no IMU samples")
    st = np.asarray(stamps, dtype=np.int64)
    data = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(data).all():
        raise SourceError(f"{path}: NaN or inf values")
    if st.min() < 0:
        raise SourceError(f"{path}: negative stamps")
    order = np.argsort(st, kind="stable")
    st, data = st[order], data[order]
    ori = None
    if data.shape[1] == 10:
        ori = data[:, 6:10]
        norms = np.linalg.norm(ori, axis=1)
        if np.abs(norms - 1).max() > 1e-3:
            raise SourceError(f"{path}: the quaternion columns are not unit (qx qy qz qw)")
        ori = ori / norms[:, None]
    return ImuSamples(st, data[:, 3:6].copy(), data[:, 0:3].copy(), ori)


def imu_orientation(samples: ImuSamples, mode: str = "integrate") -> np.ndarray:
    """Orientation ``q_wb`` [N, 4] for ``samples``: the file's own if it had one,
    else ``integrate`` (:class:`~vipose.clients.attitude.GravityAttitude`) or
    ``identity`` (with a warning)."""
    if samples.orientation is not None:
        return samples.orientation
    if mode == "identity":
        log.warning("IMU has no orientation: sending identity quaternions (only right for a "
                    "level rig); --attitude integrate makes a gravity-aligned one")
        return np.tile([0.0, 0.0, 0.0, 1.0], (len(samples), 1))
    if mode != "integrate":
        raise SourceError(f"attitude mode must be 'integrate' or 'identity', got {mode!r}")
    return GravityAttitude().update(samples.stamp_ns, samples.accel, samples.gyro)
