"""``latentpilot-endurance``: a short flight of the endurance tool, and its window and fit arithmetic.

The flight test runs the real tool as a process (SITL + onboard runtime on free loopback ports, about a minute
in all on the shared 2-core VM) and checks the report files, their fields, that samples were taken and that no
process of the run is left; the pass/fail verdict itself is not asserted, since 30 s of flight on a loaded
machine says nothing about drift (the 30-minute run in docs/reliability.md does).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.endurance import EnduranceSample, mission_goals, slope_per_hour, windows
from tests.hil.hil_helpers import processes_mentioning

_REPO = Path(__file__).resolve().parents[2]


def _sample(t_s: float, rss: float, p99: float, misses: float, ticks: float, goals: float) -> EnduranceSample:
    return EnduranceSample(t_s, rss, 100.0, 1.0, p99, 50.0, misses, ticks, goals, "OFFBOARD", 1.0, 1.0)


def test_windows_take_counter_differences_and_latency_aggregates() -> None:
    samples = [_sample(10.0 * i, 200.0 + i, 2.0 + (i >= 6), i // 3, 500.0 * i, i) for i in range(1, 12)]
    w = windows(samples, 60.0, collisions_t_s=[65.0])
    assert len(w) == 2
    assert w[0].samples == 5 and w[1].samples == 6  # 10..50 s, then 60..110 s
    assert w[0].deadline_misses == 1 and w[1].deadline_misses == 2  # 5 // 3 - 0, 11 // 3 - 5 // 3
    assert w[0].ticks == 2500 and w[1].ticks == 3000
    assert w[0].tick_p99_ms == pytest.approx(2.0) and w[1].tick_p99_ms == pytest.approx(3.0)
    assert w[0].onboard_rss_mib == 205.0 and w[1].onboard_rss_mib == 211.0
    assert (w[0].collisions, w[1].collisions) == (0, 1)


def test_slope_per_hour_and_goals() -> None:
    t = [0.0, 600.0, 1200.0, 1800.0]
    assert slope_per_hour(t, [100.0, 101.0, 102.0, 103.0]) == pytest.approx(6.0)  # 1 MiB per 10 min
    assert slope_per_hour(t[:2], [1.0, 2.0]) is None
    assert slope_per_hour(t, [None, 1.0, math.nan, 2.0]) is None
    goals = mission_goals(60.0).split(";")
    assert len(goals) == 40 and goals[:2] == ["6,0,1.5", "-6,0,1.5"]


def _run(out: Path, *extra: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "hil.endurance", "--out", str(out), "--sample-s", "5", "--warmup-s", "5"]
    return subprocess.Popen([*cmd, *extra], cwd=_REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.timeout(180)
def test_short_flight_writes_the_report_and_leaves_no_process(tmp_path: Path) -> None:
    out = tmp_path / "endurance"
    proc = _run(out, "--duration-s", "30", "--window-s", "15")
    text = proc.communicate(timeout=170)[0].decode(errors="replace")
    assert proc.returncode in (0, 1), text[-3000:]
    for name in (
        "endurance.json",
        "endurance.md",
        "endurance.png",
        "onboard_summary.json",
        "sitl_0.log",
        "sitl_0_summary.json",
    ):
        assert (out / name).exists(), f"{name} missing; output {text[-2000:]}"
    assert (out / "endurance.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads((out / "endurance.json").read_text())
    for key in (
        "passed",
        "checks",
        "criteria",
        "windows",
        "samples",
        "ticks",
        "deadline_misses",
        "miss_fraction",
        "onboard_rss_slope_mib_h",
        "tick_p99_slope_ms_h",
        "collisions",
        "goals_reached",
        "onboard_summary",
    ):
        assert key in rep, key
    assert rep["passed"] == (proc.returncode == 0) == all(rep["checks"].values())
    assert len(rep["samples"]) >= 4, rep["samples"]
    samples = rep["samples"]
    assert all(s["onboard_rss_mib"] and s["onboard_rss_mib"] > 10 for s in samples)
    assert all(s["sim_rss_mib"] and s["sim_rss_mib"] > 10 for s in samples)
    # The runtime's rolling latency figures arrived over the GCS link.
    assert any(s["tick_p99_ms"] is not None and s["tick_p99_ms"] > 0 for s in samples)
    assert any(s["scan_to_latent_p99_ms"] is not None and s["scan_to_latent_p99_ms"] > 0 for s in samples)
    assert rep["ticks"] > 500 and rep["onboard_summary"]["timings_ms"]["tick"]["n"] > 0
    # Counted from the SITL's log (its "collisions: N" line) and placed in time; whether the flight was clean
    # is the endurance verdict's business, not this test's (30 s of the go-to-goal test agent).
    assert isinstance(rep["collisions"], int) and rep["collisions"] == len(rep["collision_times_s"])
    assert rep["checks"]["no collision"] == (rep["collisions"] == 0)
    assert len(rep["windows"]) >= 2 and {"tick_p50_ms", "tick_p99_ms", "onboard_rss_mib"} <= set(
        rep["windows"][0]
    )
    md = (out / "endurance.md").read_text()
    assert "| window min |" in md and "missed deadlines" in md
    assert processes_mentioning(str(tmp_path)) == []


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.timeout(180)
def test_ctrl_c_stops_every_process_and_reports(tmp_path: Path) -> None:
    out = tmp_path / "endurance"
    proc = _run(out, "--duration-s", "600")
    deadline = time.monotonic() + 120.0
    # Interrupt once the flight is sampled: both processes are up then.
    while time.monotonic() < deadline and not processes_mentioning(str(out / "onboard_summary.json")):
        time.sleep(0.5)
    time.sleep(8.0)
    proc.send_signal(signal.SIGINT)
    text = proc.communicate(timeout=60)[0].decode(errors="replace")
    assert proc.returncode == 1, text[-3000:]
    rep = json.loads((out / "endurance.json").read_text())
    assert rep["interrupted"] and not rep["passed"]
    assert processes_mentioning(str(tmp_path)) == []
