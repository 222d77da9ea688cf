"""Control helpers between the policy's acceleration and the autopilot's attitude setpoint."""

from onboard.control.accel_to_attitude import (
    AttitudeCommand,
    AttitudeParams,
    YawMode,
    accel_to_attitude,
    attitude_command_to_mavlink,
)
from onboard.control.jerk_limiter import JerkLimiter

__all__ = [
    "AttitudeCommand",
    "AttitudeParams",
    "JerkLimiter",
    "YawMode",
    "accel_to_attitude",
    "attitude_command_to_mavlink",
]
