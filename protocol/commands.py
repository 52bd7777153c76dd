"""The console scripts' entry points: each command, its module and the extra it needs.

``[project.scripts]`` points every ``vipose-*`` command here, not at its module,
so that a command whose extra is not installed says which one to install
(``vipose-replay: needs the 'replay' extra (No module named 'mcap'): pip install
'vipose[replay]'``, exit 1) instead of an ImportError traceback: the module is
imported (by name, from the table) only inside the launcher. Standard library
only, like the rest of the protocol package: it is in the base install.

A third-party module missing while a command imports or runs is reported as its
command's extra; a missing ``vipose.*`` module (a broken install) is re-raised.
docs/install.md has the same table for readers.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["COMMANDS", "Command", "install_hint", "launch"]

#: What the service extra needs first (PyPI's torch wheel is the CUDA build).
_TORCH_FIRST = ("pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu "
                "first (the CPU build), then ")


@dataclass(frozen=True)
class Command:
    """One console script: ``module:function`` and the extras it needs (``()``: base)."""

    target: str
    extras: tuple[str, ...] = ()


#: Command -> what it runs and needs. tests/clients/test_clients_extras.py checks it
#: against pyproject.toml's [project.scripts] and [project.optional-dependencies].
COMMANDS: dict[str, Command] = {
    # the base install: protocol + clients
    "vipose-protocol": Command("vipose.protocol.cli:main"),
    "vipose-pose": Command("vipose.clients.pose_cli:main"),
    # raw / PNG frames from files with the base install; JPEG wants [jpeg], --ros2 [ros2],
    # cameras and videos OpenCV (opencv-python-headless, in [replay] and [service])
    "vipose-publish": Command("vipose.clients.publish_cli:main"),
    "vipose-view": Command("vipose.clients.view_cli:main", ("view",)),
    # recordings
    "vipose-replay": Command("vipose.replay.replay_cli:main", ("replay",)),
    "vipose-record": Command("vipose.replay.record_cli:main", ("replay",)),
    "vipose-import": Command("vipose.replay.import_cli:main", ("replay",)),
    "vipose-synth": Command("vipose.datagen.synth_cli:main", ("synth",)),
    # the service, training and evaluation
    "vipose-service": Command("vipose.service.node.cli:main", ("service",)),
    "vipose-train": Command("vipose.training.train_cli:main", ("service", "replay")),
    "vipose-eval": Command("vipose.evaluation.eval_cli:main", ("service", "replay")),
    # benchmarks and soaks measure every part
    "vipose-bench-service": Command("vipose.bench.service:main", ("service", "replay")),
    "vipose-bench": Command("vipose.bench.step:main", ("service", "replay")),
    "vipose-soak": Command("vipose.bench.soak:main", ("service", "replay")),
    "vipose-bench-render": Command("vipose.bench.render:main", ("service", "replay")),
    "vipose-bench-network": Command("vipose.bench.network:main", ("service", "replay")),
    "vipose-bench-synth": Command("vipose.bench.synth:main", ("service", "replay")),
    "vipose-bench-replay": Command("vipose.bench.replay:main", ("service", "replay")),
}


def install_hint(extras: tuple[str, ...]) -> str:
    """The pip command line that installs ``extras``."""
    line = f"pip install 'vipose[{','.join(extras)}]'"
    return _TORCH_FIRST + line if "service" in extras else line


def _missing_extra(name: str, command: Command, exc: ModuleNotFoundError) -> str | None:
    """The one-line message for ``exc``, or None if it is not a missing extra."""
    missing = (exc.name or "").split(".")[0]
    if not command.extras or not missing or missing == "vipose":
        return None
    which = " and ".join(f"'{e}'" for e in command.extras)
    noun = "extras" if len(command.extras) > 1 else "extra"
    return f"{name}: needs the {which} {noun} ({exc}): {install_hint(command.extras)}"


def launch(name: str, argv: list[str] | None = None) -> int:
    """Import and run command ``name``; its exit code (1 with a message for a missing extra)."""
    command = COMMANDS[name]
    module, function = command.target.split(":")
    try:
        main: Callable[..., int | None] = getattr(importlib.import_module(module), function)
        return main(argv) or 0
    except ModuleNotFoundError as exc:
        message = _missing_extra(name, command, exc)
        if message is None:
            raise
        print(message, file=sys.stderr)
        return 1


def _entry(name: str) -> Callable[[], int]:
    def run() -> int:
        return launch(name)

    run.__name__ = run.__qualname__ = name.replace("-", "_")
    run.__doc__ = f"``{name}`` (runs {COMMANDS[name].target})."
    return run


# One function per command, named as in [project.scripts] (vipose-bench-replay ->
# vipose_bench_replay).
vipose_protocol = _entry("vipose-protocol")
vipose_pose = _entry("vipose-pose")
vipose_publish = _entry("vipose-publish")
vipose_view = _entry("vipose-view")
vipose_replay = _entry("vipose-replay")
vipose_record = _entry("vipose-record")
vipose_import = _entry("vipose-import")
vipose_synth = _entry("vipose-synth")
vipose_service = _entry("vipose-service")
vipose_train = _entry("vipose-train")
vipose_eval = _entry("vipose-eval")
vipose_bench_service = _entry("vipose-bench-service")
vipose_bench = _entry("vipose-bench")
vipose_soak = _entry("vipose-soak")
vipose_bench_render = _entry("vipose-bench-render")
vipose_bench_network = _entry("vipose-bench-network")
vipose_bench_synth = _entry("vipose-bench-synth")
vipose_bench_replay = _entry("vipose-bench-replay")
