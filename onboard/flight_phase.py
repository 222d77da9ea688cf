"""The onboard runtime's flight phases, and which of them take goals sent in flight.

Its own module so that the runtime's collaborators (``onboard.retasking``) share the runtime's vocabulary
without importing the runtime.
"""

from __future__ import annotations

import enum


class Phase(enum.Enum):
    """Where the flight is."""

    WAIT_AUTOPILOT = "wait_autopilot"
    WAIT_READY = "wait_ready"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    ENTER_OFFBOARD = "enter_offboard"
    MISSION = "mission"
    HOVER_END = "hover_end"
    LANDING = "landing"
    FAILSAFE_HOLD = "failsafe_hold"
    FAILSAFE_LAND = "failsafe_land"
    OPERATOR = "operator"
    WAIT_OPERATOR = (
        "wait_operator"  # the autopilot restarted: nothing is commanded until the operator says so
    )
    DONE = "done"


# Phases in which a goal sent in flight only replaces the goals (flown once the mission starts or resumes), and
# those in which it is flown at once; every other phase (landing, done) refuses it.
GOAL_UPDATE_PHASES: frozenset[Phase] = frozenset(
    {
        Phase.WAIT_AUTOPILOT,
        Phase.WAIT_READY,
        Phase.ARMING,
        Phase.TAKEOFF,
        Phase.ENTER_OFFBOARD,
        Phase.OPERATOR,
        Phase.WAIT_OPERATOR,
        Phase.FAILSAFE_HOLD,
    }
)
GOAL_FLY_PHASES: frozenset[Phase] = frozenset({Phase.MISSION, Phase.HOVER_END})
