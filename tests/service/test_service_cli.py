"""The vipose-service command: SIGTERM / SIGINT stop it within 2 s with exit code 0; config;
a router that is down at start is reached once it comes up."""

from __future__ import annotations

import json
import signal
import time

import pytest
import tomllib
import zenoh

from tests.support.service import (
    client,
    endpoint,
    get,
    running,
    service_config,
    start_cli,
    wait_for,
)
from vipose.service.node.cli import main
from vipose.service.node.config import DEFAULT_CONFIG_TOML, ServiceConfig, parse_config

pytestmark = [pytest.mark.timeout(60)]


@pytest.mark.zenoh
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["TERM", "INT"])
def test_signal_stops_within_2s_with_code_0(tmp_path, still_model, signum):
    ep = endpoint()
    proc, lines = start_cli(["--listen", ep, "--instance", "clitest", "--state-dir",
                          str(tmp_path / "state"), "--model", str(still_model)])
    try:
        wait_for(lambda: any(" ready: " in ln for ln in lines) or proc.poll() is not None, 40,
                 "the service ready", step=0.05)
        assert proc.poll() is None, "".join(lines)
        with client(ep) as s:
            tokens = list(s.liveliness().get("vipose/@service/*", timeout=2))
            assert [str(t.ok.key_expr) for t in tokens] == ["vipose/@service/clitest"]
            stats = get(s, "vipose/@service/clitest/stats")
            assert stats and stats[0][0]
        t = time.monotonic()
        proc.send_signal(signum)
        rc = proc.wait(10)
        elapsed = time.monotonic() - t
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, "".join(lines)
    assert elapsed < 2.0, f"took {elapsed:.2f} s"
    assert any("stopped" in ln for ln in lines)


def test_config_subcommand_prints_the_defaults(capsys, tmp_path):
    assert main(["config"]) == 0
    out = capsys.readouterr().out
    assert out == DEFAULT_CONFIG_TOML
    assert parse_config(tomllib.loads(out)) == ServiceConfig()
    bad = tmp_path / "bad.toml"
    bad.write_text("[limits]\nmax_rigs = 0\n")
    assert main(["config", "--check", str(bad)]) == 2
    assert "limits.max_rigs" in capsys.readouterr().err
    assert main(["start", "--config", str(bad)]) == 2
    assert "limits.max_rigs" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text('rigs = ["drone1"]\n[zenoh]\nscouting.multicast.enabled = false\n')
    assert main(["config", "--check", str(good)]) == 0


@pytest.mark.zenoh
def test_router_down_at_start_is_retried(tmp_path, still_model):
    """--connect to a router that is not up yet: the service starts anyway (it answers
    on its own endpoint while the router is down) and links once the router comes
    up (zenoh retries in the background)."""
    router_ep = endpoint()
    cfg = service_config(tmp_path, still_model)
    with running(cfg, connect=router_ep) as (svc, ep):
        with client(ep) as s:  # started and serving, no router yet
            stats = get(s, "vipose/@service/svc/stats")
            assert stats and stats[0][0], stats
        time.sleep(0.5)  # a retry or more against the absent router
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([router_ep]))
        router = zenoh.open(conf)
        try:
            with client(router_ep) as s:
                def answered() -> bool:
                    return bool(get(s, "vipose/@service/svc/stats", timeout=0.5))

                wait_for(answered, 15, "the service reachable through the router", step=0.2)
        finally:
            router.close()


def test_the_documented_config_is_the_default_one():
    """docs/service.md's TOML block says the same keys and values as the defaults."""
    import re
    from pathlib import Path

    from vipose.service.node.config import tomllib

    doc = (Path(__file__).resolve().parents[2] / "docs" / "service.md").read_text()
    block = re.search(r"```toml\n(.*?)```", doc, re.S)
    assert block, "docs/service.md has no toml block"
    assert tomllib.loads(block.group(1)) == tomllib.loads(DEFAULT_CONFIG_TOML)
