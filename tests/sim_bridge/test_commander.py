"""Unit tests of the PX4 commander mimic, driven by scripted (synthetic) vehicle states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.px4.battery import Battery
from sim_bridge.px4.commander import (
    Commander,
    LandedState,
    MavResult,
    MavState,
    NavState,
    Severity,
    mode_from_base_mode,
    nav_state_from_mode,
)
from sim_bridge.px4.params import Params
from sim_bridge.state import AttitudeSetpoint, BodyRateSetpoint, PositionSetpoint, Setpoint, VehicleState

DT = 0.004  # the Simulator's outer-loop period


def _state(z: float = 0.0, vz: float = 0.0, yaw: float = 0.0, x: float = 0.0, y: float = 0.0) -> VehicleState:
    return VehicleState(
        position_enu_m=np.array([x, y, z]),
        velocity_enu_m_s=np.array([0.0, 0.0, vz]),
        quat_enu_flu=np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]),
    )


class Clock:
    """Steps a commander with a scripted state and thrust, like the simulator's outer loop."""

    def __init__(self, commander: Commander) -> None:
        self.c = commander
        self.t = 0.0
        self.last: Setpoint | None = None

    def run(
        self, duration_s: float, est: VehicleState, thrust: float, setpoint_every_s: float | None = None
    ) -> Setpoint | None:
        n = max(1, round(duration_s / DT))
        next_sp = self.t
        for _ in range(n):
            self.t += DT
            if setpoint_every_s is not None and self.t >= next_sp:
                self.c.on_setpoint(AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.6), self.t)
                next_sp = self.t + setpoint_every_s
            self.last = self.c.update(self.t, est, thrust)
        return self.last


@pytest.fixture
def cmd() -> Commander:
    return Commander(Params())


@pytest.fixture
def clock(cmd: Commander) -> Clock:
    clk = Clock(cmd)
    clk.run(0.1, _state(), 0.0)
    return clk


ATT = AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.6)


def _fly_offboard(clock: Clock) -> None:
    """Arms in Offboard with a stream and lifts off (thrust above the land detector's threshold)."""
    c = clock.c
    c.on_setpoint(ATT, clock.t)
    assert c.set_mode(6, 0, clock.t).accepted
    assert c.arm(clock.t).accepted
    clock.run(1.0, _state(z=1.0, vz=0.5), 0.6, setpoint_every_s=0.05)
    assert c.landed_state == LandedState.IN_AIR


def test_boot_values(cmd: Commander) -> None:
    assert cmd.nav_state is NavState.HOLD
    assert cmd.custom_mode() == 50593792
    assert cmd.base_mode() == 29
    assert cmd.system_status() == MavState.STANDBY == 3
    assert not cmd.armed
    assert cmd.landed_state == LandedState.ON_GROUND
    assert cmd.update(0.0, _state(), 0.0) is None


@pytest.mark.parametrize(
    ("main", "sub", "custom_mode"),
    [
        (1, 0, 65536),
        (2, 0, 131072),
        (3, 0, 196608),
        (4, 2, 33816576),
        (4, 3, 50593792),
        (4, 4, 67371008),
        (4, 5, 84148224),
        (4, 6, 100925440),
        (5, 0, 327680),
        (6, 0, 393216),
        (7, 0, 458752),
    ],
)
def test_custom_mode_table(cmd: Commander, main: int, sub: int, custom_mode: int) -> None:
    # Disarmed, every known mode is accepted and reported with the reference table's word.
    assert cmd.set_mode(main, sub, 0.0).result == MavResult.ACCEPTED
    assert cmd.custom_mode() == custom_mode
    nav = nav_state_from_mode(main, sub)
    assert nav is not None and nav.custom_mode == custom_mode


def test_mode_decoding_rules() -> None:
    assert nav_state_from_mode(4, 0) is NavState.MISSION  # AUTO with sub 0 is Mission
    assert nav_state_from_mode(4, 9) is None  # precland: unknown here
    assert nav_state_from_mode(42, 0) is None
    assert mode_from_base_mode(1 | 4) == (4, 4)
    assert mode_from_base_mode(64 | 8) == (3, 0)
    assert mode_from_base_mode(64 | 16) == (7, 0)
    assert mode_from_base_mode(0) == (1, 0)


def test_unknown_auto_sub_mode_is_temporarily_rejected(cmd: Commander) -> None:
    res = cmd.set_mode(4, 9, 0.0)
    assert res.result == MavResult.TEMPORARILY_REJECTED
    assert "Unsupported auto mode" in res.reason
    assert cmd.nav_state is NavState.HOLD


