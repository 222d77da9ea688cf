"""End to end: MAVSDK (the native v4 binding, ``mavsdk.asyncio``) flies the SITL server as it flies PX4 SITL.

The SITL runs as a separate process on free loopback ports and speaks first to the port MAVSDK listens on
(``udpin``), as PX4 SITL does to 14540. The flight follows MAVSDK's ``offboard_attitude`` example: wait for
health, arm, stream an attitude setpoint and start Offboard, climb and hold altitude on a client-side loop
closed over MAVSDK telemetry, roll, stop Offboard (Hold), land and watch the vehicle disarm by itself. Along
the way the param and info plugins read what a MAVSDK user would (reference sections 1-5 and 9).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from hil.sim_demo import start_sitl, stop_process
from sim_bridge.mavlink.autopilot import FLIGHT_SW_GIT_HASH

# The v4 wheel is the native binding; the gRPC MAVSDK-Python 3.x has a different API (no mavsdk.asyncio).
pytest.importorskip("mavsdk", minversion="4.1")

from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.info import InfoAsync, InfoError, Version
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError, ParamResult
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

pytestmark = [pytest.mark.slow, pytest.mark.network]

ALTITUDE_M = 1.5
HOLD_S = 3.0
ROLL_DEG = 15.0
SETPOINT_PERIOD_S = 0.05  # MAVSDK re-sends the last setpoint at 20 Hz; update it at the same rate
# The whole flight has to finish well inside this; the test itself aims at ~30 s.
FLIGHT_TIMEOUT_S = 90.0


async def _wait_until(check: Callable[[], Awaitable[bool]], timeout_s: float, what: str) -> None:
    """Polls ``check`` every 50 ms until it is true; raises TimeoutError naming ``what`` otherwise."""
    deadline = time.monotonic() + timeout_s
    while not await check():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.1f} s waiting for {what}")
        await asyncio.sleep(0.05)


@dataclass
class FlightLog:
    """What the MAVSDK client saw; filled as the flight goes, so a failure shows how far it got."""

    steps: list[str] = field(default_factory=list)
    version: Version | None = None
    takeoff_alt_m: float = math.nan
    offboard_loss_action: int = -1
    hover_thrust: float = math.nan
    hover_altitude_error_max_m: float = math.nan
    roll_min_deg: float = math.nan
    roll_max_deg: float = math.nan
    in_air_seen: bool = False
    flight_info: list[tuple[int, int]] = field(default_factory=list)  # (since arming, since takeoff), ms
    status_text: list[str] = field(default_factory=list)
    altitude: Any = None  # telemetry Altitude (ALTITUDE) on the ground
    pressure: Any = None  # telemetry ScaledPressure (SCALED_PRESSURE) on the ground


class AltitudeHold:
    """Closes an altitude loop over MAVSDK telemetry on the collective thrust of attitude setpoints.

    MAVSDK's offboard_attitude example flies open-loop thrust; holding an altitude needs feedback, which a
    client does exactly like this: PD on the altitude above home around the hover thrust, divided by the
    cosine of the bank angle so a roll does not cost height.
    """

    def __init__(
        self, telemetry: TelemetryAsync, offboard: OffboardAsync, hover_thrust: float, yaw_deg: float
    ):
        self._telemetry = telemetry
        self._offboard = offboard
        self._hover = hover_thrust
        self.yaw_deg = yaw_deg
        self.altitude_ref_m = 0.0
        self.roll_deg = 0.0

    async def step(self) -> float:
        """Sends one setpoint from the latest telemetry; returns the altitude above home it acted on (m)."""
        altitude = (await self._telemetry.position()).relative_altitude_m
        climb_rate = -(await self._telemetry.velocity_ned()).down_m_s
        thrust = self._hover * (1.0 + 0.35 * (self.altitude_ref_m - altitude) - 0.45 * climb_rate)
        thrust /= max(math.cos(math.radians(self.roll_deg)), 0.5)
        await self._offboard.set_attitude(
            Attitude(self.roll_deg, 0.0, self.yaw_deg, min(max(thrust, 0.0), 1.0))
        )
        return float(altitude)

    async def run_for(self, seconds: float, sample: Callable[[float], Awaitable[None]] | None = None) -> None:
        """Keeps the loop going for ``seconds``, calling ``sample(altitude)`` after every setpoint."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            altitude = await self.step()
            if sample is not None:
                await sample(altitude)
            await asyncio.sleep(SETPOINT_PERIOD_S)


async def _read_version(info: InfoAsync) -> Version:
    async def received() -> bool:
        try:
            await info.get_version()
        except InfoError:
            return False  # INFORMATION_NOT_RECEIVED_YET until AUTOPILOT_VERSION arrives
        return True

    await _wait_until(received, 5.0, "AUTOPILOT_VERSION (info.get_version)")
    return await info.get_version()


