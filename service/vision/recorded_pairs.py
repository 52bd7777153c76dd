"""Training pairs from recordings: stage 1's recorded 1/8 and all of stage 2.

Training-side module: unlike the rest of the service it reads MCAP recordings,
through :mod:`vipose.replay.recording` (the only service module that imports
``vipose.replay``; the tracking service never imports this module). Needs the
``replay`` extra (mcap) besides ``service``.

For each object and each frame ``t > 0`` of a recording where the ground truth
says the object was visible at ``t - 1`` (visible fraction > ``min_visible``)
and in front of the camera at ``t - 1`` and ``t``, a pair is what the tracker
would see if its previous estimate were the ground truth ``xi_{t-1}``:

* ``I_t``: the real frame t cropped (:func:`~.camera.crop_image`) with the
  enlarged box of ``xi_{t-1}``, at network resolution; :func:`~.pairs.augment`
  applied in :meth:`RecordedPairs.sample` (not in validation iteration);
* ``I^R_{t-1}``: the mesh rendered at ``xi_{t-1}`` straight into that crop, on
  black, with :data:`~.pairs.REFERENCE_LIGHT` (as the tracker renders it);
* with probability ``perturb``, ``xi_{t-1}`` is first moved by a small random
  relative pose (Euler angles ~ N(0, 2 deg^2), translation ~ N(0, (5 mm)^2))
  to mimic tracking error; the crop box and ``I^R`` follow the perturbed pose;
* label ``relative_label(xi_{t-1}, xi_t)`` (``[t, w]``, see :mod:`.geometry`);
* the gravity-aligned IMU window (6, K) ending at frame t's stamp
  (:func:`~.imu_window.imu_window`), from the samples stamped at or before it
  only, as the live service has them (a recording also holds the samples just
  after the frame; using them would train on a few ms of the future);
* the ground truth's visible fraction at t.

Meshes come from the recording's attachments ``objects/<obj>.glb``; the same
mesh in several recordings (same bytes) is one model.

Memory vs speed: frames stay in memory as the recorded JPEG bytes (~50-75 kB
each at 640x480 q90: ~50 MB for a 30 s, 750-frame recording) and are decoded at
full resolution when a pair needs them (~1 ms, a fraction of the ~2.5 ms render
of ``I^R``), with a small LRU of decoded frames so that the objects of one frame
share a decode. Caching decoded frames instead would take 0.9 MB per frame
(690 MB per 30 s recording; 170 MB at half resolution), and half resolution
would throw away the detail of small crops (an object 1 m away fills ~60 px).
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vipose.protocol.keys import (
    DEFAULT_PREFIX,
    KeyKind,
    camera_image_key,
    camera_info_key,
    imu_key,
    parse_key,
)
from vipose.replay.recording import RecordingReader

from .camera import CropBox, Intrinsics, crop_image, crop_intrinsics, enlarged_box
from .geometry import apply_relative, relative_label, sample_relative
from .imu_window import DEFAULT_K, ImuBuffer, imu_window
from .meshes import ObjectModel, load_mesh
from .pairs import REFERENCE_LIGHT, Pair, augment, stack_pairs
from .renderer import Renderer

__all__ = ["RecordedPairs"]

log = logging.getLogger(__name__)


@dataclass
class _Sequence:
    """One rig of one recording, loaded.

    Attributes:
        name: ``<file name>:<rig>`` for messages.
        intr: the rig's camera intrinsics.
        frame_stamps: (F,) int64 ns, increasing.
        frames: per frame (encoding, data, width, height) as recorded.
        imu_stamps: (N,) int64 ns; imu6: (N, 6) float32 gravity-aligned samples.
        objects: object ids; model_index: their indices into RecordedPairs.models.
        T: per object (F, 4, 4) float64 ``T_co`` (NaN where no ground truth).
        vis: per object (F,) float64 visible fraction (NaN where no ground truth).
    """

    name: str
    intr: Intrinsics
    frame_stamps: np.ndarray
    frames: list[tuple[str, bytes, int, int]]
    imu_stamps: np.ndarray
    imu6: np.ndarray
    objects: list[str]
    model_index: list[int]
    T: list[np.ndarray]
    vis: list[np.ndarray]


class RecordedPairs:
    """Pairs (with IMU windows) from vipose MCAP recordings (module docstring).

    Args:
        paths: recordings made by ``vipose-synth`` or ``vipose-record``.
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
        augment: apply :func:`~.pairs.augment` to ``I_t`` in :meth:`sample`.
        imu_rate_hz, max_gap_s: IMU window grid rate and the longest gap
            interpolated (see :func:`~.imu_window.imu_window`).
        frame_cache: decoded full-resolution frames kept (LRU).
        prefix: the recordings' key prefix.
    """

    def __init__(
        self,
        paths: Sequence[str | Path],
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
        prefix: str = DEFAULT_PREFIX,
    ) -> None:
        self.out_h, self.out_w = int(out_hw[0]), int(out_hw[1])
        self.K = int(K)
        self.perturb = float(perturb)
        self.seed = seed
        self.min_visible = float(min_visible)
        self.perturb_rot, self.perturb_trans = float(perturb_rot), float(perturb_trans)
        self.augment = bool(augment)
        self.imu_rate_hz, self.max_gap_s = float(imu_rate_hz), float(max_gap_s)
        self.prefix = prefix
        self._want = set(objects) if objects is not None else None
        self._own_renderer = renderer is None
        self.renderer = renderer if renderer is not None else Renderer()
        self.models: list[ObjectModel] = []
        self.object_names: list[str] = []  # per model: the object id it was first seen as
        self._by_hash: dict[str, int] = {}
        self.sequences: list[_Sequence] = []
        for p in paths:
            self.sequences.extend(self._load(Path(p)))
        self.index = self._build_index()
        if len(self.index) == 0:
            raise ValueError(f"no usable pairs in {[str(p) for p in paths]} "
                             f"(objects={objects}, min_visible={min_visible})")
        self._rng = np.random.default_rng(seed)
        self._frame_cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._frame_cache_size = max(1, int(frame_cache))

    # ------------------------------------------------------------------ loading

    def _model(self, glb: bytes, obj: str) -> int:
        digest = hashlib.sha256(glb).hexdigest()
        mi = self._by_hash.get(digest)
        if mi is None:
            mi = len(self.models)
            self.models.append(load_mesh(glb, file_type="glb", name=obj))
            self.object_names.append(obj)
            self._by_hash[digest] = mi
        return mi

    def _load(self, path: Path) -> list[_Sequence]:
        """Every rig of one recording, read in one pass over its messages."""
        out = []
        with RecordingReader(path, prefix=self.prefix) as reader:
            attachments = reader.attachments()
            rigs = reader.rigs()
            gt_keys: dict[str, list[tuple[str, str]]] = {r: [] for r in rigs}
            for key in reader.keys:
                try:
                    pk = parse_key(key, prefix=self.prefix)
                except ValueError:
                    continue
                if pk.kind == KeyKind.GT and (self._want is None or pk.obj in self._want):
                    gt_keys[pk.rig].append((pk.obj, key))
            for rig in rigs:
                seq = self._load_rig(reader, path, rig, sorted(gt_keys[rig]), attachments)
                if seq is not None:
                    out.append(seq)
        return out

    def _load_rig(
        self,
        reader: RecordingReader,
        path: Path,
        rig: str,
        gt_keys: list[tuple[str, str]],
        attachments: dict[str, bytes],
    ) -> _Sequence | None:
        name = f"{path.name}:{rig}"
        objs = []
        for obj, key in gt_keys:
            glb = attachments.get(f"objects/{obj}.glb")
            if glb is None:
                log.warning("%s: object %r has ground truth but no mesh attachment; skipped",
                            name, obj)
                continue
            objs.append((obj, key, self._model(glb, obj)))
        if not objs:
            return None
        k_img, k_info, k_imu = (camera_image_key(rig, prefix=self.prefix),
                                camera_info_key(rig, prefix=self.prefix),
                                imu_key(rig, prefix=self.prefix))
        by_key = {key: i for i, (_, key, _) in enumerate(objs)}
        frames, stamps, info = [], [], None
        imu_batches = []
        gts: list[dict[int, tuple[np.ndarray, float]]] = [{} for _ in objs]
        for m in reader.messages([k_img, k_info, k_imu, *by_key]):
            if m.key == k_img:
                img = m.decode()
                frames.append((img.encoding, img.data, img.width, img.height))
                stamps.append(img.stamp_ns)
            elif m.key == k_imu:
                imu_batches.append(m.decode())
            elif m.key == k_info:
                info = info or m.decode()
            else:
                g = m.decode()
                gts[by_key[m.key]][g.stamp_ns] = (g.matrix(), float(g.visible_fraction))
        if info is None or not frames:
            log.warning("%s: no camera info or no frames; skipped", name)
            return None
        order = np.argsort(np.asarray(stamps, np.int64), kind="stable")
        frame_stamps = np.asarray(stamps, np.int64)[order]
        frames = [frames[i] for i in order]
        # One buffer over the whole recording sorts, de-duplicates and rotates the
        # IMU samples exactly as the service's per-rig buffer does.
        n_imu = sum(len(b) for b in imu_batches)
        span_s = (1e-9 * float(max(int(b.stamp_ns.max()) for b in imu_batches)
                               - min(int(b.stamp_ns.min()) for b in imu_batches))
                  if imu_batches else 0.0)
        buf = ImuBuffer(capacity_s=span_s + 1.0, rate_hz=self.imu_rate_hz,
                        max_gap_s=self.max_gap_s, max_samples=n_imu + 1)
        for b in imu_batches:
            buf.add_batch(b)
        if not len(buf):
            log.warning("%s: no IMU samples; windows will be all zeros", name)
        T, vis = [], []
        for gt in gts:
            Ts = np.full((len(frames), 4, 4), np.nan)
            vs = np.full(len(frames), np.nan)
            for fi, st in enumerate(frame_stamps):
                hit = gt.get(int(st))
                if hit is not None:
                    Ts[fi], vs[fi] = hit
            T.append(Ts)
            vis.append(vs)
        # A mapping with D as a list: from_camera_info tests D for truth, which an
        # empty numpy array refuses.
        intr = Intrinsics.from_camera_info({"width": info.width, "height": info.height,
                                            "K": info.K, "D": [float(d) for d in info.D],
                                            "distortion_model": info.distortion_model})
        return _Sequence(name=name, intr=intr,
                         frame_stamps=frame_stamps, frames=frames,
                         imu_stamps=np.array(buf.stamps_ns), imu6=np.array(buf.samples),
                         objects=[o for o, _, _ in objs], model_index=[mi for _, _, mi in objs],
                         T=T, vis=vis)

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
        delta = sample_relative(rng, rot_sigma=self.perturb_rot, trans_sigma=self.perturb_trans)
        box = enlarged_box(seq.intr, T_prev, model.bbox_corners, model.centre)
        if do_perturb:
            T_try = apply_relative(T_prev, delta)
            try:
                box = enlarged_box(seq.intr, T_try, model.bbox_corners, model.centre)
                T_prev = T_try
            except ValueError:  # pushed behind the camera: keep the ground truth
                pass
        label = relative_label(T_prev, T_cur).astype(np.float32)
        img_t = crop_image(self._frame(si, t), box, self.out_w, self.out_h)
        if aug:
            img_t = augment(img_t, rng)
        img_r = self._render(model, seq.intr, box, T_prev)
        stamp = int(seq.frame_stamps[t])
        # Causal: only samples stamped at or before the frame, as the live service
        # has them when the frame arrives (the recording also holds the next ones).
        n = int(np.searchsorted(seq.imu_stamps, stamp, side="right"))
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