def test_arm_in_hold_then_base_mode_and_status(clock: Clock) -> None:
    c = clock.c
    assert c.arm(clock.t).accepted
    assert c.armed
    assert c.base_mode() == 157
    assert c.system_status() == MavState.ACTIVE
    # Armed on the ground in Hold: idle, level at the current heading, zero thrust.
    target = clock.run(0.1, _state(yaw=0.7), 0.0)
    assert isinstance(target, AttitudeSetpoint)
    assert target.thrust_norm == 0.0
    assert (Severity.INFO, "Armed by external command") in c.drain_events()


@pytest.mark.parametrize(("main", "sub"), [(4, 6), (4, 5), (1, 0), (3, 0), (4, 4)])
def test_arming_refused_in_modes_that_prevent_it(clock: Clock, main: int, sub: int) -> None:
    c = clock.c
    assert c.set_mode(main, sub, clock.t).accepted
    res = c.arm(clock.t)
    assert res.result == MavResult.TEMPORARILY_REJECTED
    assert res.reason.startswith("Arming denied")
    assert not c.armed
    assert not c.arming_check(clock.t).accepted
    # A forced arm (param2 21196) skips the checks.
    assert c.arm(clock.t, force=True).accepted and c.armed


def test_offboard_arming_needs_fresh_stream(clock: Clock) -> None:
    c = clock.c
    assert c.set_mode(6, 0, clock.t).accepted  # any mode while disarmed
    assert c.arm(clock.t).result == MavResult.TEMPORARILY_REJECTED
    c.on_setpoint(ATT, clock.t)
    assert c.arming_check(clock.t).accepted
    assert c.arm(clock.t).accepted
    assert c.base_mode() == 145  # Offboard attitude, armed


def test_offboard_body_rate_base_mode(clock: Clock) -> None:
    c = clock.c
    c.on_setpoint(BodyRateSetpoint(np.zeros(3), 0.5), clock.t)
    c.set_mode(6, 0, clock.t)
    c.arm(clock.t)
    assert c.base_mode() == 129


def test_offboard_switch_while_armed_needs_fresh_setpoint(clock: Clock) -> None:
    c = clock.c
    c.arm(clock.t)
    assert c.set_mode(6, 0, clock.t).result == MavResult.TEMPORARILY_REJECTED
    c.on_setpoint(ATT, clock.t)
    clock.run(0.9, _state(), 0.0)  # still younger than COM_OF_LOSS_T = 1 s
    assert c.set_mode(6, 0, clock.t).accepted
    assert c.nav_state is NavState.OFFBOARD


def test_invalid_setpoint_is_not_proof_of_life(clock: Clock) -> None:
    c = clock.c
    assert not c.on_setpoint(AttitudeSetpoint(np.array([math.nan, 0, 0, 0]), 0.5), clock.t)
    assert not c.on_setpoint(AttitudeSetpoint(np.zeros(4), 0.5), clock.t)
    assert not c.on_setpoint(PositionSetpoint(), clock.t)  # everything NaN
    assert not c.offboard_signal_ok(clock.t)


def test_setpoint_applied_only_in_offboard(clock: Clock) -> None:
    c = clock.c
    c.arm(clock.t)
    sp = AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.8)
    c.on_setpoint(sp, clock.t)
    target = clock.run(0.01, _state(), 0.0)
    assert target is not sp  # Hold on the ground: idle
    c.set_mode(6, 0, clock.t)
    assert clock.run(0.01, _state(), 0.0) is sp


def test_offboard_loss_falls_back_to_hold_with_critical(clock: Clock) -> None:
    c = clock.c
    _fly_offboard(clock)
    c.drain_events()
    hover = _state(z=3.0, x=1.0, y=2.0, yaw=0.3)
    # Stop streaming: nothing happens before COM_OF_LOSS_T ...
    clock.run(0.9, hover, 0.5)
    assert c.nav_state is NavState.OFFBOARD and c.system_status() == MavState.ACTIVE
    # ... then Hold, CRITICAL, and a STATUSTEXT-worthy event.
    target = clock.run(0.2, hover, 0.5)
    assert c.nav_state is NavState.HOLD
    assert c.custom_mode() == 50593792
    assert c.system_status() == MavState.CRITICAL == 5
    assert c.failsafe_active
    events = c.drain_events()
    assert any(
        sev == Severity.CRITICAL and text.startswith("Failsafe: offboard control lost")
        for sev, text in events
    )
    assert isinstance(target, PositionSetpoint)
    np.testing.assert_allclose(target.position_enu_m, [1.0, 2.0, 3.0])
    assert target.yaw_enu_rad == pytest.approx(0.3)
    # The failsafe lasts; an explicit mode selection ends it (user takeover).
    clock.run(1.0, hover, 0.5)
    assert c.system_status() == MavState.CRITICAL
    assert c.set_mode(4, 3, clock.t).accepted
    assert c.system_status() == MavState.ACTIVE


