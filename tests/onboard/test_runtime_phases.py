"""The mission phases' table (``onboard.runtime.phases.TRANSITIONS``) and the restart detector, on their own.

The phases' behaviour, tick by tick with the real core, is in ``test_runtime.py``; there every phase change
goes through ``MissionPhases.set_phase``, which refuses any the table does not list, so those tests also check
that the table holds every transition the flights take.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.core import PilotCore
from onboard.io.px4_modes import PX4_MODES
from onboard.messages import AutopilotStatus
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import load_models
from onboard.runtime import TRANSITIONS, Phase, PhaseTransitionError
from onboard.runtime.phases import (
    AUTOPILOT_RESTART_PHASES,
    MODE_HOLD,
    MODE_OFFBOARD,
    MODE_TAKEOFF,
    MODES_PREVENTING_ARMING,
    STREAMING_PHASES,
)
from onboard.runtime.restarts import RestartDetector
from tests.onboard.test_runtime import NO_RECOVERY, ON_GROUND, Rig, sim_lidar


@pytest.fixture
def core(models: tuple[Path, Path]) -> PilotCore:
    geometry = LidarGeometry.from_metadata_json(sim_lidar.metadata_json(sim_lidar.make_sensor_info()))
    return PilotCore(load_models(*models), geometry, NO_RECOVERY)


def test_every_phase_has_its_transitions_and_every_one_but_done_can_end_the_run() -> None:
    assert set(TRANSITIONS) == set(Phase)
    for phase, targets in TRANSITIONS.items():
        assert phase not in targets
        assert (Phase.DONE in targets) is (phase is not Phase.DONE)
    assert TRANSITIONS[Phase.DONE] == frozenset()


def test_the_phases_that_command_the_vehicle_stop_on_an_autopilot_restart() -> None:
    assert (
        set(Phase)
        - {
            Phase.WAIT_AUTOPILOT,
            Phase.WAIT_READY,
            Phase.WAIT_OPERATOR,
            Phase.DONE,
        }
        == AUTOPILOT_RESTART_PHASES
    )
    assert STREAMING_PHASES <= AUTOPILOT_RESTART_PHASES


def test_a_phase_change_the_table_does_not_list_is_refused(core: PilotCore) -> None:
    rig = Rig(core)
    with pytest.raises(PhaseTransitionError, match="wait_autopilot to mission"):
        rig.rt.phases.set_phase(Phase.MISSION, rig.now, "a bug")
    assert rig.rt.phase is Phase.WAIT_AUTOPILOT
    rig.rt.phases.set_phase(Phase.WAIT_READY, rig.now, "listed")
    assert rig.rt.phase is Phase.WAIT_READY


def test_the_modes_the_phases_watch_for_are_px4_modes() -> None:
    assert {MODE_OFFBOARD, MODE_HOLD, MODE_TAKEOFF, *MODES_PREVENTING_ARMING} <= set(PX4_MODES)


def _status(armed: bool, heartbeat_s: float) -> AutopilotStatus:
    return AutopilotStatus(armed, 0, "AUTO.LOITER", 4, ON_GROUND, heartbeat_s)


def test_a_clock_reset_is_a_restart_once() -> None:
    d = RestartDetector(2.5)
    assert not d.check(0, None)
    assert d.check(1, None)
    assert not d.check(1, None)


def test_a_disarmed_heartbeat_after_a_silence_following_an_armed_one_is_a_restart() -> None:
    d = RestartDetector(2.5)
    assert not d.check(0, _status(True, 10.0))
    assert not d.check(0, _status(True, 11.0))
    # Disarmed after 1 s: the operator (or a landing) disarmed it, not a reboot.
    assert not d.check(0, _status(False, 12.0))
    d = RestartDetector(2.5)
    d.check(0, _status(True, 10.0))
    d.check(0, _status(True, 10.0))  # the same HEARTBEAT again: nothing new
    assert d.check(0, _status(False, 13.0))  # 3 s of silence, then disarmed: rebooted
    assert not d.check(0, _status(False, 14.0))
