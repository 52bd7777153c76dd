"""Build a vipose recording from a user's own data: frames, intrinsics, meshes,
ground-truth poses, optionally IMU (what ``vipose-import`` runs).

Ground-truth layouts (all give ``T_co``, object -> camera, metres, OpenCV
optical frame):

- **BOP**: ``scene_gt.json`` (image id -> ``[{obj_id, cam_R_m2c (9, row
  major), cam_t_m2c (3, mm)}]``) with ``scene_camera.json`` (image id ->
  ``cam_K``) and the scene's ``rgb/`` folder (``000000.png``: the image id);
  ``scene_gt_info.json``'s ``visib_fract`` when present.
- **R|t text / CSV**: one line per frame, 12 numbers ``r11 r12 r13 t1 r21 r22
  r23 t2 r31 r32 r33 t3`` (a 3x4 ``[R|t]``, row major, KITTI's layout) or 16
  (a 4x4), optionally after one leading frame index; lines in frame order.
- **TUM**: ``stamp tx ty tz qx qy qz qw`` (seconds), each matched to the frame
  nearest in time (within half a frame period); read as the object in the
  camera (``T_co``) or, given the object's pose in the world, as the camera's
  trajectory ``T_wc`` (``T_co = inv(T_wc) @ T_wo``).

Translations in millimetres are scaled by ``pose_scale`` (BOP's are always
mm). The pure parsers here return arrays; :func:`write_recording` is the one
that writes the MCAP file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vipose.protocol import CameraImage, CameraInfo, GroundTruth, ImuBatch
from vipose.protocol.keys import camera_image_key, camera_info_key, gt_key, imu_key
from vipose.protocol.poses import matrix_from_pose, pose_from_matrix

__all__ = [
    "ImportInputError",
    "ImportedObject",
    "match_stamps",
    "read_bop_scene",
    "read_rt_poses",
    "read_tum",
    "rotation_problem",
    "translation_units_problem",
    "write_recording",
]


class ImportInputError(ValueError):
    """Input that cannot be imported (a usage error: the message names the fix)."""


@dataclass
class ImportedObject:
    """One object of the recording.

    Attributes:
        id: key-safe object id.
        glb: its mesh as GLB bytes, in metres.
        T_co: (F, 4, 4) ground truth per frame (NaN where there is none).
        visible: (F,) visible fraction per frame (1.0 where unknown).
    """

    id: str
    glb: bytes
    T_co: np.ndarray
    visible: np.ndarray = field(default_factory=lambda: np.zeros(0))


# ------------------------------------------------------------------ checks


def rotation_problem(R: np.ndarray) -> str | None:
    """Why a 3x3 matrix is not a rotation (to 1e-3); None when it is."""
    R = np.asarray(R, dtype=np.float64)
    if not np.all(np.isfinite(R)):
        return "not finite"
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-3:
        return f"R^T R differs from I by {err:.3g} (not a rotation: transposed or scaled?)"
    if np.linalg.det(R) < 0:
        return "det(R) < 0 (a reflection)"
    return None


def translation_units_problem(T: np.ndarray) -> str | None:
    """Why ground-truth translations (F, 4, 4, metres) look like millimetres; None if not.

    Objects tracked by a camera are centimetres to metres away: a median
    distance over 20 m is almost surely millimetres read as metres.
    """
    t = np.asarray(T, dtype=np.float64)[:, :3, 3]
    d = np.linalg.norm(t[np.all(np.isfinite(t), axis=1)], axis=1)
    if d.size and float(np.median(d)) > 20.0:
        return (f"the ground-truth objects are a median {float(np.median(d)):.4g} m from the "
                "camera: are the translations in millimetres? add --pose-units mm")
    return None


def _orthonormal(R: np.ndarray, where: str) -> np.ndarray:
    problem = rotation_problem(R)
    if problem is not None:
        raise ImportInputError(f"{where}: rotation {problem}")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _pose(R: np.ndarray, t: np.ndarray, where: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _orthonormal(np.asarray(R, dtype=np.float64).reshape(3, 3), where)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


# ------------------------------------------------------------------ parsers


def _numbers(path: Path) -> list[tuple[int, list[float]]]:
    """(line number, numbers) of every data line: ``#`` comments, blank lines and a
    header before the first data line skipped; commas, spaces or tabs between."""
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ImportInputError(f"{path}: cannot read: {exc}") from None
    out: list[tuple[int, list[float]]] = []
    for n, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            out.append((n, [float(x) for x in text.replace(",", " ").split()]))
        except ValueError:
            if out:
                raise ImportInputError(f"{path}:{n}: not numbers: {text[:60]!r}") from None
    if not out:
        raise ImportInputError(f"{path}: no poses in it")
    return out


def read_rt_poses(path: str | Path, scale: float = 1.0) -> np.ndarray:
    """(F, 4, 4) ``T_co`` of an R|t file (module docstring), translations times ``scale``."""
    path = Path(path)
    poses = []
    for n, vals in _numbers(path):
        if len(vals) in (13, 17):
            vals = vals[1:]  # a leading frame index
        if len(vals) == 12:
            M = np.asarray(vals).reshape(3, 4)
        elif len(vals) == 16:
            M = np.asarray(vals).reshape(4, 4)[:3]
        else:
            raise ImportInputError(f"{path}:{n}: {len(vals)} numbers; expected 12 (a 3x4 [R|t], "
                               "row major) or 16 (a 4x4), optionally after a frame index")
        poses.append(_pose(M[:, :3], M[:, 3] * scale, f"{path}:{n}"))
    return np.stack(poses)


def read_tum(path: str | Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(stamps int64 ns, (N, 4, 4) poses) of a TUM trajectory, translations times ``scale``."""
    path = Path(path)
    stamps, poses = [], []
    for n, vals in _numbers(path):
        if len(vals) != 8:
            raise ImportInputError(f"{path}:{n}: {len(vals)} numbers; a TUM line is "
                               "'stamp tx ty tz qx qy qz qw' (stamp in seconds)")
        q = np.asarray(vals[4:8])
        if not 0.9 < float(np.linalg.norm(q)) < 1.1:
            raise ImportInputError(f"{path}:{n}: quaternion of norm {np.linalg.norm(q):.3g}; "
                               "TUM orders it qx qy qz qw")
        stamps.append(int(round(vals[0] * 1e9)))
        poses.append(matrix_from_pose(np.asarray(vals[1:4]) * scale, q / np.linalg.norm(q)))
    st = np.asarray(stamps, dtype=np.int64)
    if np.any(np.diff(st) <= 0):
        raise ImportInputError(f"{path}: stamps must increase strictly")
    return st, np.stack(poses)


