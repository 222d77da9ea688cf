"""The onboard flight loop: a fixed-rate control tick around the perception and policy core.

Every tick (default 50 Hz, monotonic clock): read the autopilot's telemetry and the LiDAR packets, predict
the state at tick time, run the agent on the newest latent, convert and send SET_ATTITUDE_TARGET. A new LiDAR
frame is registered at its own timestamps here and integrated + encoded on a worker thread, off the tick's
path (the TSDF kernels release the GIL, onnxruntime does too). Missed deadlines are counted, never absorbed.

The loop never raises. Stale LiDAR or state, non-finite numbers and inference errors give a brake-and-hover
setpoint and a STATUSTEXT; if that persists the autopilot is asked for Hold, and later for Land. Once the inputs
are good again in that Hold, setpoints stream again (PX4 ignores them outside Offboard), so the operator can
resume the mission with an Offboard switch; the runtime never takes the vehicle back by itself.

Restarts (docs/reliability.md, "Fault injection"):

* the onboard runtime started while the vehicle is already armed and in the air (a restart in flight) does not
  arm or take off: it streams once its inputs are good and waits for the operator's Offboard switch;
* the autopilot restarted (its boot clock went back): whatever the phase, the runtime stops commanding and
  waits; it arms and flies again only when told, by a COMMAND_LONG MAV_CMD_MISSION_START addressed to this
  component (answered with COMMAND_ACK), or follows an operator who arms, takes off and switches to Offboard.

Retasking in flight (new goals from the ground station, addressed to this component; README "Retasking in
flight"):

* MAV_CMD_DO_REPOSITION (192) as COMMAND_INT, in MAV_FRAME_LOCAL_NED (x, y metres * 1e4, z metres down) or
  MAV_FRAME_LOCAL_ENU, or in a global frame once the autopilot's GPS_GLOBAL_ORIGIN is known; as COMMAND_LONG
  (params 5-7: latitude, longitude, altitude AMSL) likewise only with that origin (``onboard.goal_input``). The
  goal replaces the remaining goals; speed, flags and yaw (params 1-4) are ignored (the agent chooses the
  speed, the heading stays held). An identical resend (a lost ACK) changes nothing and is accepted again.
* A mission upload (MISSION_COUNT / MISSION_ITEM_INT, ``onboard.mission_upload``) replaces the whole goal list;
  MISSION_REQUEST_LIST downloads it. The mission's end behaviour (land or hold) stays as configured.
* Every goal must be finite, inside the mission map's bounds and outside its keep-out boxes (when a map is
  configured: ``mission_map``), and within ``RuntimeConfig.max_goal_range_m`` of the vehicle; a refused one
  gets MAV_RESULT_DENIED (or its MAV_MISSION_RESULT) and a STATUSTEXT with the reason; nothing changes.
* Phases: in MISSION the new goals are flown at once; in HOVER_END (at the last goal, before the Land or Hold
  is asked for) they are flown too, back in MISSION; in WAIT_AUTOPILOT, WAIT_READY, ARMING, TAKEOFF,
  ENTER_OFFBOARD, OPERATOR, WAIT_OPERATOR and FAILSAFE_HOLD they only replace the goals, which are flown once the
  mission (re)starts. LANDING, FAILSAFE_LAND, DONE, and HOVER_END once its Land or Hold is requested, refuse
  them with MAV_RESULT_TEMPORARILY_REJECTED (MAV_MISSION_DENIED), as does a missing position estimate (the
  range cannot be checked without one).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from onboard import frames
from onboard.control.accel_to_attitude import AttitudeCommand, attitude_command_to_mavlink
from onboard.core import Action, PilotCore, ScanUpdate
from onboard.estimation import EstimatedState, StateEstimator
from onboard.flight_phase import Phase
from onboard.io.autopilot_link import AutopilotLink, CommandHandle
from onboard.io.lidar_receiver import LidarReceiver
from onboard.messages import AutopilotStatus, LidarScan
from onboard.mission import GoalSequencer, MissionMap
from onboard.policy import InferenceError
from onboard.recording.recorder import EventRecord, FlightRecorder
from onboard.recording.taps import scan_record, tick_record
from onboard.retasking import Retasking

_LOG = logging.getLogger("latentpilot.onboard")

# MAV_SEVERITY
_SEV_CRITICAL = 2
_SEV_WARNING = 4
_SEV_NOTICE = 5
_SEV_INFO = 6
# MAV_LANDED_STATE
_ON_GROUND = 1
_IN_AIR = 2
# MAV_CMD / MAV_RESULT of the operator's "resume" after an autopilot restart.
MAV_CMD_MISSION_START = 300
_MAV_RESULT_ACCEPTED = 0
_MAV_RESULT_TEMPORARILY_REJECTED = 1
_MAV_RESULT_UNSUPPORTED = 3
MAV_CMD_DO_REPOSITION = mavlink2.MAV_CMD_DO_REPOSITION
# PX4 modes in which arming is refused (px4_mavlink.md section 4): leave them for Hold before arming.
_PREVENTS_ARMING = frozenset({"AUTO.LAND", "AUTO.RTL", "AUTO.PRECLAND", "AUTO.FOLLOW_TARGET", "TERMINATION"})
# DEBUG_FLOAT_ARRAY array_id of the latent vector (ground-station contract).
LATENT_ARRAY_ID = 1
LATENT_ARRAY_NAME = "latent"
# Samples behind the rolling latency health figures (tick_p50, tick_p99, s2l_p99).
_HEALTH_TICK_WINDOW = 500
_HEALTH_SCAN_WINDOW = 100


# Phases in which the runtime streams setpoints (a failing tick brakes there; elsewhere the autopilot flies).
_STREAMING_PHASES: frozenset[Phase] = frozenset(
    {Phase.ENTER_OFFBOARD, Phase.MISSION, Phase.HOVER_END, Phase.OPERATOR}
)


class Fault(enum.Flag):
    """Reasons the tick cannot trust its inputs."""

    NONE = 0
    LIDAR_STALE = enum.auto()
    STATE_STALE = enum.auto()
    NON_FINITE = enum.auto()
    INFERENCE = enum.auto()
    ERROR = enum.auto()  # reading the link, the LiDAR or the estimate raised (or the tick itself did)


@dataclass(frozen=True, slots=True)
class RuntimeConfig:
    """Behaviour of the flight loop.

    Attributes:
        rate_hz: control tick rate.
        startup: "auto" arms, takes off (PX4 Takeoff), streams, then switches to Offboard; "operator" waits
            for the operator to arm and take off, streams setpoints once airborne, and flies the mission when
            the operator switches to Offboard.
        land_at_end: ask the autopilot to land after the last goal (else hover in Hold).
        hover_at_end_s: brake-and-hover this long at the last goal before Hold or Land.
        stale_lidar_s: no new latent for this long = stale LiDAR (DESIGN.md: 0.3 s).
        stale_state_s: no state for this long = stale state (DESIGN.md: 0.2 s).
        brake_before_hold_s: a fault lasting this long escalates from brake-and-hover to Hold.
        hold_before_land_s: a fault lasting this long in Hold escalates to Land.
        offboard_stream_s: setpoints streamed before requesting Offboard (PX4 needs a live stream).
        health_rate_hz: NAMED_VALUE_FLOAT health figures to the ground station.
        ready_timeout_s: give up (exit non-zero) when telemetry or LiDAR never arrives.
        heartbeat_gap_restart_s: a "disarmed" HEARTBEAT after a silence this long, following an "armed" one, is
            an autopilot restart (PX4 sends HEARTBEAT at 1 Hz).
        max_goal_range_m: a goal sent in flight (DO_REPOSITION, mission upload) farther than this from the
            vehicle is refused, metres.
    """

    rate_hz: float = 50.0
    startup: str = "auto"
    land_at_end: bool = True
    hover_at_end_s: float = 2.0
    stale_lidar_s: float = 0.3
    stale_state_s: float = 0.2
    brake_before_hold_s: float = 1.0
    hold_before_land_s: float = 5.0
    offboard_stream_s: float = 0.5
    health_rate_hz: float = 2.0
    ready_timeout_s: float = 30.0
    heartbeat_gap_restart_s: float = 2.5
    max_goal_range_m: float = 50.0

    def __post_init__(self) -> None:
        if not (1.0 <= self.rate_hz <= 500.0):
            raise ValueError(f"rate_hz must be in [1, 500], got {self.rate_hz}")
        if self.startup not in ("auto", "operator"):
            raise ValueError(f"startup must be 'auto' or 'operator', got {self.startup!r}")
        for name in (
            "stale_lidar_s",
            "stale_state_s",
            "brake_before_hold_s",
            "hold_before_land_s",
            "offboard_stream_s",
            "health_rate_hz",
            "ready_timeout_s",
            "heartbeat_gap_restart_s",
            "max_goal_range_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value}")


class _Ring:
    """Preallocated samples of one timing figure (no allocation per tick)."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self._data = np.zeros(capacity)
        self._n = 0

    def add(self, value: float) -> None:
        self._data[self._n % self._data.shape[0]] = value
        self._n += 1

    def values(self) -> npt.NDArray[np.float64]:
        return self._data[: min(self._n, self._data.shape[0])]

    def recent_percentile_ms(self, n: int, q: float) -> float:
        """The ``q``-th percentile of the newest ``n`` samples, ms (-1 before the first sample)."""
        size = self._data.shape[0]
        k = min(n, self._n, size)
        if k == 0:
            return -1.0
        end = self._n % size
        # The newest k samples end just before the write index; they wrap round the end of the buffer.
        idx = np.arange(end - k, end) % size
        return float(np.percentile(self._data[idx], q) * 1e3)

    def summary_ms(self) -> dict[str, float]:
        v = self.values() * 1e3
        if v.size == 0:
            return {"n": 0}
        return {
            "n": int(v.size),
            "p50": float(np.percentile(v, 50)),
            "p99": float(np.percentile(v, 99)),
            "max": float(v.max()),
            "mean": float(v.mean()),
        }


