"""Configuration of ``vipose-service``: dataclasses, defaults, TOML loading, validation.

One TOML file (:data:`DEFAULT_CONFIG_TOML` is the documented default, printed by
``vipose-service config``); every key is optional. Relative paths in a file are
resolved against that file's directory. Unknown keys are errors (a typo must not
silently leave a default in force). Command-line options override the file
(see :mod:`.cli`). The reference, with every default, is ``docs/service.md``.

Units: bytes, seconds, Hz, samples, faces, as the key names say.
"""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    import tomli as tomllib  # type: ignore[no-redef]

from vipose.protocol.errors import ProtocolError
from vipose.protocol.keys import DEFAULT_PREFIX, is_valid_id, validate_prefix, validate_token
from vipose.protocol.session_options import MODES
from vipose.service.vision.imu_propagation import (
    DEFAULT_FUSED_HEAD,
    DEFAULT_GYRO_PRIOR,
    DEFAULT_PRIOR_MAX_STEP,
    DEFAULT_PRIOR_ROTATION_GAIN,
    DEFAULT_PRIOR_TRANSLATION_GAIN,
    DEFAULT_PRIOR_VELOCITY,
    DEFAULT_VISIBILITY_GATE,
)
from vipose.service.vision.precision import PRECISIONS
from vipose.service.vision.runtime import DEFAULT_RUNTIME, RUNTIMES
from vipose.service.vision.translation_filter import DEFAULT_TRANSLATION_FILTER, TranslationFilter

__all__ = [
    "DEFAULT_CONFIG_TOML",
    "ConfigError",
    "LimitsConfig",
    "ModelsConfig",
    "ServiceConfig",
    "Ros2Config",
    "SecurityConfig",
    "ThreadsConfig",
    "TrackingConfig",
    "ZenohConfig",
    "default_instance",
    "load_config",
    "parse_config",
    "shipped_model_path",
]

ALL = "*"
_LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
_LOG_FORMATS = ("text", "json")
#: The tracker's loss window in frames (tracker.TrackerConfig.loss_window; a test checks).
LOSS_WINDOW = 10


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key and the fix."""


def shipped_model_path() -> Path:
    """The default network: ``service/weights/lite.pt`` inside the vipose.service package."""
    import vipose.service as pkg  # the package only, not the vision core (no torch)

    return Path(pkg.__file__).resolve().parent / "weights" / "lite.pt"


def default_instance() -> str:
    """A key-safe instance id from the host name (stable across restarts, so the
    default state directory is found again): non-id characters become ``-``."""
    name = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname() or "vipose")[:64].strip("-")
    return name or "vipose"


def _default_state_root() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "vipose"


@dataclass(frozen=True)
class ZenohConfig:
    """The Zenoh session, passed through to zenoh.

    Attributes:
        config_file: a zenoh config file (JSON5/JSON/YAML), the base; None: zenoh's
            defaults.
        settings: every other key of the ``[zenoh]`` table, nested as in zenoh's own
            config (``mode``, ``connect.endpoints``, ``listen.endpoints``,
            ``scouting.multicast.enabled``, ``transport.link.tls.*``,
            ``access_control.*``, ...), inserted over the file leaf by leaf.
    """

    config_file: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def mode(self) -> str | None:
        """``settings["mode"]`` if set."""
        mode = self.settings.get("mode")
        return mode if isinstance(mode, str) else None


@dataclass(frozen=True)
class ModelsConfig:
    """Tracking networks.

    Attributes:
        default: checkpoint used when an init names no model; None: the shipped
            :func:`shipped_model_path`.
        named: model id (``InitRequest.model``) -> checkpoint path.
        use_imu: feed the IMU window to the inertial branch (fused head); False:
            the visual head, from the gyro prior when ``tracking.gyro_prior`` is on
            (the IMU then works through the prior).
        fold_batchnorm: fold BatchNorm into convolutions for inference (~15 % faster,
            same outputs).
        trace: run a frozen TorchScript trace of the network (same outputs; one C++
            call per forward, so Python threads beside it cannot stall it on the GIL).
        precision: ``float32``, ``bfloat16`` (the visual branch's convolutions and
            correlation in bf16, under autocast), ``int8`` (the visual head's int8
            graph beside the checkpoint, ``<stem>.int8.onnx``, made by ``python -m
            vipose.training.quantize``; ONNX Runtime, CPU; float32 without it) or
            ``auto`` (bf16 where native: CPUs with AMX, CUDA; else float32).
            docs/performance.md, "Precision" and "int8", has their speed and accuracy.
        runtime: ``torch`` (the traced forward) or ``onnxruntime`` (ONNX Runtime's
            CPU EP, float32; the ``[onnx]`` extra; torch, with a log line, where it
            cannot run). docs/performance.md, "Runtime", has the measurements.
    """

    default: str | None = None
    named: dict[str, str] = field(default_factory=dict)
    use_imu: bool = DEFAULT_FUSED_HEAD
    fold_batchnorm: bool = True
    trace: bool = True
    precision: str = "float32"
    runtime: str = DEFAULT_RUNTIME

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ConfigError(f"models.precision: expected one of {PRECISIONS}, "
                              f"got {self.precision!r}")
        if self.runtime not in RUNTIMES:
            raise ConfigError(f"models.runtime: expected one of {RUNTIMES}, "
                              f"got {self.runtime!r}")

    @property
    def default_path(self) -> str:
        """The default checkpoint's path (the shipped one when not configured)."""
        return self.default or str(shipped_model_path())


