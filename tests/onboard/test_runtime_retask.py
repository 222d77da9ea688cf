"""Goals from the ground station in flight (DO_REPOSITION, mission upload), tick by tick through OnboardRuntime.

The rig and fakes are ``test_runtime.py``'s (the real ``PilotCore`` on the test models, a fake PX4 link, a fake
estimator). Commands and mission messages reach the runtime as the link delivers them, in a ``PollResult``;
the fake link records the COMMAND_ACKs, the mission-protocol answers and the STATUSTEXTs. "Flown" means the
setpoints are the agent's for the new goal and reaching it advances the mission as for a start-up goal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from onboard.core import PilotCore
from onboard.io.autopilot_link import IncomingCommand, IncomingMissionMessage, PollResult
from onboard.mission import KeepOut, MissionMap
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import load_models
from onboard.runtime import OnboardRuntime, Phase, RuntimeConfig
from tests.onboard.test_runtime import GOAL, NO_RECOVERY, ON_GROUND, Rig, assert_agent, sim_lidar, state

M = mavlink2
GCS = (255, 190)
ROOM = MissionMap(
    np.array([-9.5, -9.5, 0.5]),
    np.array([9.5, 9.5, 5.5]),
    (KeepOut("pillar", np.array([-0.9, 3.1, 0.0]), np.array([0.9, 4.9, 6.0])),),
)


@pytest.fixture(scope="module")
def geometry() -> LidarGeometry:
    return LidarGeometry.from_metadata_json(sim_lidar.metadata_json(sim_lidar.make_sensor_info()))


@pytest.fixture
def core(models: tuple[Path, Path], geometry: LidarGeometry) -> PilotCore:
    return PilotCore(load_models(*models), geometry, NO_RECOVERY)


class RetaskRig(Rig):
    """``Rig`` with a mission map, and a link that delivers queued commands and records the answers."""

    def __init__(self, core: PilotCore, config: RuntimeConfig | None = None, **kw: Any) -> None:
        super().__init__(core, config, **kw)
        self.rt = OnboardRuntime(
            self.link,
            self.lidar,
            core,
            self.est,
            self.goals,
            self.config,
            clock=self.clock,
            threaded_perception=False,
            mission_map=ROOM,
        )
        self.inbox: list[Any] = []
        self.acks: list[tuple[int, int]] = []
        self.mission_out: list[Any] = []
        link: Any = self.link
        link.sample_source = self._deliver
        link.send_command_ack = lambda cmd, result: self.acks.append((cmd.command, int(result)))
        link.send_mission_message = self._record_mission_message
        link.global_origin = None
        link.home_alt_amsl_m = None

    def _record_mission_message(self, msg: Any) -> bool:
        self.mission_out.append(msg)
        return True

    def _deliver(self, now: float) -> PollResult:
        res = PollResult()
        for item in self.inbox:
            if isinstance(item, IncomingCommand):
                res.incoming_commands.append(item)
            else:
                res.mission_messages.append(IncomingMissionMessage(item, *GCS, now))
        self.inbox.clear()
        return res

    def goto_ned(self, north_m: float, east_m: float, down_m: float) -> int:
        """A COMMAND_INT DO_REPOSITION in MAV_FRAME_LOCAL_NED (x, y metres * 1e4); returns its ACK's result."""
        params = (-1.0, 0.0, 0.0, math.nan, float(round(north_m * 1e4)), float(round(east_m * 1e4)), down_m)
        return self.command(
            IncomingCommand(M.MAV_CMD_DO_REPOSITION, params, *GCS, self.now, M.MAV_FRAME_LOCAL_NED)
        )

    def command(self, cmd: IncomingCommand) -> int:
        n = len(self.acks)
        self.inbox.append(cmd)
        self.step()
        assert len(self.acks) == n + 1, "no COMMAND_ACK"
        assert self.acks[-1][0] == cmd.command
        return self.acks[-1][1]

    def upload(self, goals_enu_m: Sequence[Sequence[float]]) -> int:
        """Plays the ground station's side of a mission upload (LOCAL_NED items); returns the MISSION_ACK type."""
        self.inbox.append(M.MAVLink_mission_count_message(1, 191, len(goals_enu_m), 0))
        for _ in range(3 * len(goals_enu_m) + 3):
            self.step()
            out, self.mission_out = self.mission_out, []
            for msg in out:
                if msg.get_type() == "MISSION_ACK":
                    return int(msg.type)
                assert msg.get_type() == "MISSION_REQUEST_INT"
                e, n, u = goals_enu_m[msg.seq]
                self.inbox.append(
                    M.MAVLink_mission_item_int_message(
                        1,
                        191,
                        msg.seq,
                        M.MAV_FRAME_LOCAL_NED,
                        M.MAV_CMD_NAV_WAYPOINT,
                        0,
                        1,
                        0,
                        0,
                        0,
                        math.nan,
                        round(n * 1e4),
                        round(e * 1e4),
                        -u,
                    )
                )
        raise AssertionError("no MISSION_ACK")

    def refusal_texts(self) -> list[str]:
        return [t for _, t in self.link.texts if "refused" in t]


