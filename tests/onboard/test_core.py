"""PilotCore: the onboard perception + policy step API, fed by the simulated OS1-64."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.control.accel_to_attitude import AttitudeParams
from onboard.core import ConfigurationError, CoreConfig, PilotCore, check_lidar_matches_contract
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import load_models

sim_mod = pytest.importorskip("sim_bridge.simulator")


def _wall_frame(tmp_path: Path):
    from sim_bridge.estimator import EstimatorConfig
    from sim_bridge.lidar import LidarConfig

    sim = sim_mod.Simulator(sim_mod.SimConfig(lidar=LidarConfig(), estimator=EstimatorConfig.perfect()))
    sim.reset("wall_ahead", seed=0, spawn_enu_m=(0.0, 0.0, 1.5), yaw_enu_rad=math.pi / 2, airborne=True)
    frames = []
    while not frames:
        sim.step(sim.hover_setpoint(), duration_s=0.02)
        frames = sim.take_lidar_frames()
    meta = tmp_path / "meta.json"
    sim.lidar.write_metadata(meta)
    return sim, frames[0], meta


def test_scan_of_a_wall_gives_free_space_then_occupied_wall(models, tmp_path: Path) -> None:
    sim, frame, meta = _wall_frame(tmp_path)
    policy = load_models(*models)
    # The simulator mounts the sensor 0.09 m above the body centre, level.
    core = PilotCore(
        policy, LidarGeometry.from_metadata_json(meta), CoreConfig(sensor_offset_flu_m=(0.0, 0.0, 0.09))
    )
    state = sim.true_state
    update = core.integrate_scan(frame.range_m_destaggered, state.position_enu_m, state.quat_enu_flu)
    assert update.voxels_updated > 1000
    assert update.latent.shape == (50,) and np.all(np.isfinite(update.latent))
    occ = core.occupancy  # (z, y, x)
    origin = core.tsdf.origin_enu_m
    voxel = core.tsdf.config.voxel_size_m

    def at(x: float, y: float, z: float) -> int:
        i, j, k = (math.floor((c - o) / voxel) for c, o in zip((x, y, z), origin, strict=True))
        return int(occ[k, j, i])

    # In front of the wall (y < 3 m) at sensor height: observed free. The wall face at y = 3.0: occupied.
    assert all(at(0.1, y, 1.6) == 0 for y in (0.5, 1.0, 1.5, 2.0, 2.5))
    assert at(0.1, 3.05, 1.6) == 1
    # Behind the wall nothing is observed: unknown counts as occupied (thesis 3.5.1).
    assert at(0.1, 4.5, 1.6) == 1


def test_act_points_the_thrust_towards_the_goal(models, tmp_path: Path) -> None:
    _, _, meta = _wall_frame(tmp_path)
    core = PilotCore(load_models(*models), LidarGeometry.from_metadata_json(meta))
    action = core.act(np.zeros(3), np.zeros(3), 0.0, np.array([5.0, 0.0, 0.0]))
    assert action.accel_enu_m_s2[0] > 0.5 and abs(action.accel_enu_m_s2[1]) < 1e-6
    cmd = action.command
    w, x, y, z = cmd.quat_enu_flu
    body_z = np.array([2 * (w * y + x * z), 2 * (y * z - w * x), w * w - x * x - y * y + z * z])
    assert body_z[0] > 0.05  # tilted towards +x (east), where the goal is
    assert cmd.thrust_norm > AttitudeParams().hover_thrust_norm  # holding altitude while tilted


def test_brake_decelerates_and_survives_nan(models, tmp_path: Path) -> None:
    _, _, meta = _wall_frame(tmp_path)
    core = PilotCore(load_models(*models), LidarGeometry.from_metadata_json(meta))
    cmd = core.brake(np.array([2.0, 0.0, 0.0]), 0.0)
    w, x, y, z = cmd.quat_enu_flu
    assert 2 * (w * y + x * z) < -0.05  # thrust tilted against the motion
    bad = core.brake(np.array([np.nan, 0.0, 0.0]), 0.0)
    assert np.all(np.isfinite(bad.quat_enu_flu)) and bad.thrust_norm == pytest.approx(0.5)


def test_a_lidar_unlike_the_training_sensor_is_refused(models, tmp_path: Path) -> None:
    from sim_bridge.lidar import LidarConfig, make_sensor_info, metadata_json

    narrow = LidarGeometry.from_metadata_json(
        metadata_json(make_sensor_info(LidarConfig(altitude_max_deg=16.6, altitude_min_deg=-16.6)))
    )
    policy = load_models(*models)
    with pytest.raises(ConfigurationError, match="vertical field of view"):
        check_lidar_matches_contract(policy.encoder_contract, narrow)


def test_constant_column_poses_equal_the_single_pose(models, tmp_path: Path) -> None:
    # With the vehicle at rest, de-skewing with per-column poses must change nothing.
    sim, frame, meta = _wall_frame(tmp_path)
    geometry = LidarGeometry.from_metadata_json(meta)
    s = sim.true_state
    a = PilotCore(load_models(*models), geometry)
    b = PilotCore(load_models(*models), geometry)
    b.deskew = True
    a.integrate_scan(frame.range_m_destaggered, s.position_enu_m, s.quat_enu_flu)
    cols = geometry.columns
    b.integrate_scan(
        frame.range_m_destaggered,
        s.position_enu_m,
        s.quat_enu_flu,
        np.tile(s.position_enu_m, (cols, 1)),
        np.tile(s.quat_enu_flu, (cols, 1)),
    )
    np.testing.assert_allclose(a.tsdf.distances_m(), b.tsdf.distances_m(), atol=1e-6)
    np.testing.assert_array_equal(a.occupancy, b.occupancy)


def test_a_tsdf_thread_count_beyond_numba_pool_is_refused(models, tmp_path: Path) -> None:
    _, _, meta = _wall_frame(tmp_path)
    geometry = LidarGeometry.from_metadata_json(meta)
    policy = load_models(*models)
    assert PilotCore(policy, geometry, CoreConfig(tsdf_threads=1)).tsdf.threads == 1
    with pytest.raises(ConfigurationError, match="NUMBA_NUM_THREADS"):
        PilotCore(policy, geometry, CoreConfig(tsdf_threads=100_000))