def test_offboard_loss_land_action(clock: Clock) -> None:
    c = clock.c
    c._params.set("COM_OBL_RC_ACT", 4)
    _fly_offboard(clock)
    target = clock.run(1.2, _state(z=3.0), 0.5)
    assert c.nav_state is NavState.LAND and c.system_status() == MavState.CRITICAL
    assert isinstance(target, PositionSetpoint)
    assert target.velocity_enu_m_s[2] == pytest.approx(-c._params["MPC_LAND_SPEED"])
    assert c.landed_state == LandedState.LANDING


def test_disarm_in_air_refused_unless_forced(clock: Clock) -> None:
    c = clock.c
    _fly_offboard(clock)
    res = c.disarm(clock.t)
    assert res.result == MavResult.TEMPORARILY_REJECTED
    assert res.reason == "Disarming denied: not landed"
    assert c.armed
    assert c.disarm(clock.t, force=True).accepted
    assert not c.armed
    # After disarming PX4 returns to the last user mode that allows arming (here Offboard itself).
    assert c.nav_state is NavState.OFFBOARD


def test_preflight_auto_disarm(clock: Clock) -> None:
    c = clock.c
    c.arm(clock.t)
    clock.run(9.9, _state(), 0.0)
    assert c.armed
    assert clock.run(0.2, _state(), 0.0) is None
    assert not c.armed
    assert (Severity.INFO, "Disarmed by auto preflight disarming") in c.drain_events()


def test_takeoff_hold_land_and_auto_disarm(clock: Clock) -> None:
    c = clock.c
    params = c._params
    assert c.takeoff(clock.t).accepted  # a mode switch while disarmed
    assert c.custom_mode() == 33816576
    assert c.armed_time_s is None and c.takeoff_time_s is None
    assert c.arm(clock.t).accepted
    armed_at = clock.t
    assert c.armed_time_s == armed_at and c.takeoff_time_s is None
    # Climb phase: xy latched, climb at MPC_TKO_SPEED.
    target = clock.run(0.05, _state(), 0.0)
    assert isinstance(target, PositionSetpoint)
    assert target.velocity_enu_m_s[2] == pytest.approx(params["MPC_TKO_SPEED"])
    assert math.isnan(target.position_enu_m[2])
    clock.run(0.5, _state(z=1.0, vz=1.5), 0.6)
    assert c.landed_state == LandedState.TAKEOFF
    # FLIGHT_INFORMATION's takeoff time: the first update the land detector saw the vehicle airborne.
    takeoff_at = c.takeoff_time_s
    assert takeoff_at is not None and armed_at < takeoff_at <= clock.t
    # Near the top: a position target at MIS_TAKEOFF_ALT above home.
    target = clock.run(0.05, _state(z=2.1, vz=0.5), 0.55)
    assert isinstance(target, PositionSetpoint)
    assert target.position_enu_m[2] == pytest.approx(params["MIS_TAKEOFF_ALT"])
    # Reached: Hold.
    clock.run(0.05, _state(z=2.45), 0.5)
    assert c.nav_state is NavState.HOLD and c.landed_state == LandedState.IN_AIR
    # Land: xy latched, descend at MPC_LAND_SPEED.
    assert c.land(clock.t).accepted
    assert c.custom_mode() == 100925440
    target = clock.run(1.0, _state(z=1.5, vz=-0.7), 0.45)
    assert isinstance(target, PositionSetpoint)
    assert target.velocity_enu_m_s[2] == pytest.approx(-params["MPC_LAND_SPEED"])
    assert c.landed_state == LandedState.LANDING
    # Touchdown: thrust drops, velocity ~0 -> maybe landed -> landed after LNDMC_TRIG_TIME.
    clock.run(0.3, _state(), 0.1)
    assert c.maybe_landed and not c.landed
    clock.run(1.0, _state(), 0.1)
    assert c.landed and c.landed_state == LandedState.ON_GROUND
    assert c.armed
    # COM_DISARM_LAND after landing, then back to Hold.
    clock.run(1.8, _state(), 0.0)
    assert c.armed
    assert clock.run(0.3, _state(), 0.0) is None
    assert not c.armed
    assert c.nav_state is NavState.HOLD
    assert (Severity.INFO, "Disarmed by landing") in c.drain_events()
    assert c.armed_time_s is None and c.takeoff_time_s is None


