"""Argument types shared by every vipose command (argparse ``type=`` callables).

Each returns a converter that raises ``argparse.ArgumentTypeError`` with a
message saying what was expected, so all commands word a bad number the same way.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

__all__ = ["int_in", "non_negative", "positive"]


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