async def _first(generator: Any, timeout_s: float, what: str) -> Any:
    """The first item of a MAVSDK subscription, within ``timeout_s``."""

    async def first() -> Any:
        async for item in generator:
            return item
        raise AssertionError(f"{what}: the subscription ended")

    try:
        return await asyncio.wait_for(first(), timeout_s)
    except TimeoutError:
        raise TimeoutError(f"timed out after {timeout_s:.1f} s waiting for {what}") from None
    finally:
        await generator.aclose()  # unsubscribes


async def _collect(generator: Any, sink: Callable[[Any], None]) -> None:
    async for item in generator:
        sink(item)


async def fly(system: System, log: FlightLog) -> None:
    """The flight, step by step; every wait is bounded and raises TimeoutError naming what it waited for."""
    telemetry = TelemetryAsync(system)
    action = ActionAsync(system)
    offboard = OffboardAsync(system)
    param = ParamAsync(system)
    info = InfoAsync(system)
    background = [
        asyncio.create_task(
            _collect(telemetry.subscribe_status_text(), lambda s: log.status_text.append(s.text))
        ),
        asyncio.create_task(
            _collect(
                info.subscribe_flight_information(),
                lambda f: log.flight_info.append((f.duration_since_arming_ms, f.duration_since_takeoff_ms)),
            )
        ),
    ]
    try:
        assert await system.autopilot_type() == Autopilot.PX4

        async def healthy() -> bool:
            h = await telemetry.health()
            return bool(h.is_global_position_ok and h.is_home_position_ok and h.is_armable)

        await _wait_until(healthy, 15.0, "health: global position, home position, armable")
        log.steps.append("healthy")

        async def in_hold() -> bool:
            return await telemetry.flight_mode() == FlightMode.HOLD

        await _wait_until(in_hold, 3.0, "flight mode Hold at boot")
        assert not await telemetry.armed()
        log.steps.append("boots in Hold")

        # Param plugin: a float and an INT32 (PX4's bytewise encoding), and the type is enforced.
        log.takeoff_alt_m = await param.get_param_float("MIS_TAKEOFF_ALT")
        log.offboard_loss_action = await param.get_param_int("COM_OBL_RC_ACT")
        with pytest.raises(ParamError) as wrong_type:
            await param.get_param_int("MIS_TAKEOFF_ALT")
        assert wrong_type.value.result == ParamResult.WRONG_TYPE
        log.hover_thrust = await param.get_param_float("MPC_THR_HOVER")
        log.steps.append("params read")

        log.version = await _read_version(info)
        log.steps.append("version read")

        # Streams of PX4's onboard link that MAVSDK telemetry exposes beyond the ones flown on.
        log.altitude = await _first(telemetry.subscribe_altitude(), 3.0, "ALTITUDE (telemetry altitude)")
        log.pressure = await _first(telemetry.subscribe_scaled_pressure(), 3.0, "SCALED_PRESSURE")
        log.steps.append("altitude and pressure read")

        await action.arm()

        async def armed() -> bool:
            return bool(await telemetry.armed())

        await _wait_until(armed, 3.0, "armed in telemetry")
        log.steps.append("armed")

        # Hold the current heading: the yaw in MAVSDK's Attitude is absolute (0 = North).
        yaw_deg = (await telemetry.attitude_euler()).yaw_deg
        hold = AltitudeHold(telemetry, offboard, log.hover_thrust, yaw_deg)
        # PX4 needs a setpoint stream before it accepts Offboard; MAVSDK refuses start() without a setpoint.
        await hold.step()
        await offboard.start()  # raises OffboardError unless the autopilot ACKs ACCEPTED

        async def in_offboard() -> bool:
            return await telemetry.flight_mode() == FlightMode.OFFBOARD

        # MAVSDK stops streaming if the heartbeat does not show Offboard within 3 s, so keep the loop going.
        await _wait_until(lambda: _step_then(hold, in_offboard), 3.0, "flight mode Offboard")
        log.steps.append("offboard")

        hold.altitude_ref_m = ALTITUDE_M

        async def climbed() -> bool:
            return await hold.step() > ALTITUDE_M - 0.1

        await _wait_until(climbed, 10.0, f"climb to {ALTITUDE_M} m")
        await hold.run_for(1.5)  # let the climb overshoot settle before judging the hold
        log.in_air_seen = (
            bool(await telemetry.in_air()) and await telemetry.landed_state() == LandedState.IN_AIR
        )
        log.steps.append("climbed")

        errors: list[float] = []

        async def altitude_error(altitude: float) -> None:
            errors.append(abs(altitude - ALTITUDE_M))

        await hold.run_for(HOLD_S, altitude_error)
        log.hover_altitude_error_max_m = max(errors)
        log.steps.append("held altitude")

        rolls: list[float] = []

        async def roll(_altitude: float) -> None:
            rolls.append((await telemetry.attitude_euler()).roll_deg)

        for roll_deg in (ROLL_DEG, -ROLL_DEG, 0.0):
            hold.roll_deg = roll_deg
            await hold.run_for(1.0, roll)
        log.roll_min_deg, log.roll_max_deg = min(rolls), max(rolls)
        log.steps.append("rolled")

        await offboard.stop()  # stops the stream and sets Hold; raises OffboardError unless ACCEPTED
        await _wait_until(in_hold, 3.0, "flight mode Hold after offboard.stop()")
        log.steps.append("hold")

        await action.land()

        async def landing() -> bool:
            return await telemetry.flight_mode() == FlightMode.LAND

        await _wait_until(landing, 3.0, "flight mode Land")
        log.steps.append("landing")

        async def disarmed_on_ground() -> bool:
            return not await telemetry.armed() and await telemetry.landed_state() == LandedState.ON_GROUND

        # Descent at MPC_LAND_SPEED plus the land detector and COM_DISARM_LAND (2 s).
        await _wait_until(disarmed_on_ground, 20.0, "auto-disarm on the ground after landing")
        log.steps.append("auto-disarmed")
        # PX4 returns to the last mode that allows arming.
        await _wait_until(in_hold, 3.0, "flight mode Hold after disarming")
        log.steps.append("hold after disarm")
    finally:
        for task in background:
            task.cancel()
        await asyncio.gather(*background, return_exceptions=True)


