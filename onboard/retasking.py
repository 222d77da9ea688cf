"""Goals from the ground station in flight: DO_REPOSITION and the mission protocol, under the runtime's rules.

The runtime (``onboard.runtime``, whose module docstring states the rules under "Retasking in flight") hands
each DO_REPOSITION and each mission-protocol message addressed to its component to :class:`Retasking`; this
checks the phase, converts and validates the goals (``onboard.goal_input``), answers the mission protocol
(``onboard.mission_upload``) and, when a goal list is accepted, replaces the runtime's goals. Every refusal is
reported with a STATUSTEXT before its answer, so the ground station has the reason when the result arrives.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from onboard.flight_phase import GOAL_FLY_PHASES, GOAL_UPDATE_PHASES, Phase
from onboard.goal_input import FrameContext, GoalLimits, GoalRefused, goal_from_position
from onboard.io.autopilot_link import IncomingCommand
from onboard.mission import MissionError, MissionMap
from onboard.mission_upload import MissionReply, MissionServer

if TYPE_CHECKING:
    from onboard.runtime import OnboardRuntime

_LOG = logging.getLogger("latentpilot.onboard")

# MAV_SEVERITY
_SEV_WARNING = 4
_SEV_NOTICE = 5


class Retasking:
    """The runtime's side of retasking; also the mission server's ``GoalAuthority``.

    Args:
        runtime: the flight loop whose goals are replaced (its phase, link, estimator, goals and reports).
        mission_map: the declared flight area goals are checked against (None: range only).
        max_goal_range_m: the farthest a goal may be from the vehicle.
        clock: the runtime's monotonic clock (the mission protocol's timeouts).
    """

    def __init__(
        self,
        runtime: OnboardRuntime,
        mission_map: MissionMap | None,
        max_goal_range_m: float,
        clock: Callable[[], float],
    ) -> None:
        self._rt = runtime
        self.limits = GoalLimits(mission_map, max_goal_range_m)
        self.server = MissionServer(self, clock=clock)
        self.now_s = 0.0  # the tick's time, set before each batch of mission messages
        # Goals reached before the goal list was last replaced: the mission's count runs on across replacements.
        self.goals_reached_before = 0

    # --- what the runtime calls -------------------------------------------------------------------------

    def reposition(self, cmd: IncomingCommand, now: float) -> int:
        """DO_REPOSITION: the goal replaces the remaining goals. Returns the MAV_RESULT."""
        try:
            self.check_phase()
            int_xy = cmd.frame is not None  # COMMAND_INT: x, y are scaled integers in their own frame
            frame = mavlink2.MAV_FRAME_GLOBAL if cmd.frame is None else cmd.frame
            p = cmd.params
            goal = goal_from_position(frame, p[4], p[5], p[6], int_xy=int_xy, context=self.frame_context())
            self.limits.check(goal, self._position_now(now))
            self.take_goals([goal], now, "DO_REPOSITION")
        except GoalRefused as exc:
            self._rt._note(f"DO_REPOSITION refused: {exc.reason}", _SEV_WARNING)
            return exc.command_result
        except Exception as exc:  # a goal must never break the tick (and with it the setpoint stream)
            _LOG.exception("DO_REPOSITION failed")
            self._rt._note(f"DO_REPOSITION refused: {type(exc).__name__}: {exc}", _SEV_WARNING)
            return int(mavlink2.MAV_RESULT_FAILED)
        return int(mavlink2.MAV_RESULT_ACCEPTED)

    def answer_mission_protocol(self, messages: list[Any], now: float) -> None:
        """Answers mission-protocol messages (``IncomingMissionMessage``) and services the server's timeouts."""
        self.now_s = now
        for m in messages:
            try:
                reply = self.server.handle(m.msg, m.source_system, m.source_component)
            except Exception as exc:  # as for commands: reported, never a tick error
                _LOG.exception("mission protocol message %s failed", m.msg.get_type())
                reply = MissionReply(notes=[f"mission protocol error: {type(exc).__name__}: {exc}"])
            self._send_mission_reply(reply)
        self._send_mission_reply(self.server.service())

    # --- the mission server's GoalAuthority ---------------------------------------------------------------

    def frame_context(self) -> FrameContext:
        link = self._rt.link
        home = link.home_alt_amsl_m
        return FrameContext(link.global_origin, None if home is None else float(home))

    def check_phase(self) -> None:
        """Raises ``GoalRefused`` (TEMPORARILY_REJECTED) when the phase takes no new goal."""
        phase = self._rt.phase
        if phase in GOAL_UPDATE_PHASES:
            return
        if phase in GOAL_FLY_PHASES:
            if phase is Phase.HOVER_END and self._rt._pending is not None:
                raise GoalRefused(
                    "the end of the mission (Land or Hold) is already requested",
                    mavlink2.MAV_MISSION_DENIED,
                    mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
                )
            return
        raise GoalRefused(
            f"no new goals in phase {phase.value}",
            mavlink2.MAV_MISSION_DENIED,
            mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
        )

    def check_goal(self, goal_enu_m: npt.NDArray[np.float64]) -> None:
        self.limits.check(goal_enu_m, self._position_now(self.now_s))

    def accept_goals(self, goals_enu_m: list[npt.NDArray[np.float64]]) -> None:
        # The phase may have changed while the items came in (the vehicle began to land).
        self.check_phase()
        self.take_goals(goals_enu_m, self.now_s, "mission upload")

    def current_goals(self) -> tuple[list[npt.NDArray[np.float64]], int]:
        return self._rt.goals.goals_enu_m, self._rt.goals.index

    # --- replacing the goals ------------------------------------------------------------------------------

    def take_goals(self, goals: list[npt.NDArray[np.float64]], now: float, source: str) -> None:
        """Replaces the goals (already checked) and, at the end of the mission, flies them."""
        rt = self._rt
        current = rt.goals.goals_enu_m
        if (
            not rt.goals.done
            and len(current) == len(goals)
            and all(np.array_equal(a, b) for a, b in zip(current, goals, strict=True))
        ):
            return  # a resend of what is flown already (its ACK was lost): keep the progress
        reached = rt.goals.index + (1 if rt.goals.done else 0)
        try:
            rt.goals.replace(goals)
        except MissionError as exc:
            raise GoalRefused(str(exc)) from exc
        self.goals_reached_before += reached
        rt.summary.goals_total = self.goals_reached_before + len(goals)
        rt.summary.goals_retasked += 1
        first = ", ".join(f"{c:.2f}" for c in goals[0])
        more = f" (+{len(goals) - 1} more)" if len(goals) > 1 else ""
        rt._note(f"{source} accepted: goal ({first}) m ENU{more}", _SEV_NOTICE)
        rt._record_goals(source)
        if rt.phase is Phase.HOVER_END:
            rt._set_phase(Phase.MISSION, now, f"new goals from {source}")

    def _position_now(self, now: float) -> npt.NDArray[np.float64] | None:
        """The vehicle's position for a goal's range check, None without a fresh, valid estimate."""
        try:
            est = self._rt.estimator.predict(now)
        except Exception:  # the tick reports estimator errors; here it only means "no position"
            return None
        if not est.valid or not (est.age_s <= self._rt.config.stale_state_s):
            return None
        return np.asarray(est.position_enu_m, dtype=np.float64)

    def _send_mission_reply(self, reply: MissionReply) -> None:
        for text in reply.notes:
            self._rt._note(text, _SEV_WARNING)
        for msg in reply.messages:
            self._rt.link.send_mission_message(msg)
