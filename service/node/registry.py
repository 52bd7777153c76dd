"""The rigs this instance tracks and their registered objects; restore / persist them.

Rigs are created on their first message (image, camera info or IMU), on an init
for a rig listed in ``rigs``, or when restored; at most ``limits.max_rigs``. A rig
counts as *known* (an init for it is accepted) once it has been heard from, was
restored, or is listed explicitly in ``rigs``: an init for a mistyped rig id is
refused instead of silently waiting forever.

Slots free again: a rig with no object registered and no message for
``limits.rig_release_s`` is released (:meth:`Registry.release_idle`, from the
housekeeping thread): its state, per-rig counters and fps meter go, so a churn
of thousands of bogus rig ids leaves room for a real rig afterwards.

And during a churn: when every slot is held, a new id takes the slot of the rig
without objects (and not listed in ``rigs``) that *stands* lowest: one silent
for more than :data:`QUIET_S` first (the longest silent first), else the one heard
for the shortest time (its first to its last message, gaps under ``QUIET_S``),
provided that is no longer than the newcomer's own. Ids without a slot are
remembered (a bounded table) with when they were first heard, so a real rig,
which keeps sending, soon stands above every id of a churn (each heard once or
in one burst) and keeps its slot; a peer that keeps sending on as many ids as
there are slots still holds them (give real rigs ``rigs = [...]`` or tokens).
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from .catalogue import LoadedMesh, MeshCatalogue
from .config import ServiceConfig
from .logs import RateLimitedLog
from .model_cache import ModelCache, ModelError
from .rig_state import ObjectEntry, RigState
from .state_store import ObjectRecord, StateStore
from .stats import Stats

__all__ = ["Registry"]

log = logging.getLogger(__name__)
_rl = RateLimitedLog(log)

#: Seconds without a message after which a rig (or a remembered id) counts as gone.
QUIET_S = 2.0
#: Ids without a slot remembered per slot (``limits.max_rigs``).
SEEN_PER_SLOT = 64


def _standing(state: RigState, now: float) -> float:
    """How long ``state``'s id has been heard without a pause of ``QUIET_S``, seconds;
    minus its silence when it is quiet (call under its lock)."""
    quiet = now - state.last_heard
    return -quiet if quiet > QUIET_S else state.last_heard - state.first_heard


class Registry:
    """Rig states by id. Thread-safe (its own lock for the rig table; each rig's
    lock for its contents)."""

    def __init__(self, config: ServiceConfig, stats: Stats) -> None:
        self.config = config
        self.stats = stats
        self._rigs: dict[str, RigState] = {}
        self._seen: OrderedDict[str, tuple[float, float]] = OrderedDict()  # first, last
        self._lock = threading.Lock()
        self._generations = itertools.count(1)

    def next_generation(self) -> int:
        """A number never used before (object (re)initialisations)."""
        return next(self._generations)  # atomic under the GIL

    def get(self, rig: str) -> RigState | None:
        """The rig's state, if it exists."""
        with self._lock:
            return self._rigs.get(rig)

    def has_room(self, rig: str, now: float | None = None) -> bool:
        """Whether a message of ``rig`` may be decoded: the rig is live, a slot is
        free, or a rig stands low enough to give ``rig`` its slot (module docstring)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if rig in self._rigs:
                return True
            first = self._remember(rig, now)
            if len(self._rigs) < self.config.limits.max_rigs:
                return True
            return self._victim(now - first, now) is not None

    def get_or_create(self, rig: str) -> RigState | None:
        """The rig's state, created if new (taking a low-standing rig's slot when every
        slot is held); None when ``limits.max_rigs`` is reached and none gives way."""
        now = time.monotonic()
        evicted = None
        with self._lock:
            state = self._rigs.get(rig)
            if state is not None:
                return state
            first = self._remember(rig, now)
            if len(self._rigs) >= self.config.limits.max_rigs:
                evicted = self._victim(now - first, now)
                if evicted is None:
                    full = True
                else:
                    self._evict(evicted)
            if len(self._rigs) < self.config.limits.max_rigs:
                full = False
                self._seen.pop(rig, None)
                state = self._rigs[rig] = RigState(rig, self.config.tracking)
                state.first_heard, state.last_heard = first, now
                self.stats.track_rig(rig)
        if evicted is not None:
            self.stats.forget_rig(evicted.rig)
            self.stats.inc("rigs_evicted")
            _rl.log(logging.INFO, "evicted", "rig %s: given the slot of rig %s (no objects, "
                    "heard for %.1f s only): every limits.max_rigs=%d slot is held",
                    rig, evicted.rig, max(0.0, evicted.last_heard - evicted.first_heard),
                    self.config.limits.max_rigs)
        if full:
            self.refuse(rig)
            return None
        _rl.log(logging.INFO, "new-rig", "rig %s: new rig", rig)
        return state

    def _remember(self, rig: str, now: float) -> float:
        """When ``rig`` (without a slot) was first heard, its pauses under ``QUIET_S``
        bridged; remembers it (bounded; call under the lock)."""
        first, last = self._seen.pop(rig, (now, now))
        if now - last > QUIET_S:
            first = now
        self._seen[rig] = (first, now)
        while len(self._seen) > SEEN_PER_SLOT * self.config.limits.max_rigs:
            self._seen.popitem(last=False)
        return first

    def _victim(self, standing: float, now: float) -> RigState | None:
        """The rig that gives its slot to a newcomer standing ``standing`` seconds, if
        any (call under the lock; see the module docstring)."""
        best, best_key = None, None
        for rig, state in self._rigs.items():
            if rig in self.config.rigs:
                continue
            with state.lock:
                if state.objects:
                    continue
                key = (_standing(state, now), state.last_heard)
            if best_key is None or key < best_key:
                best, best_key = state, key
        return best if best_key is not None and best_key[0] <= standing else None

    def _evict(self, state: RigState) -> None:
        """Drop ``state`` from the table, remembering its id (call under the lock)."""
        with state.lock:
            state.released = True
            self._seen[state.rig] = (state.first_heard, state.last_heard)
        del self._rigs[state.rig]
        state.slot.close()  # its worker, if any, ends

    def refuse(self, rig: str) -> None:
        """Count (``rigs_refused``) and log (rate-limited) a message of a rig that got
        no slot."""
        self.stats.inc("rigs_refused")
        _rl.warning("rigs-full", "rig %s ignored: this instance already tracks "
                    "limits.max_rigs=%d rigs; raise the limit, give the rig to another "
                    "instance (rigs = [...]), or wait: rigs without objects are released "
                    "after limits.rig_release_s=%g s without a message", rig,
                    self.config.limits.max_rigs, self.config.limits.rig_release_s)

    def full(self) -> bool:
        """Whether ``limits.max_rigs`` rigs are held."""
        with self._lock:
            return len(self._rigs) >= self.config.limits.max_rigs

    def release_idle(self, idle_s: float, now: float | None = None) -> list[str]:
        """Release rigs with no object and no message for ``idle_s`` seconds (see the
        module docstring); returns their ids."""
        now = time.monotonic() if now is None else now
        released = []
        with self._lock:
            for rig, state in list(self._rigs.items()):
                with state.lock:
                    idle = not state.objects and now - state.last_heard >= idle_s
                    if idle:
                        state.released = True
                if idle:
                    del self._rigs[rig]
                    state.slot.close()  # its worker, if any, ends
                    released.append(rig)
        for rig in released:
            self.stats.forget_rig(rig)
        if released:
            self.stats.inc("rigs_released", len(released))
            _rl.log(logging.INFO, "released", "released %d idle rig(s) without objects "
                    "(e.g. %s): no message for %g s", len(released), released[0], idle_s)
        return released

    def rigs(self) -> list[RigState]:
        """Every rig state (a snapshot of the table)."""
        with self._lock:
            return list(self._rigs.values())

    def tracked(self, rig: str) -> bool:
        """Live with objects registered, or configured by name."""
        return self._configured_or(rig, lambda st: bool(st.objects))

    def known(self, rig: str) -> bool:
        """Heard from, restored, or configured by name (see the module docstring)."""
        return self._configured_or(rig, lambda st: st.heard or bool(st.objects))

    def _configured_or(self, rig: str, test: Callable[[RigState], bool]) -> bool:
        """True for a rig configured by name, else ``test`` of its state under its lock
        (False when it holds no slot)."""
        if rig in self.config.rigs:
            return True
        state = self.get(rig)
        if state is None:
            return False
        with state.lock:
            return test(state)

    def n_objects(self) -> int:
        """Objects registered over every rig."""
        total = 0
        for state in self.rigs():
            with state.lock:
                total += len(state.objects)
        return total

    # ------------------------------------------------------------------ persistence

    def records(self) -> list[ObjectRecord]:
        """Every object as a state record (poses as of now)."""
        out = []
        for state in self.rigs():
            with state.lock:
                entries = list(state.objects.values())
                out += [_record(e) for e in entries]
        return out

    def restore(self, records: list[ObjectRecord], catalogue: MeshCatalogue,
                models: ModelCache, store: StateStore,
                mesh_loaded: Callable[[LoadedMesh], None] | None = None
                ) -> tuple[int, list[ObjectRecord]]:
        """Register the owned, loadable records as restored (status stale).

        Returns (objects restored, records kept aside): records of rigs or objects
        this instance does not own, or whose mesh or model cannot be loaded now,
        are kept as they are and written back with every save, so that a
        configuration change or a missing file does not erase them.
        """
        restored = 0
        kept: list[ObjectRecord] = []
        for rec in records:
            if not (self.config.owns_rig(rec.rig) and self.config.owns_object(rec.object)):
                kept.append(rec)
                continue
            try:
                mesh = _load_record_mesh(rec, catalogue, store)
                net = models.get(models.resolve(rec.model))
            except (ValueError, ModelError) as e:
                log.error("restoring %s/%s failed: %s. The record is kept; re-send its init "
                          "request or fix the file and restart", rec.rig, rec.object, e)
                kept.append(rec)
                continue
            state = self.get_or_create(rec.rig)
            if state is None:
                kept.append(rec)
                continue
            T = np.asarray(rec.T_co, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                log.error("restoring %s/%s: stored pose is not a finite 4x4 matrix; skipped",
                          rec.rig, rec.object)
                kept.append(rec)
                continue
            entry = ObjectEntry(rig=rec.rig, obj=rec.object, mesh=mesh, model_id=rec.model,
                                net=net, T_co=T, stamp_ns=int(rec.stamp_ns), state=rec.status,
                                confidence=float(rec.confidence), frame_id=rec.frame_id,
                                generation=self.next_generation(), restored=True,
                                updated=time.monotonic())
            with state.lock:
                state.objects[rec.object] = entry
            restored += 1
        return restored, kept


def _record(e: ObjectEntry) -> ObjectRecord:
    m = e.mesh
    mesh = ({"catalogue": m.catalogue, "scale": m.scale} if m.catalogue is not None
            else {"sha256": m.sha256, "file_type": m.file_type, "scale": m.scale})
    if m.colour is not None:
        mesh["colour"] = list(m.colour)
    return ObjectRecord(rig=e.rig, object=e.obj, mesh=mesh, model=e.model_id,
                        T_co=np.asarray(e.T_co, dtype=np.float64).tolist(),
                        stamp_ns=int(e.stamp_ns), status=e.state,
                        confidence=float(e.confidence), frame_id=e.frame_id)


def _load_record_mesh(rec: ObjectRecord, catalogue: MeshCatalogue,
                      store: StateStore) -> LoadedMesh:
    m = rec.mesh
    scale = float(m.get("scale", 1.0))
    colour = None if m.get("colour") is None else tuple(float(c) for c in m["colour"])
    try:
        if "catalogue" in m:
            return catalogue.lookup(str(m["catalogue"]), scale, colour)
        data = store.read_mesh(str(m["sha256"]), str(m["file_type"]))
        return catalogue.load_bytes(data, str(m["file_type"]), scale, name=rec.object,
                                    colour=colour)
    except ValueError:
        raise
    except Exception as e:  # a mesh that loaded once should load again; say so if not
        raise ValueError(f"mesh does not load: {type(e).__name__}: {e}") from None
