"""PX4's flight modes: the one table of main/sub mode numbers and names for onboard, ground station and hil.

PX4 puts its mode in HEARTBEAT ``custom_mode = (main << 16) | (sub << 24)`` (``px4_custom_mode.h``) and takes
it back in MAV_CMD_DO_SET_MODE as param2 = main, param3 = sub. Names are as PX4 and QGroundControl print them
(``"OFFBOARD"``, ``"AUTO.LOITER"``). Pure Python, no pymavlink: the ground station imports this table too
(the second exception, beside the recording layout, to its "nothing from ``onboard``" rule). The simulator
keeps its own table on purpose (DESIGN.md): a mistake here must not cancel against the same mistake there.
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "PX4_AUTO_SUB_MODES",
    "PX4_MAIN_MODES",
    "PX4_MODES",
    "PX4_POSCTL_SUB_MODES",
    "px4_custom_mode",
    "px4_mode_from_name",
    "px4_mode_name",
    "split_custom_mode",
]

# Main mode number -> name.
PX4_MAIN_MODES: Final[dict[int, str]] = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
    10: "TERMINATION",
    11: "ALTITUDE_CRUISE",
}
# Sub mode number -> name, for main mode 4 (AUTO).
PX4_AUTO_SUB_MODES: Final[dict[int, str]] = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
    10: "VTOL_TAKEOFF",
    **{10 + i: f"EXTERNAL{i}" for i in range(1, 9)},
}
# Sub mode number -> name, for main mode 3 (POSCTL).
PX4_POSCTL_SUB_MODES: Final[dict[int, str]] = {1: "ORBIT", 2: "SLOW"}

_SUB_MODES: Final[dict[int, dict[int, str]]] = {4: PX4_AUTO_SUB_MODES, 3: PX4_POSCTL_SUB_MODES}

# Name -> (main, sub), the inverse of px4_mode_name for every defined mode.
PX4_MODES: Final[dict[str, tuple[int, int]]] = {
    **{name: (main, 0) for main, name in PX4_MAIN_MODES.items()},
    **{f"AUTO.{name}": (4, sub) for sub, name in PX4_AUTO_SUB_MODES.items()},
    **{f"POSCTL.{name}": (3, sub) for sub, name in PX4_POSCTL_SUB_MODES.items()},
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """Packs a PX4 (main, sub) mode into the HEARTBEAT ``custom_mode`` word."""
    return ((main_mode & 0xFF) << 16) | ((sub_mode & 0xFF) << 24)


def split_custom_mode(custom_mode: int) -> tuple[int, int]:
    """Unpacks a HEARTBEAT ``custom_mode`` word into PX4's (main, sub) mode numbers."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    """Decodes a PX4 ``custom_mode`` word, e.g. 0x03040000 -> ``"AUTO.LOITER"``.

    Args:
        custom_mode: HEARTBEAT ``custom_mode`` of a PX4 autopilot.

    Returns:
        ``"MAIN"`` or ``"MAIN.SUB"``; ``"UNKNOWN(main.sub)"`` for codes PX4 does not define.
    """
    main, sub = split_custom_mode(custom_mode)
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"UNKNOWN({main}.{sub})"
    if sub == 0:
        return name
    sub_name = _SUB_MODES.get(main, {}).get(sub)
    return f"{name}.{sub_name}" if sub_name is not None else f"UNKNOWN({main}.{sub})"


def px4_mode_from_name(name: str) -> tuple[int, int]:
    """Encodes a PX4 mode name as the (main, sub) pair DO_SET_MODE carries in param2 and param3.

    Args:
        name: ``"OFFBOARD"``, ``"AUTO.LOITER"``, ``"POSCTL"``, ... (case-insensitive).

    Returns:
        (main, sub); sub is 0 for a main mode alone.

    Raises:
        ValueError: an unknown name (the message lists the known main modes, or the main mode's sub modes).
    """
    key = name.upper()
    if key in PX4_MODES:
        return PX4_MODES[key]
    main_name = key.partition(".")[0]
    main = next((m for m, n in PX4_MAIN_MODES.items() if n == main_name), None)
    if main is None:
        raise ValueError(f"unknown PX4 mode {name!r}; main modes: {', '.join(PX4_MAIN_MODES.values())}")
    subs = _SUB_MODES.get(main)
    if subs is None:
        raise ValueError(f"PX4 mode {main_name} has no sub-modes (got {name!r})")
    raise ValueError(f"unknown PX4 {main_name} sub-mode in {name!r}; sub-modes: {', '.join(subs.values())}")
