"""Rig and control tokens on the client side: read them from a file or the
environment, never from the command line (a command line shows in ``ps``).

A token file holds the token on its first non-empty line that is not a ``#``
comment (make one with ``python -c 'import secrets; print(secrets.token_urlsafe(32))'
> rig.token; chmod 600 rig.token``). The service's side, and what a token does and
does not protect, are in docs/security.md ("Rig and control tokens").
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from vipose.protocol.errors import ProtocolError
from vipose.protocol.keys import validate_token

__all__ = ["CONTROL_TOKEN_ENV", "RIG_TOKEN_ENV", "add_token_argument", "read_token_file",
           "token_from_args"]

RIG_TOKEN_ENV = "VIPOSE_RIG_TOKEN"
"""Environment variable with a rig token (``vipose-publish``, ``vipose-replay``)."""

CONTROL_TOKEN_ENV = "VIPOSE_CONTROL_TOKEN"
"""Environment variable with a control token (``vipose-pose``)."""


def read_token_file(path: str | Path) -> str:
    """The token in ``path``: its first non-empty, non-comment line, stripped.

    Raises ProtocolError (unreadable, empty, or not a token: 1..256 printable
    ASCII characters without whitespace).
    """
    p = Path(path).expanduser()
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ProtocolError(f"cannot read the token file {p}: "
                            f"{getattr(e, 'strerror', None) or e}", "--token-file") from None
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            return validate_token(line, f"--token-file {p}")
    raise ProtocolError(f"{p} holds no token (one line with the token)", "--token-file")


def add_token_argument(parser: argparse.ArgumentParser, what: str, env: str,
                       flag: str = "--token-file") -> None:
    """``--token-file FILE`` (``dest`` from ``flag``): the token to send; default the
    environment variable ``env``."""
    parser.add_argument(flag, metavar="FILE", default=None,
                        help=f"file holding the {what} to send (docs/security.md); default: "
                             f"${env} if set. Never put a token on the command line")
    # Without this, argparse would take ``--token SECRET`` as an abbreviation of
    # ``--token-file`` (and then name the secret as a missing file).
    parser.add_argument(flag.removesuffix("-file"), nargs="?", action=_RefuseToken,
                        help=argparse.SUPPRESS, dest=f"_refused_{flag.strip('-')}")


class _RefuseToken(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):  # noqa: ANN001
        parser.error(f"{option_string}: a token on the command line shows in `ps`; put it in a "
                     f"file (chmod 600) and give {option_string}-file FILE, or set the "
                     "environment variable")


def token_from_args(path: str | None, env: str) -> str | None:
    """The token of ``--token-file`` (``path``), else of ``$env``, else None.
    Raises ProtocolError."""
    if path:
        return read_token_file(path)
    value = os.environ.get(env, "").strip()
    return validate_token(value, f"${env}") if value else None