@dataclass(frozen=True)
class LimitsConfig:
    """Bounds on what clients may make the service hold or compute.

    Attributes:
        max_payload_bytes: any one received payload (frames, init requests), bytes.
        max_mesh_bytes: mesh file bytes in an init request or the catalogue.
        max_mesh_faces: faces of a mesh (the render mesh is simplified further).
        max_objects_per_rig: objects one rig may have registered on this instance.
        max_rigs: rigs this instance tracks at once (more are dropped and counted).
        max_predict_s: furthest ``?at=`` from an object's last pose, seconds.
        mesh_cache_size: loaded meshes kept in memory (LRU by content hash).
        query_queue: pending queries per queue (control: init/reset; read:
            pose/objects/stats) before new ones are dropped and counted.
        max_frame_pixels: width x height of a frame and of a CameraInfo, pixels
            (checked before any decode: a decoded frame is 3 bytes a pixel).
        max_mesh_vertices: vertices of a mesh (counted from its header or lines
            before it is parsed, and again after).
        max_texture_pixels: pixels of a mesh's texture (read from the image header
            before it is decoded).
        max_mesh_cache_bytes: memory of the cached meshes (their arrays and file
            bytes), bytes; least recently used ones are dropped beyond it.
        max_state_bytes: mesh files in the state directory, bytes; an init whose
            mesh would not fit is refused.
        rig_release_s: a rig with no object registered and no message for this
            long is forgotten (its slot, counters and logs freed), seconds.
        max_gyro_rad_s, max_accel_m_s2: largest plausible IMU reading per axis
            (a MEMS gyro's and accelerometer's full scale); samples beyond are
            dropped and counted.
        max_distance_m: largest plausible object distance from the camera, metres
            (init / reset poses beyond it are refused; a track that leaves it is lost).
        max_mesh_extent_m: largest plausible side of a mesh's bounding box, metres.
        reinit_tracking: an init may replace an object that is tracking (its mesh and
            pose: anyone reaching the service can take the object over); false: only
            a lost or stale object is re-initialised, a tracking one must be removed
            first (or reset).
        rig_frames_per_s, rig_imu_batches_per_s, rig_camera_infos_per_s: messages a
            second on one rig's image / IMU / camera info key; more are dropped and
            counted before decoding (a burst of one second's worth passes). 0: no limit.
        rig_control_queries_per_s, rig_read_queries_per_s: init / reset / remove and
            pose / objects queries a second on one rig's keys; more get ``reply_err``
            unavailable. 0: no limit.
        unknown_rig_messages_per_s: messages a second, per kind, of every rig id
            that holds no slot together (and queries naming no live rig: wildcards,
            stats); a churn of bogus ids is throttled as one. 0: no limit.
    """

    max_payload_bytes: int = 64 * 1024 * 1024
    max_mesh_bytes: int = 32 * 1024 * 1024
    max_mesh_faces: int = 500_000
    max_objects_per_rig: int = 16
    max_rigs: int = 16
    max_predict_s: float = 0.5
    mesh_cache_size: int = 32
    query_queue: int = 64
    max_frame_pixels: int = 4096 * 4096
    max_mesh_vertices: int = 1_000_000
    max_texture_pixels: int = 4096 * 4096
    max_mesh_cache_bytes: int = 512 * 1024 * 1024
    max_state_bytes: int = 256 * 1024 * 1024
    rig_release_s: float = 30.0
    max_gyro_rad_s: float = 35.0
    max_accel_m_s2: float = 160.0
    max_distance_m: float = 100.0
    max_mesh_extent_m: float = 10.0
    reinit_tracking: bool = True
    rig_frames_per_s: float = 200.0
    rig_imu_batches_per_s: float = 1000.0
    rig_camera_infos_per_s: float = 100.0
    rig_control_queries_per_s: float = 20.0
    rig_read_queries_per_s: float = 1000.0
    unknown_rig_messages_per_s: float = 200.0


