"""The gains and limits of the PX4 mimic's control loops, by name (sim_bridge.px4.control runs the loops).

Each loop's gains are a NamedTuple named after the PX4 parameters they come from; ``as_array`` gives the
float64 layout the compiled kernels take.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class AttitudeGains(NamedTuple):
    """mc_att_control's proportional gains, (rad/s) per rad of attitude error."""

    roll_p: float
    pitch_p: float
    yaw_p: float

    def as_array(self) -> FloatArray:
        """Returns the (3,) array ``attitude_law`` takes."""
        return np.array(self, dtype=np.float64)


class AxisRateGains(NamedTuple):
    """mc_rate_control's gains of one body axis: PID on the rate error, feed-forward on the setpoint."""

    p: float
    i: float
    d: float
    ff: float


class RateGains(NamedTuple):
    """mc_rate_control's gains of the three body axes (FLU)."""

    roll: AxisRateGains
    pitch: AxisRateGains
    yaw: AxisRateGains

    def as_array(self) -> FloatArray:
        """Returns the (3, 4) array ``rate_law`` takes: rows roll, pitch, yaw; columns ``AxisRateGains``."""
        return np.array(self, dtype=np.float64)


class AxisGroupPositionGains(NamedTuple):
    """mc_pos_control's gains of one axis group (horizontal or vertical).

    Attributes:
        pos_p: position error to velocity setpoint, (m/s)/m (MPC_XY_P, MPC_Z_P).
        vel_p: velocity error to acceleration, (m/s^2)/(m/s) (MPC_*_VEL_P_ACC).
        vel_i: integral of the velocity error, (m/s^2)/m (MPC_*_VEL_I_ACC).
        vel_d: velocity derivative, (m/s^2)/(m/s^2) (MPC_*_VEL_D_ACC).
    """

    pos_p: float
    vel_p: float
    vel_i: float
    vel_d: float


class PositionGains(NamedTuple):
    """mc_pos_control's gains: horizontal (ENU x, y) and vertical (ENU z)."""

    xy: AxisGroupPositionGains
    z: AxisGroupPositionGains

    def as_array(self) -> FloatArray:
        """Returns the (2, 4) array ``position_law`` takes: rows xy, z; columns ``AxisGroupPositionGains``."""
        return np.array(self, dtype=np.float64)


class PositionLimits(NamedTuple):
    """mc_pos_control's limits.

    Attributes:
        vel_xy_max_m_s: horizontal speed limit (MPC_XY_VEL_MAX).
        vel_up_max_m_s: climb rate limit (MPC_Z_VEL_MAX_UP).
        vel_down_max_m_s: descent rate limit (MPC_Z_VEL_MAX_DN).
        hover_thrust_norm: collective thrust that hovers (MPC_THR_HOVER).
        thrust_min_norm: collective thrust floor (MPC_THR_MIN).
        thrust_max_norm: collective thrust ceiling (MPC_THR_MAX).
        tilt_max_rad: largest tilt of the thrust axis (MPC_TILTMAX_AIR).
    """

    vel_xy_max_m_s: float
    vel_up_max_m_s: float
    vel_down_max_m_s: float
    hover_thrust_norm: float
    thrust_min_norm: float
    thrust_max_norm: float
    tilt_max_rad: float

    def as_array(self) -> FloatArray:
        """Returns the (7,) array ``position_law`` takes."""
        return np.array(self, dtype=np.float64)
