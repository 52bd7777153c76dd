"""A tiny reader for the simple YAML files camera calibrations come in.

Why not PyYAML: it is not a dependency of the base install (protocol + clients:
eclipse-zenoh, msgpack, numpy), and the files a rig's calibration comes in use
a small, regular part of YAML. This reader covers that part and refuses the
rest with a clear :class:`YamlLiteError` rather than guessing:

- block mappings (``key: value``, nested by indentation) and block sequences
  (``- item``, also at the same indentation as their key, as Kalibr writes them;
  ``- key: value`` items start a mapping);
- flow sequences and mappings (``[1, 2, 3]``, ``[[1, 0], [0, 1]]``,
  ``{rows: 3, cols: 3}``), which may span several lines (EuRoC's
  ``data: [..., \\n ...]``);
- scalars: integers, floats (``1.7e-05``, ``.inf``, ``.nan``), ``true``/``false``,
  ``null``/``~``, single- or double-quoted strings, plain strings;
- ``# comments``, ``%YAML`` directives, ``---`` / ``...`` document markers, and
  tags such as OpenCV's ``!!opencv-matrix`` (ignored: the mapping under it is read).

Not supported (raise :class:`YamlLiteError`): anchors and aliases, multi-line
strings (``|``, ``>``), complex keys, several documents.

Files it reads: ROS ``camera_info`` YAML (camera_calibration's output), Kalibr
camchain YAML, EuRoC's ``sensor.yaml``; any YAML that is also JSON.
"""

from __future__ import annotations

import math
import re
from typing import Any

__all__ = ["YamlLiteError", "loads"]


class YamlLiteError(ValueError):
    """The text is not in the YAML subset :func:`loads` reads; says where and why."""


_INT_RE = re.compile(r"[-+]?(0|[1-9][0-9_]*)")
_FLOAT_RE = re.compile(r"[-+]?(\d[\d_]*\.?\d*|\.\d+)([eE][-+]?\d+)?")
_SPECIAL = {
    "true": True, "True": True, "TRUE": True,
    "false": False, "False": False, "FALSE": False,
    "null": None, "Null": None, "NULL": None, "~": None, "": None,
    ".inf": math.inf, "+.inf": math.inf, "-.inf": -math.inf, ".Inf": math.inf,
    "-.Inf": -math.inf, ".nan": math.nan, ".NaN": math.nan, ".NAN": math.nan,
}


def _scalar(text: str) -> Any:
    """A plain or quoted scalar (already stripped)."""
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        body = text[1:-1]
        if text[0] == "'":
            return body.replace("''", "'")
        # The escapes calibration files can contain; not YAML's full set.
        return body.encode("latin-1", "backslashreplace").decode("unicode_escape")
    if text in _SPECIAL:
        return _SPECIAL[text]
    if _INT_RE.fullmatch(text):
        return int(text.replace("_", ""))
    if _FLOAT_RE.fullmatch(text):
        return float(text.replace("_", ""))
    return text


def _strip_comment(line: str) -> str:
    """``line`` without a trailing ``# comment`` (a ``#`` inside quotes stays)."""
    quote = ""
    for i, c in enumerate(line):
        if quote:
            if c == quote:
                quote = ""
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def _depth_change(text: str) -> int:
    """Open minus closed flow brackets in ``text`` (outside quotes)."""
    depth, quote = 0, ""
    for c in text:
        if quote:
            if c == quote:
                quote = ""
        elif c in "'\"":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
    return depth


def _strip_tag(text: str) -> str:
    """Drop a leading tag (``!!opencv-matrix``, ``!foo``): the value under it is read."""
    while text.startswith("!"):
        _, _, text = text.partition(" ")
        text = text.lstrip()
    return text


