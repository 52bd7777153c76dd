"""Imports point one way: every import between the parts follows the table below.

One pass over every ``.py`` file of the parts (imports inside functions and
``if TYPE_CHECKING:`` blocks included; relative imports resolved to their
package). Each ``vipose.X`` import is mapped to its part; an arrow not in
:data:`ALLOWED` fails the test, printed as ``file:line`` with the import. The
protocol's third-party imports (numpy + msgpack only) are checked by
tests/protocol/test_protocol_isolation.py. See docs/layout.md.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Module prefix -> part (the longest prefix wins).
PARTS: dict[str, str] = {
    "vipose.protocol": "protocol",
    "vipose.clients": "clients",
    "vipose.replay": "replay",
    "vipose.service": "service",  # the package itself: a docstring and the shipped weights
    "vipose.service.vision": "service.vision",
    "vipose.service.node": "service.node",
    "vipose.training": "training",
    "vipose.evaluation": "evaluation",
    "vipose.bench": "bench",
}

#: Folder scanned -> its module prefix.
FOLDERS: dict[str, str] = {
    "protocol": "vipose.protocol",
    "clients": "vipose.clients",
    "replay": "vipose.replay",
    "service": "vipose.service",
    "training": "vipose.training",
    "evaluation": "vipose.evaluation",
    "bench": "vipose.bench",
}

#: Part -> the parts it may import (its own part always). One line per part.
ALLOWED: dict[str, set[str]] = {
    # the wire contract: what every other part agrees on, so it needs none of them
    "protocol": set(),
    # the base install (an AR app, a drone); the Foxglove view's built-in meshes come
    # from the vision core only if the service extra is there (GUARDED below)
    "clients": {"protocol", "service.vision"},
    # recordings: synthesis renders with the vision core; import / view reuse the clients'
    # sources, calibration and Foxglove layouts
    "replay": {"protocol", "clients", "service.vision"},
    # service/__init__.py: a docstring and weights/, imports nothing
    "service": set(),
    # the vision core: no Zenoh, no recordings (callers load sequences and hand them in)
    "service.vision": {"protocol"},
    # vipose-train: pair samplers and the loop on the vision core, sequences from recordings
    "training": {"protocol", "service.vision", "replay"},
    # vipose-eval: metrics and the evaluator on the vision core's tracker, recordings in
    "evaluation": {"protocol", "service.vision", "replay"},
    # the Zenoh node: the vision core, the shipped weights (vipose.service) and the
    # clients' pose outputs (gravity-aligned, ROS 2); never the recordings package
    "service.node": {"protocol", "service", "service.vision", "clients"},
    # benchmarks and soaks measure every part; nothing imports them
    "bench": {"protocol", "clients", "replay", "service", "service.vision", "service.node",
              "training", "evaluation"},
}

#: Arrows that are allowed only inside ``try: ... except ImportError`` (the
#: importing part's install may lack the imported part's extra).
GUARDED: set[tuple[str, str]] = {("clients", "service.vision")}

#: Part -> third-party top-level packages it must not import.
FORBIDDEN_THIRD_PARTY: dict[str, set[str]] = {
    # runs in the service, the trainer and the evaluator alike: no network I/O, no MCAP
    "service.vision": {"zenoh", "mcap", "mcap_ros2"},
    # offline training and evaluation talk to no one
    "training": {"zenoh"},
    "evaluation": {"zenoh"},
}


def part_of(module: str) -> str | None:
    best = max((p for p in PARTS if module == p or module.startswith(p + ".")),
               key=len, default=None)
    return PARTS[best] if best is not None else None


def _module_name(path: Path) -> tuple[str, str]:
    """(module, package) of a file under one of FOLDERS."""
    rel = path.relative_to(ROOT).with_suffix("")
    names = [FOLDERS[rel.parts[0]], *rel.parts[1:]]
    if names[-1] == "__init__":
        names.pop()
        module = ".".join(names)
        return module, module
    module = ".".join(names)
    return module, module.rsplit(".", 1)[0]


def _guarded(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    """Whether ``node`` sits in the body of a ``try`` that catches ImportError."""
    child, up = node, parents.get(node)
    while up is not None:
        if isinstance(up, ast.Try) and child in up.body:
            for h in up.handlers:
                names = h.type.elts if isinstance(h.type, ast.Tuple) else [h.type]
                if any(isinstance(n, ast.Name) and n.id in ("ImportError", "ModuleNotFoundError")
                       for n in names):
                    return True
        child, up = up, parents.get(up)
    return False


def _imports(tree: ast.AST, package: str):
    """(node, imported name) for every import; ``from m import a`` gives ``m.a``."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                if node.level - 1 >= len(base):
                    yield node, "." * node.level + (node.module or "")  # beyond the top
                    continue
                base = base[:len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:
                yield node, f"{module}.{alias.name}"


def test_table_names_every_part() -> None:
    assert set(ALLOWED) == set(PARTS.values())
    for part, targets in ALLOWED.items():
        assert targets <= set(PARTS.values()), part
    assert {a for a, _ in GUARDED} | set(FORBIDDEN_THIRD_PARTY) <= set(PARTS.values())


def test_imports_point_one_way() -> None:
    offenders: list[str] = []
    files = 0
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            files += 1
            module, package = _module_name(path)
            src = part_of(module)
            where = path.relative_to(ROOT)
            if src is None:
                offenders.append(f"{where}: {module} is in no part (add it to PARTS)")
                continue
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            parents = {c: p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}
            for node, name in _imports(tree, package):
                root = name.split(".")[0]
                if name.startswith("."):
                    offenders.append(f"{where}:{node.lineno}: relative import {name} "
                                     "goes above the top of its part")
                    continue
                if root != "vipose":
                    if root in FORBIDDEN_THIRD_PARTY.get(src, ()):
                        offenders.append(f"{where}:{node.lineno}: {src} imports {root}")
                    continue
                dst = part_of(name)
                if dst is None:
                    offenders.append(f"{where}:{node.lineno}: {name} is in no part")
                elif dst == src:
                    continue
                elif dst not in ALLOWED[src]:
                    offenders.append(f"{where}:{node.lineno}: {src} -> {dst} ({name})")
                elif (src, dst) in GUARDED and not _guarded(node, parents):
                    offenders.append(f"{where}:{node.lineno}: {src} -> {dst} ({name}) "
                                     "outside try/except ImportError")
    assert files > 100, f"only {files} files found under {ROOT}"
    for line in offenders:
        print(line)
    assert not offenders, "imports against tests/test_layering.py's table:\n" + "\n".join(
        offenders)
