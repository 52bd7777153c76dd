"""Bad input, systematically, against one running service while another rig tracks.

Every queryable (init, reset, pose, pose?at=, objects, stats) and every
subscribed key (camera image, camera info, IMU) gets generated bad inputs:
random bytes, truncations, oversized payloads, wrong message types, wrong
shapes / dtypes / values (NaN, inf, negative or absurd stamps, bad ids), images
that do not decode or do not match the camera info, meshes that are empty,
degenerate, too big or not meshes, catalogue names and catalogue entries that
try to leave the catalogue directory, and checkpoints that are not checkpoints
(one a pickle that would run code). Each query must get exactly one clear
answer (``reply_err`` with an ``ErrorReply``, or ``Reply(ok=False)`` naming the
problem); each stream message a counted drop, checked on the stats counters.
Meanwhile rig ``healthy`` (a FakeRig at 10 Hz, object ``sugar_box``) must keep
being tracked, its registration untouched, and the service must log no
internal error. What tests/protocol/test_protocol_malformed.py does for the
codec alone, and tests/service/test_service_inputs.py / test_service_queries.py
for a few hand-written cases, this does in bulk over the network.

The number of bad inputs sent is counted per category (``Env.sent``). No test
depends on another's having run: the module's service (fixture ``env``) checks the
healthy rig once more in its teardown, whichever tests ran in whatever order, and
prints the count and writes it to ``bad_input_count.json`` in its tmp dir (at least
500 inputs when the whole module ran).
"""

from __future__ import annotations

import io
import json
import logging
import os
import pickle
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import trimesh
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.support.service import (
    Collector,
    FakeRig,
    H,
    W,
    camera_info,
    client,
    get,
    init_request,
    running,
    service_config,
    wait_for,
)
from vipose.protocol import codec
from vipose.protocol.keys import (
    camera_image_key,
    camera_info_key,
    imu_key,
    init_key,
    objects_key,
    pose_key,
    reset_key,
    stats_key,
)
from vipose.protocol.messages import (
    CameraImage,
    ErrorReply,
    ImuBatch,
    ObjectList,
    ObjectPose,
    Reply,
    ResetRequest,
    ServiceStats,
)
from vipose.service.node.catalogue import CatalogueError, MeshCatalogue
from vipose.service.node.config import LimitsConfig, ModelsConfig

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(90)]

