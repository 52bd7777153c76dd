"""State survives a restart: objects restored, status stale until the next frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from tests.support.service import (
    Collector,
    FakeRig,
    client,
    get_one,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.protocol.keys import init_key, objects_key, pose_key
from vipose.service.node.service import Service, ServiceError

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(60)]


def test_restart_restores_objects_as_stale(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model)
    cube = trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(file_type="glb")
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s) as rig:
        wait_for(lambda: svc.registry.known("rig0"), 5, "rig heard")
        for obj, req in (("cube", init_request("cube", rig.now(), mesh=cube, x=-0.08)),
                         ("sugar_box", init_request("sugar_box", rig.now(), x=0.08))):
            ok, rep = get_one(s, init_key("rig0", obj), req)
            assert ok and rep.ok, rep
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        wait_for(lambda: len(poses.messages("/cube/pose")) >= 2, 10, "poses")
        # A second service on the same state directory is refused (it would clobber it).
        with pytest.raises(ServiceError, match="in use"):
            Service(cfg.replace(instance="other")).start()
    last = {p.object: p for p in poses.messages()}
    state = tmp_path / "state"
    doc = json.loads((state / "objects.json").read_text())
    assert {o["object"] for o in doc["objects"]} == {"cube", "sugar_box"}
    assert len(list((state / "meshes").glob("*.glb"))) == 1  # the inline cube only
    assert not list(state.glob(".*tmp*"))  # no temporary left behind

    with running(cfg) as (svc, ep), client(ep) as s:
        ok, lst = get_one(s, objects_key("rig0"))
        assert ok and {(o.object, o.status) for o in lst.objects} == {("cube", "stale"),
                                                                      ("sugar_box", "stale")}
        ok, pose = get_one(s, pose_key("rig0", "cube"))
        assert ok and pose.status == "stale"
        # the last pose published before the stop, or a later one saved at stop
        assert pose.stamp_ns >= last["cube"].stamp_ns
        assert np.allclose(pose.position, last["cube"].position, atol=1e-6)
        poses = Collector()
        s.declare_subscriber("vipose/rig0/objects/*/pose", poses)
        with FakeRig(s):
            wait_for(lambda: len(poses.messages("/cube/pose")) >= 2, 10, "poses after restart")
        # tracking (stale while re-validated after a processing gap)
        statuses = {p.status for p in poses.messages()}
        assert statuses <= {"tracking", "stale"} and "tracking" in statuses
        ok, lst = get_one(s, objects_key("rig0"))
        assert {o.status for o in lst.objects} <= {"tracking", "stale"}


def test_corrupt_state_file_is_set_aside(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model)
    state = tmp_path / "state"
    state.mkdir()
    (state / "objects.json").write_text("{not json")
    with running(cfg) as (svc, _ep):
        assert svc.registry.n_objects() == 0
    assert list(state.glob("objects.json.corrupt-*"))
    assert json.loads((state / "objects.json").read_text())["objects"] == []
