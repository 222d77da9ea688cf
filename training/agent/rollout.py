"""Closed-loop episodes in the in-process simulator, flown by the onboard perception and policy code.

One engine serves DAgger (labelled rollouts of the mixture policy, thesis eq. 4.27), the evaluation harness
(outcomes, timings and the collision neighbourhoods of thesis 4.5.4) and, through its per-tick API
(:class:`Flight`: perceive and test the episode's ends, then apply one setpoint), the PPO environment. Nothing
here re-implements the flying code (DESIGN.md, dependency rules):

* every completed LiDAR frame goes through ``onboard.core.PilotCore.integrate_scan`` (the onboard TSDF,
  binarisation and encoder), with the true vehicle pose at the middle of the revolution (privileged pose);
* the agent's observation is read from the core's own ``ObservationBuilder`` (the agent contract's layout);
* the student acts through ``PilotCore.act`` (ONNX Runtime on the exported ``agent.onnx``, then
  ``onboard.control.accel_to_attitude``); an expert action is converted by the same
  ``accel_to_attitude`` with the core's attitude parameters;
* the setpoint goes to the simulator as an ``AttitudeSetpoint`` at the control rate (50 Hz).

The agent sees the simulator's *estimated* state by default (noise and latency, as on the vehicle); the expert
labels the *true* state (it is privileged). At each tick the expert's command is recorded as the label of the
observation (invalid commands, where the expert has no route, are dropped, thesis 4.6.1), and the executed
action is the expert's with probability beta and the student's otherwise.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, TypeVar

import numpy as np
import numpy.typing as npt

from configflags import flag
from onboard import deployed, frames
from onboard.control.accel_to_attitude import AttitudeCommand, AttitudeParams, accel_to_attitude
from onboard.control.collision_guard import CollisionGuardConfig
from onboard.control.progress_recovery import ProgressRecoveryConfig
from onboard.core import Action, CoreConfig, PilotCore, ScanUpdate
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import InferenceError, Policy
from sim_bridge.lidar import LidarConfig, SimLidarFrame
from sim_bridge.randomization import DomainRandomization, randomized_sim_config
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.state import AttitudeSetpoint
from sim_bridge.worlds import World
from training.expert import Expert, ExpertConfig
from training.rates import CONTROL_RATE_HZ

FloatArray = npt.NDArray[np.float64]
_Scalar = TypeVar("_Scalar", bound=np.generic)

NEIGHBOURHOOD_XYZ: tuple[int, int, int] = (10, 10, 3)
"""Thesis 4.5.4: the 10 x 10 x 3 voxel neighbourhood around the vehicle (2 m square, +-0.3 m)."""
WINDOW_STEPS = 5
"""Thesis 4.5.4: the last 5 time steps before a collision."""


@dataclass(frozen=True)
class RolloutConfig:
    """Episode rules and what to record.

    Attributes:
        control_rate_hz: control tick rate (DESIGN.md: 50 Hz).
        goal_radius_m: goal reached within this distance (thesis 4.5.4: 1 m).
        timeout_s_per_m: time limit per metre of spawn-goal distance (thesis 4.5.4: 3 s).
        max_time_s: optional cap on the episode length (short training or test flights); an episode that
            reaches it ends as a timeout.
        agent_state: which state the agent sees: "estimated" (as on the vehicle) or "true".
        expert: expert parameters (committed expert by default, the fix for thesis 4.6.1).
        mix_hold_s: how long one beta coin flip holds (0: a new flip every tick). Per-tick mixing at 50 Hz
            lets the expert correct the student every 20 ms, so the mixture rarely visits the states the
            student drifts into; holding the choice for a while lets the student's errors develop, which is
            what DAgger labels.
        window_steps: how many scans of collision neighbourhood to keep.
        neighbourhood_xyz: neighbourhood size in voxels (x, y, z).
        collision_guard: the core's collision guard on the agent (the onboard runtime's default settings);
            False flies the agent's raw output, as the thesis did.
        progress_recovery: the core's stuck recovery (``onboard.control.progress_recovery``, the onboard
            runtime's default settings) flies towards the goal where the student stops making progress.
        domain_randomization: each episode flies a vehicle drawn from these ranges
            (``sim_bridge.randomization``) with the episode's ``sim_seed``, unless its spec asks for the
            nominal vehicle; None (default) flies the engine's configuration as it is. Only the simulated
            vehicle changes: the onboard core keeps the PX4 hover thrust parameter as its assumption.
    """

    control_rate_hz: float = CONTROL_RATE_HZ
    goal_radius_m: float = 1.0
    timeout_s_per_m: float = 3.0
    max_time_s: float | None = field(default=None, metadata=flag(aliases=("--max-time-s",)))
    agent_state: Literal["estimated", "true"] = "estimated"
    expert: ExpertConfig = field(default_factory=lambda: ExpertConfig(commit=True))
    mix_hold_s: float = 0.0
    window_steps: int = WINDOW_STEPS
    neighbourhood_xyz: tuple[int, int, int] = NEIGHBOURHOOD_XYZ
    collision_guard: bool = field(
        default=deployed.COLLISION_GUARD, metadata=flag(aliases=("--collision-guard",))
    )
    progress_recovery: bool = field(
        default=deployed.PROGRESS_RECOVERY, metadata=flag(aliases=("--progress-recovery",))
    )
    domain_randomization: DomainRandomization | None = None

    def __post_init__(self) -> None:
        """Validates the rates and limits."""
        if not self.control_rate_hz > 0.0 or not self.goal_radius_m > 0.0 or not self.timeout_s_per_m > 0.0:
            raise ValueError("control_rate_hz, goal_radius_m and timeout_s_per_m must be positive")
        if self.max_time_s is not None and not self.max_time_s > 0.0:
            raise ValueError(f"max_time_s must be positive, got {self.max_time_s}")
        if not self.mix_hold_s >= 0.0:
            raise ValueError(f"mix_hold_s must be >= 0, got {self.mix_hold_s}")
        if self.agent_state not in ("estimated", "true"):
            raise ValueError(f"agent_state must be 'estimated' or 'true', got {self.agent_state!r}")


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode: layout, spawn, goal and seeds (everything random about it).

    Attributes:
        world: the layout.
        spawn_enu_m: (3,) spawn, hovering.
        goal_enu_m: (3,) goal.
        sim_seed: seeds the simulator's noise (LiDAR, estimator).
        policy_seed: seeds the expert's planner and the beta coin flips.
        nominal_vehicle: fly the engine's own vehicle even where the rollout configuration randomises it
            (DAgger's validation episodes: scores comparable across runs).
    """

    world: World
    spawn_enu_m: FloatArray
    goal_enu_m: FloatArray
    sim_seed: int
    policy_seed: int
    nominal_vehicle: bool = False


