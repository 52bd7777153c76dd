"""Budgets before work and plausibility (issue: hostile peers on an open network).

Pure parts with hand-computed cases (the bounded JPEG header scan, frame and
mesh budgets, the rig's sensor clock, IMU plausibility), the catalogue and the
state store's byte budgets without a network.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh

from vipose.objects.builtin import builtin_glb
from vipose.protocol.image_header import JPEG_HEADER_MARKERS, encoded_size
from vipose.service.node.budgets import (
    ENCODED_SLACK_BYTES,
    LeadGuard,
    MeshCounts,
    frame_problem,
    implausible_imu_rows,
    max_encoded_bytes,
    mesh_counts,
    mesh_problem,
    pixels_problem,
    pose_problem,
    sensor_clock_ns,
)
from vipose.service.node.catalogue import CatalogueError, MeshCatalogue
from vipose.service.node.config import LimitsConfig, ServiceConfig
from vipose.service.node.logs import RateLimitedLog
from vipose.service.node.registry import Registry
from vipose.service.node.state_store import QuotaError, StateStore
from vipose.service.node.stats import Stats, capped_counters

SOI = b"\xff\xd8"
EMPTY_COM = b"\xff\xfe\x00\x02"  # a comment segment with no text: 4 bytes


def sof(w: int, h: int) -> bytes:
    """A baseline frame header (SOF0) of w x h, 3 components."""
    return b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, h, w, 3) + b"\x01\x11\x00" * 3


# --------------------------------------------------------------------------- JPEG header


def test_jpeg_header_found_within_the_marker_budget():
    data = SOI + EMPTY_COM * 2 + sof(640, 480)  # the frame header is the 3rd marker
    assert encoded_size(data, "jpeg", max_markers=3) == (640, 480)
    with pytest.raises(ValueError, match="first 2 markers"):
        encoded_size(data, "jpeg", max_markers=2)


def test_millions_of_empty_segments_are_given_up_on():
    """SOI + 4 MiB of empty comment segments: refused after JPEG_HEADER_MARKERS."""
    data = SOI + EMPTY_COM * (1 << 20) + sof(160, 120)
    with pytest.raises(ValueError, match=f"first {JPEG_HEADER_MARKERS} markers"):
        encoded_size(data, "jpeg")
    fill = SOI + b"\xff" * (1 << 20) + sof(160, 120)  # fill bytes count as markers too
    with pytest.raises(ValueError, match="markers"):
        encoded_size(fill, "jpeg")


def test_a_real_jpeg_header_is_read():
    import cv2

    ok, buf = cv2.imencode(".jpg", np.zeros((120, 160, 3), np.uint8))
    assert ok and encoded_size(buf.tobytes(), "jpeg") == (160, 120)


# --------------------------------------------------------------------------- frames


def test_frame_budgets():
    assert max_encoded_bytes(160, 120) == 3 * 160 * 120 + ENCODED_SLACK_BYTES
    assert pixels_problem(4096, 4096, 4096 * 4096, "x") is None
    assert pixels_problem(4097, 4095, 4096 * 4096, "x") is None  # 16,777,215 pixels
    assert "= 16777217 pixels" in pixels_problem(16777217, 1, 4096 * 4096, "x")
    jpeg = SOI + sof(160, 120) + b"\0" * 100
    assert frame_problem("jpeg", 160, 120, jpeg, 10**6) is None
    assert frame_problem("jpeg", 30000, 30000, jpeg, 4096 * 4096)[0] == "too_large"
    assert frame_problem("jpeg", 320, 240, jpeg, 10**6)[0] == "decode"  # header: 160x120
    padded = jpeg + b"\0" * max_encoded_bytes(160, 120)
    reason, text = frame_problem("jpeg", 160, 120, padded, 10**6)
    assert reason == "too_large" and "bytes of jpeg" in text
    bomb = SOI + EMPTY_COM * 100_000 + sof(160, 120)
    assert frame_problem("jpeg", 160, 120, bomb, 10**6)[0] == "decode"
    assert frame_problem("rgb8", 160, 120, b"", 10**6) is None  # raw: the decoder checks


# --------------------------------------------------------------------------- clock, IMU


def test_sensor_clock_is_the_latest_reference_carried_forward():
    # IMU newest 10 s, heard at t=100 s; last frame 9.9 s, processed at t=100.05 s
    refs = [(10_000_000_000, 100.0), (9_900_000_000, 100.05)]
    assert sensor_clock_ns(refs, now=100.5) == 10_500_000_000  # 10 + 0.5
    assert sensor_clock_ns([(None, None), (5, None)], now=1.0) is None
    assert sensor_clock_ns([(1_000, 2.0)], now=1.0) == 1_000  # never carried backwards


def test_pose_problem():
    T = np.eye(4)
    T[:3, 3] = (60.0, 0.0, 80.0)  # 100 m away
    assert pose_problem(T, 100.0) is None
    T[2, 3] = 81.0
    assert "100.8 m from the camera" in pose_problem(T, 100.0)  # sqrt(60² + 81²)
    T[0, 0] = np.nan
    assert pose_problem(T, 100.0) == "the pose is not finite"


def test_lead_guard_drops_one_frame_ahead_and_follows_a_real_step():
    g = LeadGuard(lead_s=0.5, confirm=3, confirm_s=1.0)
    s = 1_000_000_000  # 1 s, ns
    assert g.check(10 * s, None, now=0.0) == "ok"  # no reference yet
    assert g.check(10 * s + s // 2, 10 * s, now=0.0) == "ok"  # exactly 0.5 s ahead
    assert g.check(12 * s, 10 * s, now=0.0) == "ahead"  # 2 s ahead: dropped
    assert g.check(10 * s + 40_000_000, 10 * s, now=0.04) == "ok"  # the real next frame
    # a clock that stepped 2 s: frames 0.5 s apart in both clocks, no old-clock frame
    # between; taken once the chain spans confirm_s (1 s) with at least 3 frames
    assert g.check(12 * s, 10 * s, now=1.0) == "ahead"
    assert g.check(12 * s + s // 2, 10 * s, now=1.5) == "ahead"
    assert g.check(13 * s, 10 * s, now=2.0) == "jump"
    # a forger's consistent clock, interleaved with the live camera's frames: never
    for i in range(20):
        t = 3.0 + i * 0.04
        assert g.check(14 * s + int(i * 0.04 * s), 10 * s, now=t) == "ahead"
        assert g.check(10 * s, 10 * s, now=t) == "ok"  # (the real frame resets the chain)
    # forged frames that disagree with each other (2 s, then 9 s ahead) never confirm
    for i in range(60):
        assert g.check((12 if i % 2 else 19) * s, 10 * s, now=5.0 + i / 20) == "ahead"


def test_lead_guard_frames_far_behind_need_the_same_confirmation():
    g = LeadGuard(lead_s=0.5, confirm=3, confirm_s=1.0, behind_s=5.0)
    s = 1_000_000_000
    assert g.check(996 * s, 1000 * s, now=0.0) == "ok"  # 4 s back: the worker's out_of_order
    assert g.check(0, 1000 * s, now=0.0) == "behind"  # one forged frame stamped 0: dropped
    assert g.check(1000 * s + 40_000_000, 1000 * s, now=0.04) == "ok"
    # a restarted sensor clock: 0.5 s apart on both clocks, none on the old one
    assert [g.check(i * s // 2, 1000 * s, now=1.0 + i / 2) for i in range(1, 4)] == [
        "behind", "behind", "jump"]


def test_lead_guard_behind_is_measured_from_the_newest_data():
    """A replay held up for 6 s resumes 6 s behind the carried-forward clock, but
    just after its own newest sample: not a restarted clock."""
    g = LeadGuard(lead_s=0.5, behind_s=5.0)
    s = 1_000_000_000
    assert g.check(100 * s + 5_000_000, 106 * s, now=6.0, latest_ns=100 * s) == "ok"
    assert g.check(1 * s, 106 * s, now=6.0, latest_ns=100 * s) == "behind"


def test_implausible_imu_rows():
    accel = np.array([[0, 0, 9.81], [0, 0, 1e30], [0, 0, 9.81], [np.nan, 0, 0]])
    gyro = np.array([[0.1, 0, 0], [0, 0, 0], [0, -1e6, 0], [0, 0, 0]])
    assert implausible_imu_rows(accel, gyro, 160.0, 35.0).tolist() == [False, True, True,
                                                                        False]


# --------------------------------------------------------------------------- meshes


def test_mesh_counts_obj_ply_stl():
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvn 0 0 1\nf 1 2 3\nf\t1 3 4\n"
    assert mesh_counts(obj, "obj") == MeshCounts(vertices=4, faces=2)
    ply = (b"ply\nformat ascii 1.0\ncomment x\nelement vertex 8\nproperty float x\n"
           b"element face 4194304\nproperty list uchar int vertex_indices\nend_header\n")
    assert mesh_counts(ply, "ply") == MeshCounts(vertices=8, faces=4194304)
    with pytest.raises(ValueError, match="PLY"):
        mesh_counts(b"element face 3\n", "ply")
    stl = b"\0" * 80 + struct.pack("<I", 2) + b"\0" * 100  # binary: 84 + 50 * 2 bytes
    assert mesh_counts(stl, "stl") == MeshCounts(vertices=6, faces=2)
    ascii_stl = b"solid t\n" + b"facet normal 0 0 1\nouter loop\nendloop\nendfacet\n" * 3
    assert mesh_counts(ascii_stl, "stl").faces == 3


def test_mesh_counts_glb_with_texture():
    counts = mesh_counts(builtin_glb("sugar_box"), "glb")
    assert (counts.vertices, counts.faces) == (24, 12)
    assert counts.texture_pixels == 1080 * 880  # its PNG header


def test_mesh_counts_gltf_accessors():
    doc = {"accessors": [{"count": 300}, {"count": 900}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1},
                                      {"attributes": {"POSITION": 0}}]}]}
    assert mesh_counts(json.dumps(doc).encode(), "gltf") == MeshCounts(600, 300 + 100)


def test_mesh_problem_names_the_limit():
    lim = dict(max_faces=10, max_vertices=20, max_texture_pixels=30)
    assert mesh_problem(MeshCounts(20, 10, 30), **lim) is None
    assert "max_mesh_faces=10" in mesh_problem(MeshCounts(1, 11), **lim)
    assert "max_mesh_vertices=20" in mesh_problem(MeshCounts(21, 1), **lim)
    assert "max_texture_pixels=30" in mesh_problem(MeshCounts(1, 1, 31), **lim)


def test_big_obj_refused_before_parsing():
    """600,000 'f' lines in 5 MB: refused from the line count, nothing parsed."""
    cat = MeshCatalogue(None, max_faces=500_000)
    data = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 600_000
    with pytest.raises(CatalogueError, match="before parsing: it states 600000 faces"):
        cat.load_bytes(data, "obj")
    assert cat.loads == 0


def test_texture_and_size_limits():
    cat = MeshCatalogue(None, max_texture_pixels=1000)
    with pytest.raises(CatalogueError, match="texture has 950400 pixels"):
        cat.load_bytes(builtin_glb("sugar_box"), "glb")
    big = trimesh.creation.box(extents=(20.0, 1.0, 1.0)).export(file_type="glb")
    with pytest.raises(CatalogueError, match="20 m across"):
        MeshCatalogue(None, max_extent_m=10.0).load_bytes(big, "glb")
    far = b"v 0 0 0\nv 1e300 0 0\nv 0 1e300 0\nv 0 0 1e300\nf 1 2 3\nf 1 3 4\nf 1 2 4\nf 2 3 4\n"
    with pytest.raises(CatalogueError, match="1e[+]300 m across"), \
            np.errstate(over="ignore", invalid="ignore"):
        MeshCatalogue(None).load_bytes(far, "obj")
    assert cat.loads == 0


def test_mesh_cache_bounded_in_bytes():
    cat = MeshCatalogue(None, max_cache_bytes=1)  # room for the newest mesh only
    a = cat.load_bytes(trimesh.creation.box(extents=(0.1,) * 3).export(file_type="glb"), "glb")
    cat.load_bytes(trimesh.creation.icosphere().export(file_type="glb"), "glb")
    assert cat.cached == 1 and 0 < cat.cached_bytes
    assert len(a.model.mesh.faces) == 12  # a mesh in use is not affected by leaving the cache


def test_state_quota(tmp_path):
    import hashlib

    store = StateStore(tmp_path / "state")
    store.open()
    try:
        a, b = b"x" * 600, b"y" * 500
        store.save_mesh(hashlib.sha256(a).hexdigest(), "obj", a, quota=1000)
        with pytest.raises(QuotaError, match="600 bytes; 500 more"):
            store.save_mesh(hashlib.sha256(b).hexdigest(), "obj", b, quota=1000)
        store.save_mesh(hashlib.sha256(a).hexdigest(), "obj", a, quota=1000)  # already there
        assert store.mesh_bytes() == 600
    finally:
        store.close()


# --------------------------------------------------------------------------- bookkeeping


def test_per_rig_counters_only_for_live_rigs():
    stats = Stats("t")
    stats.inc("frames_in", rig="ghost")
    assert stats.counters() == {"frames_in": 1}
    stats.track_rig("r1")
    stats.inc("frames_in", rig="r1")
    stats.frame_done("r1")
    stats.frame_done("ghost")
    assert stats.counters() == {"frames_in": 2, "frames_in--r1": 1}
    stats.forget_rig("r1")
    assert stats.counters() == {"frames_in": 2} and "fps" not in stats.latencies()


def test_capped_counters_keep_totals_first():
    c = {"b--r1": 1, "a": 2, "b": 3, "a--r1": 4, "bad id!": 5}
    assert capped_counters(c, cap=10) == {"b--r1": 1, "a": 2, "b": 3, "a--r1": 4}
    assert capped_counters(c, cap=3) == {"a": 2, "b": 3, "stats_counters_omitted": 2}


def test_rate_limited_log_keys_are_bounded():
    import logging

    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    logger = logging.getLogger("test.ratelimit")
    logger.addHandler(Keep())
    logger.propagate = False
    rl = RateLimitedLog(logger, interval_s=60.0, max_keys=4)
    for i in range(1000):
        rl.warning(f"k{i}", "message %d", i)
    assert rl.keys() == 5  # four keys and the shared overflow key
    assert len(records) == 5 and records[-1] == "message 4"


def test_idle_rigs_without_objects_are_released():
    cfg = ServiceConfig(persist=False, limits=LimitsConfig(max_rigs=2, rig_release_s=30.0))
    stats = Stats("t")
    reg = Registry(cfg, stats)
    a, b = reg.get_or_create("a"), reg.get_or_create("b")
    a.first_heard -= 5.0  # heard for 5 s: a newcomer does not take their slots
    b.first_heard -= 5.0
    assert reg.full() and reg.get_or_create("c") is None
    assert stats.counter("rigs_refused") == 1
    stats.inc("frames_in", rig="a")
    b.objects["o"] = object()  # a registered object keeps its rig
    t = a.last_heard
    assert reg.release_idle(30.0, now=t + 29.0) == []
    assert reg.release_idle(30.0, now=t + 31.0) == ["a"]
    assert a.released and reg.get("a") is None and reg.get("b") is b
    assert "frames_in--a" not in stats.counters()
    assert reg.get_or_create("c") is not None  # the slot is free again
