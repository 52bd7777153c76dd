"""Camera intrinsics from calibration files, as a :class:`~vipose.protocol.CameraInfo`.

Three layouts are recognised by their keys (:func:`load_camera_info` picks one):

- **ROS camera_info YAML** (``camera_calibration``'s output, what
  ``camera_info_manager`` reads): ``image_width``, ``image_height``,
  ``camera_matrix.data`` (3x3 row-major), ``distortion_model`` (``plumb_bob``,
  ``rational_polynomial``, ``equidistant``; ``none`` accepted) and
  ``distortion_coefficients.data``. It carries no IMU extrinsics: ``T_cam_imu``
  is None unless given.
- **Kalibr camchain YAML** (``kalibr_calibrate_imu_camera`` output): one entry
  per camera (``cam0``, ``cam1``, ...; pick with ``camera=``) with
  ``intrinsics: [fu, fv, pu, pv]``, ``resolution: [width, height]``,
  ``camera_model: pinhole``, ``distortion_model`` (``radtan`` -> plumb_bob with
  k3 = 0, ``equidistant`` -> equidistant, ``none``) and ``distortion_coeffs``,
  and ``T_cam_imu`` (4x4 rows: IMU -> camera, ``x_cam = T_cam_imu x_imu``),
  which is carried over unchanged. A file with the camera's keys at top level
  (a camera.yaml without ``cam0:``) is read the same way.
- **EuRoC / ASL ``sensor.yaml``** (``mav0/cam0/sensor.yaml``): the Kalibr keys
  plus ``distortion_coefficients`` and ``T_BS`` (``{rows, cols, data}``: sensor
  -> body, ``x_B = T_BS x_S``). The body frame of EuRoC is the IMU's (its
  ``imu0/sensor.yaml`` T_BS is the identity); pass that one as ``T_body_imu``
  when it is not: ``T_cam_imu = inv(T_BS_cam) @ T_body_imu``.

Units: pixels for K and sizes, metres for translations; frames are OpenCV
optical frames (x right, y down, z forward), as the protocol's CameraInfo.
Files are read with :mod:`vipose.clients.yaml_lite` (no PyYAML needed); JSON
files with the same keys work too; a UTF-8 byte-order mark is skipped.

Kalibr's ``timeshift_cam_imu`` (seconds, ``t_imu = t_cam + shift``) is read by
:func:`load_timeshift`; :func:`imu_stamps_on_camera_clock` applies it.
Intrinsics typed on a command line (``--K fx fy cx cy --size W H [--D ...]``):
:func:`add_intrinsics_arguments` and :func:`camera_info_from_args`.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vipose.protocol import CameraInfo, ProtocolError

from .yaml_lite import YamlLiteError, loads

__all__ = [
    "CalibrationError",
    "add_intrinsics_arguments",
    "camera_info_from_args",
    "camera_info_from_intrinsics",
    "camera_info_from_mapping",
    "imu_stamps_on_camera_clock",
    "load_body_transform",
    "load_camera_info",
    "load_timeshift",
    "timeshift_from_mapping",
]


class CalibrationError(ValueError):
    """A calibration file that cannot be read or does not describe a usable camera."""


# Kalibr distortion model -> (protocol model, coefficient count it has in Kalibr)
_KALIBR_MODELS = {
    "radtan": ("plumb_bob", 4),  # k1 k2 p1 p2; protocol's plumb_bob adds k3 = 0
    "equidistant": ("equidistant", 4),
    "none": ("none", 0),
}
_ROS_MODELS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4, "none": 0}


def _matrix(value: Any, rows: int, cols: int, what: str) -> np.ndarray:
    """A rows x cols float64 matrix from nested lists, a flat list, or {rows, cols, data}."""
    if isinstance(value, Mapping):
        if "data" not in value:
            raise CalibrationError(f"{what}: expected a 'data' list")
        value = value["data"]
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{what}: expected numbers, got {value!r}") from None
    if arr.size != rows * cols:
        raise CalibrationError(f"{what}: expected {rows * cols} numbers, got {arr.size}")
    return arr.reshape(rows, cols)


def _vector(value: Any, what: str) -> np.ndarray:
    if value is None:
        return np.zeros(0)
    if isinstance(value, Mapping):
        value = value.get("data", [])
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CalibrationError(f"{what}: expected a list of numbers, got {value!r}") from None
    return arr


def _ros(doc: Mapping[str, Any]) -> dict[str, Any]:
    model = str(doc.get("distortion_model") or "none")
    D = _vector(doc.get("distortion_coefficients"), "distortion_coefficients")
    if model not in _ROS_MODELS:
        raise CalibrationError(
            f"distortion_model {model!r} is not supported; expected one of {sorted(_ROS_MODELS)}"
        )
    want = _ROS_MODELS[model]
    if model == "plumb_bob" and D.size == 4:
        D = np.append(D, 0.0)  # some writers leave out k3
    if model == "none" and not np.any(D):
        D = np.zeros(0)
    if D.size != want:
        raise CalibrationError(f"{model} needs {want} distortion coefficients, got {D.size}")
    return {
        "width": doc.get("image_width"),
        "height": doc.get("image_height"),
        "K": _matrix(doc["camera_matrix"], 3, 3, "camera_matrix"),
        "distortion_model": model,
        "D": D,
        "T_cam_imu": None,
    }


def _kalibr(cam: Mapping[str, Any], T_body_imu: np.ndarray | None) -> dict[str, Any]:
    camera_model = str(cam.get("camera_model", "pinhole"))
    if camera_model != "pinhole":
        raise CalibrationError(f"camera_model {camera_model!r} is not supported (pinhole only)")
    intr = _vector(cam.get("intrinsics"), "intrinsics")
    if intr.size != 4:
        raise CalibrationError(f"intrinsics: expected [fu, fv, pu, pv], got {intr.size} numbers")
    res = _vector(cam.get("resolution"), "resolution")
    if res.size != 2:
        raise CalibrationError(f"resolution: expected [width, height], got {res.size} numbers")
    kmodel = str(cam.get("distortion_model", "none"))
    if kmodel not in _KALIBR_MODELS:
        raise CalibrationError(
            f"distortion_model {kmodel!r} is not supported; expected one of "
            f"{sorted(_KALIBR_MODELS)}"
        )
    model, count = _KALIBR_MODELS[kmodel]
    coeffs = cam.get("distortion_coeffs", cam.get("distortion_coefficients"))
    D = _vector(coeffs, "distortion_coeffs")
    if D.size != count and not (count == 0 and not np.any(D)):
        raise CalibrationError(f"{kmodel} needs {count} distortion coefficients, got {D.size}")
    D = np.append(D, 0.0) if model == "plumb_bob" else D[:count]
    fu, fv, pu, pv = intr
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    T = None
    if "T_cam_imu" in cam:
        T = _matrix(cam["T_cam_imu"], 4, 4, "T_cam_imu")
    elif "T_BS" in cam:
        T_body_cam = _matrix(cam["T_BS"], 4, 4, "T_BS")
        T_bi = np.eye(4) if T_body_imu is None else np.asarray(T_body_imu, dtype=np.float64)
        T = np.linalg.inv(T_body_cam) @ T_bi
        T[3] = [0.0, 0.0, 0.0, 1.0]  # exact last row: inv() leaves -0.0 / 1e-17 noise
    if T is not None:
        T = _orthonormalise(T)
    return {
        "width": int(res[0]) if float(res[0]).is_integer() else res[0],
        "height": int(res[1]) if float(res[1]).is_integer() else res[1],
        "K": K,
        "distortion_model": model,
        "D": D,
        "T_cam_imu": T,
    }


def _orthonormalise(T: np.ndarray) -> np.ndarray:
    """Project the rotation block onto SO(3): files print ~12 digits, and the protocol
    checks R^T R = I to 1e-5, which a hand-typed or rounded matrix can miss."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        raise CalibrationError("T_cam_imu: the rotation block has det < 0 (a reflection)")
    if np.abs(R - T[:3, :3]).max() > 1e-3:
        raise CalibrationError("T_cam_imu: the rotation block is not a rotation matrix")
    out = T.copy()
    out[:3, :3] = R
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def camera_info_from_mapping(
    doc: Mapping[str, Any],
    *,
    camera: str | None = None,
    frame_id: str = "camera",
    stamp_ns: int = 0,
    T_body_imu: np.ndarray | None = None,
) -> CameraInfo:
    """CameraInfo from a parsed calibration document (see the module docstring).

    Args:
        doc: the parsed file (a mapping).
        camera: which camera of a Kalibr camchain (``cam0``, ...); default: ``cam0``,
            else the only one.
        frame_id: frame_id of the result (the camera's optical frame).
        stamp_ns: time from which the calibration holds, integer ns (0: always).
        T_body_imu: EuRoC only: IMU -> body transform (default identity).

    Raises:
        CalibrationError: unknown layout, missing or inconsistent values.
    """
    if not isinstance(doc, Mapping):
        raise CalibrationError(f"expected a mapping at top level, got {type(doc).__name__}")
    if "camera_matrix" in doc:
        fields = _ros(doc)
    elif "intrinsics" in doc:
        fields = _kalibr(doc, T_body_imu)
    else:
        cams = {k: v for k, v in doc.items() if isinstance(v, Mapping) and "intrinsics" in v}
        if not cams:
            raise CalibrationError(
                "not a known calibration layout: expected ROS camera_info keys "
                "(image_width, camera_matrix, ...), Kalibr camchain entries (cam0: "
                "intrinsics, resolution, ...) or an EuRoC sensor.yaml"
            )
        if camera is None:
            camera = "cam0" if "cam0" in cams else (next(iter(cams)) if len(cams) == 1 else None)
            if camera is None:
                raise CalibrationError(f"several cameras in the file ({sorted(cams)}): pick one")
        if camera not in cams:
            raise CalibrationError(f"no camera {camera!r} in the file; it has {sorted(cams)}")
        fields = _kalibr(cams[camera], T_body_imu)
    for name in ("width", "height"):
        v = fields[name]
        if isinstance(v, bool) or not isinstance(v, int):
            raise CalibrationError(f"image {name}: expected an integer, got {v!r}")
    try:
        return CameraInfo(stamp_ns=stamp_ns, frame_id=frame_id, **fields)
    except ProtocolError as exc:
        raise CalibrationError(f"not a valid camera calibration: {exc}") from None