@dataclass
class ScanWindow:
    """What the encoder saw around the vehicle at one scan (for the thesis 4.5.4 collision rule).

    Attributes:
        occupancy: (z, y, x) = (3, 10, 10) binarised input neighbourhood (unknown = occupied).
        latent: the encoder's z for the whole grid.
        index_zyx: the grid index of the neighbourhood's lower corner (to cut the decoded grid the same way).
    """

    occupancy: npt.NDArray[np.uint8]
    latent: npt.NDArray[np.float32]
    index_zyx: tuple[int, int, int]


@dataclass
class EpisodeRecord:
    """Everything one episode produced.

    Attributes:
        outcome: "goal", "collision" or "timeout".
        time_s: sim time flown.
        timeout_s: the episode's limit (min of the 3 s/m rule and ``max_time_s``).
        distance_m: spawn-goal distance.
        final_goal_distance_m: distance to the goal at the end.
        positions_enu_m: (T, 3) true positions at each tick.
        observations: (N, obs) float32 observations at the ticks with a valid expert label.
        labels_accel_enu_m_s2: (N, 3) the expert's accelerations at those ticks.
        student_accel_enu_m_s2: (N, 3) the student's accelerations at those ticks.
        expert_executed: (N,) whether the executed action was the expert's.
        ticks: control ticks flown.
        invalid_labels: ticks where the expert had no route (labels dropped).
        inference_errors: ticks where the onboard core refused an inference (braked).
        recovery_ticks: ticks the core's stuck recovery, not the student, decided the acceleration.
        collision_geoms: names of the geoms hit.
        tsdf_s: per-scan TSDF update times (recentre + integrate + binarise).
        encode_s: per-scan encoder times.
        agent_s: per-tick agent times (observation + ONNX + accel -> attitude).
        expert_tick_s: per-tick expert times (route tracking, replanning when due).
        planning_s: times of the expert's fresh RRG plans.
        windows: the last ``window_steps`` scans' neighbourhoods.
        wall_s: wall-clock time of the episode.
        vehicle: the randomised vehicle's drawn values (``randomized_sim_config``'s record; empty when the
            episode flew the engine's own configuration).
    """

    outcome: str
    time_s: float
    timeout_s: float
    distance_m: float
    final_goal_distance_m: float
    positions_enu_m: FloatArray
    observations: npt.NDArray[np.float32]
    labels_accel_enu_m_s2: FloatArray
    student_accel_enu_m_s2: FloatArray
    expert_executed: npt.NDArray[np.bool_]
    ticks: int
    invalid_labels: int
    inference_errors: int
    collision_geoms: list[str]
    tsdf_s: list[float]
    encode_s: list[float]
    agent_s: list[float]
    expert_tick_s: list[float]
    planning_s: list[float]
    windows: list[ScanWindow]
    wall_s: float
    recovery_ticks: int = 0
    vehicle: dict[str, float] = field(default_factory=dict)


