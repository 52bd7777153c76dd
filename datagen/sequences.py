"""Load a recording into a :class:`vipose.service.vision.sequence.Sequence`.

The bridge between the recording format (vipose.replay) and the offline tools
(training on recorded pairs, evaluation), which take in-memory sequences and
never read files themselves.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vipose.protocol.keys import KeyKind, parse_key
from vipose.replay.recording import RecordingError, RecordingReader
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.meshes import load_mesh
from vipose.service.vision.sequence import Sequence

__all__ = ["load_sequence", "load_sequences"]


def load_sequence(path: str | Path, rig: str | None = None, prefix: str = "vipose",
                  face_budget: int = 4000) -> Sequence:
    """One rig of a vipose recording (the only rig, or ``rig``), fully in memory
    (JPEG bytes stay encoded; about 60 kB per frame).

    Lens distortion in the camera info is kept in ``intr`` (frames are undistorted
    as they are decoded); a recording without IMU has empty IMU arrays.
    Raises RecordingError for files without frames, camera info, ground truth or
    meshes.
    """
    path = Path(path)
    with RecordingReader(path, prefix=prefix) as r:
        rigs = r.rigs()
        if rig is None:
            if len(rigs) != 1:
                raise RecordingError(f"{path}: {len(rigs)} rigs ({', '.join(rigs)}): pick one")
            rig = rigs[0]
        elif rig not in rigs:
            raise RecordingError(f"{path}: no rig {rig!r} (has {', '.join(rigs) or 'none'})")
        info = None
        frames: list[bytes] = []
        stamps: list[int] = []
        encoding = None
        imu = []
        gt_raw: dict[str, dict[int, tuple[np.ndarray, float]]] = {}
        for m in r.messages():
            try:
                p = parse_key(m.key, prefix=prefix)
            except ValueError:
                continue
            if p.rig != rig:
                continue
            if p.kind is KeyKind.CAMERA_INFO and info is None:
                info = m.decode()
            elif p.kind is KeyKind.CAMERA_IMAGE:
                img = m.decode()
                frames.append(bytes(img.data))
                stamps.append(img.stamp_ns)
                encoding = img.encoding
            elif p.kind is KeyKind.IMU:
                imu.append(m.decode())
            elif p.kind is KeyKind.GT:
                g = m.decode()
                gt_raw.setdefault(g.object, {})[g.stamp_ns] = (g.matrix(), g.visible_fraction)
        attachments = r.attachments()
        meta = r.metadata()
    if info is None or not frames:
        raise RecordingError(f"{path}: rig {rig!r} needs camera info and frames")
    if not gt_raw:
        raise RecordingError(
            f"{path}: rig {rig!r} has no ground truth (<prefix>/{rig}/objects/<obj>/gt): "
            "nothing to score against. A live capture (vipose-record) has none unless the "
            "replay sent it; build a recording with ground truth from frames and a poses "
            "file with vipose-import")
    order = np.argsort(np.array(stamps), kind="stable")
    frame_stamps = np.array(stamps, dtype=np.int64)[order]
    frames = [frames[i] for i in order]
    # a recording without IMU (a camera alone) gives empty IMU arrays
    st = np.concatenate([b.stamp_ns for b in imu] or [np.zeros(0, np.int64)])
    o = np.argsort(st, kind="stable")
    acc = np.concatenate([b.accel for b in imu] or [np.zeros((0, 3))])[o]
    gyr = np.concatenate([b.gyro for b in imu] or [np.zeros((0, 3))])[o]
    ori = np.concatenate([b.orientation for b in imu] or [np.zeros((0, 4))])[o]
    st = st[o]
    keep = np.concatenate([[True], np.diff(st) > 0])[:len(st)]  # drop duplicated samples
    models, gt, vis = {}, {}, {}
    for oid, per in gt_raw.items():
        glb = attachments.get(f"objects/{oid}.glb")
        if glb is None:
            raise RecordingError(f"{path}: object {oid!r} has ground truth but no mesh "
                                 f"attachment objects/{oid}.glb")
        models[oid] = load_mesh(glb, file_type="glb", name=oid, face_budget=face_budget)
        T = np.full((len(frame_stamps), 4, 4), np.nan)
        v = np.zeros(len(frame_stamps))
        for i, s in enumerate(frame_stamps):
            if int(s) in per:
                T[i], v[i] = per[int(s)]
        gt[oid], vis[oid] = T, v
    return Sequence(
        name=path.stem, intr=Intrinsics.from_camera_info(info),  # distortion included
        T_cam_imu=None if info.T_cam_imu is None else np.array(info.T_cam_imu),
        frame_stamps=frame_stamps, frames=frames, frame_encoding=encoding or "jpeg",
        imu_stamps=st[keep], imu_accel=acc[keep], imu_gyro=gyr[keep],
        imu_orientation=ori[keep], models=models, gt=gt, visible=vis,
        meta={k: dict(v) for k, v in meta.items()},
    )


def load_sequences(paths: list[str | Path], prefix: str = "vipose") -> list[Sequence]:
    """Every rig of every recording."""
    out = []
    for p in paths:
        with RecordingReader(p, prefix=prefix) as r:
            rigs = r.rigs()
        for rig in rigs:
            seq = load_sequence(p, rig, prefix)
            if len(rigs) > 1:
                seq.name = f"{seq.name}:{rig}"
            out.append(seq)
    return out