def load_camera_info(
    path: str | Path,
    *,
    camera: str | None = None,
    frame_id: str = "camera",
    stamp_ns: int = 0,
    T_body_imu: np.ndarray | None = None,
) -> CameraInfo:
    """Read a ROS camera_info YAML, a Kalibr camchain YAML or an EuRoC sensor.yaml.

    Same arguments as :func:`camera_info_from_mapping`. Raises
    :class:`CalibrationError` (a ValueError) for an unreadable, unparsable or
    unusable file; the message names the file.
    """
    path = Path(path)
    doc = _read_doc(path)
    try:
        return camera_info_from_mapping(
            doc, camera=camera, frame_id=frame_id, stamp_ns=stamp_ns, T_body_imu=T_body_imu
        )
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from None


def load_body_transform(path: str | Path) -> np.ndarray:
    """``T_BS`` (sensor -> body, 4x4 float64) of an EuRoC ``sensor.yaml``."""
    path = Path(path)
    doc = _read_doc(path)
    if not isinstance(doc, Mapping) or "T_BS" not in doc:
        raise CalibrationError(f"{path}: no T_BS")
    return _matrix(doc["T_BS"], 4, 4, f"{path}: T_BS")


def _read_doc(path: Path) -> Any:
    """The parsed YAML / JSON document of ``path`` (a UTF-8 BOM skipped)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}): "
                               "save it as UTF-8") from None
    try:
        return loads(text)
    except YamlLiteError as exc:
        raise CalibrationError(f"{path}: {exc}") from None


# ------------------------------------------------------------- Kalibr time shift


def timeshift_from_mapping(doc: Any, *, camera: str | None = None) -> float:
    """Kalibr's ``timeshift_cam_imu`` of a parsed camchain (seconds; 0.0 when absent).

    Kalibr's convention: ``t_imu = t_cam + timeshift_cam_imu``; ``camera`` as in
    :func:`camera_info_from_mapping` (default ``cam0``, else the only camera).
    """
    if not isinstance(doc, Mapping):
        return 0.0
    entry: Any = doc
    if "timeshift_cam_imu" not in doc:
        cams = {k: v for k, v in doc.items() if isinstance(v, Mapping) and "intrinsics" in v}
        name = camera or ("cam0" if "cam0" in cams else next(iter(cams), None))
        entry = cams.get(name, {}) if name is not None else {}
    value = entry.get("timeshift_cam_imu", 0.0)
    try:
        shift = float(value)
    except (TypeError, ValueError):
        raise CalibrationError(f"timeshift_cam_imu: expected seconds, got {value!r}") from None
    if not np.isfinite(shift) or abs(shift) > 10.0:
        raise CalibrationError(f"timeshift_cam_imu: {shift!r} s is not a plausible camera-IMU "
                               "time shift (Kalibr's are milliseconds); check the file")
    return shift


def load_timeshift(path: str | Path, *, camera: str | None = None) -> float:
    """``timeshift_cam_imu`` (seconds) of a Kalibr camchain file; 0.0 for other layouts."""
    path = Path(path)
    return timeshift_from_mapping(_read_doc(path), camera=camera)


def imu_stamps_on_camera_clock(stamps_ns: np.ndarray, timeshift_cam_imu_s: float) -> np.ndarray:
    """IMU stamps moved onto the camera's clock: ``t_cam = t_imu - timeshift_cam_imu``
    (Kalibr's ``t_imu = t_cam + shift``), integer ns (int64)."""
    shift_ns = int(round(float(timeshift_cam_imu_s) * 1e9))
    return np.asarray(stamps_ns, dtype=np.int64) - np.int64(shift_ns)


# ------------------------------------------------------- intrinsics from numbers

# coefficient count -> model, when --distortion-model is left out
_MODEL_BY_COUNT = {0: "none", 5: "plumb_bob", 8: "rational_polynomial"}


def camera_info_from_intrinsics(
    K: Sequence[float],
    size: Sequence[int],
    D: Sequence[float] = (),
    *,
    distortion_model: str | None = None,
    T_cam_imu: np.ndarray | None = None,
    frame_id: str = "camera",
    stamp_ns: int = 0,
) -> CameraInfo:
    """CameraInfo from ``K = (fx, fy, cx, cy)`` (pixels), ``size = (width, height)``
    and distortion coefficients ``D`` in ROS order.

    ``distortion_model`` None: from the count (0 none, 5 plumb_bob, 8
    rational_polynomial; 4 is ambiguous between plumb_bob without k3 and
    equidistant and must be named). Raises CalibrationError naming the fix.
    """
    if len(K) != 4:
        raise CalibrationError(f"--K takes fx fy cx cy (4 numbers), got {len(K)}")
    if len(size) != 2:
        raise CalibrationError(f"--size takes W H (2 integers), got {len(size)}")
    coeffs = np.asarray(list(D), dtype=np.float64)
    model = distortion_model
    if model is None:
        if coeffs.size not in _MODEL_BY_COUNT:
            raise CalibrationError(
                f"{coeffs.size} distortion coefficients: name the model with "
                "--distortion-model (plumb_bob: k1 k2 p1 p2 [k3]; equidistant: k1 k2 k3 k4; "
                "rational_polynomial: k1 k2 p1 p2 k3 k4 k5 k6)")
        model = _MODEL_BY_COUNT[coeffs.size]
    fx, fy, cx, cy = (float(v) for v in K)
    doc = {"image_width": int(size[0]), "image_height": int(size[1]),
           "camera_matrix": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
           "distortion_model": model, "distortion_coefficients": coeffs.tolist()}
    fields = _ros(doc)
    if T_cam_imu is not None:
        fields["T_cam_imu"] = _orthonormalise(_matrix(T_cam_imu, 4, 4, "T_cam_imu"))
    try:
        return CameraInfo(stamp_ns=stamp_ns, frame_id=frame_id, **fields)
    except ProtocolError as exc:
        raise CalibrationError(f"--K / --size: not a valid camera: {exc}") from None


def add_intrinsics_arguments(parser: argparse.ArgumentParser, *, file_option: bool = True
                             ) -> None:
    """Add ``--camera-info FILE`` (unless ``file_option`` is False), ``--camera-name``,
    ``--K fx fy cx cy``, ``--size W H``, ``--D k1 ...`` and ``--distortion-model``."""
    g = parser.add_argument_group("camera intrinsics (a file, or --K and --size)")
    if file_option:
        g.add_argument("--camera-info", metavar="YAML",
                       help="intrinsics file: ROS camera_info, Kalibr camchain (its T_cam_imu "
                       "and timeshift_cam_imu are applied) or EuRoC sensor.yaml")
        g.add_argument("--camera-name", metavar="NAME", default=None,
                       help="camera of a Kalibr camchain (default cam0)")
    g.add_argument("--K", metavar=("FX", "FY", "CX", "CY"), nargs=4, type=float, default=None,
                   help="pinhole intrinsics in pixels (with --size)")
    g.add_argument("--size", metavar=("W", "H"), nargs=2, type=int, default=None,
                   help="image width and height in pixels (with --K)")
    g.add_argument("--D", metavar="K", nargs="+", type=float, default=None,
                   help="distortion coefficients, ROS order (5: plumb_bob, 8: "
                   "rational_polynomial; 4: say --distortion-model)")
    g.add_argument("--distortion-model", choices=sorted(_ROS_MODELS), default=None,
                   help="model of --D (default: from the number of coefficients)")


def camera_info_from_args(args: argparse.Namespace, *, frame_id: str = "camera"
                          ) -> CameraInfo | None:
    """The CameraInfo of :func:`add_intrinsics_arguments`' options (None: none given).

    Raises CalibrationError for a file that does not load, or options that do
    not go together (``--K`` without ``--size``, ``--K`` with ``--camera-info``).
    """
    path = getattr(args, "camera_info", None)
    K, size = getattr(args, "K", None), getattr(args, "size", None)
    D, model = getattr(args, "D", None), getattr(args, "distortion_model", None)
    if K is None:
        if size is not None or D is not None or model is not None:
            raise CalibrationError("--size / --D / --distortion-model go with --K fx fy cx cy")
        if path is None:
            return None
        return load_camera_info(path, camera=getattr(args, "camera_name", None),
                                frame_id=frame_id)
    if path is not None:
        raise CalibrationError("--K and --camera-info: give the intrinsics one way")
    if size is None:
        raise CalibrationError("--K needs the image size: add --size W H (pixels)")
    return camera_info_from_intrinsics(K, size, D or (), distortion_model=model,
                                       frame_id=frame_id)
