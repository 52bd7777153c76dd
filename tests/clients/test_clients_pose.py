"""PoseClient and vipose-pose against a fake service, over real Zenoh peers on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.support.clients import REPO, T0, FakeService, free_port, peers, run_cli, wait_for
from vipose.clients.pose_cli import pose_line, rpy_degrees
from vipose.clients.pose_client import NoServiceError, PoseClient, ServiceError
from vipose.protocol import ObjectPose, ProtocolError
from vipose.protocol.poses import matrix_from_pose

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(60)]

Q90Z = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]  # 90 degrees about z


def test_get_list_init_reset(fake_service, tmp_path):
    svc, b, _ = fake_service
    client = PoseClient(b, timeout=3.0)
    mesh = tmp_path / "mug.glb"
    mesh.write_bytes(b"glTF fake mesh bytes")
    reply = client.init("drone1", "mug", mesh, position=[0.1, -0.2, 0.5], orientation=Q90Z,
                        stamp_ns=T0, model="lite")
    assert reply.ok and reply.details["mesh_bytes"] == len(b"glTF fake mesh bytes")
    kind, key, req = svc.requests[-1]
    assert (kind, key) == ("init", "vipose/drone1/objects/mug/init")
    assert req.mesh_format == "glb" and req.stamp_ns == T0 and req.model == "lite"
    assert req.colour is None
    # a 4x4 pose and a catalogue mesh; stamp None sends 0
    T = matrix_from_pose([0, 0, 0.8], [0, 0, 0, 1])
    assert client.init("drone1", "box", catalogue="cracker_box", pose=T).ok
    assert svc.requests[-1][2].catalogue == "cracker_box" and svc.requests[-1][2].stamp_ns == 0

    pose = client.get_pose("drone1", "mug")
    assert isinstance(pose, ObjectPose) and pose.status == "tracking"
    assert pose.stamp_ns == T0
    np.testing.assert_allclose(pose.position, [0.1, -0.2, 0.5])
    np.testing.assert_allclose(pose.orientation, Q90Z)
    np.testing.assert_allclose(pose.matrix()[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]],
                               atol=1e-12)
    at = client.get_pose("drone1", "mug", at_ns=T0 + 123)
    assert at.stamp_ns == T0 + 123 and svc.requests[-1][1].endswith("?at=1403636579763555707")

    lst = client.list_objects("drone1")
    assert lst.rig == "drone1" and [(o.object, o.status) for o in lst.objects] == [
        ("box", "tracking"), ("mug", "tracking")]
    assert client.list_objects("other").objects == ()

    assert client.reset("drone1", "mug", position=[0, 0, 0.4], orientation=[0, 0, 0, 2]).ok
    assert client.get_pose("drone1", "mug").position[2] == pytest.approx(0.4)
    np.testing.assert_allclose(svc.requests[-2][2].orientation, [0, 0, 0, 1])  # normalised

    assert client.remove("drone1", "box", reason="done").ok
    kind, key, req = svc.requests[-1]
    assert (kind, key, req.object, req.reason) == (
        "remove", "vipose/drone1/objects/box/remove", "box", "done")
    assert [o.object for o in client.list_objects("drone1").objects] == ["mug"]
    with pytest.raises(ServiceError) as err:
        client.remove("drone1", "box")
    assert err.value.code == "not_found"
    client.close()


def test_init_with_a_colour(fake_service):
    svc, b, _ = fake_service
    with PoseClient(b, timeout=3.0) as client:
        T = matrix_from_pose([0, 0, 0.5], [0, 0, 0, 1])
        assert client.init("drone1", "cup", catalogue="cracker_box", pose=T,
                           colour=(0.2, 0.4, 0.6)).ok
        np.testing.assert_array_equal(svc.requests[-1][2].colour, [0.2, 0.4, 0.6])
        n = len(svc.requests)
        with pytest.raises(ProtocolError, match="InitRequest.colour"):  # 0-255 is refused
            client.init("drone1", "cup", catalogue="cracker_box", pose=T, colour=(255, 0, 0))
        assert len(svc.requests) == n


def test_service_errors(fake_service):
    svc, b, _ = fake_service
    client = PoseClient(b, timeout=3.0)
    with pytest.raises(ServiceError) as err:  # Reply(ok=False)
        client.init("drone1", "mug", catalogue="nope", pose=np.eye(4))
    assert err.value.code == "refused" and "unknown catalogue id 'nope'" in str(err.value)
    assert err.value.reply is not None and not err.value.reply.ok
    with pytest.raises(ServiceError) as err:  # ErrorReply via reply_err
        client.get_pose("drone1", "ghost")
    assert err.value.code == "not_found" and "no object ghost" in err.value.message
    with pytest.raises(ServiceError, match="not tracked"):
        client.reset("drone1", "ghost", pose=np.eye(4))
    with pytest.raises(ValueError, match="exactly one"):
        client.init("drone1", "mug", pose=np.eye(4))
    with pytest.raises(ValueError, match="4x4"):
        client.reset("drone1", "mug", pose=np.eye(3))


def test_no_service_error_after_timeout():
    with peers() as (_a, b, _ep):
        client = PoseClient(b, timeout=0.3)
        t = time.perf_counter()
        with pytest.raises(NoServiceError) as err:
            client.get_pose("drone1", "mug")
        assert 0.28 < time.perf_counter() - t < 1.5
        assert "vipose-service start" in str(err.value) and "--connect" in str(err.value)
        assert isinstance(err.value, TimeoutError) and err.value.key.endswith("mug/pose")


def test_query_waits_for_a_late_service():
    """A query sent before the service's queryable exists waits for it (sent once)."""
    with peers() as (a, b, _ep):
        client = PoseClient(b, timeout=5.0)
        svc: list[FakeService] = []

        def start_late() -> None:
            time.sleep(0.3)
            svc.append(FakeService(a))

        threading.Thread(target=start_late).start()
        lst = client.list_objects("drone1")
        assert lst.objects == ()
        svc[0].close()


