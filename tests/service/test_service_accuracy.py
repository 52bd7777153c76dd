"""The service's live poses equal the offline evaluator's on the same recording.

Both run the same tracking code path (vision.tracker); the service is fed over
real Zenoh (replay slowed down so that no frame is dropped as stale) and the
evaluator reads the file. They must agree within 1 AUC point on the frames both
track (up to an object's first loss, where the evaluator re-initialises from
ground truth and the service does not, or its first frame the service did not
process). Uses the shipped weights; skipped without
them (a fresh checkout before the first training).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.service import Collector, client, running, service_config
from vipose.datagen.sequences import load_sequence
from vipose.datagen.synth import SynthConfig, synthesize
from vipose.evaluation.evaluate import evaluate
from vipose.evaluation.metrics import add_error, auc
from vipose.replay.replayer import Replayer
from vipose.replay.sources import open_source
from vipose.service.vision.network import load_checkpoint
from vipose.service.vision.refiner import NetworkPredictor
from vipose.service.vision.renderer import Renderer
from vipose.service.vision.tracker import TrackerConfig

WEIGHTS = Path(__file__).resolve().parents[2] / "service" / "weights" / "lite.pt"

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(240),
              pytest.mark.skipif(not WEIGHTS.exists(), reason="no shipped weights yet")]


def test_live_poses_match_the_offline_evaluator(tmp_path):
    rec = tmp_path / "acc.mcap"
    synthesize(SynthConfig(seconds=1.6, objects=("cracker_box", "mustard_bottle"), seed=11,
                           occlusion="none", motion="calm"), rec)
    seq = load_sequence(rec)
    cfg = service_config(tmp_path, WEIGHTS)
    with running(cfg) as (svc, ep), client(ep) as s:
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        summary = Replayer(s, open_source(rec), speed=0.2, init_from_gt=True,
                           wait_subscribers=5).run()
        assert all(r.status == "ok" for r in summary.init)
        # settled: nothing new for a second (images travel with congestion control
        # DROP, so under load a frame may never arrive: the comparison below stops
        # at an object's first missing frame)
        last, t_last = -1, time.monotonic()
        while time.monotonic() - t_last < 1.0:
            n = svc.stats.counters().get("frames_processed", 0)
            if n != last:
                last, t_last = n, time.monotonic()
            time.sleep(0.1)
        c = svc.stats.counters()
    assert c.get("frames_in", 0) >= 0.8 * seq.n_frames, c
    live = {}
    for p in poses.messages():
        live.setdefault(p.object, {})[p.stamp_ns] = (p.matrix(), p.status)

    model, _ = load_checkpoint(WEIGHTS)
    with Renderer() as r:
        heads = {"fused": NetworkPredictor(model),
                 "visual": NetworkPredictor(model, use_imu=False)}
        res = evaluate([seq], ["vipose"], heads, r,
                       TrackerConfig(net_hw=(model.cfg.in_h, model.cfg.in_w)), keep_poses=True)
    live_add, off_add = [], []
    for oid, m in seq.models.items():
        sc = res["vipose"].objects[f"{seq.name}/{oid}"]
        for f in sorted(sc.poses):
            stamp = int(seq.frame_stamps[f])
            hit = live.get(oid, {}).get(stamp)
            if hit is None:  # frame lost on the way or dropped as stale: paths part here
                break
            T_live, status = hit
            off_add.append(add_error(m.points, seq.gt[oid][f], sc.poses[f]))
            live_add.append(add_error(m.points, seq.gt[oid][f], T_live))
            if status != "tracking":  # lost: from here on the two protocols differ
                break
    assert len(live_add) >= 10
    assert abs(auc(live_add) - auc(off_add)) <= 1.0, (auc(live_add), auc(off_add))
    # and pose for pose, the same numbers up to float noise
    assert np.max(np.abs(np.array(live_add) - np.array(off_add))) < 2e-3