def test_land_detector_needs_low_thrust_and_stillness(clock: Clock) -> None:
    c = clock.c
    _fly_offboard(clock)
    clock.run(3.0, _state(vz=0.0), 0.5, setpoint_every_s=0.05)  # hover thrust: not landed
    assert c.landed_state == LandedState.IN_AIR
    clock.run(3.0, _state(vz=-1.0), 0.1, setpoint_every_s=0.05)  # low thrust but falling: not landed
    assert c.landed_state == LandedState.IN_AIR
    clock.run(1.5, _state(vz=0.0), 0.1, setpoint_every_s=0.05)
    assert c.landed_state == LandedState.ON_GROUND


def test_commands_are_idempotent(clock: Clock) -> None:
    c = clock.c
    assert c.arm(clock.t).accepted
    assert c.arm(clock.t).accepted
    assert c.takeoff(clock.t).accepted
    first = clock.run(0.1, _state(x=0.0), 0.0)
    # A retried takeoff must not re-latch the climb at the new position.
    assert c.takeoff(clock.t).accepted
    again = clock.run(0.01, _state(x=5.0), 0.0)
    assert again is first
    assert c.land(clock.t) == c.land(clock.t)
    latched = clock.run(0.05, _state(z=2.0, x=1.0, vz=-0.5), 0.4)
    c.land(clock.t)
    assert clock.run(0.01, _state(z=1.9, x=3.0, vz=-0.5), 0.4) is latched
    refused = [c.set_mode(4, 9, clock.t) for _ in range(3)]
    assert all(r == refused[0] for r in refused)


def test_battery_critical_refuses_arming() -> None:
    battery = Battery(initial_soc=0.05)
    c = Commander(Params(), battery)
    c.update(0.0, _state(), 0.0)
    assert c.arm(0.0).reason == "Arming denied: battery critical"


def test_rtl_climbs_returns_and_descends(clock: Clock) -> None:
    c = clock.c
    c._params.set("RTL_RETURN_ALT", 5.0)
    _fly_offboard(clock)
    assert c.rtl(clock.t).accepted
    target = clock.run(0.01, _state(z=1.0, x=10.0), 0.5)
    assert isinstance(target, PositionSetpoint)
    np.testing.assert_allclose(target.position_enu_m, [10.0, 0.0, 5.0])
    target = clock.run(0.01, _state(z=5.0, x=10.0), 0.5)
    assert isinstance(target, PositionSetpoint)
    np.testing.assert_allclose(target.position_enu_m, [0.0, 0.0, 5.0])
    target = clock.run(0.01, _state(z=5.0, x=0.5), 0.5)
    assert isinstance(target, PositionSetpoint)
    assert target.velocity_enu_m_s[2] < 0.0
    assert c.landed_state == LandedState.LANDING


def test_force_airborne_offboard(cmd: Commander) -> None:
    est = _state(z=2.0, yaw=1.0)
    cmd.force_airborne_offboard(5.0, est)
    assert cmd.armed and cmd.nav_state is NavState.OFFBOARD
    assert cmd.landed_state == LandedState.IN_AIR
    target = cmd.update(5.004, est, 0.5)
    assert isinstance(target, PositionSetpoint)
    np.testing.assert_allclose(target.position_enu_m, [0.0, 0.0, 2.0])
    sp = AttitudeSetpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.5)
    cmd.on_setpoint(sp, 5.01)
    assert cmd.update(5.012, est, 0.5) is sp


def test_mode_changes_are_recorded_with_their_sim_time(clock: Clock) -> None:
    # GIVEN a commander that boots in Hold WHEN it flies Offboard and the stream stops THEN the history holds
    # the boot mode, the switch at the command's time and the failsafe's Hold at the update that detected it.
    c = clock.c
    assert c.mode_changes == ((0.0, NavState.HOLD),)
    c.on_setpoint(ATT, clock.t)
    t_offboard = clock.t
    assert c.set_mode(6, 0, t_offboard).accepted
    assert c.set_mode(6, 0, clock.t + 0.1).accepted  # a retry changes nothing
    assert c.arm(clock.t).accepted
    clock.run(1.0, _state(z=1.0, vz=0.5), 0.6, setpoint_every_s=0.05)
    clock.run(3.0, _state(z=1.0), 0.5)
    changes = c.mode_changes
    assert [nav for _, nav in changes] == [NavState.HOLD, NavState.OFFBOARD, NavState.HOLD]
    assert changes[1][0] == t_offboard
    loss_t = Params()["COM_OF_LOSS_T"]
    assert t_offboard + 1.0 + loss_t - 0.01 < changes[2][0] < t_offboard + 1.0 + loss_t + 0.06
    assert c.mode_changes_dropped == 0
