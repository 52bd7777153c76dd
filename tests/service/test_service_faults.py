"""Faults of a live deployment: sensors that stop, gap, jump or repeat; a service killed
with SIGKILL; a damaged state file; a Zenoh router that goes away and comes back.

Each test asserts what the clients see (pose query status, the objects list, the
published poses) and what the stats count. Two kinds of rig:

- :class:`FakeRig` (wall-clock stamps, its own thread) where time matters: a rig
  that stops, a camera pause, the kill and the router tests;
- :class:`HandRig` (a synthetic sensor clock, fed frame by frame by the test, each
  frame waited for) where exact counts matter: IMU gaps, clock jumps, duplicated
  and reordered frames.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from tests.support.service import (
    Collector,
    FakeRig,
    H,
    W,
    camera_info,
    client,
    endpoint,
    get,
    get_one,
    init_request,
    running,
    service_config,
    start_cli,
    wait_for,
)
from vipose.protocol import codec
from vipose.protocol.keys import (
    camera_image_key,
    camera_info_key,
    imu_key,
    init_key,
    objects_key,
    pose_key,
    stats_key,
)
from vipose.protocol.messages import CameraImage, ImuBatch, ObjectEvent, ObjectPose
from vipose.service.node.config import TrackingConfig
from vipose.service.node.service import Service

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(60)]

MS = 1_000_000  # ns
T0 = 1_000_000_000_000  # the hand rig's sensor clock at its first IMU sample (1000 s)
IMU_DT = 5 * MS  # 200 Hz


# ---------------------------------------------------------------------- helpers


class HandRig:
    """A rig driven by the test on a synthetic sensor clock: 200 Hz IMU in batches of 4
    (still: gravity only) and raw frames, each frame waited for until the service has
    processed or dropped it (so counts are exact)."""

    def __init__(self, session: zenoh.Session, svc: Service, rig: str = "hand") -> None:
        self.session = session
        self.svc = svc
        self.rig = rig
        self.image = np.random.default_rng(2).integers(0, 255, (H, W, 3), np.uint8).tobytes()
        self._img = session.declare_publisher(camera_image_key(rig))
        self._imu = session.declare_publisher(imu_key(rig),
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self.imu_sent = 0
        self.imu_next: int | None = None  # stamp of the next IMU sample to send
        self.imu_hold: tuple[int, int] | None = None  # (start, end): no samples in [start, end)

    def counter(self, name: str) -> int:
        return self.svc.stats_snapshot().counters.get(f"{name}--{self.rig}", 0)

    def start(self, t_imu: int) -> None:
        """Camera info, then the IMU clock starts at ``t_imu``."""
        self.session.put(camera_info_key(self.rig), codec.encode(camera_info(0)))
        wait_for(lambda: self.svc.registry.known(self.rig)
                 and self.svc.registry.get(self.rig).info is not None, 5, "camera info taken")
        self.imu_next = t_imu

    def imu_until(self, t: int) -> None:
        """Send the IMU samples up to ``t`` (inclusive) not sent yet, skipping the hold."""
        assert self.imu_next is not None
        stamps = np.arange(self.imu_next, t + 1, IMU_DT, dtype=np.int64)
        if len(stamps):
            self.imu_next = int(stamps[-1]) + IMU_DT
        if self.imu_hold is not None:
            a, b = self.imu_hold
            stamps = stamps[(stamps < a) | (stamps >= b)]
        for i in range(0, len(stamps), 4):
            self.send_imu(stamps[i:i + 4])
        target = self.imu_sent
        # taken by the buffer, or dropped off the clock (a restarted clock, until the
        # service follows it): every sample accounted for
        wait_for(lambda: self.counter("imu_received")
                 + self.counter("imu_samples_dropped_off_clock") >= target, 5, "IMU received")

    def send_imu(self, stamps: np.ndarray) -> None:
        n = len(stamps)
        self._imu.put(codec.encode(ImuBatch(
            frame_id="imu", stamp_ns=np.asarray(stamps, np.int64),
            accel=np.tile([0.0, 0.0, 9.81], (n, 1)), gyro=np.zeros((n, 3)),
            orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))))
        self.imu_sent += n

    def put_frame(self, stamp: int) -> None:
        self._img.put(codec.encode(CameraImage(stamp_ns=int(stamp), frame_id="cam",
                                               encoding="rgb8", width=W, height=H,
                                               data=self.image)))

    def handled(self) -> int:
        return self.counter("frames_processed") + self.counter("frames_dropped")

    def frame(self, stamp: int, imu: bool = True) -> None:
        """IMU up to the frame's stamp (``imu``), then the frame; waits until handled."""
        if imu:
            self.imu_until(stamp)
        n = self.handled()
        self.put_frame(stamp)
        wait_for(lambda: self.handled() > n, 5, f"frame {stamp} handled")

    def close(self) -> None:
        self._img.undeclare()
        self._imu.undeclare()


