"""The tick loop: a fixed-rate control tick around the perception and policy core (``onboard.runtime``).

``OnboardRuntime`` reads its inputs, answers the commands addressed to it, runs the phase's handler
(``onboard.runtime.phases``) and reports (``onboard.runtime.health``); it owns the timing, the error handling
that keeps the loop alive, and the hand-off of each tick to the flight recorder.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict

import numpy as np

from onboard.core import PilotCore
from onboard.estimation import EstimatedState, StateEstimator
from onboard.flight_phase import Phase
from onboard.io.autopilot_link import CommandHandle, IncomingCommand, IncomingMissionMessage
from onboard.messages import LidarScan
from onboard.mission import GoalSequencer, MissionMap
from onboard.recording.recorder import EventRecord
from onboard.recording.taps import tick_record
from onboard.retasking import Retasking
from onboard.runtime.config import RunSummary, RuntimeConfig
from onboard.runtime.health import HealthReporter
from onboard.runtime.mav import (
    LATENT_ARRAY_ID,
    LATENT_ARRAY_NAME,
    MAV_CMD_DO_REPOSITION,
    MAV_CMD_MISSION_START,
    MAV_RESULT_UNSUPPORTED,
)
from onboard.runtime.perception_worker import PerceptionWorker, ScanJob
from onboard.runtime.phases import MissionPhases
from onboard.runtime.ports import AutopilotPort, EstimatorPort, LidarPort, RecorderPort
from onboard.runtime.restarts import RestartDetector
from onboard.runtime.setpoints import Setpoints

_LOG = logging.getLogger("latentpilot.onboard")


class OnboardRuntime:
    """The companion computer's flight loop. Construct with live I/O objects, then ``run()``.

    Args:
        link: the MAVLink connection to the autopilot.
        lidar: the LiDAR packet receiver.
        core: the perception and policy core (models loaded, contract-checked).
        estimator: the state estimator fed from ``link``.
        goals: the mission's goal sequencer.
        config: loop behaviour.
        clock: monotonic clock (injectable for tests).
        sleep: how ``run()`` waits for the next tick (injectable for tests, with ``clock``).
        threaded_perception: integrate and encode scans on the perception thread (the default: off the tick's
            path). False does it inside the tick that received the scan: deterministic, for tests.
        mission_map: the declared flight area (bounds, keep-out boxes) goals sent in flight are checked against;
            None: only their range from the vehicle limits them.
        recorder: a started flight recorder (``onboard.recording``): every tick, scan and event goes to it
            without blocking; ``run()`` closes it at the end and puts its counts in ``RunSummary.recording``.

    Attributes:
        phases: the mission's state machine (``phases.failsafe``: the brake -> Hold -> Land escalation).
        reports: STATUSTEXT notes, health figures and timings.
        setpoints: the tick's setpoint, the agent's or a brake.
    """

    def __init__(
        self,
        link: AutopilotPort,
        lidar: LidarPort,
        core: PilotCore,
        estimator: EstimatorPort,
        goals: GoalSequencer,
        config: RuntimeConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        threaded_perception: bool = True,
        mission_map: MissionMap | None = None,
        recorder: RecorderPort | None = None,
    ) -> None:
        self.link = link
        self.lidar = lidar
        self.core = core
        self.estimator = estimator
        self.goals = goals
        self.config = config or RuntimeConfig()
        self._clock = clock
        self._sleep = sleep
        self.summary = RunSummary(goals_total=len(goals))
        self._worker = PerceptionWorker(core, clock, threaded_perception)
        self._worker.recorder = recorder
        self.recorder = recorder
        self.reports = HealthReporter(
            link, lidar, self.summary, goals, self._worker, clock, recorder, self.config.health_rate_hz
        )
        self.setpoints = Setpoints(core, link, goals, self.summary, self.config, clock, self._worker)
        # Retasking in flight: the checks, the mission protocol, and the goals reached before a replacement.
        self._retasking = Retasking(self, mission_map, self.config.max_goal_range_m, clock)
        self.phases = MissionPhases(
            link,
            core,
            goals,
            self.summary,
            self.config,
            self.setpoints,
            self._worker,
            self.reports.note,
            lambda: self._retasking.goals_reached_before,
        )
        self._restarts = RestartDetector(self.config.heartbeat_gap_restart_s)
        self._started = False  # the phase timer starts at run() or, when ticked from outside, the first tick
        self._start_s = 0.0
        self._last_latent_sent = -math.inf
        self._incoming: list[IncomingCommand] = []
        self._incoming_mission: list[IncomingMissionMessage] = []
        self._tick_est: EstimatedState | None = None  # this tick's estimate, for the recorder
        self._record_errors = 0

    # --- the phases' state, as the runtime's collaborators (``onboard.retasking``) and tests read it ----------

    @property
    def phase(self) -> Phase:
        """Where the flight is."""
        return self.phases.phase

    @phase.setter
    def phase(self, phase: Phase) -> None:
        # Only tests put the runtime in a phase by hand; the flight goes through ``MissionPhases.set_phase``.
        self.phases.phase = phase

    @property
    def _pending(self) -> CommandHandle | None:
        return self.phases.pending

    def _set_phase(self, phase: Phase, now: float, why: str = "") -> None:
        self.phases.set_phase(phase, now, why)

    def _note(self, text: str, severity: int) -> None:
        self.reports.note(text, severity)

    # --- public ---------------------------------------------------------------------------------------

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> RunSummary:
        """Runs ticks at the configured rate until the mission ends, ``stop`` is set or ``duration_s`` passes.

        Before the first tick the core is warmed up (``PilotCore.warm_up``: numba kernels compiled, ONNX
        sessions run) unless that has been done already, so that nothing compiles in flight; the time it took
        is ``RunSummary.warm_up_s`` and counts against no deadline and no timeout.
        """
        period = 1.0 / self.config.rate_hz
        if self.core.warm_up_s is None:
            seconds = self.core.warm_up()
            _LOG.info("warm-up before the first tick: %.3f s", seconds)
        self._start_s = self._clock()
        self.phases.since_s = self._start_s
        self._started = True
        self._worker.time_origin_s = self._start_s
        self.reports.time_origin_s = self._start_s
        self._worker.start()
        next_tick = self._start_s
        try:
            while self.phase is not Phase.DONE:
                if stop is not None and stop.is_set():
                    self.phases.finish(False, "stopped")
                    break
                now = self._clock()
                if duration_s is not None and now - self._start_s > duration_s:
                    self.phases.finish(
                        False, f"duration {duration_s:.0f} s elapsed in phase {self.phase.value}"
                    )
                    break
                if now < next_tick:
                    self._sleep(next_tick - now)
                    continue
                self.reports.jitter_s.add(now - next_tick)
                if now - next_tick > period:
                    # More than a whole period late: that tick's deadline was missed.
                    self.summary.deadline_misses += int((now - next_tick) / period)
                    next_tick = now
                self.tick(now)
                self.reports.tick_s.add(self._clock() - now)
                next_tick += period
        finally:
            self._worker.stop()
            if self.recorder is not None:
                self.summary.recording = asdict(self.recorder.close())
        return self._close_summary()

    def tick(self, now: float) -> None:
        """One control tick. Never raises: an unexpected error brakes and is reported. Once done, does nothing."""
        if self.phase is Phase.DONE:
            return
        if not self._started:
            self._started = True
            self.phases.since_s = now
        self.summary.ticks += 1
        self._tick_est = None
        self.setpoints.begin_tick()
        try:
            if self.summary.ticks == 1:
                self._record_goals("mission start")
            self._tick(now)
            if self.recorder is not None:
                self._record_tick(now)
        except Exception as exc:  # the flight loop must survive anything its inputs do to it
            self.summary.tick_errors += 1
            try:
                self.phases.on_tick_error(now)  # brake first, then tell
                self.reports.report_error(now, f"tick error: {type(exc).__name__}: {exc}", exc)
            except Exception:  # even braking failed (a broken link): still never raise
                _LOG.exception("tick error handling failed")

    # --- the tick -------------------------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        est = self._read_inputs(now)
        self._tick_est = est
        self._check_autopilot_restart(now)
        self._answer_commands(now)
        if self.link.status is not None:
            # Hold the initial heading for the whole flight (DESIGN.md: yaw fixed unless configured).
            self.setpoints.hold_heading(est)
        self.phases.step(now, est)
        self.reports.maybe_send_health(now, est, self.phases.failsafe.fault)
        if self._worker.latent_time_s > self._last_latent_sent:
            self._last_latent_sent = self._worker.latent_time_s
            self.link.send_debug_float_array(LATENT_ARRAY_ID, LATENT_ARRAY_NAME, self.core.latent)

    def _read_inputs(self, now: float) -> EstimatedState:
        """Reads the autopilot link and the LiDAR and predicts the state at ``now``.

        An exception from any of them does not end the tick: it is reported (rate-limited) and makes this
        tick's inputs untrustworthy (``Fault.ERROR``), so the flying phases brake and escalate as for any
        other fault.
        """
        errors: list[tuple[str, Exception]] = []
        try:
            res = self.link.poll()
            self.estimator.add_samples(res.attitude, res.position)
            for text in res.status_texts:
                self.summary.events.append(f"autopilot: {text.text}")
            self._incoming.extend(res.incoming_commands)
            self._incoming_mission.extend(res.mission_messages)
        except Exception as exc:
            errors.append(("autopilot link", exc))
        try:
            for scan in self.lidar.poll():
                self.summary.scans_received += 1
                self.estimator.observe_lidar_scan(scan)
                self._register(scan)
        except Exception as exc:
            errors.append(("LiDAR", exc))
        try:
            est = self.estimator.predict(now)
        except Exception as exc:
            errors.append(("estimator", exc))
            est = EstimatedState(
                np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), math.inf, False
            )
        self.setpoints.input_error = bool(errors)
        if errors:
            self.summary.tick_errors += 1
            detail = "; ".join(f"{where}: {type(exc).__name__}: {exc}" for where, exc in errors)
            self.reports.report_error(now, f"input error: {detail}", errors[0][1])
        return est

    def _register(self, scan: LidarScan) -> None:
        """Looks up the vehicle pose at each column's timestamp and hands the scan to the worker."""
        times = self.estimator.lidar_time_to_local(scan.timestamps_ns)
        positions, quats, valid = self.estimator.poses_at(times)
        mid = scan.timestamps_ns.shape[0] // 2
        if not bool(np.all(valid)) or not np.all(np.isfinite(times)):
            self.summary.scans_unregistered += 1
            return
        self._worker.submit(ScanJob(scan, positions[mid], quats[mid], positions, quats, float(times[mid])))

    # --- restarts and operator commands -------------------------------------------------------------------

    def _check_autopilot_restart(self, now: float) -> None:
        """Notices an autopilot reboot (its boot clock went back) and stops commanding until told."""
        if not self._restarts.check(int(self.estimator.autopilot_clock.resets), self.link.status):
            return
        self.summary.autopilot_restarts += 1
        if self.phases.on_autopilot_restart(now) and isinstance(self.estimator, StateEstimator):
            # The state history and clock offsets belong to the previous boot: start the estimate afresh.
            self.estimator = StateEstimator(self.estimator.config)
            self._restarts.clock_resets = 0

    def _answer_commands(self, now: float) -> None:
        """Answers the commands and mission-protocol messages addressed to this component.

        MISSION_START resumes after an autopilot restart; DO_REPOSITION and a mission upload retask the vehicle
        (``onboard.runtime``, "Retasking in flight"). Each refusal's STATUSTEXT goes out before its answer, so
        the ground station has the reason when the result arrives.
        """
        incoming, self._incoming = self._incoming, []
        for cmd in incoming:
            result = MAV_RESULT_UNSUPPORTED
            if cmd.command == MAV_CMD_MISSION_START:
                result = self.phases.mission_start(now)
            elif cmd.command == MAV_CMD_DO_REPOSITION:
                result = self._retasking.reposition(cmd, now)
            self.link.send_command_ack(cmd, result)
        messages, self._incoming_mission = self._incoming_mission, []
        self._retasking.answer_mission_protocol(messages, now)

    # --- recording ------------------------------------------------------------------------------------

    def _record_tick(self, now: float) -> None:
        """Hands this tick to the recorder; a failure here is counted, never a tick error (nor a brake)."""
        assert self.recorder is not None
        est = self._tick_est
        if est is None:
            return
        t0 = self._clock()
        try:
            self.recorder.tick(
                tick_record(
                    now - self._start_s,
                    self.phase.value,
                    est.position_enu_m,
                    est.velocity_enu_m_s,
                    est.quat_enu_flu,
                    est.age_s,
                    self.goals.goal_enu_m,
                    self.core,
                    self.setpoints.action,
                    self.setpoints.setpoint,
                    self.setpoints.braking,
                    self.phases.failsafe.fault.value,
                )
            )
        except Exception:
            self._record_errors += 1
            if self._record_errors == 1:
                _LOG.exception("flight recorder: tick not recorded (counted; later ones are counted only)")
        self.reports.record_s.add(self._clock() - t0)

    def _record_goals(self, why: str) -> None:
        if self.recorder is None:
            return
        goals = tuple(tuple(float(c) for c in g) for g in self.goals.goals_enu_m)
        self.recorder.event(
            EventRecord(self._clock() - self._start_s, f"goals ({why}): {len(goals)}", goals)  # type: ignore[arg-type]
        )

    # --- the summary ----------------------------------------------------------------------------------

    def _close_summary(self) -> RunSummary:
        s = self.summary
        s.phase = self.phase.value
        s.scans_integrated = self._worker.integrated
        s.scans_dropped_busy = self._worker.dropped_busy
        s.fault_events = dict(self.phases.failsafe.counts)
        s.warm_up_s = float(self.core.warm_up_s or 0.0)
        if s.recording:
            s.recording["record_errors"] = self._record_errors + self._worker.record_errors
        s.lidar_stats.update({k: int(v) for k, v in asdict(self.lidar.stats).items()})
        s.link_stats.update({k: int(v) for k, v in asdict(self.link.stats).items()})
        s.timings_ms = self.reports.timings_ms(self.setpoints.agent_s)
        return s
