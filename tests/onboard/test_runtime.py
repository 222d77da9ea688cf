"""OnboardRuntime, tick by tick: start-up, the safety behaviour (DESIGN.md "Safety behaviour") and the loop timing.

Fast and deterministic: the runtime is driven through ``tick(now)`` (and ``run()`` once, with a fake clock and
a fake sleep) with fakes of the autopilot link, the LiDAR receiver and the state estimator (each satisfies its
port in ``onboard.runtime.ports``, which mypy checks), and the real ``PilotCore`` flying the test models of
``onboard.testing_models`` (a fixed-weight encoder and the analytic go-to-goal agent) on the simulated OS1-64's
geometry. Scans are integrated inside the tick
(``threaded_perception=False``), so no test waits on a thread. Every setpoint is checked as the autopilot would
see it: the SET_ATTITUDE_TARGET arguments, converted back from NED/FRD.

The real processes over the wire are in ``test_sitl_onboard.py``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard import frames
from onboard.contract import NearFieldSpec
from onboard.control.progress_recovery import ProgressRecoveryConfig
from onboard.core import CoreConfig, PilotCore, ScanUpdate
from onboard.estimation import EstimatedState, StateEstimator
from onboard.io.autopilot_link import CommandHandle, CommandState, IncomingCommand, LinkStats, PollResult
from onboard.io.lidar_receiver import LidarReceiverStats
from onboard.messages import (
    AttitudeSample,
    AutopilotStatus,
    GeodeticOrigin,
    LidarScan,
    PositionSample,
    StatusText,
)
from onboard.mission import GoalSequencer
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import InferenceError, load_models
from onboard.runtime import AutopilotPort, EstimatorPort, LidarPort, OnboardRuntime, Phase, RuntimeConfig
from onboard.runtime.perception_worker import PerceptionWorker, ScanJob
from onboard.testing_models import build_go_to_goal_agent

sim_lidar = pytest.importorskip("sim_bridge.lidar")

# A monotonic clock is seconds since boot, never 0 at start: the runtime must not assume it starts at 0.
T0 = 5000.0
DT = 0.02  # the default 50 Hz tick
SCAN_PERIOD_S = 0.1  # OS1 at 10 Hz
GOAL = (6.0, 0.0, 1.5)
START = (0.0, 0.0, 1.5)
YAW0 = 0.3  # ENU heading at start-up, held for the whole flight

# MAV_RESULT, MAV_SEVERITY, MAV_LANDED_STATE
ACCEPTED, DENIED = 0, 2
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE = 2, 4, 5
ON_GROUND, IN_AIR = 1, 2

# CoreConfig / AttitudeParams defaults the expectations are derived from.
G = 9.80665
HOVER = 0.5
BRAKE_GAIN = CoreConfig().brake_gain_1_s
BRAKE_MAX = CoreConfig().brake_accel_max_m_s2
BRAKE_TILT_MAX = math.asin(BRAKE_MAX / G)  # the most a brake of |a| <= BRAKE_MAX can tilt

FloatArray = npt.NDArray[np.float64]


# --- fakes ----------------------------------------------------------------------------------------------


class FakeClock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@dataclass
class Setpoint:
    """One SET_ATTITUDE_TARGET as the autopilot receives it."""

    q_ned_frd: FloatArray
    thrust: float
    yaw_rate: float | None
    type_mask: int | None
    time_s: float

    @property
    def quat_enu_flu(self) -> FloatArray:
        return frames.quat_ned_frd_to_enu_flu(self.q_ned_frd)

    @property
    def body_z_enu(self) -> FloatArray:
        return frames.quat_rotate(self.quat_enu_flu, np.array([0.0, 0.0, 1.0]))

    @property
    def yaw_enu(self) -> float:
        return frames.quat_to_yaw(self.quat_enu_flu)

    @property
    def tilt_rad(self) -> float:
        return frames.quat_tilt_rad(self.q_ned_frd)

    def finite(self) -> bool:
        numbers = [*self.q_ned_frd.tolist(), self.thrust, 0.0 if self.yaw_rate is None else self.yaw_rate]
        return all(math.isfinite(v) for v in numbers)


class FakeLink:
    """The autopilot link: records what the runtime sends and, with ``autopilot=True``, answers like PX4.

    The PX4 model is the minimum the start-up needs: commands are acknowledged on the next poll (refused if
    named in ``refuse``, never answered if named in ``ignore``); arming arms; takeoff flies AUTO.TAKEOFF for
    ``takeoff_polls`` polls and then switches to Hold (AUTO.LOITER) in the air; Offboard, Hold and Land switch
    the mode; Land lands and disarms after ``land_polls`` polls. Every mode change is a new HEARTBEAT.
    """

    def __init__(self, clock: FakeClock, autopilot: bool = True) -> None:
        self.clock = clock
        self.autopilot = autopilot
        self.status: AutopilotStatus | None = None
        self.commands: list[tuple[str, CommandHandle]] = []
        self.setpoints: list[Setpoint] = []
        self.texts: list[tuple[int, str]] = []
        self.named: list[tuple[str, float]] = []
        self.latents: list[FloatArray] = []
        self.refuse: set[str] = set()
        self.ignore: set[str] = set()
        self.poll_error: Exception | None = None
        self.send_error: Exception | None = None  # raised by every send_* while set
        self.sample_source: Callable[[float], PollResult] | None = None
        self.autopilot_texts: list[str] = []
        self.takeoff_polls = 10
        self.land_polls = 10
        self.stats = LinkStats()
        self.global_origin: GeodeticOrigin | None = None
        self.home_alt_amsl_m: float | None = None
        self.acks: list[tuple[int, int]] = []  # (command, MAV_RESULT) of every COMMAND_ACK sent
        self.mission_out: list[Any] = []
        self._takeoff_left: int | None = None
        self._land_left: int | None = None

    # --- autopilot side -----------------------------------------------------------------------------------

    def set_status(
        self,
        *,
        armed: bool | None = None,
        mode: str | None = None,
        landed: int | None = None,
        heartbeat: bool = True,
    ) -> None:
        """A HEARTBEAT (``heartbeat=True``) and/or EXTENDED_SYS_STATE changes the status."""
        old = self.status or AutopilotStatus(False, 0, "AUTO.LOITER", 3, ON_GROUND, self.clock.t)
        self.status = AutopilotStatus(
            armed=old.armed if armed is None else armed,
            custom_mode=0,
            mode_name=old.mode_name if mode is None else mode,
            system_status=4,
            landed_state=old.landed_state if landed is None else landed,
            heartbeat_monotonic_s=self.clock.t if heartbeat else old.heartbeat_monotonic_s,
        )

    def _autopilot_step(self) -> None:
        now = self.clock.t
        for name, h in self.commands:
            if h.done or name in self.ignore:
                continue
            ok = name not in self.refuse
            h.state = CommandState.ACKED
            h.result = ACCEPTED if ok else DENIED
            h.done_monotonic_s = now
            if not ok:
                continue
            if name == "arm":
                self.set_status(armed=True)
            elif name == "takeoff":
                self.set_status(mode="AUTO.TAKEOFF")
                self._takeoff_left = self.takeoff_polls
            elif name.startswith("mode:"):
                self.set_status(mode=name[5:])
            elif name == "hold":
                self.set_status(mode="AUTO.LOITER")
            elif name == "land":
                self.set_status(mode="AUTO.LAND")
                self._land_left = self.land_polls
        if self._takeoff_left is not None:
            self._takeoff_left -= 1
            if self._takeoff_left == self.takeoff_polls // 2:
                self.set_status(landed=IN_AIR, heartbeat=False)
            if self._takeoff_left <= 0:
                self._takeoff_left = None
                self.set_status(mode="AUTO.LOITER", landed=IN_AIR)
        if self._land_left is not None:
            self._land_left -= 1
            if self._land_left <= 0:
                self._land_left = None
                self.set_status(armed=False, landed=ON_GROUND)

    # --- AutopilotLink API -------------------------------------------------------------------------------

    def poll(self) -> PollResult:
        if self.poll_error is not None:
            raise self.poll_error
        if self.autopilot:
            self._autopilot_step()
        res = self.sample_source(self.clock.t) if self.sample_source is not None else PollResult()
        res.status_texts.extend(StatusText(6, t, self.clock.t) for t in self.autopilot_texts)
        self.autopilot_texts.clear()
        return res

    def _command(self, name: str) -> CommandHandle:
        h = CommandHandle(command=0, params=(0.0,) * 7, target_component=1, sent_monotonic_s=self.clock.t)
        self.commands.append((name, h))
        return h

    def arm(self, force: bool = False) -> CommandHandle:
        return self._command("arm")

    def takeoff(self, altitude_amsl_m: float = math.nan) -> CommandHandle:
        return self._command("takeoff")

    def set_mode_name(self, mode_name: str) -> CommandHandle:
        return self._command(f"mode:{mode_name}")

    def hold(self) -> CommandHandle:
        return self._command("hold")

    def land(self) -> CommandHandle:
        return self._command("land")

    def send_attitude_target(
        self,
        q_ned_frd: Any,
        thrust: float,
        body_yaw_rate_frd_rad_s: float | None = None,
        type_mask: int | None = None,
    ) -> bool:
        if self.send_error is not None:
            raise self.send_error
        self.setpoints.append(
            Setpoint(
                np.array(q_ned_frd, dtype=np.float64),
                float(thrust),
                body_yaw_rate_frd_rad_s,
                type_mask,
                self.clock.t,
            )
        )
        return True

    def send_statustext(self, severity: int, text: str) -> bool:
        if self.send_error is not None:
            raise self.send_error
        self.texts.append((severity, text))
        return True

    def send_named_value_float(self, name: str, value: float) -> bool:
        if self.send_error is not None:
            raise self.send_error
        assert len(name) <= 10, name
        self.named.append((name, value))
        return True

    def send_debug_float_array(self, array_id: int, name: str, values: Any) -> bool:
        self.latents.append(np.array(values, dtype=np.float64))
        return True

    def send_command_ack(self, cmd: IncomingCommand, result: int) -> bool:
        self.acks.append((cmd.command, int(result)))
        return True

    def send_mission_message(self, msg: Any) -> bool:
        self.mission_out.append(msg)
        return True

    # --- helpers for the tests ---------------------------------------------------------------------------

    def names(self) -> list[str]:
        return [name for name, _ in self.commands]

    def handle(self, name: str) -> CommandHandle:
        return next(h for n, h in reversed(self.commands) if n == name)

    def text_matching(self, part: str) -> list[tuple[int, str]]:
        return [(s, t) for s, t in self.texts if part in t]


class FakeLidar:
    def __init__(self) -> None:
        self.scans: list[LidarScan] = []
        self.error: Exception | None = None
        self.stats = LidarReceiverStats()

    def poll(self) -> list[LidarScan]:
        if self.error is not None:
            raise self.error
        out, self.scans = self.scans, []
        return out


def state(
    position: Sequence[float] = START,
    velocity: Sequence[float] = (0.0, 0.0, 0.0),
    yaw: float = YAW0,
    age_s: float = 0.01,
    valid: bool = True,
    quat: Sequence[float] | None = None,
) -> EstimatedState:
    return EstimatedState(
        position_enu_m=np.array(position, dtype=np.float64),
        velocity_enu_m_s=np.array(velocity, dtype=np.float64),
        quat_enu_flu=np.array(quat, dtype=np.float64) if quat is not None else frames.quat_from_yaw(yaw),
        rates_flu_rad_s=np.zeros(3),
        age_s=age_s,
        valid=valid,
    )


NO_STATE = state(position=(0.0, 0.0, 0.0), age_s=math.inf, valid=False, yaw=0.0)


class FakeAutopilotClock:
    """The estimator's autopilot clock as the runtime watches it: a count of its resets (a reboot)."""

    def __init__(self) -> None:
        self.resets = 0


