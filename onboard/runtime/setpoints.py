"""The tick's setpoint: the agent's when the inputs can be trusted, a brake otherwise; sent as SET_ATTITUDE_TARGET."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from onboard import frames
from onboard.control.accel_to_attitude import AttitudeCommand, attitude_command_to_mavlink
from onboard.core import Action, PilotCore
from onboard.estimation import EstimatedState
from onboard.mission import GoalSequencer
from onboard.policy import InferenceError
from onboard.runtime.config import RunSummary, RuntimeConfig
from onboard.runtime.failsafe import Fault
from onboard.runtime.perception_worker import PerceptionWorker
from onboard.runtime.ports import AutopilotPort
from onboard.runtime.timing import TimingRing


class Setpoints:
    """Judges the tick's inputs, runs the agent on them and sends its setpoint, or a brake.

    Args:
        core: the perception and policy core.
        link: where the setpoints go.
        goals: the mission's goals (the agent flies to the current one).
        summary: the run's counters (guarded, recovery and brake ticks; inference errors as events).
        config: the staleness limits.
        clock: monotonic clock (the agent's timing).
        worker: the perception thread (the time of the newest latent).

    Attributes:
        input_error: reading this tick's inputs raised (set by the loop each tick): ``Fault.ERROR``.
        agent_s: what running the agent and converting its command cost, per tick.
        action, setpoint, braking: what this tick decided, for the flight recorder.
    """

    def __init__(
        self,
        core: PilotCore,
        link: AutopilotPort,
        goals: GoalSequencer,
        summary: RunSummary,
        config: RuntimeConfig,
        clock: Callable[[], float],
        worker: PerceptionWorker,
    ) -> None:
        self.core = core
        self.link = link
        self.goals = goals
        self.summary = summary
        self.config = config
        self._clock = clock
        self._worker = worker
        self.yaw_enu_rad: float | None = None
        self.input_error = False
        self.agent_s = TimingRing()
        self.action: Action | None = None
        self.setpoint: AttitudeCommand | None = None
        self.braking = False

    def begin_tick(self) -> None:
        """Forgets what the last tick decided."""
        self.action, self.setpoint, self.braking = None, None, False

    def hold_heading(self, est: EstimatedState) -> None:
        """Takes the first valid estimate's heading as the one held for the whole flight.

        DESIGN.md: the yaw stays fixed unless configured otherwise.
        """
        if self.yaw_enu_rad is None and est.valid:
            yaw = frames.quat_to_yaw(est.quat_enu_flu)
            if math.isfinite(yaw):
                self.yaw_enu_rad = yaw

    def yaw(self) -> float:
        return 0.0 if self.yaw_enu_rad is None else self.yaw_enu_rad

    def faults(self, now: float, est: EstimatedState) -> Fault:
        """What is wrong with this tick's inputs (``Fault.NONE``: nothing)."""
        f = Fault.NONE
        if now - self._worker.latent_time_s > self.config.stale_lidar_s:
            f |= Fault.LIDAR_STALE
        if self.input_error:
            f |= Fault.ERROR
        if not est.valid or not (est.age_s <= self.config.stale_state_s):  # a NaN age is not fresh
            f |= Fault.STATE_STALE
        elif not (np.all(np.isfinite(est.position_enu_m)) and np.all(np.isfinite(est.velocity_enu_m_s))):
            f |= Fault.NON_FINITE
        if not np.all(np.isfinite(self.core.latent)):
            f |= Fault.NON_FINITE
        return f

    def agent_command(
        self, now: float, est: EstimatedState, episode: Fault
    ) -> tuple[AttitudeCommand | None, Fault]:
        """The agent's setpoint for this tick, or None and why not (bad inputs, a failing agent).

        Args:
            now: the tick's time, seconds (monotonic).
            est: the tick's state estimate.
            episode: the faults of the brake episode under way (an inference error is reported once per one).
        """
        fault = self.faults(now, est)
        cmd: AttitudeCommand | None = None
        if fault is Fault.NONE:
            t0 = self._clock()
            try:
                action = self.core.act(
                    est.position_enu_m, est.velocity_enu_m_s, self.yaw(), self.goals.goal_enu_m
                )
                self.action = action
                cmd = action.command
                self.summary.guarded_ticks += action.guarded
                self.summary.recovery_ticks += action.recovering
                if not cmd.valid:
                    fault |= Fault.NON_FINITE
                    cmd = None
            except InferenceError as exc:
                fault |= Fault.INFERENCE
                if Fault.INFERENCE not in episode:  # once per episode, not at the tick rate
                    self.summary.events.append(f"inference error: {exc}")
            self.agent_s.add(self._clock() - t0)
        return (cmd if fault is Fault.NONE else None), fault

    def brake(self, est: EstimatedState | None) -> None:
        """Sends brake-and-hover (level at hover thrust when the velocity is unknown)."""
        self.summary.brake_ticks += 1
        self.braking = True
        velocity = est.velocity_enu_m_s if est is not None and est.valid else np.full(3, np.nan)
        self.send(self.core.brake(velocity, self.yaw()))

    def send(self, cmd: AttitudeCommand) -> None:
        self.setpoint = cmd
        q, thrust, yaw_rate, mask = attitude_command_to_mavlink(cmd)
        self.link.send_attitude_target(q, thrust, yaw_rate if mask & 4 == 0 else None, mask)