def vehicle_voxel_zyx(core: PilotCore, position_enu_m: npt.ArrayLike) -> tuple[int, int, int]:
    """The (z, y, x) index of the voxel of the core's grid that holds a position."""
    origin = core.tsdf.origin_enu_m
    voxel = core.tsdf.config.voxel_size_m
    p = np.asarray(position_enu_m, dtype=np.float64)
    i, j, k = (math.floor((float(c) - float(o)) / voxel) for c, o in zip(p, origin, strict=True))
    return k, j, i


def neighbourhood_corner(
    center_zyx: tuple[int, int, int], size_xyz: tuple[int, int, int] = NEIGHBOURHOOD_XYZ
) -> tuple[int, int, int]:
    """Lower corner (z, y, x) of a neighbourhood of ``size_xyz`` voxels around a centre voxel.

    Even sizes put the centre voxel just above the middle (10 voxels: centre - 5 ... centre + 4).
    """
    nx, ny, nz = size_xyz
    k, j, i = center_zyx
    return k - nz // 2, j - ny // 2, i - nx // 2


def cut_window(
    grid_zyx: npt.NDArray[_Scalar],
    corner_zyx: tuple[int, int, int],
    size_xyz: tuple[int, int, int] = NEIGHBOURHOOD_XYZ,
    fill: float = 1,
) -> npt.NDArray[_Scalar]:
    """Cuts a (z, y, x) = (nz, ny, nx) window out of a grid; cells outside the grid get ``fill``.

    Outside the grid is unknown, and unknown counts as occupied (thesis 3.5.1), hence ``fill = 1``.
    """
    nx, ny, nz = size_xyz
    out = np.full((nz, ny, nx), fill, dtype=grid_zyx.dtype)
    src = []
    dst = []
    for lo, n, dim in zip(corner_zyx, (nz, ny, nx), grid_zyx.shape, strict=True):
        a, b = max(lo, 0), min(lo + n, dim)
        if a >= b:
            return out
        src.append(slice(a, b))
        dst.append(slice(a - lo, b - lo))
    out[tuple(dst)] = grid_zyx[tuple(src)]
    return out