@contextlib.contextmanager
def hand_service(tmp_path, model, obj: str = "box", **over
                 ) -> Iterator[tuple[Service, zenoh.Session, HandRig, Collector]]:
    """A service, a client, a hand rig with one object (sugar_box at 0.5 m) registered
    at T0 and a collector of its poses."""
    with running(service_config(tmp_path, model, **over)) as (svc, ep), client(ep) as s:
        rig = HandRig(s, svc)
        poses = Collector()
        s.declare_subscriber(f"vipose/{rig.rig}/objects/*/pose", poses)  # before the init
        rig.start(T0)
        ok, rep = get_one(s, init_key(rig.rig, obj),
                          init_request(obj, T0, catalogue="sugar_box"))
        assert ok and rep.ok, rep
        try:
            yield svc, s, rig, poses
        finally:
            rig.close()


def pose_status(s: zenoh.Session, rig: str, obj: str) -> ObjectPose:
    ok, pose = get_one(s, pose_key(rig, obj))
    assert ok, pose
    return pose


def list_statuses(s: zenoh.Session, rig: str) -> dict[str, str]:
    ok, lst = get_one(s, objects_key(rig))
    assert ok, lst
    return {o.object: o.status for o in lst.objects}


def wait_status(s: zenoh.Session, rig: str, obj: str, status: str, timeout: float) -> ObjectPose:
    """Poll the pose query until it answers ``status``; that pose."""
    got: list[ObjectPose] = []

    def check() -> bool:
        got[:] = [pose_status(s, rig, obj)]
        return got[0].status == status

    wait_for(check, timeout, f"{rig}/{obj} {status}", step=0.05)
    return got[0]


def pose_status_local(svc: Service, rig: str, obj: str) -> str:
    """The status the service would report now (read in-process)."""
    state = svc.registry.get(rig)
    with state.lock:
        entry = state.objects[obj]
        return entry.state


def wait_poses(poses: Collector, n: int, timeout: float, what: str) -> None:
    wait_for(lambda: len(poses.messages()) >= n, timeout, what)


def tracked_stamps(poses: Collector) -> list[int]:
    msgs = poses.messages()
    assert {p.status for p in msgs} == {"tracking"}, {p.status for p in msgs}
    return [p.stamp_ns for p in msgs]


def frames(start: int, stop: int, step: int = 100 * MS) -> list[int]:
    return list(range(start, stop, step))


# ---------------------------------------------------------------------- 1. rig away


