"""Offline evaluation on the service's tracking code path, two protocols.

Every object of a sequence starts from its ground-truth pose at its first frame
and is tracked through every later frame with :class:`~vipose.service.vision.tracker.Tracker`:

- ``tracking`` protocol (the headline): never reset. What a user without ground
  truth gets: an object the loss criterion declares lost keeps its last pose
  (as in the service) and is scored with it to the end.
- ``paper`` protocol: when the loss criterion fires, the frame's estimate is
  scored as it is, the object is re-initialised from that frame's ground truth,
  and a re-init is counted (reported per 1,000 object-frames too: an AUC with
  frequent resets says little about tracking).

Methods, run on the same frames (:data:`METHODS`; a *head* is a network
predictor, ``fused`` with the IMU window or ``visual`` without):

- ``vipose``: what the service runs by default on a rig with an IMU
  (:data:`DEFAULT_METHOD`); on a recording without IMU, what it runs on a
  camera-only rig: the visual head, no prior.
- ``fused``: the paper's VIPose: fused head, started from the previous estimate.
- ``fused+prior``: fused head, started from the gyro prior.
- ``visual+prior``: visual head, started from the gyro prior.
- ``visual``: visual head from the previous estimate (the visual-only model).
- ``prior``: the gyro prior alone (orientation turned by the measured camera
  rotation, position kept in the camera frame), no network.
- ``imu``: the object rotated about the camera by the gyro (static world, rig
  turning in place), no network.
- ``constant``: the initial pose is kept (a floor).

Scores: ADD and ADD-S per object-frame, AUC up to 10 cm the YCB-Video way, per
object and pooled, also by visible fraction (>75%, 25-75%, <25%), re-inits,
loss declarations judged against ground truth (false: declared lost while the
estimate was within :data:`FALSE_LOSS_M` ADD-S; missed: object-frames reported
tracking with ADD-S above :data:`MISSED_LOSS_M`), recoveries (a lost track back
to tracking by itself, :class:`~vipose.service.vision.tracker.TrackerConfig`
``recover_s``), and speed (tracking time per object-frame: crop + render +
network + update; decoding reported apart).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field

import numpy as np

from vipose.service.vision import imu_window as imuw
from vipose.service.vision.geometry import relative_label
from vipose.service.vision.imu_propagation import (
    DEFAULT_FUSED_HEAD,
    DEFAULT_GYRO_PRIOR,
    gyro_camera_rotation,
    integrate_gyro,
    propagate_pose,
)
from vipose.service.vision.renderer import Renderer
from vipose.service.vision.sequence import Sequence
from vipose.service.vision.tracker import (
    CameraRotation,
    Predictor,
    StepTimings,
    Tracker,
    TrackerConfig,
    TrackStatus,
)
from vipose.service.vision.translation_filter import imu_camera_translation

from .metrics import add_error, adds_error, auc

__all__ = ["DEFAULT_METHOD", "FALSE_LOSS_M", "METHODS", "MISSED_LOSS_M", "PROTOCOLS",
           "MethodResult", "MethodSpec", "ObjectScores", "VISIBILITY_BINS", "evaluate",
           "method_spec", "summarize"]


@dataclass(frozen=True)
class MethodSpec:
    """How a method tracks: ``head`` (``fused``, ``visual`` or None: no network),
    ``prior`` (start each step from the gyro prior), ``baseline`` (``imu`` or
    ``constant`` for the network-free baselines)."""

    head: str | None
    prior: bool = False
    baseline: str | None = None

    @property
    def needs_imu(self) -> bool:
        """Whether the method reads the IMU (a camera-only recording cannot run it)."""
        return self.head == "fused" or self.prior or self.baseline == "imu"


#: The service's default on a rig with an IMU: the fused head when
#: ``models.use_imu`` is on by default, else the visual head; from the gyro prior
#: when ``tracking.gyro_prior`` is on by default.
DEFAULT_METHOD = MethodSpec("fused" if DEFAULT_FUSED_HEAD else "visual",
                            prior=DEFAULT_GYRO_PRIOR)
#: The service on a camera-only rig: the visual head, no prior.
CAMERA_ONLY_METHOD = MethodSpec("visual")

METHODS: dict[str, MethodSpec] = {
    "vipose": DEFAULT_METHOD,
    "fused": MethodSpec("fused"),
    "fused+prior": MethodSpec("fused", prior=True),
    "visual+prior": MethodSpec("visual", prior=True),
    "visual": MethodSpec("visual"),
    "prior": MethodSpec(None, prior=True),
    "imu": MethodSpec(None, baseline="imu"),
    "constant": MethodSpec(None, baseline="constant"),
}
PROTOCOLS = ("tracking", "paper")
VISIBILITY_BINS = {">75%": (0.75, 1.01), "25-75%": (0.25, 0.75), "<25%": (-0.01, 0.25)}
#: A loss declared while the estimate was this close (ADD-S, m) is a false loss.
FALSE_LOSS_M = 0.02
#: An object-frame reported *tracking* this far off (ADD-S, m) is a missed loss.
MISSED_LOSS_M = 0.10


def method_spec(method: str, has_imu: bool = True) -> MethodSpec:
    """The :class:`MethodSpec` of ``method`` on a sequence with or without IMU
    (``vipose`` falls back to the camera-only method); ValueError if unknown."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {tuple(METHODS)}")
    if method == "vipose" and not has_imu:
        return CAMERA_ONLY_METHOD
    return METHODS[method]


