"""The worker thread of one rig: one tracking step per frame, then publish.

The thread owns its :class:`~vipose.service.vision.renderer.Renderer` (GL
contexts are bound to the thread that made them current) and one
:class:`~vipose.service.vision.tracker.Tracker` per network in use on the rig
(usually one: every object shares one batched network pass). Per frame:

1. take the newest frame from the rig's slot (older ones were already dropped
   and counted by the callback);
2. check it: camera info present and of the frame's size, stamp newer than the
   last processed frame (else dropped and counted);
3. bring the trackers in line with the rig's registry (inits / resets since the
   last frame, objects restored from the state directory);
4. decode the image once and undo its lens distortion, if the camera info has
   any (:mod:`~vipose.service.vision.undistort`: the rectified pinhole frame of
   the same K, so poses stay in the optical frame); the IMU window of K
   samples ending at the frame's stamp from samples stamped at or before it
   (causal, as the evaluator does);
5. ``Tracker.step`` per network (crop + render into the crop + one batched
   network pass + update + the paper's loss criterion);
6. write the results back to the registry (unless an init/reset replaced the
   object meanwhile), publish every object's ``ObjectPose`` and a ``lost``
   ``ObjectEvent`` on each loss.

A rig with no frame for ``tracking.rig_idle_s`` lets its thread end (and its GL
context go); the next frame starts a new one. Exceptions in a step are logged
and counted (``frames_dropped_error``), never fatal to the thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from vipose.protocol import codec
from vipose.protocol.keys import camera_info_key
from vipose.protocol.messages import ObjectEvent
from vipose.service.vision import imu_window as imuw
from vipose.service.vision.camera import crop_intrinsics, enlarged_box
from vipose.service.vision.imu_propagation import gyro_camera_rotation
from vipose.service.vision.renderer import Renderer
from vipose.service.vision.sequence import decode_image
from vipose.service.vision.tracker import (
    Tracker,
    TrackerConfig,
    TrackStatus,
    frame_decode_reduction,
    prior_settings,
)
from vipose.service.vision.translation_filter import imu_camera_translation
from vipose.service.vision.undistort import undistort_image

from .budgets import pose_problem
from .config import ServiceConfig
from .heap import settle
from .logs import RateLimitedLog
from .model_cache import LoadedNet
from .replies import pose_message
from .rig_state import Frame, ObjectEntry, RigState
from .stats import Stats

__all__ = ["Outputs", "RigWorker", "drop_frame"]

log = logging.getLogger(__name__)
_rl = RateLimitedLog(log)


class Outputs(Protocol):
    """Where a worker's results go (the service's publishers)."""

    def pose(self, rig: str, obj: str, payload: bytes) -> None: ...

    def event(self, event: ObjectEvent) -> None: ...


def drop_frame(stats: Stats, rig: str | None, reason: str) -> None:
    """Count one dropped frame: ``frames_dropped`` and ``frames_dropped_<reason>``."""
    stats.inc("frames_dropped", rig=rig)
    stats.inc(f"frames_dropped_{reason}", rig=rig)


@dataclass
class _Snap:
    """A consistent copy of one registry entry, taken under the rig lock."""

    entry: ObjectEntry
    generation: int
    net: LoadedNet
    T_co: np.ndarray
    stamp_ns: int
    state: str
    confidence: float
    restored: bool


class RigWorker(threading.Thread):
    """Tracks one rig's objects (see the module docstring). Daemon thread."""

    def __init__(self, rig: RigState, config: ServiceConfig, stats: Stats, outputs: Outputs,
                 stopping: threading.Event, on_change: Callable[[], None]) -> None:
        super().__init__(name=f"rig-{rig.rig}", daemon=True)
        self.rig = rig
        self.config = config
        self.stats = stats
        self.outputs = outputs
        self.stopping = stopping
        self.on_change = on_change  # the registry changed (poses to persist)
        self._renderer: Renderer | None = None
        self._trackers: dict[str, Tracker] = {}  # net path -> tracker
        self._owner: dict[str, str] = {}  # obj -> net path of the tracker holding it
        self._applied: dict[str, int] = {}  # obj -> generation the tracker was set up from
        self._info_seq = -1
        self._warmed: set[str] = set()  # render keys and net paths already used once

    # ------------------------------------------------------------------ loop

    def run(self) -> None:
        idle_s = self.config.tracking.rig_idle_s
        born = time.monotonic()
        try:
            while not self.stopping.is_set() and not self.rig.released:
                warmed = self.rig.slot.take_poke()
                if warmed is not None:
                    try:
                        self._warm_up()
                    except Exception:
                        log.exception("rig %s: warm-up render failed (the first frame will "
                                      "try again)", self.rig.rig)
                        self._reset_renderer()
                    finally:
                        warmed.set()  # the init that poked may reply now
                    continue
                frame = self.rig.slot.take(timeout=0.1)
                if frame is None:
                    with self.rig.lock:
                        last = max(self.rig.last_frame or 0.0, born)
                        idle = time.monotonic() - last > idle_s
                        if idle and not self.rig.slot.pending() and self.rig.worker is self:
                            # Released under the lock: the next frame's callback sees
                            # worker None and starts a fresh thread.
                            self.rig.worker = None
                            log.info("rig %s: no frame for %.0f s; worker released (it "
                                     "restarts with the next frame)", self.rig.rig, idle_s)
                            return
                    continue
                try:
                    self.process(frame)
                except Exception:
                    drop_frame(self.stats, self.rig.rig, "error")
                    log.exception("rig %s: tracking step failed; frame dropped (the rig goes "
                                  "on with the next frame; report this with the log)",
                                  self.rig.rig)
                    self._reset_renderer()
        finally:
            self._close()

    def _warm_up(self) -> None:
        """Render each new object once and run each new network once, off the frame
        path: the first GL context, mesh upload and torch call cost 100s of ms, which
        would otherwise delay the first frame (and drop the next ones as stale)."""
        with self.rig.lock:
            intr = self.rig.intr
            todo = [(e.mesh.model, e.T_co.copy(), e.net) for e in self.rig.objects.values()]
        if intr is None:
            return
        k = self.config.tracking.imu_window
        t0 = time.perf_counter()
        before = len(self._warmed)
        for model, T, net in todo:
            h, w = net.net_hw
            if model.render_key not in self._warmed:
                try:
                    box = enlarged_box(intr, T, model.bbox_corners, model.centre)
                except ValueError:
                    continue
                if self._renderer is None:
                    self._renderer = Renderer()
                ci = crop_intrinsics(intr, box, w, h)
                # the tracker's own call: uploads the mesh, compiles the program
                self._renderer.render_crops([(model, T, ci.K)], w, h)
                self._warmed.add(model.render_key)
            if net.path not in self._warmed:
                z = np.zeros((1, h, w, 3), np.uint8)
                net.predict(z, z, np.zeros((1, 6, k), np.float32))
                self._warmed.add(net.path)
        if len(self._warmed) == before:
            return  # an init or re-init of what this rig already rendered: nothing new
        log.debug("rig %s: warm-up %.0f ms", self.rig.rig, 1e3 * (time.perf_counter() - t0))
        settle(f"rig {self.rig.rig} warmed up")  # GL, pyrender and meshes are long-lived

    def _close(self) -> None:
        if self._renderer is not None:
            try:
                self._renderer.close()
            except Exception:  # closing a broken context must not mask the stop
                log.debug("renderer close failed", exc_info=True)
            self._renderer = None
        self._trackers.clear()
        self._warmed.clear()

    def _reset_renderer(self) -> None:
        """After a failed step: a fresh GL context next frame (a broken one stays broken)."""
        self._close()
        self._owner.clear()
        self._applied.clear()

    # ------------------------------------------------------------------ one frame

    def process(self, frame: Frame) -> None:
        """One tracking step for ``frame`` (see the module docstring)."""
        rig_id = self.rig.rig
        msg = frame.msg
        stamp = int(msg.stamp_ns)
        t_start = time.perf_counter()
        self.stats.observe("queue", t_start - frame.received)
        with self.rig.lock:
            info, intr, info_seq = self.rig.info, self.rig.intr, self.rig.info_seq
            last_stamp = self.rig.last_stamp
            snaps = [_Snap(e, e.generation, e.net, e.T_co.copy(), e.stamp_ns, e.state,
                           e.confidence, e.restored) for e in self.rig.objects.values()]
            imu_st, imu_six = self.rig.imu.stamps_ns, self.rig.imu.samples
            imu_q = self.rig.imu.orientations
            # raw body-frame gyro from the oldest object's last pose to this frame:
            # the gyro prior's camera rotation (tracking.gyro_prior)
            t_from = min((s.stamp_ns for s in snaps), default=stamp)
            gyro_st, gyro_g = self.rig.gyro.between(min(t_from, stamp), stamp)
            T_cam_imu = self.rig.T_cam_imu
        if info is None or intr is None:
            drop_frame(self.stats, rig_id, "no_camera_info")
            _rl.warning(f"noinfo-{rig_id if snaps else '?'}",
                        "rig %s: frame dropped: no CameraInfo received yet. Publish the rig's "
                        "intrinsics on %s (CameraInfo: width, height, K, D, T_cam_imu) before "
                        "or with its frames", rig_id,
                        camera_info_key(rig_id, prefix=self.config.prefix))
            return
        if (msg.width, msg.height) != (intr.width, intr.height):
            drop_frame(self.stats, rig_id, "bad_image")
            _rl.warning(f"size-{rig_id if snaps else '?'}",
                        "rig %s: frame dropped: it is %dx%d but the CameraInfo says %dx%d; "
                        "publish CameraInfo for the resolution the camera sends", rig_id,
                        msg.width, msg.height, intr.width, intr.height)
            return
        clock_reset = False  # counted below, once the frame has decoded
        if last_stamp is not None and stamp <= last_stamp:
            if last_stamp - stamp <= self.config.tracking.clock_reset_s * 1e9:
                drop_frame(self.stats, rig_id, "out_of_order")
                _rl.warning(f"order-{rig_id if snaps else '?'}",
                            "rig %s: frame %d dropped: not newer than the last processed "
                            "frame %d (out of order or duplicated)", rig_id, stamp, last_stamp)
                return
            if not frame.clock_step:  # (the callback drops these: its clock is ahead)
                drop_frame(self.stats, rig_id, "out_of_order")
                return
            clock_reset = True
        elif frame.clock_step:  # frames stamped off the clock were checked by the callback
            clock_reset = True
        # Decoded (with nothing to track, its header was checked by the callback)
        # before the frame may move the rig's clock: a garbage frame stamped ahead
        # must not turn the camera's real frames into out_of_order drops.
        t0 = time.perf_counter()
        scale = self._decode_reduction(snaps, intr, msg.encoding)
        try:
            if snaps:
                image, scale = self._decode(msg, scale)
        except (ValueError, cv2.error) as e:
            drop_frame(self.stats, rig_id, "decode")
            _rl.warning(f"decode-{rig_id}", "rig %s: frame %d dropped: %s image does not "
                        "decode (%s); check the camera publisher's encoder", rig_id, stamp,
                        msg.encoding, e)
            return
        t1 = time.perf_counter()
        if clock_reset:
            log.warning("rig %s: frame stamp went %s %.1f s: taking it as a restarted "
                        "sensor clock; tracking goes on from the current poses", rig_id,
                        "back" if stamp < (last_stamp or 0) else "ahead",
                        abs((last_stamp or 0) - stamp) / 1e9)
            self.stats.inc("clock_resets", rig=rig_id)
        with self.rig.lock:
            self.rig.last_stamp = stamp
        if not snaps:
            self._finish(frame, t_start, [])
            return
        self.stats.observe("decode", t1 - t0)
        if scale > 1:
            self.stats.inc("frames_decoded_reduced", rig=rig_id)
        if intr.distortion_model != "none" and any(intr.D):
            # the tracker is pinhole: undo the lens distortion once, in the frame of K
            image = undistort_image(image, intr)
            t_u, t1 = t1, time.perf_counter()
            self.stats.observe("undistort", t1 - t_u)
        trk = self.config.tracking
        n = int(np.searchsorted(imu_st, stamp, side="right"))
        window, winfo = imuw.imu_window(imu_st[:n], imu_six[:n], stamp, trk.imu_window,
                                        trk.imu_rate_hz, trk.imu_max_gap_s)
        if winfo.n_real == 0:
            self.stats.inc("imu_windows_empty", rig=rig_id)
        elif winfo.n_filled > trk.imu_window // 10:
            # More than a tenth of the window held, not measured: IMU late or gappy.
            self.stats.inc("imu_windows_partial", rig=rig_id)
        # A rig that sends no IMU (or none for this frame's window): the visual head
        # alone, never an all-zero window, and no prior.
        camera_only = winfo.n_real == 0
        if camera_only:
            self.stats.inc("frames_camera_only", rig=rig_id)
            _rl.warning(f"camera-only-{rig_id}",
                        "rig %s: no IMU samples for frame %d: tracking with the visual head "
                        "alone (no gyro prior). Publish the rig's IMU on its imu key for "
                        "visual-inertial tracking", rig_id, stamp)
        rotation = None if camera_only or not trk.gyro_prior or not len(gyro_st) else \
            gyro_camera_rotation(gyro_st, gyro_g, T_cam_imu, trk.imu_max_gap_s)
        translation = None if rotation is None or not trk.translation_filter else \
            imu_camera_translation(imu_st, imu_six, imu_q, T_cam_imu, trk.imu_max_gap_s)
        self.stats.observe("imu_window", time.perf_counter() - t1)

        # Tracks that go on across a gap (frames missed, a clock step) are reported
        # stale until the loss criterion has passed revalidate_frames frames again.
        gap_ns = trk.stale_after_s * 1e9
        # (A track stepped in the rig's last frame carries that frame's stamp; one
        # (re)initialised since carries its init's.)
        gapped = {s.entry.obj for s in snaps
                  if s.stamp_ns == last_stamp and not s.restored and s.state == "tracking"
                  and (clock_reset or stamp - s.stamp_ns > gap_ns)}
        self._sync_trackers(snaps, intr, info_seq, stamp, clock_reset)
        for tracker in self._trackers.values():
            active = [o for o, tr in tracker.tracks.items() if tracker.steppable(tr, stamp)]
            if not active:
                continue
            tm = tracker.step(image, stamp, None if camera_only else window, objects=active,
                              image_scale=scale, camera_rotation=rotation,
                              camera_translation=translation)
            for stage in ("crop_s", "render_s", "network_s", "update_s"):
                self.stats.observe(stage[:-2], getattr(tm, stage))
            self.stats.observe("track", tm.total())
        self._finish(frame, t_start, snaps, msg.frame_id or info.frame_id, gapped)

    @staticmethod
    def _decode(msg, scale: int) -> tuple[np.ndarray, int]:
        """(the frame's image at 1/scale, scale); a JPEG that will not decode reduced
        is decoded in full, scale 1 (the frame is not lost to the optimisation)."""
        if scale > 1:
            try:
                return decode_image(msg.data, msg.encoding, msg.width, msg.height, scale), scale
            except (ValueError, cv2.error):
                log.debug("reduced decode failed; decoding in full", exc_info=True)
        return decode_image(msg.data, msg.encoding, msg.width, msg.height), 1

    def _decode_reduction(self, snaps: list[_Snap], intr, encoding: str) -> int:
        """1, 2 or 4: how far this frame's JPEG may be reduced at decode for the
        crops of every object that will be tracked in it (``tracking.reduced_decode``)."""
        if not self.config.tracking.reduced_decode:
            return 1
        return frame_decode_reduction(
            intr, [(s.entry.mesh.model, s.T_co, s.net.net_hw)
                   for s in snaps if s.state == "tracking"], encoding)

    def _tracker(self, net: LoadedNet, intr) -> Tracker:
        tracker = self._trackers.get(net.path)
        if tracker is None:
            if self._renderer is None:
                self._renderer = Renderer()  # GL context made on first render, here
            trk = self.config.tracking
            tracker = Tracker(net.predict, self._renderer, intr,
                              TrackerConfig(net_hw=net.net_hw,
                                            recover_s=trk.recover_s,
                                            loss_min_frames=trk.loss_min_frames,
                                            iterations=trk.iterations,
                                            translation_filter=trk.position_filter(),
                                            **prior_settings(
                                                trk.prior_rotation_gain,
                                                trk.prior_translation_gain,
                                                trk.prior_max_step_deg,
                                                trk.prior_max_step_mm,
                                                trk.prior_velocity,
                                                (trk.visibility_gate_lo,
                                                 trk.visibility_gate_hi))))
            self._trackers[net.path] = tracker
        return tracker

    def _sync_trackers(self, snaps: list[_Snap], intr, info_seq: int, stamp: int,
                       clock_reset: bool) -> None:
        """Trackers <- registry: (re)initialise changed objects, drop removed ones."""
        if info_seq != self._info_seq:
            for tracker in self._trackers.values():
                tracker.intr = intr
            self._info_seq = info_seq
        wanted = {s.entry.obj for s in snaps}
        for obj in [o for o in self._owner if o not in wanted]:
            self._trackers[self._owner.pop(obj)].remove(obj)
            self._applied.pop(obj, None)
        for s in snaps:
            obj = s.entry.obj
            if self._applied.get(obj) == s.generation and not s.restored:
                continue
            old = self._owner.pop(obj, None)
            if old is not None:
                self._trackers[old].remove(obj)
            self._applied[obj] = s.generation
            if s.state != "tracking":
                continue  # lost / uninitialised: waits for an init or reset
            tracker = self._tracker(s.net, intr)
            # A restored pose's stamp is from the previous run's clock: start it
            # just before this frame so that this frame steps it.
            start = min(s.stamp_ns, stamp - 1) if s.restored else s.stamp_ns
            tracker.init(obj, s.entry.mesh.model, s.T_co, start)
            self._owner[obj] = s.net.path
        if clock_reset:
            for tracker in self._trackers.values():
                for tr in tracker.tracks.values():
                    tr.stamp_ns = min(tr.stamp_ns, stamp - 1)

    def _finish(self, frame: Frame, t_start: float, snaps: list[_Snap],
                frame_id: str = "", gapped: frozenset[str] | set[str] = frozenset()) -> None:
        """Write results back, publish poses and loss events, count the frame;
        objects in ``gapped`` start a re-validation (reported stale meanwhile)."""
        revalidate = self.config.tracking.revalidate_frames
        rig_id = self.rig.rig
        now = time.monotonic()
        results = []
        events = []
        with self.rig.lock:
            self.rig.last_frame = now
            for s in snaps:
                e = s.entry
                path = self._owner.get(e.obj)
                tr = self._trackers[path].tracks.get(e.obj) if path else None
                if self.rig.objects.get(e.obj) is not e or e.generation != s.generation:
                    continue  # re-initialised meanwhile: its new state wins
                if tr is not None:
                    implausible = pose_problem(tr.T_co, self.config.limits.max_distance_m) \
                        if tr.status is TrackStatus.TRACKING else None
                    if implausible is not None:  # lost, its last plausible pose kept
                        tr.status, tr.lost_reason = TrackStatus.LOST, implausible
                        tr.T_co, tr.confidence = e.T_co.copy(), 0.0
                        self.stats.inc("poses_implausible", rig=rig_id)
                    was = e.state
                    e.T_co = tr.T_co.copy()
                    e.stamp_ns = tr.stamp_ns
                    e.state = tr.status.value
                    e.confidence = float(tr.confidence)
                    e.updated = now
                    if e.obj in gapped:
                        e.unconfirmed = revalidate
                    e.unconfirmed = max(0, e.unconfirmed - 1) if e.state == "tracking" else 0
                    if e.state == "tracking" and was == "lost":
                        self.stats.inc("objects_recovered", rig=rig_id)
                    if e.state == "lost" and was != "lost":
                        e.lost_reason = tr.lost_reason
                        events.append(ObjectEvent(rig=rig_id, object=e.obj,
                                                  stamp_ns=int(frame.msg.stamp_ns),
                                                  event="lost", reason=tr.lost_reason))
                elif s.restored:
                    e.updated = now  # a restored lost object: no longer stale, still lost
                e.restored = False
                if frame_id:
                    e.frame_id = frame_id
                results.append(pose_message(rig_id, e.obj, e.T_co, e.stamp_ns, e.frame_id,
                                            e.reported_status(now, float("inf")),
                                            e.confidence))
        t_pub = time.perf_counter()
        for pose in results:
            self.outputs.pose(rig_id, pose.object, codec.encode(pose))
        for ev in events:
            log.warning("rig %s: object %s lost at %d: %s. It is still tracked for "
                        "tracking.recover_s = %g s and may come back by itself; else send a "
                        "reset (or init) query to re-initialise it", rig_id, ev.object,
                        ev.stamp_ns, ev.reason, self.config.tracking.recover_s)
            self.stats.inc("objects_lost", rig=rig_id)
            self.outputs.event(ev)
        t_end = time.perf_counter()
        if results:
            self.stats.observe("publish", t_end - t_pub)
            self.stats.observe("frame_to_pose", t_end - frame.received)
            self.stats.inc("poses_published", len(results), rig=rig_id)
            self.on_change()
        self.stats.observe("step", t_end - t_start)
        self.stats.inc("frames_processed", rig=rig_id)
        self.stats.frame_done(rig_id)
