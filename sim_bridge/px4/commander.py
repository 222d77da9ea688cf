"""A mimic of PX4's commander and navigator for multicopters: modes, arming, failsafes, land detection.

Pure logic: no I/O and no clock. Sim time is passed into every call, so the same code runs under the
wall-clock paced SITL server and inside in-process training episodes.

What it reproduces (``shared/reference/px4_mavlink.md`` sections 2, 4 and 5.3):

* Modes: boots in Hold (AUTO.LOITER); Takeoff, Land, Return and Offboard fly; Manual, Altitude, Position,
  Acro, Stabilized and Mission can be selected while disarmed (PX4 allows any mode then) but refuse arming,
  because the SITL has no sticks and no mission.
* HEARTBEAT encoding: ``custom_mode = (main << 16) | (sub << 24)``, ``base_mode`` from the control-mode flags,
  ``system_status`` STANDBY / ACTIVE / CRITICAL (failsafe) / FLIGHT_TERMINATION.
* Arming and disarming with PX4's refusals, the forced variants (param2 = 21196 on the wire) and the
  auto-disarm timers COM_DISARM_PRFLT and COM_DISARM_LAND.
* Offboard: every valid setpoint is proof of life; OFFBOARD needs one younger than COM_OF_LOSS_T; when the
  stream stops, the COM_OBL_RC_ACT fallback replaces the user's intended mode, as PX4's failsafe does.
* A multicopter land detector in PX4's spirit (low thrust, small velocities, hysteresis).

All positions are world ENU, body FLU, quaternions (w, x, y, z). Every command is idempotent: a retry of the
same command returns the same result and has no second effect.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sim_bridge.px4.mav_enums import BaseModeFlag, LandedState, MavResult, MavState, Severity
from sim_bridge.px4.modes import (
    AUTO_STATES,
    MANUAL_STATES,
    NAV_STATE_NAMES,
    PREVENT_ARMING,
    AutoSubMode,
    MainMode,
    NavState,
    mode_from_base_mode,
    nav_state_from_mode,
)
from sim_bridge.px4.params import Params
from sim_bridge.state import AttitudeSetpoint, BodyRateSetpoint, PositionSetpoint, Setpoint, VehicleState

__all__ = [
    "FORCE_MAGIC",
    "AutoSubMode",
    "BaseModeFlag",
    "BatteryLike",
    "CommandResult",
    "Commander",
    "LandedState",
    "MainMode",
    "MavResult",
    "MavState",
    "NavState",
    "Severity",
    "mode_from_base_mode",
    "nav_state_from_mode",
    "yaw_from_quat_enu_flu",
]

FORCE_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 value that forces arming (skips checks) or disarming (even in the air)."""


# Land detector: the low-thrust + still condition must hold this long before "maybe landed" (PX4's
# maybe-landed hysteresis is 250 ms); "landed" needs a further LNDMC_TRIG_TIME.
_MAYBE_LANDED_TIME_S = 0.25
# Takeoff: below this distance to the target height the climb-rate setpoint becomes a position setpoint,
# and within the acceptance distance the navigator declares the takeoff done and switches to Hold.
_TAKEOFF_SLOWDOWN_M = 0.5
_TAKEOFF_ACCEPT_M = 0.2
# Return: horizontal distance to home at which the descent starts.
_RTL_ACCEPT_XY_M = 1.0
_EVENT_QUEUE_LEN = 64
# Mode changes kept for the run summary; a client flipping modes for hours cannot grow it without bound
# (later changes are counted in ``mode_changes_dropped`` instead).
_MODE_HISTORY_LEN = 10_000


@dataclass(frozen=True, slots=True)
class CommandResult:
    """Outcome of a command: a MAV_RESULT value and a human-readable reason (empty when accepted)."""

    result: int
    reason: str = ""

    @property
    def accepted(self) -> bool:
        """True for MAV_RESULT_ACCEPTED."""
        return self.result == MavResult.ACCEPTED


_ACCEPTED = CommandResult(MavResult.ACCEPTED)