class RolloutEngine:
    """A simulator with the OS1-64 and the onboard core, flying episodes for one policy at a time.

    Args:
        config: episode rules.
        lidar: sensor configuration (default: the thesis OS1-64).
        sim_config: full simulator configuration (overrides ``lidar``; packets are never emitted here).
    """

    def __init__(
        self,
        config: RolloutConfig | None = None,
        lidar: LidarConfig | None = None,
        sim_config: SimConfig | None = None,
    ) -> None:
        self.config = config or RolloutConfig()
        self.sim_config = sim_config or SimConfig(lidar=lidar or LidarConfig(), emit_lidar_packets=False)
        if self.sim_config.lidar is None:
            raise ValueError("the rollout engine needs a LiDAR: the agent flies on what it sees")
        self.sim = Simulator(self.sim_config)
        self._geometry: LidarGeometry | None = None
        self._sensor_offset_flu_m = np.asarray(self.sim_config.airframe.lidar_offset_flu_m, dtype=np.float64)

    def vehicle_config(self, spec: EpisodeSpec) -> tuple[SimConfig, dict[str, float]]:
        """The simulator configuration an episode flies, and its drawn values (empty: the engine's own).

        With ``domain_randomization`` set, a vehicle drawn with the spec's ``sim_seed``: the same spec always
        flies the same vehicle, and episodes with other seeds fly other ones.
        """
        randomization = self.config.domain_randomization
        if randomization is None or spec.nominal_vehicle:
            return self.sim_config, {}
        return randomized_sim_config(self.sim_config, randomization, spec.sim_seed)

    def make_core(self, policy: Policy) -> PilotCore:
        """A fresh core (empty TSDF) for this vehicle: sensor mount and hover thrust from the simulator."""
        assert self._geometry is not None
        cfg = CoreConfig(
            attitude=AttitudeParams(hover_thrust_norm=float(self.sim.params["MPC_THR_HOVER"])),
            sensor_offset_flu_m=tuple(float(v) for v in self._sensor_offset_flu_m),  # type: ignore[arg-type]
            control_dt_s=1.0 / self.config.control_rate_hz,
            collision_guard=CollisionGuardConfig() if self.config.collision_guard else None,
            progress_recovery=ProgressRecoveryConfig() if self.config.progress_recovery else None,
        )
        return PilotCore(policy, self._geometry, cfg)

    def _integrate(
        self, core: PilotCore, frame: SimLidarFrame, rec: _Recorder
    ) -> tuple[FloatArray, FloatArray, ScanUpdate]:
        # The pose at the middle of the revolution (as the runtime does); the sensor is mounted level, so the
        # vehicle's attitude is the sensor's and its position is the sensor's minus the rotated mount offset.
        mid = frame.packet_position_enu_m.shape[0] // 2
        sensor_pos = frame.packet_position_enu_m[mid]
        quat = frame.packet_quat_enu_sensor[mid]
        vehicle_pos = sensor_pos - frames.quat_rotate(quat, self._sensor_offset_flu_m)
        update = core.integrate_scan(frame.range_m_destaggered, vehicle_pos, quat)
        rec.tsdf_s.append(update.tsdf_s)
        rec.encode_s.append(update.encode_s)
        size = self.config.neighbourhood_xyz
        corner = neighbourhood_corner(vehicle_voxel_zyx(core, vehicle_pos), size)
        rec.windows.append(ScanWindow(cut_window(core.occupancy, corner, size), update.latent, corner))
        return vehicle_pos, quat, update

    def start(self, policy: Policy, spec: EpisodeSpec) -> Flight:
        """Resets the simulator for an episode and returns it, ready to be stepped tick by tick.

        Args:
            policy: the loaded models (encoder + agent); the core perceives with them.
            spec: layout, spawn, goal and seeds.
        """
        return Flight(self, policy, spec)

    def fly(self, policy: Policy, spec: EpisodeSpec, beta: float) -> EpisodeRecord:
        """Flies one episode of the mixture policy ``beta * expert + (1 - beta) * student``.

        Args:
            policy: the loaded models (encoder + the student agent); the student flies through the core.
            spec: layout, spawn, goal and seeds.
            beta: probability that the executed action is the expert's, drawn every tick or every
                ``mix_hold_s`` (1: the expert flies, 0: the student flies).

        Returns:
            The record.
        """
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {beta}")
        cfg = self.config
        flight = self.start(policy, spec)
        rng = np.random.default_rng(spec.policy_seed)
        expert = Expert(spec.world, flight.goal_enu_m, cfg.expert, np.random.default_rng(rng.integers(2**63)))
        rec = flight.recorder
        use_expert = beta >= 1.0
        next_flip_s = 0.0
        while (outcome := flight.begin_tick()) is None:
            truth, t = flight.truth, flight.elapsed_s
            student_cmd: AttitudeCommand
            try:
                obs = flight.observation()
                action = flight.student_action()
                student_cmd, student_accel = action.command, action.accel_enu_m_s2
                ok = True
            except InferenceError:
                # The flying loop brakes on an untrusted inference; so does the rollout.
                student_cmd = flight.brake()
                student_accel = np.zeros(3)
                ok = False
            e0 = time.perf_counter()
            cmd = expert.act(truth.position_enu_m, truth.velocity_enu_m_s, t)
            rec.expert_tick_s.append(time.perf_counter() - e0)
            if cmd.planned:
                rec.planning_s.append(cmd.planning_time_s)
            if t >= next_flip_s - 1e-9:
                use_expert = bool(rng.random() < beta)
                next_flip_s = t + cfg.mix_hold_s
            if cmd.valid and ok:
                rec.observations.append(obs)
                rec.labels.append(cmd.accel_enu_m_s2.copy())
                rec.student.append(student_accel.copy())
                rec.executed.append(use_expert)
            elif not cmd.valid:
                rec.invalid_labels += 1
            flight.apply(flight.command(cmd.accel_enu_m_s2) if use_expert else student_cmd)
        return flight.record(outcome)

    def fly_student(self, policy: Policy, spec: EpisodeSpec) -> EpisodeRecord:
        """Flies one episode with the student alone and no expert alongside (no labels, no planning cost).

        The same episode as ``fly(policy, spec, 0.0)`` (the expert never acts on the simulator when beta is 0),
        for validation where labels are not needed; ``observations`` and the label arrays are empty.
        """
        flight = self.start(policy, spec)
        while (outcome := flight.begin_tick()) is None:
            try:
                command = flight.student_action().command
            except InferenceError:
                command = flight.brake()
            flight.apply(command)
        return flight.record(outcome)