def match_stamps(frame_ns: np.ndarray, pose_ns: np.ndarray, tol_ns: int) -> np.ndarray:
    """For each frame stamp, the index of the nearest pose stamp within ``tol_ns``
    (-1: none that close). Both sorted, int64 ns."""
    f = np.asarray(frame_ns, dtype=np.int64)
    p = np.asarray(pose_ns, dtype=np.int64)
    if p.size == 0:
        return np.full(f.shape, -1)
    j = np.clip(np.searchsorted(p, f), 1, max(p.size - 1, 1))
    lo = np.clip(j - 1, 0, p.size - 1)
    hi = np.clip(j, 0, p.size - 1)
    best = np.where(np.abs(p[lo] - f) <= np.abs(p[hi] - f), lo, hi)
    return np.where(np.abs(p[best] - f) <= tol_ns, best, -1)


def read_bop_scene(scene_dir: str | Path, obj_ids: Iterable[int]
                   ) -> tuple[list[int], dict[int, np.ndarray], dict[int, np.ndarray], np.ndarray]:
    """(image ids, obj_id -> (F, 4, 4) T_co in metres, obj_id -> (F,) visible fraction,
    the first image's 3x3 K) of a BOP scene folder, for the objects ``obj_ids``.

    Raises ImportInputError for missing files, ids or an object that appears twice in
    one image (BOP allows it; one track per object id here).
    """
    scene = Path(scene_dir)
    docs = {}
    for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
        f = scene / name
        if not f.is_file():
            if name == "scene_gt_info.json":
                continue
            raise ImportInputError(f"{scene}: no {name} (a BOP scene folder has scene_gt.json, "
                               "scene_camera.json and rgb/)")
        try:
            docs[name] = json.loads(f.read_text(encoding="utf-8-sig"))
        except (OSError, ValueError) as exc:
            raise ImportInputError(f"{f}: not JSON: {exc}") from None
    gt, cam = docs["scene_gt.json"], docs["scene_camera.json"]
    info = docs.get("scene_gt_info.json", {})
    ids = sorted(int(k) for k in gt)
    wanted = list(obj_ids)
    T = {o: np.full((len(ids), 4, 4), np.nan) for o in wanted}
    vis = {o: np.ones(len(ids)) for o in wanted}
    seen: set[int] = set()
    for i, im in enumerate(ids):
        for k, ann in enumerate(gt[str(im)]):
            o = int(ann["obj_id"])
            seen.add(o)
            if o not in T:
                continue
            if np.all(np.isfinite(T[o][i])):
                raise ImportInputError(f"{scene}: object {o} appears twice in image {im}; one "
                                   "instance per object id can be imported")
            T[o][i] = _pose(ann["cam_R_m2c"], np.asarray(ann["cam_t_m2c"]) / 1000.0,
                            f"scene_gt.json image {im} obj {o}")
            extra = info.get(str(im), [])
            if k < len(extra) and "visib_fract" in extra[k]:
                vis[o][i] = float(np.clip(extra[k]["visib_fract"], 0.0, 1.0))
    missing = [o for o in wanted if o not in seen]
    if missing:
        raise ImportInputError(f"{scene}: object id(s) {missing} not in scene_gt.json (it has "
                           f"{sorted(seen)}): name meshes as --object ID=MESH with BOP obj_ids")
    if str(ids[0]) not in cam or "cam_K" not in cam[str(ids[0])]:
        raise ImportInputError(f"{scene}: scene_camera.json has no cam_K for image {ids[0]}")
    K = np.asarray(cam[str(ids[0])]["cam_K"], dtype=np.float64).reshape(3, 3)
    return ids, T, vis, K


