"""Acceleration -> attitude + normalized thrust (thesis 4.4.1, eq. 4.2b), and the SET_ATTITUDE_TARGET fields.

From eq. 4.2b, ``m dv/dt = m g e3 - F R e3``: a multicopter can only accelerate along its body z axis plus
gravity. In ENU, with body z (FLU) pointing up through the rotors, the specific thrust needed for a world
acceleration ``a`` is

    f = a + g * e_z_up                         (m/s^2, ENU)

so the desired body z axis is ``f / |f|`` and the collective thrust is ``|f|``. Normalized thrust is linear in
``|f|`` with ``hover_thrust_norm`` (PX4 ``MPC_THR_HOVER``) producing exactly g: ``thrust_norm = |f| / g *
hover_thrust_norm``. That linear map is the one the autopilot (and its simulator) assumes.

The raw law is made safe as PX4's multicopter position controller does it:

1. Tilt: the body z axis is tilted at most ``max_tilt_rad`` from vertical, keeping the horizontal direction of
   the request (PX4 ``ControlMath::limitTilt``). A request that points below the horizon (more than g down
   with a horizontal part) therefore gives the maximum tilt in the requested horizontal direction, never an
   inverted vehicle. A request straight down has no horizontal direction and gives a level attitude (PX4
   would pick +x there; level is the safer choice in a confined space).
2. Vertical priority: once the axis is tilt-limited, the collective thrust is chosen so that the *vertical*
   component still matches the request, ``|f_used| = f_z / cos(tilt)``, and the horizontal part is what is
   left (as ``PositionControl::_accelerationControl``). Altitude errors are what hit floors and ceilings
   first.
3. Thrust saturation, still vertical first: above ``thrust_max_norm`` the tilt is reduced until the maximum
   thrust holds the requested vertical component (and the vehicle is levelled if even that is not enough);
   below ``thrust_min_norm`` (free fall and downward requests) thrust is clamped to the minimum and the
   attitude kept. Any active limit sets ``saturated``.
4. Non-finite input never propagates: a level hover at the commanded yaw (or yaw 0 if the yaw itself is not
   finite), flagged ``valid=False`` so that the caller can report it and brake.

Yaw: the attitude's Z-Y-X yaw equals the yaw setpoint exactly (body x is chosen perpendicular to the
horizontal "yaw left" axis, PX4 ``ControlMath::bodyzToAttitude``), so a heading held by the caller stays held
however the vehicle tilts.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from onboard import frames

FloatArray = npt.NDArray[np.float64]

# SET_ATTITUDE_TARGET type_mask bits (MAVLink common.xml ATTITUDE_TARGET_TYPEMASK).
TYPEMASK_IGNORE_ROLL_RATE = 1
TYPEMASK_IGNORE_PITCH_RATE = 2
TYPEMASK_IGNORE_YAW_RATE = 4
TYPEMASK_THRUST_BODY_SET = 32
TYPEMASK_IGNORE_THROTTLE = 64
TYPEMASK_IGNORE_ATTITUDE = 128

# Below this specific thrust (m/s^2) the requested direction is numerically meaningless (free fall).
_MIN_DIRECTION_M_S2 = 1e-6
# Below this horizontal magnitude (m/s^2) a tilt-limited request has no usable horizontal direction.
_MIN_HORIZONTAL_M_S2 = 1e-9


class YawMode(enum.Enum):
    """How the yaw setpoint is chosen."""

    HOLD = "hold"
    """Use the given yaw (the caller holds the heading it had on entering offboard). The default: the LiDAR
    sees 360 deg horizontally and the TSDF is world-aligned, so turning gains nothing and costs control."""

    FACE_ACCELERATION = "face_acceleration"
    """Face the horizontal acceleration when it exceeds ``face_min_horizontal_m_s2``, else the given yaw."""


@dataclass(frozen=True)
class AttitudeParams:
    """Parameters of the acceleration -> attitude conversion.

    Attributes:
        gravity_m_s2: gravitational acceleration.
        hover_thrust_norm: normalized thrust that hovers (PX4 ``MPC_THR_HOVER``), in (0, 1).
        max_tilt_rad: largest angle between body z and vertical, in (0, pi/2).
        thrust_min_norm: lowest normalized thrust commanded (keeps the motors spinning and the attitude
            controllable; PX4 ``MPC_THR_MIN`` is 0.12).
        thrust_max_norm: highest normalized thrust commanded, at most 1.
        yaw_mode: how the yaw setpoint is chosen.
        face_min_horizontal_m_s2: horizontal acceleration above which ``FACE_ACCELERATION`` turns.
    """

    gravity_m_s2: float = 9.80665
    hover_thrust_norm: float = 0.5
    max_tilt_rad: float = math.radians(35.0)
    thrust_min_norm: float = 0.05
    thrust_max_norm: float = 1.0
    yaw_mode: YawMode = YawMode.HOLD
    face_min_horizontal_m_s2: float = 0.5

    def __post_init__(self) -> None:
        """Validates the parameters so a bad configuration fails at start-up, not in flight."""
        checks: list[tuple[bool, str]] = [
            (math.isfinite(self.gravity_m_s2) and self.gravity_m_s2 > 0.0, "gravity_m_s2 must be > 0"),
            (0.0 < self.hover_thrust_norm < 1.0, "hover_thrust_norm must be in (0, 1)"),
            (0.0 < self.max_tilt_rad < 0.5 * math.pi, "max_tilt_rad must be in (0, pi/2)"),
            (
                0.0 <= self.thrust_min_norm <= self.hover_thrust_norm <= self.thrust_max_norm <= 1.0,
                "thrusts must satisfy 0 <= thrust_min_norm <= hover_thrust_norm <= thrust_max_norm <= 1",
            ),
            (isinstance(self.yaw_mode, YawMode), "yaw_mode must be a YawMode"),
            (
                math.isfinite(self.face_min_horizontal_m_s2) and self.face_min_horizontal_m_s2 >= 0.0,
                "face_min_horizontal_m_s2 must be >= 0",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"AttitudeParams: {message} (got {self})")

    def thrust_norm_from_specific(self, specific_thrust_m_s2: float) -> float:
        """Maps a specific thrust (m/s^2) to normalized thrust, linear with hover at g."""
        return specific_thrust_m_s2 / self.gravity_m_s2 * self.hover_thrust_norm

    def specific_from_thrust_norm(self, thrust_norm: float) -> float:
        """Maps normalized thrust back to specific thrust (m/s^2)."""
        return thrust_norm / self.hover_thrust_norm * self.gravity_m_s2


@dataclass(frozen=True)
class AttitudeCommand:
    """An attitude setpoint in project frames.

    Attributes:
        quat_enu_flu: (w, x, y, z) unit quaternion rotating FLU body vectors into ENU; absolute yaw.
        thrust_norm: collective thrust normalized to [0, 1]; ``hover_thrust_norm`` hovers.
        yaw_rate_enu_rad_s: yaw-rate feed-forward about ENU up (0 = none).
        saturated: a tilt or thrust limit changed the request; the vehicle will not achieve it exactly.
        valid: False when the input was not finite and this is the fallback level hover.
    """

    quat_enu_flu: FloatArray
    thrust_norm: float
    yaw_rate_enu_rad_s: float
    saturated: bool
    valid: bool


def _norm(values: tuple[float, ...]) -> float:
    """Euclidean norm, computed exactly as ``np.linalg.norm`` computes it (the square root of a BLAS dot)."""
    arr = np.array(values)
    return math.sqrt(float(arr.dot(arr)))


def _cross(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """``np.cross`` of two 3-vectors, term for term."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _attitude_from_body_z(body_z_enu: tuple[float, float, float], yaw_enu_rad: float) -> FloatArray:
    """Returns q_enu_flu whose body z is ``body_z_enu`` and whose Z-Y-X yaw is ``yaw_enu_rad``.

    Body x is taken perpendicular to the horizontal axis that points to the left of the heading, so the body x
    axis projects onto the heading direction exactly (its yaw is the setpoint) for any tilt below 90 deg.

    Runs at the control rate in flight and in every training tick: the arithmetic is that of
    ``np.cross`` and ``frames.quat_from_rotation_matrix`` written out on floats (the same IEEE operations in
    the same order, so the same bits), without their small-array overhead.
    """
    y_heading_enu = (-math.sin(yaw_enu_rad), math.cos(yaw_enu_rad), 0.0)
    x_body = _cross(y_heading_enu, body_z_enu)
    # The body z never gets within (90 deg - max_tilt) of the horizontal y_heading, so this norm is bounded
    # away from zero by cos(max_tilt).
    n = _norm(x_body)
    x_body = (x_body[0] / n, x_body[1] / n, x_body[2] / n)
    y_body = _cross(body_z_enu, x_body)
    # The rotation matrix's columns are (x_body, y_body, body_z): m[i][j] is row i of column j.
    m00, m10, m20 = x_body
    m01, m11, m21 = y_body
    m02, m12, m22 = body_z_enu
    trace = m00 + m11 + m22
    if trace > max(m00, m11, m22):
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    quat = np.array(q) / _norm(q)
    return -quat if quat[0] < 0.0 else quat


