"""Unit tests of the node's parts without a Zenoh network: config, Zenoh config,
catalogue, state store, frame slot, gyro ring, stats."""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time

import numpy as np
import pytest
import tomllib
import trimesh

from vipose.service.node.catalogue import CatalogueError, MeshCatalogue
from vipose.service.node.config import (
    ConfigError,
    ServiceConfig,
    load_config,
    parse_config,
)
from vipose.service.node.rig_state import Frame, FrameSlot, GyroRing
from vipose.service.node.state_store import ObjectRecord, StateError, StateStore
from vipose.service.node.stats import Stats
from vipose.service.node.zenoh_config import build_zenoh_config, flatten_settings


def _cube(size: float = 0.05) -> bytes:
    return trimesh.creation.box(extents=(size,) * 3).export(file_type="glb")


# --------------------------------------------------------------------------- config


def test_config_file_paths_are_relative_to_the_file(tmp_path):
    f = tmp_path / "conf" / "service.toml"
    f.parent.mkdir()
    f.write_text('state_dir = "st"\ncatalogue_dir = "/abs/meshes"\nrigs = ["d1", "d2"]\n'
                 '[models]\ndefault = "w/lite.pt"\n[models.named]\nbig = "w/paper.pt"\n'
                 '[zenoh]\nconfig_file = "z.json5"\nmode = "client"\n'
                 'connect.endpoints = ["tcp/10.0.0.1:7447"]\n')
    cfg = load_config(f)
    assert cfg.state_dir == str(f.parent / "st")
    assert cfg.catalogue_dir == "/abs/meshes"
    assert cfg.models.default == str(f.parent / "w/lite.pt")
    assert cfg.models.named == {"big": str(f.parent / "w/paper.pt")}
    assert cfg.zenoh.config_file == str(f.parent / "z.json5") and cfg.zenoh.mode == "client"
    assert cfg.rigs == ("d1", "d2") and cfg.owns_rig("d1") and not cfg.owns_rig("d3")


@pytest.mark.parametrize("text, words", [
    ("rigs = []", "rigs"),
    ('rigs = ["*", "a"]', '"*" already'),
    ('objects = ["../x"]', "objects"),
    ("typo = 1", "unknown key"),
    ("[limits]\nmax_mesh_faces = -1", "limits.max_mesh_faces"),
    ("[limits]\nmax_mesh_bytes = 100\nmax_payload_bytes = 10", "max_payload_bytes"),
    ("[tracking]\nimu_capacity_s = 0.1", "imu_capacity_s"),
    ("[tracking]\nface_budget = 2.5", "tracking.face_budget"),
    ("[tracking]\nprior_rotation_gain = 0.0", "tracking.prior_rotation_gain"),
    ("[tracking]\nprior_translation_gain = 1.5", "tracking.prior_translation_gain"),
    ("[tracking]\nprior_max_step_mm = -1.0", "tracking.prior_max_step_mm"),
    ("[tracking]\nprior_velocity = 1.5", "tracking.prior_velocity"),
    ("[tracking]\nfilter_depth_mm = 0", "tracking.filter_depth_mm"),
    ("[tracking]\nfilter_visibility_lo = 0.7\nfilter_visibility_hi = 0.5", "tracking.filter_"),
    ("[tracking]\nvisibility_gate_lo = 0.5\nvisibility_gate_hi = 0.2", "visibility_gate_lo"),
    ("[tracking]\nvisibility_gate_hi = 1.5", "visibility_gate_lo"),
    ("[tracking]\nloss_min_frames = 0", "tracking.loss_min_frames"),
    ("[tracking]\nloss_min_frames = 11", "tracking.loss_min_frames"),
    ("[threads]\ntorch = true", "threads.torch"),
    ('[zenoh]\nmode = "mesh"', "zenoh.mode"),
    ("[models]\nnamed = { 'a/b' = 'x.pt' }", "models.named"),
    ('log_level = "LOUD"', "log_level"),
    ("[limits]\nnope = 1", "valid keys"),
])
def test_config_errors_name_the_key(text, words):
    with pytest.raises(ConfigError, match=words.replace("*", r"\*").replace(".", r"\.")):
        parse_config(tomllib.loads(text))


