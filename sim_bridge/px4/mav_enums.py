"""The MAVLink enum values the PX4 mimic answers with (COMMAND_ACK, HEARTBEAT, EXTENDED_SYS_STATE, STATUSTEXT).

Spelled out rather than taken from pymavlink so that the pure-logic commander needs no MAVLink dialect.
"""

from __future__ import annotations

from enum import IntEnum


class MavResult(IntEnum):
    """MAV_RESULT values (COMMAND_ACK.result)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class MavState(IntEnum):
    """MAV_STATE values (HEARTBEAT.system_status)."""

    UNINIT = 0
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    FLIGHT_TERMINATION = 8


class LandedState(IntEnum):
    """MAV_LANDED_STATE values (EXTENDED_SYS_STATE.landed_state)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(IntEnum):
    """MAV_SEVERITY values (STATUSTEXT.severity)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class BaseModeFlag(IntEnum):
    """MAV_MODE_FLAG bits (HEARTBEAT.base_mode)."""

    CUSTOM_MODE_ENABLED = 1
    TEST_ENABLED = 2
    AUTO_ENABLED = 4
    GUIDED_ENABLED = 8
    STABILIZE_ENABLED = 16
    HIL_ENABLED = 32
    MANUAL_INPUT_ENABLED = 64
    SAFETY_ARMED = 128
