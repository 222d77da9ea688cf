"""The perception and policy core: scan -> TSDF -> occupancy -> latent, and state -> acceleration -> attitude.

A pure step API with no I/O, no clocks and no threads, so that training runs exactly the code that flies:
``integrate_scan`` on every LiDAR frame, ``act`` on every control tick. The perception configuration (grid,
voxel size, truncation, threshold) is derived from the encoder's model contract, never configured twice.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from onboard import deployed, frames
from onboard.contract import ModelContract
from onboard.control.accel_to_attitude import AttitudeCommand, AttitudeParams, accel_to_attitude
from onboard.control.collision_guard import CollisionGuard, CollisionGuardConfig
from onboard.control.jerk_limiter import JerkLimiter
from onboard.control.progress_recovery import ProgressRecovery, ProgressRecoveryConfig
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.perception.near_field import near_field_proximity
from onboard.perception.tsdf import LocalTsdf, TsdfConfig
from onboard.policy import Policy

FloatArray = npt.NDArray[np.float64]

# A LiDAR whose vertical field of view differs from the training sensor's by more than this is refused.
_FOV_TOLERANCE_DEG = 1.0


class ConfigurationError(ValueError):
    """The models, the sensor and the runtime configuration do not fit together."""


@dataclass(frozen=True, slots=True)
class CoreConfig:
    """Vehicle-specific settings of the core (the model-specific ones come from the contracts).

    Attributes:
        attitude: acceleration -> attitude conversion (hover thrust, tilt limit, thrust range).
        sensor_offset_flu_m: LiDAR sensor-frame origin in the body FLU frame.
        sensor_quat_flu: rotation taking sensor-frame vectors into body FLU (w, x, y, z).
        max_jerk_m_s3: ruckig jerk limit of the acceleration stream; None disables it (the default).
        control_dt_s: control tick period, for the jerk limiter.
        brake_gain_1_s: the brake-and-hover fallback commands ``-brake_gain * velocity``.
        brake_accel_max_m_s2: bound of the brake acceleration.
        collision_guard: the guard on the agent's acceleration against the observed obstacles of the TSDF
            (``onboard.control.collision_guard``); None flies the agent's output unguarded.
        progress_recovery: the stuck recovery that flies towards the goal where the agent has stopped making
            progress (``onboard.control.progress_recovery``), before the guard; None leaves the agent alone.
        tsdf_threads: numba threads of the TSDF integration (``LocalTsdf``; one by default, see there).
    """

    attitude: AttitudeParams = field(default_factory=AttitudeParams)
    sensor_offset_flu_m: tuple[float, float, float] = (0.0, 0.0, 0.09)
    sensor_quat_flu: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    max_jerk_m_s3: float | None = None
    control_dt_s: float = 0.02
    brake_gain_1_s: float = 1.5
    brake_accel_max_m_s2: float = 3.0
    collision_guard: CollisionGuardConfig | None = field(
        default_factory=lambda: CollisionGuardConfig() if deployed.COLLISION_GUARD else None
    )
    progress_recovery: ProgressRecoveryConfig | None = field(
        default_factory=lambda: ProgressRecoveryConfig() if deployed.PROGRESS_RECOVERY else None
    )
    tsdf_threads: int = 1

    def __post_init__(self) -> None:
        q = np.asarray(self.sensor_quat_flu, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-6:
            raise ConfigurationError(
                f"sensor_quat_flu must be a unit quaternion (w, x, y, z), got {self.sensor_quat_flu}"
            )
        if not all(math.isfinite(v) for v in self.sensor_offset_flu_m):
            raise ConfigurationError("sensor_offset_flu_m must be finite")
        if not (0.0 < self.control_dt_s <= 0.5):
            raise ConfigurationError(f"control_dt_s must be in (0, 0.5] s, got {self.control_dt_s}")
        if self.brake_gain_1_s <= 0 or self.brake_accel_max_m_s2 <= 0:
            raise ConfigurationError("brake_gain_1_s and brake_accel_max_m_s2 must be positive")


def tsdf_config_from_contract(contract: ModelContract) -> TsdfConfig:
    """Returns the TSDF configuration the encoder was trained with, as its contract states it."""
    nz, ny, nx = contract.grid_shape
    if tuple(contract.grid_axes) != ("z", "y", "x"):
        raise ConfigurationError(
            f"unsupported grid axis order {contract.grid_axes}; the TSDF is laid out (z, y, x)"
        )
    if not contract.unknown_is_occupied:
        raise ConfigurationError(
            "the encoder was trained with unknown-as-free occupancy; this runtime binarises "
            "unknown as occupied (thesis 3.5.1)"
        )
    return TsdfConfig(
        grid_shape_xyz=(nx, ny, nz),
        voxel_size_m=contract.voxel_size_m,
        truncation_m=contract.truncation_m,
        occupancy_threshold_m=contract.occupancy_threshold_m,
    )


def check_lidar_matches_contract(contract: ModelContract, geometry: LidarGeometry) -> None:
    """Refuses a LiDAR whose resolution or vertical field of view differs from the training sensor's."""
    spec = contract.lidar
    if (spec.rows, spec.columns) != (geometry.rows, geometry.columns):
        raise ConfigurationError(
            f"LiDAR is {geometry.rows}x{geometry.columns} but the encoder was trained on {spec.name} "
            f"{spec.rows}x{spec.columns}"
        )
    low, high = (math.degrees(a) for a in geometry.vertical_fov_rad)
    want_low, want_high = spec.vertical_fov_deg
    if abs(low - want_low) > _FOV_TOLERANCE_DEG or abs(high - want_high) > _FOV_TOLERANCE_DEG:
        raise ConfigurationError(
            f"LiDAR vertical field of view [{low:.1f}, {high:.1f}] deg differs from the training sensor's "
            f"[{want_low:.1f}, {want_high:.1f}] deg"
        )


