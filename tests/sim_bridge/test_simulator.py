"""In-process Simulator: physics, the cascade, the commander's modes, collisions and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.airframe import GRAVITY_M_S2, AirframeConfig
from sim_bridge.estimator import EstimatorConfig
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.state import AttitudeSetpoint, PositionSetpoint
from sim_bridge.worlds import WALL_AHEAD_FACE_Y_M


def roll_of(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))


@pytest.fixture
def sim() -> Simulator:
    s = Simulator(SimConfig(estimator=EstimatorConfig.perfect()))
    s.reset("empty", seed=3, spawn_enu_m=(0.0, 0.0, 1.5), airborne=True)
    return s


def test_hover_thrust_balances_gravity() -> None:
    # The airframe's max thrust is set so that PX4's MPC_THR_HOVER default (0.5) hovers: m g / (4 T_max).
    cfg = AirframeConfig()
    assert 4 * cfg.max_thrust_per_rotor_n * 0.5 == pytest.approx(cfg.mass_kg * GRAVITY_M_S2)


def test_airborne_start_holds_altitude_on_hover_setpoints(sim: Simulator) -> None:
    for _ in range(150):
        sim.step(sim.hover_setpoint(), duration_s=0.02)
    s = sim.true_state
    assert abs(s.position_enu_m[2] - 1.5) < 0.05
    assert np.linalg.norm(s.velocity_enu_m_s) < 0.05
    assert sim.collisions == []


def test_roll_step_is_tracked(sim: Simulator) -> None:
    target = math.radians(20.0)
    q = np.array([math.cos(target / 2), math.sin(target / 2), 0.0, 0.0])
    sim.step(AttitudeSetpoint(q, 0.5 / math.cos(target)), duration_s=0.6)
    assert math.degrees(roll_of(sim.true_state.quat_enu_flu)) == pytest.approx(20.0, abs=1.5)
    # Positive roll about body x tilts the thrust towards -y (FLU y is left).
    assert sim.true_state.velocity_enu_m_s[1] < -0.5


def test_position_setpoint_is_reached(sim: Simulator) -> None:
    goal = np.array([2.0, -1.0, 2.0])
    for _ in range(400):
        sim.step(PositionSetpoint(position_enu_m=goal, yaw_enu_rad=0.5), duration_s=0.025)
    np.testing.assert_allclose(sim.true_state.position_enu_m, goal, atol=0.05)


def test_takeoff_hold_and_land_through_the_commander() -> None:
    sim = Simulator(SimConfig())
    sim.reset("empty", seed=1)
    assert not sim.commander.armed and sim.commander.landed
    assert sim.commander.arm(sim.time_s).accepted
    assert sim.commander.takeoff(sim.time_s).accepted
    sim.step(duration_s=8.0)
    alt = sim.true_state.position_enu_m[2]
    assert alt == pytest.approx(sim.params["MIS_TAKEOFF_ALT"], abs=0.2)
    assert sim.commander.land(sim.time_s).accepted
    sim.step(duration_s=10.0)
    assert sim.commander.landed and not sim.commander.armed
    assert sim.true_state.position_enu_m[2] < 0.1
    assert sim.collisions == []


def test_flying_into_the_wall_is_reported() -> None:
    sim = Simulator(SimConfig(estimator=EstimatorConfig.perfect()))
    sim.reset("wall_ahead", seed=0, spawn_enu_m=(0.0, 0.0, 1.5), airborne=True)
    for _ in range(200):
        sim.step(
            PositionSetpoint(
                velocity_enu_m_s=np.array([0.0, 2.0, 0.0]), position_enu_m=np.array([0.0, np.nan, 1.5])
            ),
            duration_s=0.02,
        )
        if sim.collisions:
            break
    assert sim.collisions, "no collision reported"
    hit = sim.collisions[0]
    assert hit.geom_name == "wall_ahead"
    # The hull's front face (0.2 m ahead of the centre) is at the wall's face when contact starts.
    assert hit.position_enu_m[1] == pytest.approx(WALL_AHEAD_FACE_Y_M - 0.2, abs=0.05)
    assert hit.speed_m_s > 0.5


def _trajectory(seed: int) -> np.ndarray:
    sim = Simulator(SimConfig())
    sim.reset("room", seed=seed, airborne=True)
    out = []
    for k in range(100):
        roll = 0.2 * math.sin(k / 10)
        sp = AttitudeSetpoint(np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]), 0.52)
        out.append(sim.step(sp, duration_s=0.01).position_enu_m.copy())
    out.append(sim.estimated_state.position_enu_m)
    return np.array(out)


def test_same_seed_and_inputs_give_the_same_trajectory() -> None:
    np.testing.assert_array_equal(_trajectory(1_100_003), _trajectory(1_100_003))
    assert not np.array_equal(_trajectory(1_100_003), _trajectory(1_100_004))


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="physics_dt_s"):
        SimConfig(physics_dt_s=0.02)
    with pytest.raises(ValueError, match="lift"):
        AirframeConfig(max_thrust_per_rotor_n=1.0)


def test_lidar_frames_arrive_at_10_hz_and_see_the_wall() -> None:
    from sim_bridge.lidar import LidarConfig

    sim = Simulator(SimConfig(lidar=LidarConfig(dropout_prob=0.0), estimator=EstimatorConfig.perfect()))
    sim.reset("wall_ahead", seed=0, spawn_enu_m=(0.0, 0.0, 1.5), airborne=True)
    frames = []
    for _ in range(50):
        sim.step(sim.hover_setpoint(), duration_s=0.02)
        frames += sim.take_lidar_frames()
    # The sensor's first revolution starts on the first 100 ms boundary after boot (t = 0.1 s), and each
    # takes 100 ms: frames 0..8 are complete at t = 1.0 s.
    assert len(frames) == 9
    assert [f.frame_id for f in frames] == list(range(9))
    assert frames[0].timestamps_ns[0] == 100_000_000
    r = frames[-1].range_m_destaggered
    # Nothing is nearer than the wall's face 3 m ahead (the floor is 1.6 m down but the lowest beam,
    # 22.5 deg below the horizon, meets it 4.2 m out).
    nearest = float(r[r > 0].min())
    assert nearest == pytest.approx(WALL_AHEAD_FACE_Y_M, abs=0.08)
