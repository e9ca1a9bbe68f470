"""The subscribers' frame fast path decides exactly as the general path it shortcuts.

``_Subscriber._ingest`` writes out the common case of ``_on_frame`` and ``_fresh`` (the next
frame of a live subject inside a rate window). Here one subscriber is fed through ``_ingest`` and
a twin through the general path (decode, sequence, ``_on_frame``), with the same receive times
and staleness checks, over random streams with every kind of timing and sequence event: every
state field, counter and event must stay equal.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from livemocap.bus import protocol as P
from livemocap.bus.subscriber import LatestSubscriber, LosslessSubscriber, Received
from tests.bus.helpers import make_skeleton, pose


def _general_ingest(sub: Any, data: bytes, rx_rt: int, offset: int) -> None:
    # The frame path as it was before the fast path was written out.
    msg = P.decode(data, limits=sub.limits)
    assert isinstance(msg, P.Frame)
    msg.received_ns = rx_rt if msg.clock == "realtime" else rx_rt + offset
    st = sub._subjects.get(msg.subject) or sub._state(msg.subject)
    if msg.source == st._frame_source and msg.seq == st._frame_next:
        st._frame_next += 1
    else:
        sub._sequence(st, msg)
    sub._on_frame(st, msg, data, rx_rt + offset)


def _events(sub: Any) -> list[object]:
    if isinstance(sub, LosslessSubscriber):
        out, sub._out = sub._out, []
        return [
            (type(e.message).__name__, getattr(e.message, "seq", None), e.raw)
            if isinstance(e, Received)
            else e
            for e in out
        ]
    up, sub._update = sub._update, type(sub._update)()
    return [
        sorted((s, f.seq) for s, f in up.frames.items()),
        up.stale,
        up.resumed,
        up.gaps,
        up.source_changes,
    ]


def _state(sub: Any) -> list[object]:
    out: list[object] = [dataclasses.asdict(sub.stats)]
    for st in sub._subjects.values():
        for f in dataclasses.fields(st):
            v = getattr(st, f.name)
            if isinstance(v, P.Frame):
                v = (v.seq, v.source, v.received_ns)
            elif isinstance(v, P.SkeletonMessage):
                v = v.skeleton_id
            out.append((f.name, v))
    return out


@pytest.mark.parametrize("cls", [LosslessSubscriber, LatestSubscriber])
def test_fast_path_equals_the_general_path(
    cls: type[Any], ipc_dir: Path, rng: np.random.Generator
) -> None:
    sk = make_skeleton(9, seed=2)
    sid = sk.content_id()
    skeleton = P.encode(P.SkeletonMessage("s", sk, sid, source=1, publish_ns=time.time_ns()))
    other = make_skeleton(9, seed=3)
    skeleton2 = P.encode(P.SkeletonMessage("s", other, other.content_id(), source=1))
    rot, root = pose(2, 0, 9)
    short = rot[:8]  # a frame that names the skeleton but has a node too few
    # Never connected: only fed by hand. A short stale timeout, so that streams go stale and
    # come back inside rate windows too.
    fast = cls(f"ipc://{ipc_dir}/none", stale_after=0.1)
    ref = cls(f"ipc://{ipc_dir}/none", stale_after=0.1)
    try:
        rt0, mono0 = 1_700_000_000_000_000_000, 5_000_000_000_000
        offset = mono0 - rt0
        t = 0
        for sub in (fast, ref):
            sub._ingest(skeleton, rt0, offset)
        _events(fast), _events(ref)
        gaps_ms = [0.0, 1, 4, 8, 50, 120, 199, 201, 450, 999, 1001, 1500]
        source, seq = 7, 0
        rated = went_stale = False
        for step in range(3000):
            t += int(float(rng.choice(gaps_ms)) * 1e6)
            r = rng.random()
            if r < 0.04:
                seq += int(rng.integers(2, 6))  # a gap
            elif r < 0.06:
                seq -= int(rng.integers(0, 3))  # a repeat or reordering
            elif r < 0.07:
                source += 2  # a restart
                seq = int(rng.integers(0, 100))
            elif r < 0.075:
                for sub in (fast, ref):  # a new skeleton and back (frames checked again)
                    sub._ingest(skeleton2 if step % 2 else skeleton, rt0 + t, offset)
            else:
                seq += 1
            seq = max(seq, 0)
            clock: P.Clock = "monotonic" if r > 0.99 else "realtime"
            # Now and then the receive clock steps back a little (realtime clocks do).
            rx = rt0 + t - (int(rng.integers(1, 20)) * 1_000_000 if r > 0.97 else 0)
            data = P.encode_frame("s", sid, source=source, seq=seq, capture_ns=rt0 + t,
                                  publish_ns=rt0 + t, clock=clock, root=root,
                                  rotations=short if 0.96 < r < 0.965 else rot)  # fmt: skip
            fast._ingest(data, rx, offset)
            _general_ingest(ref, data, rx, offset)
            if rng.random() < 0.3:  # the end of a poll, a little later
                now = mono0 + t + int(rng.integers(0, 200)) * 1_000_000
                for sub in (fast, ref):
                    sub._check_stale(now)
            assert _events(fast) == _events(ref), step
            assert _state(fast) == _state(ref), step
            st = fast.subject("s")
            rated |= st is not None and st.rate_hz > 0
            went_stale |= st is not None and st.stale
        # The streams really went through every case.
        assert rated and went_stale
        assert fast.stats.gaps and fast.stats.source_changes and fast.stats.reordered
        assert fast.stats.rejected.get("length", 0) > 0
    finally:
        fast.close()
        ref.close()


def test_the_twin_check_sees_a_broken_fast_path(
    ipc_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The comparison above must be able to fail: the general path with a rate window that
    # forgets frames differs from the fast path at once.
    sk = make_skeleton(9, seed=2)
    sid = sk.content_id()
    skeleton = P.encode(P.SkeletonMessage("s", sk, sid, source=1))
    rot, root = pose(2, 0, 9)
    fast = LosslessSubscriber(f"ipc://{ipc_dir}/none")
    ref = LosslessSubscriber(f"ipc://{ipc_dir}/none")
    try:
        for sub in (fast, ref):
            sub._ingest(skeleton, 10**18, 0)
        monkeypatch.setattr(ref, "_fresh", lambda st, now, msg: None)
        differs = False
        for k in range(3):
            data = P.encode_frame("s", sid, source=7, seq=k, capture_ns=10**18 + k,
                                  publish_ns=10**18 + k, clock="realtime", root=root,
                                  rotations=rot)  # fmt: skip
            fast._ingest(data, 10**18 + k * 1_000_000, 0)
            _general_ingest(ref, data, 10**18 + k * 1_000_000, 0)
            differs |= _state(fast) != _state(ref)
        assert differs
    finally:
        fast.close()
        ref.close()