def test_watch_iterator_latest_wins_and_callback(fake_service):
    svc, b, _ = fake_service
    client = PoseClient(b)
    got: list[ObjectPose] = []
    w_cb = client.watch("drone1", "mug", callback=got.append)
    w_it = client.watch("drone1", "mug", queue_size=3)
    w_all = client.watch("drone1")  # every object of the rig
    watches = (w_cb, w_it, w_all)

    def probed() -> bool:  # subscriptions propagate asynchronously: probe until all see one
        svc.publish(svc.set_pose("drone1", "mug", 1, [0, 0, 0.5], [0, 0, 0, 1]))
        time.sleep(0.02)
        return all(w.received for w in watches)

    wait_for(probed, what="subscriptions")
    time.sleep(0.05)
    while w_it.get(0) is not None or w_all.get(0) is not None:
        pass
    got.clear()
    base = {id(w): (w.received, w.dropped) for w in watches}
    for i in range(10):
        svc.publish(svc.set_pose("drone1", "mug", T0 + i, [0, 0, 0.5], [0, 0, 0, 1]))
    svc.publish(svc.set_pose("drone1", "box", T0, [0, 0, 0.5], [0, 0, 0, 1]))
    svc.publish(svc.set_pose("drone2", "mug", T0, [0, 0, 0.5], [0, 0, 0, 1]))  # other rig

    def received(w):
        return w.received - base[id(w)][0]

    wait_for(lambda: len(got) == 10 and received(w_it) == 10 and received(w_all) == 11,
             what="10 poses")
    # the slow consumer gets the 3 newest; the 7 older ones were dropped, and counted
    assert [w_it.get(0.1).stamp_ns for _ in range(3)] == [T0 + 7, T0 + 8, T0 + 9]
    assert w_it.dropped - base[id(w_it)][1] == 7 and w_it.get(0.05) is None
    assert [p.stamp_ns for p in got] == [T0 + i for i in range(10)]
    everything = []
    while (p := w_all.get(0.05)) is not None:
        everything.append(p)
    assert len(everything) == 11 and {(p.rig, p.object) for p in everything} == {
        ("drone1", "mug"), ("drone1", "box")}
    # iterator form ends when closed
    w_it2 = client.watch("drone1", "mug")
    threading.Timer(0.2, w_it2.close).start()
    assert list(w_it2) == []
    b.put("vipose/drone1/objects/mug/pose", b"not msgpack")
    wait_for(lambda: w_cb.decode_errors == 1, what="counted decode error")
    client.close()
    assert w_cb.closed and w_all.closed


def test_pose_line_and_rpy():
    pose = ObjectPose(rig="r", object="o", stamp_ns=5, frame_id="c", position=[0.1, 0, 0.5],
                      orientation=Q90Z, status="tracking", confidence=0.875)
    line = pose_line(pose)
    assert "stamp 5" in line and "tracking" in line and "conf 0.88" in line
    assert "pos [+0.1000, +0.0000, +0.5000] m" in line and "rpy [+0.0, +0.0, +90.0] deg" in line
    r, p, y = rpy_degrees(np.array([np.sin(0.25), 0, 0, np.cos(0.25)]))  # 0.5 rad about x
    assert (r, p, y) == pytest.approx((np.degrees(0.5), 0, 0))


