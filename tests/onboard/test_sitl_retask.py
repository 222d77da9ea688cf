"""Retasking in flight, end to end over loopback: the SITL server, ``latentpilot-onboard`` and the ground station's
``Monitor`` as they are deployed (the GCS talks to the autopilot's GCS port; PX4-style forwarding carries its
goto and mission upload to component 191 and the answers back).

One flight in the empty fixture room, start-up goal 5 m east. In flight: a goto outside the map is refused with
its reason; a three-goal mission upload is accepted and its first two goals are flown; a goto then replaces the
remaining goal and is reached; the runtime lands at the end as configured. (The goto comes before the upload's
last goal because the runtime hovers only ``hover_at_end_s`` = 2 s at a last goal before it asks for Land.)
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.monitor import Monitor, MonitorConfig
from groundstation.state import GcsState
from hil.sim_demo import start_sitl, stop_process
from hil.udp_relay import UdpRelay
from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from tests.conftest import free_udp_ports

pytestmark = [pytest.mark.slow, pytest.mark.network]

START_GOAL = (5.0, 0.0, 1.5)
MISSION = ((3.0, 4.0, 2.0), (-3.0, 4.0, 1.5), (-3.0, -4.0, 1.5))
GOTO = (1.0, 0.0, 1.5)
MAP = {"bounds_enu_m": [[-9.5, -9.5, 0.5], [9.5, 9.5, 5.5]]}


@pytest.fixture
def flight(tmp_path: Path) -> Iterator[tuple[Monitor, subprocess.Popen[bytes], Path, Path]]:
    ob, ob_bind, gcs, gcs_bind, sim_lidar, onboard_lidar = free_udp_ports(6)
    enc, agent = tmp_path / "encoder.onnx", tmp_path / "agent.onnx"
    build_test_encoder(enc)
    build_go_to_goal_agent(agent, a_max_m_s2=3.0)
    meta, map_path, summary = tmp_path / "os1.json", tmp_path / "map.json", tmp_path / "summary.json"
    map_path.write_text(json.dumps(MAP))
    sitl_log, onboard_log = tmp_path / "sitl.log", tmp_path / "onboard.log"
    mon = Monitor(MonitorConfig(url=f"udpin:127.0.0.1:{gcs}"))
    procs: list[subprocess.Popen[bytes]] = []
    relay = None
    try:
        procs.append(
            start_sitl(
                "empty",
                0,
                ports={
                    "onboard": ob,
                    "onboard_bind": ob_bind,
                    "gcs": gcs,
                    "gcs_bind": gcs_bind,
                    "lidar": sim_lidar,
                },
                extra=["--metadata", str(meta)],
                log_path=sitl_log,
            )
        )
        relay = UdpRelay(sim_lidar, onboard_lidar)
        end = time.monotonic() + 20
        while not meta.exists() and time.monotonic() < end:
            mon.poll(0.1)
        assert meta.exists(), sitl_log.read_text()
        goal = ",".join(str(v) for v in START_GOAL)
        cmd = [
            sys.executable, "-m", "onboard.cli",
            "--autopilot", f"udpin:127.0.0.1:{ob}",
            "--lidar-host", "127.0.0.1", "--lidar-port", str(onboard_lidar), "--lidar-metadata", str(meta),
            "--lidar-clock", "autopilot",
            "--encoder", str(enc), "--agent", str(agent),
            "--goals", goal, "--map", str(map_path), "--max-goal-range", "15",
            "--summary-json", str(summary), "--duration", "150",
        ]  # fmt: skip
        with open(onboard_log, "wb") as log:
            procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        yield mon, procs[-1], summary, onboard_log
    finally:
        mon.close()
        if relay is not None:
            relay.close()
        for p in reversed(procs):
            stop_process(p)


def _wait(
    mon: Monitor, predicate: Callable[[GcsState], bool], timeout_s: float, what: str, log: Path
) -> None:
    if not mon.wait_for(predicate, timeout_s):
        texts = [t.text for t in list(mon.state.statustexts)[-10:]]
        raise AssertionError(
            f"no {what} within {timeout_s} s; texts {texts}; onboard log {log.read_text()[-2000:]}"
        )


def _near(goal: tuple[float, float, float], radius_m: float = 1.0) -> Callable[[GcsState], bool]:
    def near(s: GcsState) -> bool:
        pos = s.position_enu_m
        return bool(np.all(np.isfinite(pos))) and math.dist(pos.tolist(), goal) < radius_m

    return near


def _said(text: str) -> Callable[[GcsState], bool]:
    """The onboard computer's STATUSTEXT contains ``text``."""

    def said(s: GcsState) -> bool:
        return any(t.component == 191 and text in t.text for t in s.statustexts)

    return said


def test_goto_and_mission_upload_in_flight_are_flown_and_a_bad_goal_refused(
    flight: tuple[Monitor, Any, Path, Path],
) -> None:
    mon, onboard, summary_path, log = flight
    _wait(mon, lambda s: s.mode == "OFFBOARD" and s.speed_m_s > 0.5, 60, "the mission under way", log)

    bad = mon.wait(mon.goto((20.0, 0.0, 1.5)), 5.0)
    mon.poll(0.3)  # its STATUSTEXT, should it have come after the ACK
    assert bad.done and not bad.accepted and bad.result_name == "DENIED", bad.describe()
    assert "outside the map" in bad.reason, bad.describe()

    up = mon.upload_mission(MISSION)
    end = time.monotonic() + 10.0
    while not up.done and time.monotonic() < end:
        mon.poll(0.05)
    assert up.accepted, up.describe()
    # The runtime says when it counts a goal (within 1 m); the station's own view of the position agrees.
    _wait(mon, _said("goal 1 of 3 reached"), 25, "the first uploaded goal", log)
    assert _near(MISSION[0], 1.3)(mon.state)
    _wait(mon, _said("goal 2 of 3 reached"), 25, "the second uploaded goal", log)
    assert _near(MISSION[1], 1.3)(mon.state)

    goto = mon.wait(mon.goto(GOTO), 5.0)
    assert goto.accepted, goto.describe()
    _wait(mon, _said("goal 3 of 3 reached"), 25, "the goto goal", log)
    assert _near(GOTO, 1.3)(mon.state)

    try:
        code = onboard.wait(30)  # hover at the goal, land (the configured end), exit
    except subprocess.TimeoutExpired:
        pytest.fail(f"the onboard runtime did not finish; {log.read_text()[-3000:]}")
    assert code == 0, log.read_text()[-3000:]
    summary = json.loads(summary_path.read_text())
    assert summary["reason"] == "mission complete, landed", summary["events"][-10:]
    assert summary["goals_retasked"] == 2
    # Two goals of the upload, then the goto that replaced its third: three of three.
    assert (summary["goals_reached"], summary["goals_total"]) == (3, 3), summary["events"][-20:]
    events = summary["events"]
    assert any("DO_REPOSITION refused: (20.00, 0.00, 1.50) m is outside the map" in e for e in events)
    assert any("DO_REPOSITION accepted: goal (1.00, 0.00, 1.50) m ENU" in e for e in events)
    assert any("mission upload accepted: goal (3.00, 4.00, 2.00) m ENU (+2 more)" in e for e in events)