async def _step_then(hold: AltitudeHold, check: Callable[[], Awaitable[bool]]) -> bool:
    await hold.step()
    return await check()


async def connect_and_fly(onboard_port: int, log: FlightLog) -> None:
    """Connects MAVSDK as a ground station listening on ``onboard_port`` and flies."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{onboard_port}")
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK discovered no autopilot within 15 s"
        log.steps.append("connected")
        await fly(system, log)


@pytest.mark.timeout(150)
def test_mavsdk_flies_the_sitl(udp_ports: dict[str, int], tmp_path: Path) -> None:
    sitl_log = tmp_path / "sitl.log"
    sitl = start_sitl(
        "empty", 0, ports=udp_ports, extra=["--metadata", str(tmp_path / "meta.json")], log_path=sitl_log
    )
    log = FlightLog()
    try:
        try:
            asyncio.run(asyncio.wait_for(connect_and_fly(udp_ports["onboard"], log), FLIGHT_TIMEOUT_S))
        except BaseException as exc:
            code = sitl.poll()
            alive = "running" if code is None else f"exited with {code}"
            raise AssertionError(
                f"MAVSDK flight failed after steps {log.steps} ({type(exc).__name__}: {exc}); SITL {alive}; "
                f"status text {log.status_text}\nSITL log tail:\n{sitl_log.read_text()[-3000:]}"
            ) from exc
    finally:
        code = stop_process(sitl)

    assert log.takeoff_alt_m == pytest.approx(2.5)
    assert log.offboard_loss_action == 5  # Hold: this SITL's default (the reference's advice)
    assert log.hover_thrust == pytest.approx(0.5)

    version = log.version
    assert version is not None
    assert (version.flight_sw_major, version.flight_sw_minor, version.flight_sw_patch) == (1, 15, 0)
    assert version.flight_sw_version_type == Version.FlightSoftwareVersionType.RELEASE
    # PX4 reports no vendor version unless built with one; the git hash comes from the top bytes.
    assert (
        version.flight_sw_vendor_major,
        version.flight_sw_vendor_minor,
        version.flight_sw_vendor_patch,
    ) == (0, 0, 0)
    assert version.flight_sw_git_hash and FLIGHT_SW_GIT_HASH.startswith(version.flight_sw_git_hash)

    assert abs(log.altitude.altitude_relative_m) < 0.2 and abs(log.altitude.altitude_amsl_m - 488.0) < 0.5
    assert 940.0 < log.pressure.absolute_pressure_hpa < 960.0  # ISA at the SITL home's 488 m AMSL

    assert log.in_air_seen, "telemetry did not report in-air / IN_AIR while hovering"
    assert log.hover_altitude_error_max_m < 0.25, log
    assert log.roll_max_deg > 0.7 * ROLL_DEG and log.roll_min_deg < -0.7 * ROLL_DEG, log
    # FLIGHT_INFORMATION on MAVSDK's 1 Hz subscription: durations since arming and since takeoff grow.
    assert any(since_arm > 0 and since_takeoff > 0 for since_arm, since_takeoff in log.flight_info), log
    # SIGTERM shuts the server down cleanly, and nothing is left running.
    assert code == 0, sitl_log.read_text()[-3000:]
    assert sitl.poll() is not None
