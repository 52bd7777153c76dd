"""Training pairs from recordings: stage 1's recorded 1/8 and all of stage 2.

Works on in-memory :class:`~vipose.service.vision.sequence.Sequence` objects
only: load them from MCAP recordings with
:func:`vipose.datagen.sequences.load_sequences` first (as ``vipose-train``
does); a recording path is refused with a :class:`TypeError` that says so.

For each object and each frame ``t > 0`` of a recording where the ground truth
says the object was visible at ``t - 1`` (visible fraction > ``min_visible``)
and in front of the camera at ``t - 1`` and ``t``, a pair is what the tracker
would see if its previous estimate were the ground truth ``xi_{t-1}``:

* ``I_t``: the real frame t cropped (:func:`~vipose.service.vision.camera.crop_image`) with the
  enlarged box of ``xi_{t-1}``, at network resolution; :func:`~.pairs.augment`
  applied in :meth:`RecordedPairs.sample` (not in validation iteration);
* ``I^R_{t-1}``: the mesh rendered at ``xi_{t-1}`` straight into that crop, on
  black, with :data:`~.pairs.REFERENCE_LIGHT` (as the tracker renders it);
* with probability ``perturb``, ``xi_{t-1}`` is first moved by a small random
  relative pose (Euler angles ~ N(0, 2 deg^2), translation ~ N(0, (5 mm)^2),
  each pair's sigmas scaled by a draw from ``perturb_mix``) to mimic tracking
  error; the crop box and ``I^R`` follow the perturbed pose;
* with ``rollouts`` (the tracker's own estimates, ``vipose-eval --poses``), a
  share ``rollout_prob`` of pairs starts from the tracker's estimate of ``t - 1``
  instead (when it is within ``rollout_max`` of the ground truth): the drift the
  tracker itself meets, DAgger-style, rather than a drawn one;
* with ``prior=True`` the step starts where the tracker's gyro prior starts it
  (:func:`~vipose.service.vision.imu_propagation.rotation_prior`: that pose's orientation turned by
  the camera rotation the recorded gyro measured between the two frames, from
  the samples up to frame t only); crop, render and label follow that start;
* label ``relative_label(start, xi_t)`` (``[t, w]``, see :mod:`~vipose.service.vision.geometry`);
* the gravity-aligned IMU window (6, K) ending at frame t's stamp
  (:func:`~vipose.service.vision.imu_window.imu_window`), from the samples stamped at or before it
  only, as the live service has them (a recording also holds the samples just
  after the frame; using them would train on a few ms of the future);
* the ground truth's visible fraction at t.

Meshes come with the sequences (a recording's attachments); the same mesh in
several sequences (same content hash) is one model.

Frames stay in memory as the recorded JPEG bytes and are decoded at full
resolution when a pair needs them, with a small LRU of decoded frames so that
the objects of one frame share a decode: decoded frames would take over ten
times the memory, and half resolution would lose small crops' detail
(docs/performance.md, "Training data").
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vipose.service.vision.camera import (
    CropBox,
    Intrinsics,
    crop_image,
    crop_intrinsics,
    enlarged_box,
)
from vipose.service.vision.geometry import (
    apply_relative,
    relative_label,
    rotation_angle,
    sample_relative,
)
from vipose.service.vision.imu_propagation import gyro_camera_rotation, rotation_prior
from vipose.service.vision.imu_window import DEFAULT_K, gravity_aligned, imu_window
from vipose.service.vision.meshes import ObjectModel
from vipose.service.vision.renderer import Renderer
from vipose.service.vision.sequence import Sequence as RecordedSequence

from .pairs import REFERENCE_LIGHT, Pair, PerturbationMix, augment, stack_pairs

__all__ = ["TRACKING_RECORDED_MIX", "RecordedPairs", "within"]

#: A heavier-tailed perturbation mixture for recorded pairs
#: (``RecordedPairs(perturb_mix=...)``, ``vipose-train --recorded-perturb
#: tracking``): 0.2x, 1x and 3x the default 2 deg / 5 mm sigmas, so that stage 2
#: also sees the centimetre-scale drift a tracker has to pull back from.
TRACKING_RECORDED_MIX: tuple[tuple[float, float], ...] = ((0.3, 0.2), (0.4, 1.0), (0.3, 3.0))

log = logging.getLogger(__name__)


def within(T: np.ndarray, T_ref: np.ndarray, max_rot: float, max_trans: float) -> bool:
    """Whether pose ``T`` is finite and within ``max_rot`` (rad, geodesic angle) and
    ``max_trans`` (m, translation distance) of ``T_ref`` (both 4x4, same frames)."""
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(T_ref))):
        return False
    angle = rotation_angle(T[:3, :3].T @ T_ref[:3, :3])
    return angle <= max_rot and float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3])) <= max_trans


@dataclass
class _Sequence:
    """One rig of one recording, as the pair builder indexes it.

    Attributes:
        name: the sequence's name, for messages.
        intr: the rig's camera intrinsics.
        frame_stamps: (F,) int64 ns, increasing.
        frames: per frame (encoding, data, width, height) as recorded.
        imu_stamps: (N,) int64 ns; imu6: (N, 6) float32 gravity-aligned samples;
        gyro: (N, 3) rad/s body-frame rates; T_cam_imu: IMU -> camera, or None.
        objects: object ids; model_index: their indices into RecordedPairs.models.
        T: per object (F, 4, 4) float64 ``T_co`` (NaN where no ground truth).
        vis: per object (F,) float64 visible fraction (0 or NaN where no ground truth).
        rollout: per object (F, 4, 4) tracker estimates, or None.
    """

    name: str
    intr: Intrinsics
    frame_stamps: np.ndarray
    frames: list[tuple[str, bytes, int, int]]
    imu_stamps: np.ndarray
    imu6: np.ndarray
    gyro: np.ndarray
    T_cam_imu: np.ndarray | None
    objects: list[str]
    model_index: list[int]
    T: list[np.ndarray]
    vis: list[np.ndarray]
    rollout: list[np.ndarray | None]


def _as_sequences(sources: Sequence[RecordedSequence]) -> list[RecordedSequence]:
    """The sequences as given; anything else (a recording path) refused."""
    if isinstance(sources, (str, Path)):
        sources = [sources]
    bad = [s for s in sources if not isinstance(s, RecordedSequence)]
    if bad:
        raise TypeError(
            f"RecordedPairs takes in-memory sequences, not {bad[0]!r}: load recordings "
            f"with vipose.datagen.sequences.load_sequences(paths) first")
    return list(sources)


class RecordedPairs:
    """Pairs (with IMU windows) from vipose MCAP recordings (module docstring).

    Args:
        paths: sequences in memory
            (:class:`~vipose.service.vision.sequence.Sequence`, one per rig of
            a recording), from :func:`vipose.datagen.sequences.load_sequences`
            of recordings made by ``vipose-synth`` or ``vipose-record``; a path
            is refused (:class:`TypeError`).
        out_hw: network input (height, width), pixels.
        K: IMU window length (samples at ``imu_rate_hz``).
        perturb: probability of perturbing ``xi_{t-1}`` (0: labels are the
            ground-truth motion between frames).
        seed: seed of :meth:`sample`'s stream.
        renderer: a Renderer to share; by default one is made and owned.
        objects: only these object ids (the paper trains one network per
            object); default all objects with ground truth and a mesh.
        min_visible: a frame t - 1 qualifies when its visible fraction exceeds this.
        perturb_rot, perturb_trans: perturbation std (rad per Euler angle, m per axis).
        perturb_mix: ``((probability, scale), ...)``: each perturbed pair's sigmas
            are scaled by one draw (default: always 1).
        prior: start each pair at the gyro prior of the (perturbed) previous pose,
            as the tracker does with ``tracking.gyro_prior``.
        rollouts: ``{"<sequence name>/<object>": (F', 4, 4)}`` tracker estimates per
            frame (NaN where none) of the first F' <= F frames, as
            ``vipose-eval --poses`` writes them.
        rollout_prob: share of pairs that start from the rollout's estimate of
            ``t - 1`` (where there is one within ``rollout_max``), unperturbed.
        rollout_max: (rad, m): farther rollout estimates are not used (an object
            far outside the crop teaches nothing).
        augment: apply :func:`~.pairs.augment` to ``I_t`` in :meth:`sample`.
        imu_rate_hz, max_gap_s: IMU window grid rate and the longest gap
            interpolated (see :func:`~vipose.service.vision.imu_window.imu_window`).
        frame_cache: decoded full-resolution frames kept (LRU).
    """

    def __init__(
        self,
        paths: Sequence[RecordedSequence],
        out_hw: tuple[int, int] = (120, 160),
        K: int = DEFAULT_K,
        perturb: float = 0.5,
        seed: int = 0,
        renderer: Renderer | None = None,
        *,
        objects: Sequence[str] | None = None,
        min_visible: float = 0.1,
        perturb_rot: float = float(np.deg2rad(2.0)),
        perturb_trans: float = 0.005,
        augment: bool = True,
        imu_rate_hz: float = 200.0,
        max_gap_s: float = 0.05,
        frame_cache: int = 16,
        perturb_mix: Sequence[tuple[float, float]] = ((1.0, 1.0),),
        prior: bool = False,
        rollouts: Mapping[str, np.ndarray] | None = None,
        rollout_prob: float = 0.5,
        rollout_max: tuple[float, float] = (float(np.deg2rad(45.0)), 0.06),
    ) -> None:
        given = _as_sequences(paths)  # before a renderer is made: a path is refused
        self._mix = PerturbationMix(perturb_mix)
        self.prior = bool(prior)
        self._rollouts = dict(rollouts) if rollouts is not None else None
        self.rollout_prob = float(rollout_prob)
        self.rollout_max = (float(rollout_max[0]), float(rollout_max[1]))
        self.rollout_pairs = 0  # pairs built from a rollout estimate (statistics)
        self.out_h, self.out_w = int(out_hw[0]), int(out_hw[1])
        self.K = int(K)
        self.perturb = float(perturb)
        self.seed = seed
        self.min_visible = float(min_visible)
        self.perturb_rot, self.perturb_trans = float(perturb_rot), float(perturb_trans)
        self.augment = bool(augment)
        self.imu_rate_hz, self.max_gap_s = float(imu_rate_hz), float(max_gap_s)
        self._want = set(objects) if objects is not None else None
        self._own_renderer = renderer is None
        self.renderer = renderer if renderer is not None else Renderer()
        self.models: list[ObjectModel] = []
        self.object_names: list[str] = []  # per model: the object id it was first seen as
        self._by_hash: dict[str, int] = {}
        self.sequences: list[_Sequence] = []
        for loaded in given:
            seq = self._from_sequence(loaded)
            if seq is not None:
                self.sequences.append(seq)
        self.index = self._build_index()
        if len(self.index) == 0:
            raise ValueError(f"no usable pairs in {[getattr(p, 'name', str(p)) for p in paths]} "
                             f"(objects={objects}, min_visible={min_visible})")
        self._rng = np.random.default_rng(seed)
        self._frame_cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._frame_cache_size = max(1, int(frame_cache))

    # ------------------------------------------------------------------ loading

    def _model(self, model: ObjectModel, obj: str) -> int:
        mi = self._by_hash.get(model.content_hash)
        if mi is None:
            mi = len(self.models)
            self.models.append(model)
            self.object_names.append(obj)
            self._by_hash[model.content_hash] = mi
        return mi

    def _from_sequence(self, seq: RecordedSequence) -> _Sequence | None:
        objs = [o for o in sorted(seq.models)
                if o in seq.gt and (self._want is None or o in self._want)]
        if not objs:
            return None
        intr = seq.intr
        frames = [(seq.frame_encoding, data, intr.width, intr.height) for data in seq.frames]
        imu6 = gravity_aligned(seq.imu_accel, seq.imu_gyro, seq.imu_orientation)
        if not len(imu6):
            log.warning("%s: no IMU samples; windows will be all zeros", seq.name)
        return _Sequence(name=seq.name, intr=intr, frame_stamps=seq.frame_stamps, frames=frames,
                         imu_stamps=np.asarray(seq.imu_stamps, np.int64), imu6=imu6,
                         gyro=np.asarray(seq.imu_gyro, np.float64).reshape(-1, 3),
                         T_cam_imu=seq.T_cam_imu,
                         objects=objs, model_index=[self._model(seq.models[o], o) for o in objs],
                         T=[seq.gt[o] for o in objs], vis=[seq.visible[o] for o in objs],
                         rollout=[self._rollout(seq, o) for o in objs])

    def _rollout(self, seq: RecordedSequence, obj: str) -> np.ndarray | None:
        if self._rollouts is None:
            return None
        arr = self._rollouts.get(f"{seq.name}/{obj}")
        if arr is None:
            log.warning("%s/%s: no rollout; its pairs use drawn perturbations only",
                        seq.name, obj)
            return None
        arr = np.asarray(arr, np.float64)
        if arr.ndim != 3 or arr.shape[1:] != (4, 4) or len(arr) > seq.n_frames:
            raise ValueError(f"rollout {seq.name}/{obj}: shape {arr.shape}, expected "
                             f"(up to {seq.n_frames}, 4, 4)")
        # a rollout of the first frames only (vipose-eval --max-frames): NaN after it
        return np.concatenate([arr, np.full((seq.n_frames - len(arr), 4, 4), np.nan)])

    def _build_index(self) -> np.ndarray:
        """(P, 3) int64 rows (sequence, object, frame t), sequence / frame / object order."""
        rows = []
        for si, seq in enumerate(self.sequences):
            for t in range(1, len(seq.frames)):
                for oi in range(len(seq.objects)):
                    if self._usable(seq, oi, t):
                        rows.append((si, oi, t))
        return np.array(rows, np.int64).reshape(-1, 3)

    def _usable(self, seq: _Sequence, oi: int, t: int) -> bool:
        v_prev, T_prev, T_cur = seq.vis[oi][t - 1], seq.T[oi][t - 1], seq.T[oi][t]
        if not (np.isfinite(v_prev) and v_prev > self.min_visible):
            return False
        if not (np.all(np.isfinite(T_prev)) and np.all(np.isfinite(T_cur))):
            return False
        model = self.models[seq.model_index[oi]]
        for T in (T_prev, T_cur):
            try:
                enlarged_box(seq.intr, T, model.bbox_corners, model.centre)
            except ValueError:
                return False
        return True

    # ------------------------------------------------------------------ pairs

    def __len__(self) -> int:
        return len(self.index)

    def sample(self) -> Pair:
        """A pair drawn uniformly from the usable (sequence, object, frame) triples,
        perturbed with probability ``perturb``, ``I_t`` augmented if ``augment``."""
        rng = self._rng
        si, oi, t = (int(x) for x in self.index[int(rng.integers(len(self.index)))])
        return self._pair(si, oi, t, rng, self.augment)

    def sample_batch(self, n: int) -> dict[str, np.ndarray]:
        """``n`` sampled pairs stacked (:func:`~.pairs.stack_pairs`, with ``imu``)."""
        return stack_pairs([self.sample() for _ in range(int(n))])

    def iter_sequential(self, seed: int | None = None) -> Iterator[Pair]:
        """Every usable pair once, in (sequence, frame, object) order, without
        augmentation: the validation set. Perturbations (probability ``perturb``)
        come from a stream seeded by ``seed`` (default: this object's seed), fresh
        for each call, so two iterations give the same pairs."""
        rng = np.random.default_rng([self.seed if seed is None else seed, 7])
        for si, oi, t in self.index:
            yield self._pair(int(si), int(oi), int(t), rng, False)

    def _pair(self, si: int, oi: int, t: int, rng: np.random.Generator, aug: bool) -> Pair:
        seq = self.sequences[si]
        model = self.models[seq.model_index[oi]]
        T_cur = seq.T[oi][t].copy()
        T_prev = seq.T[oi][t - 1].copy()
        # Draw both numbers always, so that the stream does not depend on outcomes.
        do_perturb = rng.random() < self.perturb
        k = self._mix.scale(rng)
        delta = sample_relative(rng, rot_sigma=k * self.perturb_rot,
                                trans_sigma=k * self.perturb_trans)
        stamp = int(seq.frame_stamps[t])
        # Causal: only samples stamped at or before the frame, as the live service
        # has them when the frame arrives (the recording also holds the next ones).
        n = int(np.searchsorted(seq.imu_stamps, stamp, side="right"))
        roll = seq.rollout[oi]
        if roll is not None and rng.random() < self.rollout_prob:
            T_roll = roll[t - 1]
            if within(T_roll, T_prev, *self.rollout_max):
                T_prev, do_perturb = T_roll.copy(), False
                self.rollout_pairs += 1
        if do_perturb:
            T_prev = apply_relative(T_prev, delta)
        if self.prior:
            R = gyro_camera_rotation(seq.imu_stamps[:n], seq.gyro[:n], seq.T_cam_imu,
                                     self.max_gap_s)(int(seq.frame_stamps[t - 1]), stamp)
            if R is not None:
                T_prev = rotation_prior(T_prev, R)
        try:
            box = enlarged_box(seq.intr, T_prev, model.bbox_corners, model.centre)
        except ValueError:  # pushed behind the camera: start from the ground truth
            T_prev = seq.T[oi][t - 1].copy()
            box = enlarged_box(seq.intr, T_prev, model.bbox_corners, model.centre)
        label = relative_label(T_prev, T_cur).astype(np.float32)
        img_t = crop_image(self._frame(si, t), box, self.out_w, self.out_h)
        if aug:
            img_t = augment(img_t, rng)
        img_r = self._render(model, seq.intr, box, T_prev)
        window, _ = imu_window(seq.imu_stamps[:n], seq.imu6[:n], stamp, self.K,
                               self.imu_rate_hz, self.max_gap_s)
        return Pair(img_t=img_t, img_r=img_r, label=label, T_cur=T_cur, T_prev=T_prev,
                    model_index=seq.model_index[oi], visible_fraction=float(seq.vis[oi][t]),
                    box=box, imu=window, stamp_ns=stamp)

    def _render(self, model: ObjectModel, intr: Intrinsics, box: CropBox,
                T_prev: np.ndarray) -> np.ndarray:
        K = crop_intrinsics(intr, box, self.out_w, self.out_h).K
        return self.renderer.render([(model, T_prev)], K, self.out_w, self.out_h,
                                    light=REFERENCE_LIGHT).rgb

    def _frame(self, si: int, t: int) -> np.ndarray:
        """Frame t of sequence si, decoded RGB uint8 (H, W, 3), via the LRU."""
        key = (si, t)
        img = self._frame_cache.get(key)
        if img is not None:
            self._frame_cache.move_to_end(key)
            return img
        encoding, data, w, h = self.sequences[si].frames[t]
        if encoding in ("jpeg", "png"):
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"{self.sequences[si].name}: frame {t} does not decode")
            img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        else:
            img = np.frombuffer(data, np.uint8).reshape(h, w, 3)
            if encoding == "bgr8":
                img = img[..., ::-1]
            img = np.ascontiguousarray(img)
        self._frame_cache[key] = img
        while len(self._frame_cache) > self._frame_cache_size:
            self._frame_cache.popitem(last=False)
        return img

    def close(self) -> None:
        """Free the renderer if this object made it."""
        if self._own_renderer:
            self.renderer.close()

    def __enter__(self) -> RecordedPairs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