@dataclass(frozen=True, slots=True)
class ScanUpdate:
    """Result of integrating one scan: the new latent and what each stage cost."""

    latent: npt.NDArray[np.float32]
    voxels_updated: int
    tsdf_s: float
    encode_s: float


@dataclass(frozen=True, slots=True)
class Action:
    """One control decision: the acceleration flown (the agent's, after the guard) and its attitude setpoint.

    Attributes:
        accel_enu_m_s2: the acceleration the setpoint is made from.
        command: the attitude setpoint.
        agent_s: time the agent, the guard and the conversion took.
        guarded: the collision guard changed the agent's acceleration this tick.
        recovering: the stuck recovery, not the agent, decided the acceleration this tick.
        agent_accel_enu_m_s2: the agent's own output, before the recovery, the jerk limiter and the guard.
        pre_guard_accel_enu_m_s2: after the recovery and the jerk limiter, what the guard was given.
        guard_point_enu_m: the obstacle voxel whose constraint the guard enforced, when it changed the command.
    """

    accel_enu_m_s2: FloatArray
    command: AttitudeCommand
    agent_s: float
    guarded: bool = False
    recovering: bool = False
    agent_accel_enu_m_s2: FloatArray | None = None
    pre_guard_accel_enu_m_s2: FloatArray | None = None
    guard_point_enu_m: FloatArray | None = None


