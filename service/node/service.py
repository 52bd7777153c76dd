"""The tracking service: Zenoh session, subscriptions, queryables, workers, lifecycle.

Threads (see docs/service.md):

- Zenoh's callback threads run :meth:`Service._on_image`, ``_on_imu``,
  ``_on_info`` and ``_on_query``: they decode and validate the payload, store it
  (frame slot, IMU buffer, intrinsics, query queue) and return. They never
  block and never call Zenoh.
- one worker per rig (:class:`.rig_worker.RigWorker`): tracking + pose publish;
- ``control``: init / reset / remove queries (mesh and model loading can take a while);
- ``read``: pose / objects / stats queries (so that a slow init never delays a
  pose answer);
- ``housekeeping``: periodic stats publication, saving last poses, asking a rig
  that sends frames without intrinsics for its camera info.

Usable in-process (tests): ``svc = Service(config, listen=[...]); svc.start();
...; svc.stop()``.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections.abc import Sequence

import cv2
import torch
import zenoh

from vipose.clients.gravity_output import GravityPoseOutput
from vipose.clients.ros2_bridge import Ros2PoseOutput
from vipose.protocol import codec
from vipose.protocol.errors import ProtocolError
from vipose.protocol.keys import (
    KeyKind,
    camera_info_key,
    event_key,
    parse_key,
    pose_key,
    service_attachment,
    service_token_key,
    stats_key,
    wildcard,
)
from vipose.protocol.limits import Limits
from vipose.protocol.messages import CameraImage, CameraInfo, ImuBatch, ObjectEvent, ServiceStats
from vipose.service.vision.camera import Intrinsics
from vipose.service.vision.renderer import rasterize_inline

from .auth import RigAuth
from .budgets import frame_problem, implausible_imu_rows, pixels_problem
from .catalogue import MeshCatalogue
from .config import ServiceConfig
from .heap import settle
from .logs import RateLimitedLog
from .model_cache import ModelCache, ModelError
from .queries import QueryHandlers
from .rates import Throttle
from .registry import Registry
from .replies import error_payload
from .rig_state import Frame, RigState
from .rig_worker import RigWorker, drop_frame
from .state_store import ObjectRecord, StateStore
from .stats import Stats
from .zenoh_config import build_zenoh_config

__all__ = ["Service", "ServiceError"]

log = logging.getLogger(__name__)
_rl = RateLimitedLog(log)

_CONTROL = ("init", "reset", "remove")
_INFO_REQUEST_PERIOD_S = 2.0


def _short_key(key: object, n: int = 200) -> str:
    text = str(key)
    return text if len(text) <= n else text[:n] + "..."


class ServiceError(RuntimeError):
    """The service cannot start (state directory locked, Zenoh session refused, ...)."""


class _Publishers:
    """Publishers declared once per key; poses drop under congestion (a newer pose
    follows), events block (a lost event must not vanish). Every sample carries
    ``attachment`` (the instance's :func:`~vipose.protocol.keys.service_attachment`)."""

    def __init__(self, session: zenoh.Session, prefix: str, stopping: threading.Event,
                 attachment: bytes | None = None) -> None:
        self.session = session
        self.prefix = prefix
        self.stopping = stopping
        self.attachment = attachment
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()

    def _get(self, key: str, block: bool) -> zenoh.Publisher:
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK if block
                    else zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.DATA_HIGH,
                    express=not block,
                    reliability=zenoh.Reliability.RELIABLE)
            return pub

    def _put(self, key: str, payload: bytes, block: bool) -> None:
        try:
            self._get(key, block).put(payload, attachment=self.attachment)
        except Exception:
            if not self.stopping.is_set():  # after close, puts fail by design
                raise

    def pose(self, rig: str, obj: str, payload: bytes) -> None:
        """Publish an encoded ObjectPose on the object's pose key."""
        self._put(pose_key(rig, obj, prefix=self.prefix), payload, False)

    def event(self, event: ObjectEvent) -> None:
        """Publish an ObjectEvent on the object's event key."""
        self._put(event_key(event.rig, event.object, prefix=self.prefix),
                  codec.encode(event), True)

    def close(self) -> None:
        """Undeclare every publisher."""
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        for pub in pubs:
            try:
                pub.undeclare()
            except Exception:
                log.debug("publisher undeclare failed", exc_info=True)


