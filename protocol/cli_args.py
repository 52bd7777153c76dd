"""Argument types and options shared by every vipose command.

The number types (argparse ``type=`` callables) raise ``argparse.ArgumentTypeError``
with a message saying what was expected, so all commands word a bad number the
same way.

``--json [OUT]`` (:func:`add_json_option`) is the one machine-readable output
option of every command: OUT a file, ``-`` or nothing for stdout.
:func:`write_json` writes a command's one JSON document there;
:func:`append_json_line` one line of a stream (``vipose-pose watch``: JSON lines).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "JSON_STDOUT",
    "add_json_option",
    "append_json_line",
    "int_in",
    "non_negative",
    "positive",
    "write_json",
]

JSON_STDOUT = "-"
"""The ``--json`` value meaning stdout (also what a bare ``--json`` gives)."""


def _converter(kind: type, ok: Callable[[Any], bool], want: str) -> Callable[[str], Any]:
    noun = "an integer" if kind is int else "a number"

    def convert(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return value

    convert.__name__ = kind.__name__  # argparse names the type in its messages
    return convert


def positive(kind: type = float) -> Callable[[str], Any]:
    """A finite number (``float`` or ``int``) > 0."""
    return _converter(kind, lambda v: v > 0 and math.isfinite(v), "a finite value > 0")


def non_negative(kind: type = float) -> Callable[[str], Any]:
    """A finite number (``float`` or ``int``) >= 0."""
    return _converter(kind, lambda v: v >= 0 and math.isfinite(v), "a finite value >= 0")


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An integer in ``[lo, hi]``."""
    return _converter(int, lambda v: lo <= v <= hi, f"an integer in {lo}..{hi}")


def add_json_option(parser: argparse.ArgumentParser | Any, what: str = "the results") -> None:
    """Add ``--json [OUT]``: ``args.json`` is None (off), ``"-"`` (stdout) or a path.

    Bare ``--json`` means stdout; put it after the positional arguments (or write
    ``--json=-``), since a word right after it is taken as OUT.
    """
    parser.add_argument("--json", nargs="?", const=JSON_STDOUT, default=None, metavar="OUT",
                        help=f"write {what} as JSON to OUT ('-' or no OUT: stdout)")


def write_json(obj: Any, target: str | None, *, indent: int | None = 2) -> None:
    """Write ``obj`` as one JSON document to ``target`` (None: nothing; ``"-"``: stdout;
    a path: the file, replaced, its folder made)."""
    if target is None:
        return
    text = json.dumps(obj, indent=indent)
    if target == JSON_STDOUT:
        print(text, flush=True)
        return
    path = Path(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n", encoding="utf-8")


def append_json_line(obj: Any, target: str | None) -> None:
    """One compact JSON line to ``target`` (None: nothing; ``"-"``: stdout; a path:
    appended to the file)."""
    if target is None:
        return
    line = json.dumps(obj)
    if target == JSON_STDOUT:
        print(line, flush=True)
        return
    with open(target, "a", encoding="utf-8") as fh:
        fh.write(line + "\n")
