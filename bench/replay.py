"""``vipose-bench-replay``: how accurately does a replay keep the recorded timing?

Builds a temporary recording like a real rig's (25 Hz 640x480 JPEG q90 frames of
random noise, the worst case for JPEG size; 200 Hz IMU in batches of 4; one
GroundTruth per frame; one CameraInfo), replays it at speed 1 from one Zenoh
peer to a second peer on 127.0.0.1 (both in this process, linked over TCP
loopback; the subscriber callback only timestamps and queues, a worker thread
decodes), and reports:

- publish-time error: actual put time - intended time (recorded spacing), ms;
- receive-time error at the subscriber: receive time - intended time, ms, and
  the one-way latency (receive - actual put), ms;
- messages lost per kind (sent - received).

All times are ``time.perf_counter`` of this process. The run is bounded:
``--seconds`` of data (at most 120) plus a few seconds of set-up.
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vipose.protocol import CameraImage, CameraInfo, GroundTruth, ImuBatch, codec
from vipose.protocol.cli_args import JSON_STDOUT, add_json_option, write_json
from vipose.protocol.keys import camera_image_key, camera_info_key, gt_key, imu_key
from vipose.replay.recorder import message_stamp_ns
from vipose.replay.recording import RecordingWriter
from vipose.replay.replay_summary import PublishRecord
from vipose.replay.replayer import Replayer

from .common import loopback_endpoint, peer_config, percentiles

__all__ = ["build_recording", "format_report", "main", "run_bench"]

_T0 = 1_000_000_000_000_000_000
_FRAME_NS = 40_000_000  # 25 Hz
_IMU_NS = 5_000_000  # 200 Hz
_MAX_SECONDS = 120.0


def build_recording(path: Path, seconds: float, *, rig: str = "bench", seed: int = 0) -> int:
    """Write the benchmark recording; returns its number of messages.

    At most 25 distinct noise frames are encoded (then reused), which keeps the
    set-up short without changing message sizes.
    """
    import cv2

    rng = np.random.default_rng(seed)
    n_frames = max(1, int(round(seconds * 25)))
    frames = []
    for _ in range(min(n_frames, 25)):
        noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        ok, jpg = cv2.imencode(".jpg", noise, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        frames.append(jpg.tobytes())
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    count = 0
    with RecordingWriter(path, metadata={"generator": "vipose-bench-replay"}) as w:
        w.write(camera_info_key(rig), CameraInfo(stamp_ns=_T0, frame_id="cam", width=640,
                                                 height=480, K=K, distortion_model="none",
                                                 D=np.zeros(0)))
        count += 1
        q = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
        for i in range(n_frames):
            t = _T0 + i * _FRAME_NS
            w.write(camera_image_key(rig), CameraImage(stamp_ns=t, frame_id="cam",
                                                       encoding="jpeg", width=640, height=480,
                                                       data=frames[i % len(frames)]))
            w.write(gt_key(rig, "box"), GroundTruth(
                rig=rig, object="box", stamp_ns=t, frame_id="cam",
                position=np.array([0.0, 0.0, 0.6]), orientation=np.array([0.0, 0, 0, 1]),
                visible_fraction=1.0))
            for b in range(2):  # 8 samples per 40 ms frame period
                st = t + (b * 4 + np.arange(1, 5, dtype=np.int64)) * _IMU_NS
                w.write(imu_key(rig), ImuBatch(frame_id="imu", stamp_ns=st,
                                               accel=rng.normal(0, 0.1, (4, 3)) + [0, 0, 9.81],
                                               gyro=rng.normal(0, 0.01, (4, 3)), orientation=q))
            count += 4
    return count


def _peer(listen: str | None = None, connect: str | None = None) -> Any:
    import zenoh

    return zenoh.open(peer_config(listen=listen, connect=connect))


class _Receiver:
    """Subscriber side: the callback stamps and queues; a thread decodes the stamp."""

    def __init__(self) -> None:
        self.queue: queue.Queue[tuple[str, bytes, float] | None] = queue.Queue()
        self.received: list[tuple[str, int, float]] = []  # key, stamp, receive time
        self.undecodable = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def __call__(self, sample: Any) -> None:
        t = time.perf_counter()
        self.queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), t))

    def _run(self) -> None:
        while (item := self.queue.get()) is not None:
            key, data, t = item
            try:
                stamp = message_stamp_ns(codec.decode(data))
            except ValueError:
                self.undecodable += 1
                continue
            self.received.append((key, -1 if stamp is None else stamp, t))

    def close(self) -> None:
        self.queue.put(None)
        self._thread.join(timeout=10)


def _stats_ms(values: Sequence[float]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64) * 1e3
    return {**percentiles(a, ndigits=3), "max": round(float(a.max()), 3), "n": int(a.size)}


def _analyse(trace: list[PublishRecord], received: list[tuple[str, int, float]]
             ) -> dict[str, Any]:
    by_id = {(r.key, r.time_ns): r for r in trace}
    kinds = sorted({r.kind for r in trace})
    out: dict[str, Any] = {"per_kind": {}}
    pub_all, recv_all, lat_all = [], [], []
    for kind in kinds:
        recs = [r for r in trace if r.kind == kind]
        got = [(by_id[(k, s)], t) for k, s, t in received
               if (k, s) in by_id and by_id[(k, s)].kind == kind]
        pub = [r.actual_s - r.intended_s for r in recs]
        recv = [t - r.intended_s for r, t in got]
        lat = [t - r.actual_s for r, t in got]
        pub_all += pub
        recv_all += recv
        lat_all += lat
        out["per_kind"][kind] = {
            "sent": len(recs), "received": len(got), "lost": len(recs) - len(got),
            "publish_error_ms": _stats_ms(pub), "receive_error_ms": _stats_ms(recv),
            "latency_ms": _stats_ms(lat),
        }
    out["publish_error_ms"] = _stats_ms(pub_all)
    out["receive_error_ms"] = _stats_ms(recv_all)
    out["latency_ms"] = _stats_ms(lat_all)
    out["lost"] = sum(v["lost"] for v in out["per_kind"].values())
    return out


def run_bench(seconds: float = 5.0, *, speed: float = 1.0) -> dict[str, Any]:
    """Build, replay and measure; returns the report (plain data)."""
    seconds = min(max(seconds, 0.2), _MAX_SECONDS)
    with tempfile.TemporaryDirectory(prefix="vipose-bench-replay-") as tmp:
        path = Path(tmp) / "bench.mcap"
        t = time.perf_counter()
        n = build_recording(path, seconds)
        build_s = time.perf_counter() - t
        ep = loopback_endpoint()
        pub_session = _peer(listen=ep)
        sub_session = _peer(connect=ep)
        receiver = _Receiver()
        try:
            sub = sub_session.declare_subscriber("vipose/**", receiver)
            replayer = Replayer(pub_session, path, speed=speed, keep_trace=True,
                                wait_subscribers=10)
            summary = replayer.run()
            time.sleep(0.5)  # the last samples in flight
            sub.undeclare()
        finally:
            receiver.close()
            sub_session.close()
            pub_session.close()
    report = {
        "seconds": seconds, "speed": speed, "messages_in_recording": n,
        "build_s": round(build_s, 3), "wall_s": round(summary.wall_s, 3),
        "real_time_factor": summary.real_time_factor,
        "subscribers_matched": summary.subscribers_matched,
        "mb_sent": round(sum(summary.bytes.values()) / 1e6, 2),
        "undecodable": receiver.undecodable, "cpus": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    report.update(_analyse(replayer.trace, receiver.received))
    return report


def _fmt(stats: dict[str, float] | None) -> str:
    if not stats:
        return "n/a"
    return (f"p50 {stats['p50']:7.3f}  p95 {stats['p95']:7.3f}  p99 {stats['p99']:7.3f}  "
            f"max {stats['max']:7.3f}")


def format_report(r: dict[str, Any]) -> str:
    """The report as a table."""
    lines = [
        f"vipose-bench-replay: {r['seconds']:.1f} s of 25 Hz 640x480 JPEG q90 noise + 200 Hz "
        f"IMU (batches of 4) + GT, speed {r['speed']}, two Zenoh peers on 127.0.0.1",
        f"  {r['messages_in_recording']} messages, {r['mb_sent']} MB sent in {r['wall_s']} s "
        f"(real-time factor {r['real_time_factor']:.4f}); {r['cpus']} CPUs, "
        f"load avg {r['load_avg_1min']}",
        f"  publish-time error ms  {_fmt(r['publish_error_ms'])}",
        f"  receive-time error ms  {_fmt(r['receive_error_ms'])}",
        f"  one-way latency ms     {_fmt(r['latency_ms'])}",
    ]
    for kind, v in r["per_kind"].items():
        lines.append(f"  {kind:<13} sent {v['sent']:5d} received {v['received']:5d} "
                     f"lost {v['lost']:3d} | receive error {_fmt(v['receive_error_ms'])}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vipose-bench-replay``."""
    p = argparse.ArgumentParser(
        prog="vipose-bench-replay",
        description="Measure replay timing accuracy through two Zenoh peers on 127.0.0.1.",
        epilog="example: vipose-bench-replay --seconds 10 --json bench.json",
    )
    p.add_argument("--seconds", type=float, default=5.0,
                   help=f"seconds of data to replay (default 5, at most {_MAX_SECONDS:g})")
    p.add_argument("--speed", type=float, default=1.0, help="speed factor (default 1)")
    add_json_option(p, "the report (with '-': only that)")
    args = p.parse_args(argv)
    if not args.seconds > 0 or not args.speed > 0:
        p.error("--seconds and --speed must be > 0")
    report = run_bench(args.seconds, speed=args.speed)
    if args.json != JSON_STDOUT:
        print(format_report(report))
    write_json(report, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