def _hover_fallback(yaw_enu_rad: float, params: AttitudeParams) -> AttitudeCommand:
    yaw = yaw_enu_rad if math.isfinite(yaw_enu_rad) else 0.0
    return AttitudeCommand(
        quat_enu_flu=frames.quat_from_yaw(frames.wrap_pi(yaw)),
        thrust_norm=params.hover_thrust_norm,
        yaw_rate_enu_rad_s=0.0,
        saturated=False,
        valid=False,
    )


def _yaw_setpoint(accel_enu_m_s2: FloatArray, yaw_enu_rad: float, params: AttitudeParams) -> float:
    if params.yaw_mode is YawMode.FACE_ACCELERATION:
        horizontal = math.hypot(accel_enu_m_s2[0], accel_enu_m_s2[1])
        if horizontal > params.face_min_horizontal_m_s2:
            return math.atan2(accel_enu_m_s2[1], accel_enu_m_s2[0])
    return frames.wrap_pi(yaw_enu_rad)


def accel_to_attitude(
    accel_enu_m_s2: npt.ArrayLike, yaw_enu_rad: float, params: AttitudeParams
) -> AttitudeCommand:
    """Converts a desired world acceleration into an attitude quaternion and normalized thrust.

    Pure function: no state, no I/O; the same call gives the same answer in training and in flight.

    Args:
        accel_enu_m_s2: (3,) desired acceleration of the vehicle in ENU, m/s^2 (gravity not included: zero
            means hover).
        yaw_enu_rad: yaw setpoint in ENU (from east, counter-clockwise); with ``YawMode.HOLD`` it is used as
            given (wrapped to [-pi, pi)).
        params: conversion parameters.

    Returns:
        The attitude command. Never contains NaN; ``valid`` is False if the input was not finite.
    """
    accel = np.asarray(accel_enu_m_s2, dtype=np.float64).reshape(-1)
    if accel.shape != (3,) or not bool(np.all(np.isfinite(accel))) or not math.isfinite(yaw_enu_rad):
        return _hover_fallback(yaw_enu_rad, params)

    g = params.gravity_m_s2
    yaw = _yaw_setpoint(accel, yaw_enu_rad, params)
    ax, ay, az = accel.tolist()
    # f_req = accel + (0, 0, g), on floats (see _attitude_from_body_z).
    f0, f1, f2 = ax + 0.0, ay + 0.0, az + g
    f_min = params.specific_from_thrust_norm(params.thrust_min_norm)
    f_max = params.specific_from_thrust_norm(params.thrust_max_norm)
    cos_max_tilt = math.cos(params.max_tilt_rad)
    saturated = False

    f_norm = _norm((f0, f1, f2))
    h_norm = _norm((f0, f1))
    # Free fall has no thrust direction: stay level, so the attitude is right once thrust is wanted again.
    body_z = (0.0, 0.0, 1.0) if f_norm < _MIN_DIRECTION_M_S2 else (f0 / f_norm, f1 / f_norm, f2 / f_norm)

    if body_z[2] < cos_max_tilt:
        saturated = True
        if h_norm < _MIN_HORIZONTAL_M_S2:
            body_z = (0.0, 0.0, 1.0)
        else:
            sin_max_tilt = math.sin(params.max_tilt_rad)
            body_z = (sin_max_tilt * (f0 / h_norm), sin_max_tilt * (f1 / h_norm), cos_max_tilt)
        # Vertical priority: keep the requested vertical specific thrust along the tilted axis. A non-positive
        # vertical request cannot be met with rotor thrust at all and ends at the minimum below.
        specific_thrust = max(f2, 0.0) / body_z[2]
    else:
        specific_thrust = f_norm

    if specific_thrust > f_max:
        saturated = True
        if f2 >= f_max:
            # Even all thrust straight up cannot hold the vertical request: level, full thrust.
            body_z = (0.0, 0.0, 1.0)
        else:
            # Tilt only as far as maximum thrust still holds the requested vertical component.
            cos_tilt = f2 / f_max
            sin_tilt = math.sqrt(max(0.0, 1.0 - cos_tilt * cos_tilt))
            h = max(_norm(body_z[:2]), 1e-12)
            body_z = (sin_tilt * (body_z[0] / h), sin_tilt * (body_z[1] / h), cos_tilt)
        specific_thrust = f_max
    elif specific_thrust < f_min:
        saturated = True
        specific_thrust = f_min

    n = _norm(body_z)
    body_z = (body_z[0] / n, body_z[1] / n, body_z[2] / n)
    return AttitudeCommand(
        quat_enu_flu=_attitude_from_body_z(body_z, yaw),
        thrust_norm=float(
            min(
                params.thrust_max_norm,
                max(params.thrust_min_norm, params.thrust_norm_from_specific(specific_thrust)),
            )
        ),
        yaw_rate_enu_rad_s=0.0,
        saturated=saturated,
        valid=True,
    )


