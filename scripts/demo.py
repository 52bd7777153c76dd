"""The vipose demo: synthetic recording -> service -> replay -> pose client -> report.

Everything runs on this machine, on an embedded Zenoh peer (the service listens
on a free 127.0.0.1 port; replay and the pose client connect to it; multicast
scouting off): no router, no network.

1. ``vipose-synth``: a 10 s VIYCB-like recording of the five built-in objects
   (seed 3, medium occlusion, calm motion; regenerated only if missing);
2. ``vipose-service start`` (subprocess, shipped lite weights);
3. a :class:`vipose.clients.PoseClient` watches every object's pose stream;
4. ``vipose-replay --init-from-gt``: the recording played in real time, the
   objects initialised from the first frame's ground truth;
5. the report (``out/demo/``): the live service's ADD / ADD-S AUC per object
   against ground truth, its speed and latency (service stats), the offline
   baselines on the same frames (``vipose-eval``), accuracy curves and a contact
   sheet of frames with the live poses drawn over them.

Every process it starts is stopped at the end, on Ctrl-C and on failure.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / ".venv" / "bin"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def say(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(ROOT / "out" / "demo"))
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--occlusion", default="medium")
    p.add_argument("--motion", default="calm")
    p.add_argument("--model", default=None, help="checkpoint (default: the shipped weights)")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"))
    rec = out / f"demo_{args.seed}_{args.occlusion}_{args.motion}_{args.seconds:g}s.mcap"
    procs: list[subprocess.Popen] = []
    try:
        if not rec.exists():
            say(f"1/5 synthesizing {rec.name} ({args.seconds:g} s, 5 objects)")
            subprocess.run([str(BIN / "vipose-synth"), "--out", str(rec), "--seconds",
                            str(args.seconds), "--seed", str(args.seed), "--occlusion",
                            args.occlusion, "--motion", args.motion], check=True, env=env)
        else:
            say(f"1/5 using {rec.name}")
        port = free_port()
        ep = f"tcp/127.0.0.1:{port}"
        svc_cmd = [str(BIN / "vipose-service"), "start", "--listen", ep, "--state-dir",
                   str(out / "state"), "--instance", "demo"]
        if args.model:
            svc_cmd += ["--model", args.model]
        say(f"2/5 starting the service on {ep}")
        svc_log = open(out / "service.log", "w")  # noqa: SIM115
        svc = subprocess.Popen(svc_cmd, stdout=svc_log, stderr=subprocess.STDOUT, env=env)
        procs.append(svc)

        from vipose.clients.pose_client import NoServiceError, PoseClient, ServiceError

        client = PoseClient({"connect": [ep]}, timeout=2.0)
        t0 = time.monotonic()
        while True:  # the service is up when it answers a query
            try:
                client.list_objects("rig0", timeout=1.0)
                break
            except ServiceError:  # it answered (rig0 is not known yet): it is up
                break
            except NoServiceError:
                if svc.poll() is not None or time.monotonic() - t0 > 60:
                    raise RuntimeError(f"the service did not start: see {out / 'service.log'}"
                                       ) from None
        say(f"   service up after {time.monotonic() - t0:.1f} s")
        live: dict[str, dict[int, list]] = {}

        def on_pose(pose) -> None:
            live.setdefault(pose.object, {})[pose.stamp_ns] = [pose.matrix().tolist(),
                                                               pose.status, pose.confidence]

        say("3/5 watching rig0's pose streams")
        watch = client.watch("rig0", None, callback=on_pose)
        say("4/5 replaying in real time with init from ground truth")
        rep = subprocess.run([str(BIN / "vipose-replay"), str(rec), "--connect", ep,
                              "--init-from-gt", "--json", str(out / "replay.json")], env=env)
        if rep.returncode != 0:
            raise RuntimeError(f"vipose-replay failed with exit code {rep.returncode}")
        time.sleep(1.0)
        stats = _stats(client)
        watch.close()
        client.close()
        say("5/5 report")
        svc.send_signal(signal.SIGINT)
        svc.wait(timeout=10)
        report = _report(rec, live, stats, out, env, args.model)
        print(report)
        (out / "report.md").write_text(report + "\n")
        say(f"done: {out / 'report.md'}, {out / 'accuracy_adds.png'}, "
            f"{out / 'contact_sheet.png'}")
        return 0
    except KeyboardInterrupt:
        say("interrupted")
        return 130
    finally:
        for pr in procs:
            if pr.poll() is None:
                pr.send_signal(signal.SIGINT)
                try:
                    pr.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pr.kill()


def _stats(client) -> dict:
    """The service's stats, through a raw query (any instance)."""
    import zenoh

    from vipose.protocol import codec

    out = {}
    for reply in client.session.get("vipose/@service/*/stats", timeout=2.0):
        if reply.ok:
            msg = codec.decode(bytes(reply.ok.payload.to_bytes()))
            out = {"counters": dict(msg.counters), "latencies": dict(msg.latencies)}
    _ = zenoh
    return out


