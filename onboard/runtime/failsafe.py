"""The failsafe escalation: brake-and-hover, then Hold, then Land, for as long as the inputs cannot be trusted.

The stages and what each commands (DESIGN.md "Safety behaviour"):

1. **Brake.** Every tick whose inputs are bad (``Fault``) in a phase that streams setpoints sends a
   brake-and-hover setpoint instead of the agent's. The first tick of a new set of fault flags is reported
   (STATUSTEXT WARNING) and each new flag counted; the first tick of an episode also clears the agent's memory
   (what it held led into the fault; the scans during the brake refill it).
2. **Hold.** A fault lasting longer than ``brake_before_hold_s`` in the mission asks the autopilot for Hold
   (STATUSTEXT CRITICAL). Elsewhere (entering Offboard, under the operator) the vehicle only brakes: it is not
   the runtime's to put in Hold.
3. **Land.** In that Hold nothing streams while the inputs are bad (PX4 then refuses an Offboard switch into a
   pilot that cannot fly); bad inputs lasting longer than ``hold_before_land_s`` there ask for Land
   (STATUSTEXT CRITICAL).

Recovery: good inputs (and a working agent) end a brake episode at once ("inputs recovered"); in Hold they let
the setpoints stream again, once reported, so that the operator can resume with an Offboard switch. The
runtime never leaves Hold by itself. An agent that fails on good inputs in Hold streams nothing either, and is
reported once per change of its fault; it does not escalate to Land (the vehicle holds, the inputs are fine).

The escalation decides; the runtime acts, through :class:`FailsafeActions`.
"""

from __future__ import annotations

import enum
from typing import Protocol

from onboard.estimation import EstimatedState
from onboard.runtime.mav import SEV_CRITICAL, SEV_NOTICE, SEV_WARNING


class Fault(enum.Flag):
    """Reasons the tick cannot trust its inputs."""

    NONE = 0
    LIDAR_STALE = enum.auto()
    STATE_STALE = enum.auto()
    NON_FINITE = enum.auto()
    INFERENCE = enum.auto()
    ERROR = enum.auto()  # reading the link, the LiDAR or the estimate raised (or the tick itself did)


class FailsafeActions(Protocol):
    """What the escalation has the runtime do."""

    def note(self, text: str, severity: int, /) -> None:
        """Reports to the operator (STATUSTEXT of this MAV_SEVERITY, the run's events)."""
        ...

    def brake(self, est: EstimatedState | None, /) -> None:
        """Sends a brake-and-hover setpoint (level at hover thrust when ``est`` is None or invalid)."""
        ...

    def reset_memory(self) -> None:
        """Clears the agent's recurrent memory."""
        ...

    def request_hold(self, now_s: float, why: str, /) -> None:
        """Asks the autopilot for Hold and enters the failsafe Hold phase."""
        ...

    def request_land(self, now_s: float, why: str, /) -> None:
        """Asks the autopilot for Land and enters the failsafe Land phase."""
        ...


