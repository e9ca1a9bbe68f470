"""Pose sampling (latest / smooth), counters, and the frame pacer on a fake clock."""

from __future__ import annotations

import numpy as np
import pytest

from livemocap.render.pacing import FramePacer, LatencyWindow, PoseSample, PoseTrack, RateMeter

MS = 1_000_000


def sample(
    seq: int, capture_ms: float, received_ms: float | None = None, source: int = 1
) -> PoseSample:
    cap = int(capture_ms * MS)
    rx = cap + 2 * MS if received_ms is None else int(received_ms * MS)
    return PoseSample(seq, cap, rx, "monotonic", np.zeros((2, 4)), np.zeros(3), None, source)


def test_latest_and_counters() -> None:
    tr = PoseTrack(capacity=8)
    assert tr.sample_latest() is None
    for seq in (0, 1, 2, 5, 6):
        assert tr.push(sample(seq, seq * 10.0), seq * 10 * MS)
    assert tr.lost == 2  # 3 and 4 never came
    assert not tr.push(sample(4, 40.0), 70 * MS)  # out of order: refused, counted late
    assert tr.late == 1
    s = tr.sample_latest()
    assert s is not None and s.a.seq == 6 and s.b is None
    tr.mark_shown(s)
    tr.push(sample(7, 55.0), 80 * MS)  # newer number, but captured before what is shown
    assert tr.late == 2
    assert tr.frame_interval_ns() == 10 * MS


def test_smooth_interpolates_around_the_playback_time() -> None:
    tr = PoseTrack()
    for seq in range(5):
        tr.push(sample(seq, 100.0 + seq * 33.0), 0)
    s = tr.sample_at(int(150.0 * MS))
    assert s is not None and s.b is not None
    assert (s.a.seq, s.b.seq) == (1, 2)
    assert s.alpha == pytest.approx((150.0 - 133.0) / 33.0)
    assert s.newest is s.b
    # Before the first: the first; after the newest: hold the newest and count starvation.
    first = tr.sample_at(int(50.0 * MS))
    assert first is not None and first.a.seq == 0 and first.b is None
    last = tr.sample_at(int(500.0 * MS))
    assert last is not None and last.a.seq == 4 and tr.starved == 1


def test_smooth_uses_the_smallest_clock_offset() -> None:
    """A source whose clock runs 5 s behind ours: playback follows its clock, not ours."""
    tr = PoseTrack()
    skew = 5000.0
    for seq in range(10):
        cap = 1000.0 + seq * 10.0
        jitter = 2.0 + (seq % 3)  # transport delay 2-4 ms
        tr.push(sample(seq, cap, cap + skew + jitter), 0)
    assert tr.clock_offset_ns() == int((skew + 2.0) * MS)
    now = int((1090.0 + skew + 4.0) * MS)  # local time just after the newest arrived
    s = tr.sample_smooth(15 * MS, now)
    assert s is not None and s.b is not None
    playback = 1090.0 + 4.0 - 2.0 - 15.0
    assert s.a.capture_ns <= playback * MS <= s.b.capture_ns


def test_restarted_source_starts_afresh() -> None:
    tr = PoseTrack()
    tr.push(sample(100, 10.0, source=1), 0)
    tr.push(sample(0, 20.0, source=2), 0)
    assert tr.lost == 0 and tr.late == 0 and len(tr.samples) == 1


def test_rate_and_latency_windows() -> None:
    r = RateMeter(1.0)
    for i in range(121):
        r.tick(i * MS * 1000 // 120)
    assert r.rate(1000 * MS) == pytest.approx(120.0, rel=0.02)
    assert r.rate(5000 * MS) == 0.0
    lat = LatencyWindow(5.0)
    assert lat.percentiles(0) is None
    for i in range(100):
        lat.add(i * MS, i / 1000.0)
    p50, p99 = lat.percentiles(100 * MS)  # type: ignore[misc]
    assert p50 == pytest.approx(0.0495) and p99 == pytest.approx(0.09801)
    assert len(lat.values(6000 * MS)) == 0


class FakeClock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(int(s * 1e9), 1000)


def test_pacer_latches_late_and_presents_at_deadlines() -> None:
    clock = FakeClock()
    pacer = FramePacer(100.0, lead_s=0.002, margin_s=0.0005, sleep=clock.sleep, clock=clock)
    shown = []
    for _ in range(30):
        deadline = pacer.wait_latch()
        assert deadline - clock.t <= 2_600_000  # latched at most lead + margin (+ a spin) early
        clock.t += 1_500_000  # the frame takes 1.5 ms
        shown.append(pacer.finished())
    assert np.all(np.diff(shown) == 10_000_000)
    assert pacer.missed == 0
    # The lead adapts to the measured frame time.
    assert pacer.lead_ns == pytest.approx(1_500_000 + 500_000, abs=1000)


def test_pacer_counts_missed_deadlines() -> None:
    clock = FakeClock()
    pacer = FramePacer(100.0, lead_s=0.001, sleep=clock.sleep, clock=clock)
    pacer.wait_latch()
    clock.t += 35_000_000  # a 35 ms hitch
    pacer.finished()
    assert pacer.missed == 1
    pacer.wait_latch()
    assert pacer.missed >= 3  # the slots the hitch swallowed


def test_unpaced() -> None:
    clock = FakeClock()
    pacer = FramePacer(0.0, sleep=clock.sleep, clock=clock)
    d = pacer.wait_latch()
    assert d == 0
    clock.t += 5
    assert pacer.finished() == 5


def test_anchor_follows_the_display() -> None:
    clock = FakeClock()
    pacer = FramePacer(100.0, lead_s=0.001, margin_s=0.0, sleep=clock.sleep, clock=clock)
    pacer.wait_latch()
    clock.t = 12_345_678  # the swap returned here (a vsync the pacer did not know about)
    pacer.anchor(pacer.finished(wait=False))
    assert pacer.wait_latch() == 12_345_678 + 10_000_000


def test_first_frame_and_restart_latch_at_once() -> None:
    clock = FakeClock()
    clock.t = 1_000_000_000
    pacer = FramePacer(10.0, lead_s=0.002, margin_s=0.0, sleep=clock.sleep, clock=clock)
    start = clock.t
    deadline = pacer.wait_latch()
    # Not a whole 100 ms interval on: the first frame's deadline is its lead away.
    assert deadline == start + 2_000_000 and clock.t == start
    clock.t += 1_000_000
    pacer.finished()
    assert pacer.wait_latch() == deadline + 100_000_000  # then the interval as usual
    clock.t += 1_000_000
    pacer.finished()
    pacer.restart()
    now = clock.t
    assert pacer.wait_latch() - now <= pacer.lead_ns and clock.t == now
