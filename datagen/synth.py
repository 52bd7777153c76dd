"""VIYCB-like synthetic recordings: objects on a table, a hand-held camera + IMU rig.

The paper's VIYCB data set is not available, so the project makes its own:
five objects (the built-in stand-ins for the paper's YCB objects, or any mesh
file) stand close together on a textured table in a textured room; a rig moves
around them on a smooth random trajectory (:mod:`.trajectory`); each 25 Hz
frame is rendered at 640 x 480 with a world-fixed lamp whose intensity drifts,
lens blur, motion blur from the rig's rotation during the exposure, sensor noise
and JPEG compression; 200 Hz IMU samples come from the trajectory's exact
derivatives with EuRoC-grade noise (:mod:`.imu_synth`); ground truth is each
object's ``T_co`` and visible fraction per frame. With ``distortion`` the lens
bends the frames (plumb_bob): each is rendered pinhole on a canvas large enough
for the distorted view and remapped into it (the camera info says so, unless
``distortion_in_info`` is False); ground truth stays in the optical frame.

With ``moving`` = N the first N tracked objects are held: each follows its own
smooth seeded world trajectory (:func:`.trajectory.random_object_trajectory`:
lifted off its resting pose, wandering ~10-15 cm and turning by ~20-45 degrees
over 10 s at a hand's pace for the motion profile), and the rig looks a little
higher and from a little further to keep it in view. Frames, ground truth and
visible fractions use its pose at each frame's time; the IMU stays the rig's,
so the gyro does not see that motion. The recording's ``vipose``
metadata lists them under ``moving``. ``moving`` = 0 writes exactly what it
did before the option existed.

Timing: the IMU starts ``imu_lead_s`` (1 s) before the first frame, so the
first frame already has a full K = 200 window. Frames are exposed 1 ms after an
IMU sample (a free-running camera) and IMU batches end on the sample just before
each frame, so a replay publishes the IMU a frame needs before the frame.

Everything is deterministic for a given seed.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vipose.datagen.imu_synth import EUROC_ADIS16448, ImuNoise, synthesize_imu
from vipose.datagen.layout import layout_objects
from vipose.datagen.models import named_model
from vipose.datagen.scene import build_environment, distractor_box
from vipose.datagen.trajectory import (
    MOTION_PROFILES,
    ObjectTrajectory,
    random_object_trajectory,
    random_trajectory,
)
from vipose.objects.builtin import BUILTIN_OBJECTS
from vipose.objects.procedural import (
    expand_object_names,
    is_named_object,
    named_glb,
)
from vipose.protocol import CameraImage, CameraInfo, GroundTruth, ImuBatch
from vipose.protocol.keys import camera_image_key, camera_info_key, gt_key, imu_key
from vipose.protocol.poses import pose_from_matrix
from vipose.replay.foxglove_views import ViewingWriter
from vipose.replay.recording import RecordingWriter
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.geometry import invert
from vipose.service.vision.meshes import ObjectModel, load_mesh
from vipose.service.vision.renderer import Light, Renderer
from vipose.service.vision.undistort import distort_maps, distortion_coefficients, undistort_pixels

__all__ = ["SceneObject", "SynthConfig", "SynthSummary", "resolve_objects", "synthesize"]

GENERATOR = "vipose-synth"
GENERATOR_VERSION = "1"
_ID_BAD = re.compile(r"[^A-Za-z0-9_-]")


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesize. Units: seconds, Hz, pixels."""

    objects: tuple[str, ...] = BUILTIN_OBJECTS
    seconds: float = 10.0
    seed: int = 0
    occlusion: str = "medium"
    motion: str = "calm"
    fps: float = 25.0
    imu_rate: float = 200.0
    imu_batch: int = 4
    width: int = 640
    height: int = 480
    fx: float = 610.0
    fy: float = 610.0
    rig: str = "rig0"
    prefix: str = "vipose"
    jpeg_quality: int = 90
    imu_lead_s: float = 1.0
    frame_offset_s: float = 0.001
    exposure_s: float = 0.004
    pixel_noise: float = 2.0  # std of additive sensor noise, 8-bit levels
    imu_noise: ImuNoise = field(default_factory=lambda: EUROC_ADIS16448)
    stamp0_ns: int = 1_000_000_000
    # Lens distortion of the frames, plumb_bob k1 k2 p1 p2 k3 (() none); with
    # distortion_in_info False the camera info claims none (an uncalibrated lens).
    distortion: tuple[float, ...] = ()
    distortion_in_info: bool = True
    # The first `moving` objects are held and move in the world (0: all static).
    moving: int = 0

    def intrinsics(self) -> Intrinsics:
        """The rig camera: principal point at the image centre, ``distortion``."""
        model = "plumb_bob" if any(self.distortion) else "none"
        D = tuple(float(x) for x in self.distortion) if model != "none" else ()
        return Intrinsics(self.width, self.height, self.fx, self.fy,
                          (self.width - 1) / 2, (self.height - 1) / 2, model, D)


