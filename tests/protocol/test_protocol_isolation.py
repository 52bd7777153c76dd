"""The protocol package depends on numpy + msgpack (+ the standard library) only."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import vipose.protocol

PACKAGE_DIR = Path(vipose.protocol.__file__).parent
ALLOWED_THIRD_PARTY = {"numpy", "msgpack"}


def test_imports_are_stdlib_numpy_msgpack_or_relative() -> None:
    offenders = []
    for path in sorted(PACKAGE_DIR.glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                roots = [alias.name.split(".")[0] for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: inside vipose.protocol
                    continue
                roots = [(node.module or "").split(".")[0]]
            else:
                continue
            for root in roots:
                if root not in ALLOWED_THIRD_PARTY and root not in sys.stdlib_module_names:
                    offenders.append(f"{path.name}: {root}")
    assert not offenders


def test_importing_everything_loads_no_heavy_or_sibling_package() -> None:
    code = (
        "import sys\n"
        "import vipose.protocol, vipose.protocol.keys, vipose.protocol.codec\n"
        "import vipose.protocol.schemas, vipose.protocol.session_options\n"
        "import vipose.protocol.poses, vipose.protocol.arrays, vipose.protocol.cli\n"
        "import vipose.protocol.cli_args\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in"
        " ('zenoh', 'torch', 'cv2', 'pyrender', 'trimesh', 'mcap')"
        " or (m.startswith('vipose.') and not m.startswith('vipose.protocol')))\n"
        "print(bad)\n"
        "assert not bad, bad\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stdout + result.stderr
