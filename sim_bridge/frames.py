"""The simulator's one ENU/FLU <-> NED/FRD conversion module (used only at the MAVLink boundary).

ENU -> NED swaps x and y and negates z. FLU -> FRD negates y and z. For a quaternion q_enu_flu that rotates
FLU vectors into ENU, the NED/FRD attitude is ``q_ned_frd = Q_NED_ENU * q_enu_flu * Q_FLU_FRD``. Heading
(yaw) in NED is measured from north clockwise; in ENU from east counter-clockwise: yaw_ned = pi/2 - yaw_enu.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_SQRT1_2 = math.sqrt(0.5)
# Rotation taking ENU vectors to NED: a 180 deg turn about the axis (1, 1, 0)/sqrt(2).
_Q_NED_FROM_ENU = np.array([0.0, _SQRT1_2, _SQRT1_2, 0.0])
# Rotation taking FRD vectors to FLU (and back): 180 deg about x.
_Q_FLU_FROM_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def quat_multiply(a: FloatArray | Sequence[float], b: FloatArray | Sequence[float]) -> FloatArray:
    """Returns the Hamilton product a * b of two (w, x, y, z) quaternions (arrays, or sequences of floats)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def vec_enu_to_ned(v: npt.ArrayLike) -> FloatArray:
    """Returns an ENU vector expressed in NED."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([y, x, -z])


def vec_ned_to_enu(v: npt.ArrayLike) -> FloatArray:
    """Returns an NED vector expressed in ENU (the map is its own inverse)."""
    return vec_enu_to_ned(v)


def vec_flu_to_frd(v: npt.ArrayLike) -> FloatArray:
    """Returns a body FLU vector expressed in FRD (its own inverse too)."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([x, -y, -z])


vec_frd_to_flu = vec_flu_to_frd


def quat_enu_flu_to_ned_frd(q_enu_flu: npt.ArrayLike) -> FloatArray:
    """Returns the NED->FRD attitude quaternion (MAVLink's convention) for an ENU/FLU attitude."""
    q = quat_multiply(
        quat_multiply(_Q_NED_FROM_ENU, np.asarray(q_enu_flu, dtype=np.float64)), _Q_FLU_FROM_FRD
    )
    return q if q[0] >= 0.0 else -q


def quat_ned_frd_to_enu_flu(q_ned_frd: npt.ArrayLike) -> FloatArray:
    """Returns the ENU/FLU attitude quaternion for a MAVLink NED/FRD one (both unit rotations are involutions)."""
    q = quat_multiply(
        quat_multiply(_Q_NED_FROM_ENU, np.asarray(q_ned_frd, dtype=np.float64)), _Q_FLU_FROM_FRD
    )
    return q if q[0] >= 0.0 else -q


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Returns the NED heading (from north, clockwise) for an ENU yaw (from east, counter-clockwise), wrapped."""
    return math.remainder(math.pi / 2.0 - yaw_enu_rad, 2.0 * math.pi)


yaw_ned_to_enu = yaw_enu_to_ned