@dataclass(frozen=True)
class SceneObject:
    """A tracked object of the scene: key-safe id, model, GLB bytes to attach."""

    id: str
    model: ObjectModel
    glb: bytes


@dataclass
class SynthSummary:
    """What was written: counts and the mean visible fraction per object."""

    path: str
    frames: int
    imu_samples: int
    objects: list[str]
    mean_visible_fraction: dict[str, float]
    min_visible_fraction: dict[str, float]
    seconds: float
    moving: list[str] = field(default_factory=list)  # the held objects' ids


def resolve_objects(names: Sequence[str]) -> list[SceneObject]:
    """Built-in names, ``procedural:<seed>`` names (or ``procedural:<a>-<b>`` ranges) or
    mesh file paths (``ID=PATH`` names the object ``ID``; else the file's stem) -> scene
    objects with unique key-safe ids (``procedural_<seed>``)."""
    out: list[SceneObject] = []
    seen: set[str] = set()
    labels: dict[str, str] = {}
    plain: list[str] = []
    for name in names:
        label, sep, path = name.partition("=")
        if sep and label and Path(path).is_file():
            labels[path] = label
            plain.append(path)
        else:
            plain.append(name)
    for name in expand_object_names(plain):
        if is_named_object(name):
            oid, model, glb = _ID_BAD.sub("_", name), named_model(name), named_glb(name)
        else:
            path = Path(name)
            if not path.is_file():
                raise ValueError(f"{name!r} is neither a built-in object "
                                 f"({', '.join(BUILTIN_OBJECTS)}), procedural:<seed> nor a "
                                 "mesh file")
            model = load_mesh(path)
            oid = _ID_BAD.sub("_", labels.get(name, path.stem))[:48] or "mesh"
            glb = model.mesh.export(file_type="glb")
        base, k = oid, 1
        while oid in seen:
            k += 1
            oid = f"{base}_{k}"
        seen.add(oid)
        out.append(SceneObject(oid, model, glb))
    return out


def _motion_blur(img: np.ndarray, w_cam: np.ndarray, f: float, exposure: float) -> np.ndarray:
    """Blur along the image motion a rotation ``w_cam`` (rad/s, camera frame)
    causes at the image centre during the exposure."""
    vel = f * np.array([w_cam[1], -w_cam[0]])  # px/s: yaw moves x, pitch moves y
    length = float(np.linalg.norm(vel) * exposure)
    if length < 1.0:
        return img
    n = int(np.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    d = vel / np.linalg.norm(vel)
    c = (n - 1) / 2
    for s in np.linspace(-length / 2, length / 2, 4 * n):
        x, y = int(round(c + s * d[0])), int(round(c + s * d[1]))
        if 0 <= x < n and 0 <= y < n:
            k[y, x] += 1.0
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)


