"""Client-side tokens (docs/security.md, "Rig and control tokens"): token files,
the environment, and the CLIs' --token-file (never a token on the command line)."""

from __future__ import annotations

import pytest

from vipose.clients.pose_cli import build_parser as pose_parser
from vipose.clients.publish_cli import build_parser as publish_parser
from vipose.clients.tokens import (
    CONTROL_TOKEN_ENV,
    RIG_TOKEN_ENV,
    read_token_file,
    token_from_args,
)
from vipose.protocol import ProtocolError
from vipose.protocol.keys import attachment_token, token_attachment

TOKEN = "rig-token-0123456789abcdef"


def test_token_file_env_and_attachment(tmp_path, monkeypatch):
    f = tmp_path / "rig.token"
    f.write_text(f"# the rig's token\n\n  {TOKEN}  \nignored\n")
    assert read_token_file(f) == TOKEN
    for text in ("", "# only a comment\n", "two words\n"):
        f.write_text(text)
        with pytest.raises(ProtocolError) as err:
            read_token_file(f)
        assert "two words" not in str(err.value)  # a bad token is never echoed
    with pytest.raises(ProtocolError, match="cannot read"):
        read_token_file(tmp_path / "missing")
    monkeypatch.delenv(RIG_TOKEN_ENV, raising=False)
    assert token_from_args(None, RIG_TOKEN_ENV) is None
    monkeypatch.setenv(RIG_TOKEN_ENV, TOKEN)
    assert token_from_args(None, RIG_TOKEN_ENV) == TOKEN
    f.write_text("file-token-0123456789\n")
    assert token_from_args(str(f), RIG_TOKEN_ENV) == "file-token-0123456789"  # file first
    assert attachment_token(token_attachment(TOKEN)) == TOKEN.encode()
    assert attachment_token(b"vipose-service=svc") is None
    assert attachment_token(None) is None and attachment_token(b"vipose-token=") is None


def test_clis_take_token_files_not_tokens(tmp_path):
    a = publish_parser().parse_args(["rig0", "--video", "v.mp4", "--token-file", "f"])
    assert a.token_file == "f"
    for cmd in ("init", "reset", "remove"):
        extra = {"init": ["--catalogue", "box", "--pose", *"0 0 1 0 0 0 1".split()],
                 "reset": ["--pose", *"0 0 1 0 0 0 1".split()], "remove": []}[cmd]
        a = pose_parser().parse_args([cmd, "rig0", "box", *extra, "--token-file", "t"])
        assert a.token_file == "t"
    with pytest.raises(SystemExit):  # read-only commands send no token
        pose_parser().parse_args(["get", "rig0", "box", "--token-file", "t"])
    for flag in ("--token", "--control-token"):
        with pytest.raises(SystemExit):
            pose_parser().parse_args(["reset", "rig0", "box", "--pose", *"0 0 1 0 0 0 1".split(),
                                      flag, TOKEN])


def test_replay_cli_refuses_a_bad_token_file(tmp_path, capsys, monkeypatch):
    replay_cli = pytest.importorskip("vipose.replay.replay_cli")
    rec = tmp_path / "x.mcap"
    rec.write_bytes(b"")
    bad = tmp_path / "bad.token"
    bad.write_text("has a space\n")
    monkeypatch.delenv(CONTROL_TOKEN_ENV, raising=False)
    assert replay_cli.main([str(rec), "--token-file", str(bad)]) == 2
    assert "has a space" not in capsys.readouterr().err
