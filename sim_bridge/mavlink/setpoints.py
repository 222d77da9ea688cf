"""Offboard setpoints off the wire: SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED as PX4 reads them.

Reference: ``shared/reference/px4_mavlink.md`` sections 5.1 and 5.2. NED/FRD in, ENU/FLU out (``sim_bridge.frames``).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as M

from sim_bridge import frames
from sim_bridge.mavlink.wire import (
    ATT_IGNORE_ATTITUDE,
    ATT_IGNORE_PITCH_RATE,
    ATT_IGNORE_ROLL_RATE,
    ATT_IGNORE_THROTTLE,
    ATT_IGNORE_YAW_RATE,
    ATT_THRUST_BODY_SET,
    euler_ned_frd,
)
from sim_bridge.state import AttitudeSetpoint, BodyRateSetpoint, PositionSetpoint, Setpoint

INVALID = "invalid_setpoint"
"""Counter of setpoints refused for their numbers (non-finite where required, an unsupported frame)."""
IGNORED = "ignored_setpoint"
"""Counter of setpoints that ask for nothing PX4 would act on."""


def attitude_target_setpoint(msg: M.MAVLink_message) -> Setpoint | str:
    """Decodes SET_ATTITUDE_TARGET as PX4's mavlink receiver does (attitude, or roll+pitch body rates).

    Returns:
        The setpoint (ENU/FLU), or the name of the counter that the rejection counts in: ``INVALID`` for
        non-finite numbers where numbers are required, ``IGNORED`` for a message PX4 publishes nothing for.
    """
    mask = int(msg.type_mask)
    use_attitude = not mask & ATT_IGNORE_ATTITUDE
    use_rates = not mask & ATT_IGNORE_ROLL_RATE and not (mask & ATT_IGNORE_PITCH_RATE)
    thrust_body_set = bool(mask & ATT_THRUST_BODY_SET)
    ignore_throttle = bool(mask & ATT_IGNORE_THROTTLE)
    # thrust_body is a MAVLink 2 extension some dialect versions (pymavlink 2.4.50's) lack.
    thrust_body = getattr(msg, "thrust_body", None)
    if thrust_body_set and use_attitude and thrust_body is not None and len(thrust_body) == 3:
        thrust = -float(thrust_body[2])  # FRD body z, up is negative
    elif ignore_throttle:
        # PX4 leaves the zero-initialised thrust in place when told to ignore the throttle.
        thrust = 0.0
    else:
        thrust = float(msg.thrust)
    if not math.isfinite(thrust):
        return INVALID
    # Multicopter thrust is not reversible: the allocator clips to [0, 1].
    thrust = min(max(thrust, 0.0), 1.0)
    setpoint: Setpoint
    if use_attitude:
        q_ned = np.array(msg.q, dtype=np.float64)
        norm = float(np.linalg.norm(q_ned)) if np.all(np.isfinite(q_ned)) else 0.0
        if norm < 1e-6:
            return INVALID
        yaw_rate_ff = math.nan
        if not mask & ATT_IGNORE_YAW_RATE:
            # PX4 uses body_yaw_rate as the yaw feed-forward (NED, clockwise); ENU yaw is anticlockwise.
            yaw_rate_ff = -float(msg.body_yaw_rate)
            if not math.isfinite(yaw_rate_ff):
                yaw_rate_ff = math.nan
        setpoint = AttitudeSetpoint(frames.quat_ned_frd_to_enu_flu(q_ned / norm), thrust, yaw_rate_ff)
    elif use_rates:
        rates_frd = np.array(
            [
                math.nan if mask & ATT_IGNORE_ROLL_RATE else msg.body_roll_rate,
                math.nan if mask & ATT_IGNORE_PITCH_RATE else msg.body_pitch_rate,
                math.nan if mask & ATT_IGNORE_YAW_RATE else msg.body_yaw_rate,
            ],
            dtype=np.float64,
        )
        if np.any(np.isinf(rates_frd)):
            return INVALID
        setpoint = BodyRateSetpoint(frames.vec_frd_to_flu(rates_frd), thrust)
    else:
        # Neither attitude nor roll+pitch rates: PX4 publishes nothing, not even proof of life.
        return IGNORED
    return setpoint


def position_target_setpoint(msg: M.MAVLink_message, quat_enu_flu: npt.ArrayLike) -> Setpoint | str:
    """Decodes SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, or BODY_NED velocities and accelerations).

    Args:
        msg: the message.
        quat_enu_flu: the vehicle's estimated attitude (BODY_NED vectors turn with its heading).

    Returns:
        The setpoint (ENU), or the name of the counter the rejection counts in (``INVALID``, ``IGNORED``).
    """
    mask = int(msg.type_mask)
    frame = int(msg.coordinate_frame)

    def pick(bit: int, value: float) -> float:
        return math.nan if mask & bit else float(value)

    pos_ned = np.array([pick(1, msg.x), pick(2, msg.y), pick(4, msg.z)])
    vel = np.array([pick(8, msg.vx), pick(16, msg.vy), pick(32, msg.vz)])
    acc = np.array([pick(64, msg.afx), pick(128, msg.afy), pick(256, msg.afz)])
    yaw_ned = pick(1024, msg.yaw)
    yaw_rate_ned = pick(2048, msg.yaw_rate)
    values = np.concatenate([pos_ned, vel, acc, [yaw_ned, yaw_rate_ned]])
    if np.any(np.isinf(values)):
        return INVALID
    if np.all(np.isnan(values)):
        return IGNORED
    if frame == M.MAV_FRAME_BODY_NED:
        if not np.all(np.isnan(pos_ned)):
            return INVALID  # body-frame positions: PX4 does not support them
        # BODY_NED velocities/accelerations are heading-aligned (forward, right, down): rotate by yaw.
        q_ned = frames.quat_enu_flu_to_ned_frd(np.asarray(quat_enu_flu, dtype=np.float64))
        heading = euler_ned_frd(q_ned)[2]
        c, s = math.cos(heading), math.sin(heading)
        vel = np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]])
        acc = np.array([c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2]])
    elif frame != M.MAV_FRAME_LOCAL_NED:
        return INVALID
    return PositionSetpoint(
        position_enu_m=frames.vec_ned_to_enu(pos_ned),
        velocity_enu_m_s=frames.vec_ned_to_enu(vel),
        accel_enu_m_s2=frames.vec_ned_to_enu(acc),
        yaw_enu_rad=frames.yaw_ned_to_enu(yaw_ned) if math.isfinite(yaw_ned) else math.nan,
        yaw_rate_enu_rad_s=-yaw_rate_ned if math.isfinite(yaw_rate_ned) else math.nan,
    )
