"""``livemocap status`` against a real broker carrying a replay."""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

from tests.sources.harness import broker, livemocap, start_replay


def test_status_lists_subjects_rates_and_clients(tmp_path: Path) -> None:
    with broker(tmp_path) as bus:
        replay = start_replay(bus, "--demo-walk", "--loop")
        try:
            time.sleep(2.5)
            r = subprocess.run(
                livemocap("status", "--endpoint", bus.backend),
                capture_output=True,
                text=True,
                timeout=30,
            )
        finally:
            replay.terminate()
            replay.communicate(timeout=30)
        assert r.returncode == 0, r.stderr
        assert "clients: 1 producers" in r.stdout
        row = next(ln for ln in r.stdout.splitlines() if ln.startswith("walker"))
        rate = float(row.split()[2])
        assert 45 < rate < 75, row  # the walk is 60 Hz (a busy machine paces it unevenly)
        assert re.search(r"\d+ rejected", r.stdout)
    r = subprocess.run(
        livemocap("status", "--endpoint", f"ipc://{tmp_path}/nobody", "--timeout", "0.5"),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 1 and "no broker answered" in r.stderr
