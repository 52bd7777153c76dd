"""TLS, mutual TLS and access control of a running service (docs/security.md).

Certificates are made here with the openssl command line (a private CA, a
second "attacker" CA, leaf certificates with the CN as identity and
``IP:127.0.0.1`` as subject alternative name). The service listens on
``tls/127.0.0.1:<port>`` only; clients are real Zenoh peers on loopback with
multicast scouting off, configured the way a user configures ``vipose-pose`` /
``PoseClient``: a zenoh JSON5 file given as ``--zenoh-config``.

What zenoh-python 1.10.2 was found to do (and these tests hold it to):

- TLS: a client trusting the CA links and talks; plain TCP to the TLS port, TLS
  without the CA (zenoh falls back to the Mozilla roots) and TLS trusting another
  CA never link.
- mTLS (``enable_mtls`` on both sides): a client without a certificate, or with one
  from another CA, never links; the link's ``auth_identifier`` is the peer
  certificate's CN.
- access_control with ``cert_common_names`` subjects works in peer mode: a linked
  client whose CN the rules do not allow cannot see (so cannot query) the denied
  queryables, and its publications are not delivered.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from tests.support.service import Collector, FakeRig, free_port, wait_for
from vipose.clients.pose_cli import main as pose_cli
from vipose.clients.pose_client import NoServiceError, PoseClient
from vipose.protocol.keys import camera_image_key, init_key, pose_key, reset_key
from vipose.protocol.session_options import make_zenoh_config
from vipose.service.node.config import load_config
from vipose.service.node.service import Service

pytestmark = [pytest.mark.zenoh, pytest.mark.render, pytest.mark.timeout(90),
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")]

RIG, OBJ = "rig0", "sugar_box"
NO_LINK_S = 2.0  # how long a refused client is given to (not) link


# --------------------------------------------------------------------------- certificates


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _make_ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
             "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
             "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _make_leaf(d: Path, name: str, ca: str) -> None:
    """``<name>.key`` + ``<name>.pem`` with CN=name, signed by ``ca``; valid for
    127.0.0.1 / localhost, as server and as client."""
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    (d / f"{name}.ext").write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext",
             cwd=d)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """ca (trusted), evil-ca (not); leaves: the service, rig0, operator, viewer,
    stranger (all by ca) and mallory (by evil-ca)."""
    d = tmp_path_factory.mktemp("pki")
    _make_ca(d, "ca")
    _make_ca(d, "evil-ca")
    for name in ("vipose-service", "rig0", "operator", "viewer", "stranger"):
        _make_leaf(d, name, "ca")
    _make_leaf(d, "mallory", "evil-ca")
    return d


# --------------------------------------------------------------------------- sessions


def _client_file(path: Path, pki: Path, *, ca: str | None = "ca", cert: str | None = None
                 ) -> str:
    """A client's zenoh config file (what ``--zenoh-config`` takes): peer, no
    multicast, trusting ``ca`` (None: zenoh's default roots), presenting ``cert``."""
    tls: dict = {}
    if ca is not None:
        tls["root_ca_certificate"] = str(pki / f"{ca}.pem")
    if cert is not None:
        tls.update(enable_mtls=True, connect_private_key=str(pki / f"{cert}.key"),
                   connect_certificate=str(pki / f"{cert}.pem"))
    path.write_text("// written by test_service_security\n" + json.dumps(
        {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
         "transport": {"link": {"tls": tls}}}, indent=2))
    return str(path)


def _open(connect: str, zenoh_config: str) -> zenoh.Session:
    return zenoh.open(make_zenoh_config({"connect": [connect], "zenoh_config": zenoh_config},
                                        zenoh.Config))


def _linked(s: zenoh.Session, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(s.info.peers_zid()):
            return True
        time.sleep(0.02)
    return False


def _service(tmp: Path, toml: str) -> Service:
    cfg_path = tmp / "service.toml"
    cfg_path.write_text(toml)
    svc = Service(load_config(cfg_path))  # endpoints, TLS, ACL: all from the file
    svc.start()
    return svc


def _common_toml(model: Path, top: str = "") -> str:
    return f"""{top}
instance = "svc"
state_dir = "state"
stats_interval_s = 0.5
[models]
default = "{model}"
"""


def _refused_clients_get_nothing(tmp: Path, pki: Path, ep: str, port: int,
                                 cases: dict[str, tuple[str, str]]) -> None:
    """Each case (endpoint, zenoh config file) opens, never links, and a pose
    query through PoseClient finds no service."""
    sessions = {name: _open(e, f) for name, (e, f) in cases.items()}
    try:
        time.sleep(NO_LINK_S)  # every one had the time to link
        for name, s in sessions.items():
            assert not list(s.info.peers_zid()), f"{name}: linked to the service"
            assert list(s.get(pose_key(RIG, OBJ), timeout=0.3)) == [], name
            with PoseClient(s, timeout=0.3) as pc, pytest.raises(NoServiceError):
                pc.get_pose(RIG, OBJ)
    finally:
        for s in sessions.values():
            s.close()


# --------------------------------------------------------------------------- tests


def test_tls_only_clients_trusting_the_ca_get_in(tmp_path, pki, still_model):
    """Server-authenticated TLS from the service TOML's [zenoh] table."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    svc = _service(tmp_path, _common_toml(still_model) + f"""
[zenoh]
mode = "peer"
listen.endpoints = ["{ep}"]
scouting.multicast.enabled = false
transport.link.tls.listen_private_key = "{pki / 'vipose-service.key'}"
transport.link.tls.listen_certificate = "{pki / 'vipose-service.pem'}"
""")
    good = _client_file(tmp_path / "client.json5", pki)
    try:
        with _open(ep, good) as rig_s, FakeRig(rig_s, RIG) as rig:
            assert _linked(rig_s, 5)
            wait_for(lambda: svc.registry.known(RIG), 5, "the rig heard over TLS")
            # the common --zenoh-config option: PoseClient from options, and the CLI
            with PoseClient({"connect": [ep], "zenoh_config": good}) as pc:
                rep = pc.init(RIG, OBJ, catalogue=OBJ, position=[0, 0, 0.5],
                              orientation=[0, 0, 0, 1], stamp_ns=rig.now())
                assert rep.ok, rep
                wait_for(lambda: pc.get_pose(RIG, OBJ).status == "tracking", 10,
                         "a tracked pose over TLS", step=0.1)
            assert pose_cli(["get", RIG, OBJ, "--connect", ep, "--zenoh-config", good,
                             "--json", "--timeout", "5"]) == 0
            # every link the service has is TLS on the loopback listener
            links = list(svc.session.info.links())
            assert links and all(str(lk.src) == ep for lk in links), links
            # no CA (zenoh's default roots), another CA, plain TCP on the TLS port
            _refused_clients_get_nothing(tmp_path, pki, ep, port, {
                "tls without the CA": (ep, _client_file(tmp_path / "noca.json5", pki, ca=None)),
                "tls, wrong CA": (ep, _client_file(tmp_path / "evil.json5", pki,
                                                   ca="evil-ca")),
                "plain tcp": (f"tcp/127.0.0.1:{port}", str(tmp_path / "client.json5")),
            })
            assert len(list(svc.session.info.links())) == len(links)
            assert svc.stats.counter("inits_ok") == 1
    finally:
        svc.stop()


# The ACL a deployment would start from: default deny; rigs may feed sensor keys,
# viewers may read poses, operators may read and init / reset. Written from the
# service's side (ingress: what it accepts, egress: what it sends). The service
# lists its rigs (rigs = ["rig0"]) so that its declarations are per rig too.
ACL = {
    "enabled": True,
    "default_permission": "deny",
    "rules": [
        {"id": "sensors-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["put", "declare_queryable", "reply"],
         "key_exprs": ["vipose/rig0/camera/image", "vipose/rig0/camera/info",
                       "vipose/rig0/imu"]},
        {"id": "sensors-out", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber", "query"],
         "key_exprs": ["vipose/rig0/camera/image", "vipose/rig0/camera/info",
                       "vipose/rig0/imu"]},
        {"id": "read-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["query", "declare_subscriber", "liveliness_query",
                      "declare_liveliness_subscriber"],
         "key_exprs": ["vipose/*/objects/*/pose", "vipose/*/objects/*/event",
                       "vipose/*/objects", "vipose/@service/*", "vipose/@service/*/stats"]},
        {"id": "read-out", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_queryable", "reply", "put", "liveliness_token"],
         "key_exprs": ["vipose/*/objects/*/pose", "vipose/*/objects/*/event",
                       "vipose/*/objects", "vipose/@service/*", "vipose/@service/*/stats"]},
        {"id": "control-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"],
         "key_exprs": ["vipose/*/objects/*/init", "vipose/*/objects/*/reset",
                       "vipose/*/objects/*/remove"]},
        {"id": "control-out", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_queryable", "reply"],
         "key_exprs": ["vipose/*/objects/*/init", "vipose/*/objects/*/reset",
                       "vipose/*/objects/*/remove"]},
    ],
    "subjects": [
        {"id": "rigs", "cert_common_names": ["rig0"]},
        {"id": "viewers", "cert_common_names": ["viewer"]},
        {"id": "operators", "cert_common_names": ["operator"]},
    ],
    "policies": [
        {"rules": ["sensors-in", "sensors-out"], "subjects": ["rigs"]},
        {"rules": ["read-in", "read-out"], "subjects": ["viewers", "operators"]},
        {"rules": ["control-in", "control-out"], "subjects": ["operators"]},
    ],
}


def test_mtls_and_access_control_by_certificate_name(tmp_path, pki, still_model):
    """mTLS + ACL from a zenoh JSON5 file named by the TOML's zenoh.config_file."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    (tmp_path / "zenoh-service.json5").write_text("// the service's zenoh config\n" + json.dumps({
        "mode": "peer",
        "listen": {"endpoints": [ep]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(pki / "ca.pem"),
            "listen_private_key": str(pki / "vipose-service.key"),
            "listen_certificate": str(pki / "vipose-service.pem"),
            "enable_mtls": True}}},
        "access_control": ACL}, indent=2))
    svc = _service(tmp_path, _common_toml(still_model, 'rigs = ["rig0"]') + """
[zenoh]
config_file = "zenoh-service.json5"
""")
    cfg = {n: _client_file(tmp_path / f"{n}.json5", pki, cert=n)
           for n in ("rig0", "operator", "viewer", "stranger", "mallory")}
    try:
        with _open(ep, cfg["rig0"]) as rig_s, FakeRig(rig_s, RIG) as rig:
            assert _linked(rig_s, 5)
            wait_for(lambda: svc.stats.counter(f"frames_in--{RIG}") > 0, 5, "rig0's frames")
            with PoseClient({"connect": [ep], "zenoh_config": cfg["operator"]}) as op:
                rep = op.init(RIG, OBJ, catalogue=OBJ, position=[0, 0, 0.5],
                              orientation=[0, 0, 0, 1], stamp_ns=rig.now())
                assert rep.ok, rep
                wait_for(lambda: op.get_pose(RIG, OBJ).status == "tracking", 10,
                         "a tracked pose", step=0.1)
                assert op.reset(RIG, OBJ, position=[0, 0.01, 0.5], orientation=[0, 0, 0, 1],
                                stamp_ns=rig.now()).ok
                wait_for(lambda: abs(op.get_pose(RIG, OBJ).position[1] - 0.01) < 1e-6, 5,
                         "the reset pose", step=0.1)
                before = op.get_pose(RIG, OBJ)
            ids = {lk.auth_identifier for lk in svc.session.info.links()}
            assert {"rig0"} <= ids, ids  # the certificate's CN is the link's identity

            # a viewer reads, and nothing more
            with _open(ep, cfg["viewer"]) as vs, PoseClient(vs, timeout=1.0) as viewer:
                assert _linked(vs, 5)
                assert viewer.get_pose(RIG, OBJ).status == "tracking"
                assert [o.object for o in viewer.list_objects(RIG).objects] == [OBJ]
                poses = Collector()
                vs.declare_subscriber(pose_key(RIG, OBJ), poses)
                wait_for(lambda: len(poses.messages()) >= 2, 5, "streamed poses to a viewer")
                with pytest.raises(NoServiceError):
                    viewer.init(RIG, OBJ, catalogue=OBJ, position=[0.1, 0, 0.4],
                                orientation=[0, 0, 0, 1], timeout=1.0)
                with pytest.raises(NoServiceError):
                    viewer.reset(RIG, OBJ, position=[0.1, 0, 0.4], orientation=[0, 0, 0, 1])
                # a raw query ignoring matching gets nothing either
                assert list(vs.get(init_key(RIG, OBJ), timeout=0.5)) == []
                assert list(vs.get(reset_key(RIG, OBJ), timeout=0.5)) == []
                # nor can it feed frames into the rig's stream
                for _ in range(5):
                    vs.put(camera_image_key(RIG), b"\x00not a frame")

            # a certificate from the right CA whose CN no rule names: linked, nothing else
            with _open(ep, cfg["stranger"]) as ss, PoseClient(ss, timeout=1.0) as stranger:
                assert _linked(ss, 5)
                for call in (lambda: stranger.get_pose(RIG, OBJ),
                             lambda: stranger.list_objects(RIG),
                             lambda: stranger.init(RIG, OBJ, catalogue=OBJ,
                                                   position=[0.1, 0, 0.4],
                                                   orientation=[0, 0, 0, 1], timeout=1.0),
                             lambda: stranger.reset(RIG, OBJ, position=[0.1, 0, 0.4],
                                                    orientation=[0, 0, 0, 1])):
                    with pytest.raises(NoServiceError):
                        call()
                assert list(ss.get(pose_key(RIG, OBJ), timeout=0.5)) == []
                assert list(ss.get("vipose/**", timeout=0.5)) == []

            # no client certificate, or one from another CA: no link at all
            _refused_clients_get_nothing(tmp_path, pki, ep, port, {
                "CA but no certificate": (ep, _client_file(tmp_path / "nocert.json5", pki)),
                "certificate of another CA": (ep, cfg["mallory"]),
                "plain tcp": (f"tcp/127.0.0.1:{port}", cfg["viewer"]),
            })

            c = svc.stats.counters()
            assert c["inits_ok"] == 1 and c["resets_ok"] == 1, c
            assert c.get("inits_refused", 0) == 0 and c.get(f"frames_dropped_decode--{RIG}",
                                                              0) == 0, c
            with PoseClient({"connect": [ep], "zenoh_config": cfg["operator"]}) as op:
                after = op.get_pose(RIG, OBJ)
            assert after.status == "tracking"
            assert list(after.position) == pytest.approx(list(before.position), abs=1e-6)
    finally:
        svc.stop()


