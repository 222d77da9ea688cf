"""PX4's flight modes as the mimic knows them: custom main/sub modes, nav states, names, and their encodings.

The simulator keeps its own table on purpose (DESIGN.md): it is the vehicle, and must answer as PX4 does
even where the onboard side's table would be wrong. Reference: ``shared/reference/px4_mavlink.md`` section 2.
"""

from __future__ import annotations

from enum import Enum, IntEnum

from sim_bridge.px4.mav_enums import BaseModeFlag


class MainMode(IntEnum):
    """PX4_CUSTOM_MAIN_MODE values."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(IntEnum):
    """PX4_CUSTOM_SUB_MODE_AUTO values."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class NavState(Enum):
    """The navigation states this mimic knows; the value is PX4's (main_mode, sub_mode) pair."""

    MANUAL = (MainMode.MANUAL, 0)
    ALTCTL = (MainMode.ALTCTL, 0)
    POSCTL = (MainMode.POSCTL, 0)
    MISSION = (MainMode.AUTO, AutoSubMode.MISSION)
    HOLD = (MainMode.AUTO, AutoSubMode.LOITER)
    RTL = (MainMode.AUTO, AutoSubMode.RTL)
    LAND = (MainMode.AUTO, AutoSubMode.LAND)
    TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    ACRO = (MainMode.ACRO, 0)
    OFFBOARD = (MainMode.OFFBOARD, 0)
    STABILIZED = (MainMode.STABILIZED, 0)

    @property
    def main_mode(self) -> int:
        """PX4 custom main mode."""
        return int(self.value[0])

    @property
    def sub_mode(self) -> int:
        """PX4 custom sub mode."""
        return int(self.value[1])

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode word: ``(main << 16) | (sub << 24)`` (px4_custom_mode.h)."""
        return (self.main_mode << 16) | (self.sub_mode << 24)


AUTO_STATES = frozenset({NavState.MISSION, NavState.HOLD, NavState.RTL, NavState.LAND, NavState.TAKEOFF})
# Modes that need stick input (PX4 clears their arming permission without manual control; the SITL has none).
MANUAL_STATES = frozenset(
    {NavState.MANUAL, NavState.ALTCTL, NavState.POSCTL, NavState.ACRO, NavState.STABILIZED}
)
# PX4's mode_req_prevent_arming set, restricted to the states known here.
PREVENT_ARMING = frozenset({NavState.RTL, NavState.LAND})
_BY_MODE = {s.value: s for s in NavState}
NAV_STATE_NAMES: dict[NavState, str] = {
    NavState.MANUAL: "Manual",
    NavState.ALTCTL: "Altitude",
    NavState.POSCTL: "Position",
    NavState.MISSION: "Mission",
    NavState.HOLD: "Hold",
    NavState.RTL: "Return",
    NavState.LAND: "Land",
    NavState.TAKEOFF: "Takeoff",
    NavState.ACRO: "Acro",
    NavState.OFFBOARD: "Offboard",
    NavState.STABILIZED: "Stabilized",
}


def nav_state_from_mode(main_mode: int, sub_mode: int) -> NavState | None:
    """Returns the nav state for a PX4 (main, sub) custom-mode pair, or None when it is not supported.

    AUTO with sub mode 0 means Mission, as in PX4's DO_SET_MODE handling.
    """
    if main_mode == MainMode.AUTO and sub_mode == 0:
        return NavState.MISSION
    if main_mode != MainMode.AUTO:
        # Non-auto main modes ignore the sub mode except Position's variants (orbit, slow), unknown here.
        return _BY_MODE.get((main_mode, 0)) if sub_mode == 0 else None
    return _BY_MODE.get((main_mode, sub_mode))


def mode_from_base_mode(base_mode: int) -> tuple[int, int]:
    """Returns the (main, sub) PX4 picks for a DO_SET_MODE/SET_MODE without CUSTOM_MODE_ENABLED.

    PX4 (Commander.cpp): AUTO -> Mission, MANUAL+GUIDED -> Position, MANUAL+STABILIZE -> Stabilized, else
    Manual.
    """
    if base_mode & BaseModeFlag.AUTO_ENABLED:
        return MainMode.AUTO, AutoSubMode.MISSION
    if base_mode & BaseModeFlag.MANUAL_INPUT_ENABLED:
        if base_mode & BaseModeFlag.GUIDED_ENABLED:
            return MainMode.POSCTL, 0
        if base_mode & BaseModeFlag.STABILIZE_ENABLED:
            return MainMode.STABILIZED, 0
    return MainMode.MANUAL, 0