class FakeEstimator:
    """Returns whatever estimate the test sets; LiDAR stamps are local time in ns; every pose is known."""

    def __init__(self) -> None:
        self.state = NO_STATE
        self.autopilot_clock = FakeAutopilotClock()

    def add_samples(self, attitude: Any = (), position: Any = ()) -> None:
        pass

    def observe_lidar_scan(self, scan: LidarScan) -> None:
        pass

    def lidar_time_to_local(self, timestamps_ns: Any) -> FloatArray:
        return np.asarray(timestamps_ns, dtype=np.float64) * 1e-9

    def poses_at(self, times_s: Any) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        n = np.atleast_1d(times_s).shape[0]
        known = bool(np.all(np.isfinite(self.state.position_enu_m)))  # as the real one: no pose from NaN
        return (
            np.tile(np.nan_to_num(self.state.position_enu_m), (n, 1)),
            np.tile(frames.quat_from_yaw(YAW0), (n, 1)),
            np.full(n, known),
        )

    def predict(self, tick_time_s: float) -> EstimatedState:
        return self.state


def _the_fakes_are_ports(clock: FakeClock) -> tuple[AutopilotPort, LidarPort, EstimatorPort]:
    """Never called: mypy checks here that the fakes offer what the runtime's ports require."""
    return FakeLink(clock), FakeLidar(), FakeEstimator()


# A cylinder of wall 5 m around the sensor: a plausible frame, cheap to build once.
_RANGE_M = np.full((64, 512), 5.0, dtype=np.float32)


def make_scan(end_local_s: float, sensor_minus_local_s: float = 0.0) -> LidarScan:
    """A complete 100 ms revolution whose last column was measured at ``end_local_s`` (local clock)."""
    t = np.linspace(end_local_s - SCAN_PERIOD_S, end_local_s, 512) + sensor_minus_local_s
    return LidarScan(
        frame_id=0,
        timestamps_ns=np.round(t * 1e9).astype(np.int64),
        range_m=_RANGE_M.copy(),
        received_monotonic_s=end_local_s + 0.002,
    )


# --- the rig --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def geometry() -> LidarGeometry:
    return LidarGeometry.from_metadata_json(sim_lidar.metadata_json(sim_lidar.make_sensor_info()))


# These rigs hold the vehicle still and compare what the runtime sent with a second call of ``core.act``; the
# stuck recovery would take over after its window and a second call would advance its state, so it is off here
# (test_recovery_ticks_are_counted_and_reported flies it).
NO_RECOVERY = CoreConfig(progress_recovery=None)


@pytest.fixture
def core(models: tuple[Path, Path], geometry: LidarGeometry) -> PilotCore:
    return PilotCore(load_models(*models), geometry, NO_RECOVERY)