@dataclass
class RunSummary:
    """What the flight loop did, for the operator and for tests."""

    phase: str = ""
    ok: bool = False
    reason: str = ""
    goals_reached: int = 0
    goals_total: int = 0
    ticks: int = 0
    deadline_misses: int = 0
    scans_received: int = 0
    scans_integrated: int = 0
    scans_dropped_busy: int = 0
    scans_unregistered: int = 0
    fault_events: dict[str, int] = field(default_factory=dict)
    autopilot_restarts: int = 0
    lidar_stats: dict[str, int] = field(default_factory=dict)
    link_stats: dict[str, int] = field(default_factory=dict)
    brake_ticks: int = 0
    guarded_ticks: int = 0
    recovery_ticks: int = 0
    tick_errors: int = 0
    timings_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    warm_up_s: float = 0.0
    goals_retasked: int = (
        0  # in-flight goal changes accepted from the ground station (DO_REPOSITION, uploads)
    )
    # The flight recorder's counts (``onboard.recording.RecorderStats``) when one recorded; empty otherwise.
    recording: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class _ScanJob:
    scan: LidarScan
    mid_position_enu_m: npt.NDArray[np.float64]
    mid_quat_enu_flu: npt.NDArray[np.float64]
    column_positions_enu_m: npt.NDArray[np.float64]
    column_quats_enu_flu: npt.NDArray[np.float64]
    local_time_s: float