class _Flow:
    """Recursive-descent parser of one flow value (``[...]``, ``{...}`` or a scalar)."""

    def __init__(self, text: str, where: str) -> None:
        self.s, self.i, self.where = text, 0, where

    def fail(self, why: str) -> YamlLiteError:
        return YamlLiteError(f"{self.where}: {why} in {self.s!r}")

    def ws(self) -> None:
        while self.i < len(self.s) and self.s[self.i].isspace():
            self.i += 1

    def value(self) -> Any:
        self.ws()
        if self.i >= len(self.s):
            return None
        c = self.s[self.i]
        if c == "[":
            return self.seq()
        if c == "{":
            return self.mapping()
        if c in "'\"":
            end = self.i + 1
            while True:
                if end >= len(self.s):
                    raise self.fail("unterminated quoted string")
                if c == '"' and self.s[end] == "\\":
                    end += 2
                    continue
                if self.s[end] == c:
                    if c == "'" and self.s[end + 1 : end + 2] == "'":  # '' is a quote
                        end += 2
                        continue
                    break
                end += 1
            out = _scalar(self.s[self.i : end + 1])
            self.i = end + 1
            return out
        start = self.i
        while self.i < len(self.s) and self.s[self.i] not in ",]}":
            # ": " ends a key inside a flow mapping
            nxt = self.s[self.i + 1 : self.i + 2]
            if self.s[self.i] == ":" and nxt in ("", " ", ",", "]", "}"):
                break
            self.i += 1
        return _scalar(_strip_tag(self.s[start : self.i].strip()))

    def seq(self) -> list[Any]:
        self.i += 1  # "["
        out: list[Any] = []
        while True:
            self.ws()
            if self.i < len(self.s) and self.s[self.i] == "]":
                self.i += 1
                return out
            out.append(self.value())
            self.ws()
            if self.i >= len(self.s):
                raise self.fail("unclosed [")
            if self.s[self.i] == ",":
                self.i += 1
            elif self.s[self.i] != "]":
                raise self.fail(f"expected ',' or ']' at {self.i}")

    def mapping(self) -> dict[str, Any]:
        self.i += 1  # "{"
        out: dict[str, Any] = {}
        while True:
            self.ws()
            if self.i < len(self.s) and self.s[self.i] == "}":
                self.i += 1
                return out
            key = self.value()
            self.ws()
            if self.i >= len(self.s) or self.s[self.i] != ":":
                raise self.fail(f"expected ':' after key {key!r}")
            self.i += 1
            out[str(key)] = self.value()
            self.ws()
            if self.i >= len(self.s):
                raise self.fail("unclosed {")
            if self.s[self.i] == ",":
                self.i += 1
            elif self.s[self.i] != "}":
                raise self.fail(f"expected ',' or '}}' at {self.i}")

    def parse(self) -> Any:
        out = self.value()
        self.ws()
        if self.i != len(self.s):
            raise self.fail(f"unexpected text after the value at {self.i}")
        return out


def _inline(text: str, where: str) -> Any:
    text = _strip_tag(text.strip())
    if text[:1] in ("|", ">"):
        raise YamlLiteError(f"{where}: block scalars (| or >) are not supported")
    if text[:1] in ("&", "*"):
        raise YamlLiteError(f"{where}: anchors and aliases are not supported")
    return _Flow(text, where).parse()


def _split_key(text: str) -> tuple[str, str] | None:
    """(key, rest) of ``key: rest`` / ``key:``; None if ``text`` is not a mapping entry."""
    quote, depth = "", 0
    for i, c in enumerate(text):
        if quote:
            if c == quote:
                quote = ""
        elif c in "'\"":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        elif c == ":" and depth == 0 and (i + 1 == len(text) or text[i + 1] == " "):
            key = text[:i].strip()
            if key[:1] in "'\"" and len(key) >= 2:
                key = str(_scalar(key))
            return key, text[i + 1 :].strip()
    return None


