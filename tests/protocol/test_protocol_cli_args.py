"""The shared argparse number types."""

import argparse

import pytest

from vipose.protocol.cli_args import int_in, non_negative, positive


def test_positive_non_negative_int_in():
    assert positive(float)("2.5") == 2.5 and positive(int)("3") == 3
    assert non_negative(float)("0") == 0.0
    assert int_in(0, 65535)("65535") == 65535
    for conv, bad in ((positive(float), "0"), (positive(float), "inf"), (positive(float), "nan"),
                      (positive(int), "1.5"), (non_negative(float), "-1"),
                      (int_in(1, 100), "101"), (int_in(1, 100), "x")):
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            conv(bad)


def test_argparse_reports_the_message():
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=positive(int))
    with pytest.raises(SystemExit):
        p.parse_args(["--n", "0"])
    assert p.parse_args(["--n", "4"]).n == 4


def test_json_option_forms():
    from vipose.protocol.cli_args import add_json_option

    p = argparse.ArgumentParser()
    p.add_argument("rig")
    add_json_option(p)
    assert p.parse_args(["r"]).json is None
    assert p.parse_args(["r", "--json"]).json == "-"
    assert p.parse_args(["r", "--json", "-"]).json == "-"
    assert p.parse_args(["r", "--json", "out.json"]).json == "out.json"
    assert p.parse_args(["--json=-", "r"]).json == "-"


def test_write_json_and_json_lines(tmp_path, capsys):
    import json

    from vipose.protocol.cli_args import append_json_line, write_json

    write_json({"a": 1}, None)
    append_json_line({"a": 1}, None)
    assert capsys.readouterr().out == ""
    write_json({"a": [1, 2]}, "-", indent=None)
    append_json_line({"b": 2}, "-")
    assert capsys.readouterr().out == '{"a": [1, 2]}\n{"b": 2}\n'
    out = tmp_path / "deep" / "r.json"
    write_json({"a": 1}, str(out))
    assert json.loads(out.read_text()) == {"a": 1}
    lines = tmp_path / "poses.jsonl"
    for i in range(2):
        append_json_line({"i": i}, str(lines))
    assert [json.loads(x) for x in lines.read_text().splitlines()] == [{"i": 0}, {"i": 1}]


def test_every_command_takes_the_one_json_option():
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    own = []
    for part in ("clients", "replay", "service", "protocol"):
        for path in sorted((repo / part).rglob("*.py")):
            rel = str(path.relative_to(repo))
            if rel == "protocol/cli_args.py":
                continue
            if 'add_argument("--json"' in path.read_text():
                own.append(rel)
    assert not own, f"use vipose.protocol.cli_args.add_json_option in {own}"
