"""A short, seeded fuzzing run of every reader in CI (tools/fuzz.py runs the long ones)."""

from __future__ import annotations

import pytest

from tests.fuzz_targets import fuzz

RUNS = {"bvh": 1500, "c3d": 1500, "obj": 2500, "bus": 4000, "session": 800}


@pytest.mark.parametrize("target", sorted(RUNS))
@pytest.mark.timeout(300)
def test_no_crash_hang_or_blowup(target: str) -> None:
    stats = fuzz(target, RUNS[target], seed=20261214)
    assert stats.inputs > RUNS[target]  # the seeds, then the mutated inputs
    assert stats.rejected > 0 and stats.accepted > 0  # the mutations reach both outcomes
    assert not stats.crashes, [why for _, why in stats.crashes[:5]]
    assert not stats.hangs, [t for _, t in stats.hangs[:5]]
    assert not stats.memory, [m for _, m in stats.memory[:5]]


def test_time_budget_stops_a_run_early() -> None:
    stats = fuzz("bus", 10**9, seed=1, seconds=0.5)
    assert 0 < stats.inputs < 10**9
    assert stats.seconds < 10.0
    assert stats.accepted + stats.rejected + len(stats.crashes) + len(stats.hangs) == stats.inputs


def test_a_stall_counts_as_a_hang_only_if_it_happens_twice(monkeypatch: pytest.MonkeyPatch) -> None:
    """The hard stop also fires when the fuzzer itself is stopped or starved; a hang is an
    input that overruns again when retried."""
    import time

    import tests.fuzz_targets as ft

    monkeypatch.setattr(ft, "HANG_S", 0.02)
    calls = {"once": 0}

    def slow_once(data: bytes) -> None:
        calls["once"] += 1
        if calls["once"] == 1:
            time.sleep(1.0)  # past the hard stop (10 x HANG_S) the first time only

    def always_slow(data: bytes) -> None:
        time.sleep(1.0)

    monkeypatch.setitem(ft.TARGETS, "slow_once", slow_once)
    monkeypatch.setitem(ft.TARGETS, "always_slow", always_slow)
    stats = ft.FuzzStats()
    ft.run_one("slow_once", b"x", stats)
    assert not stats.hangs and stats.accepted == 1 and calls["once"] == 2
    ft.run_one("always_slow", b"y", stats)
    assert len(stats.hangs) == 1 and stats.hangs[0][0] == b"y"
