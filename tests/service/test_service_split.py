"""Two instances on one Zenoh network split the work; clients address keys only."""

from __future__ import annotations

import pytest

from tests.support.service import (
    Collector,
    FakeRig,
    client,
    get,
    get_one,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.protocol.keys import init_key, pose_key
from vipose.protocol.messages import ObjectList

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(60)]


def test_two_instances_split_by_rig(tmp_path, still_model):
    a_cfg = service_config(tmp_path / "a", still_model, instance="a", rigs=("rigA",))
    b_cfg = service_config(tmp_path / "b", still_model, instance="b", rigs=("rigB",))
    with running(a_cfg) as (a, ep_a), running(b_cfg) as (b, ep_b), client(ep_a, ep_b) as s, \
            FakeRig(s, "rigA") as ra, FakeRig(s, "rigB") as rb:
        tokens = {str(t.ok.key_expr) for t in s.liveliness().get("vipose/@service/*",
                                                                   timeout=2)}
        assert tokens == {"vipose/@service/a", "vipose/@service/b"}
        poses = Collector()
        s.declare_subscriber("vipose/*/objects/*/pose", poses)
        for rig, fake in (("rigA", ra), ("rigB", rb)):
            replies = get(s, init_key(rig, "sugar_box"), init_request("sugar_box", fake.now()))
            assert len(replies) == 1 and replies[0][0] and replies[0][1].ok, replies
        wait_for(lambda: {p.rig for p in poses.messages()} == {"rigA", "rigB"}, 10,
                 "poses from both rigs")
        assert set(a.registry.get("rigA").objects) == {"sugar_box"}
        assert a.registry.get("rigB") is None and b.registry.get("rigA") is None
        # each instance subscribed to its own rig only
        assert a.stats.counter("frames_in--rigB") == 0 < a.stats.counter("frames_in--rigA")
        assert b.stats.counter("frames_in--rigA") == 0 < b.stats.counter("frames_in--rigB")
        # one reply per key, from the owner
        for rig in ("rigA", "rigB"):
            replies = get(s, pose_key(rig, "sugar_box"))
            assert len(replies) == 1 and replies[0][0] and replies[0][1].rig == rig
        lists = get(s, "vipose/*/objects")
        assert sorted(m.rig for ok, m in lists if ok and isinstance(m, ObjectList)) == [
            "rigA", "rigB"]
        # a rig nobody owns: no instance answers
        assert get(s, pose_key("rigC", "sugar_box"), timeout=1) == []
        assert [ok for ok, _ in get(s, "vipose/@service/*/stats")] == [True, True]


def test_two_instances_split_by_object(tmp_path, still_model):
    a_cfg = service_config(tmp_path / "a", still_model, instance="a", objects=("cube_a",))
    b_cfg = service_config(tmp_path / "b", still_model, instance="b", objects=("cube_b",))
    with running(a_cfg) as (a, ep_a), running(b_cfg) as (b, ep_b), client(ep_a, ep_b) as s, \
            FakeRig(s) as rig:
        wait_for(lambda: a.registry.known("rig0") and b.registry.known("rig0"), 5, "rig heard")
        for obj, x in (("cube_a", -0.08), ("cube_b", 0.08)):
            replies = get(s, init_key("rig0", obj),
                          init_request(obj, rig.now(), catalogue="sugar_box", x=x))
            assert len(replies) == 1 and replies[0][1].ok
        assert set(a.registry.get("rig0").objects) == {"cube_a"}
        assert set(b.registry.get("rig0").objects) == {"cube_b"}
        ok, pose = get_one(s, pose_key("rig0", "cube_b"))
        assert ok and pose.object == "cube_b"
        # both instances answer the rig's object list, each with its own objects
        lists = [m for ok, m in get(s, "vipose/rig0/objects", all_replies=True) if ok]
        assert sorted(o.object for m in lists for o in m.objects) == ["cube_a", "cube_b"]
        # an object neither owns gets no answer at all
        assert get(s, init_key("rig0", "other"), init_request("other", rig.now()), 1) == []