class Flight:
    """One episode in progress, stepped one control tick at a time (the engine's per-tick API).

    The single home of the episode rules shared by DAgger, the evaluation harness and the PPO environment
    (``training.ppo.env``): the reset at the spawn, every completed LiDAR frame through the onboard core, the
    agent's observation from the core's ``ObservationBuilder``, and the ends (collision, goal radius, the
    3 s/m timeout or its cap). A tick is ``begin_tick`` (perceive, then test the ends); if the episode goes
    on, the caller decides a command (``student_action``, ``command`` of any acceleration, or ``brake``) and
    ``apply``-s it for one control period. ``record`` closes the episode.

    Args:
        engine: the engine whose simulator flies (one flight at a time per engine).
        policy: the loaded models.
        spec: layout, spawn, goal and seeds.
    """

    def __init__(self, engine: RolloutEngine, policy: Policy, spec: EpisodeSpec) -> None:
        self._wall0 = time.perf_counter()
        self.engine = engine
        self.spec = spec
        cfg = engine.config
        sim = engine.sim
        spawn = np.asarray(spec.spawn_enu_m, dtype=np.float64).reshape(3)
        self.goal_enu_m: FloatArray = np.asarray(spec.goal_enu_m, dtype=np.float64).reshape(3)
        # Simulator.reset builds the vehicle, estimator and LiDAR from its config (its PX4 parameters, and with
        # them the hover thrust the core assumes, were set at construction and stay).
        sim.config, self.vehicle = engine.vehicle_config(spec)
        sim.reset(spec.world, seed=spec.sim_seed, spawn_enu_m=tuple(float(v) for v in spawn), airborne=True)  # type: ignore[arg-type]
        if engine._geometry is None:
            assert sim.lidar is not None
            engine._geometry = LidarGeometry.from_metadata_json(sim.lidar.metadata_json())
        sim.take_lidar_frames()  # a fresh episode starts with a fresh frame stream
        self.core: PilotCore = engine.make_core(policy)
        self.distance_m = float(np.linalg.norm(self.goal_enu_m - spawn))
        timeout_s = cfg.timeout_s_per_m * self.distance_m
        if cfg.max_time_s is not None:
            timeout_s = min(timeout_s, cfg.max_time_s)
        self.timeout_s = timeout_s
        self.dt_s = 1.0 / cfg.control_rate_hz
        self.yaw_enu_rad = 0.0  # reset() spawns at yaw 0 and the heading is held, as the onboard runtime does
        self.recorder = _Recorder(deque(maxlen=cfg.window_steps))
        # Called with (frame, vehicle position, vehicle quaternion, the core's update) after each scan is
        # integrated: what a flight recording of the episode taps (training.evaluation.recordings).
        self.scan_listener: Callable[[SimLidarFrame, FloatArray, FloatArray, ScanUpdate], None] | None = None
        self._t0 = sim.time_s
        self.truth = sim.true_state
        self.seen = self.truth

    @property
    def elapsed_s(self) -> float:
        """Sim time since the episode's start."""
        return self.engine.sim.time_s - self._t0

    def begin_tick(self) -> str | None:
        """Perceives the newest LiDAR frames and reads the state; returns the outcome if the episode ended.

        Returns:
            "collision", "goal" or "timeout" when the episode is over (checked in that order), else None.
        """
        sim = self.engine.sim
        rec = self.recorder
        for frame in sim.take_lidar_frames():
            position, quat, update = self.engine._integrate(self.core, frame, rec)
            if self.scan_listener is not None:
                self.scan_listener(frame, position, quat, update)
        truth = sim.true_state
        self.truth = truth
        self.seen = truth if self.engine.config.agent_state == "true" else sim.estimated_state
        rec.positions.append(truth.position_enu_m.copy())
        if sim.collisions:
            return "collision"
        if float(np.linalg.norm(self.goal_enu_m - truth.position_enu_m)) <= self.engine.config.goal_radius_m:
            return "goal"
        if self.elapsed_s >= self.timeout_s - 1e-9:
            return "timeout"
        return None

    def observation(self) -> npt.NDArray[np.float32]:
        """The agent's observation at this tick (a copy), from the core's builder and the state the agent sees.

        Raises:
            onboard.policy.InferenceError: non-finite inputs.
        """
        seen = self.seen
        return self.core.policy.observation.build(
            self.core.latents,
            self.goal_enu_m,
            seen.position_enu_m,
            seen.velocity_enu_m_s,
            self.core.near_field(seen.position_enu_m),
        ).copy()

    def student_action(self) -> Action:
        """The onboard agent's decision at this tick (``PilotCore.act``), timed into the record.

        Raises:
            onboard.policy.InferenceError: the core refused the inference (the caller brakes).
        """
        seen = self.seen
        action = self.core.act(seen.position_enu_m, seen.velocity_enu_m_s, self.yaw_enu_rad, self.goal_enu_m)
        self.recorder.agent_s.append(action.agent_s)
        return action

    def command(self, accel_enu_m_s2: npt.ArrayLike) -> AttitudeCommand:
        """An acceleration (ENU, m/s^2) as the attitude setpoint the core would send (same conversion)."""
        return accel_to_attitude(
            np.asarray(accel_enu_m_s2, dtype=np.float64), self.yaw_enu_rad, self.core.config.attitude
        )

    def brake(self) -> AttitudeCommand:
        """The core's brake-and-hover setpoint, the fallback for an untrusted inference (counted as one)."""
        self.recorder.inference_errors += 1
        return self.core.brake(self.seen.velocity_enu_m_s, self.yaw_enu_rad)

    def apply(self, command: AttitudeCommand) -> None:
        """Sends a setpoint and advances the simulator by one control period."""
        self.recorder.ticks += 1
        self.engine.sim.step(
            AttitudeSetpoint(command.quat_enu_flu, command.thrust_norm), duration_s=self.dt_s
        )

    def record(self, outcome: str) -> EpisodeRecord:
        """Closes the episode into its record.

        Args:
            outcome: what ``begin_tick`` returned ("goal", "collision" or "timeout").
        """
        sim = self.engine.sim
        rec = self.recorder
        obs_size = self.core.policy.observation.size
        return EpisodeRecord(
            outcome=outcome,
            time_s=self.elapsed_s,
            timeout_s=self.timeout_s,
            distance_m=self.distance_m,
            final_goal_distance_m=float(np.linalg.norm(self.goal_enu_m - sim.true_state.position_enu_m)),
            positions_enu_m=np.asarray(rec.positions),
            observations=np.asarray(rec.observations, dtype=np.float32).reshape(-1, obs_size),
            labels_accel_enu_m_s2=np.asarray(rec.labels, dtype=np.float64).reshape(-1, 3),
            student_accel_enu_m_s2=np.asarray(rec.student, dtype=np.float64).reshape(-1, 3),
            expert_executed=np.asarray(rec.executed, dtype=bool),
            ticks=rec.ticks,
            invalid_labels=rec.invalid_labels,
            inference_errors=rec.inference_errors,
            collision_geoms=[c.geom_name for c in sim.collisions],
            tsdf_s=rec.tsdf_s,
            encode_s=rec.encode_s,
            agent_s=rec.agent_s,
            expert_tick_s=rec.expert_tick_s,
            planning_s=rec.planning_s,
            windows=list(rec.windows),
            wall_s=time.perf_counter() - self._wall0,
            recovery_ticks=self.core.recovery.recovery_ticks if self.core.recovery is not None else 0,
            vehicle=dict(self.vehicle),
        )