# ------------------------------------------------------------------ writing


def mesh_glb(path: str | Path, scale: float, max_extent_m: float = 10.0) -> bytes:
    """The mesh file at ``path`` as GLB bytes in metres (times ``scale``).

    Raises ImportInputError for a file that does not load, or one whose size looks
    like millimetres (naming ``--mesh-scale 0.001``).
    """
    import trimesh

    path = Path(path)
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many kinds for a bad file
        raise ImportInputError(f"{path}: not a mesh trimesh can load ({exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ImportInputError(f"{path}: no triangles in it")
    mesh.apply_scale(float(scale))
    side = float(np.max(mesh.extents))
    if side > max_extent_m:
        raise ImportInputError(f"{path}: the mesh is {side:.4g} m across: is it in millimetres? "
                           "add --mesh-scale 0.001")
    return bytes(mesh.export(file_type="glb"))


def _image_bytes(image: np.ndarray, quality: int) -> bytes:
    import cv2

    ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ImportInputError("JPEG encoding failed")
    return jpg.tobytes()


def write_recording(
    out: str | Path,
    frames: Iterable[tuple[int, np.ndarray]],
    info: CameraInfo,
    objects: list[ImportedObject],
    *,
    rig: str = "rig0",
    prefix: str = "vipose",
    imu: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    jpeg_quality: int = 95,
    metadata: Mapping[str, Any] | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Write the recording: camera info, frames (BGR uint8, JPEG), each object's
    ground truth per frame and GLB attachment, IMU batches (stamps ns, accel,
    gyro, orientation xyzw) in time order. Returns counts."""
    from .recording import RecordingWriter

    frame_id = info.frame_id
    n_frames = n_gt = 0
    imu_i = 0
    batch = 4
    meta = {"generator": "vipose-import", "objects": [o.id for o in objects], "rigs": [rig]}
    meta.update(metadata or {})

    def write_imu_until(w: Any, stamp: int | None) -> None:
        nonlocal imu_i
        if imu is None:
            return
        st, acc, gyr, ori = imu
        while imu_i < len(st) and (stamp is None or st[imu_i] <= stamp):
            j = imu_i + batch
            if stamp is not None:
                j = min(j, int(np.searchsorted(st, stamp, side="right")))
            sl = slice(imu_i, max(j, imu_i + 1))
            w.write(imu_key(rig, prefix=prefix),
                    ImuBatch(frame_id=f"{rig}_imu", stamp_ns=st[sl], accel=acc[sl],
                             gyro=gyr[sl], orientation=ori[sl]))
            imu_i = sl.stop

    with RecordingWriter(out, metadata=meta) as w:
        for o in objects:
            w.add_attachment(f"objects/{o.id}.glb", o.glb, "model/gltf-binary")
        first = True
        for i, (stamp, image) in enumerate(frames):
            if first:
                stamp0 = int(stamp) if imu is None else min(int(stamp), int(imu[0][0]))
                w.write(camera_info_key(rig, prefix=prefix),
                        CameraInfo(stamp_ns=stamp0, frame_id=frame_id, width=info.width,
                                   height=info.height, K=info.K,
                                   distortion_model=info.distortion_model, D=info.D,
                                   T_cam_imu=info.T_cam_imu))
                first = False
            h, wd = image.shape[:2]
            if (wd, h) != (info.width, info.height):
                raise ImportInputError(f"frame {i} is {wd}x{h} but the intrinsics say "
                                   f"{info.width}x{info.height}: give the camera's own size")
            write_imu_until(w, int(stamp))
            w.write(camera_image_key(rig, prefix=prefix),
                    CameraImage(stamp_ns=int(stamp), frame_id=frame_id, encoding="jpeg",
                                width=wd, height=h, data=_image_bytes(image, jpeg_quality)))
            for o in objects:
                if i < len(o.T_co) and np.all(np.isfinite(o.T_co[i])):
                    pos, quat = pose_from_matrix(o.T_co[i])
                    vf = float(o.visible[i]) if i < len(o.visible) else 1.0
                    w.write(gt_key(rig, o.id, prefix=prefix),
                            GroundTruth(rig=rig, object=o.id, stamp_ns=int(stamp),
                                        frame_id=frame_id, position=pos, orientation=quat,
                                        visible_fraction=vf if math.isfinite(vf) else 1.0))
                    n_gt += 1
            n_frames += 1
            if progress:
                progress(n_frames)
        if first:
            raise ImportInputError("no frames to import")
        write_imu_until(w, None)
    return {"frames": n_frames, "ground_truth": n_gt,
            "imu_samples": 0 if imu is None else int(len(imu[0])),
            "objects": [o.id for o in objects]}
