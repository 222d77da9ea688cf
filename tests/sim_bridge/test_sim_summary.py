"""``latentpilot-sim --summary-json``: the run summary a harness reads instead of the simulator's log."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from sim_bridge.summary import read_sim_summary

pytestmark = [pytest.mark.slow, pytest.mark.network]

_MAIN_AUTO, _SUB_LAND = 4, 6


def _start(ports: dict[str, int], tmp_path: Path, *extra: str) -> tuple[subprocess.Popen[bytes], Path]:
    log = tmp_path / "sitl.log"
    cmd = [
        sys.executable, "-m", "sim_bridge.server",
        "--onboard-port", str(ports["onboard"]), "--onboard-bind-port", str(ports["onboard_bind"]),
        "--gcs-port", str(ports["gcs"]), "--gcs-bind-port", str(ports["gcs_bind"]),
        "--lidar-port", str(ports["lidar"]), "--metadata", str(tmp_path / "meta.json"),
        *extra,
    ]  # fmt: skip
    with log.open("wb") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
    return proc, log


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _set_mode_land(ports: dict[str, int], deadline_s: float) -> None:
    """Waits for the SITL's heartbeat, then switches it to Land (accepted while disarmed, as on PX4)."""
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{ports['onboard']}", source_system=255, source_component=190
    )
    try:
        hb = conn.wait_heartbeat(timeout=deadline_s)
        assert hb is not None, "no heartbeat from the SITL"
        # The SITL speaks first to the onboard port; it answers whoever talks to its bound port.
        target = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{ports['onboard_bind']}", source_system=255, source_component=190
        )
        try:
            end = time.monotonic() + 10.0
            while time.monotonic() < end:
                target.mav.command_long_send(
                    1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                    mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, _MAIN_AUTO, _SUB_LAND, 0, 0, 0, 0,
                )  # fmt: skip
                ack = target.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
                if ack is not None and ack.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE:
                    assert ack.result == 0, f"DO_SET_MODE refused: {ack.result}"
                    return
            raise AssertionError("no COMMAND_ACK for DO_SET_MODE")
        finally:
            target.close()
    finally:
        conn.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_signal_leaves_a_summary_with_the_collision_modes_and_counters(
    udp_ports: dict[str, int], tmp_path: Path, sig: int
) -> None:
    # GIVEN a SITL whose vehicle boots with its hull in the wall (a collision at the first step) and a client
    # that switches it to Land WHEN a harness stops it with SIGTERM (or Ctrl-C, SIGINT) THEN it exits cleanly and its summary
    # says what the log says, plus the mode changes and the counters.
    summary_path = tmp_path / "out" / "sim_summary.json"  # a directory that does not exist yet
    proc, log = _start(
        udp_ports, tmp_path, "--world", "wall_ahead", "--spawn", "0,2.85", "--no-lidar",
        "--summary-json", str(summary_path),
    )  # fmt: skip
    try:
        _set_mode_land(udp_ports, deadline_s=120.0)  # a first start may compile the kernels
        time.sleep(0.3)
    finally:
        code = _stop(proc, sig)
    text = log.read_text()
    assert code == 0, text[-3000:]
    s = read_sim_summary(summary_path)
    assert s.collision_count == len(s.collisions) > 0
    hit = s.collisions[0]
    assert hit.geom == "wall_ahead" and hit.t_s < 0.01
    assert hit.pos_enu_m[1] == pytest.approx(2.85, abs=0.05)
    assert [m.mode for m in s.modes] == ["Hold", "Land"]
    assert s.modes[0].t_s == 0.0 and 0.0 < s.modes[1].t_s <= s.sim_time_s
    assert s.sim_time_s > 0.3 and s.wall_s > 0.0
    assert s.real_time_factor == pytest.approx(s.sim_time_s / s.wall_s)
    assert s.lidar_packets == 0
    assert s.counters["received"] >= 1 and s.counters["malformed"] == 0
    assert {"lag_events", "lidar_send_errors", "mode_changes_dropped"} <= set(s.counters)
    # The log lines people read stay, and agree with the file.
    assert f"collisions: {s.collision_count}" in text
    assert text.count("collision at t=") == s.collision_count


def test_an_unwritable_summary_path_is_one_line_and_exit_status_1(
    udp_ports: dict[str, int], tmp_path: Path
) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    proc, log = _start(
        udp_ports,
        tmp_path,
        "--no-lidar",
        "--duration",
        "0.2",
        "--summary-json",
        str(blocker / "summary.json"),
    )
    try:
        proc.wait(120.0)
    finally:
        code = _stop(proc)
    text = log.read_text()
    assert code == 1, text[-3000:]
    assert "latentpilot-sim: cannot write the summary to" in text
    assert "Traceback" not in text
