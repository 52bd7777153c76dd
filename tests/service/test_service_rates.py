"""Per-key rate limits and slot eviction under a churn of rig ids, without a network
(token buckets at given times; the registry with hand-set standings)."""

from __future__ import annotations

import time

import pytest

from vipose.service.node.config import ConfigError, LimitsConfig, ServiceConfig
from vipose.service.node.rates import KINDS, Throttle, TokenBucket
from vipose.service.node.registry import QUIET_S, SEEN_PER_SLOT, Registry
from vipose.service.node.stats import Stats


def test_token_bucket_passes_a_burst_then_its_rate():
    b = TokenBucket(10.0, now=0.0)
    assert [b.take(now=0.0) for _ in range(11)] == [True] * 10 + [False]
    assert [b.take(now=0.5) for _ in range(6)] == [True] * 5 + [False]
    assert sum(b.take(now=100.0) for _ in range(50)) == 10  # never more than the burst


def test_throttle_keeps_each_rigs_buckets_apart():
    t = Throttle(LimitsConfig(rig_frames_per_s=5, unknown_rig_messages_per_s=3,
                              rig_imu_batches_per_s=0))
    a: dict = {}
    b: dict = {}
    assert sum(t.allow("frames", a) for _ in range(20)) == 5  # a floods its key...
    assert sum(t.allow("frames", b) for _ in range(5)) == 5  # ...b is untouched
    assert sum(t.allow("frames", None) for _ in range(20)) == 3  # ids without a slot
    assert sum(t.allow("imu", a) for _ in range(5000)) == 5000  # 0: no limit
    assert set(a) == {"frames"} and "limits.rig_frames_per_s=5" in t.describe("frames", True)
    assert "unknown_rig_messages_per_s=3" in t.describe("control", False)


@pytest.mark.parametrize("knob", ["rig_frames_per_s", "rig_imu_batches_per_s",
                                  "rig_camera_infos_per_s", "rig_control_queries_per_s",
                                  "rig_read_queries_per_s", "unknown_rig_messages_per_s"])
def test_rate_knobs_are_validated(knob):
    assert len(KINDS) == 5
    ServiceConfig(persist=False, limits=LimitsConfig(**{knob: 0}))
    with pytest.raises(ConfigError, match=knob):
        ServiceConfig(persist=False, limits=LimitsConfig(**{knob: -1}))


def registry(max_rigs: int = 2, rigs: tuple[str, ...] = ("*",)) -> tuple[Registry, Stats]:
    stats = Stats("t")
    cfg = ServiceConfig(persist=False, rigs=rigs, limits=LimitsConfig(max_rigs=max_rigs))
    return Registry(cfg, stats), stats


def heard(state, for_s: float, ago_s: float = 0.0) -> None:
    """Make ``state``'s id heard for ``for_s`` seconds until ``ago_s`` ago."""
    now = time.monotonic()
    state.last_heard = now - ago_s
    state.first_heard = state.last_heard - for_s


def test_a_full_table_gives_the_slot_of_the_rig_that_stands_lowest():
    reg, stats = registry()
    a, b = reg.get_or_create("a"), reg.get_or_create("b")
    heard(a, 5.0)  # a real rig, sending for 5 s
    c = reg.get_or_create("c")  # b (heard once) gives way
    assert c is not None and b.released and reg.get("b") is None and reg.get("a") is a
    assert stats.counter("rigs_evicted") == 1 and b.slot.take(0.0) is None  # closed
    d = reg.get_or_create("d")  # so does c: a churn turns over one slot
    assert d is not None and reg.get("c") is None and reg.get("a") is a
    heard(d, 1.0)
    assert not reg.has_room("e") and reg.get_or_create("e") is None  # both stand above e
    assert stats.counter("rigs_refused") == 1


def test_a_rig_evicted_before_its_second_message_comes_back_standing():
    reg, _ = registry()
    x = reg.get_or_create("x")
    reg.get_or_create("y")
    heard(x, 0.0, ago_s=0.01)  # heard once, 10 ms ago
    assert reg.get_or_create("z") is not None and reg.get("x") is None  # x was the oldest
    time.sleep(0.02)
    x2 = reg.get_or_create("x")  # its next message: heard for 30 ms, above y and z
    assert x2 is not None and x2.first_heard == pytest.approx(x.first_heard)
    assert reg.get("y") is None or reg.get("z") is None


def test_objects_configured_rigs_and_quiet_rigs():
    reg, _ = registry(rigs=("*",))
    a, b = reg.get_or_create("a"), reg.get_or_create("b")
    a.objects["o"] = object()  # a registered object keeps its rig
    heard(b, 60.0, ago_s=QUIET_S + 1)  # long heard but silent now: first to go
    assert reg.get_or_create("c") is not None and reg.get("b") is None and reg.get("a") is a
    reg2, _ = registry(max_rigs=1, rigs=("cam",))
    cam = reg2.get_or_create("cam")
    assert not reg2.has_room("cam2") and reg2.get("cam") is cam  # listed: never evicted


def test_remembered_ids_are_bounded():
    reg, _ = registry(max_rigs=1)
    reg.get_or_create("a").objects["o"] = object()
    for i in range(SEEN_PER_SLOT * 3):
        assert reg.get_or_create(f"bogus{i}") is None
    assert len(reg._seen) == SEEN_PER_SLOT
