"""init / reset / pose / objects queries against a live fake rig, errors included."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tests.support.service import (
    Collector,
    FakeRig,
    client,
    get,
    get_one,
    init_request,
    nan_pose,
    running,
    service_config,
    wait_for,
)
from vipose.protocol.keys import (
    init_key,
    objects_key,
    pose_key,
    pose_selector,
    remove_key,
    reset_key,
)
from vipose.protocol.messages import (
    ErrorReply,
    ObjectEvent,
    ObjectList,
    ObjectPose,
    RemoveRequest,
    Reply,
    ResetRequest,
)
from vipose.service.node.config import LimitsConfig

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(60)]


def _init(s, obj, req):
    ok, reply = get_one(s, init_key("rig0", obj), req)
    return ok, reply


def _tracking_frames(poses: Collector, obj: str) -> int:
    return sum(1 for p in poses.messages(f"/{obj}/pose") if p.status == "tracking")


def test_init_reset_pose_objects_and_errors(tmp_path, still_model):
    box = trimesh.creation.box(extents=(0.06, 0.06, 0.06)).export(file_type="glb")
    cfg = service_config(tmp_path, still_model,
                         limits=LimitsConfig(max_mesh_bytes=200_000, max_payload_bytes=400_000))
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s, yaw_rate=0.5) as rig:
        poses = Collector()
        events = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        s.declare_subscriber("vipose/rig0/objects/*/event", events)
        wait_for(lambda: svc.registry.known("rig0"), 5, "the rig heard")

        # init with mesh bytes, and with a catalogue name (a built-in object)
        ok, rep = _init(s, "cube", init_request("cube", rig.now(), mesh=box, x=-0.1))
        assert ok and isinstance(rep, Reply) and rep.ok, rep
        assert rep.details["mesh_faces"] > 0 and not rep.details["replaced"]
        ok, rep = _init(s, "sugar_box", init_request("sugar_box", rig.now(), x=0.1))
        assert ok and rep.ok and rep.details["catalogue"] == "sugar_box"
        wait_for(lambda: _tracking_frames(poses, "cube") >= 3
                 and _tracking_frames(poses, "sugar_box") >= 3, 10, "poses of both objects")
        assert {e.event for e in events.messages()} == {"initialised"}

        # latest pose; a prediction 0.1 s ahead rotates by yaw_rate * 0.1 about the camera's y
        ok, pose = get_one(s, pose_key("rig0", "cube"))
        assert ok and isinstance(pose, ObjectPose) and pose.status == "tracking"
        at = pose.stamp_ns + 100_000_000
        ok, pred = get_one(s, pose_selector("rig0", "cube", at))
        assert ok and pred.stamp_ns == at
        R0, R1 = pose.matrix()[:3, :3], pred.matrix()[:3, :3]
        angle = np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(np.degrees(0.05), abs=0.3)
        # `get vipose/**` (what a generic client does) gets poses and object lists only
        kinds = sorted(type(m).__name__ for ok_, m in get(s, "vipose/**") if ok_)
        assert kinds == ["ObjectList", "ObjectPose", "ObjectPose"], kinds
        assert all(ok_ for ok_, _ in get(s, "vipose/**"))
        # a wildcard pose query answers every matching object
        assert {m.object for ok_, m in get(s, "vipose/rig0/objects/*/pose") if ok_} == {
            "cube", "sugar_box"}

        ok, lst = get_one(s, objects_key("rig0"))
        assert ok and isinstance(lst, ObjectList)
        assert {(o.object, o.status) for o in lst.objects} == {("cube", "tracking"),
                                                               ("sugar_box", "tracking")}

        # reset
        pos, q = np.array([0.0, 0.05, 0.6]), np.array([0.0, 0.0, 0.0, 1.0])
        ok, rep = get_one(s, reset_key("rig0", "cube"),
                          ResetRequest(object="cube", stamp_ns=rig.now(), position=pos,
                                       orientation=q))
        assert ok and rep.ok
        wait_for(lambda: any(np.allclose(p.position, pos) for p in poses.messages("/cube/pose")),
                 5, "a pose from the reset")
        assert "reset" in {e.event for e in events.messages()}

        # ---- errors: each a clear answer, nothing else disturbed
        n_before = _tracking_frames(poses, "sugar_box")
        cases = []
        ok, err = get_one(s, pose_key("rig0", "nothing"))  # unknown object
        cases.append(("unknown object", ok, err))
        assert not ok and err.code == "not_found" and "init" in err.message
        ok, err = get_one(s, reset_key("rig0", "nothing"),
                          ResetRequest(object="nothing", stamp_ns=1, position=pos, orientation=q))
        assert not ok and err.code == "not_found"
        ok, err = get_one(s, init_key("rig0", "junk"), b"\xc1not msgpack")  # undecodable
        assert not ok and isinstance(err, ErrorReply) and err.code == "bad_request"
        assert "InitRequest" in err.message
        ok, err = get_one(s, init_key("rig0", "junk"))  # no payload at all
        assert not ok and err.code == "bad_request" and "payload" in err.message
        ok, err = get_one(s, init_key("rig0", "other"), init_request("junk", 1))  # key mismatch
        assert not ok and err.code == "bad_request"
        ok, err = _init(s, "junk", nan_pose(init_request("junk", 1, catalogue="sugar_box")))
        assert not ok and err.code == "bad_request" and "finite" in err.message  # NaN pose
        ok, rep = _init(s, "junk", init_request("junk", 1, mesh=b"solid nonsense\n", fmt="stl"))
        assert ok and not rep.ok and "mesh" in rep.error  # bad mesh bytes
        ok, rep = _init(s, "junk", init_request("junk", 1, catalogue="no_such_mesh"))
        assert ok and not rep.ok and "no_such_mesh" in rep.error and "sugar_box" in rep.error
        big = b"\0" * 250_000
        ok, rep = _init(s, "junk", init_request("junk", 1, mesh=big))  # oversized mesh
        assert ok and not rep.ok and "max_mesh_bytes" in rep.error
        ok, err = _init(s, "junk", init_request("junk", 1, mesh=b"\0" * 500_000))  # payload
        assert not ok and err.code == "bad_request" and "max_payload_bytes" in err.message
        ok, rep = _init(s, "junk", init_request("junk", 1, catalogue="sugar_box", z=-0.5))
        assert ok and not rep.ok and "behind the camera" in rep.error
        # millimetres: a 6 cm cube sent in mm (60 "m" > limits.max_mesh_extent_m), one of
        # 6 mm in mm (6 "m" at 0.5 m: behind the camera), a position in mm (500 "m" deep)
        mm_box = trimesh.creation.box(extents=(60.0, 60.0, 60.0)).export(file_type="glb")
        small_mm = trimesh.creation.box(extents=(6.0, 6.0, 6.0)).export(file_type="glb")
        for req, says in ((init_request("junk", 1, mesh=mm_box), "--mesh-scale 0.001"),
                          (init_request("junk", 1, mesh=small_mm), "--mesh-scale 0.001"),
                          (init_request("junk", 1, mesh=box, z=500.0), "millimetres"),
                          (init_request("junk", 1, mesh=box, z=50.0), "in metres")):
            ok, rep = _init(s, "junk", req)
            assert ok and not rep.ok and says in rep.error, (says, rep.error)
        ok, rep = get_one(s, init_key("drnoe1", "junk"), init_request("junk", 1))
        assert ok and not rep.ok and "unknown rig" in rep.error
        ok, rep = _init(s, "junk", init_request("junk", 1, catalogue="sugar_box",
                                                model="nope"))
        assert ok and not rep.ok and "unknown model" in rep.error
        ok, err = get_one(s, pose_key("rig0", "cube") + "?at=soon")
        assert not ok and err.code == "bad_request"
        ok, err = get_one(s, pose_selector("rig0", "cube", rig.now() + 10**10))
        assert not ok and "max_predict_s" in err.message
        ok, err = get_one(s, objects_key("ghost"))
        assert not ok and err.code == "not_found"
        # the other objects kept tracking through all of it
        n = len(svc.registry.get("rig0").objects)
        assert n == 2
        wait_for(lambda: _tracking_frames(poses, "sugar_box") >= n_before + 3, 5,
                 "sugar_box still tracked")
        c = svc.stats.counters()
        assert c["inits_refused"] >= 6 and c["query_errors"] >= 6


def test_lost_event_and_reinit(tmp_path, random_model):
    """A random network trips the paper's loss criterion: status lost, one lost event;
    an init brings the object back to tracking."""
    cfg = service_config(tmp_path, random_model)
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s) as rig:
        events = Collector()
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/event", events)
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        wait_for(lambda: svc.registry.known("rig0"), 5, "the rig heard")
        ok, rep = get_one(s, init_key("rig0", "can"),
                          init_request("can", rig.now(), catalogue="tomato_soup_can"))
        assert ok and rep.ok
        wait_for(lambda: any(isinstance(e, ObjectEvent) and e.event == "lost"
                             for e in events.messages()), 10, "a lost event")
        lost = [e for e in events.messages() if e.event == "lost"]
        assert len(lost) == 1 and "exceeds" in lost[0].reason
        wait_for(lambda: any(p.status == "lost" for p in poses.messages()), 5, "a lost pose")
        ok, pose = get_one(s, pose_key("rig0", "can"))
        assert ok and pose.status == "lost" and pose.confidence == 0.0
        ok, rep = get_one(s, init_key("rig0", "can"),
                          init_request("can", rig.now(), catalogue="tomato_soup_can"))
        assert ok and rep.ok and rep.details["replaced"]
        # Back to tracking: the registry says so at once, and the random network may
        # lose it again on the very next frame (the init replies after the rig's
        # warm-up, which can take a frame), which is a second lost event, not a
        # stuck one.
        entry = svc.registry.get("rig0").objects["can"]
        wait_for(lambda: entry.state == "tracking"
                 or sum(e.event == "lost" for e in events.messages()) >= 2, 5,
                 "tracking again (or lost again, with its event)")
        wait_for(lambda: sum(e.event == "initialised" for e in events.messages()) == 2, 5,
                 "the second initialised event")


def test_remove_forgets_the_object_and_its_state_and_keeps_the_others(tmp_path, still_model):
    box = trimesh.creation.box(extents=(0.06, 0.06, 0.06)).export(file_type="glb")
    cfg = service_config(tmp_path, still_model)  # persisting into tmp_path/state
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s) as rig:
        poses, events = Collector(), Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        s.declare_subscriber("vipose/rig0/objects/*/event", events)
        wait_for(lambda: svc.registry.known("rig0"), 5, "the rig heard")
        assert _init(s, "cube", init_request("cube", rig.now(), mesh=box, x=-0.1))[1].ok
        assert _init(s, "sugar_box", init_request("sugar_box", rig.now(), x=0.1))[1].ok
        wait_for(lambda: _tracking_frames(poses, "cube") >= 2, 10, "poses of the cube")
        meshes = tmp_path / "state" / "meshes"
        wait_for(lambda: len(list(meshes.glob("*.glb"))) == 1, 5, "the inline mesh persisted")

        ok, err = get_one(s, remove_key("rig0", "cube"), RemoveRequest(object="other"))
        assert not ok and err.code == "bad_request"  # key and payload disagree
        ok, rep = get_one(s, remove_key("rig0", "cube"),
                          RemoveRequest(object="cube", reason="left the table"))
        assert ok and isinstance(rep, Reply) and rep.ok
        wait_for(lambda: any(e.event == "removed" for e in events.messages()), 5,
                 "the removed event")
        removed = [e for e in events.messages() if e.event == "removed"]
        assert [(e.object, e.reason) for e in removed] == [("cube", "left the table")]

        ok, lst = get_one(s, objects_key("rig0"))
        assert ok and [o.object for o in lst.objects] == ["sugar_box"]
        ok, err = get_one(s, pose_key("rig0", "cube"))
        assert not ok and err.code == "not_found"
        ok, err = get_one(s, remove_key("rig0", "cube"), RemoveRequest(object="cube"))
        assert not ok and err.code == "not_found"  # already gone
        assert not list(meshes.glob("*.glb"))  # its persisted mesh went with it
        # no more cube poses; the sugar box goes on
        n_cube, n_sugar = _tracking_frames(poses, "cube"), _tracking_frames(poses, "sugar_box")
        wait_for(lambda: _tracking_frames(poses, "sugar_box") >= n_sugar + 3, 10,
                 "more sugar box poses")
        assert _tracking_frames(poses, "cube") <= n_cube + 1  # at most one step in flight
    # restarted from the same state: only the sugar box comes back
    with running(cfg) as (svc, ep), client(ep) as s:
        ok, lst = get_one(s, objects_key("rig0"))
        assert ok and [o.object for o in lst.objects] == ["sugar_box"]


def test_vipose_pose_stats_prints_counters_and_latencies(tmp_path, still_model, capsys):
    import json

    from vipose.clients.pose_cli import main as pose_main

    cfg = service_config(tmp_path, still_model)
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s) as rig:
        wait_for(lambda: svc.registry.known("rig0"), 5, "the rig heard")
        ok, rep = _init(s, "sugar_box", init_request("sugar_box", rig.now(), catalogue="sugar_box"))
        assert ok and rep.ok, rep
        wait_for(lambda: svc.stats.counters().get("frames_processed", 0) >= 3, 10, "frames")
        out = tmp_path / "stats.json"
        # --timeout 20: the answer, not its speed (a loaded host's service is slow)
        assert pose_main(["stats", "--json", str(out), "--timeout", "20", "--connect", ep]) == 0
        [st] = json.loads(out.read_text())
        assert st["instance"] == svc.instance and st["counters"]["frames_processed"] >= 3
        assert st["latencies"] and all(v >= 0 for d in st["latencies"].values()
                                       for v in d.values())
        text = capsys.readouterr().out
        assert f"service {svc.instance}" in text and "frames_processed" in text
        assert "latencies (ms):" in text
        assert pose_main(["stats", svc.instance, "--timeout", "20", "--connect", ep]) == 0
        # an instance nobody runs: exit 3, "no service answered"
        assert pose_main(["stats", "nobody", "--timeout", "0.5", "--connect", ep]) == 3