def attitude_command_to_mavlink(
    cmd: AttitudeCommand,
) -> tuple[tuple[float, float, float, float], float, float, int]:
    """Returns the SET_ATTITUDE_TARGET fields for an attitude command.

    Roll and pitch rates are always ignored (the attitude is absolute). The yaw rate is sent as PX4's
    yaw-rate feed-forward (``yaw_sp_move_rate``, about NED down) when it is non-zero; when it is zero the yaw
    rate is ignored as well (type_mask 7, what MAVSDK's ``set_attitude`` sends), which PX4 treats the same as
    a zero feed-forward. Thrust goes in the collective ``thrust`` field (bit 32 THRUST_BODY_SET is not used).

    Args:
        cmd: the command in project frames.

    Returns:
        ``(q_ned_frd, thrust, body_yaw_rate_rad_s, type_mask)`` with q as a (w, x, y, z) tuple of floats.
    """
    q = frames.quat_enu_flu_to_ned_frd(cmd.quat_enu_flu)
    yaw_rate_ned_rad_s = frames.yaw_rate_enu_to_ned(cmd.yaw_rate_enu_rad_s)
    type_mask = TYPEMASK_IGNORE_ROLL_RATE | TYPEMASK_IGNORE_PITCH_RATE
    if yaw_rate_ned_rad_s == 0.0 or not math.isfinite(yaw_rate_ned_rad_s):
        type_mask |= TYPEMASK_IGNORE_YAW_RATE
        yaw_rate_ned_rad_s = 0.0
    q_tuple = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
    return q_tuple, float(cmd.thrust_norm), float(yaw_rate_ned_rad_s), type_mask
