"""Building the recorder's records from what the flying code has at hand (the runtime's and the rollouts' taps).

Each function takes the objects of one tick or scan and returns a record whose arrays are either never written
again by their owner (the core's per-scan latents, the state estimate's arrays, the agent's outputs) or small
copies (the observation, which the builder reuses; the TSDF state grid, computed here from the live grid).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from onboard.control.accel_to_attitude import AttitudeCommand
from onboard.core import Action, PilotCore, ScanUpdate
from onboard.recording.recorder import ScanRecord, StaticInfo, TickRecord

_NAN3 = np.full(3, np.nan)
_NAN3.setflags(write=False)
_NAN4 = np.full(4, np.nan)
_NAN4.setflags(write=False)
_EMPTY_OBS = np.zeros(0, dtype=np.float32)
_EMPTY_OBS.setflags(write=False)


def static_info(core: PilotCore, reach_radius_m: float, models: dict[str, str] | None = None) -> StaticInfo:
    """What the writer needs once: the LiDAR's rays, the grid, the goal radius, the observation layout."""
    geometry = core.geometry
    builder = core.policy.observation
    slices = {}
    for spec in builder.contract.observation or ():
        where = builder.slice_of(spec.name)
        slices[spec.name] = (int(where.start), int(where.stop))
    return StaticInfo(
        ray_origins_sensor_m=geometry.ray_origins_sensor_m.astype(np.float32),
        ray_directions_sensor=geometry.ray_directions_sensor.astype(np.float32),
        grid_shape_zyx=tuple(int(v) for v in core.tsdf.config.grid_shape_zyx),  # type: ignore[arg-type]
        voxel_size_m=float(core.tsdf.config.voxel_size_m),
        reach_radius_m=float(reach_radius_m),
        observation_slices=slices,
        models=dict(models or {}),
    )


def tsdf_state_grid(core: PilotCore) -> npt.NDArray[np.uint8]:
    """The TSDF as a (Z, Y, X) uint8 grid: 0 observed free, 1 observed occupied, 2 never observed."""
    weights = core.tsdf.weights()
    occupied = core.tsdf.distances_m() < core.tsdf.config.occupancy_threshold_m
    state = np.full(weights.shape, 2, dtype=np.uint8)
    observed = weights > 0.0
    state[observed] = occupied[observed]
    return state


def scan_record(
    time_s: float,
    range_m: npt.NDArray[np.float32],
    core: PilotCore,
    vehicle_position_enu_m: npt.ArrayLike,
    vehicle_quat_enu_flu: npt.ArrayLike,
    update: ScanUpdate,
    with_voxels: bool,
) -> ScanRecord:
    """A scan just integrated by ``core`` (call right after ``integrate_scan``, in the same thread)."""
    sensor_pos, sensor_quat = core.sensor_pose(vehicle_position_enu_m, vehicle_quat_enu_flu)
    return ScanRecord(
        time_s=float(time_s),
        range_m=range_m,
        sensor_position_enu_m=sensor_pos,
        sensor_quat_enu=sensor_quat,
        grid_state=tsdf_state_grid(core) if with_voxels else None,
        grid_origin_index=tuple(int(v) for v in core.tsdf.origin_index),  # type: ignore[arg-type]
        latent=update.latent,
        tsdf_ms=1e3 * update.tsdf_s,
        encode_ms=1e3 * update.encode_s,
    )


def tick_record(
    time_s: float,
    phase: str,
    position_enu_m: npt.NDArray[np.float64],
    velocity_enu_m_s: npt.NDArray[np.float64],
    quat_enu_flu: npt.NDArray[np.float64],
    state_age_s: float,
    goal_enu_m: npt.NDArray[np.float64],
    core: PilotCore,
    action: Action | None,
    setpoint: AttitudeCommand | None,
    braking: bool,
    fault: int,
) -> TickRecord:
    """One tick: the state, the agent's decision through the guard and recovery (if it ran), the setpoint."""
    if action is not None:
        observation = core.policy.observation.last_observation.copy()
        agent = action.agent_accel_enu_m_s2 if action.agent_accel_enu_m_s2 is not None else _NAN3
        pre_guard = action.pre_guard_accel_enu_m_s2 if action.pre_guard_accel_enu_m_s2 is not None else _NAN3
        guard_point = action.guard_point_enu_m if action.guard_point_enu_m is not None else _NAN3
        flown = action.accel_enu_m_s2
        guarded, recovering = action.guarded, action.recovering
    else:
        observation, agent, pre_guard, guard_point, flown = _EMPTY_OBS, _NAN3, _NAN3, _NAN3, _NAN3
        guarded = recovering = False
    if setpoint is not None:
        sp_quat, sp_thrust = setpoint.quat_enu_flu, float(setpoint.thrust_norm)
    else:
        sp_quat, sp_thrust = _NAN4, math.nan
    return TickRecord(
        time_s=float(time_s),
        phase=phase,
        position_enu_m=position_enu_m,
        velocity_enu_m_s=velocity_enu_m_s,
        quat_enu_flu=quat_enu_flu,
        state_age_s=float(state_age_s),
        goal_enu_m=goal_enu_m,
        observation=observation,
        agent_accel_enu_m_s2=agent,
        recovery_accel_enu_m_s2=pre_guard,
        flown_accel_enu_m_s2=flown,
        guard_point_enu_m=guard_point,
        guarded=bool(guarded),
        recovering=bool(recovering),
        braking=bool(braking),
        setpoint_quat_enu_flu=sp_quat,
        setpoint_thrust_norm=sp_thrust,
        fault=int(fault),
    )
