"""Common Zenoh options: parsing, config overrides, and real sessions on loopback."""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
from pathlib import Path

import pytest

from vipose.protocol import ProtocolError
from vipose.protocol import session_options as so


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="cmd")
    so.add_zenoh_arguments(parser)
    return parser.parse_args(list(argv))


def test_defaults() -> None:
    args = parse()
    opts = so.zenoh_options(args)
    assert opts == so.ZenohOptions()
    assert opts.prefix == "vipose" and opts.effective_mode == "peer"
    # Nothing given: zenoh's defaults (multicast scouting on) in peer mode.
    assert so.zenoh_config_overrides(opts) == {"mode": "peer"}
    assert json.loads(so.zenoh_config_json(args)) == {"mode": "peer"}


def test_endpoints_turn_multicast_off() -> None:
    args = parse(
        "--connect", "tcp/127.0.0.1:7447", "--connect", "tcp/10.0.0.2:7447",
        "--listen", "tcp/127.0.0.1:7448", "--prefix", "lab/vipose",
    )
    path, overrides = so.zenoh_config_plan(args)
    assert path is None
    assert overrides == {
        "mode": "peer",
        "connect/endpoints": ["tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447"],
        "listen/endpoints": ["tcp/127.0.0.1:7448"],
        "scouting/multicast/enabled": False,
    }
    assert so.zenoh_options(args).prefix == "lab/vipose"
    assert json.loads(so.zenoh_config_json(args)) == {
        "mode": "peer",
        "connect": {"endpoints": ["tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447"]},
        "listen": {"endpoints": ["tcp/127.0.0.1:7448"]},
        "scouting": {"multicast": {"enabled": False}},
    }


def test_client_mode_keeps_retrying() -> None:
    overrides = so.zenoh_config_overrides(so.zenoh_options(parse("--mode", "client")))
    assert overrides["mode"] == "client"
    assert overrides["connect/timeout_ms"] == -1
    assert overrides["connect/exit_on_failure"] is False
    router = so.zenoh_config_overrides(so.zenoh_options(parse("--mode", "router")))
    assert "connect/timeout_ms" not in router


def test_config_file_is_the_base(tmp_path: Path) -> None:
    cfg = tmp_path / "z.json"
    cfg.write_text(json.dumps({"mode": "client", "scouting": {"delay": 100}, "x": 1}))
    args = parse("--zenoh-config", str(cfg), "--listen", "tcp/127.0.0.1:9000")
    path, overrides = so.zenoh_config_plan(args)
    assert path == str(cfg)
    # No --mode: the file's mode stands, and so do its connect settings.
    assert "mode" not in overrides and "connect/timeout_ms" not in overrides
    merged = json.loads(so.zenoh_config_json(args))
    assert merged == {
        "mode": "client",
        "scouting": {"delay": 100, "multicast": {"enabled": False}},
        "x": 1,
        "listen": {"endpoints": ["tcp/127.0.0.1:9000"]},
    }
    assert so.zenoh_options(args).effective_mode is None
    explicit = json.loads(so.zenoh_config_json(parse("--zenoh-config", str(cfg), "--mode", "peer")))
    assert explicit["mode"] == "peer"


def test_json5_file_goes_to_zenoh_not_to_json(tmp_path: Path) -> None:
    cfg = tmp_path / "z.json5"
    cfg.write_text('{ mode: "peer", // a comment\n }')
    args = parse("--zenoh-config", str(cfg))
    with pytest.raises(ProtocolError, match="not plain JSON"):
        so.zenoh_config_json(args)
    assert so.zenoh_config_plan(args) == (str(cfg), {})
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(ProtocolError, match="JSON object"):
        so.zenoh_config_json(parse("--zenoh-config", str(tmp_path / "list.json")))