def test_rig_stops_and_comes_back(tmp_path, still_model):
    """No frames for tracking.stale_after_s: queries say stale (last pose kept), the
    objects list too; frames again: tracking, new poses, nothing counted as a fault."""
    stale_s = 0.5
    cfg = service_config(tmp_path, still_model, tracking=TrackingConfig(stale_after_s=stale_s))
    with running(cfg) as (svc, ep), client(ep) as s:
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        rig = FakeRig(s).start()
        wait_for(lambda: svc.registry.known("rig0"), 5, "rig heard")
        ok, rep = get_one(s, init_key("rig0", "box"),
                          init_request("box", rig.now(), catalogue="sugar_box"))
        assert ok and rep.ok, rep
        wait_poses(poses, 3, 10, "poses")
        assert pose_status(s, "rig0", "box").status == "tracking"
        assert list_statuses(s, "rig0") == {"box": "tracking"}
        # From here on. (The rig's very first frame may beat its first camera info:
        # two keys, no order between them; that drop is right, and not this test's.)
        c0 = svc.stats_snapshot().counters

        rig.stop()  # the rig goes away mid-stream

        def all_handled() -> bool:
            c = svc.stats_snapshot().counters
            return c["frames_in--rig0"] == (c["frames_processed--rig0"]
                                            + c.get("frames_dropped--rig0", 0))

        wait_for(all_handled, 10, "the frames in flight handled")
        pose = wait_status(s, "rig0", "box", "stale", stale_s + 10)
        t_stale = time.perf_counter()
        with poses.lock:
            last_key, last, t_last = poses.items[-1]
        # not before stale_after_s without a frame (slack: the last pose's delivery)
        assert t_stale - t_last > stale_s - 0.3
        assert list_statuses(s, "rig0") == {"box": "stale"}
        # the last pose is kept, as it was
        assert pose.stamp_ns == last.stamp_ns == rig.last_frame_ns
        assert np.allclose(pose.position, last.position)
        n_before = len(poses.messages())

        rig2 = FakeRig(s).start()  # back (same sensor clock, later stamps)
        try:
            pose = wait_status(s, "rig0", "box", "tracking", 10)
            assert pose.stamp_ns > last.stamp_ns
            assert list_statuses(s, "rig0") == {"box": "tracking"}
            wait_poses(poses, n_before + 3, 10, "poses after the return")
        finally:
            rig2.stop()
        # after the gap the track is re-validated: stale until the loss criterion has
        # passed tracking.revalidate_frames frames, then tracking
        msgs = poses.messages()
        assert {p.status for p in msgs[:n_before]} <= {"tracking", "stale"}
        assert msgs[n_before].status == "stale"
        assert "tracking" in {p.status for p in msgs[n_before:]}
        stamps = [p.stamp_ns for p in msgs]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert stamps[n_before] > last.stamp_ns
        c = svc.stats_snapshot().counters
        for bad in ("out_of_order", "error", "decode", "no_camera_info"):
            key = f"frames_dropped_{bad}--rig0"
            assert c.get(key, 0) == c0.get(key, 0), bad
        assert c.get("clock_resets", 0) == 0


# ---------------------------------------------------------------------- 2. IMU gaps


@pytest.mark.parametrize("gap_s", [0.1, 2.0], ids=["gap0.1s", "gap2s"])
def test_imu_gap(tmp_path, still_model, gap_s):
    """The IMU stops for ``gap_s`` while the camera goes on at 10 Hz (defaults: 1 s
    window of 200 samples, 2 s buffer, 50 ms longest bridged gap).

    0.1 s: one gap counted (imu_gaps); it is at most a tenth of a window, so no
    window counts as partial or empty. 2 s: as long as the buffer: the samples
    before it age out as the new ones come (counted imu_evicted, so no gap is
    counted: ImuBuffer counts a gap only between two buffered samples); windows of
    frames while the IMU is silent turn partial, then empty (more than a window
    without a sample), and after the return partial until a window's worth of new
    samples is in, then full again. Either way every frame tracks."""
    with hand_service(tmp_path, still_model) as (svc, s, rig, poses):
        sent = frames(T0 + 1050 * MS, T0 + 1250 * MS)  # IMU since T0: full windows
        for f in sent:
            rig.frame(f)
        c0 = svc.stats_snapshot().counters
        assert c0.get("imu_gaps--hand", 0) == 0
        assert c0.get("imu_windows_partial--hand", 0) == 0
        assert c0.get("imu_windows_empty--hand", 0) == 0
        buffered = len(svc.registry.get("hand").imu)

        t_last = rig.imu_next - IMU_DT  # the last sample before the gap
        t_back = t_last + round(gap_s * 1e9)  # the first sample after it
        rig.imu_hold = (t_last + IMU_DT, t_back)
        during = frames(sent[-1] + 50 * MS, t_back)  # frames while the IMU is silent
        after = frames(during[-1] + 100 * MS, t_back + 1300 * MS)
        for f in during:
            rig.frame(f)
        c_during = svc.stats_snapshot().counters
        for f in after[:-2]:
            rig.frame(f)
        c_late = svc.stats_snapshot().counters
        for f in after[-2:]:  # more than a window after the return
            rig.frame(f)
        c = svc.stats_snapshot().counters

        def d(name: str, c1=c, c_ref=c0) -> int:
            key = f"{name}--hand"
            return c1.get(key, 0) - c_ref.get(key, 0)

        sent += during + after
        wait_poses(poses, len(sent), 5, "a pose per frame")
        assert tracked_stamps(poses) == sent  # every frame tracked, in order
        assert c["frames_processed--hand"] == len(sent)
        assert c.get("frames_dropped--hand", 0) == 0
        assert c["imu_received--hand"] == rig.imu_sent
        assert d("imu_too_old") == d("imu_duplicates") == d("imu_out_of_order") == 0
        # full windows again once a window's worth of samples came after the gap
        assert d("imu_windows_partial", c, c_late) == d("imu_windows_empty", c, c_late) == 0
        imu = svc.registry.get("hand").imu
        if gap_s < 1.0:
            assert d("imu_gaps") == 1
            assert d("imu_windows_partial") == d("imu_windows_empty") == 0
            assert np.diff(imu.stamps_ns).max() == round(gap_s * 1e9)  # the hole is kept
        else:
            assert d("imu_gaps") == 0  # the sample before it is gone: evicted, not a gap
            assert d("imu_evicted") >= buffered
            assert imu.oldest_ns >= t_back  # only samples of after the gap are left
            # silent IMU: a window ending s after the last sample holds s / 5 ms of its
            # 200 points: partial past a tenth (0.1 s), empty from the whole window on
            late = [f - t_last for f in during]
            n_empty = sum(dt >= 1000 * MS for dt in late)
            n_partial = sum(100 * MS < dt < 1000 * MS for dt in late)
            assert n_empty >= 5 and n_partial >= 5
            assert d("imu_windows_empty", c_during) == n_empty
            assert d("imu_windows_partial", c_during) == n_partial
            # after the return: partial until the window is covered again
            assert d("imu_windows_partial", c_late, c_during) >= 5
            assert d("imu_windows_empty", c_late, c_during) == 0
        assert pose_status(s, "hand", "box").status == "tracking"


