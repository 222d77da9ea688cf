"""Small MAVLink wire helpers shared by the autopilot's receiving and sending halves.

Field decoding (NaN command params, NUL-padded strings), integer ranges, the ATTITUDE_TARGET type mask, and the
NED/FRD attitude maths the telemetry and the setpoint decoding both need.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

UINT16_MAX = 0xFFFF
INT16_MAX = 0x7FFF

# ATTITUDE_TARGET_TYPEMASK bits (reference 5.1); spelled out because older dialects lack THRUST_BODY_SET.
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_THRUST_BODY_SET = 32
ATT_IGNORE_THROTTLE = 64
ATT_IGNORE_ATTITUDE = 128


def finite_or_zero(value: float) -> float:
    """Returns 0.0 for NaN/inf command params (MAVSDK sends NaN for "unset")."""
    return value if math.isfinite(value) else 0.0


def int_param(value: float) -> int:
    return round(finite_or_zero(value))


def text_field(value: Any) -> str:
    if isinstance(value, bytes | bytearray):
        return value.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(value).split("\x00", 1)[0]


def rotate_to_body(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Expresses a world vector in the body frame of a body-to-world quaternion (R(q)^T v)."""
    w = float(q_wxyz[0])
    u = -np.asarray(q_wxyz[1:4], dtype=np.float64)  # the conjugate rotates world -> body
    uv = np.cross(u, v)
    return v + 2.0 * (w * uv + np.cross(u, uv))


def euler_ned_frd(q: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX, rad) of a NED->FRD quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def isa_pressure_hpa(altitude_amsl_m: float) -> float:
    """Static pressure of the ISA standard atmosphere at ``altitude_amsl_m`` (what a barometer reads)."""
    return float(1013.25 * (1.0 - 2.25577e-5 * altitude_amsl_m) ** 5.25588)


def clip_i16(value: float) -> int:
    return max(-0x8000, min(INT16_MAX, round(float(value))))