def test_do_reposition_in_local_ned_is_accepted_and_flown(core: PilotCore) -> None:
    rig = RetaskRig(core)
    rig.fly_to_mission()
    # 5 m north, 1.5 m up: NED (5, 0, -1.5) is ENU (0, 5, 1.5).
    assert rig.goto_ned(5.0, 0.0, -1.5) == M.MAV_RESULT_ACCEPTED
    np.testing.assert_allclose(rig.goals.goal_enu_m, [0.0, 5.0, 1.5])
    assert rig.link.text_matching("DO_REPOSITION accepted: goal (0.00, 5.00, 1.50) m ENU")
    rig.step()
    sp = rig.link.setpoints[-1]
    assert_agent(rig, sp, rig.est.state)
    assert sp.body_z_enu[1] > 0.1 and abs(sp.body_z_enu[0]) < 0.05  # tilted north now, not east
    rig.est.state = state(position=(0.2, 4.6, 1.5))
    rig.step()
    assert rig.rt.phase is Phase.HOVER_END and rig.link.text_matching("goal 1 of 1 reached")
    rig.step_until(lambda: "land" in rig.link.names(), 5.0, "the configured end: Land")
    assert rig.rt.summary.goals_retasked == 1


def test_refused_goals_get_denied_with_the_reason_and_change_nothing(core: PilotCore) -> None:
    rig = RetaskRig(core, RuntimeConfig(max_goal_range_m=8.0))
    rig.fly_to_mission()
    assert rig.goto_ned(0.0, 12.0, -1.5) == M.MAV_RESULT_DENIED  # x = 12 m east: outside the map
    assert rig.goto_ned(4.0, 0.0, -1.5) == M.MAV_RESULT_DENIED  # (0, 4, 1.5): inside the pillar's box
    assert rig.goto_ned(0.0, -9.0, -1.5) == M.MAV_RESULT_DENIED  # in the map but 9 m away
    assert rig.goto_ned(1.0, 1.0, math.nan) == M.MAV_RESULT_DENIED
    long_cmd = IncomingCommand(M.MAV_CMD_DO_REPOSITION, (-1, 0, 0, math.nan, 47.4, 8.5, 500.0), *GCS, rig.now)
    assert rig.command(long_cmd) == M.MAV_RESULT_DENIED  # global, and no GPS_GLOBAL_ORIGIN yet
    texts = rig.refusal_texts()
    assert texts[0].startswith("DO_REPOSITION refused: (12.00, 0.00, 1.50) m is outside the map (x in [-9.50")
    assert "inside the obstacle 'pillar'" in texts[1]
    assert "is 9.0 m from the vehicle, beyond max_goal_range_m = 8.0 m" in texts[2]
    assert "z is not finite" in texts[3]
    assert "needs a global origin" in texts[4]
    assert "send it in MAV_FRAME_LOCAL_NED" in texts[4]
    np.testing.assert_allclose(rig.goals.goal_enu_m, GOAL)
    assert rig.rt.phase is Phase.MISSION and rig.rt.summary.goals_retasked == 0
    assert_agent(rig, rig.link.setpoints[-1], rig.est.state)  # still flying to the start-up goal


