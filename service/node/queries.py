"""Answers to the service's queries (run on the service's query threads, never in a
Zenoh callback).

- ``init`` (``InitRequest``) and ``reset`` (``ResetRequest``): a selector with
  wildcards (``get <p>/**``) gets no answer from them; a request that cannot be
  decoded or names another object than its key gets ``reply_err``
  (``ErrorReply`` bad_request); a reset of an unregistered object gets
  ``reply_err`` not_found; a request that was understood but is refused (bad
  or oversized mesh, unknown catalogue name or model, pose behind the camera,
  unknown rig, object limit) gets ``Reply(ok=False, error=...)``; success
  ``Reply(ok=True, details=...)``. An init of a registered object
  re-initialises it (mesh and pose replaced): that is how a client recovers a
  lost object, and how a restored (stale) object is confirmed.
- ``remove`` (``RemoveRequest``): the object stops being tracked and is
  forgotten (registration, pose, persisted mesh); a ``removed`` event is
  published; an unregistered object gets ``reply_err`` not_found (as reset).
- ``pose``: the latest ``ObjectPose`` (status tracking, lost, uninitialised or
  stale); ``?at=<stamp_ns>`` predicts it to that sensor time from the rig's
  gyro samples since the pose's frame (rotation only, see
  :mod:`vipose.service.vision.imu_propagation`), within ``limits.max_predict_s``.
  A wildcard selector (``<p>/drone1/objects/*/pose``) gets one reply per
  matching object.
- ``objects``: an ``ObjectList`` per matching rig.
- ``stats``: the ``ServiceStats``.

With ``security.control_tokens`` set, init / reset / remove without one of them in
the query's attachment get ``reply_err`` forbidden before anything is decoded
(:mod:`.auth`).

Concrete keys naming something unknown get ``reply_err`` not_found; wildcard
selectors that match nothing get no reply (as in any Zenoh storage).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from vipose.protocol import codec
from vipose.protocol.errors import ProtocolError
from vipose.protocol.keys import (
    KeyKind,
    ParsedKey,
    init_key,
    objects_key,
    parse_at,
    parse_key,
    pose_key,
    stats_key,
)
from vipose.protocol.limits import Limits
from vipose.protocol.messages import (
    InitRequest,
    ObjectEvent,
    ObjectList,
    ObjectStatus,
    RemoveRequest,
    ResetRequest,
    ServiceStats,
)
from vipose.service.vision.imu_propagation import integrate_gyro, propagate_pose
from vipose.service.vision.meshes import UNCOLOURED_HINT

from .auth import ControlAuth
from .budgets import pose_problem
from .catalogue import CatalogueError, LoadedMesh, MeshCatalogue, MeshError
from .config import ServiceConfig
from .logs import RateLimitedLog
from .model_cache import ModelCache, ModelError
from .registry import Registry
from .replies import error_payload, pose_message, reply_payload
from .rig_state import ObjectEntry, RigState
from .state_store import QuotaError, StateStore
from .stats import Stats
from .units import millimetre_hint

__all__ = ["QueryHandlers", "Refused"]

log = logging.getLogger(__name__)
_rl = RateLimitedLog(log)


class Refused(Exception):
    """A request understood but refused: becomes ``Reply(ok=False, error=str(e))``."""


class _BadRequest(Exception):
    """Becomes ``reply_err`` with an ``ErrorReply`` of ``code``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def _short(value: object, n: int = 200) -> str:
    """``str(value)``, cut to ``n`` characters (keys and messages carry peer input)."""
    text = str(value)
    return text if len(text) <= n else text[:n] + f"... ({len(text)} characters)"


def _is_concrete(key: str) -> bool:
    return "*" not in key and "$" not in key


_WARM_UP_WAIT_S = 3.0  # longest an init reply waits for the worker's warm-up