@pytest.mark.parametrize(
    "argv",
    [
        ["--connect", "127.0.0.1:7447"],
        ["--connect", ""],
        ["--listen", "tcp/"],
        ["--listen", "tcp/a b:1"],
        ["--prefix", "a//b"],
        ["--prefix", "*"],
        ["--mode", "broker"],
    ],
)
def test_bad_arguments_exit_with_a_usage_error(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        parse(*argv)
    assert info.value.code == 2
    assert "expected" in capsys.readouterr().err or argv[0] == "--mode"


def test_endpoint_protocols() -> None:
    args = parse("--listen", "unixsock-stream//tmp/z.sock", "--connect", "udp/[::1]:7447")
    assert so.zenoh_options(args).listen == ("unixsock-stream//tmp/z.sock",)


def test_values_from_a_mapping_and_validation() -> None:
    opts = so.zenoh_options({"connect": ["tcp/127.0.0.1:1"], "mode": "client"})
    assert opts.connect == ("tcp/127.0.0.1:1",) and opts.mode == "client"
    assert so.zenoh_options(opts) is opts
    with pytest.raises(ProtocolError, match="mode"):
        so.ZenohOptions(mode="broker")
    with pytest.raises(ProtocolError, match="connect"):
        so.ZenohOptions(connect="tcp/127.0.0.1:1")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="prefix"):
        so.ZenohOptions(prefix="")
    with pytest.raises(ProtocolError, match="args"):
        so.zenoh_options(["--mode", "peer"])  # type: ignore[arg-type]


def test_group_is_titled_zenoh() -> None:
    parser = argparse.ArgumentParser()
    group = so.add_zenoh_arguments(parser)
    assert group.title == "zenoh"
    assert "--zenoh-config" in parser.format_help()


# --- with zenoh -----------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_make_zenoh_config_builds_a_real_config(tmp_path: Path) -> None:
    zenoh = pytest.importorskip("zenoh")
    cfg = tmp_path / "z.json5"
    cfg.write_text('{ // JSON5, read by zenoh itself\n  scouting: { delay: 123 },\n}\n')
    args = parse("--zenoh-config", str(cfg), "--mode", "client", "--connect", "tcp/127.0.0.1:1")
    conf = so.make_zenoh_config(args, zenoh.Config)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/delay")) == 123
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("connect/timeout_ms")) == -1
    # The one-text form is accepted by zenoh too.
    text = so.zenoh_config_json(parse("--mode", "client", "--connect", "tcp/127.0.0.1:1"))
    assert json.loads(zenoh.Config.from_json5(text).get_json("connect/exit_on_failure")) is False


def _exchange(zenoh, pub_session, sub_session, key: str) -> list[bytes]:
    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample) -> None:
        got.append(sample.payload.to_bytes())
        arrived.set()

    sub_session.declare_subscriber(key, on_sample)
    deadline = time.monotonic() + 10
    # Retry the put until the subscription has propagated to the publisher's side.
    while not arrived.is_set() and time.monotonic() < deadline:
        pub_session.put(key, b"hello")
        arrived.wait(0.05)
    return got


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_two_peers_exchange_a_message_on_loopback() -> None:
    zenoh = pytest.importorskip("zenoh")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    listener = zenoh.open(so.make_zenoh_config(parse("--listen", endpoint), zenoh.Config))
    try:
        connector = zenoh.open(so.make_zenoh_config(parse("--connect", endpoint), zenoh.Config))
        try:
            got = _exchange(zenoh, connector, listener, "vipose/test/imu")
            assert got and got[0] == b"hello"
            got = _exchange(zenoh, listener, connector, "vipose/test/camera/image")
            assert got and got[0] == b"hello"
        finally:
            connector.close()
    finally:
        listener.close()


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_client_waits_for_a_router_that_starts_later() -> None:
    zenoh = pytest.importorskip("zenoh")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    client_conf = so.make_zenoh_config(
        parse("--mode", "client", "--connect", endpoint), zenoh.Config
    )
    opened: list[object] = []
    thread = threading.Thread(target=lambda: opened.append(zenoh.open(client_conf)), daemon=True)
    thread.start()
    time.sleep(0.5)
    assert not opened, "zenoh.open returned although no router was there"
    router = zenoh.open(
        so.make_zenoh_config(parse("--mode", "router", "--listen", endpoint), zenoh.Config)
    )
    try:
        thread.join(20)
        assert opened, "the client never connected to the router"
        client = opened[0]
        try:
            got = _exchange(zenoh, client, router, "vipose/r1/imu")
            assert got == [b"hello"] or got[:1] == [b"hello"]
        finally:
            client.close()  # type: ignore[attr-defined]
    finally:
        router.close()
