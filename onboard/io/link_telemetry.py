"""Autopilot telemetry decoded at the boundary: MAVLink NED/FRD messages -> ENU/FLU samples (``onboard.messages``).

Each function takes one pymavlink message and returns the sample, or None when the message cannot be one
(NaN/inf in a field the sample needs, a non-unit quaternion, an ODOMETRY frame we do not convert); the reason is
counted in the link's ``LinkStats`` (``non_finite``, ``unsupported_frame``), never passed on.
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from onboard import frames
from onboard.io.link_types import LinkStats
from onboard.messages import AttitudeSample, GeodeticOrigin, ImuSample, PositionSample

__all__ = [
    "attitude_sample",
    "global_origin",
    "home_alt_amsl_m",
    "imu_sample",
    "local_position_sample",
    "odometry_sample",
]

# A quaternion further than this from unit norm is not an attitude (corrupted), not just rounding.
_QUAT_NORM_TOL: Final = 0.05


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def global_origin(msg: Any, stats: LinkStats) -> GeodeticOrigin | None:
    """GPS_GLOBAL_ORIGIN -> the local frame's geodetic origin."""
    lat_deg, lon_deg, alt_m = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
    if not (_finite(lat_deg, lon_deg, alt_m) and abs(lat_deg) <= 90.0 and abs(lon_deg) <= 180.0):
        stats.non_finite += 1
        return None
    return GeodeticOrigin(lat_deg, lon_deg, alt_m)


def home_alt_amsl_m(msg: Any, stats: LinkStats) -> float | None:
    """HOME_POSITION -> the home altitude above mean sea level."""
    alt_m = msg.altitude * 1e-3  # mm AMSL
    if not _finite(alt_m):
        stats.non_finite += 1
        return None
    return float(alt_m)


def attitude_sample(msg: Any, now: float, stats: LinkStats) -> AttitudeSample | None:
    """ATTITUDE_QUATERNION -> attitude (ENU <- FLU) and body rates (FLU)."""
    q_ned_frd = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
    rates_frd = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
    norm = float(np.linalg.norm(q_ned_frd))
    if not (np.all(np.isfinite(q_ned_frd)) and np.all(np.isfinite(rates_frd))) or (
        abs(norm - 1.0) > _QUAT_NORM_TOL
    ):
        stats.non_finite += 1
        return None
    return AttitudeSample(
        time_s=msg.time_boot_ms * 1e-3,
        received_monotonic_s=now,
        quat_enu_flu=frames.quat_ned_frd_to_enu_flu(q_ned_frd / norm),
        rates_flu_rad_s=frames.frd_to_flu(rates_frd),
    )


def local_position_sample(msg: Any, now: float, stats: LinkStats) -> PositionSample | None:
    """LOCAL_POSITION_NED -> position and velocity in ENU."""
    if not _finite(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz):
        stats.non_finite += 1
        return None
    return PositionSample(
        time_s=msg.time_boot_ms * 1e-3,
        received_monotonic_s=now,
        position_enu_m=frames.ned_to_enu([msg.x, msg.y, msg.z]),
        velocity_enu_m_s=frames.ned_to_enu([msg.vx, msg.vy, msg.vz]),
        source="LOCAL_POSITION_NED",
    )


def odometry_sample(msg: Any, now: float, stats: LinkStats) -> PositionSample | None:
    """ODOMETRY in a local world frame (velocity in it or in body FRD) -> position and velocity in ENU."""
    # LOCAL_FRD is PX4's world frame without a heading reference; it is treated like NED (the same
    # relabelling applies; only the absolute heading is arbitrary, consistently with ATTITUDE_QUATERNION).
    world_frames = (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_FRD)
    if msg.frame_id not in world_frames or msg.child_frame_id not in (
        *world_frames,
        mavlink2.MAV_FRAME_BODY_FRD,
    ):
        stats.unsupported_frame += 1
        return None
    pos_ned = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
    if not (np.all(np.isfinite(pos_ned)) and np.all(np.isfinite(vel))):
        stats.non_finite += 1
        return None
    if msg.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD:
        q_ned_frd = np.array(msg.q, dtype=np.float64)
        norm = float(np.linalg.norm(q_ned_frd))
        if not np.all(np.isfinite(q_ned_frd)) or abs(norm - 1.0) > _QUAT_NORM_TOL:
            stats.non_finite += 1
            return None
        vel = frames.quat_rotate(q_ned_frd / norm, vel)  # body FRD velocity -> NED
    return PositionSample(
        time_s=msg.time_usec * 1e-6,
        received_monotonic_s=now,
        position_enu_m=frames.ned_to_enu(pos_ned),
        velocity_enu_m_s=frames.ned_to_enu(vel),
        source="ODOMETRY",
    )


def imu_sample(msg: Any, now: float, stats: LinkStats) -> ImuSample | None:
    """HIGHRES_IMU -> specific force and angular rate in FLU."""
    # Only accelerometer and gyro are used; magnetometer/baro fields may legitimately be NaN.
    if not _finite(msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro):
        stats.non_finite += 1
        return None
    return ImuSample(
        time_s=msg.time_usec * 1e-6,
        received_monotonic_s=now,
        accel_flu_m_s2=frames.frd_to_flu([msg.xacc, msg.yacc, msg.zacc]),
        gyro_flu_rad_s=frames.frd_to_flu([msg.xgyro, msg.ygyro, msg.zgyro]),
    )