class Service:
    """One vipose-service instance (see the module docstring).

    Args:
        config: the configuration.
        connect, listen, zenoh_config_file, mode: the common Zenoh options
            (override the config's ``[zenoh]`` table; see :mod:`.zenoh_config`).
    """

    def __init__(self, config: ServiceConfig, *, connect: Sequence[str] = (),
                 listen: Sequence[str] = (), zenoh_config_file: str | None = None,
                 mode: str | None = None) -> None:
        self.config = config
        self.instance = config.instance_id
        self.prefix = config.prefix
        self._zenoh_args = {"connect": list(connect), "listen": list(listen),
                            "config_file": zenoh_config_file, "mode": mode}
        self.stats = Stats(self.instance)
        self.registry = Registry(config, self.stats)
        lim = config.limits
        self.catalogue = MeshCatalogue(
            config.catalogue_dir, face_budget=config.tracking.face_budget,
            max_bytes=lim.max_mesh_bytes, max_faces=lim.max_mesh_faces,
            cache_size=lim.mesh_cache_size, max_vertices=lim.max_mesh_vertices,
            max_texture_pixels=lim.max_texture_pixels, max_extent_m=lim.max_mesh_extent_m,
            max_cache_bytes=lim.max_mesh_cache_bytes)
        path = config.state_path
        self.models = ModelCache(config.models,
                                 onnx_cache=path / "onnx" if path is not None else None)
        self.store = StateStore(path) if path is not None else None
        self._limits = Limits(max_payload_bytes=lim.max_payload_bytes)
        self.rig_auth = RigAuth(config)
        self.throttle = Throttle(lim)
        self._stopping = threading.Event()
        self._started = False
        self._stopped = False
        self._session: zenoh.Session | None = None
        self._publishers: _Publishers | None = None
        self._declared: list = []
        self._token = None
        self._ros2: Ros2PoseOutput | None = None
        self._gravity: GravityPoseOutput | None = None
        self._control: queue.Queue = queue.Queue(maxsize=lim.query_queue)
        self._read: queue.Queue = queue.Queue(maxsize=lim.query_queue)
        self._threads: list[threading.Thread] = []
        self._kept: list[ObjectRecord] = []
        self._dirty = threading.Event()
        self._save_lock = threading.Lock()
        self._handlers: QueryHandlers | None = None

    # ------------------------------------------------------------------ lifecycle

    @property
    def session(self) -> zenoh.Session:
        """The open Zenoh session (after :meth:`start`)."""
        if self._session is None:
            raise ServiceError("service not started")
        return self._session

    def start(self) -> None:
        """Restore state, open the session, declare everything, start the threads.

        Raises :class:`ServiceError` (state directory in use, Zenoh refused the config
        or the endpoints); nothing is left running then.
        """
        if self._started:
            raise ServiceError("already started")
        self._started = True
        cfg = self.config
        rasterize_inline()  # before any rig worker makes its GL context
        if cfg.threads.torch:
            torch.set_num_threads(cfg.threads.torch)
        if cfg.threads.opencv:
            cv2.setNumThreads(cfg.threads.opencv)
        if cfg.threads.gil_switch_ms:
            sys.setswitchinterval(cfg.threads.gil_switch_ms / 1e3)
        try:
            self._restore()
            zconf = build_zenoh_config(cfg.zenoh, prefix=self.prefix, **self._zenoh_args)
            try:
                self._session = zenoh.open(zconf)
            except Exception as e:
                raise ServiceError(f"cannot open the Zenoh session: {e}. Check the endpoints "
                                   "(--listen/--connect: is the port free, the address "
                                   "local?) and the [zenoh] settings") from None
            self._publishers = _Publishers(self._session, self.prefix, self._stopping,
                                           service_attachment(self.instance))
            self._handlers = QueryHandlers(cfg, self.registry, self.catalogue, self.models,
                                           self.store, self.stats, self._publish_event,
                                           self.save_state, self.stats_snapshot,
                                           self._wake)
            self._declare()
            if cfg.ros2.enabled:  # the poses this instance publishes, as ROS 2 topics
                self._ros2 = Ros2PoseOutput(self._session, prefix=self.prefix,
                                            namespace=cfg.ros2.namespace, tf=cfg.ros2.tf,
                                            local_only=True)
            if cfg.gravity_pose:  # the same poses in a z-up frame, beside them
                self._gravity = GravityPoseOutput(self._session, prefix=self.prefix,
                                                  max_gap_s=cfg.tracking.imu_max_gap_s,
                                                  local_only=True)
        except BaseException:
            self._teardown()
            raise
        for name, target, args in (("control", self._query_loop, (self._control,)),
                                   ("read", self._query_loop, (self._read,)),
                                   ("housekeeping", self._housekeeping, ())):
            t = threading.Thread(target=target, args=args, name=f"vipose-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self._log_ready()
        settle("service started")

    def _log_ready(self) -> None:
        cfg = self.config
        try:
            model_note = ""
            self.models.get(cfg.models.default_path)
        except ModelError as e:
            model_note = f"; WARNING: default model unavailable, inits without a model id " \
                         f"will be refused until it exists: {e}"
        log.info("vipose-service %s ready: prefix %s, rigs %s, objects %s, state %s, "
                 "%d object(s) restored, zenoh %s%s", self.instance, self.prefix,
                 "all" if cfg.all_rigs else ",".join(cfg.rigs),
                 ",".join(cfg.objects) if cfg.objects else "all",
                 self.store.directory if self.store else "off", self.registry.n_objects(),
                 self._zenoh_summary(), model_note)
        if model_note:
            log.warning("default model %s is not usable yet: %s", cfg.models.default_path,
                        model_note.split(": ", 1)[-1])

    def _zenoh_summary(self) -> str:
        a = self._zenoh_args
        mode = a["mode"] or self.config.zenoh.mode or "peer"
        parts = [mode]
        if a["listen"]:
            parts.append("listen " + ",".join(a["listen"]))
        if a["connect"]:
            parts.append("connect " + ",".join(a["connect"]))
        return " ".join(parts)

    def _restore(self) -> None:
        if self.store is None:
            return
        try:
            self.store.open()
        except Exception as e:
            raise ServiceError(str(e)) from None
        records = self.store.load_objects()
        if not records:
            return
        n, self._kept = self.registry.restore(records, self.catalogue, self.models, self.store)
        log.info("restored %d object(s) from %s (status stale until their next frame or an "
                 "init)%s", n, self.store.objects_file,
                 f"; {len(self._kept)} record(s) kept aside (not owned or not loadable)"
                 if self._kept else "")

    def _declare(self) -> None:
        s = self.session
        cfg = self.config
        rigs = [None] if cfg.all_rigs else list(cfg.rigs)
        objs = list(cfg.objects) or [None]
        p = self.prefix
        subs = ((KeyKind.CAMERA_IMAGE, self._on_image), (KeyKind.IMU, self._on_imu),
                (KeyKind.CAMERA_INFO, self._on_info))
        for rig in rigs:
            for kind, cb in subs:
                self._declared.append(s.declare_subscriber(wildcard(kind, rig=rig, prefix=p), cb))
        for rig in rigs:
            for obj in objs:
                for kind in (KeyKind.INIT, KeyKind.RESET, KeyKind.REMOVE, KeyKind.POSE):
                    key = wildcard(kind, rig=rig, obj=obj, prefix=p)
                    self._declared.append(s.declare_queryable(key, self._query_cb(kind.value)))
            self._declared.append(s.declare_queryable(wildcard(KeyKind.OBJECTS, rig=rig, prefix=p),
                                                      self._query_cb("objects")))
        self._declared.append(s.declare_queryable(stats_key(self.instance, prefix=p),
                                                  self._query_cb("stats")))
        self._token = s.liveliness().declare_token(service_token_key(self.instance, prefix=p))

    def stop(self, timeout: float = 1.5) -> None:
        """Stop within about ``timeout`` seconds: undeclare, join the threads, save the
        state, close the session. Idempotent."""
        if self._stopped or not self._started:
            return
        self._stopped = True
        deadline = time.monotonic() + timeout
        self._stopping.set()
        for d in self._declared:  # no new samples or queries from here on
            try:
                d.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        workers = []
        for state in self.registry.rigs():
            state.slot.close()
            with state.lock:
                if state.worker is not None:
                    workers.append(state.worker)
        for t in [*workers, *self._threads]:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                log.warning("thread %s did not stop in time; leaving it (daemon)", t.name)
        for q in (self._control, self._read):  # queries that came in late: say so
            while True:
                try:
                    _kind, query = q.get_nowait()
                except queue.Empty:
                    break
                with query:
                    query.reply_err(error_payload("unavailable",
                                                  f"service {self.instance} is stopping"))
        try:
            self.save_state(final=True)
        except Exception:
            log.exception("saving the state at stop failed; the last poses since the previous "
                          "save are lost")
        self._teardown()
        log.info("vipose-service %s stopped", self.instance)

    def _teardown(self) -> None:
        for output in (self._ros2, self._gravity):
            if output is not None:
                output.close()
        self._ros2 = self._gravity = None
        if self._publishers is not None:
            self._publishers.close()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                log.debug("token undeclare failed", exc_info=True)
            self._token = None
        for d in self._declared:
            try:
                d.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        if self._session is not None:
            try:
                self._session.close()
            except Exception:
                log.debug("session close failed", exc_info=True)
        if self.store is not None:
            self.store.close()

    def __enter__(self) -> Service:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ state

    def save_state(self, final: bool = False, prune: bool = False) -> None:
        """Write registered objects and last poses (atomically) to the state directory;
        ``final`` or ``prune``: also delete mesh files no record refers to (only from
        the control thread or at stop, so never under an init that is saving one)."""
        if self.store is None:
            return
        with self._save_lock:
            self._dirty.clear()
            records = self.registry.records()
            self.store.save_objects([*records, *self._kept])
            if final or prune:
                keep = [(r.mesh["sha256"], r.mesh["file_type"]) for r in [*records, *self._kept]
                        if "sha256" in r.mesh]
                self.store.prune_meshes(keep)

    def _mark_dirty(self) -> None:
        self._dirty.set()

    def stats_snapshot(self) -> ServiceStats:
        """Counters (own plus IMU buffers', objects, rigs, caches) and latencies."""
        extra: dict[str, int] = {}
        rigs = self.registry.rigs()
        n_objects = 0
        for state in rigs:
            with state.lock:
                imu = state.imu.stats
                n = len(state.objects)
            n_objects += n
            extra[f"objects--{state.rig}"] = n
            for k, v in imu.items():
                extra[f"imu_{k}"] = extra.get(f"imu_{k}", 0) + v
                extra[f"imu_{k}--{state.rig}"] = v
        extra.update({"rigs": len(rigs), "objects": n_objects,
                      "meshes_cached": self.catalogue.cached,
                      "mesh_loads": self.catalogue.loads,
                      "models_loaded": len(self.models.loaded()),
                      "queries_pending": self._control.qsize() + self._read.qsize()})
        return self.stats.snapshot(extra)

    # ------------------------------------------------------------------ callbacks

    def _rig_of(self, sample: zenoh.Sample) -> str | None:
        try:
            return parse_key(str(sample.key_expr), prefix=self.prefix).rig
        except ProtocolError:
            return None

    def _rig_state(self, rig: str) -> RigState | None:
        if not self.config.owns_rig(rig):
            return None
        state = self.registry.get(rig)
        if state is None or state.released:
            state = self.registry.get_or_create(rig)
        return state

    def _no_slot(self, rig: str | None) -> bool:
        """A message of a rig that is not live while every slot is held by rigs that
        stand above it (:mod:`.registry`): dropped before it is decoded (a flood of
        bogus ids costs a key parse each)."""
        if rig is None or self.registry.has_room(rig):
            return False
        self.registry.refuse(rig)
        return True

    def _throttled(self, kind: str, rig: str | None, key: object) -> bool:
        """Whether a message of ``kind`` on ``rig``'s key is over its rate (:mod:`.rates`):
        then counted (``frames_dropped_throttled``, ``<kind>_dropped_throttled``, per rig
        for a live rig) and logged, rate-limited, before anything is decoded."""
        state = self.registry.get(rig) if rig is not None else None
        if self.throttle.allow(kind, state.buckets if state is not None else None):
            return False
        live = rig if state is not None else None
        if kind == "frames":
            self.stats.inc("frames_in", rig=live)
            drop_frame(self.stats, live, "throttled")
        else:
            self.stats.inc("imu_batches_in" if kind == "imu" else "camera_info_in", rig=live)
            self.stats.inc(f"{kind}_dropped_throttled", rig=live)
        _rl.warning(self._log_key(f"throttle-{kind}", rig), "%s: dropped: over %s (a "
                    "flood, or a publisher faster than the limit: raise it)",
                    _short_key(key), self.throttle.describe(kind, state is not None))
        return True

    def _log_key(self, kind: str, rig: str | None) -> str:
        """A rate-limited log's key: per rig for a rig with objects (or listed in
        ``rigs``), one for every other id (a churn of bogus ids, which turns over the
        live slots too, logs once per interval, not once per id)."""
        return f"{kind}-{rig}" if rig is not None and self.registry.tracked(rig) \
            else f"{kind}-?"

    def _authentic(self, kind: str, rig: str | None, key: object,
                   attachment: zenoh.ZBytes | None) -> bool:
        """Whether a sample on ``rig``'s sensor keys carries the rig's token
        (``security.pin_rigs``); if not, it is counted (``<kind>_dropped_unauthenticated``,
        totals only: never a counter per id) and logged, rate-limited, once per kind."""
        if not self.rig_auth.enabled:
            return True
        reason = self.rig_auth.allow(rig, attachment.to_bytes() if attachment is not None
                                     else None)
        if reason is None:
            return True
        if kind == "frames":
            self.stats.inc("frames_in")
            drop_frame(self.stats, None, "unauthenticated")
        else:
            self.stats.inc("imu_batches_in" if kind == "imu" else "camera_info_in")
            self.stats.inc(f"{kind}_dropped_unauthenticated")
        what = {"no_token": "it carries no rig token",
                "wrong_token": "its token is not the rig's",
                "no_rig_token": "security.rig_tokens has no token for this rig (nor \"*\")",
                "pin_limit": "too many rigs pinned (security.pin_rigs = \"first\")"}[reason]
        _rl.warning(f"unauth-{kind}", "%s: dropped (%s; security.pin_rigs = %s). A rig's "
                    "publisher sends its token with --token-file / SensorPublisher(token=...)",
                    _short_key(key), what, self.rig_auth.mode)
        return False

    def _on_image(self, sample: zenoh.Sample) -> None:
        try:
            t = time.perf_counter()
            rig = self._rig_of(sample)
            if not self._authentic("frames", rig, sample.key_expr, sample.attachment):
                return
            if self._throttled("frames", rig, sample.key_expr):
                return
            if self._no_slot(rig):
                self.stats.inc("frames_in")
                drop_frame(self.stats, None, "rig_limit")
                return
            try:
                msg = codec.decode(sample.payload.to_bytes(), CameraImage, limits=self._limits)
            except ProtocolError as e:
                self.stats.inc("frames_in", rig=rig)
                drop_frame(self.stats, rig, "decode")
                _rl.warning(self._log_key("img", rig), "%s: camera image dropped: %s. Fix the "
                            "publisher (CameraImage, see the README's key table)",
                            sample.key_expr, e)
                return
            problem = frame_problem(msg.encoding, msg.width, msg.height, msg.data,
                                    self.config.limits.max_frame_pixels)
            if problem is not None:
                # Refused here, before the frame reaches the rig's slot: no decode, no
                # header scan in the worker, no real frame pushed out by it.
                self.stats.inc("frames_in", rig=rig)
                drop_frame(self.stats, rig, problem[0])
                _rl.warning(self._log_key("imgbudget", rig), "%s: camera image dropped "
                            "before decoding: %s. Fix the publisher (the header must state "
                            "the message's width x height)", sample.key_expr, problem[1])
                return
            # A valid frame may make the rig (and its per-rig counters) live: counted after.
            state = self._rig_state(rig) if rig is not None else None
            self.stats.inc("frames_in", rig=rig)
            if state is None:
                drop_frame(self.stats, rig, "rig_limit")
                return
            with state.lock:
                state.heard = True
                state.last_heard = time.monotonic()
                has_info = state.info is not None
                clock = state.clock_ns(time.monotonic())
                latest = state.last_stamp if state.last_stamp is not None \
                    else state.imu.newest_ns
                verdict = state.lead.check(int(msg.stamp_ns), clock, time.monotonic(), latest)
            if verdict in ("ahead", "behind"):
                # Here, not in the worker: a flood of them never pushes the camera's
                # real frames out of the slot, nor moves the rig's clock.
                drop_frame(self.stats, rig, "ahead" if verdict == "ahead" else "out_of_order")
                _rl.warning(self._log_key(verdict, rig), "rig %s: frame %d dropped: stamped "
                            "%.3f s %s the rig's clock (its newest IMU sample or last "
                            "frame); the clock is not moved (a restarted or stepped sensor "
                            "clock is followed once its frames have come for 1 s with none "
                            "on the old clock). Camera and IMU must share one clock", rig,
                            msg.stamp_ns, abs(msg.stamp_ns - (clock or 0)) / 1e9,
                            "ahead of" if verdict == "ahead" else "behind")
                return
            if not has_info:
                # Dropped here, not in the worker: no thread (and no GL context) for a
                # rig whose frames cannot be used yet.
                drop_frame(self.stats, rig, "no_camera_info")
                _rl.warning(self._log_key("noinfo", rig), "rig %s: frame dropped: no "
                            "CameraInfo received yet. Publish the rig's intrinsics on %s "
                            "(CameraInfo: width, height, K, D, T_cam_imu) before or with its "
                            "frames", rig,
                            camera_info_key(rig, prefix=self.prefix))
                return
            if state.slot.put(Frame(msg, t, clock_step=verdict == "jump")):
                drop_frame(self.stats, rig, "stale")
            self._ensure_worker(state)
        except Exception:  # a bug here must not reach Zenoh's thread
            log.exception("image callback failed")

    def _wake(self, state: RigState) -> threading.Event:
        """Objects changed on ``state``: make sure its worker runs and let it warm up;
        the event is set when it has."""
        self._ensure_worker(state, heard=False)
        return state.slot.poke()

    def _ensure_worker(self, state: RigState, heard: bool = True) -> None:
        with state.lock:
            state.heard = state.heard or heard
            if self._stopping.is_set():
                return
            if state.worker is None or not state.worker.is_alive():
                state.slot.reopen()
                worker = RigWorker(state, self.config, self.stats, self._publishers,
                                   self._stopping, self._mark_dirty)
                state.worker = worker
                worker.start()

    def _on_imu(self, sample: zenoh.Sample) -> None:
        rig = None
        try:
            rig = self._rig_of(sample)
            if not self._authentic("imu", rig, sample.key_expr, sample.attachment):
                return
            if self._throttled("imu", rig, sample.key_expr):
                return
            if self._no_slot(rig):  # (its samples are not counted: it was not decoded)
                self.stats.inc("imu_batches_in")
                self.stats.inc("imu_dropped_rig_limit")
                return
            try:
                msg = codec.decode(sample.payload.to_bytes(), ImuBatch, limits=self._limits)
            except ProtocolError as e:
                self.stats.inc("imu_batches_in", rig=rig)
                self.stats.inc("imu_decode_errors", rig=rig)
                _rl.warning(self._log_key("imu", rig), "%s: IMU batch dropped: %s. Fix the "
                            "publisher (ImuBatch, see the README's key table)",
                            sample.key_expr, e)
                return
            state = self._rig_state(rig) if rig is not None else None
            self.stats.inc("imu_batches_in", rig=rig)
            if state is None:
                # batches and their samples: every sample sent is accepted by the IMU
                # buffer (imu_received and its reasons) or in a counted drop
                self.stats.inc("imu_dropped_rig_limit", rig=rig)
                self.stats.inc("imu_samples_dropped_rig_limit", len(msg), rig=rig)
                return
            stamps, accel, gyro, quat = msg.stamp_ns, msg.accel, msg.gyro, msg.orientation
            bad = implausible_imu_rows(accel, gyro, self.config.limits.max_accel_m_s2,
                                       self.config.limits.max_gyro_rad_s)
            if bad.any():
                # beyond a MEMS sensor's full scale: not a reading; the rest is kept
                self.stats.inc("imu_samples_implausible", int(bad.sum()), rig=rig)
                _rl.warning(self._log_key("imurange", rig), "%s: %d IMU sample(s) dropped: "
                            "beyond limits.max_accel_m_s2=%g / max_gyro_rad_s=%g (m/s^2, "
                            "rad/s per axis)", sample.key_expr, int(bad.sum()),
                            self.config.limits.max_accel_m_s2,
                            self.config.limits.max_gyro_rad_s)
                ok = ~bad
                stamps, accel, gyro, quat = stamps[ok], accel[ok], gyro[ok], quat[ok]
            with state.lock:
                state.heard = True
                state.last_heard = time.monotonic()
                now = time.monotonic()
                clock = state.clock_ns(now)
                latest = state.imu.newest_ns if state.imu.newest_ns is not None \
                    else state.last_stamp
                verdict = state.imu_lead.check(int(stamps.max()), clock, now, latest) \
                    if len(stamps) else "ok"
                if verdict in ("ok", "jump") and len(stamps):
                    state.imu.add(stamps, accel, gyro, quat)
                    state.gyro.add(stamps, gyro)
                    state.imu_heard = now
            if verdict in ("ahead", "behind"):
                # A batch far ahead would push every held sample out (a forged one
                # stamped +4 s made the real ones too old for 4 s); one far behind
                # would be taken as a restarted IMU clock. Followed once confirmed.
                self.stats.inc("imu_dropped_off_clock", rig=rig)
                self.stats.inc("imu_samples_dropped_off_clock", len(stamps), rig=rig)
                _rl.warning(self._log_key("imuclock", rig), "%s: IMU batch dropped: stamped "
                            "%.3f s %s the rig's clock (its newest IMU sample or last frame; a "
                            "stepped or restarted clock is followed once its batches have "
                            "come for 1 s with none on the old clock)", sample.key_expr,
                            abs(int(stamps.max()) - (clock or 0)) / 1e9,
                            "ahead of" if verdict == "ahead" else "behind")
        except Exception:
            self.stats.inc("imu_callback_errors", rig=rig)  # a batch lost to a bug: counted
            log.exception("IMU callback failed")

    def _on_info(self, sample: zenoh.Sample) -> None:
        try:
            self._take_info(str(sample.key_expr), sample.payload.to_bytes(), sample.attachment)
        except Exception:
            log.exception("camera info callback failed")

    def _take_info(self, key: str, data: bytes, attachment: zenoh.ZBytes | None) -> None:
        try:
            rig = parse_key(key, prefix=self.prefix).rig
        except ProtocolError:
            rig = None
        if not self._authentic("camera_info", rig, key, attachment):
            return
        if self._throttled("camera_info", rig, key):
            return
        if self._no_slot(rig):
            self.stats.inc("camera_info_in")
            self.stats.inc("camera_info_dropped_rig_limit")
            return
        try:
            msg = codec.decode(data, CameraInfo, limits=self._limits)
            over = pixels_problem(msg.width, msg.height, self.config.limits.max_frame_pixels,
                                  "the camera")
            if over is not None:
                raise ValueError(over)
            intr = Intrinsics.from_camera_info(msg)
        except (ProtocolError, ValueError) as e:
            self.stats.inc("camera_info_in", rig=rig)
            self.stats.inc("camera_info_errors", rig=rig)
            _rl.warning(self._log_key("info", rig), "%s: camera info dropped: %s. Fix the "
                        "publisher (CameraInfo: K without skew, fx, fy > 0)", key, e)
            return
        state = self._rig_state(rig) if rig is not None else None
        self.stats.inc("camera_info_in", rig=rig)
        if state is None:
            return
        with state.lock:
            state.heard = True
            state.last_heard = time.monotonic()
            changed = state.set_camera_info(msg, intr)
            first = state.info_seq == 1
        if changed:
            # A rig's first intrinsics share one log key (a churn of new ids logs once
            # per interval, as "new rig" does); a live rig's later changes have their own.
            _rl.log(logging.INFO, "camera-first" if first else f"camera-{rig}",
                    "rig %s: camera %dx%d fx=%.1f fy=%.1f cx=%.1f cy=%.1f%s", rig, intr.width,
                    intr.height, intr.fx, intr.fy, intr.cx, intr.cy,
                    "" if msg.T_cam_imu is not None
                    else " (no T_cam_imu: camera and IMU taken as aligned)")

    def _query_cb(self, kind: str):
        q = self._control if kind in _CONTROL else self._read

        group = "control" if kind in _CONTROL else "read"

        def on_query(query: zenoh.Query) -> None:
            try:
                if self._query_throttled(group, query):
                    return
                q.put_nowait((kind, query))
            except queue.Full:
                # Dropping the query finalises it: the asker sees no reply at once.
                self.stats.inc("queries_dropped")
                _rl.warning(f"qfull-{kind}", "%s query %s dropped: %d queries pending; the "
                            "service is overloaded (raise limits.query_queue or add an "
                            "instance)", kind, query.key_expr, q.maxsize)
            except Exception:
                log.exception("query callback failed")

        return on_query

    def _query_throttled(self, group: str, query: zenoh.Query) -> bool:
        """Whether a query is over its rig's (or the shared) rate, :mod:`.rates`: then
        counted (``queries_throttled``) and answered ``reply_err`` unavailable here,
        without a queue slot (a wildcard init / reset / remove: no answer, as ever)."""
        key = str(query.key_expr)
        try:
            rig = parse_key(key, prefix=self.prefix).rig
        except ProtocolError:
            rig = None
        state = self.registry.get(rig) if rig is not None else None
        if self.throttle.allow(group, state.buckets if state is not None else None):
            return False
        self.stats.inc("queries_throttled", rig=rig if state is not None else None)
        what = self.throttle.describe(group, state is not None)
        _rl.warning(self._log_key(f"throttle-{group}", rig), "%s query %s refused: over %s",
                    group, _short_key(key), what)
        if group == "read" or ("*" not in key and "$" not in key):
            with query:
                query.reply_err(error_payload("unavailable", f"rate limited: over {what}; "
                                              "retry later"))
        return True

    # ------------------------------------------------------------------ threads

    def _query_loop(self, q: queue.Queue) -> None:
        assert self._handlers is not None
        while not self._stopping.is_set():
            try:
                kind, query = q.get(timeout=0.1)
            except queue.Empty:
                continue
            self._handlers.handle(kind, query)

    def _publish_event(self, event: ObjectEvent) -> None:
        if self._publishers is not None:
            self._publishers.event(event)

    def _housekeeping(self) -> None:
        cfg = self.config
        now = time.monotonic()
        next_stats = now + cfg.stats_interval_s if cfg.stats_interval_s else float("inf")
        next_save = now + cfg.persist_interval_s
        next_info = now + _INFO_REQUEST_PERIOD_S
        while not self._stopping.wait(0.05):
            now = time.monotonic()
            try:
                if now >= next_stats:
                    next_stats = now + cfg.stats_interval_s
                    self.session.put(stats_key(self.instance, prefix=self.prefix),
                                     codec.encode(self.stats_snapshot()))
                if now >= next_save:
                    next_save = now + cfg.persist_interval_s
                    if self._dirty.is_set():
                        self.save_state()
                if now >= next_info:
                    next_info = now + _INFO_REQUEST_PERIOD_S
                    self._request_missing_infos()
                    self.registry.release_idle(cfg.limits.rig_release_s)
            except Exception:
                if not self._stopping.is_set():
                    log.exception("housekeeping failed (stats / state save); retrying")

    def _request_missing_infos(self) -> None:
        """Ask rigs that send frames without intrinsics for them (camera/info is also a
        queryable of the rig, docs/design.md); replies arrive like published infos."""
        for state in self.registry.rigs():
            with state.lock:
                missing = state.info is None and state.heard
            if not missing:
                continue
            key = camera_info_key(state.rig, prefix=self.prefix)

            def on_reply(reply: zenoh.Reply, key: str = key) -> None:
                try:
                    if reply.ok is not None:
                        self._take_info(str(reply.ok.key_expr), reply.ok.payload.to_bytes(),
                                        reply.ok.attachment)
                except Exception:
                    log.exception("camera info reply failed")

            self.session.get(key, on_reply, timeout=1.0)
