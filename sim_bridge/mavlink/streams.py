"""The telemetry streams' schedule: PX4's default rates per link, and each stream's interval and next send."""

from __future__ import annotations

from collections.abc import Mapping

# Default stream rates, Hz, by message name (reference 3.1: onboard mode; normal mode for the GCS link).
ONBOARD_RATES_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "HIGHRES_IMU": 50.0,
    "ALTITUDE": 10.0,
    "SCALED_PRESSURE": 1.0,
    "GLOBAL_POSITION_INT": 50.0,
    "HOME_POSITION": 0.5,
    "BATTERY_STATUS": 0.5,
    "TIMESYNC": 10.0,
    "ATTITUDE_TARGET": 10.0,
    "GPS_RAW_INT": 10.0,
    "VFR_HUD": 10.0,
    "SERVO_OUTPUT_RAW": 10.0,
    "SYSTEM_TIME": 1.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
}
GCS_RATES_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 15.0,
    "ATTITUDE_QUATERNION": 10.0,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 1.0,
    "HOME_POSITION": 0.5,
    "GPS_RAW_INT": 1.0,
    "BATTERY_STATUS": 0.5,
    "VFR_HUD": 4.0,
    "SYSTEM_TIME": 1.0,
    "ATTITUDE_TARGET": 2.0,
    "SERVO_OUTPUT_RAW": 1.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
}
GCS_SITL_EXTRAS_HZ: Mapping[str, float] = {
    "LOCAL_POSITION_NED": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ATTITUDE_TARGET": 50.0,
    "SERVO_OUTPUT_RAW": 50.0,
}


class Stream:
    """One telemetry stream on one link: its default and current interval (None: off) and its next due time."""

    __slots__ = ("default_interval_s", "interval_s", "next_due_s")

    def __init__(self, interval_s: float | None) -> None:
        self.default_interval_s = interval_s
        self.interval_s = interval_s
        self.next_due_s = 0.0


def intervals(rates_hz: Mapping[str, float]) -> dict[str, float | None]:
    """Stream intervals, s, from rates, Hz (a rate of 0 switches the stream off: None)."""
    return {name: (1.0 / hz if hz > 0.0 else None) for name, hz in rates_hz.items()}
