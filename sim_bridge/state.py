"""Typed state and setpoint containers shared inside the simulator.

Frames (DESIGN.md): world ENU (x east, y north, z up), body FLU (x forward, y left, z up). Quaternions are
(w, x, y, z) and rotate body-frame vectors into the world frame. NED/FRD exists only in
``sim_bridge.frames`` at the MAVLink boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def _vec(values: object = (0.0, 0.0, 0.0)) -> FloatArray:
    return np.asarray(values, dtype=np.float64).copy()


@dataclass(slots=True)
class VehicleState:
    """Kinematic state of the vehicle at ``time_s`` (sim time since boot)."""

    time_s: float = 0.0
    position_enu_m: FloatArray = field(default_factory=_vec)
    velocity_enu_m_s: FloatArray = field(default_factory=_vec)
    quat_enu_flu: FloatArray = field(default_factory=lambda: _vec((1.0, 0.0, 0.0, 0.0)))
    angular_velocity_flu_rad_s: FloatArray = field(default_factory=_vec)
    # Specific force as an accelerometer measures it (gravity reaction included), body FLU.
    specific_force_flu_m_s2: FloatArray = field(default_factory=lambda: _vec((0.0, 0.0, 9.81)))

    def copy(self) -> VehicleState:
        """Returns a deep copy (the arrays are not shared)."""
        return VehicleState(
            self.time_s,
            self.position_enu_m.copy(),
            self.velocity_enu_m_s.copy(),
            self.quat_enu_flu.copy(),
            self.angular_velocity_flu_rad_s.copy(),
            self.specific_force_flu_m_s2.copy(),
        )


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """Attitude + collective thrust, as SET_ATTITUDE_TARGET carries it (converted to ENU/FLU).

    Attributes:
        quat_enu_flu: desired attitude (w, x, y, z); yaw inside it is absolute.
        thrust_norm: collective thrust in [0, 1]; MPC_THR_HOVER hovers.
        yaw_rate_ff_rad_s: yaw-rate feed-forward about world z (ENU, counter-clockwise positive);
            NaN when the sender asked to ignore it.
    """

    quat_enu_flu: FloatArray
    thrust_norm: float
    yaw_rate_ff_rad_s: float = float("nan")


@dataclass(frozen=True, slots=True)
class BodyRateSetpoint:
    """Body rates + collective thrust; a NaN axis means "not controlled" (PX4 uses the measured rate)."""

    rates_flu_rad_s: FloatArray
    thrust_norm: float


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    """Position / velocity / acceleration target (SET_POSITION_TARGET_LOCAL_NED, converted to ENU).

    Any component may be NaN, meaning "not controlled" (PX4's trajectory_setpoint convention).
    ``yaw_enu_rad`` is measured from east, counter-clockwise.
    """

    position_enu_m: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_enu_m_s: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    accel_enu_m_s2: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    yaw_enu_rad: float = float("nan")
    yaw_rate_enu_rad_s: float = float("nan")


Setpoint = AttitudeSetpoint | BodyRateSetpoint | PositionSetpoint
