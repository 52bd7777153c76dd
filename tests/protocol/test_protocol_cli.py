"""vipose-protocol (schemas, decode, example) and docs/protocol.md against the code."""

from __future__ import annotations

import dataclasses
import io
import json
import re
import sys
from pathlib import Path

import msgpack
import pytest

from tests.support.protocol import examples
from vipose.protocol import encode
from vipose.protocol import messages as m
from vipose.protocol.cli import WORKED_EXAMPLE, hexdump, main
from vipose.protocol.codec import SCHEMA_VERSION
from vipose.protocol.schemas import message_schema

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def test_hexdump_by_hand() -> None:
    assert hexdump(b"") == ""
    assert hexdump(bytes(range(18)), width=8) == (
        "0000  00 01 02 03 04 05 06 07\n0008  08 09 0a 0b 0c 0d 0e 0f\n0010  10 11")


def test_schemas_writes_one_file_per_type(tmp_path, capsys) -> None:
    assert main(["schemas", "--out", str(tmp_path / "s")]) == 0
    files = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert files == sorted(f"vipose.{c.__name__}.json" for c in m.MESSAGE_TYPES)
    for cls in m.MESSAGE_TYPES:
        text = (tmp_path / "s" / f"vipose.{cls.__name__}.json").read_text()
        assert json.loads(text) == message_schema(cls)
    assert len(capsys.readouterr().out.splitlines()) == len(m.MESSAGE_TYPES)


def test_decode_a_good_and_a_bad_payload(tmp_path, capsys, monkeypatch) -> None:
    good = tmp_path / "pose.bin"
    good.write_bytes(encode(examples()[m.ObjectPose]))
    assert main(["decode", str(good)]) == 0
    view = json.loads(capsys.readouterr().out)
    assert view["type"] == "ObjectPose" and view["v"] == SCHEMA_VERSION
    body = msgpack.unpackb(good.read_bytes())
    body["position"]["dtype"] = "<f4"
    bad = msgpack.packb(body, use_bin_type=True)
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(bad)))
    assert main(["decode"]) == 2
    assert "ObjectPose.position.dtype: expected dtype '<f8'" in capsys.readouterr().err


def test_the_worked_example_in_the_docs_is_the_encoders(capsys) -> None:
    data = encode(WORKED_EXAMPLE)
    text = DOC.read_text()
    block = text.split("<!-- worked-example -->\n```\n", 1)[1].split("\n```", 1)[0]
    assert block == hexdump(data)
    assert f"{len(data)} bytes" in text
    assert main(["example"]) == 0
    assert hexdump(data) in capsys.readouterr().out


def _section(text: str, name: str) -> str:
    match = re.search(rf"^### {name}\b.*?(?=^### |^## )", text, re.S | re.M)
    assert match, f"docs/protocol.md has no '### {name}' section"
    return match.group(0)


@pytest.mark.parametrize("cls", [*m.MESSAGE_TYPES, m.ObjectStatus], ids=lambda c: c.__name__)
def test_the_docs_describe_every_field(cls: type) -> None:
    text = DOC.read_text()
    section = _section(text, "ObjectList" if cls is m.ObjectStatus else cls.__name__)
    for f in dataclasses.fields(cls):
        assert f"`{f.name}`" in section, (
            f"docs/protocol.md: document {cls.__name__}.{f.name} (wire type, default, meaning)")


def test_the_docs_state_the_version_and_limits() -> None:
    text = DOC.read_text()
    assert f"`v` is **{SCHEMA_VERSION}**" in text
    assert f"{m.QUATERNION_TOLERANCE:g}" in text
    for dtype in ("<f8", "<i8"):
        assert f"`{dtype}`" in text