class BatteryLike(Protocol):
    """What the commander reads from a battery (``sim_bridge.px4.battery.Battery`` fits)."""

    @property
    def remaining_frac(self) -> float:
        """State of charge in [0, 1]."""
        ...


def yaw_from_quat_enu_flu(q: np.ndarray) -> float:
    """Returns the ENU yaw (from east, counter-clockwise, rad) of a (w, x, y, z) body-to-world quaternion."""
    w, x, y, z = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _level_quat_enu_flu(yaw_enu_rad: float) -> np.ndarray:
    return np.array([math.cos(0.5 * yaw_enu_rad), 0.0, 0.0, math.sin(0.5 * yaw_enu_rad)])


def _setpoint_is_valid(setpoint: Setpoint) -> bool:
    """Checks the numbers a setpoint must carry; NaN is allowed only where it means "not controlled"."""
    if isinstance(setpoint, AttitudeSetpoint):
        q = np.asarray(setpoint.quat_enu_flu, dtype=np.float64)
        return (
            q.shape == (4,)
            and bool(np.all(np.isfinite(q)))
            and float(np.dot(q, q)) > 1e-6
            and math.isfinite(setpoint.thrust_norm)
        )
    if isinstance(setpoint, BodyRateSetpoint):
        r = np.asarray(setpoint.rates_flu_rad_s, dtype=np.float64)
        return r.shape == (3,) and not bool(np.any(np.isinf(r))) and math.isfinite(setpoint.thrust_norm)
    if isinstance(setpoint, PositionSetpoint):
        parts = np.concatenate(
            [
                np.asarray(setpoint.position_enu_m, dtype=np.float64).reshape(-1),
                np.asarray(setpoint.velocity_enu_m_s, dtype=np.float64).reshape(-1),
                np.asarray(setpoint.accel_enu_m_s2, dtype=np.float64).reshape(-1),
            ]
        )
        return parts.shape == (9,) and not bool(np.any(np.isinf(parts))) and bool(np.any(np.isfinite(parts)))
    return False