# ---------------------------------------------------------------------- 3. camera gap


def test_camera_pause(tmp_path, still_model):
    """Frames pause for longer than stale_after_s and rig_idle_s while the IMU goes on:
    the status turns stale, the rig's worker is released (its GL context freed), no
    pose is published meanwhile; the next frame starts a new worker and tracking goes
    on from the last pose (stale until re-validated), with nothing counted as a fault."""
    cfg = service_config(tmp_path, still_model,
                         tracking=TrackingConfig(stale_after_s=0.4, rig_idle_s=0.6))
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s) as rig:
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        wait_for(lambda: svc.registry.known("rig0"), 5, "rig heard")
        ok, rep = get_one(s, init_key("rig0", "box"),
                          init_request("box", rig.now(), catalogue="sugar_box"))
        assert ok and rep.ok, rep
        wait_poses(poses, 3, 10, "poses")
        state = svc.registry.get("rig0")
        worker = state.worker
        assert worker is not None and worker.is_alive()

        rig.send_frames = False  # the camera pauses, the IMU does not
        wait_status(s, "rig0", "box", "stale", 10)
        wait_for(lambda: state.worker is None, 10, "the idle worker released")
        worker.join(5)
        assert not worker.is_alive()
        assert list_statuses(s, "rig0") == {"box": "stale"}
        n_poses = len(poses.messages())
        last = poses.messages()[-1]
        imu0 = svc.stats_snapshot().counters["imu_received--rig0"]
        wait_for(lambda: svc.stats_snapshot().counters["imu_received--rig0"] > imu0 + 20, 5,
                 "IMU still coming")
        assert len(poses.messages()) == n_poses  # no frame, no pose

        rig.send_frames = True
        pose = wait_status(s, "rig0", "box", "tracking", 10)
        assert state.worker is not None and state.worker is not worker
        assert state.worker.is_alive()
        wait_poses(poses, n_poses + 3, 10, "poses after the pause")
        new = poses.messages()[n_poses]
        assert new.stamp_ns - last.stamp_ns > 0.4e9  # the first frame after the pause
        assert np.allclose(new.position, last.position, atol=1e-6)  # from the last pose
        assert pose.stamp_ns > last.stamp_ns
        assert list_statuses(s, "rig0") == {"box": "tracking"}
        # re-validated after the pause: stale for revalidate_frames - 1 poses
        msgs = poses.messages()
        assert new.status == "stale" and "tracking" in {p.status for p in msgs[n_poses:]}
        assert {p.status for p in msgs[:n_poses]} <= {"tracking", "stale"}
        c = svc.stats_snapshot().counters
        for bad in ("out_of_order", "error", "decode"):
            assert c.get(f"frames_dropped_{bad}--rig0", 0) == 0, bad
        assert c.get("clock_resets", 0) == 0