class FailsafeEscalation:
    """Brake -> Hold -> Land while a fault lasts, and the way back (module docstring).

    Args:
        brake_before_hold_s: a fault lasting longer than this in the mission asks for Hold, seconds.
        hold_before_land_s: bad inputs lasting longer than this in the failsafe Hold ask for Land, seconds.
        actions: what the escalation commands through.

    Attributes:
        fault: the flags of the current brake episode (``Fault.NONE`` outside one; in Hold, what led there or
            what the agent fails with).
        since_s: when the current episode began (reset when Hold is asked for); None outside one.
        counts: brake episodes begun by each flag, by flag name, over the run.
    """

    def __init__(
        self, brake_before_hold_s: float, hold_before_land_s: float, actions: FailsafeActions
    ) -> None:
        self.brake_before_hold_s = brake_before_hold_s
        self.hold_before_land_s = hold_before_land_s
        self._actions = actions
        self.fault = Fault.NONE
        self.since_s: float | None = None
        self.counts: dict[str, int] = {}
        self._hold_fault_since_s: float | None = (
            None  # bad inputs in the failsafe Hold since (Land after a while)
        )
        self._hold_streaming = False  # setpoints stream again in the failsafe Hold (reported once)

    @property
    def braking(self) -> bool:
        """A brake episode is under way (recovery is reported when it ends)."""
        return self.since_s is not None

    def phase_changed(self) -> None:
        """Forgets the Hold stage's timers: every phase change starts them afresh."""
        self._hold_fault_since_s = None
        self._hold_streaming = False

    # --- stage 1 and 2: brake, then Hold --------------------------------------------------------------------

    def on_fault(self, now_s: float, fault: Fault, est: EstimatedState | None, may_hold: bool) -> None:
        """A tick with bad inputs in a streaming phase: brakes, and asks for Hold once the fault has lasted.

        Args:
            now_s: the tick's time, seconds (monotonic).
            fault: what is wrong this tick (not ``Fault.NONE``).
            est: the tick's state estimate for the brake (None: unknown, brake level).
            may_hold: the phase lets the runtime put the vehicle in Hold (the mission).
        """
        if fault != self.fault or self.since_s is None:
            for flag in Fault:
                if flag and flag in fault and flag not in self.fault:
                    self.counts[flag.name or "?"] = self.counts.get(flag.name or "?", 0) + 1
            self._actions.note(f"brake-and-hover: {fault.name}", SEV_WARNING)
            self.fault = fault
            if self.since_s is None:
                self.since_s = now_s
                # A brake begins: what the agent's memory held led into it. The scans during the brake refill
                # it, so the agent resumes on what it saw since.
                self._actions.reset_memory()
        self._actions.brake(est)
        if may_hold and now_s - self.since_s > self.brake_before_hold_s:
            self._actions.note(f"fault persists ({fault.name}): asking for Hold", SEV_CRITICAL)
            self.since_s = now_s
            self._actions.request_hold(now_s, fault.name or "")

    def on_good_inputs(self) -> None:
        """A tick whose inputs and agent are fine: a brake episode under way is over."""
        if self.since_s is not None:
            self._actions.note("inputs recovered", SEV_NOTICE)
            self.since_s = None
            self.fault = Fault.NONE

    # --- stage 3: in the failsafe Hold, Land if it lasts -----------------------------------------------------

    def hold_inputs_bad(self, now_s: float, fault: Fault) -> None:
        """A tick in the failsafe Hold with bad inputs: nothing streams; Land once they have been bad too long."""
        self._hold_streaming = False
        if self._hold_fault_since_s is None:
            self._hold_fault_since_s = now_s
        if now_s - self._hold_fault_since_s > self.hold_before_land_s:
            self._actions.note(f"fault persists in Hold ({fault.name}): landing", SEV_CRITICAL)
            self._actions.request_land(now_s, "fault persisted")

    def hold_inputs_good(self) -> None:
        """A tick in the failsafe Hold with good inputs: the Land timer starts again at the next bad one."""
        self._hold_fault_since_s = None

    def hold_agent_fails(self, agent_fault: Fault) -> None:
        """Good inputs in the failsafe Hold, but the agent fails on them: still nothing streams, reported once."""
        self._hold_streaming = False
        if agent_fault != self.fault:
            self.fault = agent_fault
            self._actions.note(f"agent fails in Hold ({agent_fault.name}): not streaming", SEV_WARNING)

    def hold_may_stream(self) -> None:
        """Good inputs and a working agent in the failsafe Hold: the episode is over, setpoints stream again."""
        if not self._hold_streaming:
            self._hold_streaming = True
            # The brake episode that led here is over: the mission resumes with a clean slate.
            self.fault = Fault.NONE
            self.since_s = None
            self._actions.note(
                "inputs recovered in Hold: switch to Offboard to resume the mission", SEV_NOTICE
            )