def _sensor(img: np.ndarray, rng: np.random.Generator, gain: float, noise: float,
            w_cam: np.ndarray, f: float, exposure: float) -> np.ndarray:
    x = img.astype(np.float32) * gain
    x = cv2.GaussianBlur(x, (0, 0), 0.6)  # lens
    x = _motion_blur(x, w_cam, f, exposure)
    x += rng.normal(0.0, noise, x.shape).astype(np.float32)
    return x.clip(0, 255).astype(np.uint8)


def synthesize(
    config: SynthConfig,
    out: str | Path,
    progress: Callable[[int, int], None] | None = None,
    foxglove: bool = False,
) -> SynthSummary:
    """Write one synthetic recording to ``out`` (MCAP); see the module docstring.

    ``progress(done, total)`` is called after each frame. ``foxglove``: also write
    Foxglove views (:mod:`vipose.replay.foxglove_views`; needs foxglove-sdk).
    """
    if config.motion not in MOTION_PROFILES:
        raise ValueError(f"motion must be one of {tuple(MOTION_PROFILES)}, got {config.motion!r}")
    if config.seconds <= 0:
        raise ValueError("seconds must be positive")
    objects = resolve_objects(config.objects)
    if not 0 <= config.moving <= len(objects):
        raise ValueError(f"moving must be in [0, {len(objects)}] (the number of objects), "
                         f"got {config.moving}")
    placement = layout_objects(np.random.default_rng([config.seed, 1]),
                               [o.model.extent for o in objects], config.occlusion)
    env = build_environment(np.random.default_rng([config.seed, 2]), config.seed)
    drng = np.random.default_rng([config.seed, 3])
    distractors = [(distractor_box(e, drng, config.seed, i), T)
                   for i, (e, T) in enumerate(zip(placement.distractor_extents,
                                                  placement.distractor_T_wo, strict=True))]
    total_s = config.imu_lead_s + config.seconds
    # held objects: their own streams, so that the rest of the scene stays as it was
    extents = [np.asarray(o.model.extent, dtype=np.float64) for o in objects]
    static = [(placement.T_wo[j], extents[j]) for j in range(config.moving, len(objects))]
    static += [(T, np.asarray(e, dtype=np.float64)) for e, T in
               zip(placement.distractor_extents, placement.distractor_T_wo, strict=True)]
    held: dict[int, ObjectTrajectory] = {
        i: random_object_trajectory(np.random.default_rng([config.seed, 8, i]),
                                    placement.T_wo[i], extents[i], config.motion,
                                    total_s, obstacles=static, max_shift=0.1)
        for i in range(config.moving)}
    centre = np.mean([T[:3, 3] for T in placement.T_wo], axis=0)
    target_z, distance = 0.05, (0.4, 1.2)
    if held:
        # the rig looks between the objects on the table and the held ones (lifted
        # over the others, up to ~0.3 m), from a little further, to keep both in view
        t_all = np.linspace(0.0, total_s, 101)
        up = np.mean([h.poses(t_all)[:, :3, 3].mean(0) for h in held.values()], axis=0)
        rest = placement.T_wo[config.moving:]
        down = np.mean([T[:3, 3] for T in rest], axis=0) if rest else up
        centre = (up + down) / 2
        target_z, distance = 0.05 + centre[2] - down[2], (0.6, 1.2)
    traj = random_trajectory(np.random.default_rng([config.seed, 4]), config.motion,
                             distance=distance, target_centre=(centre[0], centre[1], target_z))
    intr = config.intrinsics()
    K = intr.K
    lens = _lens(intr)
    imu = synthesize_imu(traj, 0.0, total_s, config.imu_rate, config.imu_noise,
                         np.random.default_rng([config.seed, 5]), config.stamp0_ns)
    n_frames = int(np.floor(config.seconds * config.fps + 1e-9))
    frame_t = config.imu_lead_s + np.arange(n_frames) / config.fps + config.frame_offset_s
    lrng = np.random.default_rng([config.seed, 6])
    lamp = np.array([lrng.uniform(-0.5, 0.5), lrng.uniform(-0.5, 0.5), -1.0])
    lamp /= np.linalg.norm(lamp)
    light_phase, light_base = lrng.uniform(0, 2 * np.pi), lrng.uniform(1.8, 2.6)
    T_cb = invert(traj.T_bc)
    srng = np.random.default_rng([config.seed, 7])

    rig, pfx = config.rig, config.prefix
    told = lens is not None and config.distortion_in_info
    info = CameraInfo(stamp_ns=int(imu.stamp_ns[0]), frame_id=f"{rig}_camera",
                      width=intr.width, height=intr.height, K=K,
                      distortion_model=intr.distortion_model if told else "none",
                      D=np.array(intr.D if told else (), dtype=np.float64), T_cam_imu=T_cb)
    moving = [o.id for o in objects[:config.moving]]
    # (without held objects, the metadata is what it was before `moving` existed)
    meta = {"generator": GENERATOR, "generator_version": GENERATOR_VERSION,
            "config": {k: v for k, v in asdict(config).items()
                       if k != "imu_noise" and (k != "moving" or moving)},
            "objects": [o.id for o in objects], "rigs": [rig]}
    if moving:
        meta["moving"] = moving
    rig_meta = {"K": K.tolist(), "width": intr.width, "height": intr.height,
                "T_cam_imu": T_cb.tolist(), "imu_rate_hz": config.imu_rate,
                "camera_rate_hz": config.fps, "imu_noise": config.imu_noise.as_dict(),
                "gravity": [0.0, 0.0, -9.81]}
    vis_sum = {o.id: 0.0 for o in objects}
    vis_min = {o.id: 1.0 for o in objects}
    frame_stamps = config.stamp0_ns + np.round(frame_t * 1e9).astype(np.int64)
    imu_frame = f"{rig}_imu"
    n_imu = len(imu.stamp_ns)
    # batch ends: every imu_batch-th sample, so a batch ends on each frame's preceding sample
    ends = list(range(0, n_imu, config.imu_batch)) + ([n_imu - 1] if (n_imu - 1)
                                                       % config.imu_batch else [])
    with RecordingWriter(out, metadata=meta) as writer, Renderer() as renderer:
        w = ViewingWriter(writer, pfx) if foxglove else writer
        w.add_metadata(f"rig/{rig}", rig_meta)
        for o in objects:
            w.add_attachment(f"objects/{o.id}.glb", o.glb, "model/gltf-binary")
        w.write(camera_info_key(rig, prefix=pfx), info)
        start, fi = 0, 0
        for end in ends:
            # frames due before this IMU batch's last sample go first
            while fi < n_frames and frame_stamps[fi] <= imu.stamp_ns[end]:
                _write_frame(w, renderer, config, objects, placement.T_wo, distractors, env,
                             traj, frame_t[fi], int(frame_stamps[fi]), K, intr, lamp,
                             light_base, light_phase, srng, vis_sum, vis_min, lens, held)
                fi += 1
                if progress:
                    progress(fi, n_frames)
            sl = slice(start, end + 1)
            w.write(imu_key(rig, prefix=pfx),
                    ImuBatch(frame_id=imu_frame, stamp_ns=imu.stamp_ns[sl], accel=imu.accel[sl],
                             gyro=imu.gyro[sl], orientation=imu.orientation[sl]))
            start = end + 1
        while fi < n_frames:  # (only if the IMU ended before the last frame)
            _write_frame(w, renderer, config, objects, placement.T_wo, distractors, env, traj,
                         frame_t[fi], int(frame_stamps[fi]), K, intr, lamp, light_base,
                         light_phase, srng, vis_sum, vis_min, lens, held)
            fi += 1
    return SynthSummary(str(out), n_frames, n_imu, [o.id for o in objects],
                        {k: v / max(n_frames, 1) for k, v in vis_sum.items()}, vis_min,
                        config.seconds, moving)