class PilotCore:
    """TSDF + encoder + agent + acceleration-to-attitude, as one object with a pure step API.

    Construction compiles nothing; a flying runtime calls :meth:`warm_up` before arming so that the first scan
    and tick do not compile the numba kernels in the air (training and offline replays need not).

    Args:
        policy: loaded, cross-checked models (``onboard.policy.load_models``).
        geometry: the LiDAR's ray geometry, from its metadata.
        config: vehicle-specific settings.

    Raises:
        ConfigurationError: the sensor does not match the encoder's contract.
    """

    def __init__(self, policy: Policy, geometry: LidarGeometry, config: CoreConfig | None = None) -> None:
        self.config = config or CoreConfig()
        self.policy = policy
        self.geometry = geometry
        contract = policy.encoder_contract
        check_lidar_matches_contract(contract, geometry)
        try:
            self.tsdf = LocalTsdf(tsdf_config_from_contract(contract), threads=self.config.tsdf_threads)
        except ValueError as exc:
            raise ConfigurationError(str(exc)) from exc
        self._occupancy = np.ones(contract.grid_shape, dtype=np.uint8)
        self._latent_scratch = np.zeros(contract.latent_size, dtype=np.float32)
        # Until the first scan the vehicle knows nothing: everything unknown, i.e. occupied.
        self.latent: npt.NDArray[np.float32] = policy.encoder.encode(self._occupancy)
        # The newest latent and the agent's memory (its contract's latent_history), newest first. Before k scans
        # exist the missing rows repeat the oldest known latent, as frame stacking does at an episode start.
        self.latents: npt.NDArray[np.float32] = np.repeat(
            self.latent[None, :], 1 + policy.observation.history_length, axis=0
        )
        self.scans_integrated = 0
        # Observed obstacles of the newest scan that the near field reads (ENU voxel centres; none yet).
        self.obstacles_enu_m: FloatArray = np.zeros((0, 3))
        spec = policy.observation.near_field
        self._near_field = np.zeros(0 if spec is None else spec.size, dtype=np.float32)
        # Per-column poses undo the motion during the 100 ms revolution (0.2 m, one voxel, at 2 m/s) but double
        # the TSDF cost (the voxel is projected twice); off by default to keep scan-to-setpoint within budget.
        self.deskew = False
        self._sensor_offset_flu = np.asarray(self.config.sensor_offset_flu_m, dtype=np.float64)
        self._sensor_quat_flu = np.asarray(self.config.sensor_quat_flu, dtype=np.float64)
        self._sensor_is_level = bool(np.allclose(self._sensor_quat_flu, (1.0, 0.0, 0.0, 0.0)))
        self._jerk, self.guard, self.recovery = self._make_filters()
        # Seconds the last warm_up() took; None until one has run (see warm_up).
        self.warm_up_s: float | None = None

    def _make_filters(self) -> tuple[JerkLimiter | None, CollisionGuard | None, ProgressRecovery | None]:
        """Fresh (stateful) jerk limiter, collision guard and stuck recovery, as the configuration asks."""
        jerk = guard = recovery = None
        if self.config.max_jerk_m_s3 is not None:
            jerk = JerkLimiter(
                self.config.max_jerk_m_s3, self.policy.agent.a_max_m_s2, self.config.control_dt_s
            )
        if self.config.collision_guard is not None:
            guard = CollisionGuard(self.config.collision_guard, self.policy.encoder_contract.voxel_size_m)
        if self.config.progress_recovery is not None:
            recovery = ProgressRecovery(self.config.progress_recovery, self.config.control_dt_s)
        return jerk, guard, recovery

    # --- start-up ----------------------------------------------------------------------------------------

    def warm_up(self) -> float:
        """Runs the scan and the tick paths once on made-up inputs, so that nothing compiles in flight.

        Call it at start-up, before arming (``latentpilot-onboard`` does, before it opens its sockets; the
        flight loop does when nobody has). Without it the first scan compiles the numba kernels of the TSDF
        (integration, per-column poses, the grid shift, the binarisation), or loads them from numba's on-disk
        cache, while holding the GIL, i.e. stalling the control tick for up to seconds (the first demo on a fresh
        clone missed deadlines that way). This integrates three scans into a scratch grid
        (with per-column poses, across a voxel boundary so that the grid shifts, and plainly), binarises and
        encodes each, runs the agent, the guard, the recovery, the jerk limiter and the conversion once, and
        the brake once. The core's own state (TSDF, latents, filters, ``deskew``) is left as it was: the
        warm-up runs on scratch copies that are dropped afterwards. The ONNX sessions are the flying ones
        (their first runs allocate; ``load_models`` has already run each once on zeros).

        Returns:
            How long it took, s (also kept in ``warm_up_s``): seconds on a fresh clone (numba compiles), less
            once numba's on-disk cache holds the kernels, milliseconds when this process has them already.

        Raises:
            ConfigurationError: a stage failed on the made-up inputs (the models or the configuration do not
                work together); nothing should fly then.
        """
        t0 = time.perf_counter()
        saved = (
            self.tsdf, self._occupancy, self.latent, self.latents, self.scans_integrated, self.deskew,
            self._jerk, self.guard, self.recovery, self.obstacles_enu_m,
        )  # fmt: skip
        try:
            self.tsdf = LocalTsdf(self.tsdf.config, threads=self.config.tsdf_threads)
            self._occupancy = np.ones_like(saved[1])
            self.scans_integrated = 0
            self._jerk, self.guard, self.recovery = self._make_filters()
            geometry = self.geometry
            # Walls all round at a few metres: every pixel a return, so each stage does its full work. Read-only,
            # as the LiDAR receiver's frames are.
            range_m = np.full((geometry.rows, geometry.columns), 3.0, dtype=np.float32)
            range_m.setflags(write=False)
            quat = np.array([1.0, 0.0, 0.0, 0.0])
            n_cols = geometry.columns
            voxel_m = self.tsdf.config.voxel_size_m
            for step, deskew in enumerate((True, True, False)):
                # 0.6 voxels a scan along each axis: the second scan crosses a voxel boundary (grid shift).
                position = np.full(3, 0.6 * voxel_m * step)
                self.deskew = deskew
                self.integrate_scan(
                    range_m, position, quat, np.tile(position, (n_cols, 1)), np.tile(quat, (n_cols, 1))
                )
                goal = position + np.array([5.0, 1.0, 0.5])
                velocity = np.array([0.5, 0.2, 0.0])
                self.act(position, velocity, 0.3, goal)
                self.brake(velocity, 0.3)
        except Exception as exc:
            raise ConfigurationError(f"warm-up failed: {type(exc).__name__}: {exc}") from exc
        finally:
            (
                self.tsdf, self._occupancy, self.latent, self.latents, self.scans_integrated, self.deskew,
                self._jerk, self.guard, self.recovery, self.obstacles_enu_m,
            ) = saved  # fmt: skip
        self.warm_up_s = time.perf_counter() - t0
        return self.warm_up_s

    # --- perception (per LiDAR frame) ------------------------------------------------------------------

    def sensor_pose(
        self, position_enu_m: npt.ArrayLike, quat_enu_flu: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Returns the sensor's (position ENU, quaternion ENU<-sensor) for a vehicle pose."""
        q = np.asarray(quat_enu_flu, dtype=np.float64)
        pos = np.asarray(position_enu_m, dtype=np.float64) + frames.quat_rotate(q, self._sensor_offset_flu)
        return pos, frames.quat_multiply(q, self._sensor_quat_flu)

    def integrate_scan(
        self,
        range_m: npt.NDArray[np.float32],
        vehicle_position_enu_m: npt.ArrayLike,
        vehicle_quat_enu_flu: npt.ArrayLike,
        column_positions_enu_m: FloatArray | None = None,
        column_quats_enu_flu: FloatArray | None = None,
    ) -> ScanUpdate:
        """Recentres the grid on the vehicle, integrates the scan, binarises and encodes it.

        Args:
            range_m: (H, W) destaggered ranges, m, 0 = no return.
            vehicle_position_enu_m: vehicle position at the scan's (middle) time.
            vehicle_quat_enu_flu: vehicle attitude at that time.
            column_positions_enu_m: optional (W, 3) vehicle positions at each column's time (motion de-skew).
            column_quats_enu_flu: optional (W, 4) vehicle attitudes at each column's time.

        Returns:
            The new latent (a fresh array; the previous one is not modified) and the stage timings.
        """
        t0 = time.perf_counter()
        sensor_pos, sensor_quat = self.sensor_pose(vehicle_position_enu_m, vehicle_quat_enu_flu)
        self.tsdf.recenter(vehicle_position_enu_m)
        col_pos = col_quat = None
        if self.deskew and column_positions_enu_m is not None and column_quats_enu_flu is not None:
            col_quat = np.asarray(column_quats_enu_flu, dtype=np.float64)
            if not self._sensor_is_level:
                col_quat = np.array([frames.quat_multiply(q, self._sensor_quat_flu) for q in col_quat])
            col_pos = np.asarray(column_positions_enu_m, dtype=np.float64) + _rotate_many(
                np.asarray(column_quats_enu_flu, dtype=np.float64), self._sensor_offset_flu
            )
        updated = self.tsdf.integrate(range_m, self.geometry, sensor_pos, sensor_quat, col_pos, col_quat)
        self.tsdf.occupancy(out=self._occupancy)
        self._update_obstacles(vehicle_position_enu_m)
        t1 = time.perf_counter()
        latent = self.policy.encoder.encode(self._occupancy)
        t2 = time.perf_counter()
        # New arrays each scan (the old ones are never written) let a control thread read them without a lock.
        if self.scans_integrated == 0:
            stack = np.repeat(latent[None, :], self.latents.shape[0], axis=0)
        else:
            stack = np.concatenate([latent[None, :], self.latents[:-1]])
        self.latents = stack
        self.latent = latent
        self.scans_integrated += 1
        return ScanUpdate(latent, updated, t1 - t0, t2 - t1)

    def reset_memory(self) -> None:
        """Forgets the agent's memory: every row of the latent stack becomes the newest latent.

        The stack a contract's ``latent_history`` reads then looks as it does after an episode's first scan
        (which is how training saw it). The onboard runtime calls this at mission start and when a brake
        begins (the scans during the brake refill the stack). A new array, like every scan's, so that a
        reader never sees a half-written one.
        """
        self.latents = np.repeat(self.latent[None, :], self.latents.shape[0], axis=0)

    def _update_obstacles(self, vehicle_position_enu_m: npt.ArrayLike) -> None:
        """Hands the newest observed obstacles to the guard and keeps those the near field reads."""
        spec = self.policy.observation.near_field
        if self.guard is None and spec is None:
            return
        guard_range_m = 0.0 if self.guard is None else self.guard.config.range_m + 0.5
        # A voxel centre within range_m can sit in a block cell one voxel further out.
        near_range_m = 0.0 if spec is None else spec.range_m + self.tsdf.config.voxel_size_m
        block_ji, points = self._observed_obstacles_enu_m(max(guard_range_m, near_range_m))
        if spec is not None:
            self.obstacles_enu_m = points
        if self.guard is not None:
            if guard_range_m < near_range_m:
                # The guard's own (smaller) block, in the same order, so that it sees what it always saw.
                j0, j1, i0, i1 = self._central_block(guard_range_m)
                keep = (
                    (block_ji[:, 0] >= j0)
                    & (block_ji[:, 0] < j1)
                    & (block_ji[:, 1] >= i0)
                    & (block_ji[:, 1] < i1)
                )
                points = points[keep]
            self.guard.update(points, vehicle_position_enu_m)

    def _central_block(self, range_m: float) -> tuple[int, int, int, int]:
        """(y0, y1, x0, x1) of the grid's columns within ``range_m`` of its centre, plus a voxel."""
        cfg = self.tsdf.config
        _, ny, nx = cfg.grid_shape_zyx
        half = math.ceil(range_m / cfg.voxel_size_m) + 1
        return (
            max(0, ny // 2 - half),
            min(ny, ny // 2 + half),
            max(0, nx // 2 - half),
            min(nx, nx // 2 + half),
        )

    def _observed_obstacles_enu_m(self, range_m: float) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """The observed, occupied voxels of the central block: their (y, x) grid indices and centres, ENU."""
        # Observed and occupied only: unknown space counts as occupied for the encoder, not for the guard.
        # The grid was just recentred on the vehicle, so only a central block can be within range (about a
        # fifth of the grid for the guard: this runs on every scan).
        cfg = self.tsdf.config
        y0, y1, x0, x1 = self._central_block(range_m)
        block = (slice(None), slice(y0, y1), slice(x0, x1))
        mask = (self.tsdf.weights()[block] > 0.0) & (
            self.tsdf.distances_m()[block] < cfg.occupancy_threshold_m
        )
        k, j, i = np.nonzero(mask)
        idx = np.stack([i + x0, j + y0, k], axis=1) + np.asarray(self.tsdf.origin_index)
        return np.stack([j + y0, i + x0], axis=1), (idx + 0.5) * cfg.voxel_size_m

    def near_field(self, position_enu_m: npt.ArrayLike) -> npt.NDArray[np.float32] | None:
        """The near-field cells at a position, from the newest scan's obstacles (None: the agent reads none).

        The returned array is reused by the next call.
        """
        spec = self.policy.observation.near_field
        if spec is None:
            return None
        return near_field_proximity(self.obstacles_enu_m, position_enu_m, spec, out=self._near_field)

    @property
    def occupancy(self) -> npt.NDArray[np.uint8]:
        """The binarised grid (z, y, x) the encoder saw last."""
        return self._occupancy

    # --- control (per tick) --------------------------------------------------------------------------------

    def act(
        self,
        position_enu_m: npt.ArrayLike,
        velocity_enu_m_s: npt.ArrayLike,
        yaw_enu_rad: float,
        goal_enu_m: npt.ArrayLike,
        latent: npt.NDArray[np.float32] | None = None,
    ) -> Action:
        """Runs the agent on the newest latents and converts its acceleration into an attitude setpoint.

        ``latent`` overrides ``self.latents`` (same shapes as :meth:`onboard.policy.ObservationBuilder.build`).

        Raises:
            onboard.policy.InferenceError: the agent failed or produced non-finite values (the flight loop
                catches it and brakes).
        """
        t0 = time.perf_counter()
        z = self.latents if latent is None else latent
        accel = self.policy.act(
            z, goal_enu_m, position_enu_m, velocity_enu_m_s, self.near_field(position_enu_m)
        )
        agent_accel = accel
        recovering = False
        if self.recovery is not None:
            accel, recovering = self.recovery.step(
                accel, position_enu_m, velocity_enu_m_s, goal_enu_m, self.policy.agent.a_max_m_s2
            )
        if self._jerk is not None:
            accel = self._jerk.step(accel)
        pre_guard = accel
        guarded = False
        guard_point = None
        if self.guard is not None:
            # After the jerk limiter: a brake must not wait for a smooth ramp.
            accel, guarded = self.guard.filter(
                accel, position_enu_m, velocity_enu_m_s, self.policy.agent.a_max_m_s2, goal_enu_m
            )
            guard_point = self.guard.last_blocking_point_enu_m
        cmd = accel_to_attitude(accel, yaw_enu_rad, self.config.attitude)
        return Action(
            np.asarray(accel, dtype=np.float64),
            cmd,
            time.perf_counter() - t0,
            guarded,
            recovering,
            agent_accel,
            np.asarray(pre_guard, dtype=np.float64),
            guard_point,
        )

    def brake(self, velocity_enu_m_s: npt.ArrayLike, yaw_enu_rad: float) -> AttitudeCommand:
        """Returns the brake-and-hover setpoint: decelerate towards zero velocity, level out, hover thrust.

        With no usable velocity (non-finite) it levels at hover thrust.
        """
        v = np.asarray(velocity_enu_m_s, dtype=np.float64)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            accel = np.zeros(3)
        else:
            accel = -self.config.brake_gain_1_s * v
            n = float(np.linalg.norm(accel))
            if n > self.config.brake_accel_max_m_s2:
                accel *= self.config.brake_accel_max_m_s2 / n
        if self._jerk is not None:
            self._jerk.reset(accel)
        return accel_to_attitude(
            accel, yaw_enu_rad if math.isfinite(yaw_enu_rad) else 0.0, self.config.attitude
        )


def _rotate_many(quats: FloatArray, v: FloatArray) -> FloatArray:
    """Rotates one vector by each of (N, 4) unit quaternions: v + 2w (u x v) + 2 u x (u x v)."""
    w = quats[:, :1]
    u = quats[:, 1:]
    uv = np.cross(u, v)
    return v + 2.0 * w * uv + 2.0 * np.cross(u, uv)
