"""The ground station against the real SITL server over loopback.

1. A short flight (arm, takeoff via COMMAND_LONG 22, land) flown by a plain pymavlink client on the API link
   while ``latentpilot-gcs --plain`` records the GCS link; then the post-flight report from that tlog.
2. The monitor's own operator commands on the GCS link get their COMMAND_ACKs from the SITL.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from groundstation.monitor import Monitor, MonitorConfig
from groundstation.report import build_report, load_flight
from hil.px4_client import Px4Client
from hil.sim_demo import start_sitl, stop_process

pytestmark = [pytest.mark.slow, pytest.mark.network]

MIS_TAKEOFF_ALT_M = 2.5
_ON_GROUND = 1


@contextmanager
def sitl(ports: dict[str, int], tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    proc = start_sitl(
        "empty",
        0,
        ports=ports,
        extra=["--no-lidar", "--metadata", str(tmp_path / "os1.json")],
        log_path=tmp_path / "sitl.log",
    )
    try:
        yield proc
    finally:
        stop_process(proc)


def test_recorded_sitl_flight_and_its_report(udp_ports: dict[str, int], tmp_path: Path) -> None:
    tlog = tmp_path / "flight.tlog"
    gcs = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "groundstation.monitor",
            "--host",
            "127.0.0.1",
            "--port",
            str(udp_ports["gcs"]),
            "--plain",
            "--tlog",
            str(tlog),
            "--duration",
            "55",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        with sitl(udp_ports, tmp_path) as proc:
            client = Px4Client(port=udp_ports["onboard"])
            client.abort_reason = lambda: (
                f"SITL exited {proc.returncode}" if proc.poll() is not None else None
            )
            tel = client.tel
            try:
                client.wait_healthy(20.0)
                assert client.arm(True) == 0
                # Takeoff with NaN altitude: PX4 climbs to MIS_TAKEOFF_ALT and switches to Hold.
                assert client.command_long(22, -1, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
                client.wait(
                    lambda: tel.mode == "AUTO.LOITER" and -tel.position_ned_m[2] > 2.3, 15.0, "takeoff"
                )
                client.pump(1.0)
                assert client.command_long(21) == 0
                client.wait(
                    lambda: tel.landed_state == _ON_GROUND and not tel.armed, 20.0, "landed, disarmed"
                )
                client.pump(1.0)
            finally:
                client.close()
        gcs.terminate()  # SIGTERM: the station must shut down cleanly and close the log
        out, _ = gcs.communicate(timeout=15)
    finally:
        if gcs.poll() is None:
            gcs.kill()
            gcs.communicate()
    assert gcs.returncode == 0, out
    assert "mode=AUTO.TAKEOFF" in out and "mode=AUTO.LAND" in out, out[-3000:]
    assert "[autopilot INFO] Armed by external command" in out

    log = load_flight(tlog)
    assert log.message_counts.get("HEARTBEAT", 0) > 5 and len(log.t_pos) > 200

    rep = build_report(tlog, tmp_path / "report", world_kind="empty", world_seed=0)
    for name in ("trajectory", "altitude", "speed", "setpoint_rate", "onboard_health", "modes"):
        png = rep.figures[name]
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    s = rep.summary
    assert s["max_altitude_m"] == pytest.approx(MIS_TAKEOFF_ALT_M, abs=0.3)
    assert s["min_altitude_m"] < 0.3
    assert 0.3 < s["max_speed_m_s"] < 5.0
    modes = list(dict.fromkeys(s["modes"]))
    assert modes[:2] == ["AUTO.LOITER", "AUTO.TAKEOFF"] and "AUTO.LAND" in modes
    assert s["setpoint_rate_hz_median_armed"] > 20  # the autopilot's attitude setpoint at its 50 Hz stream
    md = rep.markdown.read_text()
    m = re.search(r"\| max altitude \| ([0-9.]+) m \|", md)
    assert m is not None and float(m.group(1)) == pytest.approx(MIS_TAKEOFF_ALT_M, abs=0.3)
    assert "| AUTO.TAKEOFF | yes |" in md and "AUTO.LAND" in md
    assert "![trajectory](trajectory.png)" in md


def test_monitor_commands_are_acknowledged_by_the_sitl(udp_ports: dict[str, int], tmp_path: Path) -> None:
    cfg = MonitorConfig(url=f"udpin:127.0.0.1:{udp_ports['gcs']}", tlog_path=tmp_path / "cmd.tlog")
    with Monitor(cfg) as mon, sitl(udp_ports, tmp_path):
        assert mon.wait_for(lambda s: s.mode == "AUTO.LOITER" and s.home_alt_amsl_m is not None, 20.0)
        # Arming can be refused for a moment after boot while the estimator settles (pre-arm checks).
        deadline = time.monotonic() + 10.0
        arm = mon.run_command("arm")
        while not arm.accepted and time.monotonic() < deadline:
            mon.poll(0.5)
            arm = mon.run_command("arm")
        assert arm.accepted, arm.describe()
        assert mon.wait_for(lambda s: s.armed, 3.0)
        # No setpoint stream: PX4 refuses Offboard, and the station reports the refusal.
        offboard = mon.run_command("offboard")
        assert offboard.done and not offboard.accepted and offboard.result is not None
        takeoff = mon.run_command("takeoff", altitude_m=1.5)
        assert takeoff.accepted, takeoff.describe()
        assert mon.wait_for(lambda s: s.mode == "AUTO.TAKEOFF", 3.0)
        assert mon.wait_for(lambda s: s.altitude_m > 0.5, 5.0)
        hold = mon.run_command("hold")
        assert hold.accepted, hold.describe()
        assert mon.wait_for(lambda s: s.mode == "AUTO.LOITER", 3.0)
        land = mon.run_command("land")
        assert land.accepted, land.describe()
        assert mon.wait_for(lambda s: s.mode == "AUTO.LAND", 3.0)
        assert mon.state.setpoint_rate_hz() > 20
    events = [text for _, text in mon.events]
    assert any(e.startswith("arm: ACCEPTED") for e in events)
    assert any(e.startswith("land: ACCEPTED") for e in events)
    cmds = [(name, res) for _, name, res in load_flight(tmp_path / "cmd.tlog").commands]
    assert ("takeoff", "ACCEPTED") in cmds and ("land", "ACCEPTED") in cmds