def _lens(intr: Intrinsics) -> tuple[np.ndarray, int, int, tuple[np.ndarray, np.ndarray]] | None:
    """How to render a distorted camera: (K, width, height) of a pinhole canvas that
    covers every pixel of the distorted frame, and the maps that distort it into
    that frame. None for a pinhole camera."""
    if distortion_coefficients(intr) is None:
        return None
    w, h = intr.width, intr.height
    edge = np.concatenate([np.stack([np.arange(w), np.zeros(w)], 1),
                           np.stack([np.arange(w), np.full(w, h - 1)], 1),
                           np.stack([np.zeros(h), np.arange(h)], 1),
                           np.stack([np.full(h, w - 1), np.arange(h)], 1)]).astype(np.float64)
    ideal = undistort_pixels(intr, edge)
    px = int(np.ceil(max(0.0, -ideal[:, 0].min(), ideal[:, 0].max() - (w - 1)))) + 2
    py = int(np.ceil(max(0.0, -ideal[:, 1].min(), ideal[:, 1].max() - (h - 1)))) + 2
    K_r = intr.K.copy()
    K_r[0, 2] += px
    K_r[1, 2] += py
    return K_r, w + 2 * px, h + 2 * py, distort_maps(intr, K_r)


def _write_frame(w, renderer, config, objects, T_wo, distractors, env, traj, t, stamp, K, intr,
                 lamp, light_base, light_phase, srng, vis_sum, vis_min, lens=None,
                 held=None) -> None:
    if held:  # the held objects where they are at this frame's time
        T_wo = [held[i].T_wo(t) if i in held else T for i, T in enumerate(T_wo)]
    T_wc = traj.T_wc(t)
    T_cw = invert(T_wc)
    scene = [(o.model, T_cw @ T) for o, T in zip(objects, T_wo, strict=True)]
    scene += [(m, T_cw @ T) for m, T in distractors]
    scene += [(m, T_cw @ T) for m, T in env.parts]
    light = Light(
        intensity=float(light_base * (1 + 0.25 * np.sin(2 * np.pi * t / 7.0 + light_phase))),
        direction=tuple(float(x) for x in T_cw[:3, :3] @ lamp),
        ambient=float(0.3 + 0.1 * np.sin(2 * np.pi * t / 11.0 + 2 * light_phase)),
    )
    if lens is None:
        res = renderer.render(scene, K, intr.width, intr.height, light=light, visibility=True)
        rgb = res.rgb
    else:  # a pinhole render on a larger canvas, bent into the distorted frame
        K_r, w_r, h_r, maps = lens
        res = renderer.render(scene, K_r, w_r, h_r, light=light, visibility=True)
        rgb = cv2.remap(res.rgb, maps[0], maps[1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    st = traj.state(np.array([t]))
    w_cam = traj.T_bc[:3, :3].T @ st.omega_b[0]
    gain = float(1.0 + srng.normal(0, 0.02))
    img = _sensor(rgb, srng, gain, config.pixel_noise, w_cam, config.fx, config.exposure_s)
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    rig, pfx = config.rig, config.prefix
    w.write(camera_image_key(rig, prefix=pfx),
            CameraImage(stamp_ns=stamp, frame_id=f"{rig}_camera", encoding="jpeg",
                        width=intr.width, height=intr.height, data=jpg.tobytes()))
    assert res.visible_fraction is not None
    for i, o in enumerate(objects):
        T_co = scene[i][1]
        pos, quat = pose_from_matrix(T_co)
        vf = float(np.clip(res.visible_fraction[i], 0.0, 1.0))
        vis_sum[o.id] += vf
        vis_min[o.id] = min(vis_min[o.id], vf)
        w.write(gt_key(rig, o.id, prefix=pfx),
                GroundTruth(rig=rig, object=o.id, stamp_ns=stamp, frame_id=f"{rig}_camera",
                            position=pos, orientation=quat, visible_fraction=vf))