# ---------------------------------------------------------------------- 4. clock jumps


def test_clock_jump_backwards(tmp_path, still_model):
    """Frame stamps going back by less than tracking.clock_reset_s (5 s) are dropped as
    out_of_order; a sensor clock restarted far back is taken as such once its frames
    have come for 1 s with none on the old clock (clock_resets, and for the IMU
    imu_clock_resets: the old clock's samples are forgotten instead
    of every new sample being refused as too old): tracking goes on on the new clock,
    with full IMU windows again after a window's worth of new samples."""
    with hand_service(tmp_path, still_model) as (svc, s, rig, poses):
        old = frames(T0 + 1050 * MS, T0 + 1350 * MS)
        for f in old:
            rig.frame(f)
        rig.frame(old[-1] - 50 * MS, imu=False)  # a small step back
        rig.frame(old[-1] - 4_000 * MS, imu=False)  # 4 s back: still < clock_reset_s
        assert rig.counter("frames_dropped_out_of_order") == 2
        assert rig.counter("clock_resets") == 0

        # the sensor restarts: its clock starts again near 0 (1000 s back). One frame
        # that far back is dropped (out_of_order: it could be forged); frames on the
        # new clock, agreeing with each other and with none on the old clock between
        # them, are followed once they have come for 1 s (at the camera's pace here).
        t1 = 5_000 * MS
        rig.imu_next = t1
        new = frames(t1 + 50 * MS, t1 + 2450 * MS)
        for f in new[:-2]:
            rig.frame(f)
            time.sleep(0.1)  # the camera's 10 Hz
        assert rig.counter("clock_resets") == 1
        assert rig.counter("imu_clock_resets") == 1
        assert rig.counter("imu_too_old") == 0
        c_late = svc.stats_snapshot().counters
        for f in new[-2:]:  # a window's worth of new-clock samples before these
            rig.frame(f)
        c = svc.stats_snapshot().counters
        for name in ("imu_windows_partial--hand", "imu_windows_empty--hand"):
            assert c.get(name, 0) == c_late.get(name, 0), name
        skipped = c["frames_dropped_out_of_order--hand"] - 2  # before the new clock was taken
        assert 2 <= skipped <= len(new) - 12, skipped
        assert c["clock_resets--hand"] == 1
        assert c["frames_dropped--hand"] == 2 + skipped
        assert c["imu_too_old--hand"] == 0
        accepted = new[skipped:]
        assert c["frames_processed--hand"] == len(old) + len(accepted)
        imu = svc.registry.get("hand").imu
        assert imu.oldest_ns >= t1 and imu.newest_ns == new[-1]

        wait_poses(poses, len(old) + len(accepted), 5, "a pose per accepted frame")
        msgs = poses.messages()
        assert [p.stamp_ns for p in msgs] == old + accepted
        # the clock reset is a gap: the track is re-validated (stale) before tracking
        revalidate = svc.config.tracking.revalidate_frames
        assert [p.status for p in msgs] == (["tracking"] * len(old) + ["stale"] * (revalidate - 1)
                                            + ["tracking"] * (len(accepted) - revalidate + 1))
        pose = pose_status(s, "hand", "box")
        assert pose.status == "tracking" and pose.stamp_ns == new[-1]
        assert list_statuses(s, "hand") == {"box": "tracking"}
        # prediction works on the new clock (gyro ring restarted with it)
        ok, pred = get_one(s, pose_key("hand", "box") + f"?at={new[-1] + 20 * MS}")
        assert ok and pred.stamp_ns == new[-1] + 20 * MS, pred
        assert np.allclose(pred.position, pose.position)


# ---------------------------------------------------------------------- 5. duplicates


