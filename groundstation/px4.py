"""PX4's MAVLink vocabulary as a ground station needs it: mode words, landed states, command results.

The mode table is the one ``onboard.io.px4_modes`` holds for onboard, ground station and hil alike: a pure
Python module with no dependency beyond the standard library, so importing it keeps the ground station to its
own dependencies (pymavlink and onnxruntime only, DESIGN.md). It is the second exception, beside the recording
layout, to the ground station's "nothing from ``onboard``" rule. The rest (landed states, results, severities)
is written here, as QGroundControl names them.
"""

from __future__ import annotations

from onboard.io import px4_modes as _modes

# Name -> number views of the shared table (onboard.io.px4_modes), as this package has always offered them.
PX4_MAIN_MODES: dict[str, int] = {name: main for main, name in _modes.PX4_MAIN_MODES.items()}
PX4_AUTO_SUB_MODES: dict[str, int] = {name: sub for sub, name in _modes.PX4_AUTO_SUB_MODES.items()}

# MAV_LANDED_STATE
LANDED_STATE_NAMES: dict[int, str] = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
# MAV_RESULT
MAV_RESULT_NAMES: dict[int, str] = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "UNSUPPORTED_MAV_FRAME",
}
# MAV_SEVERITY
SEVERITY_NAMES: dict[int, str] = {
    0: "EMERGENCY",
    1: "ALERT",
    2: "CRITICAL",
    3: "ERROR",
    4: "WARNING",
    5: "NOTICE",
    6: "INFO",
    7: "DEBUG",
}


def px4_mode_name(custom_mode: int) -> str:
    """Decodes a PX4 ``custom_mode`` word.

    Args:
        custom_mode: HEARTBEAT.custom_mode of a PX4 autopilot.

    Returns:
        "OFFBOARD", "AUTO.LOITER", ...; codes PX4 does not define as "UNKNOWN(main.sub)".
    """
    return _modes.px4_mode_name(custom_mode)


def px4_mode_ids(name: str) -> tuple[int, int]:
    """Encodes a PX4 mode name as the (main, sub) pair DO_SET_MODE carries in param2 and param3.

    Args:
        name: "OFFBOARD", "AUTO.LOITER", "POSCTL", ... (case-insensitive).

    Returns:
        (main, sub); sub is 0 for a main mode alone.

    Raises:
        ValueError: an unknown name.
    """
    return _modes.px4_mode_from_name(name)


def px4_custom_mode(name: str) -> int:
    """Returns the ``custom_mode`` word for a PX4 mode name (the inverse of :func:`px4_mode_name`)."""
    return _modes.px4_custom_mode(*px4_mode_ids(name))


def result_name(result: int | None) -> str:
    """Returns the MAV_RESULT name, "NO_ACK" for None."""
    if result is None:
        return "NO_ACK"
    return MAV_RESULT_NAMES.get(int(result), f"RESULT{int(result)}")