@dataclass
class ObjectScores:
    """Per-frame errors (m) of one object in one sequence; frames without GT skipped."""

    add: list[float] = field(default_factory=list)
    adds: list[float] = field(default_factory=list)
    visible: list[float] = field(default_factory=list)
    tracking: list[bool] = field(default_factory=list)  # reported status was tracking
    reinits: int = 0
    losses: int = 0  # loss declarations
    recoveries: int = 0  # lost tracks that came back by themselves (tracker.recover_s)
    false_losses: int = 0  # ... while the estimate was within FALSE_LOSS_M
    poses: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> estimate (drawing)


@dataclass
class MethodResult:
    """One method under one protocol over one or more sequences."""

    method: str
    protocol: str = "paper"
    objects: dict[str, ObjectScores] = field(default_factory=dict)
    timings: StepTimings = field(default_factory=StepTimings)
    object_frames: int = 0
    decode_s: float = 0.0
    frames: int = 0
    reduced_frames: int = 0  # frames decoded at 1/2 or 1/4 size (crops allowed it)
    camera_only: list[str] = field(default_factory=list)  # sequences run without IMU
    skipped: list[str] = field(default_factory=list)  # sequences the method cannot run


def evaluate(
    sequences: Seq[Sequence],
    methods: Seq[str],
    predictors: dict[str, Predictor],
    renderer: Renderer,
    config: TrackerConfig | None = None,
    imu_len: int = 200,
    progress: Callable[[int], None] | None = None,
    keep_poses: bool = False,
    protocol: str = "paper",
) -> dict[str, MethodResult]:
    """Run ``methods`` on every sequence under ``protocol`` (:data:`PROTOCOLS`).
    ``predictors`` maps the heads the methods need (``fused``, ``visual``) to
    network callables. A method that needs the IMU is skipped on a sequence
    without one (``vipose`` runs the camera-only method there instead)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose from {PROTOCOLS}")
    imu_cases = {len(seq.imu_stamps) > 0 for seq in sequences}
    for m in methods:
        for has_imu in imu_cases or {True}:
            head = method_spec(m, has_imu).head
            if head is not None and head not in predictors:
                raise ValueError(f"method {m!r} needs a {head!r} predictor")
    results = {m: MethodResult(m, protocol) for m in methods}
    for seq in sequences:
        has_imu = len(seq.imu_stamps) > 0
        samples6 = (imuw.gravity_aligned(seq.imu_accel, seq.imu_gyro, seq.imu_orientation)
                    if has_imu else np.zeros((0, 6), np.float32))
        for m in methods:
            spec = method_spec(m, has_imu)
            if spec.needs_imu and not has_imu:
                results[m].skipped.append(seq.name)
                if progress:
                    progress(seq.n_frames)
                continue
            if not has_imu:
                results[m].camera_only.append(seq.name)
            _run(seq, spec, predictors.get(spec.head or ""), renderer, config, samples6,
                 imu_len, results[m], progress, keep_poses)
    return results


def _run(seq: Sequence, spec: MethodSpec, predict: Predictor | None, renderer: Renderer,
         config: TrackerConfig | None, samples6: np.ndarray, imu_len: int, res: MethodResult,
         progress: Callable[[int], None] | None, keep_poses: bool) -> None:
    noop: Predictor = lambda a, b, c: np.zeros((len(a), 6))  # noqa: E731
    tracker = Tracker(predict or noop, renderer, seq.intr, config)
    # offline the gyro between two frames is always there by the later one
    rotation = gyro_camera_rotation(seq.imu_stamps, seq.imu_gyro, seq.T_cam_imu) \
        if spec.prior else None
    translation = None
    if spec.prior and config is not None and config.translation_filter is not None:
        q = np.asarray(seq.imu_orientation, np.float64)
        translation = imu_camera_translation(
            seq.imu_stamps, samples6, q / np.linalg.norm(q, axis=1, keepdims=True),
            seq.T_cam_imu)
    ids = list(seq.models)
    for oid in ids:
        res.objects.setdefault(f"{seq.name}/{oid}", ObjectScores())
    started: set[str] = set()
    for f in range(seq.n_frames):
        stamp = int(seq.frame_stamps[f])
        # objects without a pose yet start from their ground truth
        for oid in ids:
            T_gt = seq.gt[oid][f]
            if oid not in started and np.all(np.isfinite(T_gt)):
                tracker.init(oid, seq.models[oid], T_gt, stamp)
                started.add(oid)
        active = [o for o in ids if o in started and tracker.steppable(tracker.tracks[o], stamp)]
        was_tracking = {o: tracker.tracks[o].status is TrackStatus.TRACKING for o in started}
        image, scale = None, 1
        if spec.head is not None:
            # as the service: at 1/2 or 1/4 size when every crop allows
            scale = tracker.decode_reduction(seq.frame_encoding, active) if active else 1
            t0 = time.perf_counter()
            image = seq.image(f, reduced=scale)
            res.decode_s += time.perf_counter() - t0
            res.reduced_frames += scale > 1
        if active:
            if spec.head is not None:
                win = None
                if spec.head == "fused":
                    # causal: only samples stamped at or before the frame, as live
                    n = int(np.searchsorted(seq.imu_stamps, stamp, side="right"))
                    win, _ = imuw.imu_window(seq.imu_stamps[:n], samples6[:n], stamp, imu_len)
                tm = tracker.step(image, stamp, win, objects=active, image_scale=scale,
                                  camera_rotation=rotation, camera_translation=translation)
            else:
                tm = _step_without_network(tracker, seq, spec, active, stamp, rotation)
            for k in ("crop_s", "render_s", "network_s", "update_s"):
                setattr(res.timings, k, getattr(res.timings, k) + getattr(tm, k))
            res.object_frames += len(active)
        res.frames += 1
        for oid in ids:
            if oid not in started:
                continue
            tr = tracker.tracks[oid]
            if tr.status is TrackStatus.TRACKING and was_tracking.get(oid) is False:
                res.objects[f"{seq.name}/{oid}"].recoveries += 1
            T_gt = seq.gt[oid][f]
            sc = res.objects[f"{seq.name}/{oid}"]
            if not np.all(np.isfinite(T_gt)):
                continue
            pts = seq.models[oid].points
            scored = oid in active or (res.protocol == "tracking" and tr.stamp_ns < stamp)
            if scored:  # the first (ground-truth) frame of an object is not scored
                sc.add.append(add_error(pts, T_gt, tr.T_co))
                sc.adds.append(adds_error(pts, T_gt, tr.T_co))
                sc.visible.append(float(seq.visible[oid][f]))
                sc.tracking.append(tr.status is TrackStatus.TRACKING)
                if keep_poses:
                    sc.poses[f] = tr.T_co.copy()
            if tr.status is TrackStatus.LOST and was_tracking.get(oid, False):
                sc.losses += 1
                if scored and sc.adds[-1] <= FALSE_LOSS_M:
                    sc.false_losses += 1
                if res.protocol == "paper":
                    sc.reinits += 1
                    tracker.init(oid, seq.models[oid], T_gt, stamp)
        if progress:
            progress(1)


def _step_without_network(tracker: Tracker, seq: Sequence, spec: MethodSpec, active: list[str],
                          stamp: int, rotation: CameraRotation | None) -> StepTimings:
    """The network-free methods, through the tracker's update and loss criterion so
    that they are judged by the same rule (the prior alone predicts no residual)."""
    tm = StepTimings()
    t0 = time.perf_counter()
    tracker._observe_stamp(stamp)
    for oid in active:
        tr = tracker.tracks[oid]
        if spec.baseline == "imu":
            R = integrate_gyro(seq.imu_stamps, seq.imu_gyro, tr.stamp_ns, stamp)
            delta = relative_label(tr.T_co, propagate_pose(tr.T_co, seq.T_cam_imu, R))
            tracker._update(tr, delta, stamp)
        elif rotation is not None:  # the gyro prior alone: judged on its own motion
            T_new = tracker.start_pose(tr, stamp, rotation)
            tracker._update(tr, relative_label(tr.T_co, T_new), stamp)
        else:
            tracker._update(tr, np.zeros(6), stamp)
    tm.update_s = time.perf_counter() - t0
    return tm


def summarize(results: dict[str, MethodResult]) -> dict[str, dict]:
    """Table-I style figures per method: per object and pooled ADD / ADD-S AUC
    (0-100), by visible fraction, re-inits (and per 1,000 object-frames), loss
    declarations against ground truth, fps. JSON-able."""
    out: dict[str, dict] = {}
    for m, r in results.items():
        per_obj = {}
        all_add, all_adds, all_vis, all_trk = [], [], [], []
        for key, sc in r.objects.items():
            if not sc.add:
                continue
            per_obj[key] = {"add_auc": auc(sc.add), "adds_auc": auc(sc.adds),
                            "reinits": sc.reinits, "losses": sc.losses, "frames": len(sc.add),
                            "mean_add_m": float(np.mean(sc.add))}
            all_add += sc.add
            all_adds += sc.adds
            all_vis += sc.visible
            all_trk += sc.tracking
        add, adds, vis = np.array(all_add), np.array(all_adds), np.array(all_vis)
        trk = np.array(all_trk, bool)
        by_vis = {}
        for name, (lo, hi) in VISIBILITY_BINS.items():
            sel = (vis > lo) & (vis <= hi) if len(vis) else np.zeros(0, bool)
            by_vis[name] = {"add_auc": auc(add[sel]) if sel.any() else None,
                            "adds_auc": auc(adds[sel]) if sel.any() else None,
                            "frames": int(sel.sum())}
        track_s = r.timings.total()
        reinits = int(sum(sc.reinits for sc in r.objects.values()))
        losses = int(sum(sc.losses for sc in r.objects.values()))
        frames = len(add)
        out[m] = {
            "protocol": r.protocol,
            "objects": per_obj,
            "pooled": {"add_auc": auc(add), "adds_auc": auc(adds), "reinits": reinits,
                       "reinits_per_1000": 1000.0 * reinits / frames if frames else None,
                       "frames": frames},
            "losses": {"declared": losses,
                       "recovered": int(sum(sc.recoveries for sc in r.objects.values())),
                       "false": int(sum(sc.false_losses for sc in r.objects.values())),
                       "missed_frames": int(np.sum(trk & (adds > MISSED_LOSS_M))),
                       "lost_frames": int(np.sum(~trk)),
                       "false_within_m": FALSE_LOSS_M, "missed_beyond_m": MISSED_LOSS_M},
            "by_visibility": by_vis,
            "fps": (r.object_frames / track_s) if track_s > 0 else None,
            "ms_per_object_frame": {k: 1e3 * getattr(r.timings, k) / max(r.object_frames, 1)
                                    for k in ("crop_s", "render_s", "network_s", "update_s")},
            "decode_ms_per_frame": 1e3 * r.decode_s / max(r.frames, 1),
            "reduced_decode_frames": r.reduced_frames,
            "camera_only": list(r.camera_only),
            "skipped": list(r.skipped),
        }
    return out