class Rig:
    """One runtime with its fakes, a fake clock, and a LiDAR that delivers a scan every 100 ms while on."""

    def __init__(
        self,
        core: PilotCore,
        config: RuntimeConfig | None = None,
        goals: Sequence[Sequence[float]] = (GOAL,),
        estimator: Any = None,
        autopilot: bool = True,
        sensor_minus_local_s: float = 0.0,
        recorder: Any = None,
    ) -> None:
        self.clock = FakeClock()
        self.link = FakeLink(self.clock, autopilot=autopilot)
        self.lidar = FakeLidar()
        self.est = estimator if estimator is not None else FakeEstimator()
        self.core = core
        self.goals = GoalSequencer(goals)
        self.config = config or RuntimeConfig()
        self.rt = OnboardRuntime(
            self.link,
            self.lidar,
            core,
            self.est,
            self.goals,
            self.config,
            clock=self.clock,
            threaded_perception=False,
            recorder=recorder,
        )
        self.lidar_on = True
        self.sensor_minus_local_s = sensor_minus_local_s
        self.next_scan_s = T0
        self.last_scan_mid_s = -math.inf

    @property
    def now(self) -> float:
        return self.clock.t

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.clock.t += DT
            if self.lidar_on and self.clock.t >= self.next_scan_s:
                scan = make_scan(self.clock.t - 0.005, self.sensor_minus_local_s)
                self.lidar.scans.append(scan)
                # The runtime stamps a latent with the time of the scan's middle column.
                self.last_scan_mid_s = float(scan.timestamps_ns[256]) * 1e-9 - self.sensor_minus_local_s
                self.next_scan_s += SCAN_PERIOD_S
            self.rt.tick(self.clock.t)

    def step_until(self, predicate: Callable[[], bool], max_s: float, what: str) -> float:
        """Ticks until ``predicate`` holds; returns the time it first held."""
        end = self.clock.t + max_s
        while not predicate():
            assert self.clock.t < end, (
                f"no {what} within {max_s} s; phase {self.rt.phase}, events {self.rt.summary.events[-6:]}"
            )
            self.step()
        return self.clock.t

    def step_for(self, seconds: float) -> None:
        self.step(round(seconds / DT))

    def fly_to_mission(self) -> None:
        """Heartbeat, a valid estimate, LiDAR: auto start-up up to the mission, with Offboard confirmed."""
        self.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
        if isinstance(self.est, FakeEstimator):
            self.est.state = state()
        self.step_until(
            lambda: (
                self.rt.phase is Phase.MISSION
                and self.link.status is not None
                and self.link.status.mode_name == "OFFBOARD"
            ),
            10.0,
            "mission",
        )
        self.step()

    def expected_agent_setpoint(self, est: EstimatedState) -> tuple[FloatArray, float]:
        """The agent's setpoint for this estimate and the current goal, at the held start-up heading."""
        cmd = self.core.act(est.position_enu_m, est.velocity_enu_m_s, YAW0, self.goals.goal_enu_m).command
        return frames.quat_enu_flu_to_ned_frd(cmd.quat_enu_flu), cmd.thrust_norm


def assert_brake(sp: Setpoint, velocity_enu: Sequence[float] | None, yaw: float = YAW0) -> None:
    """A brake-and-hover setpoint: body z along ``-gain * v`` (bounded) + g, hover thrust for that, held yaw.

    ``velocity_enu=None``: the velocity is unknown, so level at exactly hover thrust.
    """
    assert sp.finite()
    if velocity_enu is None:
        accel = np.zeros(3)
    else:
        accel = -BRAKE_GAIN * np.asarray(velocity_enu, dtype=np.float64)
        if np.linalg.norm(accel) > BRAKE_MAX:
            accel *= BRAKE_MAX / np.linalg.norm(accel)
    f = accel + np.array([0.0, 0.0, G])
    np.testing.assert_allclose(sp.body_z_enu, f / np.linalg.norm(f), atol=1e-6)
    assert sp.thrust == pytest.approx(HOVER * np.linalg.norm(f) / G, abs=1e-6)
    assert sp.tilt_rad <= BRAKE_TILT_MAX + 1e-9  # level-ish: never more than the brake's bound
    assert frames.wrap_pi(sp.yaw_enu - yaw) == pytest.approx(0.0, abs=1e-6)


def assert_agent(rig: Rig, sp: Setpoint, est: EstimatedState) -> None:
    q, thrust = rig.expected_agent_setpoint(est)
    np.testing.assert_allclose(sp.q_ned_frd, q, atol=1e-9)
    assert sp.thrust == pytest.approx(thrust, abs=1e-9)


# --- start-up -------------------------------------------------------------------------------------------


def test_auto_startup_waits_arms_takes_off_streams_then_enters_offboard(core: PilotCore) -> None:
    rig = Rig(core, autopilot=False)
    link, rt = rig.link, rig.rt
    rig.step_for(1.0)
    assert rt.phase is Phase.WAIT_AUTOPILOT and link.commands == [] and link.setpoints == []

    link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.step()
    assert rt.phase is Phase.WAIT_READY
    rig.step_for(1.0)  # LiDAR latents arrive, but the state estimate is not valid yet
    assert rt.phase is Phase.WAIT_READY and link.commands == []

    rig.est.state = state()
    rig.step(2)
    assert rt.phase is Phase.ARMING and link.names() == ["arm"]
    rig.step(10)  # waiting for the ACK: no retransmission from the runtime (the link retries)
    assert link.names() == ["arm"]

    arm = link.handle("arm")
    arm.state, arm.result, arm.done_monotonic_s = CommandState.ACKED, ACCEPTED, rig.now
    link.set_status(armed=True)
    rig.step(2)
    assert rt.phase is Phase.TAKEOFF and link.names() == ["arm", "takeoff"]

    takeoff = link.handle("takeoff")
    takeoff.state, takeoff.result, takeoff.done_monotonic_s = CommandState.ACKED, ACCEPTED, rig.now
    link.set_status(mode="AUTO.TAKEOFF")
    rig.step(5)
    link.set_status(landed=IN_AIR, heartbeat=False)  # EXTENDED_SYS_STATE: in the air, still climbing
    rig.step(5)
    assert rt.phase is Phase.TAKEOFF
    link.set_status(mode="AUTO.LOITER")  # PX4 holds at MIS_TAKEOFF_ALT
    rig.step()
    assert rt.phase is Phase.ENTER_OFFBOARD
    t_stream = rig.now
    first_stream = len(link.setpoints)

    # Setpoints stream for offboard_stream_s before Offboard is requested (PX4 refuses it without a stream).
    rig.step_until(lambda: "mode:OFFBOARD" in link.names(), 2.0, "Offboard request")
    streamed = link.setpoints[first_stream:-1]  # those sent before the tick that asked
    assert rig.now - t_stream >= rig.config.offboard_stream_s - 1e-9
    assert len(streamed) >= round(rig.config.offboard_stream_s / DT) - 1
    assert all(sp.finite() for sp in streamed)
    assert rt.phase is Phase.ENTER_OFFBOARD
    # The stream is the agent's setpoint towards the goal (east): tilted east, at the held heading.
    assert_agent(rig, streamed[-1], rig.est.state)
    assert streamed[-1].body_z_enu[0] > 0.1

    offboard = link.handle("mode:OFFBOARD")
    offboard.state, offboard.result, offboard.done_monotonic_s = CommandState.ACKED, ACCEPTED, rig.now
    rig.step()
    assert rt.phase is Phase.MISSION
    # The heartbeat (1 Hz) still says Hold after the ACK: that is not a takeover, the runtime keeps flying.
    rig.step_for(0.8)
    assert rt.phase is Phase.MISSION
    assert_agent(rig, link.setpoints[-1], rig.est.state)
    link.set_status(mode="OFFBOARD")
    rig.step_for(0.5)
    assert rt.phase is Phase.MISSION
    assert link.names() == ["arm", "takeoff", "mode:OFFBOARD"]
    assert rt.summary.ok is False and rt.summary.reason == ""


