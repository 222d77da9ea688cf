"""Unit tests of the PX4-mimic control laws (sim_bridge.px4.control), expectations from first principles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.airframe import AirframeConfig
from sim_bridge.px4.control import (
    AttitudeGains,
    AxisGroupPositionGains,
    MulticopterController,
    PositionGains,
    PositionLimits,
    allocate,
    attitude_from_thrust_dir,
    attitude_law,
    mixer_matrix,
    position_law,
)
from sim_bridge.px4.params import Params

GAIN = AttitudeGains(roll_p=6.5, pitch_p=6.5, yaw_p=2.8).as_array()
RATE_MAX = np.radians([220.0, 220.0, 200.0])
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def quat_axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.array([math.cos(angle / 2), *(math.sin(angle / 2) * a)])


def test_attitude_law_zero_error_gives_zero_rates() -> None:
    q = quat_axis_angle((0.3, -0.2, 1.0), 0.7)
    np.testing.assert_allclose(attitude_law(q, q, math.nan, 0.4, GAIN, RATE_MAX), 0.0, atol=1e-12)


def test_small_roll_error_is_proportional() -> None:
    # GIVEN a 0.1 rad roll error WHEN the law runs THEN roll rate = MC_ROLL_P * 2 sin(0.05), no pitch or yaw.
    rates = attitude_law(LEVEL, quat_axis_angle((1, 0, 0), 0.1), math.nan, 0.4, GAIN, RATE_MAX)
    np.testing.assert_allclose(rates, [6.5 * 2 * math.sin(0.05), 0.0, 0.0], atol=1e-9)


def test_yaw_error_is_weighted_but_gain_compensated() -> None:
    # A pure yaw error e: PX4 keeps the fraction w of it (w = MC_YAW_WEIGHT) and divides the gain by w,
    # so the rate is (K / w) * 2 sin(w * e / 2).
    e = 0.2
    rates = attitude_law(LEVEL, quat_axis_angle((0, 0, 1), e), math.nan, 0.4, GAIN, RATE_MAX)
    np.testing.assert_allclose(rates, [0.0, 0.0, 2.8 / 0.4 * 2 * math.sin(0.4 * e / 2)], atol=1e-9)


def test_rates_are_clamped_to_the_limits() -> None:
    rates = attitude_law(LEVEL, quat_axis_angle((1, 0, 0), 2.5), math.nan, 0.4, GAIN, RATE_MAX)
    assert rates[0] == pytest.approx(RATE_MAX[0])


def test_yaw_rate_feed_forward_adds_world_z_rate() -> None:
    rates = attitude_law(LEVEL, LEVEL, 0.5, 0.4, GAIN, RATE_MAX)
    np.testing.assert_allclose(rates, [0.0, 0.0, 0.5], atol=1e-12)


def test_mixer_inverts_the_effectiveness() -> None:
    cfg = AirframeConfig()
    mix = mixer_matrix(cfg)
    pos = cfg.rotor_positions_flu_m()
    km = np.array(
        [-cfg.yaw_torque_coeff_m, -cfg.yaw_torque_coeff_m, cfg.yaw_torque_coeff_m, cfg.yaw_torque_coeff_m]
    )
    effectiveness = np.vstack([pos[:, 1], -pos[:, 0], km])
    product = effectiveness @ mix
    # Diagonal (each torque axis drives only itself), with positive gains.
    assert np.all(np.diag(product) > 0)
    np.testing.assert_allclose(product - np.diag(np.diag(product)), 0.0, atol=1e-12)


def test_allocation_zero_torque_gives_collective() -> None:
    mix = mixer_matrix(AirframeConfig())
    np.testing.assert_allclose(allocate(np.zeros(3), 0.5, mix), 0.5)


def test_allocation_roll_raises_the_left_side_rotors() -> None:
    # Positive roll about FLU x (right-hand rule) lifts the left side: the rotors at y > 0 must speed up.
    cfg = AirframeConfig()
    u = allocate(np.array([0.1, 0.0, 0.0]), 0.5, mixer_matrix(cfg))
    left = cfg.rotor_positions_flu_m()[:, 1] > 0
    assert np.all(u[left] > 0.5) and np.all(u[~left] < 0.5)


def test_allocation_yaw_speeds_up_clockwise_rotors() -> None:
    # CW rotors push the body CCW (positive yaw about FLU z).
    cfg = AirframeConfig()
    u = allocate(np.array([0.0, 0.0, 0.1]), 0.5, mixer_matrix(cfg))
    cw = ~np.array(cfg.rotor_spin_ccw())
    assert np.all(u[cw] > 0.5) and np.all(u[~cw] < 0.5)


def test_allocation_at_full_thrust_keeps_roll_authority() -> None:
    mix = mixer_matrix(AirframeConfig())
    u = allocate(np.array([0.2, 0.0, 0.0]), 1.0, mix)
    assert np.all((u >= 0.0) & (u <= 1.0))
    # Airmode off: thrust is reduced so the full roll differential survives.
    unconstrained = mix[:, 0] * 0.2
    np.testing.assert_allclose(u - u.mean(), unconstrained - unconstrained.mean(), atol=1e-9)


def _limits(tilt_max_rad: float) -> np.ndarray:
    return PositionLimits(
        vel_xy_max_m_s=12.0,
        vel_up_max_m_s=3.0,
        vel_down_max_m_s=1.5,
        hover_thrust_norm=0.5,
        thrust_min_norm=0.12,
        thrust_max_norm=1.0,
        tilt_max_rad=tilt_max_rad,
    ).as_array()


def test_position_law_at_rest_on_setpoint_hovers_level() -> None:
    limits = _limits(tilt_max_rad=math.radians(45))
    gains = PositionGains(
        xy=AxisGroupPositionGains(pos_p=0.95, vel_p=1.8, vel_i=0.4, vel_d=0.2),
        z=AxisGroupPositionGains(pos_p=1.0, vel_p=4.0, vel_i=2.0, vel_d=0.0),
    ).as_array()
    body_z, thrust = position_law(
        np.array([1.0, 2.0, 3.0]),
        np.zeros(3),
        np.array([1.0, 2.0, 3.0]),
        np.full(3, np.nan),
        np.full(3, np.nan),
        np.zeros(3),
        np.zeros(3),
        gains,
        limits,
        0.004,
        False,
    )
    np.testing.assert_allclose(body_z, [0.0, 0.0, 1.0], atol=1e-12)
    assert thrust == pytest.approx(0.5)


def test_position_law_limits_tilt() -> None:
    limits = _limits(tilt_max_rad=math.radians(30))
    gains = PositionGains(
        xy=AxisGroupPositionGains(pos_p=0.95, vel_p=1.8, vel_i=0.4, vel_d=0.2),
        z=AxisGroupPositionGains(pos_p=1.0, vel_p=4.0, vel_i=2.0, vel_d=0.0),
    ).as_array()
    body_z, _ = position_law(
        np.zeros(3),
        np.zeros(3),
        np.array([100.0, 0.0, 0.0]),
        np.full(3, np.nan),
        np.full(3, np.nan),
        np.zeros(3),
        np.zeros(3),
        gains,
        limits,
        0.004,
        False,
    )
    assert math.degrees(math.acos(body_z[2])) == pytest.approx(30.0, abs=1e-6)
    assert body_z[0] > 0 and abs(body_z[1]) < 1e-12


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5, math.pi])
def test_attitude_from_thrust_dir_has_that_axis_and_heading(yaw: float) -> None:
    body_z = np.array([0.2, -0.1, 1.0])
    body_z /= np.linalg.norm(body_z)
    q = attitude_from_thrust_dir(body_z, yaw)
    w, x, y, z = q
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(rot[:, 2], body_z, atol=1e-9)
    forward = rot[:, 0]
    # The forward axis lies in the vertical plane of the heading.
    assert math.atan2(forward[1], forward[0]) == pytest.approx(
        math.atan2(math.sin(yaw), math.cos(yaw)), abs=1e-9
    )


def test_gains_are_read_from_the_px4_parameters_they_are_named_after() -> None:
    params = Params()
    ctrl = MulticopterController(AirframeConfig(), params)
    assert ctrl.attitude_gains.yaw_p == params["MC_YAW_P"]
    assert ctrl.rate_gains.pitch.d == params["MC_PITCHRATE_D"]
    assert ctrl.rate_gains.yaw.i == params["MC_YAWRATE_I"]
    assert ctrl.position_gains.xy.vel_d == params["MPC_XY_VEL_D_ACC"]
    assert ctrl.position_gains.z.pos_p == params["MPC_Z_P"]
    assert ctrl.position_limits.vel_down_max_m_s == params["MPC_Z_VEL_MAX_DN"]
    assert ctrl.position_limits.tilt_max_rad == pytest.approx(math.radians(params["MPC_TILTMAX_AIR"]))


def test_a_position_gain_reaches_its_axis_group_only() -> None:
    # GIVEN a horizontal position error and a vertical one WHEN only the vertical P gain is zero THEN the
    # vertical error commands no climb while the horizontal one still tilts: the rows are not swapped.
    base = AxisGroupPositionGains(pos_p=1.0, vel_p=2.0, vel_i=0.0, vel_d=0.0)
    gains = PositionGains(xy=base, z=base._replace(pos_p=0.0)).as_array()
    body_z, thrust = position_law(
        np.zeros(3),
        np.zeros(3),
        np.array([1.0, 0.0, 1.0]),
        np.full(3, np.nan),
        np.full(3, np.nan),
        np.zeros(3),
        np.zeros(3),
        gains,
        _limits(tilt_max_rad=math.radians(45)),
        0.004,
        False,
    )
    assert body_z[0] > 0.1
    assert thrust == pytest.approx(0.5 / body_z[2])
