"""Frame conventions of the onboard runtime and its one ENU/FLU <-> NED/FRD boundary.

Inside the project the world frame is ENU (x east, y north, z up) and the body frame is FLU (x forward, y
left, z up). PX4 and MAVLink use NED (x north, y east, z down) and FRD (x forward, y right, z down). This
module is the only place in ``onboard/`` that converts between the two; everything else stays in ENU/FLU.

Quaternions are ``(w, x, y, z)`` numpy arrays of shape (4,). An attitude quaternion ``q_a_b`` rotates
body-frame vectors into the world frame: ``v_a = rotate(q_a_b, v_b)``. This is the Hamilton convention that
PX4 uses for "the rotation from NED to body FRD" (the frame rotation NED -> FRD equals the vector rotation
FRD -> NED), and ROS uses for an ENU orientation. Yaw in ENU is measured from east, counter-clockwise about
up; the NED heading is measured from north, clockwise about down.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Both axis swaps are proper rotations by pi, so they have exact quaternions (the frame change is a pure
# re-labelling of axes). ENU <-> NED: rotation by pi about the axis (1, 1, 0)/sqrt(2); it is its own inverse.
_SQRT1_2 = math.sqrt(0.5)
_Q_NED_ENU: FloatArray = np.array([0.0, _SQRT1_2, _SQRT1_2, 0.0])
# FLU <-> FRD: rotation by pi about the forward axis; its own inverse as well.
_Q_FLU_FRD: FloatArray = np.array([0.0, 1.0, 0.0, 0.0])


def _as_vec3(v: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    return arr


def _as_quat(q: npt.ArrayLike, name: str = "q") -> FloatArray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (4,):
        raise ValueError(f"{name} must be a (w, x, y, z) quaternion of shape (4,), got {arr.shape}")
    return arr


# ----------------------------------------------------------------------------------------------------
# Vectors
# ----------------------------------------------------------------------------------------------------


def enu_to_ned(v_enu: npt.ArrayLike) -> FloatArray:
    """Converts a world-frame vector from ENU to NED.

    Args:
        v_enu: (3,) vector, x east, y north, z up.

    Returns:
        (3,) vector, x north, y east, z down.
    """
    v = _as_vec3(v_enu, "v_enu")
    return np.array([v[1], v[0], -v[2]])


def ned_to_enu(v_ned: npt.ArrayLike) -> FloatArray:
    """Converts a world-frame vector from NED to ENU.

    Args:
        v_ned: (3,) vector, x north, y east, z down.

    Returns:
        (3,) vector, x east, y north, z up.
    """
    v = _as_vec3(v_ned, "v_ned")
    return np.array([v[1], v[0], -v[2]])


# PX4's CONSTANTS_RADIUS_OF_EARTH: the sphere its map projection (and the simulator's) uses.
EARTH_RADIUS_M = 6371000.0


def geodetic_to_ned(
    lat_deg: float,
    lon_deg: float,
    alt_amsl_m: float,
    origin_lat_deg: float,
    origin_lon_deg: float,
    origin_alt_amsl_m: float,
) -> FloatArray:
    """Position of a geodetic point in the local NED frame whose origin is a given geodetic point.

    The azimuthal equidistant projection on a sphere that PX4's ``MapProjection::project`` uses (the local
    frame of LOCAL_POSITION_NED, anchored at GPS_GLOBAL_ORIGIN); the vertical is the altitude difference.

    Args:
        lat_deg: latitude, degrees (WGS84).
        lon_deg: longitude, degrees.
        alt_amsl_m: altitude above mean sea level, m.
        origin_lat_deg: the local frame origin's latitude, degrees.
        origin_lon_deg: its longitude, degrees.
        origin_alt_amsl_m: its altitude above mean sea level, m.

    Returns:
        (3,) x north, y east, z down, metres.
    """
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    lat0, lon0 = math.radians(origin_lat_deg), math.radians(origin_lon_deg)
    cos_dlon = math.cos(lon - lon0)
    arg = min(1.0, max(-1.0, math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_dlon))
    c = math.acos(arg)
    # k -> 1 as the point nears the origin (c/sin c); the guard keeps the origin itself exact.
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_dlon) * EARTH_RADIUS_M
    east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
    return np.array([north, east, -(alt_amsl_m - origin_alt_amsl_m)])


def flu_to_frd(v_flu: npt.ArrayLike) -> FloatArray:
    """Converts a body-frame vector from FLU to FRD.

    Args:
        v_flu: (3,) vector, x forward, y left, z up.

    Returns:
        (3,) vector, x forward, y right, z down.
    """
    v = _as_vec3(v_flu, "v_flu")
    return np.array([v[0], -v[1], -v[2]])


def frd_to_flu(v_frd: npt.ArrayLike) -> FloatArray:
    """Converts a body-frame vector from FRD to FLU.

    Args:
        v_frd: (3,) vector, x forward, y right, z down.

    Returns:
        (3,) vector, x forward, y left, z up.
    """
    v = _as_vec3(v_frd, "v_frd")
    return np.array([v[0], -v[1], -v[2]])


# ----------------------------------------------------------------------------------------------------
# Angles
# ----------------------------------------------------------------------------------------------------


def wrap_pi(angle_rad: float) -> float:
    """Wraps an angle to [-pi, pi).

    Args:
        angle_rad: any finite angle in radians.

    Returns:
        The same direction as an angle in [-pi, pi).
    """
    wrapped = (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
    # Float modulo can round up to the divisor itself (e.g. for a tiny negative input): keep it half-open.
    return wrapped - 2.0 * math.pi if wrapped >= math.pi else wrapped


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Converts an ENU yaw (from east, counter-clockwise) to a NED heading (from north, clockwise).

    Args:
        yaw_enu_rad: yaw in radians, 0 = facing east, +pi/2 = facing north.

    Returns:
        Heading in radians in [-pi, pi), 0 = facing north, +pi/2 = facing east.
    """
    return wrap_pi(0.5 * math.pi - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Converts a NED heading (from north, clockwise) to an ENU yaw (from east, counter-clockwise).

    Args:
        yaw_ned_rad: heading in radians, 0 = facing north, +pi/2 = facing east.

    Returns:
        Yaw in radians in [-pi, pi), 0 = facing east, +pi/2 = facing north.
    """
    return wrap_pi(0.5 * math.pi - yaw_ned_rad)


def yaw_rate_enu_to_ned(yaw_rate_enu_rad_s: float) -> float:
    """Converts a yaw rate about ENU up to a yaw rate about NED down (the sign flips with the axis).

    Args:
        yaw_rate_enu_rad_s: rate about the up axis, positive counter-clockwise seen from above.

    Returns:
        Rate about the down axis, positive clockwise seen from above.
    """
    return -yaw_rate_enu_rad_s


# ----------------------------------------------------------------------------------------------------
# Quaternion helpers, (w, x, y, z), Hamilton product
# ----------------------------------------------------------------------------------------------------


def quat_multiply(q1: npt.ArrayLike, q2: npt.ArrayLike) -> FloatArray:
    """Returns the Hamilton product q1 * q2 (apply q2 first, then q1, when rotating vectors).

    Args:
        q1: (w, x, y, z) quaternion.
        q2: (w, x, y, z) quaternion.

    Returns:
        (4,) product quaternion.
    """
    w1, x1, y1, z1 = _as_quat(q1, "q1")
    w2, x2, y2, z2 = _as_quat(q2, "q2")
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conjugate(q: npt.ArrayLike) -> FloatArray:
    """Returns the conjugate (the inverse, for a unit quaternion).

    Args:
        q: (w, x, y, z) quaternion.

    Returns:
        (w, -x, -y, -z).
    """
    w, x, y, z = _as_quat(q)
    return np.array([w, -x, -y, -z])


def quat_normalize(q: npt.ArrayLike) -> FloatArray:
    """Returns q scaled to unit norm.

    Args:
        q: (w, x, y, z) quaternion with a finite, non-zero norm.

    Returns:
        (4,) unit quaternion.

    Raises:
        ValueError: if the norm is zero or not finite.
    """
    arr = _as_quat(q)
    norm = float(np.linalg.norm(arr))
    if not math.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"cannot normalize quaternion {arr.tolist()}")
    return arr / norm


def quat_canonical(q: npt.ArrayLike) -> FloatArray:
    """Returns q or -q (the same rotation), whichever has w >= 0.

    Args:
        q: (w, x, y, z) quaternion.

    Returns:
        (4,) quaternion with a non-negative scalar part.
    """
    arr = _as_quat(q)
    return -arr if arr[0] < 0.0 else arr.copy()


def quat_rotate(q: npt.ArrayLike, v: npt.ArrayLike) -> FloatArray:
    """Rotates a vector by a unit quaternion: q * (0, v) * conj(q).

    Args:
        q: (w, x, y, z) unit quaternion ``q_a_b``.
        v: (3,) vector in frame b.

    Returns:
        (3,) the vector expressed in frame a.
    """
    return quat_to_rotation_matrix(q) @ _as_vec3(v, "v")


def quat_to_rotation_matrix(q: npt.ArrayLike) -> FloatArray:
    """Returns the 3x3 rotation matrix R with R @ v_b = v_a for ``q = q_a_b``.

    Args:
        q: (w, x, y, z) unit quaternion.

    Returns:
        (3, 3) rotation matrix.
    """
    w, x, y, z = _as_quat(q)
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def quat_from_rotation_matrix(r: npt.ArrayLike) -> FloatArray:
    """Returns the unit quaternion (w >= 0) of a proper rotation matrix.

    Uses the largest-diagonal branch (Shepperd's method) so the square root never sees a tiny argument.

    Args:
        r: (3, 3) rotation matrix.

    Returns:
        (4,) unit quaternion with w >= 0.
    """
    m = np.asarray(r, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"rotation matrix must have shape (3, 3), got {m.shape}")
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > max(m[0, 0], m[1, 1], m[2, 2]):
        s = 2.0 * math.sqrt(1.0 + trace)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    return quat_canonical(quat_normalize(q))


def quat_from_yaw(yaw_rad: float) -> FloatArray:
    """Returns the level attitude rotated by ``yaw_rad`` about the world vertical axis.

    The sign convention is that of the frame pair: in ENU/FLU a positive yaw turns left (counter-clockwise
    seen from above); in NED/FRD a positive heading turns right.

    Args:
        yaw_rad: rotation about the world z axis in radians.

    Returns:
        (4,) unit quaternion (cos(yaw/2), 0, 0, sin(yaw/2)).
    """
    half = 0.5 * yaw_rad
    return np.array([math.cos(half), 0.0, 0.0, math.sin(half)])


def quat_to_yaw(q: npt.ArrayLike) -> float:
    """Returns the yaw (Z-Y-X Euler, about world z) of an attitude quaternion.

    This is the heading of the body x axis projected onto the horizontal plane, which is what PX4 treats as
    the yaw of an attitude setpoint. Undefined (any value) when the body x axis is vertical.

    Args:
        q: (w, x, y, z) unit quaternion ``q_world_body``.

    Returns:
        Yaw in radians in [-pi, pi].
    """
    w, x, y, z = _as_quat(q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_tilt_rad(q: npt.ArrayLike) -> float:
    """Returns the angle between the body z axis and the world z axis.

    Args:
        q: (w, x, y, z) unit quaternion ``q_world_body`` (any of the two frame pairs: the angle is the same).

    Returns:
        Tilt in radians in [0, pi].
    """
    _, x, y, _ = _as_quat(q)
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)
    return math.acos(min(1.0, max(-1.0, cos_tilt)))


# ----------------------------------------------------------------------------------------------------
# Attitude quaternions across the boundary
# ----------------------------------------------------------------------------------------------------


def quat_enu_flu_to_ned_frd(q_enu_flu: npt.ArrayLike) -> FloatArray:
    """Converts an attitude from ENU/FLU to NED/FRD.

    ``R_ned_frd = R_ned_enu @ R_enu_flu @ R_flu_frd``: re-express the body axes as FLU, rotate into ENU, then
    re-label the world axes as NED.

    Args:
        q_enu_flu: (w, x, y, z) unit quaternion rotating FLU body vectors into ENU.

    Returns:
        (4,) unit quaternion rotating FRD body vectors into NED (the MAVLink ``q``), with w >= 0.
    """
    q = quat_multiply(_Q_NED_ENU, quat_multiply(_as_quat(q_enu_flu, "q_enu_flu"), _Q_FLU_FRD))
    return quat_canonical(q)


def quat_ned_frd_to_enu_flu(q_ned_frd: npt.ArrayLike) -> FloatArray:
    """Converts an attitude from NED/FRD to ENU/FLU.

    Args:
        q_ned_frd: (w, x, y, z) unit quaternion rotating FRD body vectors into NED.

    Returns:
        (4,) unit quaternion rotating FLU body vectors into ENU, with w >= 0.
    """
    # Both axis swaps are self-inverse, so the inverse conversion uses the same two quaternions.
    q = quat_multiply(_Q_NED_ENU, quat_multiply(_as_quat(q_ned_frd, "q_ned_frd"), _Q_FLU_FRD))
    return quat_canonical(q)