def test_pose_cli_human_json_and_exit_codes(fake_service, tmp_path):
    svc, _, ep = fake_service
    con = ["--connect", ep]
    mesh = tmp_path / "mug.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    r = run_cli("pose_cli", "init", "drone1", "mug", "--mesh", str(mesh), "--pose", "0", "0",
                "0.5", "0", "0", "0.7071", "0.7071", "--stamp", str(T0), *con)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("init drone1/mug: ok")
    assert svc.requests[-1][2].mesh_format == "obj"

    r = run_cli("pose_cli", "get", "drone1", "mug", "--json", *con)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["status"] == "tracking" and out["stamp_ns"] == T0
    assert out["position"] == [0.0, 0.0, 0.5] and out["rpy_deg"][2] == pytest.approx(90)
    assert np.asarray(out["matrix"]).shape == (4, 4)

    r = run_cli("pose_cli", "get", "drone1", "mug", "--at", str(T0 + 7), *con)
    assert r.returncode == 0 and f"stamp {T0 + 7}" in r.stdout and "rpy" in r.stdout

    r = run_cli("pose_cli", "list", "drone1", *con)
    assert r.returncode == 0 and "rig drone1: 1 object(s)" in r.stdout
    assert "mug  tracking" in r.stdout
    r = run_cli("pose_cli", "list", "drone1", "--json", *con)
    assert json.loads(r.stdout)["objects"][0]["object"] == "mug"

    # service error -> 1 (human message on stderr; JSON error object with --json)
    r = run_cli("pose_cli", "get", "drone1", "ghost", "--json", *con)
    assert r.returncode == 1 and json.loads(r.stdout)["code"] == "not_found"
    r = run_cli("pose_cli", "init", "drone1", "x", "--catalogue", "nope", "--pose", *"0001000",
                *con)
    assert r.returncode == 1 and "unknown catalogue id" in r.stderr
    # usage -> 2
    r = run_cli("pose_cli", "get", "drone1", "bad/id", *con)
    assert r.returncode == 2 and "OBJECT" in r.stderr
    r = run_cli("pose_cli", "reset", "drone1", "mug", "--pose", "0", "0", *con)
    assert r.returncode == 2
    r = run_cli("pose_cli", "remove", "drone1", "ghost", "--json", *con)
    assert r.returncode == 1 and json.loads(r.stdout)["code"] == "not_found"
    r = run_cli("pose_cli", "init", "drone1", "mug", "--mesh", str(tmp_path / "a.xyz"),
                "--pose", *"0001000", *con)
    assert r.returncode == 2 and "unknown mesh format" in r.stderr

    # --colour: sRGB in [0, 1] on the wire; an uncoloured mesh's warning on stderr
    stl = tmp_path / "part.stl"
    stl.write_bytes(b"solid part\nendsolid part\n")
    r = run_cli("pose_cli", "init", "drone1", "part", "--mesh", str(stl), "--pose", *"0001000",
                *con)
    assert r.returncode == 0 and "vipose-pose: warning: mesh mug has no colour" in r.stderr
    assert svc.requests[-1][2].colour is None
    r = run_cli("pose_cli", "init", "drone1", "part", "--mesh", str(stl), "--colour", "1",
                "0.5", "0", "--pose", *"0001000", *con)
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
    np.testing.assert_array_equal(svc.requests[-1][2].colour, [1.0, 0.5, 0.0])
    n = len(svc.requests)
    for bad in (["255", "128", "0"], ["0.5", "nan", "0"], ["red", "0", "0"]):
        r = run_cli("pose_cli", "init", "drone1", "part", "--mesh", str(stl), "--colour", *bad,
                    "--pose", *"0001000", *con)
        assert r.returncode == 2 and "--colour" in r.stderr and "[0, 1]" in r.stderr, r.stderr
    assert len(svc.requests) == n  # refused before anything was sent

    # watch: publish from a thread while the CLI watches
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.is_set():
            svc.publish(svc.set_pose("drone1", "mug", T0 + i, [0, 0, 0.5], [0, 0, 0, 1]))
            i += 1
            time.sleep(0.02)

    th = threading.Thread(target=publish)
    th.start()
    try:
        r = run_cli("pose_cli", "watch", "drone1", "mug", "--count", "3", "--json",
                    "--timeout", "10", *con)
    finally:
        stop.set()
        th.join()
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 3 and all(x["object"] == "mug" for x in lines)
    assert lines[0]["stamp_ns"] < lines[1]["stamp_ns"] < lines[2]["stamp_ns"]


def test_pose_cli_no_service_exits_3():
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    r = run_cli("pose_cli", "get", "drone1", "mug", "--connect", ep, "--timeout", "0.3")
    assert r.returncode == 3 and "no vipose service answered" in r.stderr
    r = run_cli("pose_cli", "watch", "drone1", "mug", "--connect", ep, "--timeout", "0.3",
                "--json")
    assert r.returncode == 3 and json.loads(r.stdout)["code"] == "no_service"
    r = run_cli("pose_cli", "--help")
    assert r.returncode == 0 and "exit codes" in r.stdout and "3 no service" in r.stdout


def test_pose_cli_watch_ctrl_c_exits_130(fake_service):
    _, _, ep = fake_service
    proc = subprocess.Popen(
        [sys.executable, "-m", "vipose.clients.pose_cli", "watch", "drone1", "mug",
         "--connect", ep], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        cwd=REPO, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        assert "watching vipose/drone1/objects/mug/pose" in proc.stderr.readline()
        proc.send_signal(signal.SIGINT)
        # The exit code is judged, not how fast: on a loaded host the CLI once took
        # over 20 s to exit after Ctrl-C (seen once, cause not found).
        _, err = proc.communicate(timeout=45)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted" in err