class _PerceptionWorker:
    """Integrates and encodes scans on a thread; the tick only reads the published latent.

    With ``threaded=False`` there is no thread: ``submit`` processes the scan at once, in the caller's (the
    tick's) thread. That is deterministic, for unit tests and offline replays; flights use the thread.
    """

    def __init__(
        self, core: PilotCore, clock: Callable[[], float] = time.monotonic, threaded: bool = True
    ) -> None:
        self._core = core
        self._threaded = threaded
        self._jobs: queue.Queue[_ScanJob | None] = queue.Queue(maxsize=1)
        self._thread = threading.Thread(target=self._run, name="perception", daemon=True)
        self.latent_time_s = -math.inf
        self.dropped_busy = 0
        self.integrated = 0
        self.errors = 0
        self.last_error = ""
        self.tsdf_s = _Ring()
        self.encode_s = _Ring()
        self.scan_to_latent_s = _Ring()
        self._clock = clock
        # Set by the runtime when a flight recorder is attached: scans go to it from this thread.
        self.recorder: FlightRecorder | None = None
        self.time_origin_s = 0.0
        self.record_errors = 0

    def start(self) -> None:
        if self._threaded:
            self._thread.start()

    def submit(self, job: _ScanJob) -> None:
        if not self._threaded:
            self.process(job)
            return
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            # The newest scan wins: drop the one still waiting (the worker is busy with an older one).
            try:
                self._jobs.get_nowait()
                self.dropped_busy += 1
            except queue.Empty:
                pass
            self._jobs.put_nowait(job)

    def stop(self) -> None:
        if not self._thread.is_alive():
            return
        with contextlib.suppress(queue.Full):
            self._jobs.put(None, timeout=0.5)
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self.process(job)

    def process(self, job: _ScanJob) -> None:
        """Integrates and encodes one scan and publishes its latent (errors are counted, never raised)."""
        try:
            upd = self._core.integrate_scan(
                job.scan.range_m,
                job.mid_position_enu_m,
                job.mid_quat_enu_flu,
                job.column_positions_enu_m,
                job.column_quats_enu_flu,
            )
        except Exception as exc:  # an uncaught error would end the thread, and with it every later latent
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        self.tsdf_s.add(upd.tsdf_s)
        self.encode_s.add(upd.encode_s)
        self.integrated += 1
        self.latent_time_s = job.local_time_s
        self.scan_to_latent_s.add(self._clock() - job.scan.received_monotonic_s)
        if self.recorder is not None:
            self._record(job, upd)

    def _record(self, job: _ScanJob, upd: ScanUpdate) -> None:
        assert self.recorder is not None
        try:
            every = self.recorder.config.voxels_every_n_scans
            self.recorder.scan(
                scan_record(
                    job.local_time_s - self.time_origin_s,
                    job.scan.range_m,
                    self._core,
                    job.mid_position_enu_m,
                    job.mid_quat_enu_flu,
                    upd,
                    with_voxels=(self.integrated - 1) % every == 0,
                )
            )
        except Exception:  # a recording must never cost a latent
            self.record_errors += 1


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
    """

    def __init__(
        self,
        link: AutopilotLink,
        lidar: LidarReceiver,
        core: PilotCore,
        estimator: StateEstimator,
        goals: GoalSequencer,
        config: RuntimeConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        threaded_perception: bool = True,
        mission_map: MissionMap | None = None,
        recorder: FlightRecorder | None = None,
    ) -> None:
        self.link = link
        self.lidar = lidar
        self.core = core
        self.estimator = estimator
        self.goals = goals
        self.config = config or RuntimeConfig()
        self._clock = clock
        self._sleep = sleep
        self.phase = Phase.WAIT_AUTOPILOT
        self.summary = RunSummary(goals_total=len(goals))
        self._worker = _PerceptionWorker(core, clock, threaded_perception)
        self._phase_since = 0.0
        self._started = False  # the phase timer starts at run() or, when ticked from outside, the first tick
        self._fault = Fault.NONE
        self._fault_since: float | None = None
        self._yaw_enu_rad: float | None = None
        self._pending: CommandHandle | None = None
        self._next_health_s = 0.0
        self._stream_since: float | None = None
        self._last_latent_sent = -math.inf
        self._entered_offboard = False
        self._took_off = False
        self._takeoff_acked_s = math.inf
        self._input_error = False
        self._last_error = ""
        self._last_error_s = -math.inf
        self._start_s = 0.0
        self._tick_s = _Ring()
        self._agent_s = _Ring()
        self._jitter_s = _Ring()
        self._fault_counts: dict[str, int] = {}
        self._incoming: list[Any] = []
        self._clock_resets = 0
        self._last_heartbeat_s = math.inf
        self._last_heartbeat_armed = False
        self._hold_confirmed = False
        self._hold_inputs_ok = False
        self._hold_fault_since: float | None = (
            None  # bad inputs in a failsafe Hold since (Land after a while)
        )
        # Retasking in flight: the checks, the mission protocol, and the goals reached before a replacement.
        self._retasking = Retasking(self, mission_map, self.config.max_goal_range_m, clock)
        self._incoming_mission: list[Any] = []
        # The flight recorder and what this tick decided, for it.
        self.recorder = recorder
        self._worker.recorder = recorder
        self._tick_est: EstimatedState | None = None
        self._tick_action: Action | None = None
        self._tick_setpoint: AttitudeCommand | None = None
        self._tick_braking = False
        self._record_errors = 0
        self._record_s = _Ring()  # what handing a tick to the recorder costs the tick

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
        self._phase_since = self._start_s
        self._started = True
        self._worker.time_origin_s = self._start_s
        self._worker.start()
        next_tick = self._start_s
        try:
            while self.phase is not Phase.DONE:
                if stop is not None and stop.is_set():
                    self._finish(False, "stopped")
                    break
                now = self._clock()
                if duration_s is not None and now - self._start_s > duration_s:
                    self._finish(False, f"duration {duration_s:.0f} s elapsed in phase {self.phase.value}")
                    break
                if now < next_tick:
                    self._sleep(next_tick - now)
                    continue
                self._jitter_s.add(now - next_tick)
                if now - next_tick > period:
                    # More than a whole period late: that tick's deadline was missed.
                    self.summary.deadline_misses += int((now - next_tick) / period)
                    next_tick = now
                self.tick(now)
                self._tick_s.add(self._clock() - now)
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
            self._phase_since = now
        self.summary.ticks += 1
        self._tick_est, self._tick_action, self._tick_setpoint, self._tick_braking = None, None, None, False
        try:
            if self.summary.ticks == 1:
                self._record_goals("mission start")
            self._tick(now)
            if self.recorder is not None:
                self._record_tick(now)
        except Exception as exc:  # the flight loop must survive anything its inputs do to it
            self.summary.tick_errors += 1
            try:
                if self.phase in _STREAMING_PHASES:
                    self._on_fault(now, Fault.ERROR, None)  # brake first, then tell
                self._report_error(now, f"tick error: {type(exc).__name__}: {exc}", exc)
            except Exception:  # even braking failed (a broken link): still never raise
                _LOG.exception("tick error handling failed")

    # --- the tick -------------------------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        est = self._read_inputs(now)
        self._tick_est = est
        self._check_autopilot_restart(now)
        self._answer_commands(now)
        status = self.link.status
        if status is not None and self._yaw_enu_rad is None and est.valid:
            # Hold the initial heading for the whole flight (DESIGN.md: yaw fixed unless configured).
            yaw = frames.quat_to_yaw(est.quat_enu_flu)
            if math.isfinite(yaw):
                self._yaw_enu_rad = yaw
        handler = {
            Phase.WAIT_AUTOPILOT: self._wait_autopilot,
            Phase.WAIT_READY: self._wait_ready,
            Phase.ARMING: self._arming,
            Phase.TAKEOFF: self._takeoff,
            Phase.ENTER_OFFBOARD: self._enter_offboard,
            Phase.MISSION: self._mission,
            Phase.HOVER_END: self._hover_end,
            Phase.LANDING: self._landing,
            Phase.FAILSAFE_HOLD: self._failsafe_hold,
            Phase.FAILSAFE_LAND: self._landing,
            Phase.OPERATOR: self._operator,
            Phase.WAIT_OPERATOR: self._wait_operator,
        }[self.phase]
        handler(now, est)
        if now >= self._next_health_s:
            self._next_health_s = now + 1.0 / self.config.health_rate_hz
            self._send_health(now, est)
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
            self._incoming.extend(getattr(res, "incoming_commands", ()))
            self._incoming_mission.extend(getattr(res, "mission_messages", ()))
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
        self._input_error = bool(errors)
        if errors:
            self.summary.tick_errors += 1
            detail = "; ".join(f"{where}: {type(exc).__name__}: {exc}" for where, exc in errors)
            self._report_error(now, f"input error: {detail}", errors[0][1])
        return est

    def _report_error(self, now: float, text: str, exc: Exception) -> None:
        """Logs and reports an unexpected exception: at once when new, then at most once a second."""
        if text == self._last_error and now - self._last_error_s < 1.0:
            return
        self._last_error, self._last_error_s = text, now
        _LOG.error(text, exc_info=exc)
        self._note(text, _SEV_CRITICAL)

    def _register(self, scan: LidarScan) -> None:
        """Looks up the vehicle pose at each column's timestamp and hands the scan to the worker."""
        times = self.estimator.lidar_time_to_local(scan.timestamps_ns)
        positions, quats, valid = self.estimator.poses_at(times)
        mid = scan.timestamps_ns.shape[0] // 2
        if not bool(np.all(valid)) or not np.all(np.isfinite(times)):
            self.summary.scans_unregistered += 1
            return
        self._worker.submit(_ScanJob(scan, positions[mid], quats[mid], positions, quats, float(times[mid])))

    # --- restarts and operator commands -------------------------------------------------------------------

    def _check_autopilot_restart(self, now: float) -> None:
        """Notices an autopilot reboot (its boot clock went back) and stops commanding until told."""
        clock = getattr(self.estimator, "autopilot_clock", None)
        resets = int(getattr(clock, "resets", 0))
        clock_went_back = resets != self._clock_resets
        self._clock_resets = resets
        status = self.link.status
        # A HEARTBEAT after a silence of several periods that says "disarmed" is a rebooted autopilot too (its
        # first heartbeat can come before the first timestamped sample that shows the clock reset).
        rebooted_quiet = False
        if status is not None:
            hb_s = status.heartbeat_monotonic_s
            gap_s = hb_s - self._last_heartbeat_s
            rebooted_quiet = (
                gap_s > self.config.heartbeat_gap_restart_s
                and not status.armed
                and self._last_heartbeat_armed
            )
            if hb_s != self._last_heartbeat_s:
                self._last_heartbeat_s = hb_s
                self._last_heartbeat_armed = status.armed
        if not (clock_went_back or rebooted_quiet):
            return
        self.summary.autopilot_restarts += 1
        if self.phase in (Phase.WAIT_AUTOPILOT, Phase.WAIT_READY, Phase.WAIT_OPERATOR, Phase.DONE):
            return
        # The state history and clock offsets belong to the previous boot: start the estimate afresh.
        if isinstance(self.estimator, StateEstimator):
            self.estimator = StateEstimator(self.estimator.config)
            self._clock_resets = 0
        # Whatever was pending (a Hold, a Land) was meant for the autopilot that is gone.
        self._pending = None
        self._entered_offboard = False
        self._took_off = False
        self._stream_since = None
        self._set_phase(
            Phase.WAIT_OPERATOR,
            now,
            "autopilot restarted: not arming until told (MAV_CMD_MISSION_START to the onboard computer)",
        )

    def _answer_commands(self, now: float) -> None:
        """Answers the commands and mission-protocol messages addressed to this component.

        MISSION_START resumes after an autopilot restart; DO_REPOSITION and a mission upload retask the vehicle
        (module docstring, "Retasking in flight"). Each refusal's STATUSTEXT goes out before its answer, so the
        ground station has the reason when the result arrives.
        """
        incoming, self._incoming = self._incoming, []
        for cmd in incoming:
            result = _MAV_RESULT_UNSUPPORTED
            if cmd.command == MAV_CMD_MISSION_START:
                if self.phase is Phase.WAIT_OPERATOR:
                    result = _MAV_RESULT_ACCEPTED
                    self._set_phase(Phase.WAIT_READY, now, "operator said resume: arming when ready")
                else:
                    result = _MAV_RESULT_TEMPORARILY_REJECTED
            elif cmd.command == MAV_CMD_DO_REPOSITION:
                result = self._retasking.reposition(cmd, now)
            ack = getattr(self.link, "send_command_ack", None)
            if ack is not None:
                ack(cmd, result)
        messages, self._incoming_mission = self._incoming_mission, []
        self._retasking.answer_mission_protocol(messages, now)

    def _wait_operator(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.armed and status.landed_state == _IN_AIR:
            # The operator armed and took off by hand: fly again only on their Offboard switch.
            self._set_phase(Phase.OPERATOR, now, "operator flying after the autopilot restart")

    # --- phases ---------------------------------------------------------------------------------------

    def _set_phase(self, phase: Phase, now: float, why: str = "") -> None:
        if phase is self.phase:
            return
        self.phase = phase
        self._phase_since = now
        self._hold_confirmed = False
        self._hold_inputs_ok = False
        self._hold_fault_since = None
        if phase is Phase.MISSION:
            # The agent's memory starts with the mission, not with whatever the take-off showed it.
            self.core.reset_memory()
        self._note(f"phase {phase.value}" + (f": {why}" if why else ""), _SEV_INFO)

    def _wait_autopilot(self, now: float, est: EstimatedState) -> None:
        if self.link.status is not None:
            self._set_phase(Phase.WAIT_READY, now, f"autopilot in {self.link.status.mode_name}")
        elif now - self._phase_since > self.config.ready_timeout_s:
            self._finish(False, "no heartbeat from the autopilot")

    def _wait_ready(self, now: float, est: EstimatedState) -> None:
        # A live LiDAR, not just one latent ever: never arm and take off on a sensor that has stopped.
        have_latent = (
            self._worker.integrated > 0 and now - self._worker.latent_time_s <= self.config.stale_lidar_s
        )
        status = self.link.status
        if est.valid and have_latent:
            if status is not None and status.armed and status.landed_state == _IN_AIR:
                # Started (or restarted) in flight: arming and a takeoff make no sense, and taking the vehicle
                # from whoever flies it now would be fighting them. Stream and wait for the Offboard switch.
                self._set_phase(
                    Phase.OPERATOR,
                    now,
                    f"vehicle already airborne in {status.mode_name}: not arming or taking off; "
                    "switch to Offboard to resume the mission",
                )
            elif self.config.startup == "auto":
                self._set_phase(Phase.ARMING, now)
            else:
                self._set_phase(
                    Phase.OPERATOR, now, "waiting for the operator to arm, take off and switch to Offboard"
                )
        elif now - self._phase_since > self.config.ready_timeout_s:
            missing = [n for n, ok in (("state estimate", est.valid), ("LiDAR", have_latent)) if not ok]
            self._finish(
                False, f"not ready after {self.config.ready_timeout_s:.0f} s: no {' and no '.join(missing)}"
            )

    def _command(self, make: Callable[[], CommandHandle], now: float, on_accept: Phase, what: str) -> None:
        if self._pending is None:
            self._pending = make()
            return
        if not self._pending.done:
            return
        handle, self._pending = self._pending, None
        if handle.accepted:
            self._set_phase(on_accept, now, f"{what} accepted")
        else:
            self._finish(False, f"{what} refused by the autopilot (result {handle.result})")

    def _arming(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.armed:
            # The heartbeat can say "armed" with (or before) the ACK: the arm handle is finished with, and must
            # not be taken for the takeoff's.
            self._pending = None
            self._set_phase(Phase.TAKEOFF, now, "armed")
            return
        if status is not None and status.mode_name in _PREVENTS_ARMING:
            # E.g. a failsafe Land that reached a freshly restarted autopilot: PX4 refuses to arm in Land.
            if self._pending is None:
                self._pending = self.link.hold()
            elif self._pending.done:
                self._pending = None
            return
        self._command(self.link.arm, now, Phase.TAKEOFF, "arming")

    def _takeoff(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if (
            self._pending is None
            and status is not None
            and status.mode_name != "AUTO.TAKEOFF"
            and not self._took_off
        ):
            self._pending = self.link.takeoff()
            return
        if self._pending is not None and self._pending.done:
            handle, self._pending = self._pending, None
            if not handle.accepted:
                self._finish(False, f"takeoff refused by the autopilot (result {handle.result})")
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
            and status.mode_name == "AUTO.LOITER"
            and status.landed_state == _IN_AIR
            and status.heartbeat_monotonic_s > self._takeoff_acked_s
        ):
            self._stream_since = now
            self._set_phase(Phase.ENTER_OFFBOARD, now, "takeoff complete")

    def _enter_offboard(self, now: float, est: EstimatedState) -> None:
        self._fly(now, est)
        status = self.link.status
        if status is not None and status.mode_name == "OFFBOARD":
            # In Offboard already (our request's ACK was lost, or the operator switched while we were still
            # braking on bad inputs): we are flying the vehicle, so the mission's fault handling (brake, then
            # Hold) must apply, not this phase's wait for good inputs.
            self._pending = None
            self._set_phase(Phase.MISSION, now, "Offboard")
            return
        if self._stream_since is None or (self._fault is not Fault.NONE and self._pending is None):
            # Never hand the vehicle to a pilot that is braking on bad inputs: PX4 keeps holding meanwhile.
            self._stream_since = now
        if self._fault is not Fault.NONE and now - self._phase_since > self.config.ready_timeout_s:
            self._finish(
                False,
                f"inputs still bad ({self._fault.name}) after {self.config.ready_timeout_s:.0f} s "
                "in Hold; not entering Offboard",
            )
            return
        if now - self._stream_since < self.config.offboard_stream_s:
            return
        self._command(lambda: self.link.set_mode_name("OFFBOARD"), now, Phase.MISSION, "Offboard")

    def _operator(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if (
            self._entered_offboard
            and status is not None
            and not status.armed
            and status.landed_state == _ON_GROUND
        ):
            # The operator took over during the mission and has landed: nothing left for us to do.
            self._finish(False, "operator took over and landed")
            return
        if status is None or not status.armed or status.landed_state != _IN_AIR:
            return
        # Airborne under the operator: stream so that an Offboard switch is accepted, and fly once it is.
        self._fly(now, est)
        if status.mode_name == "OFFBOARD":
            self._set_phase(Phase.MISSION, now, "operator switched to Offboard")

    def _mission(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        # The heartbeat (1 Hz) confirms the switch some time after the ACK; only then can we tell a takeover.
        if status is not None and status.mode_name == "OFFBOARD":
            self._entered_offboard = True
        if status is not None and status.mode_name != "OFFBOARD" and self._entered_offboard:
            self._hand_over(now, status, f"autopilot left Offboard for {status.mode_name}")
            return
        if est.valid:
            update = self.goals.update(est.position_enu_m)
            if update.reached_now:
                reached = update.index + (1 if update.done else 0)
                # Goals reached before an in-flight replacement count too (summary.goals_total includes them).
                self.summary.goals_reached = self._retasking.goals_reached_before + reached
                self._note(
                    f"goal {self.summary.goals_reached} of {self.summary.goals_total} reached", _SEV_NOTICE
                )
            if update.done:
                self._set_phase(Phase.HOVER_END, now, "last goal reached")
                self._send_brake(est)
                return
        self._fly(now, est)

    def _hand_over(self, now: float, status: AutopilotStatus, why: str) -> None:
        """Someone else (the operator, or the autopilot's own failsafe) took over: never fight them."""
        self._pending = None
        self._set_phase(Phase.DONE if not status.armed else Phase.OPERATOR, now, why)
        if self.phase is Phase.DONE:
            self._finish(False, why)

    def _hover_end(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.mode_name == "OFFBOARD":
            self._entered_offboard = True
        if (
            self._pending is None
            and status is not None
            and status.mode_name != "OFFBOARD"
            and self._entered_offboard
        ):
            # Left Offboard before we asked for Land or Hold: not ours to end any more.
            self._hand_over(now, status, f"autopilot left Offboard for {status.mode_name}")
            return
        self._send_brake(est)
        if now - self._phase_since < self.config.hover_at_end_s:
            return
        if self.config.land_at_end:
            self._command(self.link.land, now, Phase.LANDING, "Land")
        else:
            self._command(self.link.hold, now, Phase.DONE, "Hold")
            if self.phase is Phase.DONE:
                self._finish(True, "mission complete, holding")

    def _landing(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and not status.armed and status.landed_state == _ON_GROUND:
            failsafe = self.phase is Phase.FAILSAFE_LAND
            self._finish(not failsafe, "landed after a failsafe" if failsafe else "mission complete, landed")

    def _failsafe_hold(self, now: float, est: EstimatedState) -> None:
        status = self.link.status
        if status is not None and status.mode_name not in ("AUTO.LOITER", "OFFBOARD"):
            # Neither our Hold nor the Offboard it replaces: the operator (or the autopilot's own failsafe)
            # has the vehicle, and a Land from here would override them.
            self._hand_over(now, status, f"{status.mode_name} took over from the failsafe Hold")
            return
        if status is not None and status.mode_name == "AUTO.LOITER":
            self._hold_confirmed = True
        elif status is not None and status.mode_name == "OFFBOARD" and self._hold_confirmed:
            # Offboard after the Hold was confirmed is the operator resuming the mission (our setpoints made it
            # possible: they only stream while the inputs are good).
            self._pending = None
            self._entered_offboard = True
            self._set_phase(Phase.MISSION, now, "operator resumed the mission in Offboard")
            return
        fault = self._faults(now, est)
        if fault is not Fault.NONE:
            # No setpoints while the inputs are bad (PX4 refuses an Offboard switch without a stream).
            self._hold_inputs_ok = False
            if self._hold_fault_since is None:
                self._hold_fault_since = now
            if now - self._hold_fault_since > self.config.hold_before_land_s:
                self._note(f"fault persists in Hold ({fault.name}): landing", _SEV_CRITICAL)
                self._pending = self.link.land()
                self._set_phase(Phase.FAILSAFE_LAND, now, "fault persisted")
            return
        self._hold_fault_since = None
        if status is None or not status.armed or status.landed_state != _IN_AIR:
            return
        cmd, agent_fault = self._agent_command(now, est)
        if cmd is None:
            # Good inputs, but the agent fails on them (a NaN, an inference error): still no stream, so the
            # operator cannot resume into it; reported once. No Land: the vehicle holds, and the inputs are fine.
            self._hold_inputs_ok = False
            if agent_fault != self._fault:
                self._fault = agent_fault
                self._note(f"agent fails in Hold ({agent_fault.name}): not streaming", _SEV_WARNING)
            return
        if not self._hold_inputs_ok:
            self._hold_inputs_ok = True
            # The brake episode that led here is over: the mission resumes with a clean slate.
            self._fault = Fault.NONE
            self._fault_since = None
            self._note("inputs recovered in Hold: switch to Offboard to resume the mission", _SEV_NOTICE)
        self._send(cmd)

    # --- flying ---------------------------------------------------------------------------------------

    def _faults(self, now: float, est: EstimatedState) -> Fault:
        f = Fault.NONE
        if now - self._worker.latent_time_s > self.config.stale_lidar_s:
            f |= Fault.LIDAR_STALE
        if self._input_error:
            f |= Fault.ERROR
        if not est.valid or not (est.age_s <= self.config.stale_state_s):  # a NaN age is not fresh
            f |= Fault.STATE_STALE
        elif not (np.all(np.isfinite(est.position_enu_m)) and np.all(np.isfinite(est.velocity_enu_m_s))):
            f |= Fault.NON_FINITE
        if not np.all(np.isfinite(self.core.latent)):
            f |= Fault.NON_FINITE
        return f

    def _fly(self, now: float, est: EstimatedState) -> None:
        """Sends the agent's setpoint, or brake-and-hover with escalation when the inputs are bad."""
        cmd, fault = self._agent_command(now, est)
        if fault is not Fault.NONE:
            self._on_fault(now, fault, est)
            return
        if self._fault_since is not None:
            self._note("inputs recovered", _SEV_NOTICE)
            self._fault_since = None
            self._fault = Fault.NONE
        assert cmd is not None
        self._send(cmd)

    def _agent_command(self, now: float, est: EstimatedState) -> tuple[AttitudeCommand | None, Fault]:
        """The agent's setpoint for this tick, or None and why not (bad inputs, a failing agent)."""
        fault = self._faults(now, est)
        cmd: AttitudeCommand | None = None
        if fault is Fault.NONE:
            t0 = self._clock()
            try:
                action = self.core.act(
                    est.position_enu_m, est.velocity_enu_m_s, self._yaw(), self.goals.goal_enu_m
                )
                self._tick_action = action
                cmd = action.command
                self.summary.guarded_ticks += action.guarded
                self.summary.recovery_ticks += action.recovering
                if not cmd.valid:
                    fault |= Fault.NON_FINITE
                    cmd = None
            except InferenceError as exc:
                fault |= Fault.INFERENCE
                if Fault.INFERENCE not in self._fault:  # once per episode, not at the tick rate
                    self.summary.events.append(f"inference error: {exc}")
            self._agent_s.add(self._clock() - t0)
        return (cmd if fault is Fault.NONE else None), fault

    def _on_fault(self, now: float, fault: Fault, est: EstimatedState | None) -> None:
        if fault != self._fault or self._fault_since is None:
            for flag in Fault:
                if flag and flag in fault and flag not in self._fault:
                    self._fault_counts[flag.name or "?"] = self._fault_counts.get(flag.name or "?", 0) + 1
            self._note(f"brake-and-hover: {fault.name}", _SEV_WARNING)
            self._fault = fault
            if self._fault_since is None:
                self._fault_since = now
                # A brake begins: what the agent's memory held led into it. The scans during the brake refill
                # it, so the agent resumes on what it saw since.
                self.core.reset_memory()
        self._send_brake(est)
        if self.phase is Phase.MISSION and now - self._fault_since > self.config.brake_before_hold_s:
            self._note(f"fault persists ({fault.name}): asking for Hold", _SEV_CRITICAL)
            self._pending = self.link.hold()
            self._fault_since = now
            self._set_phase(Phase.FAILSAFE_HOLD, now, fault.name or "")

    def _yaw(self) -> float:
        return 0.0 if self._yaw_enu_rad is None else self._yaw_enu_rad

    def _send_brake(self, est: EstimatedState | None) -> None:
        self.summary.brake_ticks += 1
        self._tick_braking = True
        velocity = est.velocity_enu_m_s if est is not None and est.valid else np.full(3, np.nan)
        self._send(self.core.brake(velocity, self._yaw()))

    def _send(self, cmd: AttitudeCommand) -> None:
        self._tick_setpoint = cmd
        q, thrust, yaw_rate, mask = attitude_command_to_mavlink(cmd)
        self.link.send_attitude_target(q, thrust, yaw_rate if mask & 4 == 0 else None, mask)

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
                    self._tick_action,
                    self._tick_setpoint,
                    self._tick_braking,
                    self._fault.value,
                )
            )
        except Exception:
            self._record_errors += 1
            if self._record_errors == 1:
                _LOG.exception("flight recorder: tick not recorded (counted; later ones are counted only)")
        self._record_s.add(self._clock() - t0)

    def _record_goals(self, why: str) -> None:
        if self.recorder is None:
            return
        goals = tuple(tuple(float(c) for c in g) for g in self.goals.goals_enu_m)
        self.recorder.event(
            EventRecord(self._clock() - self._start_s, f"goals ({why}): {len(goals)}", goals)  # type: ignore[arg-type]
        )

    # --- reporting ------------------------------------------------------------------------------------

    def _send_health(self, now: float, est: EstimatedState) -> None:
        lidar_age = now - self._worker.latent_time_s
        figures = {
            "lidar_age": lidar_age if math.isfinite(lidar_age) else -1.0,
            "state_age": est.age_s if math.isfinite(est.age_s) else -1.0,
            "dl_miss": float(self.summary.deadline_misses),
            "scans": float(self._worker.integrated),
            "fault": float(self._fault.value),
            "goal_idx": float(self.goals.index),
            # Rolling latency over the last ~10 s (500 ticks at 50 Hz, 100 scans at 10 Hz): an endurance run
            # sees latency drift from the GCS link, where the end-of-run summary has only whole-run figures.
            "tick_p50": self._tick_s.recent_percentile_ms(_HEALTH_TICK_WINDOW, 50.0),
            "tick_p99": self._tick_s.recent_percentile_ms(_HEALTH_TICK_WINDOW, 99.0),
            "s2l_p99": self._worker.scan_to_latent_s.recent_percentile_ms(_HEALTH_SCAN_WINDOW, 99.0),
            "ticks": float(self.summary.ticks),
            "guard": float(self.summary.guarded_ticks),
            "recover": float(self.summary.recovery_ticks),
        }
        if est.valid:
            figures["goal_dist"] = float(np.linalg.norm(self.goals.goal_enu_m - est.position_enu_m))
        # Dropped-and-counted input figures (DESIGN.md: malformed packets are counted, never crash anything).
        lidar_stats = getattr(self.lidar, "stats", None)
        for name, attr in (
            ("lid_size", "wrong_size"),
            ("lid_fid", "wrong_frame_id"),
            ("lid_dup", "duplicates"),
            ("lid_inc", "incomplete_frames"),
            ("lid_part", "frames_partial"),
        ):
            if lidar_stats is not None and hasattr(lidar_stats, attr):
                figures[name] = float(getattr(lidar_stats, attr))
        link_stats = getattr(self.link, "stats", None)
        for name, attr in (("mav_nonf", "non_finite"), ("mav_bad", "malformed")):
            if link_stats is not None and hasattr(link_stats, attr):
                figures[name] = float(getattr(link_stats, attr))
        for name, value in figures.items():
            self.link.send_named_value_float(name, value)

    def _note(self, text: str, severity: int) -> None:
        _LOG.info(text)
        self.summary.events.append(text)
        if self.recorder is not None:
            self.recorder.event(EventRecord(self._clock() - self._start_s, text))
        try:
            self.link.send_statustext(severity, text[:200])
        except Exception:  # a report must never stop the loop (or the brake that follows it)
            _LOG.exception("STATUSTEXT not sent")

    def _finish(self, ok: bool, reason: str) -> None:
        self.summary.ok = ok
        self.summary.reason = reason
        self.phase = Phase.DONE
        self._note(("done: " if ok else "stopped: ") + reason, _SEV_INFO if ok else _SEV_WARNING)

    def _close_summary(self) -> RunSummary:
        s = self.summary
        s.phase = self.phase.value
        s.scans_integrated = self._worker.integrated
        s.scans_dropped_busy = self._worker.dropped_busy
        s.fault_events = dict(self._fault_counts)
        s.warm_up_s = float(self.core.warm_up_s or 0.0)
        if s.recording:
            s.recording["record_errors"] = self._record_errors + self._worker.record_errors
        for target, source in ((s.lidar_stats, self.lidar), (s.link_stats, self.link)):
            stats = getattr(source, "stats", None)
            if stats is not None and is_dataclass(stats) and not isinstance(stats, type):
                target.update({k: int(v) for k, v in asdict(stats).items()})
        s.timings_ms = {
            "tick": self._tick_s.summary_ms(),
            "agent_and_convert": self._agent_s.summary_ms(),
            "tick_start_jitter": self._jitter_s.summary_ms(),
            "tsdf": self._worker.tsdf_s.summary_ms(),
            "encoder": self._worker.encode_s.summary_ms(),
            "scan_received_to_latent": self._worker.scan_to_latent_s.summary_ms(),
        }
        if self.recorder is not None:
            s.timings_ms["recorder_tick"] = self._record_s.summary_ms()
        return s
