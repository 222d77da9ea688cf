"""The collision guard: refused settings, the filter's geometry, and closed-loop flights at a wall."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.control.collision_guard import CollisionGuard, CollisionGuardConfig
from onboard.core import CoreConfig, PilotCore
from onboard.perception.lidar_geometry import LidarGeometry
from onboard.policy import load_models
from tests.conftest import pillar_voxel_centres

VOXEL_M = 0.1


def _wall_points(y_face_m: float = 1.0) -> np.ndarray:
    """Voxel centres of a wall whose face is the plane y = y_face (x, z in [-1, 1] m)."""
    xs = np.arange(-1.0, 1.0, VOXEL_M) + 0.5 * VOXEL_M
    xx, zz = np.meshgrid(xs, xs)
    y = np.full(xx.size, y_face_m + 0.5 * VOXEL_M)
    return np.stack([xx.ravel(), y, zz.ravel()], axis=1)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"vehicle_radius_m": 0.0},
        {"margin_m": -0.1},
        {"gain_1_s": math.nan},
        {"range_m": 0.3},
        {"slide_accel_m_s2": -1.0},
        {"slide_release_ticks": 0},
    ],
)
def test_bad_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="collision guard"):
        CollisionGuardConfig(**kwargs)


def test_no_or_far_obstacles_leave_the_acceleration_alone() -> None:
    guard = CollisionGuard(CollisionGuardConfig(), VOXEL_M)
    accel = np.array([1.0, 2.0, 0.0])
    out, changed = guard.filter(accel, np.zeros(3), np.array([0.0, 2.0, 0.0]), 3.0)
    assert not changed and np.array_equal(out, accel)
    guard.update(_wall_points(y_face_m=5.0), np.zeros(3))  # beyond range_m
    out, changed = guard.filter(accel, np.zeros(3), np.array([0.0, 2.0, 0.0]), 3.0)
    assert not changed and np.array_equal(out, accel) and guard.obstacle_count == 0


def test_closing_in_too_fast_brakes_and_keeps_the_sliding_part() -> None:
    guard = CollisionGuard(CollisionGuardConfig(), VOXEL_M)
    guard.update(_wall_points(y_face_m=1.0), np.zeros(3))
    # 2 m/s at the wall 1 m ahead: sqrt(2 * 2.0 * (1 - 0.26 - 0.15)) = 1.5 m/s is all it may close at.
    out, changed = guard.filter(np.array([1.0, 3.0, 0.0]), np.zeros(3), np.array([0.0, 2.0, 0.0]), 3.0)
    assert changed
    assert out[1] < -0.5  # braking, though the agent asked for +3 m/s^2 towards the wall
    # Along the wall: kept in direction, reduced by the oblique wall voxels (each one is an obstacle to close on).
    assert 0.25 < out[0] <= 1.0
    # Slow and far enough to stop: nothing to do.
    out, changed = guard.filter(np.array([0.0, 0.5, 0.0]), np.zeros(3), np.array([0.0, 0.3, 0.0]), 3.0)
    assert not changed
    # Moving along the wall, not towards it: nothing to do.
    out, changed = guard.filter(np.array([2.0, 0.0, 0.0]), np.zeros(3), np.array([2.0, 0.0, 0.0]), 3.0)
    assert not changed and out[0] == 2.0


@pytest.mark.parametrize("slide_accel_m_s2", [0.0, 3.0])
def test_a_point_mass_pushed_at_a_wall_stops_short_of_it(slide_accel_m_s2: float) -> None:
    # The worst agent: full acceleration at the wall, every tick. The guard must stop it outside its radius;
    # with the slide it then moves along the wall (2 m wide, pushed at its middle) and round its end, never
    # into it.
    cfg = CollisionGuardConfig(slide_accel_m_s2=slide_accel_m_s2)
    guard = CollisionGuard(cfg, VOXEL_M)
    wall = _wall_points(y_face_m=3.0)
    p, v, dt = np.zeros(3), np.zeros(3), 0.02
    closest = math.inf  # to the wall's surface (a voxel centre is half a voxel behind it)
    for _ in range(500):  # 10 s
        guard.update(wall, p)
        a, _ = guard.filter(np.array([0.0, 3.0, 0.0]), p, v, 3.0)
        v = v + a * dt
        p = p + v * dt
        closest = min(closest, float(np.min(np.linalg.norm(wall - p, axis=1))) - 0.5 * VOXEL_M)
    assert closest > cfg.vehicle_radius_m  # never touched
    assert closest < cfg.vehicle_radius_m + cfg.margin_m + 0.2  # and it did not stop far away either
    if slide_accel_m_s2 == 0.0:
        assert abs(v[1]) < 0.05 and abs(p[0]) < 0.05  # at rest in front of it
    else:
        assert guard.slide_ticks > 0 and p[1] > 3.5  # round the end of the wall and on


def _push_at_pillar(cfg: CollisionGuardConfig, goal: np.ndarray) -> tuple[np.ndarray, float, list[float]]:
    """A point mass commanded straight at the goal (through a pillar at y = 2 m) for 10 s at 50 Hz.

    Returns the final position, the closest approach to the pillar's axis and the x of every tick.
    """
    guard = CollisionGuard(cfg, VOXEL_M)
    pillar = pillar_voxel_centres(2.0, 0.3, VOXEL_M)
    p, v, dt = np.zeros(3), np.zeros(3), 0.02
    closest, xs = math.inf, []
    for tick in range(500):
        if tick % 5 == 0:  # a scan every 0.1 s
            guard.update(pillar, p)
        to_goal = goal - p
        # The worst agent for a pillar: full acceleration straight at the goal, braking only near it.
        command = np.clip(2.0 * to_goal - 2.0 * v, -3.0, 3.0)
        a, _ = guard.filter(command, p, v, 3.0, goal)
        v = v + a * dt
        p = p + v * dt
        closest = min(closest, math.hypot(p[0], p[1] - 2.0))
        xs.append(float(p[0]))
    return p, closest, xs


def test_without_a_slide_the_guard_holds_an_agent_in_front_of_a_pillar() -> None:
    # A goal dead behind the pillar: the command has no part along it to keep.
    cfg = CollisionGuardConfig(slide_accel_m_s2=0.0)  # PX4's behaviour
    p, closest, _ = _push_at_pillar(cfg, goal=np.array([0.0, 4.0, 0.0]))
    assert closest > 0.3 + cfg.vehicle_radius_m
    assert p[1] < 1.5  # still in front of the pillar after 10 s


# 0.6 m off the axis at 4 m, the straight line still meets the pillar (it passes 0.3 m from its axis at y = 2).
@pytest.mark.parametrize("goal_x_m", [0.6, -0.6, 0.0])
def test_the_slide_takes_an_agent_round_a_pillar_on_the_goal_side(goal_x_m: float) -> None:
    cfg = CollisionGuardConfig()  # the slide is on by default
    p, closest, xs = _push_at_pillar(cfg, goal=np.array([goal_x_m, 4.0, 0.0]))
    assert closest > 0.3 + cfg.vehicle_radius_m  # round it, never into it
    assert p[1] > 3.0 and abs(p[0] - goal_x_m) < 0.5  # past the pillar, near the goal
    # It went round by one side and stayed on it: the goal's side, or for a goal dead behind, any one side.
    widest = max(xs, key=abs)
    if goal_x_m != 0.0:
        assert math.copysign(1.0, widest) == math.copysign(1.0, goal_x_m)
    assert all(x * widest >= -0.05 for x in xs)


# --- in the core, closed loop with the simulator ----------------------------------------------------------


sim_mod = pytest.importorskip("sim_bridge.simulator")


def _fly_at_the_wall(models: tuple[Path, Path], tmp_path: Path, guard: bool) -> tuple[bool, float, int]:
    """A go-to-goal agent (no perception at all) sent to a goal behind the wall; returns what happened."""
    from sim_bridge.estimator import EstimatorConfig
    from sim_bridge.lidar import LidarConfig
    from sim_bridge.state import AttitudeSetpoint

    sim = sim_mod.Simulator(sim_mod.SimConfig(lidar=LidarConfig(), estimator=EstimatorConfig.perfect()))
    sim.reset("wall_ahead", seed=0, spawn_enu_m=(0.0, 0.0, 1.5), yaw_enu_rad=math.pi / 2, airborne=True)
    meta = tmp_path / "meta.json"
    sim.lidar.write_metadata(meta)
    cfg = CoreConfig(
        sensor_offset_flu_m=(0.0, 0.0, 0.09),
        collision_guard=CollisionGuardConfig() if guard else None,
    )
    core = PilotCore(load_models(*models), LidarGeometry.from_metadata_json(meta), cfg)
    goal = np.array([0.0, 6.0, 1.5])  # behind the wall, whose face is y = 3.0
    closest = math.inf
    guarded = 0
    for _ in range(300):  # 6 s at 50 Hz
        for frame in sim.take_lidar_frames():
            s = sim.true_state
            core.integrate_scan(frame.range_m_destaggered, s.position_enu_m, s.quat_enu_flu)
        s = sim.true_state
        action = core.act(s.position_enu_m, s.velocity_enu_m_s, math.pi / 2, goal)
        guarded += action.guarded
        sim.step(AttitudeSetpoint(action.command.quat_enu_flu, action.command.thrust_norm), duration_s=0.02)
        closest = min(closest, 3.0 - float(sim.true_state.position_enu_m[1]))
        if sim.collisions:
            return True, closest, guarded
    return False, closest, guarded


def test_the_core_hands_the_guard_every_observed_obstacle_in_range(models, tmp_path: Path) -> None:
    from sim_bridge.estimator import EstimatorConfig
    from sim_bridge.lidar import LidarConfig

    sim = sim_mod.Simulator(sim_mod.SimConfig(lidar=LidarConfig(), estimator=EstimatorConfig.perfect()))
    sim.reset("pillar", seed=0, spawn_enu_m=(0.3, 2.0, 1.5), yaw_enu_rad=math.pi / 2, airborne=True)
    meta = tmp_path / "meta.json"
    sim.lidar.write_metadata(meta)
    core = PilotCore(load_models(*models), LidarGeometry.from_metadata_json(meta), CoreConfig())
    frames = []
    while not frames:
        sim.step(sim.hover_setpoint(), duration_s=0.02)
        frames = sim.take_lidar_frames()
    s = sim.true_state
    core.integrate_scan(frames[0].range_m_destaggered, s.position_enu_m, s.quat_enu_flu)
    # Reference: the whole grid's observed occupied voxels within the kept radius (range + 0.5 m).
    cfg = core.tsdf.config
    observed_occupied = (core.tsdf.weights() > 0) & (core.tsdf.distances_m() < cfg.occupancy_threshold_m)
    centres = core.tsdf.voxel_centers_enu_m()[observed_occupied]
    assert core.guard is not None
    r = core.guard.config.range_m + 0.5
    want = centres[np.linalg.norm(centres - s.position_enu_m, axis=1) <= r]
    got = core.guard._points_enu_m
    assert len(want) > 50  # the pillar, 1.5 m ahead, and the floor
    assert sorted(map(tuple, np.round(got, 6))) == sorted(map(tuple, np.round(want, 6)))


@pytest.mark.slow
def test_the_guarded_core_stops_at_the_wall_the_unguarded_one_hits(models, tmp_path: Path) -> None:
    hit, closest, guarded = _fly_at_the_wall(models, tmp_path, guard=True)
    assert not hit and closest > 0.2 and guarded > 0
    hit, _, guarded = _fly_at_the_wall(models, tmp_path, guard=False)
    assert hit and guarded == 0
