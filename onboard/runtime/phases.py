"""The mission phases as explicit states: what each phase waits for, does, and hands over to.

``TRANSITIONS`` lists every phase change there is, in one place; ``MissionPhases.set_phase`` refuses any other
(a bug, never an input: the tick reports it and brakes). Each phase has one handler, run once a tick:

========================  ======================================================================================
WAIT_AUTOPILOT            no HEARTBEAT yet; gives up after ``ready_timeout_s``
WAIT_READY                waits for a valid estimate and a live LiDAR; then arms (startup "auto"), or waits for
                          the operator (startup "operator", or the vehicle already airborne: a restart in flight)
ARMING, TAKEOFF           arm, then PX4 Takeoff; a Hold first where PX4 refuses to arm (a Land left over)
ENTER_OFFBOARD            streams the agent's setpoints for ``offboard_stream_s`` of good inputs, then Offboard
MISSION                   flies the goals; braking and the failsafe escalation on bad inputs
                          (``onboard.runtime.failsafe``); the last goal reached -> HOVER_END
HOVER_END                 brakes at the last goal for ``hover_at_end_s``, then asks for Land or Hold
LANDING, FAILSAFE_LAND    waits for the vehicle to be down and disarmed
FAILSAFE_HOLD             the failsafe's Hold: streams only on good inputs, Land if they stay bad, back to the
                          mission when the operator switches to Offboard
OPERATOR                  someone else flies; setpoints stream once airborne, the mission resumes on Offboard
WAIT_OPERATOR             the autopilot restarted: nothing is commanded until MISSION_START or the operator flies
DONE                      the run is over
========================  ======================================================================================

Whoever else takes the vehicle (the operator, the autopilot's own failsafe) is never fought: leaving Offboard
during the mission hands over (OPERATOR, or DONE when disarmed).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from onboard.core import PilotCore
from onboard.estimation import EstimatedState
from onboard.flight_phase import Phase
from onboard.io.autopilot_link import CommandHandle
from onboard.messages import AutopilotStatus
from onboard.mission import GoalSequencer
from onboard.runtime.config import RunSummary, RuntimeConfig
from onboard.runtime.failsafe import FailsafeEscalation, Fault
from onboard.runtime.mav import (
    IN_AIR,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    ON_GROUND,
    SEV_INFO,
    SEV_NOTICE,
    SEV_WARNING,
)
from onboard.runtime.perception_worker import PerceptionWorker
from onboard.runtime.ports import AutopilotPort
from onboard.runtime.setpoints import Setpoints

P = Phase
# Every phase change, from -> to. Two rules hold for all: any phase but DONE may end the run (DONE: stopped,
# timed out, refused, handed over disarmed), and every phase that commands the vehicle goes to WAIT_OPERATOR
# when the autopilot restarts (``AUTOPILOT_RESTART_PHASES``).
TRANSITIONS: Mapping[Phase, frozenset[Phase]] = {
    P.WAIT_AUTOPILOT: frozenset({P.WAIT_READY, P.DONE}),
    P.WAIT_READY: frozenset({P.ARMING, P.OPERATOR, P.DONE}),
    P.ARMING: frozenset({P.TAKEOFF, P.WAIT_OPERATOR, P.DONE}),
    P.TAKEOFF: frozenset({P.ENTER_OFFBOARD, P.WAIT_OPERATOR, P.DONE}),
    P.ENTER_OFFBOARD: frozenset({P.MISSION, P.WAIT_OPERATOR, P.DONE}),
    P.MISSION: frozenset({P.HOVER_END, P.FAILSAFE_HOLD, P.OPERATOR, P.WAIT_OPERATOR, P.DONE}),
    P.HOVER_END: frozenset({P.MISSION, P.LANDING, P.OPERATOR, P.WAIT_OPERATOR, P.DONE}),
    P.LANDING: frozenset({P.WAIT_OPERATOR, P.DONE}),
    P.FAILSAFE_HOLD: frozenset({P.MISSION, P.FAILSAFE_LAND, P.OPERATOR, P.WAIT_OPERATOR, P.DONE}),
    P.FAILSAFE_LAND: frozenset({P.WAIT_OPERATOR, P.DONE}),
    P.OPERATOR: frozenset({P.MISSION, P.WAIT_OPERATOR, P.DONE}),
    P.WAIT_OPERATOR: frozenset({P.WAIT_READY, P.OPERATOR, P.DONE}),
    P.DONE: frozenset(),
}
# Phases in which an autopilot restart stops the runtime commanding (the others command nothing yet, or any more).
AUTOPILOT_RESTART_PHASES: frozenset[Phase] = frozenset(
    p for p, to in TRANSITIONS.items() if P.WAIT_OPERATOR in to
)
# Phases in which the runtime streams setpoints (a failing tick brakes there; elsewhere the autopilot flies).
STREAMING_PHASES: frozenset[Phase] = frozenset({P.ENTER_OFFBOARD, P.MISSION, P.HOVER_END, P.OPERATOR})
# The PX4 modes the phases watch for, by the names of ``onboard.io.px4_modes`` (a test holds them to that table).
MODE_OFFBOARD = "OFFBOARD"
MODE_HOLD = "AUTO.LOITER"
MODE_TAKEOFF = "AUTO.TAKEOFF"
# PX4 modes in which arming is refused (px4_mavlink.md section 4): leave them for Hold before arming.
MODES_PREVENTING_ARMING = frozenset(
    {"AUTO.LAND", "AUTO.RTL", "AUTO.PRECLAND", "AUTO.FOLLOW_TARGET", "TERMINATION"}
)


class PhaseTransitionError(RuntimeError):
    """A phase change ``TRANSITIONS`` does not list."""


class MissionPhases:
    """The flight's state machine: the current phase, its handlers, and the commands they have pending.

    It is also the failsafe escalation's ``FailsafeActions``: the escalation brakes through ``setpoints`` and
    asks for Hold and Land through the phases.

    Args:
        link: the autopilot (its status; the commands the phases send).
        core: the perception and policy core (its memory is cleared when the mission starts).
        goals: the mission's goals.
        summary: the run's summary (outcome, goals reached).
        config: the loop's behaviour (timeouts, start-up, the mission's end).
        setpoints: the tick's setpoint (agent or brake).
        worker: the perception thread (a live LiDAR before arming).
        note: reports to the operator (``HealthReporter.note``).
        goals_reached_before: goals reached before the goal list was last replaced in flight.

    Attributes:
        phase: where the flight is.
        since_s: when it entered ``phase`` (monotonic seconds).
        pending: the command to the autopilot a phase waits on (arm, takeoff, a mode), if any.
        failsafe: the brake -> Hold -> Land escalation.
    """

    def __init__(
        self,
        link: AutopilotPort,
        core: PilotCore,
        goals: GoalSequencer,
        summary: RunSummary,
        config: RuntimeConfig,
        setpoints: Setpoints,
        worker: PerceptionWorker,
        note: Callable[[str, int], None],
        goals_reached_before: Callable[[], int],
    ) -> None:
        self.link = link
        self.core = core
        self.goals = goals
        self.summary = summary
        self.config = config
        self.setpoints = setpoints
        self._worker = worker
        self.note = note
        self._reached_before = goals_reached_before
        self.failsafe = FailsafeEscalation(config.brake_before_hold_s, config.hold_before_land_s, self)
        self.phase = Phase.WAIT_AUTOPILOT
        self.since_s = 0.0
        self.pending: CommandHandle | None = None
        self._stream_since: float | None = None
        self._entered_offboard = False
        self._took_off = False
        self._takeoff_acked_s = math.inf
        self._hold_confirmed = False
        self._handlers: dict[Phase, Callable[[float, EstimatedState], None]] = {
            P.WAIT_AUTOPILOT: self._wait_autopilot,
            P.WAIT_READY: self._wait_ready,
            P.ARMING: self._arming,
            P.TAKEOFF: self._takeoff,
            P.ENTER_OFFBOARD: self._enter_offboard,
            P.MISSION: self._mission,
            P.HOVER_END: self._hover_end,
            P.LANDING: self._landing,
            P.FAILSAFE_HOLD: self._failsafe_hold,
            P.FAILSAFE_LAND: self._landing,
            P.OPERATOR: self._operator,
            P.WAIT_OPERATOR: self._wait_operator,
        }

    def step(self, now: float, est: EstimatedState) -> None:
        """Runs the current phase's handler for this tick."""
        self._handlers[self.phase](now, est)

    # --- what the loop tells the phases ----------------------------------------------------------------

    def on_tick_error(self, now: float) -> None:
        """The tick raised: brake (and escalate) where the runtime streams, as for any bad input."""
        if self.phase in STREAMING_PHASES:
            self.failsafe.on_fault(now, Fault.ERROR, None, may_hold=self.phase is Phase.MISSION)

    def on_autopilot_restart(self, now: float) -> bool:
        """The autopilot rebooted: stop commanding until told. Returns whether the phase cared (it commands)."""
        if self.phase not in AUTOPILOT_RESTART_PHASES:
            return False
        # Whatever was pending (a Hold, a Land) was meant for the autopilot that is gone.
        self.pending = None
        self._entered_offboard = False
        self._took_off = False
        self._stream_since = None
        self.set_phase(
            Phase.WAIT_OPERATOR,
            now,
            "autopilot restarted: not arming until told (MAV_CMD_MISSION_START to the onboard computer)",
        )
        return True

    def mission_start(self, now: float) -> int:
        """MAV_CMD_MISSION_START from the operator: resumes after an autopilot restart. Returns the MAV_RESULT."""
        if self.phase is not Phase.WAIT_OPERATOR:
            return MAV_RESULT_TEMPORARILY_REJECTED
        self.set_phase(Phase.WAIT_READY, now, "operator said resume: arming when ready")
        return MAV_RESULT_ACCEPTED

    # --- the failsafe's actions ------------------------------------------------------------------------

    def brake(self, est: EstimatedState | None) -> None:
        self.setpoints.brake(est)

    def reset_memory(self) -> None:
        self.core.reset_memory()

    def request_hold(self, now_s: float, why: str) -> None:
        self.pending = self.link.hold()
        self.set_phase(Phase.FAILSAFE_HOLD, now_s, why)

    def request_land(self, now_s: float, why: str) -> None:
        self.pending = self.link.land()
        self.set_phase(Phase.FAILSAFE_LAND, now_s, why)

    # --- entering phases -------------------------------------------------------------------------------

    def set_phase(self, phase: Phase, now: float, why: str = "") -> None:
        """Enters ``phase`` (nothing when in it already), reported with ``why``.

        Raises:
            PhaseTransitionError: ``TRANSITIONS`` has no such transition (a bug, never an input).
        """
        if phase is self.phase:
            return
        if phase not in TRANSITIONS[self.phase]:
            raise PhaseTransitionError(f"no transition from {self.phase.value} to {phase.value}")
        self.phase = phase
        self.since_s = now
        self._hold_confirmed = False
        self.failsafe.phase_changed()
        if phase is Phase.MISSION:
            # The agent's memory starts with the mission, not with whatever the take-off showed it.
            self.core.reset_memory()
        self.note(f"phase {phase.value}" + (f": {why}" if why else ""), SEV_INFO)

    def finish(self, ok: bool, reason: str) -> None:
        """Ends the run (``Phase.DONE`` from any phase) as planned (``ok``) or not, for ``reason``."""
        self.summary.ok = ok
        self.summary.reason = reason
        self.phase = Phase.DONE
        self.note(("done: " if ok else "stopped: ") + reason, SEV_INFO if ok else SEV_WARNING)

    def _command(self, make: Callable[[], CommandHandle], now: float, on_accept: Phase, what: str) -> None:
        if self.pending is None:
            self.pending = make()
            return
        if not self.pending.done:
            return
        handle, self.pending = self.pending, None
        if handle.accepted:
            self.set_phase(on_accept, now, f"{what} accepted")
        else:
            self.finish(False, f"{what} refused by the autopilot (result {handle.result})")

    # --- the phases -----------------------------------------------------------------------------------

    def _hand_over(self, now: float, status: AutopilotStatus, why: str) -> None:
        """Someone else (the operator, or the autopilot's own failsafe) took over: never fight them."""
        self.pending = None
        self.set_phase(Phase.DONE if not status.armed else Phase.OPERATOR, now, why)
        if self.phase is Phase.DONE:
            self.finish(False, why)

    def _wait_autopilot(self, now: float, est: EstimatedState) -> None:
        if self.link.status is not None:
            self.set_phase(Phase.WAIT_READY, now, f"autopilot in {self.link.status.mode_name}")
        elif now - self.since_s > self.config.ready_timeout_s:
            self.finish(False, "no heartbeat from the autopilot")

    def _wait_ready(self, now: float, est: EstimatedState) -> None:
        # A live LiDAR, not just one latent ever: never arm and take off on a sensor that has stopped.
        have_latent = (
            self._worker.integrated > 0 and now - self._worker.latent_time_s <= self.config.stale_lidar_s
        )
        status = self.link.status
        if est.valid and have_latent:
            if status is not None and status.armed and status.landed_state == IN_AIR:
                # Started (or restarted) in flight: arming and a takeoff make no sense, and taking the vehicle
                # from whoever flies it now would be fighting them. Stream and wait for the Offboard switch.
                self.set_phase(
                    Phase.OPERATOR,
                    now,
                    f"vehicle already airborne in {status.mode_name}: not arming or taking off; "
                    "switch to Offboard to resume the mission",
                )
            elif self.config.startup == "auto":
                self.set_phase(Phase.ARMING, now)
            else:
                self.set_phase(
                    Phase.OPERATOR, now, "waiting for the operator to arm, take off and switch to Offboard"
                )
        elif now - self.since_s > self.config.ready_timeout_s:
            missing = [n for n, ok in (("state estimate", est.valid), ("LiDAR", have_latent)) if not ok]
            self.finish(
                False, f"not ready after {self.config.ready_timeout_s:.0f} s: no {' and no '.join(missing)}"
            )

    def _arming(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.armed:
            # The heartbeat can say "armed" with (or before) the ACK: the arm handle is finished with, and must
            # not be taken for the takeoff's.
            self.pending = None
            self.set_phase(Phase.TAKEOFF, now, "armed")
            return
        if status is not None and status.mode_name in MODES_PREVENTING_ARMING:
            # E.g. a failsafe Land that reached a freshly restarted autopilot: PX4 refuses to arm in Land.
            if self.pending is None:
                self.pending = self.link.hold()
            elif self.pending.done:
                self.pending = None
            return
        self._command(self.link.arm, now, Phase.TAKEOFF, "arming")

    def _takeoff(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if (
            self.pending is None
            and status is not None
            and status.mode_name != MODE_TAKEOFF
            and not self._took_off
        ):
            self.pending = self.link.takeoff()
            return
        if self.pending is not None and self.pending.done:
            handle, self.pending = self.pending, None
            if not handle.accepted:
                self.finish(False, f"takeoff refused by the autopilot (result {handle.result})")
                return
            self._took_off = True
            self._takeoff_acked_s = (
                handle.done_monotonic_s if handle.done_monotonic_s is not None else -math.inf
            )
        # PX4 switches to Hold once it reaches MIS_TAKEOFF_ALT. The 1 Hz heartbeat can still show the Hold from
        # before the takeoff while EXTENDED_SYS_STATE already says "in air": only a heartbeat newer than the
        # ACK tells the takeoff is over.
        if (
            self._took_off
            and status is not None
            and status.mode_name == MODE_HOLD
            and status.landed_state == IN_AIR
            and status.heartbeat_monotonic_s > self._takeoff_acked_s
        ):
            self._stream_since = now
            self.set_phase(Phase.ENTER_OFFBOARD, now, "takeoff complete")

    def _enter_offboard(self, now: float, est: EstimatedState) -> None:
        self.fly(now, est)
        status = self.link.status
        if status is not None and status.mode_name == MODE_OFFBOARD:
            # In Offboard already (our request's ACK was lost, or the operator switched while we were still
            # braking on bad inputs): we are flying the vehicle, so the mission's fault handling (brake, then
            # Hold) must apply, not this phase's wait for good inputs.
            self.pending = None
            self.set_phase(Phase.MISSION, now, "Offboard")
            return
        if self._stream_since is None or (self.failsafe.fault is not Fault.NONE and self.pending is None):
            # Never hand the vehicle to a pilot that is braking on bad inputs: PX4 keeps holding meanwhile.
            self._stream_since = now
        if self.failsafe.fault is not Fault.NONE and now - self.since_s > self.config.ready_timeout_s:
            self.finish(
                False,
                f"inputs still bad ({self.failsafe.fault.name}) after {self.config.ready_timeout_s:.0f} s "
                "in Hold; not entering Offboard",
            )
            return
        if now - self._stream_since < self.config.offboard_stream_s:
            return
        self._command(lambda: self.link.set_mode_name(MODE_OFFBOARD), now, Phase.MISSION, "Offboard")

    def _mission(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        # The heartbeat (1 Hz) confirms the switch some time after the ACK; only then can we tell a takeover.
        if status is not None and status.mode_name == MODE_OFFBOARD:
            self._entered_offboard = True
        if status is not None and status.mode_name != MODE_OFFBOARD and self._entered_offboard:
            self._hand_over(now, status, f"autopilot left Offboard for {status.mode_name}")
            return
        if est.valid:
            update = self.goals.update(est.position_enu_m)
            if update.reached_now:
                reached = update.index + (1 if update.done else 0)
                # Goals reached before an in-flight replacement count too (summary.goals_total includes them).
                self.summary.goals_reached = self._reached_before() + reached
                self.note(
                    f"goal {self.summary.goals_reached} of {self.summary.goals_total} reached", SEV_NOTICE
                )
            if update.done:
                self.set_phase(Phase.HOVER_END, now, "last goal reached")
                self.setpoints.brake(est)
                return
        self.fly(now, est)

    def _hover_end(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.mode_name == MODE_OFFBOARD:
            self._entered_offboard = True
        if (
            self.pending is None
            and status is not None
            and status.mode_name != MODE_OFFBOARD
            and self._entered_offboard
        ):
            # Left Offboard before we asked for Land or Hold: not ours to end any more.
            self._hand_over(now, status, f"autopilot left Offboard for {status.mode_name}")
            return
        self.setpoints.brake(est)
        if now - self.since_s < self.config.hover_at_end_s:
            return
        if self.config.land_at_end:
            self._command(self.link.land, now, Phase.LANDING, "Land")
        else:
            self._command(self.link.hold, now, Phase.DONE, "Hold")
            if self.phase is Phase.DONE:
                self.finish(True, "mission complete, holding")

    def _landing(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and not status.armed and status.landed_state == ON_GROUND:
            failsafe = self.phase is Phase.FAILSAFE_LAND
            self.finish(not failsafe, "landed after a failsafe" if failsafe else "mission complete, landed")

    def _failsafe_hold(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.mode_name not in (MODE_HOLD, MODE_OFFBOARD):
            # Neither our Hold nor the Offboard it replaces: the operator (or the autopilot's own failsafe)
            # has the vehicle, and a Land from here would override them.
            self._hand_over(now, status, f"{status.mode_name} took over from the failsafe Hold")
            return
        if status is not None and status.mode_name == MODE_HOLD:
            self._hold_confirmed = True
        elif status is not None and status.mode_name == MODE_OFFBOARD and self._hold_confirmed:
            # Offboard after the Hold was confirmed is the operator resuming the mission (our setpoints made it
            # possible: they only stream while the inputs are good).
            self.pending = None
            self._entered_offboard = True
            self.set_phase(Phase.MISSION, now, "operator resumed the mission in Offboard")
            return
        fault = self.setpoints.faults(now, est)
        if fault is not Fault.NONE:
            # No setpoints while the inputs are bad (PX4 refuses an Offboard switch without a stream).
            self.failsafe.hold_inputs_bad(now, fault)
            return
        self.failsafe.hold_inputs_good()
        if status is None or not status.armed or status.landed_state != IN_AIR:
            return
        cmd, agent_fault = self.setpoints.agent_command(now, est, self.failsafe.fault)
        if cmd is None:
            # Good inputs, but the agent fails on them (a NaN, an inference error): still no stream, so the
            # operator cannot resume into it. No Land: the vehicle holds, and the inputs are fine.
            self.failsafe.hold_agent_fails(agent_fault)
            return
        self.failsafe.hold_may_stream()
        self.setpoints.send(cmd)

    def _operator(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if (
            self._entered_offboard
            and status is not None
            and not status.armed
            and status.landed_state == ON_GROUND
        ):
            # The operator took over during the mission and has landed: nothing left for us to do.
            self.finish(False, "operator took over and landed")
            return
        if status is None or not status.armed or status.landed_state != IN_AIR:
            return
        # Airborne under the operator: stream so that an Offboard switch is accepted, and fly once it is.
        self.fly(now, est)
        if status.mode_name == MODE_OFFBOARD:
            self.set_phase(Phase.MISSION, now, "operator switched to Offboard")

    def _wait_operator(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.armed and status.landed_state == IN_AIR:
            # The operator armed and took off by hand: fly again only on their Offboard switch.
            self.set_phase(Phase.OPERATOR, now, "operator flying after the autopilot restart")

    def fly(self, now: float, est: EstimatedState) -> None:
        """Sends the agent's setpoint, or brake-and-hover with escalation when the inputs are bad."""
        cmd, fault = self.setpoints.agent_command(now, est, self.failsafe.fault)
        if fault is not Fault.NONE:
            self.failsafe.on_fault(now, fault, est, may_hold=self.phase is Phase.MISSION)
            return
        self.failsafe.on_good_inputs()
        assert cmd is not None
        self.setpoints.send(cmd)