class Commander:
    """PX4 commander + navigator mimic for one multicopter.

    The simulator calls :meth:`update` every physics step and feeds the returned target into the control
    cascade; ``None`` means disarmed (motors stopped). The MAVLink layer calls the command methods and reads
    :meth:`custom_mode`, :meth:`base_mode`, :meth:`system_status`, :attr:`landed_state` and
    :meth:`drain_events`.

    Args:
        params: the live PX4 parameter table (timers, speeds and thresholds are read on every use, so a
            PARAM_SET takes effect immediately).
        battery: optional battery whose state of charge gates arming (BAT_CRIT_THR).
    """

    def __init__(self, params: Params, battery: BatteryLike | None = None) -> None:
        self._params = params
        self._battery = battery
        self._armed = False
        self._nav = NavState.HOLD
        # PX4's UserModeIntention: the mode to return to after disarming (the last one that allows arming).
        self._nav_after_disarm = NavState.HOLD
        self._failsafe = False
        self._terminated = False
        self._arm_time_s = 0.0
        self._have_taken_off = False
        # PX4's vehicle_status.takeoff_time: when the land detector first saw flight since arming.
        self._takeoff_time_s = 0.0
        self._home_enu_m: np.ndarray | None = None
        self._last_est: VehicleState | None = None
        self._time_s = 0.0
        # Offboard proof of life.
        self._last_setpoint: Setpoint | None = None
        self._last_setpoint_time_s = -math.inf
        # Mode-specific targets, latched lazily on the first update() after a mode change.
        self._latched: Setpoint | None = None
        self._phase = ""
        self._takeoff_target_z_m = math.nan
        self._takeoff_alt_request_m: float | None = None
        self._rtl_alt_z_m = math.nan
        self._rtl_yaw = 0.0
        self._latch_xy_yaw = (0.0, 0.0, 0.0)
        self._idle: AttitudeSetpoint | None = None
        # Land detector.
        self._landed = True
        self._maybe_landed = True
        self._still_since_s: float | None = -math.inf
        self._landed_since_s: float | None = None
        self._events: deque[tuple[int, str]] = deque(maxlen=_EVENT_QUEUE_LEN)
        # (sim time, nav state) at boot and at each change after it.
        self._mode_changes: list[tuple[float, NavState]] = [(0.0, self._nav)]
        self._mode_changes_dropped = 0

    # ------------------------------------------------------------------ read-only status

    @property
    def armed(self) -> bool:
        """True while armed."""
        return self._armed

    @property
    def nav_state(self) -> NavState:
        """The navigation state being flown (after any failsafe fallback)."""
        return self._nav

    @property
    def mode_changes(self) -> tuple[tuple[float, NavState], ...]:
        """(sim time, nav state) of the boot mode and of every change since, oldest first (at most 10 000)."""
        return tuple(self._mode_changes)

    @property
    def mode_changes_dropped(self) -> int:
        """Mode changes left out of ``mode_changes`` because it was full."""
        return self._mode_changes_dropped

    @property
    def armed_time_s(self) -> float | None:
        """Sim time of the latest arming, or None while disarmed (PX4 vehicle_status.armed_time)."""
        return self._arm_time_s if self._armed else None

    @property
    def takeoff_time_s(self) -> float | None:
        """Sim time of the first takeoff since arming (PX4 vehicle_status.takeoff_time), else None."""
        return self._takeoff_time_s if self._armed and self._have_taken_off else None

    @property
    def failsafe_active(self) -> bool:
        """True while an offboard-loss fallback lasts (until a mode change, disarm or new setpoints)."""
        return self._failsafe

    @property
    def landed(self) -> bool:
        """Land detector: landed."""
        return self._landed

    @property
    def maybe_landed(self) -> bool:
        """Land detector: maybe landed (the conditions hold, the hysteresis has not elapsed yet)."""
        return self._maybe_landed

    @property
    def home_enu_m(self) -> np.ndarray | None:
        """Home (world ENU, m): the position at the first update, reset at each arming on the ground."""
        return None if self._home_enu_m is None else self._home_enu_m.copy()

    @property
    def last_setpoint(self) -> Setpoint | None:
        """The latest valid offboard setpoint received, applied or not."""
        return self._last_setpoint

    @property
    def last_setpoint_time_s(self) -> float:
        """Sim time of the latest valid offboard setpoint (-inf when none)."""
        return self._last_setpoint_time_s

    @property
    def landed_state(self) -> LandedState:
        """MAV_LANDED_STATE for EXTENDED_SYS_STATE, as PX4 derives it from the land detector and navigator."""
        if self._landed:
            return LandedState.ON_GROUND
        if self._nav is NavState.TAKEOFF:
            return LandedState.TAKEOFF
        if self._nav is NavState.LAND or (self._nav is NavState.RTL and self._phase == "descend"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def offboard_signal_ok(self, time_s: float) -> bool:
        """True when the latest valid setpoint is younger than COM_OF_LOSS_T."""
        return time_s - self._last_setpoint_time_s < self._params["COM_OF_LOSS_T"]

    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of the current nav state."""
        return self._nav.custom_mode

    def base_mode(self) -> int:
        """HEARTBEAT.base_mode from PX4's control-mode flags (HEARTBEAT.hpp, control_mode.cpp)."""
        mode = int(BaseModeFlag.CUSTOM_MODE_ENABLED)
        if self._armed:
            mode |= BaseModeFlag.SAFETY_ARMED
        if self._nav in AUTO_STATES:
            mode |= BaseModeFlag.AUTO_ENABLED | BaseModeFlag.GUIDED_ENABLED | BaseModeFlag.STABILIZE_ENABLED
        elif self._nav is NavState.OFFBOARD:
            # Attitude control runs for attitude/velocity/position offboard; body-rate offboard only rates.
            if isinstance(self._last_setpoint, AttitudeSetpoint | PositionSetpoint):
                mode |= BaseModeFlag.STABILIZE_ENABLED
        elif self._nav is NavState.ACRO:
            mode |= BaseModeFlag.MANUAL_INPUT_ENABLED
        elif self._nav in MANUAL_STATES:
            mode |= BaseModeFlag.MANUAL_INPUT_ENABLED | BaseModeFlag.STABILIZE_ENABLED
        return mode

    def system_status(self) -> int:
        """HEARTBEAT.system_status (MAV_STATE)."""
        if self._terminated:
            return MavState.FLIGHT_TERMINATION
        if not self._armed:
            return MavState.STANDBY
        return MavState.CRITICAL if self._failsafe else MavState.ACTIVE

    def drain_events(self) -> list[tuple[int, str]]:
        """Returns and clears the queued (MAV_SEVERITY, text) events, oldest first, for STATUSTEXT."""
        events = list(self._events)
        self._events.clear()
        return events

    # ------------------------------------------------------------------ commands

    def arming_check(self, time_s: float) -> CommandResult:
        """Returns what a non-forced arm would get now, without side effects (the SYS_STATUS PREARM bit)."""
        if self._armed:
            return _ACCEPTED
        if self._terminated:
            return CommandResult(MavResult.TEMPORARILY_REJECTED, "Arming denied: flight termination active")
        nav = self._nav
        if nav in PREVENT_ARMING:
            return CommandResult(
                MavResult.TEMPORARILY_REJECTED,
                f"Arming denied: {NAV_STATE_NAMES[nav]} mode does not allow arming",
            )
        if nav in MANUAL_STATES:
            return CommandResult(MavResult.TEMPORARILY_REJECTED, "Arming denied: no manual control input")
        if nav is NavState.MISSION:
            return CommandResult(MavResult.TEMPORARILY_REJECTED, "Arming denied: no valid mission")
        if nav is NavState.OFFBOARD and not self.offboard_signal_ok(time_s):
            return CommandResult(MavResult.TEMPORARILY_REJECTED, "Arming denied: no offboard signal")
        if self._battery is not None and self._battery.remaining_frac < self._params["BAT_CRIT_THR"]:
            return CommandResult(MavResult.TEMPORARILY_REJECTED, "Arming denied: battery critical")
        return _ACCEPTED

    def arm(self, time_s: float, force: bool = False) -> CommandResult:
        """Arms (COMPONENT_ARM_DISARM param1 = 1). ``force`` (param2 = 21196) skips the pre-arm checks.

        Returns:
            ACCEPTED (also when already armed), or TEMPORARILY_REJECTED with PX4's reason.
        """
        if self._armed:
            return _ACCEPTED
        if not force:
            check = self.arming_check(time_s)
            if not check.accepted:
                self._event(Severity.CRITICAL, check.reason)
                return check
        self._armed = True
        self._terminated = False
        self._failsafe = False
        self._arm_time_s = time_s
        self._have_taken_off = False
        self._landed_since_s = None
        self._reset_latch()
        # PX4 sets home where the vehicle arms on the ground.
        if self._last_est is not None and self._landed:
            self._home_enu_m = np.array(self._last_est.position_enu_m, dtype=np.float64)
        self._event(Severity.INFO, "Armed by external command")
        if self._nav is NavState.TAKEOFF:
            self._announce_takeoff()
        return _ACCEPTED

    def disarm(self, time_s: float, force: bool = False) -> CommandResult:
        """Disarms (COMPONENT_ARM_DISARM param1 = 0). Refused in the air unless ``force`` (param2 = 21196).

        Returns:
            ACCEPTED (also when already disarmed) or TEMPORARILY_REJECTED "Disarming denied: not landed".
        """
        if not self._armed:
            return _ACCEPTED
        if not force and not (self._landed or self._maybe_landed):
            reason = "Disarming denied: not landed"
            self._event(Severity.CRITICAL, reason)
            return CommandResult(MavResult.TEMPORARILY_REJECTED, reason)
        self._do_disarm("Disarmed by external command", time_s)
        return _ACCEPTED

    def set_mode(self, main_mode: int, sub_mode: int, time_s: float) -> CommandResult:
        """Switches mode as MAV_CMD_DO_SET_MODE (custom main/sub) does on PX4.

        Any known mode is accepted while disarmed; Land always; while armed the mode must be able to run
        (Offboard needs a setpoint younger than COM_OF_LOSS_T; stick and mission modes cannot run here).
        """
        nav = nav_state_from_mode(main_mode, sub_mode)
        if nav is None:
            reason = "Unsupported auto mode" if main_mode == MainMode.AUTO else "Unsupported mode"
            self._event(Severity.CRITICAL, f"{reason} ({main_mode}, {sub_mode})")
            return CommandResult(MavResult.TEMPORARILY_REJECTED, reason)
        if nav is self._nav:
            self._failsafe = False  # an explicit selection is a user takeover of the fallback
            return _ACCEPTED
        if self._armed and nav is not NavState.LAND:
            refusal = self._cannot_run(nav, time_s)
            if refusal:
                self._event(Severity.CRITICAL, refusal)
                return CommandResult(MavResult.TEMPORARILY_REJECTED, refusal)
        self._enter(nav, time_s)
        self._failsafe = False
        if nav is NavState.TAKEOFF and self._armed:
            self._announce_takeoff()
        return _ACCEPTED

    def takeoff(self, time_s: float, altitude_above_home_m: float | None = None) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF: switch to Takeoff (climb MIS_TAKEOFF_ALT above home, then Hold).

        Accepted while disarmed too (it is a mode switch; arming then starts the climb), as on PX4.

        Args:
            time_s: sim time.
            altitude_above_home_m: target height above home; None or non-finite uses MIS_TAKEOFF_ALT.
        """
        if self._nav is NavState.TAKEOFF:
            return _ACCEPTED
        if altitude_above_home_m is not None and math.isfinite(altitude_above_home_m):
            self._takeoff_alt_request_m = max(0.0, altitude_above_home_m)
        else:
            self._takeoff_alt_request_m = None
        return self.set_mode(MainMode.AUTO, AutoSubMode.TAKEOFF, time_s)

    def land(self, time_s: float) -> CommandResult:
        """MAV_CMD_NAV_LAND: switch to Land. Always accepted (PX4 forces it)."""
        return self.set_mode(MainMode.AUTO, AutoSubMode.LAND, time_s)

    def rtl(self, time_s: float) -> CommandResult:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: climb to RTL_RETURN_ALT above home, fly home, land."""
        if self._home_enu_m is None and self._nav is not NavState.RTL:
            reason = "Return mode not available: no home position"
            self._event(Severity.CRITICAL, reason)
            return CommandResult(MavResult.TEMPORARILY_REJECTED, reason)
        return self.set_mode(MainMode.AUTO, AutoSubMode.RTL, time_s)

    def on_setpoint(self, setpoint: Setpoint, time_s: float) -> bool:
        """Records an offboard setpoint: proof of life always, the target only while in Offboard.

        Returns:
            False (and nothing recorded) for a setpoint with non-finite values where numbers are required.
        """
        if not _setpoint_is_valid(setpoint):
            return False
        self._last_setpoint = setpoint
        self._last_setpoint_time_s = time_s
        if self._failsafe and self._nav is not NavState.OFFBOARD:
            # The condition has cleared; PX4 stays in the fallback mode (it replaced the user intention).
            self._failsafe = False
        return True

    def force_airborne_offboard(
        self, time_s: float, est: VehicleState, setpoint: Setpoint | None = None
    ) -> None:
        """Puts the commander straight into armed Offboard flight, for training episodes that start airborne.

        Not reachable over MAVLink (PX4 has no such command): it skips arming checks and the land
        detector's history. A fresh setpoint stream is assumed from ``time_s``; when ``setpoint`` is None the
        vehicle holds the given position and yaw until the first real setpoint arrives.
        """
        if setpoint is None or not _setpoint_is_valid(setpoint):
            setpoint = PositionSetpoint(
                position_enu_m=np.array(est.position_enu_m, dtype=np.float64),
                velocity_enu_m_s=np.zeros(3),
                yaw_enu_rad=yaw_from_quat_enu_flu(est.quat_enu_flu),
            )
        self._last_est = est
        self._time_s = time_s
        if self._home_enu_m is None:
            self._home_enu_m = np.array(est.position_enu_m, dtype=np.float64)
        self._armed = True
        self._terminated = False
        self._failsafe = False
        self._arm_time_s = time_s
        self._have_taken_off = True
        self._takeoff_time_s = time_s
        self._enter(NavState.OFFBOARD, time_s)
        self._last_setpoint = setpoint
        self._last_setpoint_time_s = time_s
        self._landed = False
        self._maybe_landed = False
        self._still_since_s = None
        self._landed_since_s = None

    # ------------------------------------------------------------------ the per-step update

    def update(self, time_s: float, est: VehicleState, collective_thrust_norm: float) -> Setpoint | None:
        """Advances timers, the land detector and the failsafes, and returns the control target.

        Args:
            time_s: sim time since boot.
            est: the estimated state (what PX4's estimator reports).
            collective_thrust_norm: the collective thrust the cascade is commanding, in [0, 1].

        Returns:
            None when disarmed; otherwise the setpoint the cascade should track.
        """
        self._time_s = time_s
        self._last_est = est
        if self._home_enu_m is None:
            self._home_enu_m = np.array(est.position_enu_m, dtype=np.float64)
        self._update_land_detector(time_s, est, collective_thrust_norm)
        if not self._armed:
            return None
        if not self._landed and not self._have_taken_off:
            self._have_taken_off = True
            self._takeoff_time_s = time_s
        if self._nav is NavState.OFFBOARD and not self.offboard_signal_ok(time_s):
            self._offboard_lost(time_s)
            if not self._armed:
                return None
        if self._auto_disarm(time_s):
            return None
        return self._target(est)

    # ------------------------------------------------------------------ internals

    def _event(self, severity: int, text: str) -> None:
        self._events.append((int(severity), text))

    def _announce_takeoff(self) -> None:
        alt = self._takeoff_alt_request_m
        alt = self._params["MIS_TAKEOFF_ALT"] if alt is None else alt
        self._event(Severity.INFO, f"Takeoff to {alt:.1f} meters above home")

    def _cannot_run(self, nav: NavState, time_s: float) -> str:
        """Returns PX4's reason why ``nav`` cannot run while armed, or "" when it can."""
        if nav in MANUAL_STATES:
            return f"{NAV_STATE_NAMES[nav]} mode not available: no manual control input"
        if nav is NavState.MISSION:
            return "Mission mode not available: no valid mission"
        if nav is NavState.OFFBOARD and not self.offboard_signal_ok(time_s):
            return "Offboard mode not available: no offboard signal"
        if nav is NavState.RTL and self._home_enu_m is None:
            return "Return mode not available: no home position"
        return ""

    def _enter(self, nav: NavState, time_s: float) -> None:
        if nav is self._nav:
            return
        self._nav = nav
        if len(self._mode_changes) < _MODE_HISTORY_LEN:
            self._mode_changes.append((time_s, nav))
        else:
            self._mode_changes_dropped += 1
        if nav not in PREVENT_ARMING:
            self._nav_after_disarm = NavState.HOLD if nav is NavState.TAKEOFF else nav
        self._reset_latch()

    def _reset_latch(self) -> None:
        self._latched = None
        self._phase = ""
        self._idle = None

    def _do_disarm(self, text: str, time_s: float) -> None:
        self._armed = False
        self._failsafe = False
        self._landed_since_s = None
        self._event(Severity.INFO, text)
        # PX4 (UserModeIntention::onDisarm) returns to the last user mode that allows arming.
        self._enter(self._nav_after_disarm, time_s)
        self._reset_latch()

    def _offboard_lost(self, time_s: float) -> None:
        action = int(self._params["COM_OBL_RC_ACT"])
        if action in (6, 7):
            text = "terminating" if action == 6 else "disarming"
            self._event(Severity.CRITICAL, f"Failsafe: offboard control lost, {text}")
            self._terminated = action == 6
            self._do_disarm("Disarmed by failsafe", time_s)
            return
        # 0 Position, 1 Altitude and 2 Stabilized need sticks the SITL does not have; PX4's fallback chain
        # then ends in a mode that holds position, so they map to Hold here.
        fallback = {3: NavState.RTL, 4: NavState.LAND}.get(action, NavState.HOLD)
        if fallback is NavState.RTL and self._home_enu_m is None:
            fallback = NavState.LAND
        self._event(
            Severity.CRITICAL, f"Failsafe: offboard control lost, switching to {NAV_STATE_NAMES[fallback]}"
        )
        # PX4's fromOffboardLossActParam replaces the user-intended mode with the fallback.
        self._enter(fallback, time_s)
        self._failsafe = True

    def _auto_disarm(self, time_s: float) -> bool:
        if not self._landed:
            self._landed_since_s = None
            return False
        if self._landed_since_s is None:
            self._landed_since_s = time_s
        if self._have_taken_off:
            timeout, since, text = (
                self._params["COM_DISARM_LAND"],
                self._landed_since_s,
                "Disarmed by landing",
            )
        else:
            timeout, since, text = (
                self._params["COM_DISARM_PRFLT"],
                self._arm_time_s,
                "Disarmed by auto preflight disarming",
            )
        if timeout > 0.0 and time_s - since >= timeout:
            self._do_disarm(text, time_s)
            return True
        return False

    def _update_land_detector(self, time_s: float, est: VehicleState, thrust_norm: float) -> None:
        if not self._armed:
            # PX4's land detector reports landed while disarmed.
            self._landed = True
            self._maybe_landed = True
            self._still_since_s = -math.inf
            return
        p = self._params
        thr_min, hover = p["MPC_THR_MIN"], p["MPC_THR_HOVER"]
        low_thrust = thrust_norm <= thr_min + p["LNDMC_LOW_T_THR"] * (hover - thr_min)
        v = est.velocity_enu_m_s
        w = est.angular_velocity_flu_rad_s
        still = (
            abs(float(v[2])) < p["LNDMC_Z_VEL_MAX"]
            and math.hypot(float(v[0]), float(v[1])) < p["LNDMC_XY_VEL_MAX"]
            and math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
            < math.radians(p["LNDMC_ROT_MAX"])
        )
        if low_thrust and still:
            if self._still_since_s is None:
                self._still_since_s = time_s
            held_s = time_s - self._still_since_s
            self._maybe_landed = held_s >= _MAYBE_LANDED_TIME_S
            self._landed = held_s >= _MAYBE_LANDED_TIME_S + p["LNDMC_TRIG_TIME"]
        else:
            # Taking off is immediate: thrust above the low threshold or motion clears the landed state.
            self._still_since_s = None
            self._maybe_landed = False
            self._landed = False
            self._idle = None

    def _idle_setpoint(self, est: VehicleState) -> AttitudeSetpoint:
        if self._idle is None:
            self._idle = AttitudeSetpoint(_level_quat_enu_flu(yaw_from_quat_enu_flu(est.quat_enu_flu)), 0.0)
        return self._idle

    def _target(self, est: VehicleState) -> Setpoint:
        nav = self._nav
        if nav is NavState.OFFBOARD:
            if self._last_setpoint is None:  # unreachable over MAVLink: entering Offboard needs a setpoint
                return self._hold_target(est)
            return self._last_setpoint
        if nav is NavState.TAKEOFF:
            return self._takeoff_target(est)
        if self._landed:
            # Hold, Land and Return on the ground: idle at the current heading, like PX4's spooled-up idle.
            return self._idle_setpoint(est)
        if nav is NavState.LAND:
            return self._land_target(est)
        if nav is NavState.RTL:
            return self._rtl_target(est)
        return self._hold_target(est)

    def _hold_target(self, est: VehicleState) -> Setpoint:
        if not isinstance(self._latched, PositionSetpoint):
            self._latched = PositionSetpoint(
                position_enu_m=np.array(est.position_enu_m, dtype=np.float64),
                velocity_enu_m_s=np.zeros(3),
                yaw_enu_rad=yaw_from_quat_enu_flu(est.quat_enu_flu),
            )
        return self._latched

    def _land_target(self, est: VehicleState) -> Setpoint:
        if self._latched is None:
            p = est.position_enu_m
            self._latched = PositionSetpoint(
                position_enu_m=np.array([float(p[0]), float(p[1]), math.nan]),
                velocity_enu_m_s=np.array([math.nan, math.nan, -self._params["MPC_LAND_SPEED"]]),
                yaw_enu_rad=yaw_from_quat_enu_flu(est.quat_enu_flu),
            )
        return self._latched

    def _takeoff_target(self, est: VehicleState) -> Setpoint:
        z = float(est.position_enu_m[2])
        if self._phase == "":
            home_z = float(self._home_enu_m[2]) if self._home_enu_m is not None else z
            alt = self._takeoff_alt_request_m
            alt = self._params["MIS_TAKEOFF_ALT"] if alt is None else alt
            self._takeoff_target_z_m = home_z + alt
            self._latch_xy_yaw = (
                float(est.position_enu_m[0]),
                float(est.position_enu_m[1]),
                yaw_from_quat_enu_flu(est.quat_enu_flu),
            )
            self._phase = "climb"
            self._latched = None
        x0, y0, yaw0 = self._latch_xy_yaw
        target_z = self._takeoff_target_z_m
        if z >= target_z - _TAKEOFF_ACCEPT_M:
            hold = PositionSetpoint(
                position_enu_m=np.array([x0, y0, max(target_z, z)]),
                velocity_enu_m_s=np.zeros(3),
                yaw_enu_rad=yaw0,
            )
            self._enter(NavState.HOLD, self._time_s)
            self._latched = hold
            return hold
        if self._phase == "climb" and z >= target_z - _TAKEOFF_SLOWDOWN_M:
            self._phase = "approach"
            self._latched = None
        if self._latched is None:
            if self._phase == "climb":
                self._latched = PositionSetpoint(
                    position_enu_m=np.array([x0, y0, math.nan]),
                    velocity_enu_m_s=np.array([math.nan, math.nan, self._params["MPC_TKO_SPEED"]]),
                    yaw_enu_rad=yaw0,
                )
            else:
                self._latched = PositionSetpoint(
                    position_enu_m=np.array([x0, y0, target_z]),
                    velocity_enu_m_s=np.zeros(3),
                    yaw_enu_rad=yaw0,
                )
        return self._latched

    def _rtl_target(self, est: VehicleState) -> Setpoint:
        home = self._home_enu_m if self._home_enu_m is not None else np.array(est.position_enu_m)
        pos = est.position_enu_m
        if self._phase == "":
            self._rtl_alt_z_m = max(float(pos[2]), float(home[2]) + self._params["RTL_RETURN_ALT"])
            self._rtl_yaw = yaw_from_quat_enu_flu(est.quat_enu_flu)
            self._phase = "climb"
            self._latched = PositionSetpoint(
                position_enu_m=np.array([float(pos[0]), float(pos[1]), self._rtl_alt_z_m]),
                velocity_enu_m_s=np.zeros(3),
                yaw_enu_rad=self._rtl_yaw,
            )
        if self._phase == "climb" and float(pos[2]) >= self._rtl_alt_z_m - _TAKEOFF_ACCEPT_M:
            self._phase = "return"
            self._latched = PositionSetpoint(
                position_enu_m=np.array([float(home[0]), float(home[1]), self._rtl_alt_z_m]),
                velocity_enu_m_s=np.zeros(3),
                yaw_enu_rad=self._rtl_yaw,
            )
        if (
            self._phase == "return"
            and math.hypot(float(pos[0] - home[0]), float(pos[1] - home[1])) < _RTL_ACCEPT_XY_M
        ):
            self._phase = "descend"
            self._latched = PositionSetpoint(
                position_enu_m=np.array([float(home[0]), float(home[1]), math.nan]),
                velocity_enu_m_s=np.array([math.nan, math.nan, -self._params["MPC_LAND_SPEED"]]),
                yaw_enu_rad=self._rtl_yaw,
            )
        assert self._latched is not None
        return self._latched
