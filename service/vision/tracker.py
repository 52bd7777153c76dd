"""The VIPose tracking step, shared by the service, the evaluator and the benchmarks.

For each new frame I_t and each tracked object (pose xi_{t-1}):

0. the start pose: xi_{t-1}, or with a gyro (beyond the paper) the *prior*
   xi^-_t: xi_{t-1} with its orientation turned by the camera rotation the gyro
   measured between the two stamps, its position kept in the camera frame
   (:func:`imu_propagation.rotation_prior`);
1. box = the paper's enlarged box of the start pose (lambda = 1.4, image aspect);
2. crop I_t with it, resampled to the network size (e.g. 120 x 160);
3. render the object at the start pose straight into the same window at the same
   size (the crop's intrinsics: no full-size render, no second crop), black
   background; all objects' renders in one :meth:`Renderer.render_crops` call;
4. one batched network pass over every object of the frame (with the IMU window
   ending at the frame's stamp, one for the whole rig, so the inertial branch
   runs once; or without it for the visual-only model);
5. xi_t = Delta (x) start pose (:func:`geometry.apply_relative`): the network
   predicts the residual from where the gyro already put the object (from the
   prior, a network with a visibility head gates that residual by how much of
   the object it sees, ``visibility_gate``: beyond the paper); with
   ``iterations`` > 1 (beyond the paper) the object is rendered again at xi_t
   and the visual head's correction composed on top, each pass;
6. the paper's loss criterion: the mean predicted relative pose over the last
   ``loss_window`` frames above 10 deg or 1 cm -> the object is *lost* (see 7
   for what follows). It is judged per camera period, the
   median interval between the frames this tracker has stepped (from their
   stamps, so a 5 Hz and a 50 Hz stream are judged alike): a prediction across
   skipped frames is divided by the periods it spans. With the prior, what is
   judged is the residual: the correction vision had to make beyond the gyro.
7. recovery (beyond the paper): a track the criterion declared lost is still
   stepped (from the prior) for ``recover_s`` seconds; ``loss_window`` frames in
   a row that pass the criterion again bring it back to *tracking* (counted in
   ``Track.recoveries``). After ``recover_s`` it holds its last pose until it is
   initialised again. ``recover_s = 0`` is the paper's behaviour.

Rendering the previous *estimate* (not the previous frame) is the method's
point: drift does not compound through mismatched observations.

The network is any ``predict(img_t, img_r, imu) -> (B, 6)`` callable (see
:mod:`.refiner`), so baselines and tests plug in here too; one that also
predicts visibility sets ``last_visibility`` ((B,) visible shares) on itself.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from .camera import (
    PAPER_LAMBDA,
    CropBox,
    Intrinsics,
    crop_image,
    crop_intrinsics,
    decode_reduction,
    enlarged_box,
)
from .geometry import apply_relative, mean_motion, relative_label
from .imu_propagation import (
    DEFAULT_PRIOR_MAX_STEP,
    DEFAULT_PRIOR_ROTATION_GAIN,
    DEFAULT_PRIOR_TRANSLATION_GAIN,
    DEFAULT_PRIOR_VELOCITY,
    DEFAULT_VISIBILITY_GATE,
    rotation_prior,
)
from .meshes import ObjectModel
from .renderer import Light, Renderer
from .translation_filter import (
    DEFAULT_FILTER,
    CameraTranslation,
    FilterState,
    TranslationFilter,
    filter_init,
    filter_predict,
    filter_update,
    in_view_velocity,
)

__all__ = ["DEFAULT_LOSS_MIN_FRAMES", "VELOCITY_MAX_PERIODS", "VELOCITY_SMOOTHING",
           "CameraRotation", "Predictor", "StepTimings", "Track", "TrackStatus", "Tracker",
           "TrackerConfig", "clamp_step", "frame_decode_reduction", "prior_gain",
           "prior_settings", "smoothed_velocity", "velocity_step", "visibility_share"]

#: img_t (B,H,W,3) uint8 RGB, img_r (B,H,W,3) uint8, imu (1,6,K) float32 (the rig's
#: window, shared by all B objects) or None -> (B, 6) float64 relative poses
#: [t (m), w (rad)].
Predictor = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]

#: (t0_ns, t1_ns) -> R_{c1 c0} (3x3): the camera's rotation between two stamps,
#: from the gyro (:func:`imu_propagation.gyro_camera_rotation`); maps camera-t0 axes
#: to camera-t1 axes. None: the gyro does not cover the interval (no prior).
CameraRotation = Callable[[int, int], "np.ndarray | None"]


class TrackStatus(str, Enum):
    """Per-object state (the wire's ``status`` strings)."""

    UNINITIALISED = "uninitialised"
    TRACKING = "tracking"
    LOST = "lost"


#: Frames the loss window must hold before a loss may be declared (the
#: tracker's ``loss_min_frames``, the service's ``tracking.loss_min_frames``).
#: 1 = the paper's criterion, which judges whatever the window holds.
DEFAULT_LOSS_MIN_FRAMES = 10


@dataclass(frozen=True)
class TrackerConfig:
    """Tracking parameters (the paper's unless noted)."""

    net_hw: tuple[int, int] = (120, 160)  # network input (height, width), pixels
    lam: float = PAPER_LAMBDA
    loss_window: int = 10  # frames
    # Frames in the window before the criterion may declare a loss (beyond the
    # paper, whose criterion judges whatever the window holds: 1). Right after an
    # init the first residuals alone would judge it.
    loss_min_frames: int = DEFAULT_LOSS_MIN_FRAMES
    # Camera period (s) assumed until the tracker has seen frame intervals; then the
    # median of the recent intervals between stepped frames is used. A prediction
    # spanning several periods (skipped frames) is divided by the periods it spans.
    frame_period_s: float = 0.04
    rot_limit: float = float(np.deg2rad(10.0))  # rad
    trans_limit: float = 0.01  # m
    # Seconds a lost track keeps being stepped, to come back by itself (0 = never).
    recover_s: float = 1.0
    # Network passes per frame (beyond the paper): 2+ renders again at the estimate
    # and lets the visual head correct it, at the cost of a render + forward each.
    iterations: int = 1
    # Fractions of the network's rotation / translation residual applied when the
    # step starts from the gyro prior (beyond the paper): a complementary filter.
    # The gyro carries the orientation between frames almost exactly, so a gain
    # below 1 averages the network's per-frame noise while it still pulls the
    # drift back (an error shrinks by 1 - gain per frame). 1 = the network alone.
    prior_rotation_gain: float = DEFAULT_PRIOR_ROTATION_GAIN
    prior_translation_gain: float = DEFAULT_PRIOR_TRANSLATION_GAIN
    # Largest residual rotation (rad) / translation (m) per camera period applied
    # from the gyro prior (beyond the paper; None = no limit): a correction beyond
    # it is shortened to it, so that one wild prediction (an occluded or blurred
    # frame) moves the estimate a bounded step while steady drift is still pulled
    # back over a few frames.
    prior_max_step: tuple[float, float] | None = (
        None if DEFAULT_PRIOR_MAX_STEP is None else
        (float(np.deg2rad(DEFAULT_PRIOR_MAX_STEP[0])), DEFAULT_PRIOR_MAX_STEP[1] * 1e-3))
    # Fraction of the object's smoothed camera-frame velocity (from the last
    # estimates) added to the gyro prior's position (beyond the paper): a
    # constant-velocity model for translation, which the gyro cannot see. 0 = off.
    prior_velocity: float = DEFAULT_PRIOR_VELOCITY
    # (lo, hi) visible shares (0-1, beyond the paper): from the prior, the
    # network's residual is scaled by 0 where its visibility head sees less than
    # lo of the object, by 1 from hi up, linearly between (lo == hi: a threshold),
    # so that a hidden object is carried by the prior alone instead of by a
    # correction the network cannot see to make. (0, 0), or a network without
    # the head: the residual is applied as it comes.
    visibility_gate: tuple[float, float] = DEFAULT_VISIBILITY_GATE
    # The inertial filter for the position (beyond the paper,
    # :mod:`.translation_filter`): with the accelerometer's terms passed to
    # :meth:`Tracker.step` it predicts the prior's position (instead of
    # ``prior_velocity``) and fuses each visual estimate. None: off.
    translation_filter: TranslationFilter | None = DEFAULT_FILTER
    light: Light = field(default_factory=Light)
    # Decode a JPEG frame at 1/2 or 1/4 size when every crop still shrinks from it
    # (camera.decode_reduction); beyond the paper, for speed.
    reduced_decode: bool = True


@dataclass
class Track:
    """One object's tracking state. ``T_co`` is object -> camera, metres."""

    id: str
    model: ObjectModel
    T_co: np.ndarray
    stamp_ns: int
    status: TrackStatus = TrackStatus.TRACKING
    deltas: deque = field(default_factory=lambda: deque(maxlen=10))
    confidence: float = 1.0
    frames: int = 0
    last_delta: np.ndarray = field(default_factory=lambda: np.zeros(6))
    lost_reason: str = ""
    lost_at_ns: int | None = None  # stamp of the loss, while recovery may bring it back
    recoveries: int = 0
    # smoothed camera-frame velocity of the object (m/s), from successive estimates
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # visible share of the object the network predicted at the last step (0-1;
    # None: no visibility head)
    visibility: float | None = None
    # the inertial position filter's state after the last step (None: not started,
    # or restarted after a loss or an IMU gap)
    position_filter: FilterState | None = None


#: Weight of the newest frame-to-frame velocity in :attr:`Track.velocity` (EMA).
VELOCITY_SMOOTHING = 0.5
#: Longest extrapolation of :attr:`Track.velocity` into a prior (camera periods):
#: after a gap the object's motion is unknown.
VELOCITY_MAX_PERIODS = 2.0


@dataclass
class StepTimings:
    """Seconds spent in each stage of one :meth:`Tracker.step`."""

    crop_s: float = 0.0
    render_s: float = 0.0
    network_s: float = 0.0
    update_s: float = 0.0

    def total(self) -> float:
        """Sum of the stages."""
        return self.crop_s + self.render_s + self.network_s + self.update_s


class Tracker:
    """Tracks the objects of one camera. Not thread-safe: one tracker per worker
    thread, which also owns ``renderer`` (its GL context is thread-bound)."""

    def __init__(self, predict: Predictor, renderer: Renderer, intr: Intrinsics,
                 config: TrackerConfig | None = None) -> None:
        self.predict = predict
        self.renderer = renderer
        self.intr = intr
        self.config = config or TrackerConfig()
        self.tracks: dict[str, Track] = {}
        self._last_step_ns: int | None = None
        self._intervals: deque[int] = deque(maxlen=15)  # ns between stepped frames

    @property
    def period_s(self) -> float:
        """The camera period the loss criterion judges by (s): the median interval
        between recently stepped frames, ``config.frame_period_s`` before any."""
        if not self._intervals:
            return self.config.frame_period_s
        return float(np.median(np.asarray(self._intervals))) * 1e-9

    def _observe_stamp(self, stamp_ns: int) -> None:
        last = self._last_step_ns
        if last is not None and 0 < stamp_ns - last < 5e9:  # a pause is not a period
            self._intervals.append(int(stamp_ns) - last)
        self._last_step_ns = int(stamp_ns)

    def init(self, obj_id: str, model: ObjectModel, T_co: np.ndarray, stamp_ns: int) -> Track:
        """Start (or restart) tracking ``obj_id`` from pose ``T_co`` at ``stamp_ns``."""
        T = np.asarray(T_co, dtype=np.float64).copy()
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("initial pose must be a finite 4x4 matrix")
        tr = Track(obj_id, model, T, int(stamp_ns),
                   deltas=deque(maxlen=self.config.loss_window))
        self.tracks[obj_id] = tr
        return tr

    def remove(self, obj_id: str) -> None:
        """Stop tracking ``obj_id`` (no error if unknown)."""
        self.tracks.pop(obj_id, None)

    def decode_reduction(self, encoding: str, objects: Iterable[str] | None = None) -> int:
        """How far the next frame (``encoding``: a CameraImage encoding) may be
        reduced at decode (1, 2 or 4) for the crops :meth:`step` will take of these
        (or all) tracking objects; 1 when ``config.reduced_decode`` is off. Pass
        the result to :meth:`step` as ``image_scale``."""
        if not self.config.reduced_decode:
            return 1
        return frame_decode_reduction(
            self.intr, [(tr.model, tr.T_co, self.config.net_hw) for tr in self._active(objects)],
            encoding, self.config.lam)

    def steppable(self, tr: Track, stamp_ns: int | None = None) -> bool:
        """Whether :meth:`step` moves ``tr`` on a frame at ``stamp_ns`` (None: any
        later frame): tracking, or lost less than ``config.recover_s`` ago."""
        if stamp_ns is not None and tr.stamp_ns >= stamp_ns:
            return False
        if tr.status is TrackStatus.TRACKING:
            return True
        if tr.status is not TrackStatus.LOST or tr.lost_at_ns is None:
            return False
        return stamp_ns is None or (stamp_ns - tr.lost_at_ns) <= self.config.recover_s * 1e9

    def _active(self, objects: Iterable[str] | None, stamp_ns: int | None = None
                ) -> list[Track]:
        ids = list(self.tracks) if objects is None else list(objects)
        return [self.tracks[i] for i in ids
                if i in self.tracks and self.steppable(self.tracks[i], stamp_ns)]

    def start_pose(self, tr: Track, stamp_ns: int,
                   camera_rotation: CameraRotation | None,
                   camera_translation: CameraTranslation | None = None) -> np.ndarray:
        """Where the step starts for ``tr`` at ``stamp_ns``: the gyro prior
        (:func:`imu_propagation.rotation_prior`) when ``camera_rotation`` is given,
        its position predicted by the inertial filter (``config.translation_filter``
        with ``camera_translation``) or else moved on by ``config.prior_velocity`` of
        the track's velocity (:func:`velocity_step`); without a rotation, the
        previous estimate."""
        return self._start(tr, stamp_ns, camera_rotation, camera_translation)[0]

    def _start(self, tr: Track, stamp_ns: int, camera_rotation: CameraRotation | None,
               camera_translation: CameraTranslation | None
               ) -> tuple[np.ndarray, FilterState | None]:
        """:meth:`start_pose` and the filter's predicted state (None: no filter
        this step, so none to update)."""
        if camera_rotation is None:
            return tr.T_co, None
        R = camera_rotation(tr.stamp_ns, int(stamp_ns))
        if R is None:
            return tr.T_co, None
        R = np.asarray(R, np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            return tr.T_co, None
        T = rotation_prior(tr.T_co, R)
        fcfg = self.config.translation_filter
        terms = None if fcfg is None or camera_translation is None else \
            camera_translation(tr.stamp_ns, int(stamp_ns))
        v = None
        if self.config.prior_velocity > 0 and tr.status is TrackStatus.TRACKING:
            dt = min((int(stamp_ns) - tr.stamp_ns) * 1e-9, VELOCITY_MAX_PERIODS * self.period_s)
            v = velocity_step(tr.velocity, dt, self.config.prior_velocity)
        if terms is not None and all(np.all(np.isfinite(t)) for t in terms):
            dt = (int(stamp_ns) - tr.stamp_ns) * 1e-9
            state = tr.position_filter
            if state is None:  # starts as the prior without it would: kept in view
                state = filter_init(tr.T_co[:3, 3], fcfg, in_view_velocity(
                    tr.T_co[:3, 3], dt, R, terms[1],
                    None if v is None else v / max(dt, 1e-3)))
            pred = filter_predict(state, dt, R, *terms, fcfg)
            T[:3, 3] = pred.x[:3]
            return T, pred
        if v is not None:
            T[:3, 3] += v
        return T, None

    def crops(self, image: np.ndarray, tracks: Iterable[Track], image_scale: float = 1.0,
              poses: Iterable[np.ndarray] | None = None, lose_uncroppable: bool = True,
              ) -> tuple[list[Track], np.ndarray, np.ndarray, list[CropBox], StepTimings]:
        """Crop the frame and render each track at its start pose into the same window.

        ``poses`` (one ``T_co`` per track) are the start poses; default each
        track's previous estimate. ``image`` may be decoded at ``1 / image_scale``
        of the camera resolution (JPEG reduced decoding); boxes are in
        full-resolution pixels. Returns the tracks that could be cropped (the others
        are marked lost, unless ``lose_uncroppable`` is False), img_t and img_r
        batches (B, H, W, 3) uint8, the boxes, and timings.
        """
        h, w = self.config.net_hw
        tm = StepTimings()
        ok: list[Track] = []
        boxes: list[CropBox] = []
        img_t: list[np.ndarray] = []
        views = []
        tracks = list(tracks)
        starts = [tr.T_co for tr in tracks] if poses is None else list(poses)
        if len(starts) != len(tracks):
            raise ValueError(f"{len(starts)} start poses for {len(tracks)} tracks")
        t0 = time.perf_counter()
        for tr, T in zip(tracks, starts, strict=True):
            try:
                box = enlarged_box(self.intr, T, tr.model.bbox_corners, tr.model.centre,
                                   self.config.lam)
            except ValueError as e:
                if lose_uncroppable:
                    self._lose(tr, f"no crop box: {e}")
                continue
            sbox = box if image_scale == 1.0 else _scale_box(box, image_scale)
            img_t.append(crop_image(image, sbox, w, h))
            views.append((tr.model, T, crop_intrinsics(self.intr, box, w, h).K))
            ok.append(tr)
            boxes.append(box)
        t1 = time.perf_counter()
        if not ok:
            empty = np.zeros((0, h, w, 3), np.uint8)
            tm.crop_s = t1 - t0
            return ok, empty, empty, boxes, tm
        # Every object's render in one call (each drawn alone: bit-identical images).
        img_r = self.renderer.render_crops(views, w, h, light=self.config.light)
        tm.crop_s = t1 - t0
        tm.render_s = time.perf_counter() - t1
        return ok, np.stack(img_t), img_r, boxes, tm

    def step(self, image: np.ndarray, stamp_ns: int, imu: np.ndarray | None = None,
             objects: Iterable[str] | None = None, image_scale: float = 1.0,
             camera_rotation: CameraRotation | None = None,
             camera_translation: CameraTranslation | None = None) -> StepTimings:
        """Track every (or the named) *tracking* object into the frame ``image``.

        ``imu`` is the (6, K) gravity-aligned IMU window ending at ``stamp_ns``
        (shared by all objects of the rig), or None for the visual-only model.
        ``camera_rotation`` gives the gyro prior (see the module docstring); None
        starts from the previous estimates. ``camera_translation`` gives the
        accelerometer's terms for ``config.translation_filter`` (ignored without
        it or without a rotation).
        """
        self._observe_stamp(int(stamp_ns))
        active = self._active(objects, int(stamp_ns))
        begun = {tr.id: self._start(tr, stamp_ns, camera_rotation, camera_translation)
                 for tr in active}
        starts = {k: v[0] for k, v in begun.items()}
        ok, img_t, img_r, _, tm = self.crops(image, active, image_scale,
                                             [starts[tr.id] for tr in active])
        if not ok:
            return tm
        t0 = time.perf_counter()
        # One window for the whole rig: the network's inertial branch runs once.
        imu_1 = None if imu is None else np.asarray(imu, np.float32)[None]
        deltas = np.asarray(self.predict(img_t, img_r, imu_1), dtype=np.float64)
        vis = getattr(self.predict, "last_visibility", None)
        vis = None if vis is None or len(vis) != len(ok) else np.asarray(vis, np.float64)
        tm.network_s = time.perf_counter() - t0
        if self.config.iterations > 1:
            deltas = self._refine(image, ok, starts, deltas, image_scale, tm)
        t1 = time.perf_counter()
        for i, (tr, d) in enumerate(zip(ok, deltas, strict=True)):
            tr.visibility = None if vis is None else float(vis[i])
            if starts[tr.id] is not tr.T_co:  # from the gyro prior
                cfg = self.config
                d = prior_gain(d, cfg.prior_translation_gain, cfg.prior_rotation_gain)
                if tr.visibility is not None:  # (0, 0): a share of 1, off
                    d = d * visibility_share(tr.visibility, *cfg.visibility_gate)
                if cfg.prior_max_step is not None:
                    periods = max(1.0, (int(stamp_ns) - tr.stamp_ns) * 1e-9 / self.period_s)
                    d = clamp_step(d, cfg.prior_max_step[0] * periods,
                                   cfg.prior_max_step[1] * periods)
            self._update(tr, d, stamp_ns, starts[tr.id], begun[tr.id][1])
        tm.update_s = time.perf_counter() - t1
        return tm

    def _refine(self, image: np.ndarray, tracks: list[Track], starts: dict[str, np.ndarray],
                deltas: np.ndarray, image_scale: float, tm: StepTimings) -> np.ndarray:
        """Test-time iterations (``config.iterations``, beyond the paper): crop and
        render again at each estimate, predict a correction with the visual head
        (the IMU's motion is already in the first one), and compose. Returns each
        track's total relative pose from its start pose (what the loss criterion
        judges)."""
        poses = [apply_relative(starts[tr.id], d) for tr, d in zip(tracks, deltas, strict=True)]
        for _ in range(self.config.iterations - 1):
            ok, img_t, img_r, _, tmi = self.crops(image, tracks, image_scale, poses,
                                                  lose_uncroppable=False)
            tm.crop_s += tmi.crop_s
            tm.render_s += tmi.render_s
            if len(ok) != len(tracks):  # a pose left the image: keep the last estimates
                break
            t0 = time.perf_counter()
            d2 = np.asarray(self.predict(img_t, img_r, None), dtype=np.float64)
            tm.network_s += time.perf_counter() - t0
            poses = [apply_relative(T, d) if np.all(np.isfinite(d)) else T
                     for T, d in zip(poses, d2, strict=True)]
        return np.stack([relative_label(starts[tr.id], T)
                         for tr, T in zip(tracks, poses, strict=True)])

    def _update(self, tr: Track, delta: np.ndarray, stamp_ns: int,
                start: np.ndarray | None = None, predicted: FilterState | None = None
                ) -> None:
        """Apply ``delta`` to ``start`` (default the previous estimate) and judge it
        by the loss criterion (see the module docstring). With the inertial filter's
        ``predicted`` state the new position is fused into it (and, with
        ``filtered``, the filter's position is the estimate's)."""
        if not np.all(np.isfinite(delta)):
            self._lose(tr, "network produced a non-finite pose")
            return
        dt = (int(stamp_ns) - tr.stamp_ns) * 1e-9
        periods = max(1.0, dt / self.period_s)
        T_new = apply_relative(tr.T_co if start is None else start, delta)
        fcfg = self.config.translation_filter
        if fcfg is not None:
            if predicted is None:  # no accelerometer this step: start afresh next time
                tr.position_filter = None
            else:
                weight = 1.0 if tr.visibility is None else \
                    visibility_share(tr.visibility, *fcfg.visibility_ramp)
                tr.position_filter, _ = filter_update(predicted, T_new[:3, 3], fcfg, weight)
                if fcfg.filtered:
                    T_new[:3, 3] = tr.position_filter.position
        tr.velocity = smoothed_velocity(tr.velocity, tr.T_co[:3, 3], T_new[:3, 3], dt,
                                        VELOCITY_SMOOTHING)
        tr.T_co = T_new
        tr.stamp_ns = int(stamp_ns)
        tr.frames += 1
        tr.last_delta = delta
        tr.deltas.append(delta / periods)
        rot, trans = mean_motion(np.array(tr.deltas))
        cfg = self.config
        ratio = max(rot / cfg.rot_limit, trans / cfg.trans_limit)
        if tr.status is TrackStatus.LOST:  # recovering: a full window that passes
            if ratio <= 1.0 and len(tr.deltas) == tr.deltas.maxlen:
                tr.status, tr.lost_reason, tr.lost_at_ns = TrackStatus.TRACKING, "", None
                tr.recoveries += 1
                tr.confidence = float(np.clip(1.0 - ratio, 0.0, 1.0))
            return
        tr.confidence = float(np.clip(1.0 - ratio, 0.0, 1.0))
        if ratio > 1.0 and len(tr.deltas) >= cfg.loss_min_frames:
            self._lose(tr, f"mean motion over {len(tr.deltas)} frames "
                           f"{np.degrees(rot):.1f} deg / {trans * 100:.1f} cm exceeds "
                           f"{np.degrees(cfg.rot_limit):.0f} deg / {cfg.trans_limit * 100:.0f} cm",
                       stamp_ns if cfg.recover_s > 0 else None)

    @staticmethod
    def _lose(tr: Track, reason: str, recover_from_ns: int | None = None) -> None:
        """Mark ``tr`` lost; with ``recover_from_ns`` it may recover (see step 7 of
        the module docstring), its motion window starting afresh."""
        tr.status = TrackStatus.LOST
        tr.confidence = 0.0
        tr.lost_reason = reason
        tr.lost_at_ns = None if recover_from_ns is None else int(recover_from_ns)
        tr.velocity = np.zeros(3)
        tr.position_filter = None  # its velocity came from the estimates that failed
        if recover_from_ns is not None:
            tr.deltas.clear()


def smoothed_velocity(velocity: np.ndarray, p_old: np.ndarray, p_new: np.ndarray, dt: float,
                      alpha: float) -> np.ndarray:
    """The exponential moving average of a position's velocity (units / s): weight
    ``alpha`` for the newest ``(p_new - p_old) / dt``; unchanged when ``dt <= 0``."""
    if dt <= 0:
        return np.asarray(velocity, np.float64)
    v = (np.asarray(p_new, np.float64) - np.asarray(p_old, np.float64)) / dt
    return alpha * v + (1.0 - alpha) * np.asarray(velocity, np.float64)


def velocity_step(velocity: np.ndarray, dt: float, gain: float) -> np.ndarray:
    """The constant-velocity displacement ``gain * velocity * dt`` (m; ``dt`` s,
    none for ``dt <= 0``)."""
    return float(gain) * max(float(dt), 0.0) * np.asarray(velocity, np.float64)


def visibility_share(visibility: float, lo: float, hi: float) -> float:
    """The share (0-1) of the residual applied at a predicted ``visibility``: 0 below
    ``lo``, 1 at or above ``hi``, linear between (a step at ``lo == hi``); a
    non-finite visibility applies it in full (nothing known)."""
    v = float(visibility)
    if not np.isfinite(v):
        return 1.0
    if v >= hi:
        return 1.0
    if v < lo or hi <= lo:
        return 0.0
    return (v - lo) / (hi - lo)


def prior_gain(delta: np.ndarray, translation_gain: float, rotation_gain: float
               ) -> np.ndarray:
    """``delta`` (``[t, w]``, m / rad) with its translation and rotation scaled by
    the gains (:class:`TrackerConfig` ``prior_*_gain``); unchanged at 1, 1."""
    if translation_gain == 1.0 and rotation_gain == 1.0:
        return delta
    out = np.array(delta, dtype=np.float64)
    out[:3] *= translation_gain
    out[3:] *= rotation_gain
    return out


def prior_settings(rotation_gain: float, translation_gain: float, max_step_deg: float,
                   max_step_mm: float, velocity: float = DEFAULT_PRIOR_VELOCITY,
                   visibility_gate: tuple[float, float] = DEFAULT_VISIBILITY_GATE) -> dict:
    """:class:`TrackerConfig` keyword arguments of the prior's filter from the units
    a user writes (the service's ``tracking.prior_*``, ``vipose-eval --prior-*``):
    gains as fractions, the step limit in degrees and mm (0 or less = no limit),
    the velocity fraction and the visibility gate's (lo, hi) shares."""
    limit = None if max_step_deg <= 0 or max_step_mm <= 0 else \
        (float(np.deg2rad(max_step_deg)), float(max_step_mm) * 1e-3)
    return {"prior_rotation_gain": float(rotation_gain),
            "prior_translation_gain": float(translation_gain), "prior_max_step": limit,
            "prior_velocity": float(velocity),
            "visibility_gate": (float(visibility_gate[0]), float(visibility_gate[1]))}


def clamp_step(delta: np.ndarray, max_rotation: float, max_translation: float) -> np.ndarray:
    """``delta`` (``[t, w]``) with ``|w|`` shortened to ``max_rotation`` (rad) and
    ``|t|`` to ``max_translation`` (m) where longer, directions kept."""
    out = np.array(delta, dtype=np.float64)
    for sl, limit in ((slice(0, 3), max_translation), (slice(3, 6), max_rotation)):
        n = float(np.linalg.norm(out[sl]))
        if n > limit:
            out[sl] *= limit / n
    return out


def frame_decode_reduction(intr: Intrinsics,
                           crops: Iterable[tuple[ObjectModel, np.ndarray, tuple[int, int]]],
                           encoding: str, lam: float = PAPER_LAMBDA) -> int:
    """:func:`camera.decode_reduction` for the crops of (model, ``T_co``, network
    (height, width)) each: 1, 2 or 4. Only a JPEG is reduced (by its decoder's DCT
    scaling: a filtered downsample, and faster); raw and PNG frames give 1. An
    object with no crop box (behind the camera) is left out: the step marks it
    lost without cropping."""
    if encoding != "jpeg":
        return 1
    windows = []
    for model, T_co, (h, w) in crops:
        try:
            box = enlarged_box(intr, T_co, model.bbox_corners, model.centre, lam)
        except ValueError:
            continue
        windows.append((box, w, h))
    return decode_reduction(windows)


def _scale_box(box: CropBox, image_scale: float) -> CropBox:
    """The same window in an image decoded at 1/image_scale resolution."""
    s = 1.0 / image_scale
    return CropBox((box.u + 0.5) * s - 0.5, (box.v + 0.5) * s - 0.5, box.w * s, box.h * s)