def test_a_global_do_reposition_is_placed_once_the_origin_is_known(core: PilotCore) -> None:
    from onboard.messages import GeodeticOrigin

    rig = RetaskRig(core)
    rig.fly_to_mission()
    lat0, lon0, alt0 = 47.0, 8.0, 500.0
    cast(Any, rig.link).global_origin = GeodeticOrigin(lat0, lon0, alt0)
    lat = lat0 + math.degrees(3.0 / 6371000.0)  # 3 m north on PX4's sphere
    cmd = IncomingCommand(M.MAV_CMD_DO_REPOSITION, (-1, 0, 0, math.nan, lat, lon0, alt0 + 2.0), *GCS, rig.now)
    assert rig.command(cmd) == M.MAV_RESULT_ACCEPTED
    np.testing.assert_allclose(rig.goals.goal_enu_m, [0.0, 3.0, 2.0], atol=1e-6)


def test_phases_that_cannot_take_a_goal_reject_it_temporarily(core: PilotCore) -> None:
    rig = RetaskRig(core)
    rig.fly_to_mission()
    rig.est.state = state(position=GOAL)
    rig.step_until(lambda: "land" in rig.link.names(), 5.0, "Land request")
    # The Land is asked for (HOVER_END with its command pending, then LANDING): too late for a new goal.
    assert rig.goto_ned(2.0, 0.0, -1.5) == M.MAV_RESULT_TEMPORARILY_REJECTED
    rig.step_until(lambda: rig.rt.phase is Phase.LANDING, 1.0, "landing")
    assert rig.goto_ned(2.0, 0.0, -1.5) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.upload([(1.0, 1.0, 1.5)]) == M.MAV_MISSION_DENIED
    texts = rig.refusal_texts()
    assert "the end of the mission (Land or Hold) is already requested" in texts[0]
    assert "no new goals in phase landing" in texts[1] and "no new goals in phase landing" in texts[2]
    np.testing.assert_allclose(rig.goals.goal_enu_m, GOAL)


def test_no_position_estimate_rejects_temporarily(core: PilotCore) -> None:
    rig = RetaskRig(core, autopilot=False)
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.step()
    assert rig.rt.phase is Phase.WAIT_READY  # no estimate yet
    assert rig.goto_ned(2.0, 0.0, -1.5) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "no valid position estimate" in rig.refusal_texts()[0]
    rig.est.state = state()
    assert rig.goto_ned(2.0, 0.0, -1.5) == M.MAV_RESULT_ACCEPTED  # WAIT_*: the goal is only updated
    assert rig.rt.phase in (Phase.WAIT_READY, Phase.ARMING)
    np.testing.assert_allclose(rig.goals.goal_enu_m, [0.0, 2.0, 1.5])


def test_a_goal_while_hovering_at_the_end_resumes_the_mission(core: PilotCore) -> None:
    rig = RetaskRig(core)
    rig.fly_to_mission()
    rig.est.state = state(position=GOAL)
    rig.step()
    assert rig.rt.phase is Phase.HOVER_END and rig.rt.summary.goals_reached == 1
    assert rig.goto_ned(0.0, 2.0, -1.5) == M.MAV_RESULT_ACCEPTED
    assert rig.rt.phase is Phase.MISSION
    rig.step_for(rig.config.hover_at_end_s + 0.5)
    assert "land" not in rig.link.names() and rig.rt.phase is Phase.MISSION
    rig.est.state = state(position=(2.0, 0.0, 1.5))
    rig.step()
    # Goals reached before the replacement still count: 2 of 2.
    assert rig.link.text_matching("goal 2 of 2 reached") and rig.rt.phase is Phase.HOVER_END
    assert (rig.rt.summary.goals_reached, rig.rt.summary.goals_total) == (2, 2)


