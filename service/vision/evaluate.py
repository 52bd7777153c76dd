"""Offline evaluation, the paper's protocol, on the service's tracking code path.

Every object of a sequence starts from its ground-truth pose at the first frame
and is tracked through every later frame with :class:`.tracker.Tracker`. When
the paper's loss criterion fires (mean predicted motion over the last 10
frames above 10 deg or 1 cm), the frame's estimate is scored as it is, the
object is re-initialised from that frame's ground truth, and a re-init is
counted.

Methods, run on the same frames:

- ``vipose``: the network with the IMU window (fused head).
- ``visual``: the same network without IMU (the stage-1 visual head).
- ``imu``: IMU-only propagation: the object is assumed static in the world and
  the rig's gyro-integrated rotation between frames is applied
  (:mod:`.imu_propagation`); no network, no rendering.
- ``constant``: the initial pose is kept (a floor: it never fires the loss
  criterion, so it is never re-initialised).

Scores: ADD and ADD-S per object-frame, AUC up to 10 cm the YCB-Video way, per
object and pooled, also by visible fraction (>75%, 25-75%, <25%), re-init
counts, and speed (tracking time per object-frame: crop + render + network +
update; image decoding is reported apart).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field

import numpy as np

from . import imu_window as imuw
from .geometry import relative_label
from .imu_propagation import integrate_gyro, propagate_pose
from .metrics import add_error, adds_error, auc
from .renderer import Renderer
from .sequence import Sequence
from .tracker import Predictor, StepTimings, Tracker, TrackerConfig, TrackStatus

__all__ = ["METHODS", "MethodResult", "ObjectScores", "VISIBILITY_BINS", "evaluate",
           "summarize"]

METHODS = ("vipose", "visual", "imu", "constant")
VISIBILITY_BINS = {">75%": (0.75, 1.01), "25-75%": (0.25, 0.75), "<25%": (-0.01, 0.25)}


@dataclass
class ObjectScores:
    """Per-frame errors (m) of one object in one sequence; frames without GT skipped."""

    add: list[float] = field(default_factory=list)
    adds: list[float] = field(default_factory=list)
    visible: list[float] = field(default_factory=list)
    reinits: int = 0
    poses: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> estimate (drawing)


@dataclass
class MethodResult:
    """One method over one or more sequences."""

    method: str
    objects: dict[str, ObjectScores] = field(default_factory=dict)
    timings: StepTimings = field(default_factory=StepTimings)
    object_frames: int = 0
    decode_s: float = 0.0
    frames: int = 0
    reduced_frames: int = 0  # frames decoded at 1/2 or 1/4 size (crops allowed it)


def evaluate(
    sequences: Seq[Sequence],
    methods: Seq[str],
    predictors: dict[str, Predictor],
    renderer: Renderer,
    config: TrackerConfig | None = None,
    imu_len: int = 200,
    progress: Callable[[int], None] | None = None,
    keep_poses: bool = False,
) -> dict[str, MethodResult]:
    """Run ``methods`` on every sequence. ``predictors`` maps ``vipose`` / ``visual``
    to the network callables those methods need."""
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {METHODS}")
        if m in ("vipose", "visual") and m not in predictors:
            raise ValueError(f"method {m!r} needs a predictor")
    results = {m: MethodResult(m) for m in methods}
    for seq in sequences:
        samples6 = imuw.gravity_aligned(seq.imu_accel, seq.imu_gyro, seq.imu_orientation)
        for m in methods:
            _run(seq, m, predictors.get(m), renderer, config, samples6, imu_len,
                 results[m], progress, keep_poses)
    return results


def _run(seq: Sequence, method: str, predict: Predictor | None, renderer: Renderer,
         config: TrackerConfig | None, samples6: np.ndarray, imu_len: int, res: MethodResult,
         progress: Callable[[int], None] | None, keep_poses: bool) -> None:
    noop: Predictor = lambda a, b, c: np.zeros((len(a), 6))  # noqa: E731
    tracker = Tracker(predict or noop, renderer, seq.intr, config)
    ids = list(seq.models)
    for oid in ids:
        key = f"{seq.name}/{oid}"
        res.objects.setdefault(key, ObjectScores())
    started: set[str] = set()
    for f in range(seq.n_frames):
        stamp = int(seq.frame_stamps[f])
        # objects without a pose yet start from their ground truth
        for oid in ids:
            T_gt = seq.gt[oid][f]
            if oid not in started and np.all(np.isfinite(T_gt)):
                tracker.init(oid, seq.models[oid], T_gt, stamp)
                started.add(oid)
        active = [o for o in ids if o in started and tracker.tracks[o].stamp_ns < stamp]
        need_image = method in ("vipose", "visual")
        image, scale = None, 1
        if need_image:
            # as the service: at 1/2 or 1/4 size when every crop allows
            scale = tracker.decode_reduction(seq.frame_encoding, active) if active else 1
            t0 = time.perf_counter()
            image = seq.image(f, reduced=scale)
            res.decode_s += time.perf_counter() - t0
            res.reduced_frames += scale > 1
        if active:
            if method in ("vipose", "visual"):
                win = None
                if method == "vipose":
                    # causal: only samples stamped at or before the frame, as live
                    n = int(np.searchsorted(seq.imu_stamps, stamp, side="right"))
                    win, _ = imuw.imu_window(seq.imu_stamps[:n], samples6[:n], stamp, imu_len)
                tm = tracker.step(image, stamp, win, objects=active, image_scale=scale)
            else:
                tm = _step_without_network(tracker, seq, method, active, stamp)
            for k in ("crop_s", "render_s", "network_s", "update_s"):
                setattr(res.timings, k, getattr(res.timings, k) + getattr(tm, k))
            res.object_frames += len(active)
        res.frames += 1
        for oid in ids:
            if oid not in started:
                continue
            tr = tracker.tracks[oid]
            T_gt = seq.gt[oid][f]
            sc = res.objects[f"{seq.name}/{oid}"]
            if not np.all(np.isfinite(T_gt)):
                continue
            pts = seq.models[oid].points
            if oid in active:  # the first (ground-truth) frame of an object is not scored
                sc.add.append(add_error(pts, T_gt, tr.T_co))
                sc.adds.append(adds_error(pts, T_gt, tr.T_co))
                sc.visible.append(float(seq.visible[oid][f]))
                if keep_poses:
                    sc.poses[f] = tr.T_co.copy()
            if tr.status is TrackStatus.LOST:
                sc.reinits += 1
                tracker.init(oid, seq.models[oid], T_gt, stamp)
        if progress:
            progress(1)


def _step_without_network(tracker: Tracker, seq: Sequence, method: str, active: list[str],
                          stamp: int) -> StepTimings:
    """The IMU-only and constant-pose baselines, through the tracker's update and
    loss criterion so that they are judged by the same rule."""
    tm = StepTimings()
    t0 = time.perf_counter()
    for oid in active:
        tr = tracker.tracks[oid]
        if method == "imu":
            R = integrate_gyro(seq.imu_stamps, seq.imu_gyro, tr.stamp_ns, stamp)
            T_new = propagate_pose(tr.T_co, seq.T_cam_imu, R)
            delta = relative_label(tr.T_co, T_new)
        else:
            delta = np.zeros(6)
        tracker._update(tr, delta, stamp)
    tm.update_s = time.perf_counter() - t0
    return tm


def summarize(results: dict[str, MethodResult]) -> dict[str, dict]:
    """Table-I style figures per method: per object and pooled ADD / ADD-S AUC
    (0-100), by visible fraction, re-inits, fps. JSON-able."""
    out: dict[str, dict] = {}
    for m, r in results.items():
        per_obj = {}
        all_add, all_adds, all_vis = [], [], []
        for key, sc in r.objects.items():
            per_obj[key] = {"add_auc": auc(sc.add), "adds_auc": auc(sc.adds),
                            "reinits": sc.reinits, "frames": len(sc.add),
                            "mean_add_m": float(np.mean(sc.add)) if sc.add else None}
            all_add += sc.add
            all_adds += sc.adds
            all_vis += sc.visible
        add, adds, vis = np.array(all_add), np.array(all_adds), np.array(all_vis)
        by_vis = {}
        for name, (lo, hi) in VISIBILITY_BINS.items():
            sel = (vis > lo) & (vis <= hi) if len(vis) else np.zeros(0, bool)
            by_vis[name] = {"add_auc": auc(add[sel]) if sel.any() else None,
                            "adds_auc": auc(adds[sel]) if sel.any() else None,
                            "frames": int(sel.sum())}
        track_s = r.timings.total()
        out[m] = {
            "objects": per_obj,
            "pooled": {"add_auc": auc(add), "adds_auc": auc(adds),
                       "reinits": int(sum(sc.reinits for sc in r.objects.values())),
                       "frames": len(add)},
            "by_visibility": by_vis,
            "fps": (r.object_frames / track_s) if track_s > 0 else None,
            "ms_per_object_frame": {k: 1e3 * getattr(r.timings, k) / max(r.object_frames, 1)
                                    for k in ("crop_s", "render_s", "network_s", "update_s")},
            "decode_ms_per_frame": 1e3 * r.decode_s / max(r.frames, 1),
            "reduced_decode_frames": r.reduced_frames,
        }
    return out
