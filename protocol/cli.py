"""``vipose-protocol``: the wire contract for developers of other languages.

- ``schemas --out DIR``: one JSON Schema (draft 2020-12) per message type,
  ``DIR/vipose.<Type>.json``, the same text as the MCAP channel schemas.
- ``decode [FILE]``: check one payload (a file, or stdin) the way the service
  does and print its JSON view (bins as base64); exit 2 with the field, what was
  expected and what came, if it is not valid. Test your own encoder with it.
- ``example``: the worked example of docs/protocol.md, as an annotated hex dump.

Exit codes: 0 ok, 2 bad arguments or an invalid payload.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .codec import MESSAGE_REGISTRY, decode, encode
from .errors import ProtocolError
from .messages import ObjectPose
from .schemas import json_view, schema_json, schema_name

__all__ = ["WORKED_EXAMPLE", "hexdump", "main", "write_schemas"]

WORKED_EXAMPLE = ObjectPose(
    rig="rig0",
    object="mug",
    stamp_ns=1_000_000_000,
    frame_id="cam",
    position=np.array([0.0, 0.0, 0.5]),
    orientation=np.array([0.0, 0.0, 0.0, 1.0]),
    status="tracking",
    confidence=0.5,
)
"""The message whose bytes docs/protocol.md walks through."""


def hexdump(data: bytes, width: int = 16) -> str:
    """``data`` as lines of ``OFFSET  HEX BYTES`` (offset in hex, ``width`` bytes a line)."""
    return "\n".join(
        f"{i:04x}  " + " ".join(f"{b:02x}" for b in data[i : i + width])
        for i in range(0, len(data), width)
    )


def write_schemas(out: Path) -> list[Path]:
    """Write ``out/vipose.<Type>.json`` for every message type; the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for cls in MESSAGE_REGISTRY.values():
        path = out / f"{schema_name(cls)}.json"
        path.write_text(json.dumps(json.loads(schema_json(cls)), indent=2) + "\n")
        paths.append(path)
    return paths


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vipose-protocol",
        description=__doc__.split("\n\n")[0],
        epilog="examples:\n  vipose-protocol schemas --out schemas/\n"
        "  vipose-protocol decode pose.bin\n  vipose-protocol example\n\n"
        "exit codes: 0 ok, 2 bad arguments or an invalid payload",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("schemas", help="write every message type's JSON Schema to a folder")
    s.add_argument("--out", type=Path, required=True, metavar="DIR")
    d = sub.add_parser("decode", help="validate one payload and print its JSON view")
    d.add_argument("file", nargs="?", default="-", help="payload file ('-' = stdin, default)")
    sub.add_parser("example", help="the worked byte-level example of docs/protocol.md")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "schemas":
        for path in write_schemas(args.out):
            print(path)
        return 0
    if args.command == "decode":
        data = sys.stdin.buffer.read() if args.file == "-" else Path(args.file).read_bytes()
        try:
            msg = decode(data)
        except ProtocolError as e:
            print(f"vipose-protocol: invalid payload: {e}", file=sys.stderr)
            return 2
        print(json.dumps(json_view(msg), indent=1))
        return 0
    data = encode(WORKED_EXAMPLE)
    print(f"{WORKED_EXAMPLE!r}\n{len(data)} bytes:\n{hexdump(data)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
