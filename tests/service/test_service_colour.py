"""InitRequest.colour through the service: catalogue cache, init reply, stats, restart."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from tests.support.service import (
    FakeRig,
    client,
    get_one,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.protocol.keys import init_key
from vipose.service.node.catalogue import MeshCatalogue, MeshError
from vipose.service.node.state_store import ObjectRecord

STL = trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(file_type="stl")
ORANGE = (1.0, 0.5, 0.0)


def test_the_cache_key_includes_the_colour(tmp_path):
    cat = MeshCatalogue(tmp_path)
    plain = cat.load_bytes(STL, "stl", name="cube")
    orange = cat.load_bytes(STL, "stl", name="cube", colour=ORANGE)
    assert cat.loads == 2  # one mesh, two colours: two models
    assert plain.colour is None and orange.colour == ORANGE
    assert plain.model.colouring == "procedural" and orange.model.colouring == "uniform"
    assert plain.model.render_key != orange.model.render_key
    again = cat.load_bytes(STL, "stl", name="cube", colour=[1, 0.5, 0])  # any sequence
    assert cat.loads == 2 and cat.hits == 1 and again.model is orange.model
    green = cat.lookup("sugar_box", 1.0, (0.0, 1.0, 0.0))  # a built-in, recoloured
    assert green.colour == (0.0, 1.0, 0.0) and green.model.colouring == "uniform"
    assert cat.lookup("sugar_box").model.colouring == "texture"
    with pytest.raises(MeshError, match=r"in \[0, 1\]"):
        cat.load_bytes(STL, "stl", colour=(255, 0, 0))


def _record(colour: object) -> dict:
    return {"rig": "r", "object": "o", "model": None, "T_co": np.eye(4).tolist(),
            "stamp_ns": 1, "status": "tracking",
            "mesh": {"catalogue": "sugar_box", "scale": 1.0, "colour": colour}}


def test_state_records_carry_a_valid_colour():
    assert ObjectRecord.from_json(_record([1, 0.5, 0])).mesh["colour"] == [1, 0.5, 0]
    assert ObjectRecord.from_json(_record(None)).mesh["colour"] is None
    for bad in ([1, 2, 0], [0.5, 0.5], "red", [True, 0, 0]):
        with pytest.raises(ValueError, match="colour"):
            ObjectRecord.from_json(_record(bad))


@pytest.mark.zenoh
@pytest.mark.render
@pytest.mark.timeout(90)
def test_init_reply_reports_colouring_and_a_restart_keeps_the_colour(tmp_path, still_model):
    cfg = service_config(tmp_path, still_model)
    with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s):
        wait_for(lambda: svc.registry.known("rig0"), 5, "rig heard")
        ok, rep = get_one(s, init_key("rig0", "plain"),
                          init_request("plain", 0, mesh=STL, fmt="stl", x=-0.08))
        assert ok and rep.ok, rep
        # No colour at all: the remote user is told, with the fix, and it is counted.
        assert rep.details["colouring"] == "procedural"
        assert "InitRequest.colour" in rep.details["warning"]
        assert "--colour" in rep.details["warning"]
        assert svc.stats.counter("inits_uncoloured") == 1
        req = dataclasses.replace(init_request("orange", 0, mesh=STL, fmt="stl", x=0.08),
                                  colour=ORANGE)
        ok, rep = get_one(s, init_key("rig0", "orange"), req)
        assert ok and rep.ok, rep
        assert rep.details["colouring"] == "uniform" and "warning" not in rep.details
        ok, rep = get_one(s, init_key("rig0", "box"), init_request("box", 0, catalogue="sugar_box"))
        assert ok and rep.details["colouring"] == "texture" and "warning" not in rep.details
        assert svc.stats.counter("inits_uncoloured") == 1
    doc = json.loads((tmp_path / "state" / "objects.json").read_text())
    colours = {o["object"]: o["mesh"].get("colour") for o in doc["objects"]}
    assert colours == {"plain": None, "orange": list(ORANGE), "box": None}
    with running(cfg) as (svc, _):
        entry = svc.registry.get("rig0").objects["orange"]
        assert entry.mesh.colour == ORANGE and entry.mesh.model.colouring == "uniform"
        assert svc.registry.get("rig0").objects["plain"].mesh.model.colouring == "procedural"
