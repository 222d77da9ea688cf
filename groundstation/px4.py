"""PX4's MAVLink vocabulary as a ground station needs it: mode words, landed states, command results.

Written here rather than imported from ``onboard`` or ``hil``: the ground station is a separate process with its
own dependencies (pymavlink and onnxruntime only, DESIGN.md), and it decodes the wire as QGroundControl does,
from the public PX4 encoding ``custom_mode = (main << 16) | (sub << 24)``.
"""

from __future__ import annotations

PX4_MAIN_MODES: dict[str, int] = {
    "MANUAL": 1,
    "ALTCTL": 2,
    "POSCTL": 3,
    "AUTO": 4,
    "ACRO": 5,
    "OFFBOARD": 6,
    "STABILIZED": 7,
    "RATTITUDE": 8,
}
PX4_AUTO_SUB_MODES: dict[str, int] = {
    "READY": 1,
    "TAKEOFF": 2,
    "LOITER": 3,
    "MISSION": 4,
    "RTL": 5,
    "LAND": 6,
    "FOLLOW_TARGET": 8,
    "PRECLAND": 9,
}
_MAIN_BY_ID = {v: k for k, v in PX4_MAIN_MODES.items()}
_SUB_BY_ID = {v: k for k, v in PX4_AUTO_SUB_MODES.items()}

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
        "OFFBOARD", "AUTO.LOITER", ...; unknown values as "MAIN9" or "AUTO.SUB12".
    """
    main = (int(custom_mode) >> 16) & 0xFF
    sub = (int(custom_mode) >> 24) & 0xFF
    name = _MAIN_BY_ID.get(main, f"MAIN{main}")
    if name == "AUTO":
        return "AUTO." + _SUB_BY_ID.get(sub, f"SUB{sub}")
    return name


def px4_mode_ids(name: str) -> tuple[int, int]:
    """Encodes a PX4 mode name as the (main, sub) pair DO_SET_MODE carries in param2 and param3.

    Args:
        name: "OFFBOARD", "AUTO.LOITER", "POSCTL", ... (case-insensitive).

    Returns:
        (main, sub); sub is 0 outside AUTO.

    Raises:
        ValueError: an unknown name.
    """
    main_name, _, sub_name = name.upper().partition(".")
    if main_name not in PX4_MAIN_MODES:
        raise ValueError(f"unknown PX4 mode {name!r}; main modes: {', '.join(PX4_MAIN_MODES)}")
    if main_name != "AUTO":
        if sub_name:
            raise ValueError(f"PX4 mode {main_name} has no sub-modes (got {name!r})")
        return PX4_MAIN_MODES[main_name], 0
    if sub_name not in PX4_AUTO_SUB_MODES:
        raise ValueError(f"unknown PX4 AUTO sub-mode in {name!r}; sub-modes: {', '.join(PX4_AUTO_SUB_MODES)}")
    return PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES[sub_name]


def px4_custom_mode(name: str) -> int:
    """Returns the ``custom_mode`` word for a PX4 mode name (the inverse of :func:`px4_mode_name`)."""
    main, sub = px4_mode_ids(name)
    return (main << 16) | (sub << 24)


def result_name(result: int | None) -> str:
    """Returns the MAV_RESULT name, "NO_ACK" for None."""
    if result is None:
        return "NO_ACK"
    return MAV_RESULT_NAMES.get(int(result), f"RESULT{int(result)}")
