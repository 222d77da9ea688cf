"""Frame conversions: expectations come from the axis definitions (ENU, NED, FLU, FRD), not from the code."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from onboard import frames

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vectors = st.tuples(finite, finite, finite).map(np.array)
angles = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False)
unit_quats = (
    st.tuples(*(st.floats(-1, 1, allow_nan=False) for _ in range(4)))
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: q / np.linalg.norm(q))
)

EAST_ENU = np.array([1.0, 0.0, 0.0])
NORTH_ENU = np.array([0.0, 1.0, 0.0])
UP_ENU = np.array([0.0, 0.0, 1.0])
FORWARD = np.array([1.0, 0.0, 0.0])


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def rodrigues(axis: np.ndarray, angle: float, v: np.ndarray) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    return v * math.cos(angle) + np.cross(k, v) * math.sin(angle) + k * np.dot(k, v) * (1 - math.cos(angle))


def same_rotation(q1: np.ndarray, q2: np.ndarray) -> bool:
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < 1e-9


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


# --- vectors ------------------------------------------------------------------------------------------------


def test_enu_ned_axes() -> None:
    # East is NED's y, north is NED's x, up is NED's -z.
    np.testing.assert_array_equal(frames.enu_to_ned(EAST_ENU), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(frames.enu_to_ned(NORTH_ENU), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(frames.enu_to_ned(UP_ENU), [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(frames.ned_to_enu([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])  # down


def test_flu_frd_axes() -> None:
    np.testing.assert_array_equal(frames.flu_to_frd([1.0, 0.0, 0.0]), [1.0, 0.0, 0.0])  # forward stays
    np.testing.assert_array_equal(frames.flu_to_frd([0.0, 1.0, 0.0]), [0.0, -1.0, 0.0])  # left = -right
    np.testing.assert_array_equal(frames.frd_to_flu([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])  # down = -up


@given(vectors)
def test_vector_round_trips(v: np.ndarray) -> None:
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)


def test_wrong_shape_is_refused() -> None:
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        frames.enu_to_ned([1.0, 2.0])


# --- quaternion helpers -------------------------------------------------------------------------------------


@given(vectors, st.floats(-10, 10, allow_nan=False), vectors.filter(lambda a: np.linalg.norm(a) > 1e-3))
def test_rotate_matches_rodrigues(v: np.ndarray, angle: float, axis: np.ndarray) -> None:
    q = axis_angle_quat(axis, angle)
    np.testing.assert_allclose(
        frames.quat_rotate(q, v), rodrigues(axis, angle, v), atol=1e-9 * (1 + np.abs(v).max())
    )


@given(unit_quats, unit_quats, vectors)
def test_multiply_composes_rotations(q1: np.ndarray, q2: np.ndarray, v: np.ndarray) -> None:
    lhs = frames.quat_rotate(frames.quat_multiply(q1, q2), v)
    rhs = frames.quat_rotate(q1, frames.quat_rotate(q2, v))
    np.testing.assert_allclose(lhs, rhs, atol=1e-9 * (1 + np.abs(v).max()))


@given(unit_quats, vectors)
def test_conjugate_inverts(q: np.ndarray, v: np.ndarray) -> None:
    back = frames.quat_rotate(frames.quat_conjugate(q), frames.quat_rotate(q, v))
    np.testing.assert_allclose(back, v, atol=1e-9 * (1 + np.abs(v).max()))


@given(unit_quats)
def test_rotation_matrix_round_trip(q: np.ndarray) -> None:
    r = frames.quat_to_rotation_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    q_back = frames.quat_from_rotation_matrix(r)
    assert q_back[0] >= 0.0
    assert same_rotation(q_back, q)


@given(angles)
def test_yaw_round_trip(yaw: float) -> None:
    assert angle_diff(frames.quat_to_yaw(frames.quat_from_yaw(yaw)), yaw) < 1e-9


@given(angles, st.floats(-1.4, 1.4), st.floats(-1.4, 1.4))
def test_yaw_extraction_ignores_roll_and_pitch(yaw: float, pitch: float, roll: float) -> None:
    # Z-Y-X: yaw about world z, then pitch about the new y, then roll about the new x.
    q = frames.quat_multiply(
        frames.quat_from_yaw(yaw),
        frames.quat_multiply(
            axis_angle_quat(np.array([0, 1.0, 0]), pitch), axis_angle_quat(np.array([1.0, 0, 0]), roll)
        ),
    )
    assert angle_diff(frames.quat_to_yaw(q), yaw) < 1e-9


def test_tilt() -> None:
    assert frames.quat_tilt_rad(frames.quat_from_yaw(2.0)) == pytest.approx(0.0, abs=1e-12)
    q = axis_angle_quat(np.array([1.0, 1.0, 0.0]), 0.3)
    assert frames.quat_tilt_rad(q) == pytest.approx(0.3)


def test_normalize_refuses_zero() -> None:
    with pytest.raises(ValueError, match="cannot normalize"):
        frames.quat_normalize([0.0, 0.0, 0.0, 0.0])


# --- yaw conventions ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("yaw_enu_deg", "heading_ned_deg"),
    [(0.0, 90.0), (90.0, 0.0), (180.0, -90.0), (-90.0, -180.0), (45.0, 45.0), (135.0, -45.0)],
)
def test_yaw_enu_to_ned_known_headings(yaw_enu_deg: float, heading_ned_deg: float) -> None:
    # ENU yaw 0 faces east = NED heading 90; ENU yaw 90 faces north = NED heading 0; west = heading 270 = -90.
    got = math.degrees(frames.yaw_enu_to_ned(math.radians(yaw_enu_deg)))
    assert angle_diff(math.radians(got), math.radians(heading_ned_deg)) < 1e-12
    back = frames.yaw_ned_to_enu(math.radians(heading_ned_deg))
    assert angle_diff(back, math.radians(yaw_enu_deg)) < 1e-12


@given(angles)
def test_wrap_pi_range(a: float) -> None:
    w = frames.wrap_pi(a)
    assert -math.pi <= w < math.pi
    assert angle_diff(w, a) < 1e-9


def test_yaw_rate_sign() -> None:
    # Turning left (counter-clockwise from above) increases ENU yaw and decreases the NED heading.
    dt, rate_enu = 0.01, 0.7
    yaw0 = 0.3
    heading_rate = (frames.yaw_enu_to_ned(yaw0 + rate_enu * dt) - frames.yaw_enu_to_ned(yaw0)) / dt
    assert frames.yaw_rate_enu_to_ned(rate_enu) == pytest.approx(heading_rate)


# --- attitudes across the boundary --------------------------------------------------------------------------


def test_enu_yaw_90_faces_north() -> None:
    q_enu = frames.quat_from_yaw(math.pi / 2)
    np.testing.assert_allclose(frames.quat_rotate(q_enu, FORWARD), NORTH_ENU, atol=1e-12)
    q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
    # Facing north, level, is the NED/FRD identity.
    assert same_rotation(q_ned, np.array([1.0, 0.0, 0.0, 0.0]))


def test_ned_identity_is_level_facing_north() -> None:
    q_enu = frames.quat_ned_frd_to_enu_flu([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(frames.quat_rotate(q_enu, FORWARD), NORTH_ENU, atol=1e-12)  # forward -> north
    np.testing.assert_allclose(frames.quat_rotate(q_enu, [0, 1.0, 0]), -EAST_ENU, atol=1e-12)  # left -> west
    np.testing.assert_allclose(frames.quat_rotate(q_enu, [0, 0, 1.0]), UP_ENU, atol=1e-12)  # up -> up


def test_ned_heading_90_faces_east() -> None:
    # MAVLink q for heading 90 deg (about down): half-angle quaternion about z.
    q_ned = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    q_enu = frames.quat_ned_frd_to_enu_flu(q_ned)
    np.testing.assert_allclose(frames.quat_rotate(q_enu, FORWARD), EAST_ENU, atol=1e-12)
    assert frames.quat_to_yaw(q_enu) == pytest.approx(0.0, abs=1e-12)


@given(unit_quats, vectors)
def test_attitude_conversion_maps_body_vectors_consistently(q_enu: np.ndarray, v_flu: np.ndarray) -> None:
    # The defining property: rotating a body vector and converting frames commute.
    q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
    lhs = frames.quat_rotate(q_ned, frames.flu_to_frd(v_flu))
    rhs = frames.enu_to_ned(frames.quat_rotate(q_enu, v_flu))
    np.testing.assert_allclose(lhs, rhs, atol=1e-9 * (1 + np.abs(v_flu).max()))
    assert np.linalg.norm(q_ned) == pytest.approx(1.0)


@given(unit_quats)
def test_attitude_round_trip(q_enu: np.ndarray) -> None:
    back = frames.quat_ned_frd_to_enu_flu(frames.quat_enu_flu_to_ned_frd(q_enu))
    assert same_rotation(back, q_enu)


@given(angles)
def test_yaw_of_converted_attitude_is_converted_yaw(yaw_enu: float) -> None:
    q_ned = frames.quat_enu_flu_to_ned_frd(frames.quat_from_yaw(yaw_enu))
    assert angle_diff(frames.quat_to_yaw(q_ned), frames.yaw_enu_to_ned(yaw_enu)) < 1e-9


def test_tilt_is_frame_independent() -> None:
    q_enu = axis_angle_quat(np.array([0.3, -1.0, 0.0]), 0.4)
    assert frames.quat_tilt_rad(frames.quat_enu_flu_to_ned_frd(q_enu)) == pytest.approx(0.4)