def _toml_value(v) -> str:
    """A TOML inline value of str / bool / list / dict data (enough for an ACL)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"


def test_tls_with_user_password_and_access_control_by_username(tmp_path, pki, still_model):
    """usrpwd authentication over TLS, ACL subjects by username, all in the TOML."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    users = tmp_path / "users.txt"
    users.write_text("rig0:rig-secret\noperator:op-secret\nviewer:view-secret\n")
    users.chmod(0o600)
    acl = json.loads(json.dumps(ACL))
    for subject in acl["subjects"]:  # the same roles, by user name this time
        subject["usernames"] = subject.pop("cert_common_names")
    acl_toml = "\n".join(f"{k} = {_toml_value(v)}" for k, v in acl.items())
    svc = _service(tmp_path, _common_toml(still_model, 'rigs = ["rig0"]') + f"""
[zenoh]
listen.endpoints = ["{ep}"]
scouting.multicast.enabled = false
transport.link.tls.listen_private_key = "{pki / 'vipose-service.key'}"
transport.link.tls.listen_certificate = "{pki / 'vipose-service.pem'}"
transport.auth.usrpwd.dictionary_file = "{users}"
[zenoh.access_control]
{acl_toml}
""")

    def user_file(name: str, user: str | None, password: str | None) -> str:
        path = Path(_client_file(tmp_path / f"{name}.json5", pki))
        conf = json.loads(path.read_text().split("\n", 1)[1])
        if user is not None:
            conf["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
        path.write_text(json.dumps(conf))
        return str(path)

    try:
        with _open(ep, user_file("rig", "rig0", "rig-secret")) as rig_s, \
                FakeRig(rig_s, RIG) as rig:
            assert _linked(rig_s, 5)
            wait_for(lambda: svc.stats.counter(f"frames_in--{RIG}") > 0, 5, "rig0's frames")
            op_file = user_file("op", "operator", "op-secret")
            with PoseClient({"connect": [ep], "zenoh_config": op_file}) as op:
                assert op.init(RIG, OBJ, catalogue=OBJ, position=[0, 0, 0.5],
                               orientation=[0, 0, 0, 1], stamp_ns=rig.now()).ok
                wait_for(lambda: op.get_pose(RIG, OBJ).status == "tracking", 10,
                         "a tracked pose", step=0.1)
            with _open(ep, user_file("view", "viewer", "view-secret")) as vs, \
                    PoseClient(vs, timeout=1.0) as viewer:
                assert _linked(vs, 5)
                assert viewer.get_pose(RIG, OBJ).status == "tracking"
                with pytest.raises(NoServiceError):
                    viewer.init(RIG, OBJ, catalogue=OBJ, position=[0.1, 0, 0.4],
                                orientation=[0, 0, 0, 1], timeout=1.0)
                with pytest.raises(NoServiceError):
                    viewer.reset(RIG, OBJ, position=[0.1, 0, 0.4], orientation=[0, 0, 0, 1])
            _refused_clients_get_nothing(tmp_path, pki, ep, port, {
                "no credentials": (ep, user_file("anon", None, None)),
                "wrong password": (ep, user_file("badpw", "operator", "guess")),
                "unknown user": (ep, user_file("nobody", "nobody", "op-secret")),
            })
            c = svc.stats.counters()
            assert c["inits_ok"] == 1 and c.get("resets_ok", 0) == 0, c
    finally:
        svc.stop()
