"""The timing check on a few recorded frames: it replays them through the flying code and judges a budget."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from hil.timing_check import judge, main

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
    assert set(lat) == {"tsdf", "encoder", "agent", "guard", "convert_and_encode", "total"}
    # The total is the sum of its parts (plus a little bookkeeping), never less.
    parts = sum(lat[k]["p50"] for k in ("tsdf", "encoder", "agent", "guard", "convert_and_encode"))
    assert lat["total"]["p50"] >= 0.9 * parts
    assert report["ticks"]["ticks"] == 50
    # ...and an impossible one fails, from the same recorded scans (cached, not re-flown).
    assert cache.exists()
    assert main([*args, "--budget-p99-ms", "0.001"]) == 1
    assert json.loads(out.read_text())["passed"] is False


def _summary(n: int = 10) -> dict:
    stage = {"n": n, "p50": 1.0, "p99": 2.0, "max": 3.0, "mean": 1.2}
    return {
        "phase": "hover_end",
        "reason": "duration 10 s elapsed",
        "timings_ms": {
            "tsdf": stage,
            "encoder": stage,
            "scan_received_to_latent": {"n": n, "p50": 4.0, "p99": 6.0, "max": 9.0, "mean": 4.5},
            "agent_and_convert": stage,
            "tick": {"n": n, "p50": 0.5, "p99": 1.5, "max": 2.5, "mean": 0.6},
            "tick_start_jitter": stage,
        },
    }


def test_live_latency_adds_scan_to_latent_and_the_tick_and_refuses_empty_flights() -> None:
    from hil.timing_check import live_latency

    lat = live_latency(_summary())
    assert set(lat) == {"tsdf", "encoder", "scan_to_latent", "agent_and_convert", "tick", "total"}
    assert lat["total"] == {"p50": 4.5, "p99": 7.5, "max": 11.5, "mean": 5.1}
    no_scans = _summary()
    no_scans["timings_ms"]["tsdf"] = {"n": 0}
    no_scans["timings_ms"]["scan_received_to_latent"] = {"n": 0}
    with pytest.raises(ValueError, match="no samples for tsdf, scan_to_latent"):
        live_latency(no_scans)


@pytest.mark.slow
@pytest.mark.network
def test_live_timing_check_flies_the_runtime_against_sitl_and_reports_the_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "live.json"
    core = str(max(os.sched_getaffinity(0)))
    args = ["--live", "--cores", core, "--live-seconds", "20", "--live-out", str(tmp_path / "flight")]
    code = main([*args, "--json", str(out), "--budget-p99-ms", "1000", "--max-deadline-misses", "100000"])
    captured = capsys.readouterr()
    text = captured.out
    assert code == 0, text + captured.err
    report = json.loads(out.read_text())
    assert report["mode"] == "live" and report["passed"] is True and report["cores"] == [int(core)]
    lat = report["latency_ms"]
    assert set(lat) == {"tsdf", "encoder", "scan_to_latent", "agent_and_convert", "tick", "total"}
    # Queueing, TSDF and encoder all lie between a scan's arrival and its latent (scan by scan, so also in
    # every percentile).
    for k in ("p50", "max"):
        assert lat["scan_to_latent"][k] >= max(lat["tsdf"][k], lat["encoder"][k])
    assert lat["total"]["p99"] == pytest.approx(lat["scan_to_latent"]["p99"] + lat["tick"]["p99"])
    flight = report["flight"]
    # 10 Hz LiDAR for most of 20 s; each onboard thread was pinned to the one core.
    assert flight["scans_integrated"] > 30
    assert flight["onboard_thread_cores"] == [[int(core)]]
    ticks = report["ticks"]
    assert ticks["ticks"] > 200 and ticks["rate_hz"] == 50.0
    assert {"p50", "p99", "max"} <= set(ticks["start_lateness_ms"])
    for row in ("tsdf", "encoder", "scan_to_latent", "agent_and_convert", "tick", "total"):
        assert row in text
    assert "PASS: total p99" in text
    # The same flight's figures judged against an impossible budget, or a zero deadline allowance, fail.
    assert judge(lat, ticks, 0.001, 100000)[0] is False
    assert judge(lat, ticks, 1000.0, 0)[0] is (ticks["deadline_misses"] == 0)
    assert "FAIL: total p99" in judge(lat, ticks, 0.001, 0)[1]