class _Block:
    """Indentation-driven parser over logical lines ``(line number, indent, text)``."""

    def __init__(self, lines: list[tuple[int, int, str]]) -> None:
        self.lines = lines
        self.i = 0

    def node(self, indent: int) -> Any:
        _, ind, text = self.lines[self.i]
        if text == "-" or text.startswith("- "):
            return self.sequence(ind)
        return self.mapping(ind)

    def _child(self, parent_indent: int, seq_same_level: bool) -> Any:
        """The block value below a ``key:`` or ``-`` line (None if there is none)."""
        if self.i >= len(self.lines):
            return None
        _, ind, text = self.lines[self.i]
        is_item = text == "-" or text.startswith("- ")
        if ind > parent_indent or (seq_same_level and ind == parent_indent and is_item):
            return self.node(ind)
        return None

    def mapping(self, indent: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        while self.i < len(self.lines):
            no, ind, text = self.lines[self.i]
            if ind < indent or text == "-" or text.startswith("- "):
                break
            if ind > indent:
                raise YamlLiteError(f"line {no}: unexpected indentation")
            kv = _split_key(text)
            if kv is None:
                raise YamlLiteError(f"line {no}: expected 'key: value', got {text!r}")
            key, rest = kv
            if key in out:
                raise YamlLiteError(f"line {no}: duplicate key {key!r}")
            self.i += 1
            rest = _strip_tag(rest)
            out[key] = _inline(rest, f"line {no}") if rest else self._child(indent, True)
        return out

    def sequence(self, indent: int) -> list[Any]:
        out: list[Any] = []
        while self.i < len(self.lines):
            no, ind, text = self.lines[self.i]
            if ind != indent or not (text == "-" or text.startswith("- ")):
                if ind > indent:
                    raise YamlLiteError(f"line {no}: unexpected indentation")
                break
            rest = text[1:].strip()
            if not rest:
                self.i += 1
                out.append(self._child(indent, False))
            elif _split_key(rest) is not None and rest[:1] not in "[{'\"":
                # "- key: value": a mapping whose first key sits after the dash.
                offset = indent + (len(text) - len(text[1:].lstrip()))
                self.lines[self.i] = (no, offset, rest)
                out.append(self.mapping(offset))
            else:
                self.i += 1
                out.append(_inline(rest, f"line {no}"))
        return out


def loads(text: str) -> Any:
    """Parse YAML ``text`` (the subset in the module docstring) into plain Python.

    Returns dicts (str keys), lists, str, int, float, bool and None. An empty
    document gives None. Raises :class:`YamlLiteError` for anything outside the
    subset or malformed.
    """
    logical: list[tuple[int, int, str]] = []
    pending: tuple[int, int, str] | None = None
    depth = 0
    docs = 0
    for no, raw in enumerate(text.splitlines(), start=1):
        if "\t" in raw[: len(raw) - len(raw.lstrip())]:
            raise YamlLiteError(f"line {no}: tabs are not allowed in indentation")
        line = _strip_comment(raw)
        if pending is not None:  # inside a flow value spanning lines
            pending = (pending[0], pending[1], pending[2] + " " + line.strip())
            depth += _depth_change(line)
            if depth <= 0:
                logical.append(pending)
                pending, depth = None, 0
            continue
        stripped = line.strip()
        if not stripped or stripped.startswith("%") or stripped == "...":
            continue
        if stripped == "---" or stripped.startswith("--- "):
            docs += 1
            if docs > 1 or logical:
                raise YamlLiteError(f"line {no}: several documents are not supported")
            stripped = stripped[3:].strip()
            if not stripped:
                continue
        entry = (no, len(line) - len(line.lstrip()), stripped)
        depth = _depth_change(stripped)
        if depth > 0:
            pending = entry
        else:
            logical.append(entry)
            depth = 0
    if pending is not None:
        raise YamlLiteError(f"line {pending[0]}: unclosed [ or {{ at the end of the file")
    if not logical:
        return None
    first = logical[0][2]
    if len(logical) == 1 and first[:1] in "[{":
        return _inline(first, f"line {logical[0][0]}")
    parser = _Block(logical)
    out = parser.node(logical[0][1])
    if parser.i != len(parser.lines):
        no = parser.lines[parser.i][0]
        raise YamlLiteError(f"line {no}: unexpected indentation or text")
    return out