@dataclass(frozen=True)
class TrackingConfig:
    """Per-rig tracking.

    Attributes:
        imu_window: K, samples in the network's IMU window (the paper's 200).
        imu_rate_hz: rate of the window's grid, Hz.
        imu_capacity_s: seconds of IMU kept per rig (>= imu_window / imu_rate_hz).
        imu_max_gap_s: longest gap bridged by interpolation, seconds.
        face_budget: faces of the render mesh of each object.
        stale_after_s: a tracking object with no new frame for this long reports
            status ``stale`` in queries, seconds.
        rig_idle_s: a rig with no frame for this long gets its worker thread (and
            GL context) released; it restarts on the next frame. Seconds.
        clock_reset_s: a frame this much older than the rig's last one is taken
            as a restarted sensor clock (accepted) rather than out of order, s.
        frame_queue: frames waiting per rig at most (1 = latest-frame-wins; 2
            also absorbs a burst of two frames within one step); a new frame
            into a full queue drops the oldest waiting one (counted ``stale``).
        reduced_decode: decode a JPEG frame at 1/2 or 1/4 size when every
            tracked object's crop window is at least that many times the
            network's input (the crops lose nothing; the decode takes ~0.6x).
        max_frame_lead_s: a frame stamped further than this ahead of the rig's
            sensor clock (its newest IMU sample or last processed frame, carried
            forward by the time since it arrived) is dropped (``ahead``) without
            moving the rig's clock, seconds.
        recover_s: a track the loss criterion declared lost is still stepped this
            long and comes back to ``tracking`` by itself when the criterion passes
            a full window again; then it holds its pose until an init or reset.
            Seconds; 0 = hold at once (the paper).
        iterations: network passes per frame: 2 or more renders again at the
            estimate and lets the visual head correct it (a render and a forward
            each; see docs/accuracy.md for what it buys).
        gyro_prior: start each step from the gyro prior (the previous pose with
            its orientation turned by the camera rotation the gyro measured since,
            its position kept in the camera frame) instead of the previous pose;
            rigs without IMU always start from the previous pose.
        prior_rotation_gain, prior_translation_gain: fractions of the network's
            residual rotation / translation applied from the gyro prior, in (0, 1]
            (a complementary filter: below 1 averages the network's per-frame
            noise; an error still shrinks by ``1 - gain`` each frame).
        prior_max_step_deg, prior_max_step_mm: the largest residual rotation
            (degrees) / translation (mm) per camera period applied from the
            prior; a longer one is shortened to it. 0 = no limit.
        prior_velocity: fraction in [0, 1] of the object's smoothed camera-frame
            velocity (from its last estimates) added to the prior's position: a
            constant-velocity model for the translation the gyro cannot see.
            0 = off.
        visibility_gate_lo, visibility_gate_hi: visible shares (0-1) for a
            network with a visibility head: from the prior, its residual is not
            applied where it sees less than ``_lo`` of the object, in full from
            ``_hi`` up, ramped between; a hidden object is then carried by the
            prior alone. 0, 0 = off (and any network without the head).
        translation_filter: predict each prior's position with the inertial
            Kalman filter (the accelerometer's double integral between frames,
            corrected by every visual estimate, which it also smooths) instead
            of ``prior_velocity``; rigs without IMU never use it.
        filter_accel_sigma: the filter's white acceleration (m/s^2/sqrt(Hz)) for
            what the model misses: an object moved by hand, accelerometer error.
        filter_lateral_mm, filter_depth_mm: one visual estimate's position error
            across and along the line of sight, mm.
        filter_gate: normalised innovation (3 dof) above which a visual estimate
            is down-weighted in proportion (inf = never).
        filter_visibility_lo, filter_visibility_hi: with a visibility head, a
            visual estimate counts for nothing in the filter under ``_lo``
            visible, in full from ``_hi`` up (0, 0 = off).
        filter_in_view_tau_s: time constant (s) with which the object's
            camera-frame velocity decays toward keeping it in view (inf = none).
        loss_min_frames: frames the loss criterion's window must hold before it
            may declare a loss (1 = the paper's: right after an init the first
            residuals alone judge it).
        revalidate_frames: after a gap of more than ``stale_after_s`` between a
            track's last pose and a frame, the object reports ``stale`` until the
            loss criterion has passed this many frames.
    """

    imu_window: int = 200
    imu_rate_hz: float = 200.0
    imu_capacity_s: float = 2.0
    imu_max_gap_s: float = 0.05
    face_budget: int = 4000
    stale_after_s: float = 1.0
    rig_idle_s: float = 60.0
    clock_reset_s: float = 5.0
    frame_queue: int = 2
    reduced_decode: bool = True
    max_frame_lead_s: float = 0.5
    revalidate_frames: int = 10
    # tracker.DEFAULT_LOSS_MIN_FRAMES (a test checks; importing the tracker here would
    # pull in the renderer)
    loss_min_frames: int = 10
    gyro_prior: bool = DEFAULT_GYRO_PRIOR
    recover_s: float = 1.0
    iterations: int = 1
    prior_rotation_gain: float = DEFAULT_PRIOR_ROTATION_GAIN
    prior_translation_gain: float = DEFAULT_PRIOR_TRANSLATION_GAIN
    prior_max_step_deg: float = 0.0 if DEFAULT_PRIOR_MAX_STEP is None else DEFAULT_PRIOR_MAX_STEP[0]
    prior_max_step_mm: float = 0.0 if DEFAULT_PRIOR_MAX_STEP is None else DEFAULT_PRIOR_MAX_STEP[1]
    prior_velocity: float = DEFAULT_PRIOR_VELOCITY
    visibility_gate_lo: float = DEFAULT_VISIBILITY_GATE[0]
    visibility_gate_hi: float = DEFAULT_VISIBILITY_GATE[1]
    translation_filter: bool = DEFAULT_TRANSLATION_FILTER
    filter_accel_sigma: float = TranslationFilter().accel_sigma
    filter_lateral_mm: float = TranslationFilter().lateral_sigma * 1e3
    filter_depth_mm: float = TranslationFilter().depth_sigma * 1e3
    filter_gate: float = TranslationFilter().gate
    filter_visibility_lo: float = TranslationFilter().visibility_ramp[0]
    filter_visibility_hi: float = TranslationFilter().visibility_ramp[1]
    filter_in_view_tau_s: float = TranslationFilter().in_view_tau_s

    def position_filter(self) -> TranslationFilter | None:
        """The tracker's inertial position filter these settings make (None: off)."""
        if not self.translation_filter:
            return None
        return TranslationFilter(
            self.filter_accel_sigma, self.filter_lateral_mm * 1e-3, self.filter_depth_mm * 1e-3,
            gate=self.filter_gate,
            visibility_ramp=(self.filter_visibility_lo, self.filter_visibility_hi),
            in_view_tau_s=self.filter_in_view_tau_s)


@dataclass(frozen=True)
class ThreadsConfig:
    """Threads.

    Attributes:
        torch: torch intra-op threads (``torch.set_num_threads``); 0 leaves
            torch's default. Shared by every rig worker.
        opencv: OpenCV threads (``cv2.setNumThreads``); 0 leaves OpenCV's default.
        gil_switch_ms: Python's thread switch interval (``sys.setswitchinterval``), ms:
            how long a busy thread (a rig worker in pyrender) may keep the GIL while
            a query thread waits for it; 0 leaves Python's default (5 ms).
    """

    torch: int = 1  # 2 threads beside the render thread on 2 cores can stall 10-100x
    opencv: int = 1
    gil_switch_ms: float = 1.0


