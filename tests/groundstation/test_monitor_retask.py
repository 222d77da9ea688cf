"""The station's retasking client (goto, mission upload) against a loopback vehicle: a fake PX4 heartbeat plus the
onboard computer's real goal checks and mission-protocol server (``onboard.goal_input``, ``onboard.mission_upload``)
answering as component 191, the way the SITL's forwarding delivers them.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from groundstation.mission_client import mission_result_name
from groundstation.monitor import Monitor, MonitorConfig, ScriptedCommand
from onboard.goal_input import FrameContext, GoalLimits, GoalRefused, goal_from_position
from onboard.mission import GoalSequencer, MissionMap
from onboard.mission_upload import MissionServer
from tests.conftest import free_udp_ports

pytestmark = pytest.mark.network

M = mavlink2
FloatArray = npt.NDArray[np.float64]
ROOM = MissionMap(np.array([-9.5, -9.5, 0.5]), np.array([9.5, 9.5, 5.5]))


class FakeVehicle:
    """Speaks first to the station's port; the autopilot's heartbeat from (1, 1), goals answered from (1, 191)."""

    def __init__(self, gcs_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.dest = ("127.0.0.1", gcs_port)
        self.autopilot = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.onboard = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[Any] = []
        self.goals = GoalSequencer([(6.0, 0.0, 1.5)])
        self.limits = GoalLimits(ROOM, 20.0)
        self.position = np.array([0.0, 0.0, 1.5])
        self.server = MissionServer(self)
        self.drop: dict[str, int] = {}  # message type -> how many more to lose on the way in
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    # the onboard runtime's side of the mission protocol (mission_upload.GoalAuthority)
    def frame_context(self) -> FrameContext:
        return FrameContext()

    def check_phase(self) -> None:
        pass

    def check_goal(self, goal_enu_m: FloatArray) -> None:
        self.limits.check(goal_enu_m, self.position)

    def accept_goals(self, goals_enu_m: list[FloatArray]) -> None:
        self.goals.replace(goals_enu_m)
        self._text("mission upload accepted")

    def current_goals(self) -> tuple[list[FloatArray], int]:
        return self.goals.goals_enu_m, self.goals.index

    def start(self) -> FakeVehicle:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def _send(self, msg: Any, mav: mavlink2.MAVLink) -> None:
        self.sock.sendto(msg.pack(mav), self.dest)

    def _text(self, text: str) -> None:
        self._send(mavlink2.MAVLink_statustext_message(4, text.encode()[:50], 0, 0), self.onboard)

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.05
                self._send(self.autopilot.heartbeat_encode(2, 12, 1, 0, 4), self.autopilot)
            reply = self.server.service()
            for note in reply.notes:
                self._text(note)
            for out in reply.messages:
                self._send(out, self.onboard)
            try:
                data, _ = self.sock.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            for msg in self.parser.parse_buffer(data) or []:
                self._on_message(msg)

    def _on_message(self, msg: Any) -> None:
        mtype = msg.get_type()
        if self.drop.get(mtype, 0) > 0:
            self.drop[mtype] -= 1
            return
        self.received.append(msg)
        if getattr(msg, "target_component", None) != 191:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "COMMAND_INT" and msg.command == M.MAV_CMD_DO_REPOSITION:
            result = M.MAV_RESULT_ACCEPTED
            try:
                goal = goal_from_position(msg.frame, msg.x, msg.y, msg.z, int_xy=True)
                self.limits.check(goal, self.position)
                self.goals.replace([goal])
                self._text("DO_REPOSITION accepted")
            except GoalRefused as exc:
                self._text(f"DO_REPOSITION refused: {exc.reason}"[:49])
                result = exc.command_result
            self._send(mavlink2.MAVLink_command_ack_message(msg.command, result, 0, 0, *src), self.onboard)
        elif mtype.startswith("MISSION_"):
            reply = self.server.handle(msg, *src)
            for note in reply.notes:
                self._text(note[:49])
            for out in reply.messages:
                self._send(out, self.onboard)


@pytest.fixture
def rig():
    (port,) = free_udp_ports(1)
    mon = Monitor(MonitorConfig(url=f"udpin:127.0.0.1:{port}", ack_timeout_s=0.3, mission_timeout_s=0.3))
    vehicle = FakeVehicle(port).start()
    try:
        assert mon.wait_for(lambda s: s.autopilot.heartbeats >= 2, 5.0)
        yield mon, vehicle
    finally:
        vehicle.stop()
        mon.close()


def _wait_done(mon: Monitor, handle: Any, timeout_s: float = 5.0) -> Any:
    end = time.monotonic() + timeout_s
    while not handle.done and time.monotonic() < end:
        mon.poll(0.05)
    assert handle.done, handle.describe()
    mon.poll(0.1)  # a STATUSTEXT that raced its ACK
    return handle


def test_goto_is_a_command_int_in_local_ned_to_the_onboard_computer(rig: tuple[Monitor, FakeVehicle]) -> None:
    mon, vehicle = rig
    h = _wait_done(mon, mon.goto((2.0, 3.0, 1.5)))
    assert h.accepted and h.reason == "DO_REPOSITION accepted", h.describe()
    (cmd,) = [m for m in vehicle.received if m.get_type() == "COMMAND_INT"]
    assert (cmd.target_system, cmd.target_component, cmd.frame) == (1, 191, M.MAV_FRAME_LOCAL_NED)
    assert cmd.command == M.MAV_CMD_DO_REPOSITION
    # ENU (east 2, north 3, up 1.5) is NED x 3 m, y 2 m (times 1e4), z -1.5 m.
    assert (cmd.x, cmd.y, cmd.z) == (30000, 20000, -1.5)
    assert cmd.param1 == -1.0 and math.isnan(cmd.param4)
    np.testing.assert_allclose(vehicle.goals.goal_enu_m, [2.0, 3.0, 1.5])


def test_a_refused_goto_reports_the_result_and_the_reason(rig: tuple[Monitor, FakeVehicle]) -> None:
    mon, vehicle = rig
    h = _wait_done(mon, mon.goto((15.0, 0.0, 1.5)))
    assert h.result == M.MAV_RESULT_DENIED and not h.accepted
    assert h.reason.startswith("DO_REPOSITION refused: (15.00, 0.00, 1.50) m is")
    assert "DENIED" in h.describe() and "refused" in h.describe()
    np.testing.assert_allclose(vehicle.goals.goal_enu_m, [6.0, 0.0, 1.5])


def test_mission_upload_with_a_lost_count_and_a_lost_item(rig: tuple[Monitor, FakeVehicle]) -> None:
    mon, vehicle = rig
    vehicle.drop = {"MISSION_COUNT": 1, "MISSION_ITEM_INT": 1}
    goals = [(1.0, 2.0, 1.5), (-2.0, 3.0, 2.0), (0.0, -4.0, 1.0)]
    h = _wait_done(mon, mon.upload_mission(goals))
    assert h.accepted, h.describe()
    assert h.retries >= 1  # the station resent the lost MISSION_COUNT
    assert h.items_sent == 4  # three items, one of them twice: the vehicle re-requested the lost one
    np.testing.assert_allclose(vehicle.goals.goals_enu_m, goals)
    items = [m for m in vehicle.received if m.get_type() == "MISSION_ITEM_INT"]
    assert all((m.frame, m.command, m.target_component) == (M.MAV_FRAME_LOCAL_NED, 16, 191) for m in items)
    assert (items[0].x, items[0].y, items[0].z) == (20000, 10000, -1.5)
    assert h.describe().startswith("mission: ACCEPTED (3 goals")


def test_a_refused_mission_reports_the_item_and_the_reason(rig: tuple[Monitor, FakeVehicle]) -> None:
    mon, vehicle = rig
    h = _wait_done(mon, mon.upload_mission([(1.0, 1.0, 1.5), (1.0, 1.0, 9.0)]))
    assert h.done and h.result == M.MAV_MISSION_INVALID and h.result_name == "INVALID"
    assert h.reason.startswith("mission upload refused (MAV_MISSION_INVALID)"), h.describe()
    np.testing.assert_allclose(vehicle.goals.goals_enu_m, [[6.0, 0.0, 1.5]])


def test_an_upload_nobody_answers_times_out() -> None:
    (port,) = free_udp_ports(1)
    cfg = MonitorConfig(url=f"udpout:127.0.0.1:{port}", mission_timeout_s=0.05, mission_retries=2)
    with Monitor(cfg) as mon:
        h = _wait_done(mon, mon.upload_mission([(1.0, 1.0, 1.5)]), timeout_s=3.0)
    assert h.result is None and h.result_name == "NO_ACK" and h.retries == 2


def test_scripted_goal_commands_parse_with_units_and_refuse_bad_input() -> None:
    assert ScriptedCommand.parse("goto:0,4,1.5@20") == ScriptedCommand("goto", 20.0, ((0.0, 4.0, 1.5),))
    m = ScriptedCommand.parse("mission: 2,2,1.5 ; -2,2,2 ;")
    assert m.goals_enu_m == ((2.0, 2.0, 1.5), (-2.0, 2.0, 2.0)) and m.at_s is None
    for bad, message in [
        ("goto", "goto needs goals"),
        ("goto:1,2", "three numbers E,N,U"),
        ("goto:1,2,3;4,5,6", "goto takes one goal"),
        ("mission:1,2,nan", "finite"),
        ("mission:1,x,3", "three numbers"),
        ("land:1,2,3", "unknown command"),
        ("goto:1,2,3@soon", "number of seconds"),
    ]:
        with pytest.raises(ValueError, match=message):
            ScriptedCommand.parse(bad)
    assert mission_result_name(None) == "NO_ACK" and mission_result_name(0) == "ACCEPTED"


def test_cli_goto_and_mission_print_their_results() -> None:
    (port,) = free_udp_ports(1)
    vehicle = FakeVehicle(port).start()
    try:
        proc = subprocess.run(
            [
                sys.executable, "-m", "groundstation.monitor", "--host", "127.0.0.1", "--port", str(port),
                "--plain", "--no-tlog", "--duration", "4",
                "--command", "goto:1,2,1.5", "--command", "mission:1,1,1.5;2,2,2", "--command", "goto:30,0,1.5",
            ],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        vehicle.stop()
    out = proc.stdout
    assert "[gcs] command goto: ACCEPTED" in out, out[-3000:]
    assert "[gcs] command mission: ACCEPTED (2 goals" in out, out[-3000:]
    assert "[gcs] command goto: DENIED" in out and "DO_REPOSITION refused" in out, out[-3000:]
    assert proc.returncode == 1  # not every scripted command was accepted
    np.testing.assert_allclose(vehicle.goals.goals_enu_m, [[1.0, 1.0, 1.5], [2.0, 2.0, 2.0]])
