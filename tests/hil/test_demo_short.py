"""``latentpilot-demo --short``, the CI mode of the SITL demo, as a user runs it: a subprocess, both parts,
the report files, exit 0, and no process left behind.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.hil.hil_helpers import processes_mentioning

pytestmark = [pytest.mark.slow, pytest.mark.network]
pytest.importorskip("mujoco")


@pytest.mark.timeout(290)
def test_demo_short_mode_passes_writes_its_reports_and_leaves_nothing_running(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "hil.sim_demo", "--short", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=270,
    )
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-4000:]
    # The summary: every client check of part 1, then part 2's mission line and the verdict.
    for check in ("boots_in_hold", "offboard_refused_without_stream", "hover_within_0.2m", "auto_disarmed"):
        assert f"PASS  {check}" in text
    assert "FAIL" not in text
    assert "goals 1/1" in text and "collisions: 0" in text
    assert text.rstrip().endswith("demo OK")
    # The report files.
    part1 = json.loads((out / "report.json").read_text())
    assert part1["checks"] and all(part1["checks"].values()) and not part1["error"]
    summary = json.loads((out / "onboard_summary.json").read_text())
    assert summary["ok"] and summary["goals_reached"] == 1 and summary["reason"] == "mission complete, landed"
    assert (out / "flight.tlog").stat().st_size > 10_000
    # The collision count comes from the simulator's summary file, not its log.
    sitl = json.loads((out / "sitl_mission_summary.json").read_text())
    assert sitl["collision_count"] == 0 and sitl["sim_time_s"] > 5.0
    report_md = (out / "report" / "report.md").read_text()
    assert "png" in report_md
    assert list((out / "report").glob("*.png"))
    # The flight recording (the test set-up installs rerun-sdk): the runtime's own counts say nothing was
    # dropped, the file holds what it says, and the demo ends with the command that opens it.
    rec = summary["recording"]
    assert rec["path"] == str(out / "flight.rrd") and not rec["writer_error"]
    assert rec["queued"]["tick"] == summary["ticks"] and rec["queued"]["scan"] == summary["scans_integrated"]
    assert sum(rec["dropped"].values()) == 0 and sum(rec["dropped_by_writer"].values()) == 0
    assert rec["written"] == rec["queued"]
    assert (out / "flight.rrd").stat().st_size == rec["bytes"] > 100_000
    assert f"latentpilot-view {out / 'flight.rrd'}" in text
    # Every SITL, onboard runtime and ground station it started is gone.
    assert processes_mentioning(str(tmp_path)) == []