def test_duplicated_and_reordered_frames(tmp_path, still_model):
    """A repeated or older frame is dropped as out_of_order (no pose for it); a burst
    of them sent at once leaves every accepted pose in stamp order and
    frames_in = processed + dropped; duplicated IMU batches are counted and kept once."""
    with hand_service(tmp_path, still_model) as (svc, s, rig, poses):
        t = [T0 + (1000 + 50 * i) * MS for i in range(12)]
        for f in (t[1], t[1], t[3], t[2], t[4]):  # duplicate, then an older one
            rig.frame(f)
        assert rig.counter("frames_dropped_out_of_order") == 2
        assert rig.counter("frames_processed") == 3
        wait_poses(poses, 3, 5, "three poses")
        assert tracked_stamps(poses) == [t[1], t[3], t[4]]

        rig.imu_until(t[11])
        n_imu = len(svc.registry.get("hand").imu)
        rig.send_imu(np.array([t[10], t[10] + IMU_DT, t[11]]))  # samples sent again
        wait_for(lambda: rig.counter("imu_duplicates") == 3, 5, "IMU duplicates counted")
        assert len(svc.registry.get("hand").imu) == n_imu

        burst = [t[6], t[5], t[6], t[8], t[7], t[8], t[9], t[9]]  # no waiting in between
        for f in burst:
            rig.put_frame(f)
        n_in = 5 + len(burst)
        wait_for(lambda: rig.counter("frames_in") == n_in and rig.handled() == n_in, 10,
                 "the burst handled")
        c = svc.stats_snapshot().counters
        assert c["frames_in--hand"] == c["frames_processed--hand"] + c["frames_dropped--hand"]
        dropped_burst = c["frames_dropped--hand"] - 2
        assert dropped_burst == (c.get("frames_dropped_out_of_order--hand", 0) - 2
                                 + c.get("frames_dropped_stale--hand", 0))
        assert dropped_burst >= 4  # t5, t6, t8, t9 repeated or late, whatever the timing
        for bad in ("error", "decode", "bad_image"):
            assert c.get(f"frames_dropped_{bad}--hand", 0) == 0, bad
        wait_poses(poses, c["frames_processed--hand"], 5, "a pose per processed frame")
        stamps = tracked_stamps(poses)
        assert len(stamps) == c["frames_processed--hand"]
        assert all(a < b for a, b in zip(stamps, stamps[1:], strict=False))
        assert set(stamps[3:]) <= set(t[5:10]) and stamps[-1] == t[9]
        rig.frame(t[11])  # and the rig goes on
        assert pose_status(s, "hand", "box").stamp_ns == t[11]
        assert list_statuses(s, "hand") == {"box": "tracking"}


# ---------------------------------------------------------------------- 6. SIGKILL


def _start_cli(args: list[str]) -> tuple[subprocess.Popen, list[str]]:
    proc, lines = start_cli(args)
    wait_for(lambda: any(" ready: " in ln for ln in lines) or proc.poll() is not None, 45,
             "the service ready", step=0.05)
    assert proc.poll() is None, "".join(lines)
    return proc, lines