@dataclass
class _Recorder:
    windows: deque[ScanWindow]
    positions: list[FloatArray] = field(default_factory=list)
    observations: list[npt.NDArray[np.float32]] = field(default_factory=list)
    labels: list[FloatArray] = field(default_factory=list)
    student: list[FloatArray] = field(default_factory=list)
    executed: list[bool] = field(default_factory=list)
    ticks: int = 0
    invalid_labels: int = 0
    inference_errors: int = 0
    tsdf_s: list[float] = field(default_factory=list)
    encode_s: list[float] = field(default_factory=list)
    agent_s: list[float] = field(default_factory=list)
    expert_tick_s: list[float] = field(default_factory=list)
    planning_s: list[float] = field(default_factory=list)


def sample_episode(
    world: World, rng: np.random.Generator, spawn_goal: tuple[FloatArray, FloatArray] | None = None
) -> EpisodeSpec:
    """Draws an episode in a layout: spawn and goal by the thesis 4.5.2 rules, and the seeds.

    Args:
        world: the layout.
        rng: random source (the spec is a pure function of its state).
        spawn_goal: a fixed (spawn, goal) instead of a sampled one.
    """
    spawn, goal = spawn_goal if spawn_goal is not None else world.sample_spawn_goal(rng)
    return EpisodeSpec(
        world,
        np.asarray(spawn, dtype=np.float64),
        np.asarray(goal, dtype=np.float64),
        int(rng.integers(2**31)),
        int(rng.integers(2**31)),
    )
