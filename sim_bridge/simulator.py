"""The in-process simulator: MuJoCo physics, the PX4 mimic, the estimator and the OS1-64, in lockstep.

``Simulator`` runs as fast as the CPU allows and is deterministic: the same world, seed and inputs give
the same trajectory. Training and evaluation drive it directly; ``sim_bridge.server`` paces the very same
object to wall-clock time and puts MAVLink and LiDAR packets on the wire.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_bridge.airframe import (
    GRAVITY_M_S2,
    LIDAR_SITE,
    VEHICLE_BODY,
    AirframeConfig,
    build_mjcf,
)
from sim_bridge.estimator import Estimator, EstimatorConfig
from sim_bridge.lidar import CASTERS, CasterName, LidarConfig, SimLidarFrame, SimulatedOusterLidar
from sim_bridge.px4.battery import Battery
from sim_bridge.px4.commander import Commander
from sim_bridge.px4.control import MulticopterController, apply_drag, warm_up
from sim_bridge.px4.params import Params
from sim_bridge.state import AttitudeSetpoint, Setpoint, VehicleState
from sim_bridge.worlds import World, make_world

# Touching the floor faster than this is a crash, slower is a landing.
_MAX_TOUCHDOWN_SPEED_M_S = 2.0
# Gyro noise is drawn in blocks: one generator call per step would cost more than the rate loop itself.
_NOISE_BLOCK = 1000


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Rates, airframe, sensors and estimator of one simulator instance.

    Attributes:
        physics_dt_s: MuJoCo time step; the PX4 rate loop runs every step.
        outer_loop_divisor: the commander, position and attitude loops run every this many physics steps
            (4 -> 250 Hz, PX4 SITL's IMU rate).
        lidar: sensor configuration, or None to run without the LiDAR.
        emit_lidar_packets: build Ouster UDP payloads (the SITL server needs them; in-process training
            reads the range images directly and can skip this cost).
        lidar_caster: the LiDAR's ray caster (``sim_bridge.lidar.CasterName``): "auto" casts analytically
            when the world is made of primitives (every world kind here is) and with ``mj_multiRay``
            otherwise; "mujoco" forces the reference.
        param_overrides: PX4 parameter values applied at boot.
    """

    physics_dt_s: float = 0.001
    outer_loop_divisor: int = 4
    airframe: AirframeConfig = field(default_factory=AirframeConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    lidar: LidarConfig | None = None
    emit_lidar_packets: bool = False
    lidar_caster: CasterName = "auto"
    param_overrides: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0.0 < self.physics_dt_s <= 0.005:
            raise ValueError(f"physics_dt_s must be in (0, 0.005] s, got {self.physics_dt_s}")
        if self.outer_loop_divisor < 1:
            raise ValueError("outer_loop_divisor must be >= 1")
        if self.lidar_caster not in CASTERS:
            raise ValueError(f"lidar_caster must be one of {CASTERS}, got {self.lidar_caster!r}")


@dataclass(frozen=True, slots=True)
class CollisionEvent:
    """The vehicle touched something it should not have."""

    time_s: float
    position_enu_m: tuple[float, float, float]
    geom_name: str
    speed_m_s: float


class Simulator:
    """MuJoCo quadrotor + PX4 mimic + estimator + simulated OS1-64, stepped in lockstep."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        warm_up()
        self.params = Params(self.config.param_overrides)
        self.world: World | None = None
        self.collisions: list[CollisionEvent] = []
        self.on_lidar_packets: Callable[[list[bytes]], None] | None = None
        self.lidar: SimulatedOusterLidar | None = None

    # --- episode control ---------------------------------------------------------------------------------

    def reset(
        self,
        world: World | str = "empty",
        seed: int = 0,
        spawn_enu_m: tuple[float, float, float] | None = None,
        yaw_enu_rad: float = 0.0,
        airborne: bool = False,
    ) -> VehicleState:
        """Builds the world and boots the autopilot.

        Args:
            world: a World or the name of a registered world kind (built with ``seed``).
            seed: seeds the world (when given by name), the sensor noise and the estimator.
            spawn_enu_m: where the vehicle starts; defaults to the world's spawn. On the ground the body
                rests on the floor below this point.
            yaw_enu_rad: initial heading (from east, counter-clockwise).
            airborne: start hovering, armed and in Offboard (in-process training episodes); otherwise the
                vehicle boots disarmed on the floor in Hold, as PX4 does.

        Returns:
            The true initial state.
        """
        self.world = make_world(world, seed) if isinstance(world, str) else world
        cfg = self.config
        rng = np.random.default_rng(seed)
        spawn = np.asarray(
            spawn_enu_m if spawn_enu_m is not None else self.world.default_spawn_enu_m, dtype=float
        )
        if not airborne:
            spawn[2] = cfg.airframe.body_size_m[2] / 2.0
        xml = build_mjcf(cfg.airframe, self.world.mjcf_worldbody(), tuple(spawn), cfg.physics_dt_s)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m, d = self.model, self.data
        self._body_id = m.body(VEHICLE_BODY).id
        self._hull_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == self._body_id}
        self._floor_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        half = 0.5 * yaw_enu_rad
        d.qpos[3:7] = (math.cos(half), 0.0, 0.0, math.sin(half))
        if airborne:
            hover = cfg.airframe.hover_thrust_norm
            d.ctrl[:] = hover
            d.act[:] = hover
        mujoco.mj_forward(m, d)
        self._contacts_active: set[int] = set()
        self._xfrc_body = d.xfrc_applied[self._body_id]
        self._outer_dt_s = cfg.physics_dt_s * cfg.outer_loop_divisor
        self._specific_world = np.zeros(3)
        self._q_conj = np.zeros(4)
        self._gyro_buf = np.zeros(3)
        self._gyro_noise = np.zeros((_NOISE_BLOCK, 3))
        self.collisions = []
        self._step_count = 0
        self._prev_velocity = np.zeros(3)
        self._spawn_home_enu_m = spawn.copy()
        self._spawn_home_enu_m[2] = 0.0
        self.controller = MulticopterController(cfg.airframe, self.params)
        self.battery = Battery()
        self.commander = Commander(self.params, battery=self.battery)
        self.estimator = Estimator(
            cfg.estimator,
            cfg.physics_dt_s * cfg.outer_loop_divisor,
            np.random.default_rng(rng.integers(2**63)),
        )
        self.true_state = self._read_true_state()
        self.estimator.reset(self.true_state)
        self.estimated_state = self.estimator.latest
        self._target: Setpoint | None = None
        if airborne:
            self.commander.force_airborne_offboard(0.0, self.estimated_state)
            self.submit_setpoint(self.hover_setpoint())
        self._build_lidar(np.random.default_rng(rng.integers(2**63)))
        return self.true_state

    def _build_lidar(self, rng: np.random.Generator) -> None:
        self.lidar = None
        if self.config.lidar is None:
            return
        self.lidar = SimulatedOusterLidar(
            self.model,
            self.data,
            self.config.lidar,
            site_name=LIDAR_SITE,
            exclude_body=VEHICLE_BODY,
            rng=rng,
            emit_packets=self.config.emit_lidar_packets,
            update_kinematics=True,
            caster=self.config.lidar_caster,
        )

    # --- stepping -----------------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Sim time since boot, seconds."""
        return float(self.data.time)

    @property
    def time_us(self) -> int:
        """Sim time since boot, microseconds (MAVLink ``time_usec``)."""
        return round(self.data.time * 1e6)

    def submit_setpoint(self, setpoint: Setpoint) -> None:
        """Hands a setpoint to the commander, as a received SET_*_TARGET would (proof of life)."""
        self.commander.on_setpoint(setpoint, self.time_s)

    def hover_setpoint(self) -> AttitudeSetpoint:
        """Returns a level attitude at the current heading with the airframe's hover thrust."""
        w, x, y, z = self.true_state.quat_enu_flu
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return AttitudeSetpoint(
            np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]), self.params["MPC_THR_HOVER"]
        )

    def step(self, setpoint: Setpoint | None = None, duration_s: float | None = None) -> VehicleState:
        """Advances the simulation.

        Args:
            setpoint: if given, submitted first (as if it had just arrived over MAVLink).
            duration_s: sim time to advance; one physics step when None. Rounded to whole steps.

        Returns:
            The true state afterwards.
        """
        if setpoint is not None:
            self.submit_setpoint(setpoint)
        dt = self.config.physics_dt_s
        n = 1 if duration_s is None else max(1, round(duration_s / dt))
        for _ in range(n):
            self._physics_step()
        return self.true_state

    def _physics_step(self) -> None:
        # The hot loop (1 kHz): attribute lookups and array views are cached at reset (the MjData arrays are
        # stable), so that a step is a handful of compiled calls.
        cfg = self.config
        d = self.data
        landed = self.commander.landed
        step = self._step_count
        if step % cfg.outer_loop_divisor == 0:
            self._outer_step(landed)
        k = step % _NOISE_BLOCK
        if k == 0:
            self._gyro_noise = self.estimator.gyro_noise(_NOISE_BLOCK)
        self.controller.update_rates_into(
            d.qvel, self._gyro_noise[k], self._gyro_buf, cfg.physics_dt_s, landed, d.ctrl
        )
        af = cfg.airframe
        apply_drag(d.qvel, d.qpos, af.linear_drag_n_per_m_s, af.angular_drag_nm_per_rad_s, self._xfrc_body)
        mujoco.mj_step(self.model, d)
        self._step_count = step + 1
        if d.ncon:
            self._check_contacts()
        elif self._contacts_active:
            self._contacts_active.clear()
        lidar = self.lidar
        if lidar is not None:
            time_ns = round(d.time * 1e9)
            if time_ns >= lidar.next_due_ns:
                packets = lidar.advance(time_ns)
                if packets and self.on_lidar_packets is not None:
                    self.on_lidar_packets(packets)

    def _outer_step(self, landed: bool) -> None:
        dt = self._outer_dt_s
        self.true_state = self._read_true_state()
        self.estimated_state = self.estimator.push(self.true_state)
        self._target = self.commander.update(self.time_s, self.estimated_state, self.controller.thrust_norm)
        self.controller.update_outer(self._target, self.estimated_state, dt, landed)
        self.battery.update(dt, self.controller.thrust_norm)

    def _check_contacts(self) -> None:
        d = self.data
        touching: set[int] = set()
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in self._hull_geoms:
                other = g2
            elif g2 in self._hull_geoms:
                other = g1
            else:
                continue
            touching.add(other)
            if other in self._contacts_active:
                continue
            speed = float(np.linalg.norm(d.qvel[0:3]))
            if other == self._floor_geom and speed < _MAX_TOUCHDOWN_SPEED_M_S:
                continue
            name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, other) or f"geom{other}"
            pos = d.qpos[0:3]
            self.collisions.append(
                CollisionEvent(self.time_s, (float(pos[0]), float(pos[1]), float(pos[2])), name, speed)
            )
        self._contacts_active = touching

    def _read_true_state(self) -> VehicleState:
        d = self.data
        vel = d.qvel[0:3].copy()
        q = d.qpos[3:7].copy()
        dt = self._outer_dt_s
        # Scalar arithmetic on Python floats: the same IEEE operations as the array expressions
        # (accel = (v - v_prev) / dt; specific = accel + g z), without a dozen small-array allocations.
        vx, vy, vz = vel.tolist()
        if self._step_count:
            px, py, pz = self._prev_velocity.tolist()
            ax, ay, az = (vx - px) / dt, (vy - py) / dt, (vz - pz) / dt
        else:
            ax, ay, az = 0.0, 0.0, 0.0
        self._prev_velocity = vel
        specific_world = self._specific_world
        specific_world[0] = ax + 0.0
        specific_world[1] = ay + 0.0
        specific_world[2] = az + GRAVITY_M_S2
        specific_body = np.zeros(3)
        q_conj = self._q_conj
        q_conj[0] = q[0]
        np.negative(q[1:4], out=q_conj[1:4])
        mujoco.mju_rotVecQuat(specific_body, specific_world, q_conj)
        return VehicleState(
            time_s=float(d.time),
            position_enu_m=d.qpos[0:3].copy(),
            velocity_enu_m_s=vel,
            quat_enu_flu=q,
            angular_velocity_flu_rad_s=d.qvel[3:6].copy(),
            specific_force_flu_m_s2=specific_body,
        )

    # --- telemetry accessors ------------------------------------------------------------------------------

    @property
    def attitude_target(self) -> AttitudeSetpoint | None:
        """Returns what the attitude loop is tracking (None when the motors are off or in rate mode)."""
        if self._target is None:
            return None
        return AttitudeSetpoint(self.controller.attitude_sp.copy(), self.controller.thrust_norm)

    @property
    def home_enu_m(self) -> np.ndarray:
        """Returns the home position: set by the commander when it arms on the ground (as PX4), else the spawn."""
        home = self.commander.home_enu_m
        return self._spawn_home_enu_m if home is None else home

    @property
    def collective_thrust_norm(self) -> float:
        """Returns the collective thrust the cascade commands, 0..1."""
        return self.controller.thrust_norm

    @property
    def motor_outputs(self) -> np.ndarray:
        """Returns the four motor commands, 0..1, PX4 motor order."""
        return self.controller.motors.copy()

    def take_lidar_frames(self) -> list[SimLidarFrame]:
        """Returns and forgets the LiDAR frames completed since the last call."""
        if self.lidar is None:
            return []
        return self.lidar.completed_frames()