def test_config_unreadable_or_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[limits\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(tmp_path / "bad.toml")


def test_zenoh_config_precedence(tmp_path):
    zc = parse_config(tomllib.loads(
        '[zenoh]\nmode = "client"\nconnect.endpoints = ["tcp/10.1.1.1:7447"]\n'
        "scouting.multicast.enabled = false\n")).zenoh
    assert dict(flatten_settings(zc.settings)) == {
        "mode": "client", "connect/endpoints": ["tcp/10.1.1.1:7447"],
        "scouting/multicast/enabled": False}
    conf = json.loads(str(build_zenoh_config(zc, prefix="vipose")))
    assert conf["mode"] == "client"
    assert conf["connect"]["endpoints"] == ["tcp/10.1.1.1:7447"]
    assert conf["connect"]["timeout_ms"] == -1  # a client keeps trying, not exits
    over = json.loads(str(build_zenoh_config(zc, prefix="vipose", mode="peer",
                                             connect=["tcp/127.0.0.1:9"])))
    assert over["mode"] == "peer" and over["connect"]["endpoints"] == ["tcp/127.0.0.1:9"]
    base = tmp_path / "z.json5"
    base.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    from_file = json.loads(str(build_zenoh_config(
        parse_config({"zenoh": {"config_file": str(base)}}).zenoh, prefix="vipose")))
    assert from_file["mode"] == "router"  # the file's mode holds when none is given
    with pytest.raises(ConfigError, match="zenoh"):
        build_zenoh_config(parse_config({"zenoh": {"no_such_key": 1}}).zenoh, prefix="vipose")


# --------------------------------------------------------------------------- catalogue


def test_catalogue_lookup_cache_and_path_safety(tmp_path):
    d = tmp_path / "meshes"
    d.mkdir()
    (d / "widget.glb").write_bytes(_cube())
    (d / "sugar_box.glb").write_bytes(_cube(0.1))  # the directory wins over built-ins
    outside = tmp_path / "secret.glb"
    outside.write_bytes(_cube())
    os.symlink(outside, d / "escape.glb")
    os.symlink(d / "widget.glb", d / "alias.glb")  # a link inside the directory is fine
    cat = MeshCatalogue(d, max_bytes=100_000, cache_size=2)
    assert cat.names()[:4] == ["alias", "escape", "sugar_box", "widget"]
    w = cat.lookup("widget")
    assert w.catalogue == "widget" and w.file_type == "glb"
    assert np.allclose(cat.lookup("sugar_box").model.extent, 0.1)
    assert cat.lookup("alias").sha256 == w.sha256
    assert cat.loads == 2 and cat.hits == 1  # alias = widget's bytes: one parse
    with pytest.raises(CatalogueError, match="outside the catalogue"):
        cat.lookup("escape")
    with pytest.raises(CatalogueError, match="not an id"):
        cat.lookup("../secret")
    with pytest.raises(CatalogueError, match="no mesh named 'nope'"):
        cat.lookup("nope")
    assert cat.lookup("tomato_soup_can").catalogue == "tomato_soup_can"  # a built-in
    assert cat.cached == 2  # bounded LRU
    with pytest.raises(CatalogueError, match="max_mesh_bytes"):
        cat.load_bytes(b"\0" * 100_001, "glb")


# --------------------------------------------------------------------------- state store


def test_state_store_atomic_lock_and_meshes(tmp_path):
    store = StateStore(tmp_path / "st")
    store.open()
    try:
        other = StateStore(tmp_path / "st")
        with pytest.raises(StateError, match="in use"):
            other.open()
        data = _cube()
        sha = hashlib.sha256(data).hexdigest()
        store.save_mesh(sha, "glb", data)
        assert store.read_mesh(sha, "glb") == data
        with pytest.raises(ValueError):
            store.save_mesh(sha, "glb", data + b"x")
        rec = ObjectRecord(rig="r", object="o", mesh={"sha256": sha, "file_type": "glb",
                                                       "scale": 1.0},
                           model=None, T_co=np.eye(4).tolist(), stamp_ns=5, status="tracking")
        bad = dict(rec.__dict__, rig="../x")
        store.save_objects([rec])
        doc = json.loads(store.objects_file.read_text())
        doc["objects"].append(bad)
        store.objects_file.write_text(json.dumps(doc))
        loaded = store.load_objects()  # the bad record is skipped, the good one kept
        assert [r.object for r in loaded] == ["o"]
        assert store.prune_meshes([]) == 1
        assert not list(store.directory.glob(".*tmp*"))
    finally:
        store.close()
    again = StateStore(tmp_path / "st")
    again.open()  # released by close
    again.close()


# --------------------------------------------------------------------------- hand-offs


def test_frame_slot_latest_wins():
    slot = FrameSlot()
    assert slot.take(0.01) is None
    assert slot.put(Frame("a", 1.0)) is False
    assert slot.put(Frame("b", 2.0)) is True  # replaced an unconsumed frame
    assert slot.take(0.01).msg == "b"
    got = []
    t = threading.Thread(target=lambda: got.append(slot.take(2.0)))
    t.start()
    time.sleep(0.05)
    slot.put(Frame("c", 3.0))
    t.join(1)
    assert got[0].msg == "c"
    ev = slot.poke()
    assert slot.poke() is ev  # pokes not yet taken share one event
    assert slot.take(1.0) is None and slot.take_poke() is ev and slot.take_poke() is None
    assert slot.poke() is not ev


def test_frame_slot_depth_two_keeps_a_burst_in_order_and_drops_the_oldest():
    slot = FrameSlot(2)
    assert slot.put(Frame("a", 1.0)) is False
    assert slot.put(Frame("b", 2.0)) is False  # a burst of two: both kept
    assert slot.put(Frame("c", 3.0)) is True  # full: "a" pushed out
    assert slot.pending()
    assert [slot.take(0.01).msg, slot.take(0.01).msg] == ["b", "c"]  # oldest first
    assert slot.take(0.01) is None and not slot.pending()
    with pytest.raises(ValueError):
        FrameSlot(0)


def test_gyro_ring_sorted_bounded():
    ring = GyroRing(capacity_s=1.0, max_samples=100)
    ring.add(np.array([30, 10, 20, 20]), np.arange(12.0).reshape(4, 3))
    st, g = ring.between(0, 100)
    assert st.tolist() == [10, 20, 30] and g[1].tolist() == [6.0, 7.0, 8.0]
    ring.add(np.arange(1, 301) * 5_000_000, np.zeros((300, 3)))
    assert len(ring) == 100
    ring.add(np.array([5]), np.array([[np.nan, 0, 0]]))  # non-finite rows ignored
    assert len(ring) == 100


def test_stats_percentiles_and_rig_counters():
    st = Stats("i")
    for v in range(1, 101):
        st.observe("step", v / 1000)
    st.track_rig("r1")  # per-rig copies are kept for live rigs (the registry's)
    st.track_rig("r2")
    st.inc("frames_in", rig="r1")
    st.inc("frames_in", 2, rig="r2")
    for k in range(5):
        st.frame_done("r1", t=time.monotonic() - 0.4 + 0.1 * k)
    snap = st.snapshot()
    assert snap.counters["frames_in"] == 3 and snap.counters["frames_in--r2"] == 2
    lat = snap.latencies["step"]
    assert lat["p50"] == pytest.approx(0.0505) and lat["p99"] == pytest.approx(0.099, abs=1e-3)
    assert snap.latencies["fps"]["r1"] == pytest.approx(10.0, rel=0.01)


def test_tracking_defaults_are_the_trackers():
    """The service's tracking defaults are the tracker's (what vipose-eval runs)."""
    from vipose.service.node.config import LOSS_WINDOW, TrackingConfig
    from vipose.service.vision.tracker import TrackerConfig, prior_settings

    svc, trk = TrackingConfig(), TrackerConfig()
    assert (svc.recover_s, svc.iterations, svc.loss_min_frames, LOSS_WINDOW) == \
        (trk.recover_s, trk.iterations, trk.loss_min_frames, trk.loss_window)
    assert TrackerConfig(translation_filter=svc.position_filter(),
                         **prior_settings(svc.prior_rotation_gain, svc.prior_translation_gain,
                                          svc.prior_max_step_deg, svc.prior_max_step_mm,
                                          svc.prior_velocity,
                                          (svc.visibility_gate_lo,
                                           svc.visibility_gate_hi))) == trk


def test_the_service_settings_make_the_translation_filter():
    """tracking.filter_* in the units a user writes become the tracker's filter;
    off, none."""
    from vipose.service.node.config import TrackingConfig

    f = TrackingConfig(translation_filter=True, filter_accel_sigma=0.5, filter_lateral_mm=4.0,
                       filter_depth_mm=10.0, filter_gate=16.0,
                       filter_visibility_lo=0.3, filter_visibility_hi=0.6,
                       filter_in_view_tau_s=0.25).position_filter()
    assert (f.accel_sigma, f.lateral_sigma, f.depth_sigma, f.gate) == (0.5, 0.004, 0.01, 16.0)
    assert (f.visibility_ramp, f.in_view_tau_s) == ((0.3, 0.6), 0.25)
    assert TrackingConfig(translation_filter=False).position_filter() is None


def test_default_config_is_valid():
    cfg = ServiceConfig()
    assert cfg.all_rigs and cfg.owns_object("anything") and cfg.state_path is not None
    assert cfg.replace(persist=False).state_path is None


def test_json_logs_and_rate_limit(capsys):
    import logging

    from vipose.service.node.logs import RateLimitedLog, setup_logging

    root = logging.getLogger()
    saved = (list(root.handlers), root.level)  # pytest's capture handlers live here
    setup_logging("INFO", "json")
    try:
        rl = RateLimitedLog(logging.getLogger("vipose.test"), interval_s=60)
        for _ in range(3):
            rl.warning("k", "frame dropped: %s", "why")
        lines = [json.loads(x) for x in capsys.readouterr().err.splitlines()]
        assert [(x["level"], x["msg"]) for x in lines] == [("WARNING", "frame dropped: why")]
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])


# --------------------------------------------------------------------------- decode


def test_a_jpeg_that_will_not_decode_reduced_is_decoded_in_full(monkeypatch):
    import cv2

    from vipose.protocol.messages import CameraImage
    from vipose.service.node import rig_worker

    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ok, jpeg = cv2.imencode(".jpg", img)
    msg = CameraImage(stamp_ns=1, frame_id="cam", encoding="jpeg", width=64, height=48,
                      data=jpeg.tobytes())
    small, scale = rig_worker.RigWorker._decode(msg, 2)
    assert scale == 2 and small.shape == (24, 32, 3)
    real = rig_worker.decode_image

    def no_reduced(data, encoding, w, h, reduced=1):
        if reduced > 1:
            raise ValueError("this decoder cannot scale")
        return real(data, encoding, w, h)

    monkeypatch.setattr(rig_worker, "decode_image", no_reduced)
    full, scale = rig_worker.RigWorker._decode(msg, 2)
    assert scale == 1 and full.shape == (48, 64, 3)
