"""PX4 parameters the mimic honours, with PX4's names, defaults, types and limits.

The PARAM protocol serves exactly this table; the controllers and the commander read their gains and
timers from it, so a PARAM_SET takes effect in flight as on PX4. Defaults are PX4's
(`shared/reference/px4_mavlink.md` sections 4, 5.3, 5.4 and 7), except COM_OBL_RC_ACT which defaults to
5 (Hold) as DESIGN.md asks: with no RC sticks PX4's own default (0, Position) keeps falling back.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: PX4 name, default, whether it is an INT32, its limits and meaning (with unit)."""

    name: str
    default: float
    is_int: bool
    min_value: float
    max_value: float
    description: str


_SPECS: tuple[ParamSpec, ...] = (
    # Attitude controller (mc_att_control).
    ParamSpec("MC_ROLL_P", 6.5, False, 0.0, 12.0, "Roll P gain, rad/s per rad"),
    ParamSpec("MC_PITCH_P", 6.5, False, 0.0, 12.0, "Pitch P gain, rad/s per rad"),
    ParamSpec("MC_YAW_P", 2.8, False, 0.0, 5.0, "Yaw P gain, rad/s per rad"),
    ParamSpec("MC_YAW_WEIGHT", 0.4, False, 0.0, 1.0, "Yaw weight in the reduced-attitude law"),
    ParamSpec("MC_ROLLRATE_MAX", 220.0, False, 0.0, 1800.0, "Max roll rate, deg/s"),
    ParamSpec("MC_PITCHRATE_MAX", 220.0, False, 0.0, 1800.0, "Max pitch rate, deg/s"),
    ParamSpec("MC_YAWRATE_MAX", 200.0, False, 0.0, 1800.0, "Max yaw rate, deg/s"),
    # Rate controller (mc_rate_control).
    ParamSpec("MC_ROLLRATE_P", 0.15, False, 0.01, 0.5, "Roll rate P gain"),
    ParamSpec("MC_ROLLRATE_I", 0.2, False, 0.0, 1.0, "Roll rate I gain"),
    ParamSpec("MC_ROLLRATE_D", 0.003, False, 0.0, 0.01, "Roll rate D gain"),
    ParamSpec("MC_PITCHRATE_P", 0.15, False, 0.01, 0.6, "Pitch rate P gain"),
    ParamSpec("MC_PITCHRATE_I", 0.2, False, 0.0, 1.0, "Pitch rate I gain"),
    ParamSpec("MC_PITCHRATE_D", 0.003, False, 0.0, 0.01, "Pitch rate D gain"),
    ParamSpec("MC_YAWRATE_P", 0.2, False, 0.0, 0.6, "Yaw rate P gain"),
    ParamSpec("MC_YAWRATE_I", 0.1, False, 0.0, 1.0, "Yaw rate I gain"),
    ParamSpec("MC_YAWRATE_D", 0.0, False, 0.0, 0.01, "Yaw rate D gain"),
    ParamSpec("MC_RR_INT_LIM", 0.3, False, 0.0, 1.0, "Roll rate integrator limit"),
    ParamSpec("MC_PR_INT_LIM", 0.3, False, 0.0, 1.0, "Pitch rate integrator limit"),
    ParamSpec("MC_YR_INT_LIM", 0.3, False, 0.0, 1.0, "Yaw rate integrator limit"),
    # Position controller (mc_pos_control).
    ParamSpec("MPC_THR_HOVER", 0.5, False, 0.1, 0.8, "Normalized thrust that hovers"),
    ParamSpec("MPC_THR_MIN", 0.12, False, 0.05, 1.0, "Min collective thrust in position modes"),
    ParamSpec("MPC_THR_MAX", 1.0, False, 0.0, 1.0, "Max collective thrust in position modes"),
    ParamSpec("MPC_TILTMAX_AIR", 45.0, False, 20.0, 89.0, "Max tilt in position modes, deg"),
    ParamSpec("MPC_XY_P", 0.95, False, 0.0, 2.0, "Horizontal position P gain, 1/s"),
    ParamSpec("MPC_Z_P", 1.0, False, 0.0, 1.5, "Vertical position P gain, 1/s"),
    ParamSpec("MPC_XY_VEL_P_ACC", 1.8, False, 1.2, 5.0, "Horizontal velocity P gain, 1/s"),
    ParamSpec("MPC_XY_VEL_I_ACC", 0.4, False, 0.0, 60.0, "Horizontal velocity I gain, 1/s^2"),
    ParamSpec("MPC_XY_VEL_D_ACC", 0.2, False, 0.1, 2.0, "Horizontal velocity D gain"),
    ParamSpec("MPC_Z_VEL_P_ACC", 4.0, False, 2.0, 15.0, "Vertical velocity P gain, 1/s"),
    ParamSpec("MPC_Z_VEL_I_ACC", 2.0, False, 0.2, 3.0, "Vertical velocity I gain, 1/s^2"),
    ParamSpec("MPC_Z_VEL_D_ACC", 0.0, False, 0.0, 2.0, "Vertical velocity D gain"),
    ParamSpec("MPC_XY_VEL_MAX", 12.0, False, 0.0, 20.0, "Max horizontal speed, m/s"),
    ParamSpec("MPC_XY_CRUISE", 5.0, False, 3.0, 20.0, "Cruise speed in auto modes, m/s"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, False, 0.5, 8.0, "Max climb rate, m/s"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, False, 0.5, 4.0, "Max descent rate, m/s"),
    ParamSpec("MPC_TKO_SPEED", 1.5, False, 1.0, 5.0, "Takeoff climb rate, m/s"),
    ParamSpec("MPC_LAND_SPEED", 0.7, False, 0.6, 4.0, "Landing descent rate, m/s"),
    # Commander and navigator.
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, False, 0.0, 80.0, "Takeoff altitude above home, m"),
    ParamSpec("COM_OF_LOSS_T", 1.0, False, 0.0, 60.0, "Offboard setpoint timeout, s"),
    ParamSpec(
        "COM_OBL_RC_ACT",
        5,
        True,
        0,
        7,
        "Offboard-loss action: 0 Pos,1 Alt,2 Stab,3 RTL,4 Land,5 Hold,6 Term,7 Disarm",
    ),
    ParamSpec(
        "COM_DISARM_PRFLT", 10.0, False, -1.0, 20.0, "Auto-disarm if no takeoff after arming, s (<0 off)"
    ),
    ParamSpec("COM_DISARM_LAND", 2.0, False, -1.0, 20.0, "Auto-disarm after landing, s (<0 off)"),
    ParamSpec("COM_ARM_WO_GPS", 1, True, 0, 1, "Allow arming without GPS"),
    ParamSpec("RTL_RETURN_ALT", 60.0, False, 0.0, 150.0, "Return mode climbs to this height above home, m"),
    # Land detector (land_detector, multicopter).
    ParamSpec("LNDMC_Z_VEL_MAX", 0.5, False, 0.1, 10.0, "Max vertical speed still counted as landed, m/s"),
    ParamSpec("LNDMC_XY_VEL_MAX", 1.5, False, 0.0, 10.0, "Max horizontal speed still counted as landed, m/s"),
    ParamSpec("LNDMC_ROT_MAX", 20.0, False, 0.1, 180.0, "Max angular rate still counted as landed, deg/s"),
    ParamSpec("LNDMC_TRIG_TIME", 1.0, False, 0.1, 10.0, "Time the landed conditions must hold, s"),
    ParamSpec("LNDMC_LOW_T_THR", 0.3, False, 0.1, 0.9, "Low-thrust threshold, fraction of THR_MIN..hover"),
    # Battery (battery_status; PX4's BAT1_CAPACITY default is -1 "unknown", the sim's pack is 5000 mAh).
    ParamSpec("BAT1_N_CELLS", 4, True, 1, 16, "Number of cells in series"),
    ParamSpec("BAT1_CAPACITY", 5000.0, False, -1.0, 100000.0, "Battery capacity, mAh"),
    ParamSpec("BAT1_V_CHARGED", 4.05, False, 3.0, 5.0, "Cell voltage when full, V"),
    ParamSpec("BAT1_V_EMPTY", 3.6, False, 2.5, 4.0, "Cell voltage when empty, V"),
    ParamSpec("BAT_LOW_THR", 0.15, False, 0.12, 0.5, "Low battery threshold, fraction"),
    ParamSpec("BAT_CRIT_THR", 0.07, False, 0.05, 0.5, "Critical battery threshold, fraction (no arming)"),
    ParamSpec("BAT_EMERGEN_THR", 0.05, False, 0.03, 0.5, "Emergency battery threshold, fraction"),
    ParamSpec("COM_RC_IN_MODE", 1, True, 0, 4, "RC input mode (SITL: MAVLink joystick only)"),
    ParamSpec("NAV_DLL_ACT", 0, True, 0, 6, "Datalink-loss action (0 disabled)"),
    ParamSpec("MAV_SYS_ID", 1, True, 1, 250, "MAVLink system id"),
    ParamSpec("MAV_COMP_ID", 1, True, 1, 250, "MAVLink component id"),
    ParamSpec("MAV_TYPE", 2, True, 0, 30, "MAVLink vehicle type (2 quadrotor)"),
    ParamSpec("MAV_PROTO_VER", 2, True, 0, 2, "MAVLink protocol version"),
    ParamSpec("MAV_FWDEXTSP", 1, True, 0, 1, "Forward external setpoint messages"),
    ParamSpec("SYS_AUTOSTART", 4001, True, 0, 9999999, "Airframe id (4001 generic quadrotor x)"),
)

SPECS: dict[str, ParamSpec] = {s.name: s for s in _SPECS}


class ParamError(ValueError):
    """Raised for an unknown parameter or a value outside its limits."""


class Params:
    """The live parameter table. Values are stored as float; INT32 ones are whole numbers."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._values: dict[str, float] = {s.name: float(s.default) for s in _SPECS}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def index(self, name: str) -> int:
        """Returns the parameter's index in the PARAM protocol's fixed order."""
        return list(self._values).index(name)

    def name_at(self, index: int) -> str:
        """Returns the name of the parameter at ``index``."""
        return list(self._values)[index]

    def set(self, name: str, value: float) -> float:
        """Sets a parameter after checking it exists, is finite and lies within its limits.

        Returns:
            The value stored (rounded for INT32 parameters).

        Raises:
            ParamError: unknown name, non-finite value or value out of range.
        """
        spec = SPECS.get(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}")
        if not math.isfinite(value):
            raise ParamError(f"{name}: value {value} is not finite")
        if spec.is_int:
            value = float(round(value))
        if not spec.min_value <= value <= spec.max_value:
            raise ParamError(f"{name}: {value} outside [{spec.min_value}, {spec.max_value}]")
        self._values[name] = float(value)
        return self._values[name]
