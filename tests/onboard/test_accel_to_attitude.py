"""Acceleration -> attitude/thrust: expectations from the point-mass thrust model, eq. 4.2b.

The realised specific thrust of a command is ``thrust_norm / hover_thrust_norm * g`` along the body z axis;
the realised acceleration is that minus g up. Most tests check the realised acceleration against the request.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from onboard import frames
from onboard.control import (
    AttitudeCommand,
    AttitudeParams,
    YawMode,
    accel_to_attitude,
    attitude_command_to_mavlink,
)

G = 9.80665
P = AttitudeParams(gravity_m_s2=G, hover_thrust_norm=0.5, max_tilt_rad=math.radians(35.0))
UP = np.array([0.0, 0.0, 1.0])


def body_z(cmd: AttitudeCommand) -> np.ndarray:
    return frames.quat_rotate(cmd.quat_enu_flu, UP)


def body_x(cmd: AttitudeCommand) -> np.ndarray:
    return frames.quat_rotate(cmd.quat_enu_flu, [1.0, 0.0, 0.0])


def tilt_deg(cmd: AttitudeCommand) -> float:
    return math.degrees(math.acos(np.clip(body_z(cmd)[2], -1.0, 1.0)))


def realised_accel(cmd: AttitudeCommand, params: AttitudeParams = P) -> np.ndarray:
    specific = cmd.thrust_norm / params.hover_thrust_norm * params.gravity_m_s2
    return specific * body_z(cmd) - np.array([0.0, 0.0, params.gravity_m_s2])


def yaw_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def test_zero_accel_hovers_level() -> None:
    cmd = accel_to_attitude([0.0, 0.0, 0.0], 0.7, P)
    assert cmd.valid and not cmd.saturated
    assert cmd.thrust_norm == pytest.approx(0.5)
    np.testing.assert_allclose(body_z(cmd), UP, atol=1e-12)
    assert yaw_diff(frames.quat_to_yaw(cmd.quat_enu_flu), 0.7) < 1e-12
    assert cmd.yaw_rate_enu_rad_s == 0.0


def test_vertical_accel_scales_thrust_linearly() -> None:
    # thrust_norm = |a + g| / g * hover: half a g up needs 1.5 x hover thrust.
    cmd = accel_to_attitude([0.0, 0.0, 0.5 * G], 0.0, P)
    assert cmd.thrust_norm == pytest.approx(0.75)
    np.testing.assert_allclose(body_z(cmd), UP, atol=1e-12)
    assert not cmd.saturated


def test_lateral_accel_tilts_toward_it() -> None:
    # a_x = g tan(20 deg): body z leans 20 deg toward east; thrust grows by 1/cos(20 deg).
    a = np.array([G * math.tan(math.radians(20.0)), 0.0, 0.0])
    cmd = accel_to_attitude(a, 0.0, P)  # facing east
    assert tilt_deg(cmd) == pytest.approx(20.0)
    np.testing.assert_allclose(
        body_z(cmd), [math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))], atol=1e-12
    )
    assert cmd.thrust_norm == pytest.approx(0.5 / math.cos(math.radians(20.0)))
    # Facing the direction of travel, accelerating forward is nose down.
    assert body_x(cmd)[2] < 0.0
    np.testing.assert_allclose(realised_accel(cmd), a, atol=1e-9)


def test_lateral_accel_to_the_left_rolls_left() -> None:
    # Facing east, accelerating north (to the left): body z leans north, so the left side (body y) goes down.
    cmd = accel_to_attitude([0.0, 2.0, 0.0], 0.0, P)
    assert body_z(cmd)[1] > 0.0
    assert frames.quat_rotate(cmd.quat_enu_flu, [0.0, 1.0, 0.0])[2] < 0.0


def test_huge_lateral_accel_is_tilt_limited_keeping_direction_and_altitude() -> None:
    a = np.array([60.0, -80.0, 0.0])
    cmd = accel_to_attitude(a, 0.0, P)
    assert cmd.valid and cmd.saturated
    assert tilt_deg(cmd) == pytest.approx(35.0)
    horiz = body_z(cmd)[:2]
    np.testing.assert_allclose(horiz / np.linalg.norm(horiz), [0.6, -0.8], atol=1e-12)
    # Vertical priority: the realised vertical acceleration is still the requested 0 (no height loss).
    assert realised_accel(cmd)[2] == pytest.approx(0.0, abs=1e-9)
    assert cmd.thrust_norm == pytest.approx(0.5 / math.cos(math.radians(35.0)))


def test_downward_beyond_g_with_lateral_is_max_tilt_min_thrust_never_inverted() -> None:
    cmd = accel_to_attitude([3.0, 4.0, -15.0], 0.0, P)
    assert cmd.valid and cmd.saturated
    assert body_z(cmd)[2] > 0.0  # rotors still point up
    assert tilt_deg(cmd) == pytest.approx(35.0)
    horiz = body_z(cmd)[:2]
    np.testing.assert_allclose(horiz / np.linalg.norm(horiz), [0.6, 0.8], atol=1e-12)
    assert cmd.thrust_norm == pytest.approx(P.thrust_min_norm)


def test_straight_down_beyond_g_is_level_min_thrust() -> None:
    cmd = accel_to_attitude([0.0, 0.0, -25.0], 1.0, P)
    assert cmd.saturated
    np.testing.assert_allclose(body_z(cmd), UP, atol=1e-12)
    assert cmd.thrust_norm == pytest.approx(P.thrust_min_norm)
    assert yaw_diff(frames.quat_to_yaw(cmd.quat_enu_flu), 1.0) < 1e-12


def test_free_fall_keeps_level_at_commanded_yaw_with_min_thrust() -> None:
    cmd = accel_to_attitude([0.0, 0.0, -G], -2.0, P)
    assert cmd.valid
    np.testing.assert_allclose(body_z(cmd), UP, atol=1e-12)
    assert yaw_diff(frames.quat_to_yaw(cmd.quat_enu_flu), -2.0) < 1e-12
    assert cmd.thrust_norm == pytest.approx(P.thrust_min_norm)
    assert cmd.saturated  # zero thrust was asked for; the minimum is given
    assert np.all(np.isfinite(cmd.quat_enu_flu))


def test_thrust_saturation_gives_vertical_priority() -> None:
    # Max thrust 1.0 = 2 g. Request: 8 m/s^2 east and 9 m/s^2 up -> |a + g| = 20.4 > 19.6; within tilt.
    a = np.array([8.0, 0.0, 9.0])
    cmd = accel_to_attitude(a, 0.0, P)
    assert cmd.saturated
    assert cmd.thrust_norm == pytest.approx(1.0)
    got = realised_accel(cmd)
    assert got[2] == pytest.approx(9.0)  # vertical kept
    assert 0.0 < got[0] < 8.0  # horizontal gives way, same direction
    assert got[1] == pytest.approx(0.0, abs=1e-12)
    # Exactly the horizontal that is left: sqrt(f_max^2 - f_z^2).
    assert got[0] == pytest.approx(math.sqrt((2 * G) ** 2 - (9.0 + G) ** 2))


def test_thrust_saturation_vertical_beyond_max_is_level_full_thrust() -> None:
    cmd = accel_to_attitude([5.0, 0.0, 1.5 * G], 0.0, P)
    assert cmd.saturated and cmd.thrust_norm == pytest.approx(1.0)
    np.testing.assert_allclose(body_z(cmd), UP, atol=1e-12)


def test_lower_max_thrust_is_respected() -> None:
    params = AttitudeParams(hover_thrust_norm=0.6, thrust_max_norm=0.8, thrust_min_norm=0.1)
    cmd = accel_to_attitude([0.0, 0.0, 10.0], 0.0, params)
    assert cmd.thrust_norm == pytest.approx(0.8) and cmd.saturated


@pytest.mark.parametrize("yaw", [math.pi - 1e-7, -math.pi + 1e-7, math.pi, -math.pi, 3 * math.pi - 1e-7])
def test_yaw_near_pi_faces_west(yaw: float) -> None:
    cmd = accel_to_attitude([1.0, 0.5, 0.0], yaw, P)
    fwd = body_x(cmd)
    heading = fwd[:2] / np.linalg.norm(fwd[:2])
    np.testing.assert_allclose(heading, [-1.0, 0.0], atol=1e-6)
    assert yaw_diff(frames.quat_to_yaw(cmd.quat_enu_flu), yaw) < 1e-9


def test_yaw_wrap_is_continuous_as_a_rotation() -> None:
    a = [0.5, -1.0, 0.3]
    q1 = accel_to_attitude(a, math.pi - 1e-6, P).quat_enu_flu
    q2 = accel_to_attitude(a, -math.pi + 1e-6, P).quat_enu_flu
    # q and -q are the same attitude; the rotation between the two setpoints is ~2e-6 rad.
    rotation_between = 2 * math.acos(min(1.0, abs(float(np.dot(q1, q2)))))
    assert rotation_between < 1e-5


@pytest.mark.parametrize(
    "accel",
    [[math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf], [1.0, 2.0], [math.nan] * 3],
)
def test_non_finite_input_gives_level_hover_flagged_invalid(accel: list[float]) -> None:
    cmd = accel_to_attitude(accel, 0.4, P)
    assert not cmd.valid
    assert cmd.thrust_norm == pytest.approx(P.hover_thrust_norm)
    np.testing.assert_allclose(body_z(cmd), UP, atol=1e-12)
    assert yaw_diff(frames.quat_to_yaw(cmd.quat_enu_flu), 0.4) < 1e-12
    assert np.all(np.isfinite(cmd.quat_enu_flu))


def test_non_finite_yaw_gives_level_hover_flagged_invalid() -> None:
    cmd = accel_to_attitude([1.0, 0.0, 0.0], math.nan, P)
    assert not cmd.valid
    assert np.all(np.isfinite(cmd.quat_enu_flu))
    np.testing.assert_allclose(body_z(cmd), UP, atol=1e-12)


def test_face_acceleration_mode() -> None:
    params = AttitudeParams(yaw_mode=YawMode.FACE_ACCELERATION, face_min_horizontal_m_s2=0.5)
    cmd = accel_to_attitude([0.0, 2.0, 0.0], 0.0, params)  # accelerating north
    assert yaw_diff(frames.quat_to_yaw(cmd.quat_enu_flu), math.pi / 2) < 1e-12
    small = accel_to_attitude([0.0, 0.1, 0.0], 0.3, params)  # below threshold: keep the given yaw
    assert yaw_diff(frames.quat_to_yaw(small.quat_enu_flu), 0.3) < 1e-12


@pytest.mark.parametrize(
    "kwargs",
    [
        {"hover_thrust_norm": 0.0},
        {"hover_thrust_norm": 1.0},
        {"max_tilt_rad": math.pi / 2},
        {"max_tilt_rad": 0.0},
        {"thrust_min_norm": 0.6},
        {"thrust_max_norm": 1.2},
        {"gravity_m_s2": -9.8},
    ],
)
def test_bad_params_fail_at_construction(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="AttitudeParams"):
        AttitudeParams(**kwargs)  # type: ignore[arg-type]


# --- properties ---------------------------------------------------------------------------------------------

accels = st.tuples(*(st.floats(-60, 60, allow_nan=False) for _ in range(3))).map(np.array)
yaws = st.floats(-10, 10, allow_nan=False)
params_st = st.builds(
    AttitudeParams,
    hover_thrust_norm=st.floats(0.2, 0.7),
    max_tilt_rad=st.floats(math.radians(10), math.radians(60)),
    thrust_min_norm=st.floats(0.0, 0.15),
    thrust_max_norm=st.floats(0.75, 1.0),
)


@given(accels, yaws, params_st)
def test_properties(a: np.ndarray, yaw: float, params: AttitudeParams) -> None:
    cmd = accel_to_attitude(a, yaw, params)
    assert cmd.valid
    q = cmd.quat_enu_flu
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    bz = body_z(cmd)
    assert math.acos(min(1.0, bz[2])) <= params.max_tilt_rad + 1e-9
    assert params.thrust_min_norm - 1e-12 <= cmd.thrust_norm <= params.thrust_max_norm + 1e-12
    assert yaw_diff(frames.quat_to_yaw(q), yaw) < 1e-9  # hold mode keeps the heading exactly

    f = a + np.array([0.0, 0.0, params.gravity_m_s2])
    f_h = np.linalg.norm(f[:2])
    if f_h > 1e-6 and np.linalg.norm(bz[:2]) > 1e-9:
        # Body z leans in the requested horizontal direction (parallel, never opposite).
        cross = f[0] * bz[1] - f[1] * bz[0]
        assert abs(cross) <= 1e-9 * f_h
        assert f[0] * bz[0] + f[1] * bz[1] > 0.0
    got = realised_accel(cmd, params)
    if not cmd.saturated:
        # No limit active: exactly what was asked (eq. 4.2: thrust along body z equals a + g).
        np.testing.assert_allclose(got, a, atol=1e-9 * (1 + np.abs(a).max()))
    f_min = params.thrust_min_norm / params.hover_thrust_norm * params.gravity_m_s2
    f_max = params.thrust_max_norm / params.hover_thrust_norm * params.gravity_m_s2
    if f_min / math.cos(params.max_tilt_rad) <= f[2] <= f_max:
        # Vertical priority whenever the vertical request is achievable at any allowed tilt.
        assert got[2] == pytest.approx(a[2], abs=1e-9 * (1 + abs(a[2])))


@given(accels, yaws)
def test_property_body_z_parallel_to_thrust_when_unlimited(a: np.ndarray, yaw: float) -> None:
    cmd = accel_to_attitude(a, yaw, P)
    if not cmd.saturated:
        f = a + np.array([0.0, 0.0, G])
        np.testing.assert_allclose(body_z(cmd), f / np.linalg.norm(f), atol=1e-9)


# --- MAVLink boundary ---------------------------------------------------------------------------------------


def test_mavlink_hover_facing_north_is_identity() -> None:
    cmd = accel_to_attitude([0.0, 0.0, 0.0], math.pi / 2, P)
    q, thrust, yaw_rate, mask = attitude_command_to_mavlink(cmd)
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    assert thrust == pytest.approx(0.5)
    assert yaw_rate == 0.0
    assert mask == 7  # ignore all body rates, as MAVSDK set_attitude
    assert all(isinstance(x, float) for x in q)


def test_mavlink_facing_east_is_heading_90() -> None:
    q, *_ = attitude_command_to_mavlink(accel_to_attitude([0.0, 0.0, 0.0], 0.0, P))
    s = math.sqrt(0.5)
    np.testing.assert_allclose(q, [s, 0.0, 0.0, s], atol=1e-12)


def test_mavlink_thrust_direction_in_ned() -> None:
    # Accelerating east: in NED/FRD the thrust (along body -z FRD) must point up (-z NED) and east (+y NED).
    cmd = accel_to_attitude([3.0, 0.0, 0.0], math.pi / 2, P)
    q, *_ = attitude_command_to_mavlink(cmd)
    thrust_dir_ned = frames.quat_rotate(np.array(q), [0.0, 0.0, -1.0])
    assert thrust_dir_ned[1] > 0.0 and thrust_dir_ned[2] < 0.0
    assert thrust_dir_ned[0] == pytest.approx(0.0, abs=1e-12)
    assert thrust_dir_ned[1] / -thrust_dir_ned[2] == pytest.approx(3.0 / G)


def test_mavlink_yaw_rate_feed_forward_flips_sign() -> None:
    cmd = AttitudeCommand(frames.quat_from_yaw(0.0), 0.5, 0.4, saturated=False, valid=True)
    _, _, yaw_rate, mask = attitude_command_to_mavlink(cmd)
    assert yaw_rate == pytest.approx(-0.4)  # left turn = negative rate about NED down
    assert mask == 3  # roll and pitch rates ignored, yaw rate used