def _report(rec: Path, live: dict, stats: dict, out: Path, env: dict,
            model_path: str | None) -> str:
    import cv2
    import numpy as np

    from vipose.datagen.sequences import load_sequence
    from vipose.evaluation.drawing import PALETTE, contact_sheet, draw_model, plot_curves
    from vipose.evaluation.metrics import accuracy_curve, add_error, adds_error, auc

    seq = load_sequence(rec)
    idx = {int(s): i for i, s in enumerate(seq.frame_stamps)}
    rows, all_add, all_adds = [], [], []
    for oid, model in seq.models.items():
        add, adds, n_track = [], [], 0
        for stamp, (T, status, _conf) in sorted(live.get(oid, {}).items()):
            f = idx.get(int(stamp))
            if f is None or f == 0 or not np.all(np.isfinite(seq.gt[oid][f])):
                continue
            T = np.array(T)
            add.append(add_error(model.points, seq.gt[oid][f], T))
            adds.append(adds_error(model.points, seq.gt[oid][f], T))
            n_track += status == "tracking"
        rows.append((oid, auc(add), auc(adds), len(add), n_track))
        all_add += add
        all_adds += adds
    lines = ["# vipose demo report", "",
             f"Recording `{rec.name}`: {seq.n_frames} frames, {len(seq.models)} objects. "
             "Live poses from `vipose-service` over Zenoh (embedded peer, loopback), scored "
             "against ground truth (ADD / ADD-S AUC up to 10 cm, YCB-Video style).", "",
             "| object | ADD AUC | ADD-S AUC | poses | tracking |", "|---|---|---|---|---|"]
    for oid, a, s, n, k in rows:
        lines.append(f"| {oid} | {a:.1f} | {s:.1f} | {n} | {k} |")
    lines.append(f"| **pooled** | **{auc(all_add):.1f}** | **{auc(all_adds):.1f}** | "
                 f"{len(all_add)} | |")
    c = stats.get("counters", {})
    lat = stats.get("latencies", {})
    lines += ["", "Service counters: " + ", ".join(f"{k}={v}" for k, v in sorted(c.items())
                                                   if not k.startswith("imu_")), ""]
    if lat:
        lines.append("| stage | p50 ms | p95 ms | p99 ms |")
        lines.append("|---|---|---|---|")
        for stage, q in sorted(lat.items()):
            if stage == "fps":
                continue
            lines.append(f"| {stage} | {1e3 * q.get('p50', 0):.2f} | {1e3 * q.get('p95', 0):.2f}"
                         f" | {1e3 * q.get('p99', 0):.2f} |")
    # offline baselines on the same frames
    ev = out / "eval.json"
    cmd = [str(BIN / "vipose-eval"), str(rec), "--json", str(ev), "--quiet", "--plots",
           str(out / "offline")] + (["--model", model_path] if model_path else [])
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    protocols = json.loads(ev.read_text())["protocols"]
    for protocol, res in protocols.items():
        how = {"tracking": "never reset: what a user without ground truth gets",
               "paper": "re-initialised from ground truth on loss"}[protocol]
        lines += ["", f"Offline, same frames (`vipose-eval`, {protocol} protocol: {how}):", "",
                  "| method | ADD AUC | ADD-S AUC | losses | re-inits | fps |",
                  "|---|---|---|---|---|---|"]
        for m, r in res.items():
            fps = "-" if r["fps"] is None else f"{r['fps']:.0f}"
            lines.append(f"| {m} | {r['pooled']['add_auc']:.1f} | {r['pooled']['adds_auc']:.1f} | "
                         f"{r['losses']['declared']} | {r['pooled']['reinits']} | {fps} |")
    # pictures
    curves = {"live service": accuracy_curve(np.array(all_adds))}
    cv2.imwrite(str(out / "accuracy_adds.png"), plot_curves(curves, "ADD-S accuracy (live)"))
    tiles = []
    tracked = sorted({idx[int(s)] for poses in live.values() for s in poses if int(s) in idx})
    pick = [tracked[i] for i in np.linspace(0, len(tracked) - 1, 9).astype(int)] if tracked else []
    for f in pick:
        img = cv2.cvtColor(seq.image(int(f)), cv2.COLOR_RGB2BGR)
        for i, (oid, model) in enumerate(seq.models.items()):
            hit = live.get(oid, {}).get(int(seq.frame_stamps[f]))
            if hit is not None:
                draw_model(img, seq.intr.K, np.array(hit[0]), model, PALETTE[i % len(PALETTE)],
                           f"{oid} {hit[1]}")
        cv2.putText(img, f"frame {f}", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                    (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(img)
    cv2.imwrite(str(out / "contact_sheet.png"), contact_sheet(tiles))
    lines += ["", "Pictures: `accuracy_adds.png`, `contact_sheet.png` (live poses drawn), "
              "`offline/accuracy_*.png`."]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
