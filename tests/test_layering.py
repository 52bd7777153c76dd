"""Imports point one way: every import between the parts follows the table below,
and the top-level folders, each holding one or more parts, form no cycle.

One pass over every ``.py`` file of the parts (imports inside functions and
``if TYPE_CHECKING:`` blocks included; relative imports resolved to their
package). Each ``vipose.X`` import is mapped to its part; an arrow not in
:data:`ALLOWED` fails the test, printed as ``file:line`` with the import. The
protocol's third-party imports (numpy + msgpack only) are checked by
tests/protocol/test_protocol_isolation.py. See docs/layout.md.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Module prefix -> part (the longest prefix wins). A part's top-level folder is
#: the first word of its name (``service.node`` is in ``service/``).
PARTS: dict[str, str] = {
    "vipose.protocol": "protocol",
    "vipose.clients": "clients",
    "vipose.objects": "objects",
    "vipose.replay": "replay",
    "vipose.service": "service",  # the package itself: a docstring and the shipped weights
    "vipose.service.vision": "service.vision",
    "vipose.service.node": "service.node",
    "vipose.datagen": "datagen",
    "vipose.training": "training",
    "vipose.evaluation": "evaluation",
    "vipose.bench": "bench",
}

#: Folder scanned -> its module prefix.
FOLDERS: dict[str, str] = {
    "protocol": "vipose.protocol",
    "clients": "vipose.clients",
    "objects": "vipose.objects",
    "replay": "vipose.replay",
    "service": "vipose.service",
    "datagen": "vipose.datagen",
    "training": "vipose.training",
    "evaluation": "vipose.evaluation",
    "bench": "vipose.bench",
}

#: Part -> the parts it may import (its own part always). One line per part; every
#: arrow here is one the code uses (test_every_allowed_arrow_is_used).
ALLOWED: dict[str, set[str]] = {
    # the wire contract: what every other part agrees on, so it needs none of them
    "protocol": set(),
    # the base install (an AR app, a drone); the Foxglove view's built-in meshes come
    # from the catalogue only if trimesh and Pillow are there (GUARDED below)
    "clients": {"protocol", "objects"},
    # the object catalogue: meshes and GLB bytes from numpy, trimesh and Pillow alone
    "objects": set(),
    # recordings over the protocol: import / view reuse the clients' sources,
    # calibration and Foxglove layouts
    "replay": {"protocol", "clients"},
    # service/__init__.py: a docstring and weights/, imports nothing
    "service": set(),
    # the vision core: no Zenoh, no recordings (callers load sequences and hand them in)
    "service.vision": {"protocol"},
    # the Zenoh node: the vision core, the shipped weights (vipose.service), the
    # catalogue's built-in names and the clients' pose outputs (gravity-aligned,
    # ROS 2); never the recordings package
    "service.node": {"protocol", "service", "service.vision", "objects", "clients"},
    # synthesis renders the catalogue with the vision core into recordings; sequences
    # from recordings for training and evaluation
    "datagen": {"protocol", "objects", "service.vision", "replay"},
    # vipose-train: pair samplers and the loop on the vision core, synthetic and
    # recorded sequences from datagen
    "training": {"protocol", "objects", "service.vision", "datagen"},
    # vipose-eval: metrics and the evaluator on the vision core's tracker, sequences
    # from datagen, the recordings' errors
    "evaluation": {"protocol", "service.vision", "datagen", "replay"},
    # benchmarks and soaks: the service, its vision core, replay and synthesis; nothing
    # imports them
    "bench": {"protocol", "objects", "replay", "service.vision", "service.node", "datagen"},
}

#: Arrows that are allowed only inside ``try: ... except ImportError`` (the
#: importing part's install may lack the imported part's extra).
GUARDED: set[tuple[str, str]] = {("clients", "objects")}

#: Part -> third-party top-level packages it must not import.
FORBIDDEN_THIRD_PARTY: dict[str, set[str]] = {
    # runs in the service, the trainer and the evaluator alike: no network I/O, no MCAP
    "service.vision": {"zenoh", "mcap", "mcap_ros2"},
    # the catalogue is pure geometry and drawing, loaded by the service and the view
    "objects": {"zenoh", "mcap", "torch", "pyrender"},
    # offline data generation, training and evaluation talk to no one
    "datagen": {"zenoh"},
    "training": {"zenoh"},
    "evaluation": {"zenoh"},
}


def folder_of(part: str) -> str:
    """The top-level folder of a part (``service.node`` -> ``service``)."""
    return part.split(".")[0]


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


@functools.cache
def _scan() -> tuple[int, tuple[str, ...], frozenset[tuple[str, str]]]:
    """(files read, offences against the tables, arrows between parts the code uses)."""
    offenders: list[str] = []
    used: set[tuple[str, str]] = set()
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
                    continue
                if dst == src:
                    continue
                used.add((src, dst))
                if dst not in ALLOWED[src]:
                    offenders.append(f"{where}:{node.lineno}: {src} -> {dst} ({name})")
                elif (src, dst) in GUARDED and not _guarded(node, parents):
                    offenders.append(f"{where}:{node.lineno}: {src} -> {dst} ({name}) "
                                     "outside try/except ImportError")
    return files, tuple(offenders), frozenset(used)


def test_imports_point_one_way() -> None:
    files, offenders, _ = _scan()
    assert files > 100, f"only {files} files found under {ROOT}"
    for line in offenders:
        print(line)
    assert not offenders, "imports against tests/test_layering.py's table:\n" + "\n".join(
        offenders)


def test_every_allowed_arrow_is_used() -> None:
    """The table says what the code does: an arrow nothing uses is taken out."""
    _, _, used = _scan()
    unused = sorted((src, dst) for src, dsts in ALLOWED.items() for dst in dsts
                    if (src, dst) not in used)
    assert not unused, f"arrows in ALLOWED that no import uses: {unused}"


def folder_cycle(arrows: set[tuple[str, str]]) -> list[str] | None:
    """One cycle of the folder graph of ``arrows`` (part -> part), or None."""
    graph: dict[str, set[str]] = {}
    for src, dst in arrows:
        a, b = folder_of(src), folder_of(dst)
        if a != b:
            graph.setdefault(a, set()).add(b)
    state: dict[str, int] = {}  # 1 on the current path, 2 done

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [node, nxt] if nxt in path else [node, nxt]
            if nxt not in state and (found := visit(nxt, path + [node])):
                return found
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start, [])):
            return found
    return None


def test_folder_cycle_finds_one() -> None:
    assert folder_cycle({("service.node", "clients"), ("clients", "service.vision")}) == [
        "clients", "service", "clients"]
    assert folder_cycle({("service.node", "service.vision"), ("clients", "protocol")}) is None


def test_top_level_folders_form_no_cycle() -> None:
    """With every part mapped to its top-level folder, the imports still point one way
    (the table allows no cycle, so neither can the code)."""
    allowed = {(src, dst) for src, dsts in ALLOWED.items() for dst in dsts}
    assert folder_cycle(allowed) is None, " -> ".join(folder_cycle(allowed))
    _, _, used = _scan()
    assert folder_cycle(set(used)) is None, " -> ".join(folder_cycle(set(used)))
