"""Packaging facts a user relies on: typed lazy exports, py.typed, the licence, extras."""

from __future__ import annotations

import ast
import sys

import vipose.clients as clients
from tests.support.clients import REPO

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def _type_checking_imports(path) -> dict[str, str]:
    """Name -> module of the imports under ``if TYPE_CHECKING:`` in ``path``."""
    tree = ast.parse(path.read_text())
    out = {}
    for node in tree.body:
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for imp in node.body:
                assert isinstance(imp, ast.ImportFrom) and imp.level == 1
                for alias in imp.names:
                    out[alias.asname or alias.name] = imp.module
    return out


def test_every_lazy_export_is_visible_to_type_checkers() -> None:
    # what `from vipose.clients import PoseClient` resolves to for mypy / pyright
    static = _type_checking_imports(REPO / "clients" / "__init__.py")
    assert static == clients._LAZY
    assert sorted(clients.__all__) == sorted(clients._LAZY)
    for name, module in clients._LAZY.items():
        assert getattr(clients, name).__module__ == f"vipose.clients.{module}"


def test_py_typed_licence_and_extras() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    data = project["tool"]["setuptools"]["package-data"]
    for package, folder in (("vipose.protocol", "protocol"), ("vipose.clients", "clients")):
        assert "py.typed" in data[package] and (REPO / folder / "py.typed").is_file()
    assert project["project"]["license"] == "MIT"
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    extras = project["project"]["optional-dependencies"]
    assert [d.split(">")[0] for d in extras["jpeg"]] == ["pillow"]
