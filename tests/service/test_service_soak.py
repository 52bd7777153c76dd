"""vipose-soak, briefly: both scenarios for a few seconds; the figures are there and the
accounting adds up (the timing and memory targets are the real soak's business)."""

from __future__ import annotations

import json

from vipose.bench import soak


def test_soak_short_run_accounts_for_every_frame_and_imu_sample(tmp_path):
    out = tmp_path / "soak.json"
    code = soak.main(["--minutes", "0.1", "--warmup-s", "2", "--scenario", "both",
                      "--untrained", "--recording-s", "3", "--width", "320", "--height", "240",
                      "--cache", str(tmp_path / "cache"), "--progress-s", "5",
                      "--json", str(out)])
    assert code in (0, 1)  # 1: a timing / memory target missed on a loaded machine
    res = json.loads(out.read_text())
    assert set(res["scenarios"]) == {"a", "b"}
    assert res["pass"] == (code == 0)
    for name, n_rigs in (("a", 1), ("b", 3)):
        sc = res["scenarios"][name]
        assert len(sc["rigs"]) == n_rigs
        assert sum(len(o) for o in sc["rigs"].values()) == 5
        m = sc["memory"]
        for k in ("after_warmup_mb", "end_mb", "growth_mb"):
            assert isinstance(m[k], float), (name, k, m)
        q = sc["queues"]
        assert set(q["frame_slot"]) == set(sc["rigs"])
        for kind in ("frame_slot", "imu_buffer", "gyro_ring"):
            for v in q[kind].values():
                assert 0 <= v["max"] <= v["bound"], (name, kind, v)
        assert 0 <= q["queries_pending"]["max"] <= q["queries_pending"]["bound"]
        f = sc["frames"]
        assert f["sent"] > 0 and f["processed"] > 0
        assert f["in"] == f["processed"] + f["dropped"], f
        assert f["dropped"] == sum(f["dropped_by_reason"].values()), f
        assert f["sent"] - f["in"] == f["lost_between_processes"] >= 0
        for rig, r in f["per_rig"].items():
            assert r["sent"] > 0 and r["in"] == r["processed"] + r["dropped"], (rig, r)
        imu = sc["imu"]
        assert imu["samples_sent"] > 0
        for rig, r in imu["per_rig"].items():
            assert r["batches_sent"] == r["batches_in"], (rig, r)
            assert r["buffer_identity_ok"], (rig, r)
            assert r["lost_silently"] == 0, (rig, r)
            assert r["samples_sent"] == r["received"] + r["samples_dropped_rig_limit"], r
        qu = sc["queries"]
        assert qu["n"] > 0 and qu["outcomes"].get("ok", 0) > 0
        lat = qu["latency_ms"]
        assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
        names = {t["target"] for t in sc["targets"]}
        assert len(names) == 7 and all(isinstance(t["pass"], bool) for t in sc["targets"])
        assert sc["samples"] and all("rss_mb" in s for s in sc["samples"])


def test_soak_bad_arguments_exit_2(capsys):
    import pytest

    for argv in (["--minutes", "0"], ["--scenario", "c"], ["--warmup-s", "-1"]):
        with pytest.raises(SystemExit) as e:
            soak.main(argv)
        assert e.value.code == 2
