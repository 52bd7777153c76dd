"""Suite-wide checks (every test directory).

The slowest tests are printed at the end of each run with their share of their
timeout (``[tool.pytest.ini_options] timeout``, or the test's own
``@pytest.mark.timeout``), and the run fails when one took more than
:data:`SLOW_FRACTION` of it: a test that close to its limit
will time out on a slower CPU (an AVX2-only machine runs bfloat16 ~40x slower,
a shared host 2x slower), so it must be made smaller before that happens.
``VIPOSE_SLOW_FRACTION`` overrides the fraction (e.g. 1.0 to only report).

A run started with SIGINT ignored (a non-interactive shell's background job,
``cmd &``) gets Python's Ctrl-C handler back, so that the commands the tests
start and interrupt with SIGINT see it as a user's Ctrl-C: an ignored signal
stays ignored across ``exec``, a handled one is reset to its default.
"""

from __future__ import annotations

import os
import signal

import pytest

#: Largest share of the per-test timeout one test may take (setup + call + teardown).
SLOW_FRACTION = float(os.environ.get("VIPOSE_SLOW_FRACTION", "0.5"))
#: How many of the slowest tests the summary lists.
SLOWEST_SHOWN = 15

_durations: dict[str, float] = {}
_own_timeouts: dict[str, float] = {}  # tests with their own @pytest.mark.timeout


def pytest_configure(config: pytest.Config) -> None:
    """Handle SIGINT as Python does by default, also when the run inherited it
    ignored (module docstring)."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Note each test's own timeout marker: its share is judged against that."""
    for item in items:
        mark = item.get_closest_marker("timeout")
        if mark is not None and mark.args:
            _own_timeouts[item.nodeid] = float(mark.args[0])


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Add up each test's setup, call and teardown time."""
    _durations[report.nodeid] = _durations.get(report.nodeid, 0.0) + report.duration


def slow_tests(durations: dict[str, float], timeout_s: float, fraction: float,
               own: dict[str, float] | None = None) -> list[tuple[str, float]]:
    """The (test id, seconds) over ``fraction`` of their timeout (``own[test id]``
    where a test has its own, else ``timeout_s``), slowest first."""
    own = own or {}
    return sorted(((k, v) for k, v in durations.items()
                   if v > fraction * own.get(k, timeout_s)), key=lambda kv: -kv[1])


def _timeout(config: pytest.Config) -> float:
    try:
        return float(config.getini("timeout") or 0)
    except (ValueError, TypeError):
        return 0.0


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    """Print the slowest tests with their share of the timeout, and the verdict."""
    timeout = _timeout(config)
    if not _durations or timeout <= 0:
        return
    tr = terminalreporter
    tr.section(f"slowest {SLOWEST_SHOWN} tests (share of their timeout, {timeout:.0f} s unless "
               "marked)")
    for nodeid, s in sorted(_durations.items(), key=lambda kv: -kv[1])[:SLOWEST_SHOWN]:
        limit = _own_timeouts.get(nodeid, timeout)
        tr.write_line(f"{s:8.1f} s  {100 * s / limit:5.1f} % of {limit:.0f} s  {nodeid}")
    over = slow_tests(_durations, timeout, SLOW_FRACTION, _own_timeouts)
    if over:
        tr.write_line(f"FAILED: {len(over)} test(s) took more than {100 * SLOW_FRACTION:.0f} % "
                      "of the per-test timeout; make them smaller (they would time out on a "
                      "slower CPU)", red=True)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail an otherwise green run whose slowest test is too close to the timeout."""
    timeout = _timeout(session.config)
    if exitstatus == 0 and timeout > 0 and slow_tests(_durations, timeout, SLOW_FRACTION,
                                                      _own_timeouts):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