def test_an_identical_resend_keeps_the_progress(core: PilotCore) -> None:
    rig = RetaskRig(core)
    rig.fly_to_mission()
    assert rig.upload([(1.0, 0.0, 1.5), (4.0, 0.0, 1.5)]) == M.MAV_MISSION_ACCEPTED
    rig.est.state = state(position=(1.0, 0.0, 1.5))
    rig.step()
    assert rig.goals.index == 1
    assert rig.upload([(1.0, 0.0, 1.5), (4.0, 0.0, 1.5)]) == M.MAV_MISSION_ACCEPTED  # the ACK was lost
    assert rig.goals.index == 1 and rig.rt.summary.goals_retasked == 1


def test_a_mission_upload_replaces_the_goals_and_is_flown(core: PilotCore) -> None:
    rig = RetaskRig(core)
    rig.fly_to_mission()
    new = [(0.0, 2.0, 1.5), (2.0, 2.0, 2.0), (2.0, -2.0, 2.0)]
    assert rig.upload(new) == M.MAV_MISSION_ACCEPTED
    np.testing.assert_allclose(rig.goals.goals_enu_m, new)
    assert rig.link.text_matching("mission upload accepted: goal (0.00, 2.00, 1.50) m ENU (+2 more)")
    for i, g in enumerate(new):
        rig.step()
        assert_agent(rig, rig.link.setpoints[-1], rig.est.state)
        rig.est.state = state(position=g)
        rig.step()
        assert rig.link.text_matching(f"goal {i + 1} of 3 reached")
    assert rig.rt.phase is Phase.HOVER_END
    # A bad upload afterwards is refused with its item and reason; the list stays.
    assert rig.upload([(1.0, 1.0, 1.5), (30.0, 0.0, 1.5)]) == M.MAV_MISSION_INVALID
    assert "item 1 of 2: (30.00, 0.00, 1.50) m is outside the map" in rig.refusal_texts()[-1]
    np.testing.assert_allclose(rig.goals.goals_enu_m, new)


def test_download_returns_the_flown_goals(core: PilotCore) -> None:
    rig = RetaskRig(core)
    rig.fly_to_mission()
    rig.inbox.append(M.MAVLink_mission_request_list_message(1, 191, 0))
    rig.step()
    (count,) = rig.mission_out
    assert count.get_type() == "MISSION_COUNT" and count.count == 1
    rig.inbox.append(M.MAVLink_mission_request_int_message(1, 191, 0, 0))
    rig.step()
    item = rig.mission_out[-1]
    # GOAL (6, 0, 1.5) ENU is NED (0, 6, -1.5).
    assert (item.frame, item.x, item.y, item.z, item.current) == (M.MAV_FRAME_LOCAL_NED, 0, 60000, -1.5, 1)


@pytest.mark.parametrize("phase_setup", ["operator", "enter_offboard"])
def test_goal_only_updated_before_the_mission(core: PilotCore, phase_setup: str) -> None:
    cfg = RuntimeConfig(startup="operator") if phase_setup == "operator" else RuntimeConfig()
    rig = RetaskRig(core, cfg)
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    target = Phase.OPERATOR if phase_setup == "operator" else Phase.ENTER_OFFBOARD
    rig.step_until(lambda: rig.rt.phase is target, 10.0, target.value)
    assert rig.goto_ned(0.0, -3.0, -2.0) == M.MAV_RESULT_ACCEPTED
    assert rig.rt.phase is target
    np.testing.assert_allclose(rig.goals.goal_enu_m, [-3.0, 0.0, 2.0])
