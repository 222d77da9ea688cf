"""The timing check on a few recorded frames: it replays them through the flying code and judges a budget."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from hil.timing_check import main

pytest.importorskip("mujoco")


@pytest.mark.slow
def test_timing_check_reports_every_stage_and_applies_the_budget(tmp_path: Path) -> None:
    cache = tmp_path / "scans.npz"
    out = tmp_path / "timing.json"
    cores = ",".join(str(c) for c in sorted(os.sched_getaffinity(0)))
    args = ["--cores", cores, "--scans", "12", "--ticks", "50", "--cache", str(cache), "--json", str(out)]
    # A generous budget passes...
    assert main([*args, "--budget-p99-ms", "1000", "--max-deadline-misses", "50"]) == 0
    report = json.loads(out.read_text())
    assert report["passed"] is True
    lat = report["latency_ms"]
    assert set(lat) == {"tsdf", "encoder", "agent", "convert_and_encode", "total"}
    # The total is the sum of its parts (plus a little bookkeeping), never less.
    parts = sum(lat[k]["p50"] for k in ("tsdf", "encoder", "agent", "convert_and_encode"))
    assert lat["total"]["p50"] >= 0.9 * parts
    assert report["ticks"]["ticks"] == 50
    # ...and an impossible one fails, from the same recorded scans (cached, not re-flown).
    assert cache.exists()
    assert main([*args, "--budget-p99-ms", "0.001"]) == 1
    assert json.loads(out.read_text())["passed"] is False
