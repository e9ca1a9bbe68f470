"""One file replayed as several subjects: read once, played as independent streams."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from livemocap.sources.replay import ReplayOptions, SkeletonStream, load_stream
from tests.sources.harness import broker, collect, start_replay, subscriber


def test_renamed_stream_shares_frames_not_state(shared_data: Path) -> None:
    path = shared_data / "bvh" / "sinusoidal.bvh"
    a = load_stream(path, "a", ReplayOptions(loop=True))
    b = a.renamed("b")
    assert isinstance(a, SkeletonStream) and isinstance(b, SkeletonStream)
    assert (a.subject, b.subject) == ("a", "b")
    # Frame data is shared (read once); the schedule and the counters are each stream's own.
    assert b.clip is a.clip and b._rot is a._rot
    assert b.schedule is not a.schedule and b.stats is not a.stats
    b.schedule.speed = 2.0
    b.stats.sent += 5
    assert a.schedule.speed == 1.0 and a.stats.sent == 0


@pytest.mark.timeout(90)
def test_one_file_as_three_subjects_end_to_end(shared_data: Path, tmp_path: Path) -> None:
    path = str(shared_data / "bvh" / "sinusoidal.bvh")  # 120 frames
    with broker(tmp_path) as bus:
        sub = subscriber(bus)
        proc = start_replay(
            bus, path, path, path, "--subject", "a", "--subject", "b", "--subject", "c"
        )
        got = collect(sub, lambda g: all(g.n(s) >= 120 for s in "abc"), timeout=20)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        sub.close()
    assert proc.returncode == 0, err
    assert set(got.skeletons) == {"a", "b", "c"}
    ids = {got.skeletons[s].skeleton_id for s in "abc"}
    assert len(ids) == 1
    for s in "abc":
        frames = got.frames[s]
        assert [f.seq for f in frames] == list(range(len(frames))) and len(frames) == 120
    rot = {s: np.stack([f.rotations for f in got.frames[s]]) for s in "abc"}
    assert np.array_equal(rot["a"], rot["b"]) and np.array_equal(rot["a"], rot["c"])