class QueryHandlers:
    """The query logic; :meth:`handle` answers one query and always finalises it."""

    def __init__(self, config: ServiceConfig, registry: Registry, catalogue: MeshCatalogue,
                 models: ModelCache, store: StateStore | None, stats: Stats,
                 publish_event: Callable[[ObjectEvent], None],
                 save_state: Callable[..., None],
                 stats_snapshot: Callable[[], ServiceStats],
                 wake_rig: Callable[[RigState], threading.Event]) -> None:
        self.config = config
        self.prefix = config.prefix
        self.registry = registry
        self.catalogue = catalogue
        self.models = models
        self.store = store
        self.stats = stats
        self.publish_event = publish_event
        self.save_state = save_state
        self.stats_snapshot = stats_snapshot
        self.wake_rig = wake_rig
        self.limits = Limits(max_payload_bytes=config.limits.max_payload_bytes)
        self.instance = config.instance_id
        self.control_auth = ControlAuth(config)

    # ------------------------------------------------------------------ dispatch

    def handle(self, kind: str, query: zenoh.Query) -> None:
        """Answer ``query`` (kind: init, reset, remove, pose, objects, stats) and drop it."""
        t0 = time.perf_counter()
        with query:
            if kind in ("init", "reset", "remove") and not _is_concrete(str(query.key_expr)):
                # ``get vipose/**`` reaches these queryables too: it asks for data, not
                # for an init, so it gets no answer from them (and no error).
                self.stats.inc("queries_ignored")
                return
            self.stats.inc(f"queries_{kind}")
            try:
                if kind in ("init", "reset", "remove"):
                    self._check_control_token(kind, query)
                getattr(self, f"_{kind}")(query)
            except _BadRequest as e:
                self.stats.inc("query_errors")
                _rl.log(logging.INFO, f"answer-{kind}-{e.code}", "%s query %s answered %s: %s",
                        kind, _short(query.key_expr), e.code, _short(e))
                query.reply_err(error_payload(e.code, _short(e, 500)))
            except (ProtocolError, ValueError, OverflowError) as e:
                # Input no check above caught: still the asker's, not the service's fault.
                self.stats.inc("query_errors")
                _rl.log(logging.DEBUG, f"bad-{kind}", "%s query %s: %s", kind,
                        _short(query.key_expr), _short(e), exc_info=True)
                query.reply_err(error_payload("bad_request", f"{kind} query: {_short(e, 500)}"))
            except Exception as e:
                self.stats.inc("query_errors")
                self.stats.inc("query_internal_errors")
                _rl.error(f"internal-{kind}", "%s query %s failed: %s: %s (a bug: report it; "
                          "the traceback is logged at DEBUG)", kind, _short(query.key_expr),
                          type(e).__name__, _short(e))
                _rl.log(logging.DEBUG, f"internal-tb-{kind}", "%s query traceback", kind,
                        exc_info=True)
                query.reply_err(error_payload("internal", f"{type(e).__name__}: {_short(e, 300)} "
                                              f"(see the logs of service {self.instance})"))
        self.stats.observe(f"query_{kind}", time.perf_counter() - t0)

    def _check_control_token(self, kind: str, query: zenoh.Query) -> None:
        """``security.control_tokens`` set: the query must carry one in its attachment,
        else ``forbidden`` (counted ``queries_forbidden``), before anything is decoded."""
        if not self.control_auth.enabled:
            return
        att = query.attachment
        reason = self.control_auth.allow(att.to_bytes() if att is not None else None)
        if reason is None:
            return
        self.stats.inc("queries_forbidden")
        raise _BadRequest("forbidden", f"{kind} refused: "
                          f"{'no control token' if reason == 'no_token' else 'wrong control token'}"
                          f" (this service requires one of security.control_tokens; send it with "
                          f"PoseClient(control_token=...) or vipose-pose --token-file)")

    def _parse(self, query: zenoh.Query, kind: KeyKind) -> ParsedKey:
        key = str(query.key_expr)
        try:
            p = parse_key(key, prefix=self.prefix)
        except ProtocolError as e:
            raise _BadRequest("bad_request", f"{kind.value} needs a concrete key "
                              f"<prefix>/<rig>/objects/<obj>/{kind.value}, got {key!r} ({e})"
                              ) from None
        if p.kind is not kind:
            raise _BadRequest("bad_request", f"expected a {kind.value} key, got {key!r}")
        return p

    def _decode(self, query: zenoh.Query, cls: type) -> object:
        payload = query.payload
        if payload is None:
            raise _BadRequest("bad_request", f"no payload: send a {cls.__name__} (msgpack map, "
                              "see the README's key table) as the query payload")
        try:
            return codec.decode(payload.to_bytes(), cls, limits=self.limits)
        except ProtocolError as e:
            raise _BadRequest("bad_request", f"undecodable {cls.__name__}: {e}") from None

    def _object_request(self, query: zenoh.Query, kind: KeyKind, cls: type
                        ) -> tuple[ParsedKey, Any]:
        """The parsed key and the decoded request of an object's control query; the
        request must name the key's object."""
        p = self._parse(query, kind)
        req = self._decode(query, cls)
        assert isinstance(req, cls)
        if req.object != p.obj:
            raise _BadRequest("bad_request", f"{cls.__name__}.object is {req.object!r} but the "
                              f"key names object {p.obj!r}")
        return p, req

    # ------------------------------------------------------------------ init / reset

    def _init(self, query: zenoh.Query) -> None:
        p, req = self._object_request(query, KeyKind.INIT, InitRequest)
        key = str(query.key_expr)
        try:
            details = self._register(p.rig, p.obj, req)
        except Refused as e:
            self.stats.inc("inits_refused", rig=p.rig)
            _rl.warning("init-refused", "init %s refused: %s", _short(key), _short(e, 500))
            query.reply(key, reply_payload(False, str(e)))
            return
        query.reply(key, reply_payload(True, **details))

    def _check_pose(self, T: np.ndarray, mesh: LoadedMesh) -> None:
        hint = millimetre_hint(float(np.max(mesh.model.extent)), T)
        also = f"; {hint}" if hint else ""
        implausible = pose_problem(T, self.config.limits.max_distance_m)
        if implausible is not None:
            raise Refused(f"{implausible}. The pose must be T_co (object -> camera), in "
                          f"metres{also}")
        corners = mesh.model.bbox_corners @ T[:3, :3].T + T[:3, 3]
        if not np.all(corners[:, 2] > 1e-3):
            raise Refused(
                f"the pose puts the object (partly) behind the camera: bounding-box corners at "
                f"z = {corners[:, 2].min():.3f}..{corners[:, 2].max():.3f} m. The pose must be "
                f"T_co (object -> camera, OpenCV optical frame, z forward), in metres{also}")
        if hint:
            raise Refused(hint)

    def _load_mesh(self, req: InitRequest) -> LoadedMesh:
        colour = None if req.colour is None else tuple(req.colour.tolist())
        try:
            if req.mesh_bytes is not None:
                return self.catalogue.load_bytes(req.mesh_bytes, str(req.mesh_format),
                                                 req.mesh_scale, name=req.object, colour=colour)
            return self.catalogue.lookup(str(req.catalogue), req.mesh_scale, colour)
        except CatalogueError as e:
            raise Refused(str(e)) from None
        except MeshError as e:
            raise Refused(f"bad mesh: {e}") from None
        except Exception as e:  # a parser failing in an unforeseen way is still a bad mesh
            log.debug("mesh load failed", exc_info=True)
            raise Refused(f"bad mesh: {req.mesh_format or req.catalogue} does not load "
                          f"({type(e).__name__}: {e})") from None

    def _register(self, rig: str, obj: str, req: InitRequest) -> dict[str, object]:
        if not self.registry.has_room(rig):
            lim = self.config.limits
            raise Refused(
                f"rig {rig!r} refused: this instance holds limits.max_rigs={lim.max_rigs} rigs "
                f"already (rigs without objects are released after limits.rig_release_s="
                f"{lim.rig_release_s:g} s without a message: retry then, or give the rig to "
                "another instance)")
        self._check_reinit(rig, obj)
        if not self.registry.known(rig):
            raise Refused(
                f"unknown rig {rig!r}: nothing received from it yet (camera info, images or IMU "
                f"on {self.prefix}/{rig}/...). Start the rig's publisher first, check the rig "
                "id, or list the rig in the service's rigs = [...] to register objects ahead")
        try:  # before the mesh: cheaper, and a missing model makes the mesh moot
            net = self.models.get(self.models.resolve(req.model))
        except ModelError as e:
            raise Refused(str(e)) from None
        mesh = self._load_mesh(req)
        T = req.matrix()
        self._check_pose(T, mesh)
        persisted = False
        if self.store is not None and mesh.catalogue is None:
            try:
                self._save_mesh(mesh)
                persisted = True
            except QuotaError as e:
                raise Refused(f"{e}: remove objects, or raise the limit") from None
            except (OSError, ValueError) as e:
                log.error("init %s/%s: mesh not persisted (%s): the object will not survive "
                          "a restart; check the state directory", rig, obj, e)
        state = self.registry.get_or_create(rig)
        if state is None:
            raise Refused(f"rig {rig!r} refused: this instance tracks limits.max_rigs="
                          f"{self.config.limits.max_rigs} rigs already")
        limit = self.config.limits.max_objects_per_rig
        with state.lock:
            if state.released:  # its slot went to another id while the mesh loaded
                raise Refused(f"rig {rig!r}: its slot was given to another rig meanwhile; "
                              "retry")
            old = state.objects.get(obj)
            if old is None and len(state.objects) >= limit:
                raise Refused(f"rig {rig!r} has limits.max_objects_per_rig={limit} objects "
                              "already; remove one or raise the limit")
            state.objects[obj] = ObjectEntry(
                rig=rig, obj=obj, mesh=mesh, model_id=req.model, net=net, T_co=T,
                stamp_ns=int(req.stamp_ns), state="tracking", confidence=1.0,
                frame_id=state.info.frame_id if state.info is not None else "",
                generation=self.registry.next_generation())
        self.save_state()
        # Reply once the rig's worker has rendered the mesh and run the network once
        # (GL context, mesh upload, first forward: 100s of ms), so the frames that
        # follow an ok are tracked at full rate instead of dropped as stale.
        if not self.wake_rig(state).wait(_WARM_UP_WAIT_S):
            log.warning("init %s/%s: the rig's worker did not warm up within %.0f s; "
                        "replying anyway (the first frames may be dropped)", rig, obj,
                        _WARM_UP_WAIT_S)
        self.stats.inc("inits_ok", rig=rig)
        colouring = mesh.model.colouring
        if colouring == "procedural":  # the remote user is told, not only the log
            self.stats.inc("inits_uncoloured", rig=rig)
        log.info("init %s/%s: %s (%d render faces, sha256 %s...), model %s%s", rig, obj,
                 f"catalogue {mesh.catalogue}" if mesh.catalogue else f"{mesh.file_type} bytes",
                 mesh.model.n_faces, mesh.sha256[:12], net.preset,
                 ", replacing the previous registration" if old is not None else "")
        self.publish_event(ObjectEvent(rig=rig, object=obj, stamp_ns=int(req.stamp_ns),
                                       event="initialised",
                                       reason="re-initialised by init" if old else ""))
        details = {"replaced": old is not None, "mesh_faces": mesh.model.n_faces,
                   "mesh_sha256": mesh.sha256, "model": net.preset, "mesh_persisted": persisted,
                   "catalogue": mesh.catalogue, "colouring": colouring}
        if colouring == "procedural":
            details["warning"] = ("the mesh has no colour (no texture, vertex or face "
                                  f"colours): {UNCOLOURED_HINT}")
        return details

    def _check_reinit(self, rig: str, obj: str) -> None:
        """With ``limits.reinit_tracking`` false, refuse an init that would replace an
        object that is tracking (before any mesh is loaded)."""
        if self.config.limits.reinit_tracking:
            return
        state = self.registry.get(rig)
        if state is None:
            return
        with state.lock:
            old = state.objects.get(obj)
            # tracking, or stale while tracking (a pause of its rig); a restored object
            # waits for an init to confirm it, a lost one for an init to bring it back
            taken = old is not None and old.state == "tracking" and not old.restored
        if taken:
            raise Refused(f"object {obj!r} on rig {rig!r} is tracking and "
                          "limits.reinit_tracking is false: remove it first (or reset it) "
                          "to re-initialise it")

    def _save_mesh(self, mesh: LoadedMesh) -> None:
        """Persist an inline mesh within the state quota; over it, the files no
        record refers to (meshes of replaced objects) are pruned and it is tried
        once more. Raises QuotaError."""
        assert self.store is not None
        quota = self.config.limits.max_state_bytes
        try:
            self.store.save_mesh(mesh.sha256, mesh.file_type, mesh.data, quota=quota)
        except QuotaError:
            self.save_state(prune=True)
            self.store.save_mesh(mesh.sha256, mesh.file_type, mesh.data, quota=quota)

    def _reset(self, query: zenoh.Query) -> None:
        p, req = self._object_request(query, KeyKind.RESET, ResetRequest)
        key = str(query.key_expr)
        entry = self._entry(p.rig, p.obj)
        T = req.matrix()
        try:
            self._check_pose(T, entry.mesh)
        except Refused as e:
            _rl.warning("reset-refused", "reset %s refused: %s", _short(key), _short(e, 500))
            query.reply(key, reply_payload(False, str(e)))
            return
        state = self.registry.get(p.rig)
        assert state is not None
        with state.lock:
            entry.T_co = T
            entry.stamp_ns = int(req.stamp_ns)
            entry.state = "tracking"
            entry.confidence = 1.0
            entry.restored = False
            entry.lost_reason = ""
            entry.unconfirmed = 0
            entry.updated = time.monotonic()
            entry.generation = self.registry.next_generation()
        self.save_state()
        self.stats.inc("resets_ok", rig=p.rig)
        log.info("reset %s/%s at %d", p.rig, p.obj, req.stamp_ns)
        self.publish_event(ObjectEvent(rig=p.rig, object=p.obj, stamp_ns=int(req.stamp_ns),
                                       event="reset"))
        query.reply(key, reply_payload(True))

    def _remove(self, query: zenoh.Query) -> None:
        p, req = self._object_request(query, KeyKind.REMOVE, RemoveRequest)
        entry = self._entry(p.rig, p.obj)  # not_found when unknown
        state = self.registry.get(p.rig)
        assert state is not None
        with state.lock:
            if state.objects.get(p.obj) is entry:
                del state.objects[p.obj]  # the worker drops its track on the next frame
            stamp = int(state.last_stamp if state.last_stamp is not None else entry.stamp_ns)
        self.save_state(prune=True)  # its mesh file goes too (no record refers to it)
        self.stats.inc("removes_ok", rig=p.rig)
        log.info("remove %s/%s%s", p.rig, p.obj, f": {req.reason}" if req.reason else "")
        self.publish_event(ObjectEvent(rig=p.rig, object=p.obj, stamp_ns=stamp,
                                       event="removed", reason=req.reason))
        query.reply(str(query.key_expr), reply_payload(True))

    def _entry(self, rig: str, obj: str) -> ObjectEntry:
        state = self.registry.get(rig)
        entry = None
        if state is not None:
            with state.lock:
                entry = state.objects.get(obj)
        if entry is None:
            raise _BadRequest("not_found", f"object {obj!r} is not registered on rig {rig!r} "
                              f"with service {self.instance}; send an init query to "
                              f"{init_key(rig, obj, prefix=self.prefix)} first")
        return entry

    # ------------------------------------------------------------------ reads

    def _matching(self, query_key: str, key_of: Callable[[str, str], str]
                  ) -> list[tuple[str, str]]:
        """(rig, obj) of registered objects whose key intersects the query's."""
        qk = zenoh.KeyExpr(query_key)
        out = []
        for state in self.registry.rigs():
            with state.lock:
                objs = list(state.objects)
            out += [(state.rig, o) for o in objs if qk.intersects(key_of(state.rig, o))]
        return out

    def _pose(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            at = parse_at(query.parameters.get("at"))
        except ProtocolError as e:
            raise _BadRequest("bad_request", f"pose query: {e}") from None
        concrete = _is_concrete(key)
        if concrete:
            p = self._parse(query, KeyKind.POSE)
            self._entry(p.rig, p.obj)  # not_found when unknown
            targets = [(p.rig, p.obj)]
        else:
            targets = self._matching(key, lambda r, o: pose_key(r, o, prefix=self.prefix))
        replies = []
        refused: list[str] = []
        for rig, obj in targets:
            try:
                msg = self._pose_of(rig, obj, at)
            except _BadRequest as e:
                if concrete:
                    raise
                refused.append(f"{rig}/{obj}: {e}")
                continue
            if msg is not None:
                replies.append((pose_key(rig, obj, prefix=self.prefix), codec.encode(msg)))
        for k, data in replies:
            query.reply(k, data)
        if refused:  # as a concrete key would be answered, once for all of them
            raise _BadRequest("bad_request", f"{len(refused)} of {len(targets)} matching "
                              f"poses cannot be predicted: " + "; ".join(refused[:3]))

    def _pose_of(self, rig: str, obj: str, at: int | None):
        state = self.registry.get(rig)
        if state is None:
            return None
        now = time.monotonic()
        with state.lock:
            e = state.objects.get(obj)
            if e is None:
                return None
            T, stamp, conf = e.T_co.copy(), int(e.stamp_ns), e.confidence
            status = e.reported_status(now, self.config.tracking.stale_after_s)
            frame_id = e.frame_id
            gyro = state.gyro.between(stamp, at) if at is not None else None
            T_ci = None if state.T_cam_imu is None else state.T_cam_imu.copy()
        if at is None or status == "uninitialised":
            return pose_message(rig, obj, T, stamp, frame_id, status, conf)
        dt = (at - stamp) / 1e9
        if abs(dt) > self.config.limits.max_predict_s:
            raise _BadRequest("bad_request", f"at={at} is {dt:+.3f} s from the object's last "
                              f"pose (stamp {stamp}); predictions reach at most "
                              f"limits.max_predict_s={self.config.limits.max_predict_s} s")
        st, g = gyro
        R = integrate_gyro(st, g, stamp, at) if len(st) else np.eye(3)
        self.stats.inc("poses_predicted")
        return pose_message(rig, obj, propagate_pose(T, T_ci, R), at, frame_id, status, conf)

    def _objects(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        qk = zenoh.KeyExpr(key)
        now = time.monotonic()
        stale = self.config.tracking.stale_after_s
        lists = []
        for state in self.registry.rigs():
            k = objects_key(state.rig, prefix=self.prefix)
            if not qk.intersects(k):
                continue
            with state.lock:
                entries = [ObjectStatus(object=e.obj, status=e.reported_status(now, stale),
                                        stamp_ns=int(e.stamp_ns))
                           for e in state.objects.values()]
            lists.append((k, ObjectList(rig=state.rig, objects=tuple(entries))))
        if not lists and _is_concrete(key):
            try:
                rig = parse_key(key, prefix=self.prefix).rig
            except ProtocolError as e:
                raise _BadRequest("bad_request", f"objects query: {e}") from None
            if rig not in self.config.rigs:
                raise _BadRequest("not_found", f"rig {rig!r} is unknown to service "
                                  f"{self.instance}: nothing received from it and no object "
                                  "registered on it")
            lists.append((key, ObjectList(rig=rig)))
        for k, msg in lists:
            query.reply(k, codec.encode(msg))

    def _stats(self, query: zenoh.Query) -> None:
        query.reply(stats_key(self.instance, prefix=self.prefix),
                    codec.encode(self.stats_snapshot()))
