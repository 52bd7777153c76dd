"""Synthetic training pairs (the paper's stage-1 data, 7/8 of each batch), and the
image augmentation shared by both pair sources.

A pair is what the tracker feeds the network for one object and one frame:
``I_t`` (the new image, cropped) and ``I^R_{t-1}`` (the mesh alone rendered at
the previous pose ``xi_{t-1}`` on black), both cropped with the paper's
enlarged box of ``xi_{t-1}`` (:func:`~vipose.service.vision.camera.enlarged_box`)
at network resolution, and the label ``Delta = [t, w]`` with
``xi_t = apply_relative(xi_{t-1}, Delta)`` (see :mod:`~vipose.service.vision.geometry`).

:class:`PairSampler` makes them from nothing but meshes, as the paper does with
its synthetic pairs: draw ``xi_t`` (a uniform rotation, depth 0.35-1.3 m, the
object inside the image), draw ``Delta`` (Euler angles ~ N(0, 10 deg^2),
translation ~ N(0, (2 cm)^2): :func:`~vipose.service.vision.geometry.sample_relative`), and set
``xi_{t-1} = previous_from_relative(xi_t, Delta)``. Both images are rendered
straight into the crop window (crop intrinsics), never at 640x480 first.

``I_t`` is made to look like a real crop: the object at ``xi_t`` with 0-3
distractors (other models and primitive shapes nearby, which may occlude it), a
procedural background (a random rotated / scaled window of one of a pool of
textures made at start), a random directional + ambient light, with 30 %
probability an occluding rectangle or ellipse of another texture, black where the
crop window leaves the camera image (as :func:`~vipose.service.vision.camera.crop_image` does), and,
when the crop window is smaller than the network input (a far object), resampled
down to the window's own pixel size and back up, so it is as soft as a real
upsampled crop. Then :func:`augment` (HSV shift, Gaussian noise, Gaussian
blur), which is applied to the real image ``I_t`` only, never to ``I^R``.

``I^R`` is rendered with :data:`REFERENCE_LIGHT`; the tracker must render its
``I^R_{t-1}`` the same way (that image is synthetic at test time too).

Appearance that does not match (``appearance_prob``): for that share of pairs
``I^R`` shows the object as a mesh without its true colours would render (a
uniform random colour, as an init with ``--colour`` or a CAD mesh gives, or the
procedural colouring of another seed, as an uncoloured mesh gets), under the
reference light with its intensity jittered, while ``I_t`` keeps the object's
own look: the network learns to align shape and contours. Those draws come from
a stream of their own, so poses, labels and ``I_t`` are those of
``appearance_prob=0`` with the same seed. Each model gets two extra render
meshes (white, tinted per render by :meth:`~vipose.service.vision.renderer.Renderer.render`'s
``tints``, and one procedural recolouring), uploaded once.

Cost: a few ms of rendering per pair on llvmpipe, most of it ``I_t``'s passes
(shaded, label and, when a distractor may be in front, unoccluded silhouettes);
pairs per second are in docs/performance.md, "Training data".

Processes: a sampler owns one :class:`~vipose.service.vision.renderer.Renderer` (one GL context),
created on first use; give each data-loader worker its own sampler and seed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from vipose.objects.textures import TEXTURE_KINDS, texture
from vipose.service.vision.camera import (
    CropBox,
    Intrinsics,
    crop_affine,
    crop_intrinsics,
    enlarged_box,
)
from vipose.service.vision.geometry import (
    make_pose,
    previous_from_relative,
    quat_to_matrix,
    sample_relative,
)
from vipose.service.vision.meshes import ObjectModel, model_from_trimesh, recoloured
from vipose.service.vision.renderer import Light, Renderer

__all__ = [
    "DEFAULT_INTRINSICS",
    "REFERENCE_LIGHT",
    "APPEARANCES",
    "TRACKING_PERTURB_MIX",
    "PerturbationMix",
    "Pair",
    "PairSampler",
    "augment",
    "stack_pairs",
]

#: The recordings' camera (vipose-synth): 640x480, f = 610 px.
DEFAULT_INTRINSICS = Intrinsics(640, 480, 610.0, 610.0, 319.5, 239.5)
#: A perturbation mixture for tracking (``PairSampler(perturb_mix=...)``): a third
#: of the pairs at a fifth of the paper's sigmas (frame-to-frame precision), a fifth
#: at twice them (recovering from a bad frame), the rest at the paper's.
TRACKING_PERTURB_MIX: tuple[tuple[float, float], ...] = ((0.35, 0.2), (0.45, 1.0), (0.2, 2.0))
#: Light of every rendered ``I^R``: from the camera, plus ambient (the renderer's default).
REFERENCE_LIGHT = Light()
#: ``Pair.appearance``: ``I^R`` in the mesh's own colours, a uniform colour, or
#: another seed's procedural colours (``PairSampler(appearance_prob=...)``).
APPEARANCES: tuple[str, ...] = ("mesh", "uniform", "procedural")
#: Range of each sRGB channel of a random uniform colour (none black: a black
#: object on the black render background would show no shape).
_UNIFORM_RANGE = (0.08, 1.0)
#: Range of the factor on the reference light's intensity and ambient.
_LIGHT_JITTER = (0.6, 1.4)


@dataclass
class Pair:
    """One training pair.

    Attributes:
        img_t: (H, W, 3) uint8 RGB, the new image cropped with the box of ``T_prev``.
        img_r: (H, W, 3) uint8 RGB, the object alone at ``T_prev`` on black, same crop.
        label: (6,) float32 ``[t (m, camera axes), w (rad, camera axes)]`` with
            ``apply_relative(T_prev, label) == T_cur``.
        T_cur: (4, 4) float64 ``T_co`` at time t (``xi_t``).
        T_prev: (4, 4) float64 ``T_co`` that ``I^R`` shows (``xi_{t-1}``).
        model_index: index of the object model in the source's model list.
        visible_fraction: share of the object's pixels inside the crop window that
            are not hidden (by distractors or the occluder; for recorded pairs: the
            ground truth's visible fraction at t).
        box: the crop window in full-image pixels.
        imu: (6, K) float32 gravity-aligned IMU window ending at frame t's stamp
            (:mod:`~vipose.service.vision.imu_window`); None for synthetic pairs (they have no IMU).
        stamp_ns: frame t's stamp (recorded pairs), else None.
        appearance: how ``img_r`` colours the object, one of :data:`APPEARANCES`.
    """

    img_t: np.ndarray
    img_r: np.ndarray
    label: np.ndarray
    T_cur: np.ndarray
    T_prev: np.ndarray
    model_index: int
    visible_fraction: float
    box: CropBox
    imu: np.ndarray | None = None
    stamp_ns: int | None = None
    appearance: str = "mesh"


def stack_pairs(pairs: Sequence[Pair]) -> dict[str, np.ndarray]:
    """Stack pairs into batch arrays: ``img_t``, ``img_r`` (n, H, W, 3) uint8,
    ``label`` (n, 6) float32, ``T_cur``, ``T_prev`` (n, 4, 4) float64,
    ``model_index`` (n,) int64, ``visible_fraction`` (n,) float32, and ``imu``
    (n, 6, K) float32 when every pair has one."""
    out = {
        "img_t": np.stack([p.img_t for p in pairs]),
        "img_r": np.stack([p.img_r for p in pairs]),
        "label": np.stack([p.label for p in pairs]).astype(np.float32),
        "T_cur": np.stack([p.T_cur for p in pairs]),
        "T_prev": np.stack([p.T_prev for p in pairs]),
        "model_index": np.array([p.model_index for p in pairs], np.int64),
        "visible_fraction": np.array([p.visible_fraction for p in pairs], np.float32),
    }
    if pairs and all(p.imu is not None for p in pairs):
        out["imu"] = np.stack([p.imu for p in pairs])
    return out


# --------------------------------------------------------------------------- augmentation


def augment(
    img: np.ndarray,
    rng: np.random.Generator,
    *,
    hue: float = 8.0,
    sat: float = 0.25,
    val: float = 0.25,
    noise: tuple[float, float] = (1.0, 6.0),
    blur_prob: float = 0.5,
    blur_sigma: tuple[float, float] = (0.3, 1.2),
) -> np.ndarray:
    """The paper's augmentation of the real image ``I_t``: HSV shift, noise, blur.

    Args:
        img: (H, W, 3) uint8 RGB; not modified.
        rng: the random source (the result is a function of its state).
        hue: largest hue shift, OpenCV hue units (2 deg each; 8 -> +-16 deg).
        sat, val: saturation and value are scaled by ``1 + U(-sat, sat)`` etc.
        noise: range of the std of additive Gaussian pixel noise, 8-bit levels.
        blur_prob: probability of a Gaussian blur with sigma ~ U(blur_sigma), px.

    Returns:
        A new (H, W, 3) uint8 RGB image.
    """
    dh = rng.uniform(-hue, hue)
    ks, kv = 1.0 + rng.uniform(-sat, sat), 1.0 + rng.uniform(-val, val)
    sigma_n = rng.uniform(*noise)
    blur = rng.random() < blur_prob
    sigma_b = rng.uniform(*blur_sigma)
    # One lookup table per HSV channel: a shift / scale costs one pass, no floats.
    levels = np.arange(256, dtype=np.float64)
    lut = np.empty((1, 256, 3), np.uint8)
    lut[0, :, 0] = np.mod(np.round(levels + dh), 180).astype(np.uint8)  # hue wraps at 180
    lut[0, :, 1] = np.clip(np.round(levels * ks), 0, 255).astype(np.uint8)
    lut[0, :, 2] = np.clip(np.round(levels * kv), 0, 255).astype(np.uint8)
    hsv = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2HSV)
    out = cv2.cvtColor(cv2.LUT(hsv, lut), cv2.COLOR_HSV2RGB).astype(np.float32)
    out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(sigma_n)
    if blur:
        out = cv2.GaussianBlur(out, (0, 0), sigma_b)
    return np.clip(out, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- sampler


@dataclass(frozen=True)
class _ModelInfo:
    """What sampling needs of a model, as plain float64 arrays (cached once)."""

    corners: np.ndarray  # (8, 3) bounding-box corners, object frame, m
    centre: np.ndarray  # (3,) bounding-box centre, object frame, m
    radius: float  # half the bounding-box diagonal, m
    key: str  # content hash: "another object" means another hash


def _info(model: ObjectModel) -> _ModelInfo:
    return _ModelInfo(np.array(model.bbox_corners, np.float64), np.array(model.centre, np.float64),
                      0.5 * float(np.linalg.norm(model.extent)), model.content_hash)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3): a normalised Gaussian 4-vector is a uniform unit quaternion."""
    q = rng.standard_normal(4)
    return quat_to_matrix(q / np.linalg.norm(q))


def _may_occlude(T_a: np.ndarray, a: _ModelInfo, T_b: np.ndarray, b: _ModelInfo) -> bool:
    """Whether object b can hide part of object a from the camera (conservative).

    With bounding spheres: b can occlude a only if their viewing cones overlap
    (angle between the centre rays below the sum of the angular radii) and b's
    nearest point is nearer than a's farthest one.
    """
    ca = T_a[:3, :3] @ a.centre + T_a[:3, 3]
    cb = T_b[:3, :3] @ b.centre + T_b[:3, 3]
    da, db = float(np.linalg.norm(ca)), float(np.linalg.norm(cb))
    if db - b.radius >= da + a.radius:
        return False
    if da <= a.radius or db <= b.radius:  # the camera is inside a sphere
        return True
    cos = float(ca @ cb) / (da * db)
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    return bool(angle < np.arcsin(a.radius / da) + np.arcsin(b.radius / db))


class PerturbationMix:
    """A ``((probability, scale), ...)`` mixture of perturbation sizes: each pair's
    sigmas are multiplied by one draw. ValueError unless the probabilities sum to
    1 and the scales are positive."""

    def __init__(self, mix: Sequence[tuple[float, float]]) -> None:
        probs = np.array([p for p, _ in mix], np.float64)
        if len(probs) == 0 or np.any(probs < 0) or abs(probs.sum() - 1.0) > 1e-6 or any(
                sc <= 0 for _, sc in mix):
            raise ValueError(f"perturb_mix needs probabilities summing to 1 and positive "
                             f"scales, got {mix!r}")
        self.probs = probs / probs.sum()
        self.scales = np.array([sc for _, sc in mix], np.float64)

    def scale(self, rng: np.random.Generator) -> float:
        """One draw; a one-component mixture draws nothing from ``rng`` (so the
        stream of pairs is that of no mixture)."""
        if len(self.probs) == 1:
            return float(self.scales[0])
        return float(self.scales[rng.choice(len(self.probs), p=self.probs)])


def _primitive_distractors(rng: np.random.Generator, n: int) -> list[ObjectModel]:
    """Boxes, cylinders and spheres of hand-held sizes (3-15 cm), procedurally
    coloured by the mesh loader (seeded by their hash), as generic clutter."""
    out = []
    for i in range(n):
        kind = ("box", "cylinder", "sphere")[i % 3]
        size = rng.uniform(0.03, 0.15, 3)
        if kind == "box":
            mesh = trimesh.creation.box(size)
        elif kind == "cylinder":
            mesh = trimesh.creation.cylinder(radius=size[0] / 2, height=size[1], sections=32)
        else:
            mesh = trimesh.creation.icosphere(2, radius=size[0] / 2)
        tag = f"pair-distractor|{kind}|{np.round(size, 5).tolist()}|{i}"
        out.append(model_from_trimesh(mesh, name=f"distractor_{kind}_{i}",
                                      content_hash=hashlib.sha256(tag.encode()).hexdigest(),
                                      face_budget=1200, n_points=16,
                                      warn_uncoloured=False))
    return out


class PairSampler:
    """Synthetic (I_t, I^R_{t-1}, Delta) pairs rendered on the fly (module docstring).

    Args:
        models: the objects to make pairs of (one per pair, drawn uniformly).
        out_hw: network input (height, width), pixels; (120, 160) or (240, 320).
        intr: the full camera the crops are taken from.
        seed: the whole stream of pairs is a function of the seed.
        renderer: a Renderer to share; by default the sampler makes and owns one.
        distance: range of the object's depth (m): centre z ~ U(distance).
        max_distractors: distractors per pair ~ U{0..max_distractors}.
        distractors: models to draw clutter from, besides the other ``models``;
            default: 6 procedurally coloured primitives (so that a one-object
            sampler, the paper's one-network-per-object setting, still has clutter
            that is not a copy of its object).
        occluder_prob: probability of a textured rectangle / ellipse in front.
        n_textures, texture_size: the background pool (made once at start).
        match_resolution: when the crop window is smaller than ``out_hw`` in
            camera pixels, resample ``I_t`` down to that size and back up, as soft
            as a real upsampled crop.
        augment: apply :func:`augment` to ``I_t``.
        rot_sigma, trans_sigma: the perturbation (rad per Euler angle, m per axis).
        perturb_mix: ``((probability, scale), ...)``: each pair's perturbation
            sigmas are multiplied by a scale drawn with these probabilities
            (default: the paper's, scale 1 always). A mixture with small scales
            teaches the precision a tracker needs frame to frame (its offsets are
            mostly far below the paper's 10 deg / 2 cm); large ones, recovery.
        appearance_prob: share of pairs whose ``I^R`` shows the object in another
            appearance (module docstring): half a uniform random colour, half
            another seed's procedural colours, the light's intensity and ambient
            each scaled by U(0.6, 1.4). 0 (default): always the mesh's own.
    """

    def __init__(
        self,
        models: Sequence[ObjectModel],
        out_hw: tuple[int, int] = (120, 160),
        intr: Intrinsics = DEFAULT_INTRINSICS,
        seed: int = 0,
        renderer: Renderer | None = None,
        *,
        distance: tuple[float, float] = (0.35, 1.3),
        max_distractors: int = 3,
        distractors: Sequence[ObjectModel] | None = None,
        occluder_prob: float = 0.3,
        n_textures: int = 32,
        texture_size: int = 256,
        match_resolution: bool = True,
        augment: bool = True,
        rot_sigma: float = float(np.deg2rad(10.0)),
        trans_sigma: float = 0.02,
        perturb_mix: Sequence[tuple[float, float]] = ((1.0, 1.0),),
        appearance_prob: float = 0.0,
    ) -> None:
        if not models:
            raise ValueError("PairSampler needs at least one model")
        if not 0.0 <= appearance_prob <= 1.0:
            raise ValueError(f"appearance_prob must be in [0, 1], got {appearance_prob!r}")
        self.appearance_prob = float(appearance_prob)
        # Its own stream: the poses, labels and I_t do not depend on appearance_prob.
        self._appearance_rng = np.random.default_rng([seed, 2])
        self._variants: dict[tuple[int, str], ObjectModel] = {}
        self._mix = PerturbationMix(perturb_mix)
        self.models = list(models)
        self.out_h, self.out_w = int(out_hw[0]), int(out_hw[1])
        self.intr = intr
        self.seed = seed
        self.distance = (float(distance[0]), float(distance[1]))
        self.max_distractors = int(max_distractors)
        self.occluder_prob = float(occluder_prob)
        self.match_resolution = bool(match_resolution)
        self.augment = bool(augment)
        self.rot_sigma, self.trans_sigma = float(rot_sigma), float(trans_sigma)
        self._rng = np.random.default_rng(seed)
        # Set-up draws from its own stream, so that changing the pool size does
        # not change the sequence of poses.
        setup = np.random.default_rng([seed, 1])
        self.textures = [texture(str(setup.choice(TEXTURE_KINDS)), setup, texture_size)
                         for _ in range(int(n_textures))]
        extra = list(distractors) if distractors is not None else _primitive_distractors(setup, 6)
        self._clutter = self.models + extra
        self._own_renderer = renderer is None
        # Every model and distractor stays uploaded: with hundreds of objects a
        # smaller mesh cache would upload a mesh for nearly every pair (~10x slower).
        # Appearance variants are two more meshes per model.
        variants = 2 * len(self.models) if self.appearance_prob > 0 else 0
        self.renderer = renderer if renderer is not None else Renderer(
            mesh_cache_size=max(64, len(self._clutter) + variants + 8))
        self._infos = [_info(m) for m in self.models]
        self._clutter_infos = [_info(m) for m in self._clutter]
        self._clutter_index = {id(m): i for i, m in enumerate(self._clutter)}

    # ------------------------------------------------------------------ public API

    def sample(self) -> Pair:
        """One pair (see the module docstring)."""
        rng = self._rng
        mi = int(rng.integers(len(self.models)))
        model, info = self.models[mi], self._infos[mi]
        for _ in range(100):
            T_cur = self._random_pose(rng, info)
            k = self._mix.scale(rng)
            delta = sample_relative(rng, rot_sigma=k * self.rot_sigma,
                                    trans_sigma=k * self.trans_sigma)
            T_prev = previous_from_relative(T_cur, delta)
            try:
                box = enlarged_box(self.intr, T_prev, info.corners, info.centre)
                break
            except ValueError:  # a corner behind the camera (a tiny ``distance``)
                continue
        else:
            raise ValueError(f"no pose of {model.name!r} at distance {self.distance} m "
                             "keeps it in front of the camera")
        K_r = crop_intrinsics(self.intr, box, self.out_w, self.out_h).K
        img_r, appearance = self._reference(mi, T_prev, K_r)
        img_t, vis = self._real_image(rng, model, info, T_cur, box)
        if self.augment:
            img_t = augment(img_t, rng)
        return Pair(img_t=img_t, img_r=img_r, label=delta.astype(np.float32), T_cur=T_cur,
                    T_prev=T_prev, model_index=mi, visible_fraction=vis, box=box,
                    appearance=appearance)

    def sample_batch(self, n: int) -> dict[str, np.ndarray]:
        """``n`` pairs stacked (see :func:`stack_pairs`; no ``imu`` key)."""
        return stack_pairs([self.sample() for _ in range(int(n))])

    def close(self) -> None:
        """Free the renderer if this sampler made it."""
        if self._own_renderer:
            self.renderer.close()

    def __enter__(self) -> PairSampler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ parts

    def _reference(self, mi: int, T_prev: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, str]:
        """``I^R`` of model ``mi`` at ``T_prev`` and its appearance (module docstring)."""
        model, light, tint, appearance = self.models[mi], REFERENCE_LIGHT, None, "mesh"
        if self.appearance_prob > 0:
            a = self._appearance_rng  # the same five draws whatever the branch
            other, uniform = a.random() < self.appearance_prob, a.random() < 0.5
            colour = tuple(float(c) for c in a.uniform(*_UNIFORM_RANGE, 3))
            k_light, k_ambient = a.uniform(*_LIGHT_JITTER, 2)
            if other:
                appearance = "uniform" if uniform else "procedural"
                model = self._variant(mi, appearance)
                tint = colour if uniform else None
                light = Light(intensity=REFERENCE_LIGHT.intensity * float(k_light),
                              direction=REFERENCE_LIGHT.direction, colour=REFERENCE_LIGHT.colour,
                              ambient=REFERENCE_LIGHT.ambient * float(k_ambient))
        img = self.renderer.render([(model, T_prev)], K, self.out_w, self.out_h, light=light,
                                   tints=None if tint is None else [tint]).rgb
        return img, appearance

    def _variant(self, mi: int, appearance: str) -> ObjectModel:
        """Model ``mi`` in white (tinted per render) or in another seed's procedural
        colours (seeded by the sampler's seed and ``mi``); made on first use."""
        key = (mi, appearance)
        if key not in self._variants:
            model = self.models[mi]
            if appearance == "uniform":
                self._variants[key] = recoloured(model, colour=(1.0, 1.0, 1.0))
            else:
                seed = int(np.random.default_rng([self.seed, 3, mi]).integers(2**62))
                self._variants[key] = recoloured(model, procedural_seed=seed)
        return self._variants[key]

    def _info_of(self, model: ObjectModel) -> _ModelInfo:
        return self._clutter_infos[self._clutter_index[id(model)]]

    def _random_pose(self, rng: np.random.Generator, info: _ModelInfo) -> np.ndarray:
        """``xi_t``: uniform rotation; the model's centre at depth ~ U(distance)
        on the ray of a pixel drawn uniformly where the object stays in the image
        (a margin of 0.7 projected bounding-sphere radii: the sphere overstates a
        box's outline). The crop window may still leave the image, as it does
        when tracking near the border."""
        R = _random_rotation(rng)
        z = rng.uniform(*self.distance)
        W, H = self.intr.width - 1.0, self.intr.height - 1.0
        mu = min(0.7 * self.intr.fx * info.radius / z, W / 2)
        mv = min(0.7 * self.intr.fy * info.radius / z, H / 2)
        u = rng.uniform(mu, W - mu)
        v = rng.uniform(mv, H - mv)
        p = z * np.array([(u - self.intr.cx) / self.intr.fx, (v - self.intr.cy) / self.intr.fy,
                          1.0])
        return make_pose(R, p - R @ info.centre)

    def _native_size(self, box: CropBox) -> tuple[int, int] | None:
        """(w, h) of the crop window in camera pixels when that is smaller than the
        output (a far object, upsampled by the tracker), else None."""
        if not self.match_resolution:
            return None
        s = max(box.w / self.out_w, box.h / self.out_h)
        if s >= 1.0:
            return None
        return max(4, round(self.out_w * s)), max(4, round(self.out_h * s))

    def _background(self, rng: np.random.Generator, w: int, h: int) -> np.ndarray:
        """A random window of a pool texture: any rotation, 0.3-1.0 of its side,
        mirrored at the borders (no black corners), resampled to (h, w)."""
        tex = self.textures[int(rng.integers(len(self.textures)))]
        size = tex.shape[0]
        side = rng.uniform(0.3, 1.0) * size  # texture pixels spanning the output width
        s = w / side
        angle = rng.uniform(0.0, 360.0)
        cx, cy = rng.uniform(0, size, 2)
        A = cv2.getRotationMatrix2D((float(cx), float(cy)), float(angle), float(s))
        A[:, 2] += (w / 2.0 - cx, h / 2.0 - cy)
        return cv2.warpAffine(tex, A, (w, h), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT_101)

    def _light(self, rng: np.random.Generator) -> Light:
        """Direction from the camera's side (z > 0 travels into the scene), from
        grazing to frontal; intensity, ambient and a slight tint at random."""
        d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.2, 1.5)])
        return Light(intensity=float(rng.uniform(1.0, 4.0)),
                     direction=tuple(float(x) for x in d / np.linalg.norm(d)),
                     colour=tuple(float(c) for c in rng.uniform(0.8, 1.0, 3)),
                     ambient=float(rng.uniform(0.1, 0.6)))

    def _distractor_poses(
        self, rng: np.random.Generator, info: _ModelInfo, T_cur: np.ndarray
    ) -> list[tuple[ObjectModel, np.ndarray]]:
        """0..max_distractors other objects around the target: beside it (offset
        0.5-1.3x the sum of the radii, any direction in the image plane) and
        10 cm nearer to 25 cm farther, so they overlap it partly, in front or behind."""
        n = int(rng.integers(0, self.max_distractors + 1))
        candidates = [i for i, c in enumerate(self._clutter_infos) if c.key != info.key]
        out = []
        if not candidates:
            return out
        centre = T_cur[:3, :3] @ info.centre + T_cur[:3, 3]
        for _ in range(n):
            ci = candidates[int(rng.integers(len(candidates)))]
            cinfo = self._clutter_infos[ci]
            R = _random_rotation(rng)
            ang = rng.uniform(0, 2 * np.pi)
            rho = rng.uniform(0.5, 1.3) * (info.radius + cinfo.radius)
            p = centre + np.array([rho * np.cos(ang), rho * np.sin(ang), rng.uniform(-0.1, 0.25)])
            p[2] = max(p[2], cinfo.radius + 0.05)  # keep it wholly in front of the camera
            out.append((self._clutter[ci], make_pose(R, p - R @ cinfo.centre)))
        return out

    def _occluder(self, rng: np.random.Generator, w: int, h: int) -> np.ndarray | None:
        """Mask (h, w) bool of a rectangle or ellipse near the crop centre, or None."""
        if rng.random() >= self.occluder_prob:
            return None
        mask = np.zeros((h, w), np.uint8)
        cx = w * (0.5 + rng.uniform(-0.35, 0.35))
        cy = h * (0.5 + rng.uniform(-0.35, 0.35))
        ax, ay = w * rng.uniform(0.08, 0.25), h * rng.uniform(0.08, 0.25)
        angle = rng.uniform(0, 180)
        if rng.random() < 0.5:
            pts = cv2.boxPoints(((cx, cy), (2 * ax, 2 * ay), angle))
            cv2.fillConvexPoly(mask, np.round(pts).astype(np.int32), 1)
        else:
            cv2.ellipse(mask, (round(cx), round(cy)), (max(1, round(ax)), max(1, round(ay))),
                        angle, 0, 360, 1, -1)
        return mask.astype(bool)

    def _real_image(
        self,
        rng: np.random.Generator,
        model: ObjectModel,
        info: _ModelInfo,
        T_cur: np.ndarray,
        box: CropBox,
    ) -> tuple[np.ndarray, float]:
        """``I_t`` (before augmentation) and the target's visible fraction."""
        w, h = self.out_w, self.out_h
        K = crop_intrinsics(self.intr, box, w, h).K
        scene = [(model, T_cur)] + self._distractor_poses(rng, info, T_cur)
        light = self._light(rng)
        # The unoccluded silhouette costs one more render pass (~2.5 ms): only ask
        # for it when some distractor can be in front of the target.
        occluded = any(_may_occlude(T_cur, info, T_d, self._info_of(m)) for m, T_d in scene[1:])
        res = self.renderer.render(scene, K, w, h, light=light, visibility=occluded)
        img = self._background(rng, w, h)
        fg = res.labels > 0
        img[fg] = res.rgb[fg]
        visible = res.masks[0]
        full = res.full_masks[0] if res.full_masks is not None else visible
        occ = self._occluder(rng, w, h)
        if occ is not None:
            patch = self._background(rng, w, h)
            img[occ] = patch[occ]
            visible = visible & ~occ
        n_full = int(full.sum())
        vis = float(visible.sum()) / n_full if n_full else 0.0
        native = self._native_size(box)
        if native is not None:
            # Down to the camera's own sampling of the window (area average, like
            # pixel integration) and back up as the tracker's crop_image does.
            # Rendering at the native size instead would need a framebuffer per
            # size, 5x slower. Both resizes map pixel-area edges onto
            # edges, as crop_affine does, so no geometry moves.
            img = cv2.resize(cv2.resize(img, native, interpolation=cv2.INTER_AREA),
                             (w, h), interpolation=cv2.INTER_LINEAR)
        self._black_outside_image(img, box)
        return img, vis

    def _black_outside_image(self, img: np.ndarray, box: CropBox) -> None:
        """Zero the crop pixels whose centres fall outside the camera image, as
        :func:`~vipose.service.vision.camera.crop_image` leaves them on a real frame."""
        h, w = img.shape[:2]
        A = crop_affine(box, w, h)
        # Crop-pixel coordinates of the image's edges (-0.5 and size - 0.5).
        x0, x1 = A[0, 0] * -0.5 + A[0, 2], A[0, 0] * (self.intr.width - 0.5) + A[0, 2]
        y0, y1 = A[1, 1] * -0.5 + A[1, 2], A[1, 1] * (self.intr.height - 0.5) + A[1, 2]
        cols = np.arange(w)
        rows = np.arange(h)
        img[:, (cols < x0) | (cols > x1)] = 0
        img[(rows < y0) | (rows > y1)] = 0