ROS_NAMESPACE = re.compile(r"/?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*")
"""A ROS 2 namespace: tokens of letters, digits and _ (not starting with a digit)."""


@dataclass(frozen=True)
class Ros2Config:
    """ROS 2 output (docs/protocol.md, "ROS 2").

    Attributes:
        enabled: publish every tracking pose as a CDR ``geometry_msgs/msg/PoseStamped``
            on ``<namespace>/<rig>/<obj>/pose`` (and ``/tf``), on the Zenoh keys
            zenoh-bridge-ros2dds maps to those ROS 2 topics.
        namespace: ROS 2 namespace of the pose topics.
        tf: also a ``tf2_msgs/msg/TFMessage`` on ``/tf`` per pose (camera frame ->
            ``<rig>/<obj>``).
    """

    enabled: bool = False
    namespace: str = "/vipose_ros"
    tf: bool = True


PIN_MODES = ("off", "token", "first")
"""``security.pin_rigs``: off, token (the configured token), first (trust on first use)."""


@dataclass(frozen=True, repr=False)
class SecurityConfig:
    """Rig and control tokens (docs/security.md, "Rig and control tokens"): shared
    secrets carried in the Zenoh attachment of a rig's samples and of control queries.
    They stop peers that do not know them; Zenoh does not encrypt or authenticate them,
    so on an untrusted network they must travel under TLS (docs/security.md).

    Attributes:
        pin_rigs: ``off`` (default: any peer may feed any rig); ``token``: frames, IMU
            and CameraInfo of a rig must carry its token from ``rig_tokens`` (``"*"``:
            the token of every rig not listed; a rig with neither is refused);
            ``first``: a rig listed in ``rig_tokens`` as with ``token``, any other rig is
            pinned to the token its first sample carries, until no sample with that
            token came for ``tracking.rig_idle_s``. Samples without or with another
            token are dropped and counted (``*_dropped_unauthenticated``).
        rig_tokens: rig id (or ``"*"``) -> token.
        rig_tokens_file: a TOML or JSON file (``.json``) of the same mapping (merged
            over ``rig_tokens``), so that the secrets stay out of this file; relative
            to the config file.
        control_tokens: when any is set (here or in ``control_tokens_file``), init,
            reset and remove queries must carry one of them, else ``forbidden``.
        control_tokens_file: a file of control tokens, one per line (``#`` comments).
    """

    pin_rigs: str = "off"
    rig_tokens: dict[str, str] = field(default_factory=dict)
    rig_tokens_file: str | None = None
    control_tokens: tuple[str, ...] = ()
    control_tokens_file: str | None = None

    def __repr__(self) -> str:  # never the secrets (``vipose-service config --check``)
        return (f"SecurityConfig(pin_rigs={self.pin_rigs!r}, rig_tokens=<{len(self.rig_tokens)} "
                f"hidden>, rig_tokens_file={self.rig_tokens_file!r}, control_tokens="
                f"<{len(self.control_tokens)} hidden>, control_tokens_file="
                f"{self.control_tokens_file!r})")

    def load_rig_tokens(self) -> dict[str, str]:
        """``rig_tokens`` with ``rig_tokens_file`` merged over it (read now).
        Raises :class:`ConfigError`."""
        tokens = dict(self.rig_tokens)
        if self.rig_tokens_file:
            path = Path(self.rig_tokens_file)
            try:
                text = path.read_text(encoding="utf-8")
            except OSError as e:
                raise ConfigError(f"security.rig_tokens_file: cannot read {path}: "
                                  f"{e.strerror or e}") from None
            try:
                if path.suffix.lower() == ".json":
                    import json

                    data = json.loads(text)
                else:
                    data = tomllib.loads(text)
            except ValueError as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
                raise ConfigError(f"security.rig_tokens_file: {path} is not valid "
                                  f"{'JSON' if path.suffix.lower() == '.json' else 'TOML'}: "
                                  f"{e}") from None
            if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
                raise ConfigError(f"security.rig_tokens_file: {path}: expected a table of "
                                  'rig id -> token strings, e.g. drone1 = "..."')
            tokens.update(data)
        for rig, token in tokens.items():
            if rig != ALL and not is_valid_id(rig):
                raise ConfigError(f"security.rig_tokens: {rig!r} is not a rig id "
                                  "([A-Za-z0-9_-]{1,64}) or '*'")
            _check_token(f"security.rig_tokens[{rig}]", token)
        return tokens

    def load_control_tokens(self) -> tuple[str, ...]:
        """``control_tokens`` and the lines of ``control_tokens_file`` (read now).
        Raises :class:`ConfigError`."""
        tokens = list(self.control_tokens)
        if self.control_tokens_file:
            path = Path(self.control_tokens_file)
            try:
                lines = path.read_text(encoding="utf-8").splitlines()
            except OSError as e:
                raise ConfigError(f"security.control_tokens_file: cannot read {path}: "
                                  f"{e.strerror or e}") from None
            tokens += [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
        for i, token in enumerate(tokens):
            _check_token(f"security.control_tokens[{i}]", token)
        return tuple(tokens)


MIN_TOKEN_LEN = 16
"""Shortest token the service accepts in its config, characters."""


def _check_token(where: str, token: str) -> None:
    try:
        validate_token(token, where)
    except ProtocolError as e:
        raise ConfigError(f"{where}: {e.reason}") from None
    if len(token) < MIN_TOKEN_LEN:
        raise ConfigError(f"{where}: at least {MIN_TOKEN_LEN} characters, got {len(token)} "
                          "(make one with: python -c 'import secrets; "
                          "print(secrets.token_urlsafe(32))')")


@dataclass(frozen=True)
class ServiceConfig:
    """The whole configuration (see ``docs/service.md``).

    Attributes:
        instance: this instance's id (liveliness token, stats key, default state
            directory); None: :func:`default_instance`.
        prefix: key prefix.
        rigs: rig ids this instance owns, or ``["*"]`` for every rig.
        objects: object ids this instance owns (allow-list); empty: every object.
        state_dir: where registered objects, meshes and last poses are kept; None:
            ``$XDG_STATE_HOME/vipose/<instance>`` (``~/.local/state/...``).
        persist: False keeps no state at all.
        catalogue_dir: directory of ``<name>.glb|.ply|.obj|.stl`` meshes that init
            requests may name (beside the built-in objects); None: built-ins only.
        stats_interval_s: period of the stats publication, seconds (0: never).
        persist_interval_s: period of saving last poses, seconds.
        log_level, log_format: logging (text or one JSON object per line).
        gravity_pose: also publish every pose in a gravity-aligned frame (z up, from
            the rig's IMU attitude and T_cam_imu) on ``.../objects/<obj>/gravity_pose``.
        security: rig and control tokens (:class:`SecurityConfig`).
    """

    instance: str | None = None
    prefix: str = DEFAULT_PREFIX
    rigs: tuple[str, ...] = (ALL,)
    objects: tuple[str, ...] = ()
    state_dir: str | None = None
    persist: bool = True
    catalogue_dir: str | None = None
    stats_interval_s: float = 5.0
    persist_interval_s: float = 2.0
    log_level: str = "INFO"
    log_format: str = "text"
    gravity_pose: bool = False
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    models: ModelsConfig = field(default_factory=ModelsConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    threads: ThreadsConfig = field(default_factory=ThreadsConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    security: SecurityConfig = field(default_factory=SecurityConfig)

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def instance_id(self) -> str:
        """``instance`` or the host-name default."""
        return self.instance or default_instance()

    @property
    def all_rigs(self) -> bool:
        """True when this instance owns every rig (``rigs = ["*"]``)."""
        return ALL in self.rigs

    @property
    def state_path(self) -> Path | None:
        """The state directory, or None when persistence is off."""
        if not self.persist:
            return None
        if self.state_dir:
            return Path(self.state_dir).expanduser()
        return _default_state_root() / self.instance_id

    def owns_rig(self, rig: str) -> bool:
        """Whether ``rig`` is this instance's."""
        return self.all_rigs or rig in self.rigs

    def owns_object(self, obj: str) -> bool:
        """Whether object ``obj`` is this instance's (on a rig it owns)."""
        return not self.objects or obj in self.objects

    def replace(self, **changes: Any) -> ServiceConfig:
        """A copy with top-level fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- validation


def _positive(section: str, obj: Any, names: tuple[str, ...], allow_zero: bool = False) -> None:
    for name in names:
        value = getattr(obj, name)
        bad = isinstance(value, bool) or not isinstance(value, (int, float))
        if bad or not (value >= 0 if allow_zero else value > 0):
            want = ">= 0" if allow_zero else "> 0"
            raise ConfigError(f"{section}.{name}: expected a number {want}, got {value!r}")


def _validate(cfg: ServiceConfig) -> None:
    if cfg.instance is not None and not is_valid_id(cfg.instance):
        raise ConfigError(f"instance: expected an id matching [A-Za-z0-9_-]{{1,64}}, "
                          f"got {cfg.instance!r}")
    try:
        validate_prefix(cfg.prefix)
    except ProtocolError as e:
        raise ConfigError(f"prefix: {e.reason}") from None
    if not cfg.rigs:
        raise ConfigError('rigs: expected ["*"] or a list of rig ids, got []')
    for rig in cfg.rigs:
        if rig != ALL and not is_valid_id(rig):
            raise ConfigError(f"rigs: {rig!r} is not a rig id ([A-Za-z0-9_-]{{1,64}}) or '*'")
    if ALL in cfg.rigs and len(cfg.rigs) > 1:
        raise ConfigError('rigs: "*" already means every rig; list rig ids or "*" alone')
    for obj in cfg.objects:
        if not is_valid_id(obj):
            raise ConfigError(f"objects: {obj!r} is not an object id ([A-Za-z0-9_-]{{1,64}})")
    if cfg.log_level not in _LOG_LEVELS:
        raise ConfigError(f"log_level: expected one of {_LOG_LEVELS}, got {cfg.log_level!r}")
    if cfg.log_format not in _LOG_FORMATS:
        raise ConfigError(f"log_format: expected one of {_LOG_FORMATS}, got {cfg.log_format!r}")
    _positive("service", cfg, ("stats_interval_s",), allow_zero=True)
    _positive("service", cfg, ("persist_interval_s",))
    mode = cfg.zenoh.mode
    if "mode" in cfg.zenoh.settings and mode not in MODES:
        raise ConfigError(f"zenoh.mode: expected one of {MODES}, "
                          f"got {cfg.zenoh.settings['mode']!r}")
    for mid in cfg.models.named:
        if not is_valid_id(mid):
            raise ConfigError(f"models.named: {mid!r} is not a model id ([A-Za-z0-9_-]{{1,64}})")
    lim = cfg.limits
    _positive("limits", lim, ("max_payload_bytes", "max_mesh_bytes", "max_mesh_faces",
                              "max_objects_per_rig", "max_rigs", "max_predict_s",
                              "mesh_cache_size", "query_queue", "max_frame_pixels",
                              "max_mesh_vertices", "max_texture_pixels",
                              "max_mesh_cache_bytes", "max_state_bytes", "rig_release_s",
                              "max_gyro_rad_s", "max_accel_m_s2", "max_distance_m",
                              "max_mesh_extent_m"))
    _positive("limits", lim, ("rig_frames_per_s", "rig_imu_batches_per_s",
                              "rig_camera_infos_per_s", "rig_control_queries_per_s",
                              "rig_read_queries_per_s", "unknown_rig_messages_per_s"),
              allow_zero=True)
    if lim.max_mesh_bytes > lim.max_payload_bytes:
        raise ConfigError(f"limits.max_mesh_bytes ({lim.max_mesh_bytes}) exceeds "
                          f"limits.max_payload_bytes ({lim.max_payload_bytes}): an init "
                          "carrying such a mesh could never be received")
    tr = cfg.tracking
    _positive("tracking", tr, ("imu_window", "imu_rate_hz", "imu_capacity_s", "imu_max_gap_s",
                               "face_budget", "stale_after_s", "rig_idle_s", "clock_reset_s",
                               "frame_queue", "max_frame_lead_s", "iterations", "loss_min_frames"))
    _positive("tracking", tr, ("revalidate_frames", "recover_s", "prior_max_step_deg",
                               "prior_max_step_mm"), allow_zero=True)
    for name in ("prior_rotation_gain", "prior_translation_gain"):
        g = getattr(tr, name)
        if not 0.0 < g <= 1.0:
            raise ConfigError(f"tracking.{name}: expected a fraction in (0, 1], got {g}")
    if not 0.0 <= tr.prior_velocity <= 1.0:
        raise ConfigError(f"tracking.prior_velocity: expected a fraction in [0, 1], got "
                          f"{tr.prior_velocity}")
    _positive("tracking", tr, ("filter_accel_sigma", "filter_lateral_mm", "filter_depth_mm",
                               "filter_gate", "filter_in_view_tau_s"))
    try:
        dataclasses.replace(tr, translation_filter=True).position_filter()
    except ValueError as e:
        raise ConfigError(f"tracking.filter_*: {e}") from None
    if not 0.0 <= tr.visibility_gate_lo <= tr.visibility_gate_hi <= 1.0:
        raise ConfigError(f"tracking.visibility_gate_lo / _hi: expected 0 <= lo <= hi <= 1, "
                          f"got {tr.visibility_gate_lo}, {tr.visibility_gate_hi}")
    if tr.loss_min_frames > LOSS_WINDOW:
        raise ConfigError(f"tracking.loss_min_frames: at most the loss window's "
                          f"{LOSS_WINDOW} frames, got {tr.loss_min_frames} (a loss could "
                          "never be declared)")
    if tr.imu_capacity_s * tr.imu_rate_hz < tr.imu_window:
        raise ConfigError(
            f"tracking.imu_capacity_s: {tr.imu_capacity_s} s at {tr.imu_rate_hz} Hz holds fewer "
            f"than imu_window={tr.imu_window} samples; raise it to at least "
            f"{tr.imu_window / tr.imu_rate_hz:g} s")
    if tr.face_budget < 4:
        raise ConfigError(f"tracking.face_budget: expected >= 4, got {tr.face_budget}")
    _positive("threads", cfg.threads, ("torch", "opencv", "gil_switch_ms"), allow_zero=True)
    if not ROS_NAMESPACE.fullmatch(cfg.ros2.namespace):
        raise ConfigError(f"ros2.namespace: expected a ROS 2 namespace like /vipose_ros, got "
                          f"{cfg.ros2.namespace!r}")
    _validate_security(cfg.security)


def _validate_security(sec: SecurityConfig) -> None:
    if sec.pin_rigs not in PIN_MODES:
        raise ConfigError(f"security.pin_rigs: expected one of {PIN_MODES}, got {sec.pin_rigs!r}")
    rig_tokens = sec.load_rig_tokens()  # files read now: a bad one fails at start, not later
    sec.load_control_tokens()
    if sec.pin_rigs == "token" and not rig_tokens:
        raise ConfigError('security.pin_rigs = "token" needs rig_tokens (or rig_tokens_file): '
                          'rig id (or "*") -> token; without any, every rig would be refused')
    if rig_tokens and sec.pin_rigs == "off":
        raise ConfigError('security.rig_tokens are set but pin_rigs = "off": set pin_rigs = '
                          '"token" (or "first") to require them, or remove them')


# --------------------------------------------------------------------------- loading

_SECTIONS: dict[str, type] = {
    "models": ModelsConfig,
    "limits": LimitsConfig,
    "tracking": TrackingConfig,
    "threads": ThreadsConfig,
    "ros2": Ros2Config,
    "security": SecurityConfig,
}
_TOP_PATHS = ("state_dir", "catalogue_dir")
_TYPES: dict[type, tuple[type, ...]] = {int: (int,), float: (int, float), bool: (bool,),
                                        str: (str,)}


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(section: str, name: str, value: Any, hint: Any) -> Any:
    """Check a TOML value against the dataclass field's type (int, float, bool, str,
    str | None, tuple[str, ...], dict[str, str])."""
    where = f"{section}.{name}" if section else name
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        # X | None: TOML has no null, so the value is an X; "" also means None
        inner = next(a for a in args if a is not type(None))
        if value == "":
            return None
        return _coerce(section, name, value, inner)
    if origin is tuple:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{where}: expected a list of strings, got {value!r}")
        return tuple(value)
    if origin is dict:
        if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
            raise ConfigError(f"{where}: expected a table of strings, got {value!r}")
        return dict(value)
    ok = _TYPES.get(hint)
    if ok is None:
        raise ConfigError(f"{where}: unsupported type {hint}")  # a bug, not the user's
    if isinstance(value, bool) and hint is not bool or not isinstance(value, ok):
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r}")
    return float(value) if hint is float else value


def _resolve_path(value: str | None, base: Path | None) -> str | None:
    if value is None or base is None:
        return value
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (base / p))


def _section(cls: type, section: str, table: Any, base: Path | None) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{section}: expected a table, got {table!r}")
    hints = _field_types(cls)
    unknown = sorted(set(table) - set(hints))
    if unknown:
        raise ConfigError(f"{section}: unknown key(s) {unknown}; valid keys: {sorted(hints)}")
    values = {k: _coerce(section, k, v, hints[k]) for k, v in table.items()}
    if cls is ModelsConfig:
        if "default" in values:
            values["default"] = _resolve_path(values["default"], base)
        if "named" in values:
            values["named"] = {k: _resolve_path(v, base) for k, v in values["named"].items()}
    if cls is SecurityConfig:
        for key in ("rig_tokens_file", "control_tokens_file"):
            if key in values:
                values[key] = _resolve_path(values[key], base)
    return cls(**values)


def parse_config(data: Mapping[str, Any], base_dir: str | Path | None = None) -> ServiceConfig:
    """A :class:`ServiceConfig` from a parsed TOML document (a dict).

    ``base_dir``: directory that relative paths are resolved against (the config
    file's); None leaves them as given. Raises :class:`ConfigError`.
    """
    base = Path(base_dir) if base_dir is not None else None
    data = dict(data)
    hints = _field_types(ServiceConfig)
    values: dict[str, Any] = {}
    zen = data.pop("zenoh", {})
    if not isinstance(zen, dict):
        raise ConfigError(f"zenoh: expected a table, got {zen!r}")
    zen = dict(zen)
    zfile = zen.pop("config_file", None)
    if zfile is not None and not isinstance(zfile, str):
        raise ConfigError(f"zenoh.config_file: expected a path string, got {zfile!r}")
    values["zenoh"] = ZenohConfig(_resolve_path(zfile or None, base), zen)
    for name, cls in _SECTIONS.items():
        if name in data:
            values[name] = _section(cls, name, data.pop(name), base)
    top = {k for k in hints if k not in _SECTIONS and k != "zenoh"}
    unknown = sorted(set(data) - top)
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown}; valid top-level keys: {sorted(top)} "
                          f"and tables {sorted([*_SECTIONS, 'zenoh'])}")
    for k, v in data.items():
        values[k] = _coerce("", k, v, hints[k])
        if k in _TOP_PATHS:
            values[k] = _resolve_path(values[k], base)
    try:
        return ServiceConfig(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e)) from None


def load_config(path: str | Path | None) -> ServiceConfig:
    """Read a TOML config file (None: the defaults). Raises :class:`ConfigError`
    for an unreadable file, bad TOML or bad values."""
    if path is None:
        return ServiceConfig()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read config file {p}: {e.strerror or e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    try:
        return parse_config(data, base_dir=p.resolve().parent)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None


DEFAULT_CONFIG_TOML = '''\
# vipose-service configuration (TOML). Every key is optional; the values below
# are the defaults. Relative paths are relative to this file's directory.
# Command-line options (--listen, --connect, --mode, --zenoh-config, --prefix,
# --instance, --state-dir, --rig, --model) override this file.

# This instance's id: liveliness token <prefix>/@service/<instance>, stats key,
# default state directory. "" = the host name with non-id characters as "-".
instance = ""
prefix = "vipose"
# Rigs this instance owns: ["*"] (every rig) or ids, e.g. ["drone1", "drone2"].
rigs = ["*"]
# Objects this instance owns (allow-list); [] = every object.
objects = []
# Registered objects, their meshes and last poses; restored at the next start.
# "" = $XDG_STATE_HOME/vipose/<instance> (default ~/.local/state/vipose/<instance>).
state_dir = ""
persist = true
# Meshes that init requests may name: <dir>/<name>.glb|.ply|.obj|.stl, beside the
# built-in objects. "" = built-ins only.
catalogue_dir = ""
stats_interval_s = 5.0     # publish <prefix>/@service/<instance>/stats (0: never)
persist_interval_s = 2.0   # save last poses this often (inits and resets: at once)
log_level = "INFO"         # DEBUG, INFO, WARNING, ERROR
log_format = "text"        # text, or json (one object per line)
gravity_pose = false       # also <prefix>/<rig>/objects/<obj>/gravity_pose: the pose, z up

[zenoh]
# Passed through to zenoh: any key of zenoh's own config, nested as there, e.g.
#   connect.endpoints = ["tcp/192.168.1.10:7447"]  # routers/peers; retried while down
#   listen.endpoints = ["tcp/0.0.0.0:7447"]
#   scouting.multicast.enabled = false
#   transport.link.tls.root_ca_certificate = "/etc/vipose/ca.pem"
#   access_control.enabled = true
# config_file = "zenoh.json5"  # a zenoh config file as the base
# mode = "peer"                # peer (embedded, no router needed), client or router;
#                              # unset: the config_file's mode, else peer

[models]
default = ""               # "" = the shipped weights: <vipose.service>/weights/lite.pt
use_imu = false            # inertial branch (fused head); false: visual head from the gyro prior
fold_batchnorm = true      # fold BatchNorm for inference (same outputs, faster)
trace = true               # TorchScript trace of the network (same outputs; GIL-proof)
precision = "float32"      # float32, bfloat16 (autocast), int8 (<stem>.int8.onnx) or auto
runtime = "onnxruntime"    # or torch; onnxruntime: CPU, float32, the [onnx] extra (else torch)

[models.named]             # ids an InitRequest.model may name -> checkpoint path
# lite = "/opt/vipose/lite.pt"

[limits]
max_payload_bytes = 67108864   # any received payload (64 MiB)
max_mesh_bytes = 33554432      # mesh file in an init request or the catalogue (32 MiB)
max_mesh_faces = 500000
max_objects_per_rig = 16
max_rigs = 16
max_predict_s = 0.5            # furthest pose?at= from the object's last pose
mesh_cache_size = 32           # meshes kept loaded (LRU by content hash)
query_queue = 64               # pending queries per queue before new ones are dropped
max_frame_pixels = 16777216    # width x height of a frame / CameraInfo (4096 x 4096)
max_mesh_vertices = 1000000    # counted before parsing, and after
max_texture_pixels = 16777216  # a mesh texture's pixels (from its header, before decoding)
max_mesh_cache_bytes = 536870912  # memory of the cached meshes (512 MiB)
max_state_bytes = 268435456    # mesh files in the state directory (256 MiB)
rig_release_s = 30.0           # a rig without objects, silent this long, is forgotten
max_gyro_rad_s = 35.0          # plausible IMU per axis (2000 deg/s); beyond: dropped, counted
max_accel_m_s2 = 160.0         # (16 g)
max_distance_m = 100.0         # plausible object distance (init / reset / tracked poses)
max_mesh_extent_m = 10.0       # plausible mesh bounding-box side
reinit_tracking = true         # an init may replace a tracking object (false: remove it first)
rig_frames_per_s = 200.0       # per rig, per key; more: dropped, counted (0: no limit)
rig_imu_batches_per_s = 1000.0
rig_camera_infos_per_s = 100.0
rig_control_queries_per_s = 20.0   # init / reset / remove; more: reply_err unavailable
rig_read_queries_per_s = 1000.0    # pose / objects
unknown_rig_messages_per_s = 200.0  # per kind, every rig id without a slot together

[tracking]
imu_window = 200           # K samples per IMU window (the paper's 1 s at 200 Hz)
imu_rate_hz = 200.0
imu_capacity_s = 2.0       # IMU kept per rig (>= imu_window / imu_rate_hz)
imu_max_gap_s = 0.05       # longest gap interpolated across
face_budget = 4000         # faces of each object's render mesh
stale_after_s = 1.0        # no frame for this long: status "stale"
rig_idle_s = 60.0          # no frame for this long: worker + GL context released
clock_reset_s = 5.0        # a frame this much older = the sensor clock restarted
frame_queue = 2            # frames waiting per rig (1 = latest-frame-wins); full: oldest dropped
reduced_decode = true      # JPEG at 1/2 or 1/4 size when every crop window allows
max_frame_lead_s = 0.5     # a frame this far ahead of the rig's clock is dropped ("ahead")
revalidate_frames = 10     # after a gap: "stale" until the loss criterion passed this many
loss_min_frames = 10       # frames in the loss window before a loss may be declared (1 = paper)
gyro_prior = true          # start each step from the gyro-rotated previous pose (IMU rigs)
recover_s = 1.0            # a lost object is still tracked this long and may come back by itself
iterations = 1             # network passes per frame (2+: render again at the estimate, correct)
prior_rotation_gain = 0.25 # fraction of the network's residual rotation applied from the prior
prior_translation_gain = 1.0  # the same for translation (1 = the network alone)
prior_max_step_deg = 0.0   # longest residual rotation per frame from the prior (0 = no limit)
prior_max_step_mm = 0.0    # longest residual translation per frame from the prior (0 = no limit)
prior_velocity = 0.5       # share of the object's camera-frame velocity in the prior (0 = off)
visibility_gate_lo = 0.0   # visibility head: no residual from the prior under this visible share
visibility_gate_hi = 0.0   # ... and all of it from this share up (0, 0 = off; try 0.35, 0.65)
translation_filter = false  # true: the position from the inertial filter (IMU rigs; off: below)
filter_accel_sigma = 0.5    # m/s^2/sqrt(Hz) the filter's motion model misses (a held object)
filter_lateral_mm = 4.0     # one visual estimate's error across the line of sight
filter_depth_mm = 10.0      # ... and along it
filter_gate = 16.0          # normalised innovation above which an estimate is down-weighted
filter_visibility_lo = 0.3  # visibility head: an estimate counts for nothing under this share
filter_visibility_hi = 0.6  # ... and in full from this one up (0, 0 = off)
filter_in_view_tau_s = 0.25 # s: the camera-frame velocity decays toward keeping the object in view

[threads]
torch = 1                  # torch.set_num_threads; 0 = torch's default
opencv = 1                 # cv2.setNumThreads; 0 = OpenCV's default
gil_switch_ms = 1.0        # sys.setswitchinterval, ms (query threads wait less); 0 = Python's 5

[ros2]                     # poses as ROS 2 topics in CDR, on zenoh-bridge-ros2dds keys
enabled = false            # PoseStamped on <namespace>/<rig>/<obj>/pose (tracking poses only)
namespace = "/vipose_ros"
tf = true                  # and a TFMessage on /tf: camera frame -> <rig>/<obj>

[security]                 # shared secrets in the Zenoh attachment (docs/security.md, tokens)
pin_rigs = "off"           # off; token: a rig's frames / IMU / CameraInfo must carry its
                           # token; first: a rig not listed is pinned to its first token
rig_tokens = {}            # rig id (or "*": every other rig) -> token, e.g. { drone1 = "..." }
rig_tokens_file = ""       # TOML or .json file of rig -> token (keeps secrets out of here)
control_tokens = []        # set: init / reset / remove must carry one (else "forbidden")
control_tokens_file = ""   # a file of control tokens, one per line
'''
"""The default configuration, commented: what ``vipose-service config`` prints."""