@pytest.mark.timeout(120)
def test_sigkill_mid_stream_then_restart(tmp_path, still_model, random_model):
    """A service saving every 0.1 s is killed with SIGKILL while tracking: objects.json is
    whole whenever read (atomic replace); a temporary left by a killed writer is removed
    at the next start; the restarted service restores both objects as stale (last
    poses), then the tracking one tracks on and the lost one stays lost."""
    state = tmp_path / "state"
    conf = tmp_path / "service.toml"
    conf.write_text(f'instance = "faulty"\npersist_interval_s = 0.1\nstats_interval_s = 0.5\n'
                    f'[models]\ndefault = "{still_model}"\n'
                    f'[models.named]\nrandom = "{random_model}"\n')
    ep = endpoint()
    args = ["--config", str(conf), "--state-dir", str(state), "--listen", ep]
    proc, lines = _start_cli(args)
    try:
        with client(ep) as s, FakeRig(s) as rig:
            poses, events = Collector(), Collector()
            s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
            s.declare_subscriber("vipose/rig0/objects/*/event", events)
            def init_box() -> bool:  # refused until the service has heard the rig
                replies = get(s, init_key("rig0", "box"),
                              init_request("box", rig.now(), catalogue="sugar_box"), timeout=2)
                return bool(replies) and replies[0][0] and replies[0][1].ok

            wait_for(init_box, 10, "box registered", step=0.2)
            ok, rep = get_one(s, init_key("rig0", "lossy"), init_request(
                "lossy", rig.now(), catalogue="tomato_soup_can", x=0.1, model="random"))
            assert ok and rep.ok, rep
            wait_for(lambda: any(isinstance(e, ObjectEvent) and e.event == "lost"
                                 for e in events.messages()), 15, "lossy lost")
            # polled: on a loaded host the box may lag a frame period past stale_after_s
            # and read "stale" until its next frame is processed
            wait_for(lambda: list_statuses(s, "rig0") == {"box": "tracking", "lossy": "lost"},
                     10, "box tracking, lossy lost", step=0.1)

            def saved() -> dict[str, dict]:
                doc = json.loads((state / "objects.json").read_bytes())  # whole, every time
                return {o["object"]: o for o in doc["objects"]}

            wait_for(lambda: {k: v["status"] for k, v in saved().items()}
                     == {"box": "tracking", "lossy": "lost"}, 5, "both saved")
            # read it while the service keeps replacing it (poses change every frame)
            stamps = set()
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                stamps.add(saved()["box"]["stamp_ns"])
                time.sleep(0.01)
            assert len(stamps) >= 3, "the state file was not rewritten while tracking"
            proc.send_signal(signal.SIGKILL)  # mid-stream, mid-save or not
            assert proc.wait(10) == -signal.SIGKILL
            box_last = [p for p in poses.messages() if p.object == "box"][-1]
    finally:
        if proc.poll() is None:
            proc.kill()

    doc = saved()
    assert set(doc) == {"box", "lossy"}
    assert doc["box"]["status"] == "tracking" and doc["lossy"]["status"] == "lost"
    assert doc["box"]["stamp_ns"] <= box_last.stamp_ns
    # what a writer killed between write and rename leaves: a partial temporary
    leftover = state / f".objects.json.tmp-{proc.pid}-1"
    leftover.write_bytes((state / "objects.json").read_bytes()[:40])

    proc, lines = _start_cli(args)  # the dead one's lock went with it
    try:
        assert not leftover.exists()
        assert not list(state.glob(".*tmp*"))
        assert any("restored 2 object(s)" in ln for ln in lines), "".join(lines)
        with client(ep) as s:
            assert list_statuses(s, "rig0") == {"box": "stale", "lossy": "stale"}
            pose = pose_status(s, "rig0", "box")
            assert pose.status == "stale" and pose.stamp_ns == doc["box"]["stamp_ns"]
            assert np.allclose(pose.position, np.array(doc["box"]["T_co"])[:3, 3])
            assert pose_status(s, "rig0", "lossy").status == "stale"
            with FakeRig(s):
                wait_status(s, "rig0", "box", "tracking", 15)
                lossy = wait_status(s, "rig0", "lossy", "lost", 5)
                assert lossy.confidence == 0.0
                assert list_statuses(s, "rig0") == {"box": "tracking", "lossy": "lost"}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert {k: v["status"] for k, v in saved().items()} == {"box": "tracking", "lossy": "lost"}


_RECORD = {"rig": "rig0", "object": "box", "mesh": {"catalogue": "sugar_box", "scale": 1.0},
           "model": None, "T_co": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0.5],
                                   [0, 0, 0, 1.0]],
           "stamp_ns": 123, "status": "tracking", "confidence": 1.0, "frame_id": "cam"}


def _state_doc(*records) -> bytes:
    return json.dumps({"version": 1, "saved_ns": 1, "objects": list(records)}, indent=1).encode()