FUZZ = settings(max_examples=int(os.environ.get("VIPOSE_BAD_INPUT_EXAMPLES", "60")),
                deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
# (no rate limits: the fuzz sends bursts far beyond them; tests/service/test_service_rates.py
# and test_service_hostile.py test those)
LIMITS = LimitsConfig(max_payload_bytes=400_000, max_mesh_bytes=200_000, max_mesh_faces=2_000,
                      max_rigs=8, rig_frames_per_s=0, rig_imu_batches_per_s=0,
                      rig_camera_infos_per_s=0, rig_control_queries_per_s=0,
                      rig_read_queries_per_s=0, unknown_rig_messages_per_s=0)
HEALTHY, OBJ = "healthy", "sugar_box"
HAND, CAN = "hand", "can"
JUNK = "junk"  # a rig that only ever gets garbage
POS0 = np.array([0.0, 0.0, 0.5])


# --------------------------------------------------------------------------- the setup


class _Errors(logging.Handler):
    """ERROR records of the service's loggers (an internal error = a crash in spirit)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


class _Payload:
    """Unpickling this runs code: it writes the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _checkpoints(d: Path, marker: Path) -> dict[str, str]:
    """[models.named] entries that are not checkpoints."""
    d.mkdir()
    torch.save({"weights": _Payload(marker)}, d / "evil_zip.pt")  # torch's zip format
    (d / "evil_pickle.pt").write_bytes(pickle.dumps(_Payload(marker), protocol=2))  # legacy
    (d / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    torch.save({"format": "something-else", "state_dict": {}}, d / "other.pt")
    torch.save({"w": torch.zeros(3)}, d / "tensors.pt")
    (d / "empty.pt").write_bytes(b"")
    (d / "truncated.pt").write_bytes((d / "evil_zip.pt").read_bytes()[:300])
    (d / "a_dir.pt").mkdir()
    names = {p.stem: str(p) for p in d.iterdir()}
    names["missing"] = str(d / "missing.pt")
    return names


def _catalogue(d: Path, outside: Path) -> None:
    """A catalogue with one good mesh and entries that must be refused."""
    d.mkdir()
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(file_type="glb")
    (d / "box.glb").write_bytes(box)
    outside.mkdir()
    (outside / "secret.glb").write_bytes(box)  # loads fine if a path ever reaches it
    os.symlink(outside / "secret.glb", d / "escape.glb")  # absolute link out
    os.symlink(Path("..") / outside.name / "secret.glb", d / "escape2.glb")  # relative link out
    os.symlink("/dev/zero", d / "zero.stl")
    os.symlink(d / "box.glb", d / "inside.glb")  # a link that stays inside: allowed
    os.symlink(d / "nothing.glb", d / "dangling.glb")
    os.mkfifo(d / "fifo.ply")  # reading it would block the control thread forever
    (d / "subdir.glb").mkdir()
    with open(d / "huge.stl", "wb") as f:  # sparse, above max_mesh_bytes
        f.truncate(LIMITS.max_mesh_bytes + 1)
    (d / "text.obj").write_text("this is not a mesh\n")


@dataclass
class Env:
    svc: object
    s: zenoh.Session
    rig: FakeRig
    poses: Collector
    tmp: Path
    marker: Path
    catalogue_dir: Path
    errors: _Errors
    sha0: str
    pubs: dict
    sent: Counter[str] = field(default_factory=Counter)  # bad inputs sent, by category

    def put(self, key: str, payload: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:  # reliable and blocking: every message reaches the service
            pub = self.pubs[key] = self.s.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE)
        pub.put(payload)

    def counter(self, name: str) -> int:
        return self.svc.stats.counter(name)

    def tracked(self) -> int:
        return sum(1 for p in self.poses.messages(f"/{OBJ}/pose") if p.status == "tracking")


@pytest.fixture(scope="module")
def env(request, tmp_path_factory, still_model):
    tmp = tmp_path_factory.mktemp("bad_input")
    marker = tmp / "PWNED"
    _catalogue(tmp / "catalogue", tmp / "outside")
    named = _checkpoints(tmp / "models", marker)
    cfg = service_config(tmp, still_model, limits=LIMITS, catalogue_dir=str(tmp / "catalogue"),
                         models=ModelsConfig(default=str(still_model), named=named))
    errors = _Errors()
    logging.getLogger("vipose").addHandler(errors)
    try:
        with running(cfg) as (svc, ep), client(ep) as s, FakeRig(s, HEALTHY, fps=10) as rig:
            poses = Collector()
            s.declare_subscriber(f"vipose/{HEALTHY}/objects/*/pose", poses)
            wait_for(lambda: svc.registry.known(HEALTHY), 5, "the healthy rig heard")
            [(ok, rep)] = get(s, init_key(HEALTHY, OBJ), init_request(OBJ, rig.now()))
            assert ok and rep.ok, rep
            # a second rig fed by hand (camera info, then frames one at a time)
            s.put(camera_info_key(HAND), codec.encode(camera_info(1)))
            wait_for(lambda: svc.registry.known(HAND), 5, "rig 'hand' heard")
            [(ok, rep)] = get(s, init_key(HAND, CAN),
                              init_request(CAN, 1, catalogue="tomato_soup_can"))
            assert ok and rep.ok, rep
            e = Env(svc, s, rig, poses, tmp, marker, tmp / "catalogue", errors,
                    rep_sha(svc), {})
            wait_for(lambda: e.tracked() >= 3, 10, "the healthy rig tracked")
            yield e
            try:  # afterwards, whichever of the module's tests ran: all of it survived
                _afterwards(e, _ran_whole_module(request))
            finally:
                for pub in e.pubs.values():
                    pub.undeclare()
    finally:
        logging.getLogger("vipose").removeHandler(errors)


def _ran_whole_module(request: pytest.FixtureRequest) -> bool:
    """Whether every test of this module was selected in this session."""
    ran = {getattr(i, "originalname", i.name) for i in request.session.items
           if getattr(i, "module", None) is request.module}
    return ran >= {n for n, f in vars(request.module).items()
                   if n.startswith("test_") and callable(f)}


def _afterwards(env: Env, whole_module: bool) -> None:
    """The healthy rig kept being tracked through all the tests that ran, and the count
    (checked against the bulk only when the whole module ran)."""
    c = check_healthy(env)
    total = sum(env.sent.values())
    summary = {"total": total, "categories": len(env.sent),
               "by_category": dict(sorted(env.sent.items()))}
    (env.tmp / "bad_input_count.json").write_text(json.dumps(summary, indent=1))
    print(f"\nbad inputs sent: {total} in {len(env.sent)} categories "
          f"({env.tmp / 'bad_input_count.json'})")
    if whole_module:
        assert c["inits_ok"] >= 3 and c["query_errors"] > 100, c
        assert total > 500, summary


def rep_sha(svc) -> str:
    state = svc.registry.get(HEALTHY)
    with state.lock:
        return state.objects[OBJ].mesh.sha256


# --------------------------------------------------------------------------- helpers


def wire(msg) -> dict:
    return msgpack.unpackb(codec.encode(msg), raw=False)


def pack(doc) -> bytes:
    return msgpack.packb(doc, use_bin_type=True)


def tamper(msg, **fields) -> bytes:
    """``msg`` on the wire with fields replaced (a dict merges into an array field;
    ``None`` deletes the field)."""
    doc = wire(msg)
    for k, v in fields.items():
        if v is None:
            doc.pop(k, None)
        elif isinstance(v, dict) and isinstance(doc.get(k), dict):
            doc[k].update(v)
        else:
            doc[k] = v
    return pack(doc)


def arr(values, dtype="<f8") -> dict:
    a = np.asarray(values, dtype=dtype)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def reset_req(obj: str = OBJ, stamp: int = 1, pos=POS0) -> ResetRequest:
    return ResetRequest(object=obj, stamp_ns=stamp, position=np.asarray(pos, float),
                        orientation=np.array([0.0, 0.0, 0.0, 1.0]))


def expect_rejected(env: Env, category: str, selector: str, payload: bytes | None, *,
                    codes: tuple[str, ...] = ("bad_request",), refused: bool = True,
                    says: str | None = None) -> str:
    """One query; exactly one answer, an error: ``reply_err`` with one of ``codes``,
    or (``refused``) ``Reply(ok=False)``. Returns the message."""
    env.sent[category] += 1
    replies = get(env.s, selector, payload, timeout=10)
    assert len(replies) == 1, f"{category}: {selector}: {len(replies)} replies"
    ok, msg = replies[0]
    if not ok:
        assert isinstance(msg, ErrorReply) and msg.code in codes, (category, msg)
        text = msg.message
    else:
        assert refused and isinstance(msg, Reply) and not msg.ok and msg.error, (category, msg)
        text = msg.error
    if says is not None:
        assert says in text, (category, text)
    return text


def settle(env: Env, counts: dict[str, int], timeout: float = 10.0) -> None:
    """Until every counter has reached its expected value, then check none went past."""
    wait_for(lambda: all(env.counter(k) >= v for k, v in counts.items()), timeout,
             f"counters {counts}: got { {k: env.counter(k) for k in counts} }")
    time.sleep(0.05)
    assert {k: env.counter(k) for k in counts} == counts


# --------------------------------------------------------------------------- queries


QUERY_KEYS = {
    "init": init_key(HEALTHY, OBJ),
    "reset": reset_key(HEALTHY, OBJ),
}


@FUZZ
@given(kind=st.sampled_from(sorted(QUERY_KEYS)), data=st.binary(max_size=600))
def test_random_bytes_to_init_and_reset(env, kind, data):
    expect_rejected(env, f"{kind}: random bytes", QUERY_KEYS[kind], data, refused=False)


@FUZZ
@given(kind=st.sampled_from(sorted(QUERY_KEYS)), cut=st.integers(0, 10_000))
def test_truncated_requests(env, kind, cut):
    full = codec.encode(init_request(OBJ, 1, catalogue=OBJ) if kind == "init" else reset_req())
    expect_rejected(env, f"{kind}: truncated", QUERY_KEYS[kind], full[: cut % len(full)],
                    refused=False)


def test_requests_with_bad_fields(env):
    init = init_request(OBJ, 1, catalogue=OBJ)
    reset = reset_req()
    nan, inf = float("nan"), float("inf")
    bad_fields = [  # (label, fields replaced on the wire)
        ("NaN position", {"position": arr([nan, 0, 0.5])}),
        ("inf position", {"position": arr([0, inf, 0.5])}),
        ("NaN quaternion", {"orientation": arr([nan, 0, 0, 1])}),
        ("zero quaternion", {"orientation": arr([0, 0, 0, 0])}),
        ("non-unit quaternion", {"orientation": arr([0, 0, 0, 3])}),
        ("position of 2", {"position": arr([0, 0.5])}),
        ("position 3x1", {"position": arr([[0], [0], [0.5]])}),
        ("quaternion of 3", {"orientation": arr([0, 0, 1])}),
        ("int8 position", {"position": arr([0, 0, 1], "i1")}),
        ("float32 position", {"position": arr([0, 0, 0.5], "<f4")}),
        ("big-endian position", {"position": arr([0, 0, 0.5], ">f8")}),
        ("short data", {"position": {"data": b"\0" * 5}}),
        ("string position", {"position": "0 0 0.5"}),
        ("negative stamp", {"stamp_ns": -1}),
        ("stamp 2**64", {"stamp_ns": 2**64 - 1}),
        ("float stamp", {"stamp_ns": 1.5}),
        ("string stamp", {"stamp_ns": "now"}),
        ("no stamp", {"stamp_ns": None}),
        ("object id with a slash", {"object": "../x"}),
        ("empty object id", {"object": ""}),
        ("long object id", {"object": "x" * 65}),
        ("object id not a string", {"object": 7}),
        ("another object than the key", {"object": "someone_else"}),
        ("wrong version", {"v": 99}),
        ("wrong type name", {"type": "ImuBatch"}),
    ]
    init_only = [
        ("catalogue ../x", {"catalogue": "../x"}),
        ("catalogue absolute path", {"catalogue": "/etc/passwd"}),
        ("catalogue with a dot", {"catalogue": "box.glb"}),
        ("catalogue empty", {"catalogue": ""}),
        ("catalogue not a string", {"catalogue": ["box"]}),
        ("mesh and catalogue", {"mesh_bytes": b"x", "mesh_format": "obj"}),
        ("neither mesh nor catalogue", {"catalogue": None}),
        ("mesh without format", {"catalogue": None, "mesh_bytes": b"v 0 0 0\n"}),
        ("mesh format exe", {"catalogue": None, "mesh_bytes": b"MZ", "mesh_format": "exe"}),
        ("mesh format ../obj", {"catalogue": None, "mesh_bytes": b"x", "mesh_format": "../obj"}),
        ("mesh bytes a string", {"catalogue": None, "mesh_bytes": "v 0 0 0", "mesh_format": "obj"}),
        ("NaN scale", {"mesh_scale": nan}),
        ("zero scale", {"mesh_scale": 0.0}),
        ("negative scale", {"mesh_scale": -1.0}),
        ("absurd scale", {"mesh_scale": 1e300}),
        ("model id ../x", {"model": "../x"}),
        ("model id a path", {"model": "/tmp/evil.pt"}),
    ]
    for label, fields in bad_fields + init_only:
        expect_rejected(env, f"init: {label}", init_key(HEALTHY, OBJ), tamper(init, **fields))
    for label, fields in bad_fields:
        expect_rejected(env, f"reset: {label}", reset_key(HEALTHY, OBJ), tamper(reset, **fields),
                        codes=("bad_request",))
    # wrong message types, oversized payloads, no payload, and requests that decode but
    # cannot be honoured (refused with a reason)
    for kind, key in QUERY_KEYS.items():
        other = reset if kind == "init" else init
        expect_rejected(env, f"{kind}: another message type", key, codec.encode(other),
                        refused=False)
        expect_rejected(env, f"{kind}: ImuBatch", key, codec.encode(_imu([1])), refused=False)
        expect_rejected(env, f"{kind}: oversized", key, b"\x80" + b"\0" * 400_001,
                        refused=False, says="max_payload_bytes")
        expect_rejected(env, f"{kind}: no payload", key, None, refused=False, says="payload")
        expect_rejected(env, f"{kind}: JSON instead of msgpack", key,
                        json.dumps({"object": OBJ}).encode(), refused=False)
    expect_rejected(env, "reset: behind the camera", reset_key(HEALTHY, OBJ),
                    codec.encode(reset_req(pos=[0, 0, -0.5])), says="behind the camera")
    expect_rejected(env, "reset: unknown object", reset_key(HEALTHY, "ghost"),
                    codec.encode(reset_req("ghost")), codes=("not_found",))
    expect_rejected(env, "init: unknown model id", init_key(HEALTHY, OBJ),
                    codec.encode(init_request(OBJ, 1, catalogue=OBJ, model="nope")),
                    says="unknown model")
    # keys whose ids are not ids (the wildcard queryables receive them)
    for rig, obj in (("bad.rig", OBJ), (HEALTHY, "bad.obj"), (HEALTHY, "x" * 65),
                     ("ünï", OBJ), (HEALTHY, "..")):
        expect_rejected(env, "init: invalid id in the key", f"vipose/{rig}/objects/{obj}/init",
                        codec.encode(init_request(OBJ, 1, catalogue=OBJ)), refused=False)
        expect_rejected(env, "reset: invalid id in the key", f"vipose/{rig}/objects/{obj}/reset",
                        codec.encode(reset_req()), refused=False)
        expect_rejected(env, "pose: invalid id in the key", f"vipose/{rig}/objects/{obj}/pose",
                        None, codes=("bad_request", "not_found"), refused=False)
    for rig in ("bad.rig", "x" * 65, "ünï"):
        expect_rejected(env, "objects: invalid rig id", f"vipose/{rig}/objects", None,
                        codes=("bad_request", "not_found"), refused=False)


def _imu(stamps, gyro=None) -> ImuBatch:
    n = len(stamps)
    return ImuBatch(frame_id="imu", stamp_ns=np.asarray(stamps, np.int64),
                    accel=np.tile([0.0, 0.0, 9.81], (n, 1)),
                    gyro=np.zeros((n, 3)) if gyro is None else gyro,
                    orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


def test_pose_at_and_read_queries(env):
    key = pose_key(HEALTHY, OBJ)
    now = env.rig.now()
    for at in ("", "abc", "-1", "+5", " 5", "5 ", "1e9", "0x10", "1_000", "١٢٣", "9" * 30,
               str(2**63), str(2**64), "1.5", "nan", "inf", "%00", "5;6"):
        expect_rejected(env, "pose?at=: not an integer", f"{key}?at={at}", None,
                        refused=False)
    for at in (0, 1, now - 10**10, now + 10**10, 2**63 - 1):  # beyond max_predict_s
        expect_rejected(env, "pose?at=: out of reach", f"{key}?at={at}", None,
                        refused=False, says="max_predict_s")
    expect_rejected(env, "pose?at=: bad, wildcard key",
                    f"vipose/{HEALTHY}/objects/*/pose?at=soon", None, refused=False)
    for obj in ("ghost", "nothing_here"):
        expect_rejected(env, "pose: unknown object", pose_key(HEALTHY, obj), None,
                        codes=("not_found",), refused=False)
    expect_rejected(env, "objects: unknown rig", objects_key("ghost_rig"), None,
                    codes=("not_found",), refused=False)

    # Reads take no payload: a junk one is ignored and the answer is the normal one
    # (counted apart: not an error, but the read must not be disturbed by it).
    rng = np.random.default_rng(3)
    for sel, cls in ((key, ObjectPose), (objects_key(HEALTHY), ObjectList),
                     (stats_key("svc"), ServiceStats)):
        for payload in (rng.bytes(64), b"", b"\xc1" * 1000, codec.encode(reset_req())):
            env.sent["reads with a junk payload (answered normally)"] += 1
            [(ok, msg)] = get(env.s, sel, payload)
            assert ok and isinstance(msg, cls), msg
        env.sent["reads with unknown parameters (answered normally)"] += 1
        [(ok, msg)] = get(env.s, sel + "?zzz=1;at_=2")
        assert ok and isinstance(msg, cls), msg


# --------------------------------------------------------------------------- meshes


def _obj(vertices, faces) -> bytes:
    lines = [f"v {x} {y} {z}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode()


def _gltf_with_outside_buffers(outside: Path) -> bytes:
    files = trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(file_type="gltf")
    doc = json.loads(files["model.gltf"])
    for buf in doc["buffers"]:
        target = outside / buf["uri"]
        target.write_bytes(files[buf["uri"]])
        buf["uri"] = str(target)  # an absolute path on the service's host
    (outside / "model.gltf").write_text(json.dumps(doc))
    return json.dumps(doc).encode()


def test_bad_meshes(env):
    """Inline meshes that must be refused, sent as a re-init of the tracked object:
    the refusal must leave its registration as it was."""
    key = init_key(HEALTHY, OBJ)
    tri = [(0, 0, 0), (0.05, 0, 0), (0, 0.05, 0)]
    cube = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    big = trimesh.creation.icosphere(subdivisions=4, radius=0.05)  # 5120 faces > 2000
    png = b"\x89PNG\r\n\x1a\n" + b"\0" * 100
    point_cloud = trimesh.PointCloud(np.random.default_rng(0).random((50, 3))).export(
        file_type="ply")
    gltf_out = _gltf_with_outside_buffers(env.tmp / "outside")
    # the control: from a *path*, trimesh would follow those URIs
    assert len(trimesh.load(env.tmp / "outside" / "model.gltf", force="scene").geometry) == 1
    cases = [
        ("empty obj", b"", "obj", "empty"),
        ("empty glb", b"", "glb", "empty"),
        ("no faces (obj)", _obj(tri, []), "obj", None),
        ("point cloud (ply)", point_cloud, "ply", None),
        ("one repeated vertex", _obj([(0.1, 0.1, 0.1)] * 3, [(1, 2, 3)]), "obj", None),
        ("flat (zero volume)", _obj(tri + [(0.05, 0.05, 0)], [(1, 2, 3), (2, 4, 3)]), "obj",
         "degenerate"),
        ("collinear (zero area)", _obj([(0, 0, 0), (0.1, 0, 0), (0.2, 0, 0), (0, 0, 0.1)],
                                       [(1, 2, 3)]), "obj", None),
        ("NaN vertex", _obj([(float("nan"), 0, 0)] + tri[1:] + [(0, 0, 0.05)],
                            [(1, 2, 3), (1, 2, 4), (2, 3, 4)]), "obj", None),
        ("inf vertex", _obj([(float("inf"), 0, 0)] + tri[1:] + [(0, 0, 0.05)],
                            [(1, 2, 3), (1, 2, 4), (2, 3, 4)]), "obj", None),
        ("face indices out of range", _obj(tri, [(1, 2, 99)]), "obj", None),
        ("faces over max_mesh_faces", big.export(file_type="glb"), "glb", "max_mesh_faces"),
        ("bytes over max_mesh_bytes", b"\0" * 250_000, "stl", "max_mesh_bytes"),
        ("glb header only", b"glTF\x02\x00\x00\x00\x0c\x00\x00\x00", "glb", None),
        ("glb bytes as stl", cube.export(file_type="glb"), "stl", None),
        ("PNG as glb", png, "glb", None),
        ("JSON as gltf", b'{"asset": {"version": "2.0"}, "meshes": [{}]}', "gltf", None),
        ("gltf buffers by absolute path", gltf_out, "gltf", None),
        ("zip as glb", _zip_bytes(), "glb", None),
        ("pickle as obj", pickle.dumps(_Payload(env.marker)), "obj", None),
        ("binary stl with a lying count", b"\0" * 80 + (10**6).to_bytes(4, "little")
         + b"\0" * 100, "stl", None),
        ("ascii stl nonsense", b"solid x\nfacet normal 0 0 x\nendsolid\n", "stl", None),
        ("ply header lies", b"ply\nformat ascii 1.0\nelement vertex 99999999\nend_header\n",
         "ply", None),
    ]
    for label, data, fmt, says in cases:
        # on the wire as a broken client would send it (the constructor refuses b"")
        payload = tamper(init_request(OBJ, 1, mesh=b"x", fmt=fmt), mesh_bytes=data)
        msg = expect_rejected(env, f"mesh: {label}", key, payload, says=says)
        assert "mesh" in msg.lower() or "payload" in msg.lower() or "faces" in msg, msg
    # over the payload limit: rejected before decoding
    expect_rejected(env, "mesh: payload over max_payload_bytes", key,
                    codec.encode(init_request(OBJ, 1, mesh=b"\0" * 450_000, fmt="stl")),
                    refused=False, says="max_payload_bytes")
    assert rep_sha(env.svc) == env.sha0
    assert not env.marker.exists()


def _zip_bytes() -> bytes:
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("model.glb", b"not a model")
    return buf.getvalue()


@FUZZ
@given(fmt=st.sampled_from(["glb", "gltf", "obj", "ply", "stl"]), data=st.binary(max_size=2000))
def test_random_bytes_as_meshes(env, fmt, data):
    """Random bytes in every format, to an object of rig 'hand' (so that a random
    file that happens to be a valid mesh could do no harm): refused, or accepted
    only if it really is a mesh that the service's loader takes."""
    env.sent[f"mesh: random bytes as {fmt}"] += 1
    [(ok, msg)] = get(env.s, init_key(HAND, "junk"),
                      tamper(init_request("junk", 1, mesh=b"x", fmt=fmt), mesh_bytes=data),
                      timeout=10)
    if ok and msg.ok:  # pragma: no cover - random bytes that are a mesh
        MeshCatalogue(None).load_bytes(data, fmt)
        return
    assert (not ok and msg.code == "bad_request") or (ok and not msg.ok and msg.error), msg


# --------------------------------------------------------------------------- catalogue


CATALOGUE_REFUSED = {  # name -> a word the refusal must say
    "escape": "outside the catalogue",
    "escape2": "outside the catalogue",
    "zero": "outside the catalogue",
    "fifo": "not a regular file",
    "subdir": "not a regular file",
    "huge": "max_mesh_bytes",
    "dangling": "no mesh named",
    "text": "faces",
    "nothing": "no mesh named",
}


def test_catalogue_confinement(env):
    cat = MeshCatalogue(env.catalogue_dir, max_bytes=LIMITS.max_mesh_bytes)
    # the unit: names that are not ids never reach the file system
    for name in ("../x", "..", "/etc/passwd", "a/b", "", "x" * 65, "box.glb", "%2e%2e", "\0",
                 "box\n", "~root"):
        env.sent["catalogue: not an id (unit)"] += 1
        with pytest.raises(CatalogueError, match="not an id"):
            cat.lookup(name)
    for name, says in CATALOGUE_REFUSED.items():
        env.sent["catalogue: refused entry (unit)"] += 1
        with pytest.raises(Exception, match=says):
            cat.lookup(name)
    assert cat.lookup("box").model.n_faces > 0
    assert cat.lookup("inside").sha256 == cat.lookup("box").sha256  # a link inside is fine
    assert {"box", "inside"} <= set(cat.names())
    # the same over the network, as a re-init of the tracked object
    for name, says in CATALOGUE_REFUSED.items():
        expect_rejected(env, "catalogue: refused entry", init_key(HEALTHY, OBJ),
                        codec.encode(init_request(OBJ, 1, catalogue=name)), says=says)
    [(ok, rep)] = get(env.s, init_key(HAND, "boxed"),
                      codec.encode(init_request("boxed", 1, catalogue="inside")))
    assert ok and rep.ok and rep.details["catalogue"] == "inside", rep
    assert rep_sha(env.svc) == env.sha0


# --------------------------------------------------------------------------- checkpoints


def test_checkpoints_that_are_not_checkpoints(env):
    """[models.named] ids whose files are not checkpoints: every init naming one is
    refused, and the pickle's code never runs."""
    # the control: the payload is live (unpickled without weights_only it runs)
    live = env.tmp / "control-marker"
    pickle.loads(pickle.dumps(_Payload(live)))
    assert live.read_text() == "pwned"
    for model in ("evil_zip", "evil_pickle", "random", "other", "tensors", "empty",
                  "truncated", "a_dir", "missing"):
        msg = expect_rejected(env, f"checkpoint: {model}", init_key(HEALTHY, OBJ),
                              codec.encode(init_request(OBJ, 1, catalogue=OBJ, model=model)))
        assert "checkpoint" in msg, msg
        if model.startswith("evil"):
            assert "refused to load" in msg, msg
    assert not env.marker.exists(), "unpickling the checkpoint ran its code"
    assert rep_sha(env.svc) == env.sha0
    assert env.svc.stats.counter("models_loaded") <= 1


# --------------------------------------------------------------------------- streams


def _frame(stamp: int, data: bytes | None = None, encoding: str = "rgb8", w: int = W,
           h: int = H) -> CameraImage:
    img = data if data is not None else np.full((h, w, 3), 128, np.uint8).tobytes()
    return CameraImage(stamp_ns=stamp, frame_id="cam", encoding=encoding, width=w, height=h,
                       data=img)


def _bad_stream_payloads() -> dict[str, list[tuple[str, bytes]]]:
    """key kind -> (label, payload) that must fail to decode."""
    t = 10**12
    img, imu, info = _frame(t), _imu([t, t + 5_000_000]), camera_info(t)
    nan = np.full(6, np.nan).tobytes()
    common = [
        ("empty", b""),
        ("one byte", b"\x00"),
        ("msgpack nil", b"\xc0"),
        ("reserved byte", b"\xc1" * 10),
        ("a list", pack([1, 2, 3])),
        ("oversized", b"\x80" + b"\0" * 400_001),
        ("JSON", b'{"v": 1}'),
        ("deep nesting", b"\x91" * 5000),
        ("map header promising more", b"\xdf\xff\xff\xff\xff"),
        ("bin header promising 4 GiB", b"\xc6\xff\xff\xff\xff"),
    ]
    images = common + [
        ("ImuBatch", codec.encode(imu)),
        ("CameraInfo", codec.encode(info)),
        ("width 0", tamper(img, width=0)),
        ("width negative", tamper(img, width=-W)),
        ("width huge", tamper(img, width=10**9)),
        ("raw size mismatch", tamper(img, width=W + 1)),
        ("encoding exe", tamper(img, encoding="exe")),
        ("jpeg without magic", tamper(img, encoding="jpeg")),
        ("png without magic", tamper(img, encoding="png")),
        ("data not bytes", tamper(img, data="pixels")),
        ("negative stamp", tamper(img, stamp_ns=-5)),
        ("stamp 2**64-1", tamper(img, stamp_ns=2**64 - 1)),
        ("NaN stamp", tamper(img, stamp_ns=float("nan"))),
        ("no data", tamper(img, data=None)),
        ("frame_id not a string", tamper(img, frame_id=5)),
    ]
    imus = common + [
        ("CameraImage", codec.encode(img)),
        ("NaN gyro", tamper(imu, gyro={"data": nan})),
        ("inf accel", tamper(imu, accel={"data": np.full(6, np.inf).tobytes()})),
        ("accel 3x2", tamper(imu, accel={"shape": [3, 2]})),
        ("gyro int32", tamper(imu, gyro=arr(np.zeros((2, 3)), "<i4"))),
        ("stamps float", tamper(imu, stamp_ns=arr([1.0, 2.0]))),
        ("negative stamp", tamper(imu, stamp_ns=arr([-5, 1], "<i8"))),
        ("N mismatch", tamper(imu, gyro=arr(np.zeros((3, 3))))),
        ("non-unit orientation", tamper(imu, orientation=arr(np.full((2, 4), 2.0)))),
        ("zero orientation", tamper(imu, orientation=arr(np.zeros((2, 4))))),
        ("shape lies about data", tamper(imu, accel={"shape": [2000, 3]})),
    ]
    infos = common + [
        ("ImuBatch", codec.encode(imu)),
        ("NaN K", tamper(info, K=arr(np.full((3, 3), np.nan)))),
        ("fx 0", tamper(info, K=arr([[0, 0, 80], [0, 150, 60], [0, 0, 1]]))),
        ("fy negative", tamper(info, K=arr([[150, 0, 80], [0, -150, 60], [0, 0, 1]]))),
        ("K last row", tamper(info, K=arr([[150, 0, 80], [0, 150, 60], [1, 0, 1]]))),
        ("K 2x2", tamper(info, K=arr(np.eye(2)))),
        ("height 0", tamper(info, height=0)),
        ("width 70000", tamper(info, width=70000)),
        ("distortion model unknown", tamper(info, distortion_model="fisheye9000")),
        ("D of 3 for plumb_bob", tamper(info, distortion_model="plumb_bob", D=arr([0, 0, 0]))),
        ("T_cam_imu not rigid", tamper(info, T_cam_imu=arr(np.eye(4) * 2))),
        ("T_cam_imu NaN", tamper(info, T_cam_imu=arr(np.full((4, 4), np.nan)))),
    ]
    return {"image": images, "imu": imus, "info": infos}


_LEAVES = {"image": "camera/image", "imu": "imu", "info": "camera/info"}
_KEYS = {"image": camera_image_key, "imu": imu_key, "info": camera_info_key}
_DROP_COUNTERS = {"image": "frames_dropped_decode", "imu": "imu_decode_errors",
                  "info": "camera_info_errors"}


def test_bad_stream_messages(env):
    """Undecodable sensor messages on the junk rig's keys, on the healthy rig's own
    keys and on keys whose rig id is not an id: each a counted drop."""
    sends = [(kind, label, rig, payload) for kind, cases in _bad_stream_payloads().items()
             for label, payload in cases for rig in (JUNK, HEALTHY, "bad.rig")]
    delta: Counter[str] = Counter()
    for kind, _, rig, _ in sends:
        drop = _DROP_COUNTERS[kind]
        delta[drop] += 1  # the total, rigs with a bad id included
        if rig == HEALTHY:  # per-rig copies only for live rigs
            delta[f"{drop}--{rig}"] += 1
    counts = {name: env.counter(name) + n for name, n in delta.items()}
    for kind, label, rig, payload in sends:
        env.sent[f"{kind}: {label}"] += 1
        env.put(f"vipose/{rig}/{_LEAVES[kind]}", payload)
    settle(env, counts)
    # the junk rig was never created (nothing it sent decoded): no counters of its own
    assert env.svc.registry.get(JUNK) is None
    assert not [k for k in env.svc.stats.counters() if k.endswith(f"--{JUNK}")]


@FUZZ
@given(kind=st.sampled_from(sorted(_KEYS)), data=st.binary(max_size=500))
def test_random_bytes_to_streams(env, kind, data):
    env.sent[f"{kind}: random bytes"] += 1
    n = env.counter(_DROP_COUNTERS[kind])
    env.put(_KEYS[kind](JUNK), data)
    settle(env, {_DROP_COUNTERS[kind]: n + 1})


def test_frames_that_decode_but_do_not_fit(env):
    """Frames of rig 'hand' (camera info 160x120, one object) one at a time: each
    ends up in exactly one drop counter."""
    key = camera_image_key(HAND)
    t = 10**12  # hand's clock

    def one(frame: CameraImage | bytes, reason: str) -> None:
        env.sent[f"image: {reason}"] += 1
        name = f"frames_dropped_{reason}--{HAND}"
        n, d = env.counter(name), env.counter(f"frames_dropped--{HAND}")
        p = env.counter(f"frames_processed--{HAND}")
        env.put(key, frame if isinstance(frame, bytes) else codec.encode(frame))
        settle(env, {name: n + 1, f"frames_dropped--{HAND}": d + 1,
                     f"frames_processed--{HAND}": p})

    def good(stamp: int) -> None:
        p = env.counter(f"frames_processed--{HAND}")
        env.put(key, codec.encode(_frame(stamp)))
        settle(env, {f"frames_processed--{HAND}": p + 1})

    good(t)
    small_jpeg = _encode(np.zeros((60, 80, 3), np.uint8), ".jpg")
    big_png = _encode(np.zeros((240, 320, 3), np.uint8), ".png")
    right_png = _encode(np.zeros((H, W, 3), np.uint8), ".png")
    cases = [
        (_frame(t + 1, w=W // 2, h=H // 2), "bad_image"),  # not the camera info's size
        (_frame(t + 2, w=W * 2, h=H), "bad_image"),
        (_frame(t + 3, data=b"\xff\xd8\xff" + b"\0" * 100, encoding="jpeg"), "decode"),
        (_frame(t + 4, data=b"\x89PNG\r\n\x1a\n" + b"\xff" * 100, encoding="png"), "decode"),
        (_frame(t + 5, data=small_jpeg, encoding="jpeg"), "decode"),  # 80x60 inside
        (_frame(t + 6, data=big_png, encoding="png"), "decode"),  # 320x240 inside
        (_frame(t + 7, data=right_png[: len(right_png) // 2], encoding="png"), "decode"),
    ]
    for frame, reason in cases:
        one(frame, reason)
    good(t + 100)
    one(_frame(t + 50), "out_of_order")  # older than the last processed, within 5 s
    one(_frame(t + 100), "out_of_order")  # a duplicate stamp
    good(t + 200)
    assert env.counter(f"frames_dropped_error--{HAND}") == 0


def _png_of_zeros(w: int, h: int) -> bytes:
    """A valid w x h black PNG, compressed row by row (never held whole in memory)."""
    import struct
    import zlib

    z = zlib.compressobj(9)
    row = b"\0" * (1 + 3 * w)
    idat = b"".join([z.compress(row) for _ in range(h)] + [z.flush()])

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def test_image_bomb_is_not_decoded(env, monkeypatch):
    import cv2

    decoded: list[tuple[int, ...]] = []
    real = cv2.imdecode

    def spy(buf, flags):
        img = real(buf, flags)
        if img is not None:
            decoded.append(img.shape)
        return img

    monkeypatch.setattr(cv2, "imdecode", spy)
    env.sent["image: decompression bomb (6000x6000 PNG as 160x120)"] += 1
    n = env.counter(f"frames_dropped_decode--{HAND}")
    env.put(camera_image_key(HAND), codec.encode(_frame(10**12 + 10**9, _png_of_zeros(6000, 6000),
                                                        encoding="png")))
    settle(env, {f"frames_dropped_decode--{HAND}": n + 1})
    assert all(h * w <= H * W for h, w, *_ in decoded), decoded


def test_undecodable_frame_does_not_move_the_clock(env):
    key = camera_image_key(HAND)
    t = 10**12 + 10**6  # just after the frames above (the rig's clock runs at wall rate)
    p, d = env.counter(f"frames_processed--{HAND}"), env.counter(f"frames_dropped--{HAND}")
    env.put(key, codec.encode(_frame(t)))
    settle(env, {f"frames_processed--{HAND}": p + 1})
    env.sent["image: undecodable, stamped 3 s ahead"] += 1
    env.put(key, codec.encode(_frame(t + 3 * 10**9, b"\xff\xd8\xff" + b"\0" * 50, "jpeg")))
    settle(env, {f"frames_dropped--{HAND}": d + 1})
    env.put(key, codec.encode(_frame(t + 10**8)))  # the camera's next real frame
    settle(env, {f"frames_processed--{HAND}": p + 2}, timeout=3)


def _encode(img: np.ndarray, ext: str) -> bytes:
    import cv2

    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


# --------------------------------------------------------------------------- through a burst


def check_healthy(env: Env) -> dict[str, int]:
    """The healthy rig is still being tracked, unmoved (still model), its registration
    untouched; nothing failed inside the service. Returns the service's counters."""
    n = env.tracked()
    wait_for(lambda: env.tracked() >= n + 5, 10, "poses of the healthy rig still arriving")
    [(ok, pose)] = get(env.s, pose_key(HEALTHY, OBJ))
    assert ok and pose.status == "tracking"
    np.testing.assert_allclose(pose.position, POS0, atol=1e-6)  # still model: no motion
    np.testing.assert_allclose(pose.orientation, [0, 0, 0, 1], atol=1e-6)
    assert rep_sha(env.svc) == env.sha0
    [(ok, lst)] = get(env.s, objects_key(HEALTHY))
    assert ok and [(o.object, o.status) for o in lst.objects] == [(OBJ, "tracking")]
    [(ok, stats)] = get(env.s, stats_key("svc"))
    assert ok and isinstance(stats, ServiceStats)
    c = stats.counters
    for name in ("imu_callback_errors", f"frames_dropped_error--{HEALTHY}",
                 f"frames_dropped_error--{HAND}", "queries_dropped"):
        assert c.get(name, 0) == 0, (name, c.get(name))
    assert c["inits_ok"] >= 2  # the env's two
    assert not env.marker.exists()
    internal = [r.getMessage() for r in env.errors.records]
    assert not internal, internal  # no "a bug: report it" and no callback failure
    return c


BURST = 40  # bad inputs per kind in the burst below


def test_healthy_rig_still_tracks_through_a_burst(env):
    """Its own burst (so in any order, or alone): random bytes to init / reset and to
    the junk rig's image / IMU / camera info keys, each answered by an error or counted
    as a drop, and the healthy rig still tracks through it (fixture ``env`` checks
    that again after the whole module)."""
    rng = np.random.default_rng(17)
    q0 = env.counter("query_errors")
    for i in range(BURST):
        kind = sorted(QUERY_KEYS)[i % len(QUERY_KEYS)]
        expect_rejected(env, f"{kind}: random bytes (burst)", QUERY_KEYS[kind],
                        rng.bytes(int(rng.integers(0, 600))), refused=False)
    wait_for(lambda: env.counter("query_errors") >= q0 + BURST, 10, "the query errors counted")
    counts = {name: env.counter(name) + BURST for name in _DROP_COUNTERS.values()}
    for kind, key in _KEYS.items():
        for _ in range(BURST):
            env.sent[f"{kind}: random bytes (burst)"] += 1
            env.put(key(JUNK), rng.bytes(int(rng.integers(0, 500))))
    settle(env, counts)
    check_healthy(env)