def test_takeoff_completes_only_on_a_heartbeat_newer_than_the_takeoff_ack(core: PilotCore) -> None:
    """The 1 Hz heartbeat still shows the pre-takeoff Hold while EXTENDED_SYS_STATE already says in the air."""
    rig = Rig(core, autopilot=False)
    link = rig.link
    link.set_status(armed=True, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_until(lambda: "takeoff" in link.names(), 2.0, "takeoff")
    takeoff = link.handle("takeoff")
    takeoff.state, takeoff.result, takeoff.done_monotonic_s = CommandState.ACKED, ACCEPTED, rig.now
    rig.step(3)
    link.set_status(landed=IN_AIR, heartbeat=False)  # climbing; the heartbeat is still the old Hold
    rig.step_for(0.5)
    assert rig.rt.phase is Phase.TAKEOFF, "Offboard must not start before the takeoff is done"
    link.set_status(mode="AUTO.TAKEOFF")
    rig.step_for(0.5)
    link.set_status(mode="AUTO.LOITER")
    rig.step()
    assert rig.rt.phase is Phase.ENTER_OFFBOARD


@pytest.mark.parametrize("ack_first", [True, False])
def test_armed_heartbeat_before_or_with_the_arm_ack_still_sends_takeoff(
    core: PilotCore, ack_first: bool
) -> None:
    """The heartbeat can show "armed" in the same poll as the ACK, or before an ACK that is lost."""
    rig = Rig(core, autopilot=False)
    link = rig.link
    link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_until(lambda: "arm" in link.names(), 2.0, "arm")
    arm = link.handle("arm")
    link.set_status(armed=True)
    if ack_first:
        arm.state, arm.result, arm.done_monotonic_s = CommandState.ACKED, ACCEPTED, rig.now
    rig.step(3)
    if not ack_first:
        arm.state, arm.done_monotonic_s = CommandState.TIMED_OUT, rig.now
        rig.step(3)
    assert rig.rt.phase is Phase.TAKEOFF
    assert link.names() == ["arm", "takeoff"]


def test_auto_startup_with_a_px4_like_autopilot_reaches_the_mission(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    assert rig.link.names() == ["arm", "takeoff", "mode:OFFBOARD"]
    # The latent goes to the ground station (DEBUG_FLOAT_ARRAY), one per integrated scan.
    assert len(rig.link.latents) >= 5 and rig.link.latents[-1].shape == (50,)
    np.testing.assert_allclose(rig.link.latents[-1], core.latent, rtol=1e-6)
    # Health figures for the ground station, all named within MAVLink's 10 characters (the fake checks).
    names = {n for n, _ in rig.link.named}
    assert {"lidar_age", "state_age", "dl_miss", "fault"} <= names


def test_recovery_ticks_are_counted_and_reported(models: tuple[Path, Path], geometry: LidarGeometry) -> None:
    # The default core, with its stuck recovery; the fake vehicle never moves, so it never gets closer.
    window_s = ProgressRecoveryConfig().window_s
    rig = Rig(PilotCore(load_models(*models), geometry), goals=((500.0, 0.0, 1.5),))
    rig.fly_to_mission()
    rig.step_until(lambda: rig.rt.summary.recovery_ticks > 0, window_s + 0.1, "recovery")
    first = rig.rt.summary.recovery_ticks
    rig.step_for(1.0)
    assert rig.rt.phase is Phase.MISSION
    assert rig.rt.summary.recovery_ticks == first + round(1.0 / DT)  # every tick of it, within its duration
    reported = [v for n, v in rig.link.named if n == "recover"]
    assert reported and reported[-1] > 0 and reported == sorted(reported)


def test_arm_refused_stops_with_the_reason(core: PilotCore) -> None:
    rig = Rig(core)
    rig.link.refuse.add("arm")
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_until(lambda: rig.rt.phase is Phase.DONE, 3.0, "stop")
    s = rig.rt.summary
    assert s.ok is False
    assert "arming refused" in s.reason and f"result {DENIED}" in s.reason
    assert rig.link.names() == ["arm"]
    assert rig.link.text_matching("stopped: arming refused")
    n = len(rig.link.setpoints)
    rig.step(10)  # done is done: ticking on sends nothing, arms nothing, reports no error
    assert len(rig.link.setpoints) == n and rig.link.names() == ["arm"]
    assert not rig.link.text_matching("tick error")


def test_takeoff_refused_stops_with_the_reason(core: PilotCore) -> None:
    rig = Rig(core)
    rig.link.refuse.add("takeoff")
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_until(lambda: rig.rt.phase is Phase.DONE, 3.0, "stop")
    assert rig.rt.summary.ok is False and "takeoff refused" in rig.rt.summary.reason


def test_no_heartbeat_within_ready_timeout_stops(core: PilotCore) -> None:
    rig = Rig(core, RuntimeConfig(ready_timeout_s=2.0))
    rig.est.state = state()
    rig.step_for(1.9)
    assert rig.rt.phase is Phase.WAIT_AUTOPILOT
    rig.step_for(0.2)
    assert rig.rt.phase is Phase.DONE
    assert rig.rt.summary.ok is False and rig.rt.summary.reason == "no heartbeat from the autopilot"
    assert rig.link.commands == []


def test_not_ready_within_ready_timeout_names_what_is_missing(core: PilotCore) -> None:
    rig = Rig(core, RuntimeConfig(ready_timeout_s=2.0))
    rig.lidar_on = False
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_for(2.2)
    assert rig.rt.phase is Phase.DONE and rig.rt.summary.ok is False
    assert "no LiDAR" in rig.rt.summary.reason and "state estimate" not in rig.rt.summary.reason
    assert rig.link.commands == []


def test_a_lidar_that_stopped_before_arming_is_not_ready(core: PilotCore) -> None:
    """One old latent is not a working sensor: the runtime must not arm and take off blind."""
    rig = Rig(core, RuntimeConfig(ready_timeout_s=3.0))
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.step_for(0.5)  # scans arrive, state not valid yet
    rig.lidar_on = False
    rig.step_for(1.0)
    rig.est.state = state()
    rig.step_for(1.0)
    assert rig.link.commands == [] and rig.rt.phase is Phase.WAIT_READY
    rig.step_for(1.0)
    assert rig.rt.phase is Phase.DONE and "no LiDAR" in rig.rt.summary.reason


# --- the mission: faults and recovery ----------------------------------------------------------------------


@pytest.mark.parametrize("velocity", [(1.0, 0.0, 0.0), (0.0, -4.0, 0.5), (0.0, 0.0, 0.0)])
def test_stale_lidar_brakes_against_the_velocity_at_hover_thrust_and_reports(
    core: PilotCore, velocity: tuple[float, float, float]
) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = est = state(velocity=velocity)
    rig.step()
    assert_agent(rig, rig.link.setpoints[-1], est)
    rig.lidar_on = False
    last_latent = rig.last_scan_mid_s
    n_before = len(rig.link.setpoints)
    rig.step_until(lambda: bool(rig.link.text_matching("brake-and-hover")), 1.0, "brake")
    # Agent setpoints until the newest latent is older than stale_lidar_s, then brake-and-hover.
    for sp in rig.link.setpoints[n_before:]:
        if sp.time_s - last_latent <= rig.config.stale_lidar_s:
            assert_agent(rig, sp, est)
        else:
            assert_brake(sp, velocity)
    first_brake = next(
        sp.time_s
        for sp in rig.link.setpoints[n_before:]
        if sp.time_s - last_latent > rig.config.stale_lidar_s
    )
    assert first_brake - last_latent <= rig.config.stale_lidar_s + DT + 1e-9
    assert rig.link.text_matching("brake-and-hover: LIDAR_STALE") == [
        (SEV_WARNING, "brake-and-hover: LIDAR_STALE")
    ]
    rig.step_for(0.5)  # still braking, one setpoint per tick, reported once
    assert_brake(rig.link.setpoints[-1], velocity)
    assert len(rig.link.text_matching("brake-and-hover")) == 1
    assert rig.rt.phase is Phase.MISSION
    assert rig.link.names() == ["arm", "takeoff", "mode:OFFBOARD"]


def test_stale_lidar_persisting_asks_for_hold_then_land(core: PilotCore) -> None:
    rig = Rig(core)
    cfg = rig.config
    rig.fly_to_mission()
    rig.lidar_on = False
    t_brake = rig.step_until(lambda: bool(rig.link.text_matching("brake-and-hover")), 1.0, "brake")
    t_hold = rig.step_until(lambda: "hold" in rig.link.names(), 3.0, "Hold request")
    assert cfg.brake_before_hold_s < t_hold - t_brake <= cfg.brake_before_hold_s + DT + 1e-9
    assert rig.rt.phase is Phase.FAILSAFE_HOLD
    assert rig.link.text_matching("asking for Hold")[0][0] == SEV_CRITICAL
    # Braking until the request: every tick sent a brake setpoint. After it, the autopilot holds on its own
    # (and would fall back to Hold after COM_OF_LOSS_T anyway), so the stream stops.
    n = len(rig.link.setpoints)
    rig.step()
    assert rig.link.status is not None and rig.link.status.mode_name == "AUTO.LOITER"
    t_in_hold = rig.now
    t_land = rig.step_until(lambda: "land" in rig.link.names(), 10.0, "Land request")
    assert cfg.hold_before_land_s - 2 * DT < t_land - t_in_hold <= cfg.hold_before_land_s + 2 * DT
    assert len(rig.link.setpoints) == n
    assert rig.rt.phase is Phase.FAILSAFE_LAND
    assert rig.link.text_matching("fault persists in Hold (LIDAR_STALE): landing")
    rig.step_until(lambda: rig.rt.phase is Phase.DONE, 2.0, "landed")
    assert rig.rt.summary.ok is False and rig.rt.summary.reason == "landed after a failsafe"
    assert rig.link.names() == ["arm", "takeoff", "mode:OFFBOARD", "hold", "land"]


def test_fault_clearing_in_hold_does_not_land(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.lidar_on = False
    rig.step_until(lambda: rig.rt.phase is Phase.FAILSAFE_HOLD, 3.0, "Hold")
    rig.step_for(2.0)
    rig.lidar_on = True
    rig.next_scan_s = rig.now
    rig.step_for(10.0)
    assert rig.rt.phase is Phase.FAILSAFE_HOLD and "land" not in rig.link.names()


def test_recovery_before_the_escalation_returns_to_the_agent(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = est = state(velocity=(0.5, 0.2, 0.0))
    rig.lidar_on = False
    rig.step_until(lambda: bool(rig.link.text_matching("brake-and-hover")), 1.0, "brake")
    rig.step_for(0.4)
    assert_brake(rig.link.setpoints[-1], (0.5, 0.2, 0.0))
    rig.lidar_on = True
    rig.next_scan_s = rig.now
    rig.step_until(lambda: bool(rig.link.text_matching("inputs recovered")), 0.5, "recovery")
    assert rig.link.text_matching("inputs recovered") == [(SEV_NOTICE, "inputs recovered")]
    assert_agent(rig, rig.link.setpoints[-1], est)
    # A second short outage: the escalation timer starts again from zero, so no Hold although the two
    # outages add up to more than brake_before_hold_s.
    rig.lidar_on = False
    rig.step_until(lambda: len(rig.link.text_matching("brake-and-hover")) == 2, 1.0, "second brake")
    rig.step_for(0.7)
    rig.lidar_on = True
    rig.next_scan_s = rig.now
    rig.step_for(0.5)
    assert rig.rt.phase is Phase.MISSION and "hold" not in rig.link.names()
    assert_agent(rig, rig.link.setpoints[-1], est)


def test_invalid_state_brakes_level_at_hover_thrust(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = state(velocity=(2.0, 0.0, 0.0), valid=False, age_s=0.5)
    rig.step()
    # The estimate is not valid, so its velocity is not used either: level, exactly hover thrust.
    assert_brake(rig.link.setpoints[-1], None)
    assert rig.link.text_matching("brake-and-hover: STATE_STALE")
    assert rig.rt.phase is Phase.MISSION


@pytest.mark.parametrize("age_s", [0.25, math.inf, math.nan])
def test_old_state_brakes(core: PilotCore, age_s: float) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = state(velocity=(1.0, 0.0, 0.0), age_s=age_s)
    rig.step()
    sp = rig.link.setpoints[-1]
    assert sp.finite() and sp.tilt_rad <= BRAKE_TILT_MAX + 1e-9
    assert rig.link.text_matching("brake-and-hover: STATE_STALE")


def test_real_estimator_goes_stale_when_positions_stop(core: PilotCore) -> None:
    """With the real StateEstimator: LOCAL_POSITION_NED stops, attitude goes on -> stale after 0.2 s."""
    estimator = StateEstimator()
    rig = Rig(core, estimator=estimator, sensor_minus_local_s=-123.0)
    boot_minus_local = -4000.0
    positions_on = [True]

    def samples(now: float) -> PollResult:
        remote = now - 0.003 + boot_minus_local
        res = PollResult()
        res.attitude.append(AttitudeSample(remote, now - 0.001, frames.quat_from_yaw(YAW0), np.zeros(3)))
        if positions_on[0]:
            res.position.append(
                PositionSample(remote, now - 0.001, np.array(START), np.zeros(3), "LOCAL_POSITION_NED")
            )
        return res

    rig.link.sample_source = samples
    rig.fly_to_mission()
    assert rig.rt.summary.scans_unregistered <= 2  # the first scans, before there is a pose history
    rig.step()
    assert_agent(rig, rig.link.setpoints[-1], state())
    positions_on[0] = False
    t_off = rig.now
    rig.step_until(lambda: bool(rig.link.text_matching("brake-and-hover")), 1.0, "brake")
    assert rig.now - t_off == pytest.approx(estimator.config.stale_after_s, abs=2 * DT)
    assert rig.link.text_matching("brake-and-hover")[0][1].startswith("brake-and-hover: STATE_STALE")
    assert_brake(rig.link.setpoints[-1], None)


@pytest.mark.parametrize("bad", ["position", "velocity", "latent"])
def test_non_finite_numbers_brake(core: PilotCore, bad: str) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    velocity = (1.0, 0.0, 0.0)
    if bad == "position":
        rig.est.state = state(position=(math.nan, 0.0, 1.5), velocity=velocity)
    elif bad == "velocity":
        rig.est.state = state(velocity=(math.inf, 0.0, 0.0))
    else:
        rig.est.state = state(velocity=velocity)
        core.latent = np.full(50, np.nan, dtype=np.float32)
        rig.lidar_on = False  # no new scan replaces the poisoned latent
    rig.step()
    assert (
        rig.link.text_matching("brake-and-hover")
        and "NON_FINITE" in rig.link.text_matching("brake-and-hover")[0][1]
    )
    # A finite velocity is braked against; a non-finite one is unknown: level.
    assert_brake(rig.link.setpoints[-1], None if bad == "velocity" else velocity)


def test_a_non_finite_attitude_at_start_up_does_not_poison_the_held_heading(core: PilotCore) -> None:
    rig = Rig(core)
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state(quat=(math.nan, 0.0, 0.0, 0.0))
    rig.step()
    rig.est.state = state()
    rig.step_until(lambda: rig.rt.phase is Phase.MISSION, 10.0, "mission")
    rig.step_for(0.5)
    assert not rig.link.text_matching("brake-and-hover")
    assert_agent(rig, rig.link.setpoints[-1], rig.est.state)


def test_inference_error_brakes_never_raises_and_escalates(
    core: PilotCore, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = state(velocity=(1.0, 0.0, 0.0))

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise InferenceError("agent produced NaN")

    monkeypatch.setattr(core, "act", broken)
    rig.step()
    assert_brake(rig.link.setpoints[-1], (1.0, 0.0, 0.0))
    assert rig.link.text_matching("brake-and-hover: INFERENCE")
    n_events = len(rig.rt.summary.events)
    rig.step_for(0.5)
    assert len(rig.rt.summary.events) <= n_events + 1, (
        "a persistent error must not grow the event log per tick"
    )
    assert any("agent produced NaN" in e for e in rig.rt.summary.events)
    rig.step_until(lambda: rig.rt.phase is Phase.FAILSAFE_HOLD, 1.0, "Hold")
    assert not rig.link.text_matching("tick error")


@pytest.mark.parametrize("where", ["link", "lidar"])
def test_input_exception_does_not_raise_brakes_reports_once_and_escalates(
    core: PilotCore, where: str
) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = state(velocity=(1.0, 0.0, 0.0))
    err = RuntimeError("socket went away")
    if where == "link":
        rig.link.poll_error = err
    else:
        rig.lidar.error = err
    rig.step()  # must not raise
    # The estimate (still fresh) says 1 m/s east: the brake opposes it.
    assert_brake(rig.link.setpoints[-1], (1.0, 0.0, 0.0))
    assert rig.link.text_matching("brake-and-hover: ERROR")
    reports = [(s, t) for s, t in rig.link.texts if "socket went away" in t]
    assert reports and reports[0][0] == SEV_CRITICAL
    rig.step_for(0.5)
    assert len([t for _, t in rig.link.texts if "socket went away" in t]) <= 2, (
        "reports must not flood the link"
    )
    assert len(rig.rt.summary.events) < 40
    assert rig.rt.summary.tick_errors >= 25
    # Persisting, it escalates like any other fault.
    rig.step_until(lambda: "hold" in rig.link.names(), 1.0, "Hold request")
    assert rig.rt.phase is Phase.FAILSAFE_HOLD


def test_input_exception_that_clears_returns_to_the_agent(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = est = state()
    rig.link.poll_error = RuntimeError("transient")
    rig.step(3)
    rig.link.poll_error = None
    rig.step()
    assert rig.link.text_matching("inputs recovered")
    assert_agent(rig, rig.link.setpoints[-1], est)
    assert rig.rt.phase is Phase.MISSION


def test_failing_sends_inside_the_tick_do_not_raise(core: PilotCore) -> None:
    """Setpoints, STATUSTEXT and health figures all raising (the real link counts such errors instead)."""
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = est = state()
    rig.link.send_error = OSError("no buffer space")
    ticks = rig.rt.summary.ticks
    rig.step(5)  # must not raise
    assert rig.rt.summary.ticks == ticks + 5 and rig.rt.summary.tick_errors >= 5
    rig.link.send_error = None
    rig.step()
    assert rig.rt.phase is Phase.MISSION
    assert_agent(rig, rig.link.setpoints[-1], est)


def test_perception_thread_survives_a_scan_that_fails_to_integrate() -> None:
    """The real worker thread: an unexpected error in one scan is counted; the next scan still gives a latent."""

    class FlakyCore:
        calls = 0

        def integrate_scan(self, *args: Any) -> ScanUpdate:
            self.calls += 1
            if self.calls == 1:
                raise RuntimeError("kernel failed")
            return ScanUpdate(np.zeros(50, dtype=np.float32), 1, 0.001, 0.001)

    def job(t: float) -> ScanJob:
        return ScanJob(
            make_scan(t),
            np.zeros(3),
            np.array([1.0, 0.0, 0.0, 0.0]),
            np.zeros((512, 3)),
            np.tile([1.0, 0.0, 0.0, 0.0], (512, 1)),
            t,
        )

    def wait_for(predicate: Callable[[], bool]) -> None:
        end = time.monotonic() + 5.0
        while not predicate() and time.monotonic() < end:
            time.sleep(0.001)

    worker = PerceptionWorker(cast(Any, FlakyCore()))
    worker.start()
    try:
        worker.submit(job(T0))
        wait_for(lambda: worker.errors == 1)
        worker.submit(job(T0 + 0.1))
        wait_for(lambda: worker.integrated == 1)
    finally:
        worker.stop()
    assert worker.errors == 1 and "kernel failed" in worker.last_error
    assert worker.integrated == 1 and worker.latent_time_s == T0 + 0.1


# --- handing over: the operator, the end of the mission -----------------------------------------------------


def test_operator_takeover_stops_the_runtime_commanding(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.link.set_status(mode="POSCTL")
    rig.step()
    assert rig.rt.phase is Phase.OPERATOR
    assert rig.link.text_matching("autopilot left Offboard for POSCTL")
    commands = rig.link.names()
    # Whatever happens now (even a LiDAR failure), no mode change is requested: the operator flies.
    rig.lidar_on = False
    rig.step_for(10.0)
    assert rig.link.names() == commands
    # Back to Offboard by the operator: the mission resumes (braking here, the LiDAR is still out).
    rig.lidar_on = True
    rig.next_scan_s = rig.now
    rig.step_for(0.5)
    rig.link.set_status(mode="OFFBOARD")
    rig.step(2)
    assert rig.rt.phase is Phase.MISSION
    assert_agent(rig, rig.link.setpoints[-1], rig.est.state)


def test_takeover_that_disarms_ends_the_run_not_ok(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.link.set_status(armed=False, mode="MANUAL", landed=ON_GROUND)
    rig.step()
    assert rig.rt.phase is Phase.DONE and rig.rt.summary.ok is False
    assert rig.rt.summary.reason == "autopilot left Offboard for MANUAL"


def test_operator_takeover_during_the_failsafe_hold_is_not_overridden_by_land(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.lidar_on = False
    rig.step_until(lambda: rig.rt.phase is Phase.FAILSAFE_HOLD, 3.0, "Hold")
    rig.step_for(1.0)
    rig.link.set_status(mode="POSCTL")  # the operator takes the vehicle home by hand
    rig.step_for(rig.config.hold_before_land_s + 2.0)
    assert "land" not in rig.link.names()


def test_operator_takeover_while_hovering_at_the_end_is_not_overridden_by_land(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.est.state = state(position=GOAL)
    rig.step()
    assert rig.rt.phase is Phase.HOVER_END
    rig.link.set_status(mode="POSCTL")
    rig.step_for(rig.config.hover_at_end_s + 1.0)
    assert "land" not in rig.link.names()


def test_a_near_field_agent_flies_on_the_cells_of_the_newest_scan(
    models: tuple[Path, Path], geometry: LidarGeometry, tmp_path: Path
) -> None:
    # The fake scans put a surface 5 m away all round: inside a 6 m near field. The agent's east command
    # leans on the cells, so a runtime that fed it anything else would send another setpoint.
    agent = tmp_path / "near_field_agent.onnx"
    build_go_to_goal_agent(agent, near_field=NearFieldSpec(range_m=6.0), near_field_gain_m_s2=-2.0)
    core = PilotCore(load_models(models[0], agent), geometry, NO_RECOVERY)
    rig = Rig(core)
    rig.fly_to_mission()
    rig.step_for(0.5)
    assert rig.rt.phase is Phase.MISSION and core.scans_integrated >= 5
    est = rig.est.state
    cells = core.near_field(est.position_enu_m)
    assert cells is not None and cells.max() > 0.1
    assert_agent(rig, rig.link.setpoints[-1], est)
    blind = core.policy.act(
        core.latents, rig.goals.goal_enu_m, est.position_enu_m, est.velocity_enu_m_s, 0 * cells
    )
    seen = core.policy.act(
        core.latents, rig.goals.goal_enu_m, est.position_enu_m, est.velocity_enu_m_s, cells
    )
    assert seen[0] < blind[0] - 0.1


def test_the_agents_memory_is_reset_at_mission_start_and_when_a_brake_begins(
    models: tuple[Path, Path], geometry: LidarGeometry, tmp_path: Path
) -> None:
    agent = tmp_path / "memory_agent.onnx"
    build_go_to_goal_agent(agent, latent_history=2)
    core = PilotCore(load_models(models[0], agent), geometry, NO_RECOVERY)
    rig = Rig(core)

    def scramble() -> None:
        # Rows unlike each other and unlike the newest latent: what a reset must clear.
        core.latents = core.latent[None, :] + np.arange(3, dtype=np.float32)[:, None] + 1.0

    def reset() -> bool:
        return bool(np.all(core.latents == core.latent[None, :]))

    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_until(lambda: rig.rt.phase is Phase.ENTER_OFFBOARD, 10.0, "Offboard request")
    # Scrambled before every tick, so the tick that starts the mission finds it scrambled. The fake scans are
    # all the same from the same pose: a scan pushed after a reset keeps the rows equal, one without does not.
    for _ in range(round(5.0 / DT)):
        scramble()
        rig.step()
        if rig.rt.phase is Phase.MISSION:
            break
    assert rig.rt.phase is Phase.MISSION
    assert reset() and core.latents.shape == (3, 50)
    rig.step()
    scramble()
    rig.step()  # a tick with good inputs leaves the memory alone
    assert not reset()
    rig.est.state = state(valid=False)
    rig.step()
    assert rig.link.text_matching("brake-and-hover: STATE_STALE") and reset()
    scramble()
    rig.step()  # the same brake goes on: no second reset
    assert not reset()


def test_goals_reached_hover_then_land_then_done_ok(core: PilotCore) -> None:
    goals = ((6.0, 0.0, 1.5), (6.0, 5.0, 2.0))
    rig = Rig(core, goals=goals)
    rig.fly_to_mission()
    rig.est.state = state(position=(5.5, 0.3, 1.4), velocity=(1.0, 0.0, 0.0))  # within 1 m of goal 1
    rig.step()
    assert rig.link.text_matching("goal 1 of 2 reached")
    assert rig.goals.index == 1 and rig.rt.phase is Phase.MISSION
    # Now flying to goal 2: the agent's setpoint for the second goal.
    np.testing.assert_allclose(rig.goals.goal_enu_m, goals[1])
    assert_agent(rig, rig.link.setpoints[-1], rig.est.state)

    rig.est.state = state(position=(6.0, 4.6, 2.0), velocity=(0.0, 0.5, 0.0))
    rig.step()
    assert rig.rt.phase is Phase.HOVER_END
    t_end = rig.now
    assert rig.rt.summary.goals_reached == 2
    assert_brake(rig.link.setpoints[-1], (0.0, 0.5, 0.0))
    t_land = rig.step_until(lambda: "land" in rig.link.names(), 5.0, "Land request")
    assert rig.config.hover_at_end_s <= t_land - t_end <= rig.config.hover_at_end_s + 2 * DT
    assert all(sp.time_s < t_end or sp.tilt_rad <= BRAKE_TILT_MAX + 1e-9 for sp in rig.link.setpoints)
    rig.step_until(lambda: rig.rt.phase is Phase.DONE, 2.0, "landed")
    assert rig.rt.summary.ok is True and rig.rt.summary.reason == "mission complete, landed"
    assert rig.link.names() == ["arm", "takeoff", "mode:OFFBOARD", "land"]


def test_land_at_end_false_holds_and_is_done_ok(core: PilotCore) -> None:
    rig = Rig(core, RuntimeConfig(land_at_end=False, hover_at_end_s=0.5))
    rig.fly_to_mission()
    rig.est.state = state(position=GOAL)
    rig.step_until(lambda: rig.rt.phase is Phase.DONE, 2.0, "done")
    assert rig.rt.summary.ok is True and rig.rt.summary.reason == "mission complete, holding"
    assert rig.link.names() == ["arm", "takeoff", "mode:OFFBOARD", "hold"]


def test_operator_startup_never_commands_the_autopilot(core: PilotCore) -> None:
    rig = Rig(core, RuntimeConfig(startup="operator"), autopilot=False)
    link = rig.link
    link.set_status(armed=False, mode="POSCTL", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_for(1.0)
    assert rig.rt.phase is Phase.OPERATOR
    assert link.setpoints == []  # on the ground: nothing to stream
    link.set_status(armed=True)
    rig.step_for(1.0)
    assert link.setpoints == []  # armed but still on the ground
    link.set_status(landed=IN_AIR)
    rig.step_for(1.0)
    # Airborne: stream the agent's setpoints so that the operator's Offboard switch is accepted.
    assert len(link.setpoints) == round(1.0 / DT)
    assert_agent(rig, link.setpoints[-1], rig.est.state)
    assert rig.rt.phase is Phase.OPERATOR
    link.set_status(mode="OFFBOARD")
    rig.step()
    assert rig.rt.phase is Phase.MISSION
    rig.est.state = state(position=GOAL)
    rig.step_until(lambda: "land" in link.names(), 5.0, "Land at the end")
    assert link.names() == ["land"]


# --- timing ---------------------------------------------------------------------------------------------


def test_run_counts_missed_deadlines_with_a_jumping_clock(core: PilotCore) -> None:
    """``run()`` against a fake clock: the fake sleep advances it; two ticks take 2.55 and 4.55 periods."""
    rig = Rig(core)
    clock = rig.clock
    slept: list[float] = []

    def fake_sleep(seconds: float) -> None:
        assert seconds > 0
        slept.append(seconds)
        clock.t += seconds

    rt = OnboardRuntime(
        rig.link,
        rig.lidar,
        core,
        rig.est,
        rig.goals,
        RuntimeConfig(),
        clock=clock,
        sleep=fake_sleep,
        threaded_perception=False,
    )
    period = 1.0 / 50.0
    polls = [0]
    poll = rig.link.poll

    def slow_poll() -> PollResult:
        polls[0] += 1
        clock.t += 0.001  # every tick costs 1 ms
        if polls[0] == 20:
            clock.t += 2.5 * period
        if polls[0] == 60:
            clock.t += 4.5 * period
        return poll()

    rig.link.poll = slow_poll  # type: ignore[method-assign]
    t_start = clock.t
    summary = rt.run(duration_s=2.0)
    # The tick after each overrun starts 1.55 and 3.55 periods late: 1 and 3 whole ticks were skipped.
    assert summary.deadline_misses == 1 + 3
    # Every period of the run either had its tick or is counted as missed: nothing silently absorbed.
    elapsed = clock.t - t_start
    assert summary.ticks + summary.deadline_misses == pytest.approx(elapsed / period, abs=2)
    assert summary.ok is False and "duration" in summary.reason
    assert slept and max(slept) <= period + 1e-9
    assert summary.timings_ms["tick_start_jitter"]["n"] == summary.ticks


def test_run_without_missed_deadlines_counts_none(core: PilotCore) -> None:
    rig = Rig(core)
    clock = rig.clock

    def fake_sleep(seconds: float) -> None:
        clock.t += seconds

    rt = OnboardRuntime(
        rig.link,
        rig.lidar,
        core,
        rig.est,
        rig.goals,
        RuntimeConfig(rate_hz=100.0),
        clock=clock,
        sleep=fake_sleep,
        threaded_perception=False,
    )
    summary = rt.run(duration_s=1.0)
    assert summary.deadline_misses == 0
    assert summary.ticks == pytest.approx(100, abs=2)


def test_run_warms_the_core_up_once_before_its_first_tick(core: PilotCore) -> None:
    """``run()`` warms up a core nobody warmed up, before the first tick and outside every deadline."""
    rig = Rig(core)
    clock = rig.clock
    warm_ups: list[tuple[float, int]] = []
    real_warm_up = core.warm_up

    def counting_warm_up() -> float:
        warm_ups.append((clock.t, rig.rt.summary.ticks))
        clock.t += 5.0  # a slow warm-up (a fresh clone compiling): no tick may be counted late for it
        return real_warm_up()

    core.warm_up = counting_warm_up  # type: ignore[method-assign]

    def fake_sleep(seconds: float) -> None:
        clock.t += seconds

    def runtime() -> OnboardRuntime:
        return OnboardRuntime(
            rig.link,
            rig.lidar,
            core,
            rig.est,
            rig.goals,
            RuntimeConfig(ready_timeout_s=3.0),
            clock=clock,
            sleep=fake_sleep,
            threaded_perception=False,
        )

    rig.rt = runtime()
    summary = rig.rt.run(duration_s=1.0)
    assert warm_ups == [(T0, 0)]
    assert summary.warm_up_s == core.warm_up_s and summary.warm_up_s > 0.0
    assert summary.deadline_misses == 0 and summary.ticks == pytest.approx(50, abs=2)
    assert "duration" in summary.reason  # the 5 s warm-up did not count towards the 3 s ready timeout
    # A core that is warm already (the CLI warms up before it opens its sockets) is not warmed up again.
    rig.rt = runtime()
    assert rig.rt.run(duration_s=0.5).warm_up_s == core.warm_up_s
    assert len(warm_ups) == 1


# --- property: nothing non-finite ever reaches the autopilot -------------------------------------------------

_specials = st.sampled_from([math.nan, math.inf, -math.inf])
_number = st.one_of(st.floats(-50.0, 50.0), _specials)
_vec3 = st.tuples(_number, _number, _number)
_tick_input = st.fixed_dictionaries(
    {
        "position": st.one_of(st.just(START), _vec3),
        "velocity": st.one_of(st.just((0.5, 0.0, 0.0)), _vec3),
        "quat": st.one_of(st.just(None), st.tuples(_number, _number, _number, _number)),
        "age_s": st.one_of(st.just(0.01), _number),
        "valid": st.booleans(),
        "latent_nan": st.booleans(),
    }
)


@pytest.fixture(scope="module")
def mission_rig(models: tuple[Path, Path], geometry: LidarGeometry) -> Rig:
    # A goal out of reach and no escalation: every tick stays in the mission, and flies or brakes.
    rig = Rig(
        PilotCore(load_models(*models), geometry, NO_RECOVERY),
        RuntimeConfig(brake_before_hold_s=1e3),
        goals=((500.0, 0.0, 1.5),),
    )
    rig.fly_to_mission()
    return rig


@settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(st.lists(_tick_input, min_size=1, max_size=25))
def test_no_non_finite_number_ever_reaches_send_attitude_target(
    mission_rig: Rig, ticks: list[dict[str, Any]]
) -> None:
    rig = mission_rig
    good_latent = rig.core.latent
    for inp in ticks:
        rig.est.state = state(
            position=inp["position"],
            velocity=inp["velocity"],
            quat=inp["quat"],
            age_s=inp["age_s"],
            valid=inp["valid"],
        )
        scan_due = rig.now + DT >= rig.next_scan_s  # a scan in this tick replaces the latent
        latent_nan = inp["latent_nan"] and not scan_due
        if latent_nan:
            rig.core.latent = np.full(50, np.nan, dtype=np.float32)
        n = len(rig.link.setpoints)
        rig.step()
        sent = rig.link.setpoints[n:]
        assert len(sent) == 1, "exactly one setpoint per tick"
        sp = sent[0]
        assert sp.finite(), sp
        assert abs(np.linalg.norm(sp.q_ned_frd) - 1.0) < 1e-6 and 0.0 <= sp.thrust <= 1.0
        bad = (
            not inp["valid"]
            or not (inp["age_s"] <= 0.2)
            or latent_nan
            or not np.all(np.isfinite(inp["position"]))
            or not np.all(np.isfinite(inp["velocity"]))
        )
        if bad:  # a brake: level-ish, at (about) hover thrust, at the held heading
            assert sp.tilt_rad <= BRAKE_TILT_MAX + 1e-9
            assert frames.wrap_pi(sp.yaw_enu - YAW0) == pytest.approx(0.0, abs=1e-6)
        rig.core.latent = good_latent
        assert rig.rt.phase is Phase.MISSION
    # Good inputs again: the agent flies as soon as a scan is integrated (scans at absurd poses are not).
    rig.est.state = state()
    rig.step_for(SCAN_PERIOD_S + DT)
    assert_agent(rig, rig.link.setpoints[-1], rig.est.state)
    assert not rig.link.text_matching("error"), "bad numbers are faults, not crashes"


def test_operator_who_took_over_and_landed_ends_the_run(core: PilotCore) -> None:
    rig = Rig(core)
    rig.fly_to_mission()
    rig.link.set_status(mode="POSCTL")
    rig.step()
    assert rig.rt.phase is Phase.OPERATOR
    rig.link.set_status(armed=False, landed=ON_GROUND)
    rig.step()
    assert rig.rt.phase is Phase.DONE and not rig.rt.summary.ok
    assert rig.rt.summary.reason == "operator took over and landed"


def test_offboard_is_not_requested_while_the_inputs_are_bad(core: PilotCore) -> None:
    rig = Rig(core, config=RuntimeConfig(ready_timeout_s=5.0))
    rig.link.set_status(armed=False, mode="AUTO.LOITER", landed=ON_GROUND)
    rig.est.state = state()
    rig.step_until(lambda: rig.rt.phase is Phase.ENTER_OFFBOARD, 10.0, "enter_offboard")
    rig.lidar_on = False  # the LiDAR dies during the climb
    rig.step_for(4.0)
    assert "mode:OFFBOARD" not in rig.link.names()
    rig.step_for(2.0)
    assert rig.rt.phase is Phase.DONE and not rig.rt.summary.ok
    assert "not entering Offboard" in rig.rt.summary.reason