@pytest.mark.parametrize("damage", ["truncated", "garbage", "bad_records"])
def test_damaged_state_file(tmp_path, still_model, caplog, damage):
    """A state file cut short or full of garbage bytes is moved aside with an error log
    naming it and the service starts empty; damaged records in a valid file are skipped
    (logged, naming the field) while the good ones are restored. Never a crash."""
    state = tmp_path / "state"
    state.mkdir()
    good = _state_doc(_RECORD)
    data = {"truncated": good[: len(good) // 2],
            "garbage": b"\xff\xfe\x00\x9c" + os.urandom(200),
            "bad_records": _state_doc(
                _RECORD, dict(_RECORD, object="b1", stamp_ns="soon"),
                dict(_RECORD, object="b2", T_co="identity"),
                dict(_RECORD, object="b3", T_co=[[1, 2], [3, 4]]),
                dict(_RECORD, object="b4", mesh={"catalogue": "sugar_box", "scale": None}),
                ["not", "a", "record"]),
            }[damage]
    (state / "objects.json").write_bytes(data)
    caplog.set_level("ERROR", logger="vipose")
    with running(service_config(tmp_path, still_model)) as (svc, ep), client(ep) as s:
        errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
        if damage == "bad_records":
            assert list_statuses(s, "rig0") == {"box": "stale"}
            assert len(errors) == 5, errors
            for i, what in enumerate(("stamp_ns", "T_co", "T_co", "mesh: scale", "expected an"),
                                     start=1):
                assert any(f"record {i} skipped ({what}" in m for m in errors), (i, errors)
        else:
            assert svc.registry.n_objects() == 0
            assert len(errors) == 1 and "is not a valid state file" in errors[0], errors
            aside = list(state.glob("objects.json.corrupt-*"))
            assert len(aside) == 1 and aside[0].read_bytes() == data
            assert str(aside[0]) in errors[0]
        ok, st = get_one(s, stats_key("svc"))  # and it serves
        assert ok and st.counters["objects"] == svc.registry.n_objects()
    doc = json.loads((state / "objects.json").read_text())  # rewritten whole at stop
    assert [o["object"] for o in doc["objects"]] == (["box"] if damage == "bad_records" else [])


# ---------------------------------------------------------------------- 7. router


def _router(ep: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    return zenoh.open(conf)


@contextlib.contextmanager
def _via_router(ep: str) -> Iterator[zenoh.Session]:
    """A client-mode session (all its traffic through the router at ``ep``)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    s = zenoh.open(conf)
    try:
        wait_for(lambda: bool(list(s.info.routers_zid())), 5, "a link to the router")
        yield s
    finally:
        s.close()


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_router_goes_away_and_returns(tmp_path, still_model, mode):
    """The service (--connect to a router, no listen endpoint of its own) and every
    client meet only through a router. The router goes away: the service notices and
    keeps running; it comes back on the same port: the service links again by itself,
    answers queries and publishes poses again."""
    rep = endpoint()
    router = _router(rep)
    svc = Service(service_config(tmp_path, still_model,
                                 tracking=TrackingConfig(stale_after_s=0.5)),
                  connect=[rep], mode=mode)
    svc.start()
    try:
        wait_for(lambda: bool(list(svc.session.info.routers_zid())), 10, "service linked")
        with _via_router(rep) as s:
            poses = Collector()
            s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
            with FakeRig(s) as rig:
                wait_for(lambda: svc.registry.known("rig0"), 10, "rig heard via the router")
                ok, rep_ = get_one(s, init_key("rig0", "box"),
                                   init_request("box", rig.now(), catalogue="sugar_box"))
                assert ok and rep_.ok, rep_
                wait_poses(poses, 3, 10, "poses via the router")
        router.close()
        wait_for(lambda: not list(svc.session.info.routers_zid()), 10, "the router gone")
        assert pose_status_local(svc, "rig0", "box") == "tracking"  # it runs on meanwhile

        router = _router(rep)  # back, same port
        t_back = time.monotonic()
        wait_for(lambda: bool(list(svc.session.info.routers_zid())), 20,
                 "the service linked again")
        with _via_router(rep) as s:
            wait_for(lambda: bool(get(s, stats_key("svc"), timeout=0.5)), 20,
                     "the service answering again", step=0.2)
            wait_status(s, "rig0", "box", "stale", 10)  # no frame since the rig left
            poses = Collector()
            s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
            with FakeRig(s):
                # after the gap, stale until re-validated (revalidate_frames), then tracking
                wait_for(lambda: "tracking" in {p.status for p in poses.messages()}, 20,
                         "tracking again", step=0.05)
                assert pose_status(s, "rig0", "box").status == "tracking"
            assert {p.status for p in poses.messages()} <= {"tracking", "stale"}
        assert time.monotonic() - t_back < 30
    finally:
        svc.stop()
        router.close()
