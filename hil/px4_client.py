"""A small PX4 client on pymavlink, the way MAVProxy or a companion script talks to PX4 SITL.

It knows nothing of the simulator: it binds the API port (14540), waits for the autopilot to speak first,
and uses only standard MAVLink (COMMAND_LONG, SET_ATTITUDE_TARGET, the telemetry streams).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from onboard.io.px4_modes import PX4_AUTO_SUB_MODES, PX4_MAIN_MODES
from onboard.io.px4_modes import px4_mode_name as px4_mode_name

# Name -> number views of the shared PX4 mode table, as set_mode's callers spell them.
PX4_MAIN_MODE = {name: main for main, name in PX4_MAIN_MODES.items()}
PX4_AUTO_SUB = {name: sub for sub, name in PX4_AUTO_SUB_MODES.items()}
# SYS_STATUS bits MAVSDK reads for health (px4_mavlink.md 3.3).
_HEALTH_GPS = 0x20
_HEALTH_PREARM = 0x10000000


@dataclass
class Telemetry:
    """The latest values seen on the link."""

    custom_mode: int = 0
    base_mode: int = 0
    system_status: int = 0
    armed: bool = False
    landed_state: int = 0
    position_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    velocity_ned_m_s: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    yaw_rad: float = math.nan
    sensors_health: int = 0
    home_received: bool = False
    last_heartbeat_wall_s: float = 0.0
    statustext: list[str] = field(default_factory=list)
    critical_seen: bool = False

    @property
    def mode(self) -> str:
        """Returns the decoded PX4 mode name."""
        return px4_mode_name(self.custom_mode)


class Px4Client:
    """Binds ``udpin:host:port`` and talks to system 1, component 1."""

    def __init__(
        self, port: int = 14540, host: str = "127.0.0.1", sysid: int = 245, compid: int = 190
    ) -> None:
        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:{host}:{port}", source_system=sysid, source_component=compid, dialect="common"
        )
        self.tel = Telemetry()
        self.acks: dict[int, int] = {}
        self._boot = time.monotonic()
        # Set by a harness that owns the autopilot process: returns a reason to give up early (it died).
        self.abort_reason: Any = None

    def close(self) -> None:
        """Closes the socket."""
        self.conn.close()

    def time_boot_ms(self) -> int:
        """Returns this client's ms since start (for the time_boot_ms fields it sends)."""
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    def pump(self, timeout_s: float = 0.0) -> None:
        """Reads and records every message waiting (blocking up to ``timeout_s`` for the first)."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            msg = self.conn.recv_match(blocking=remaining > 0, timeout=max(remaining, 0.0))
            if msg is None:
                return
            self._record(msg)
            timeout_s = 0.0
            deadline = time.monotonic()

    def _record(self, msg: Any) -> None:
        t = msg.get_type()
        if msg.get_srcSystem() != 1:
            return
        tel = self.tel
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            tel.custom_mode = msg.custom_mode
            tel.base_mode = msg.base_mode
            tel.system_status = msg.system_status
            tel.armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            tel.last_heartbeat_wall_s = time.monotonic()
            tel.critical_seen |= msg.system_status == mavutil.mavlink.MAV_STATE_CRITICAL
        elif t == "LOCAL_POSITION_NED":
            tel.position_ned_m = (msg.x, msg.y, msg.z)
            tel.velocity_ned_m_s = (msg.vx, msg.vy, msg.vz)
        elif t == "ATTITUDE":
            tel.roll_rad, tel.pitch_rad, tel.yaw_rad = msg.roll, msg.pitch, msg.yaw
        elif t == "EXTENDED_SYS_STATE":
            tel.landed_state = msg.landed_state
        elif t == "SYS_STATUS":
            tel.sensors_health = msg.onboard_control_sensors_health
        elif t == "HOME_POSITION":
            tel.home_received = True
        elif t == "STATUSTEXT":
            tel.statustext.append(msg.text)
        elif t == "COMMAND_ACK" and msg.target_system in (0, self.conn.source_system):
            self.acks[msg.command] = msg.result

    def wait(self, predicate: Any, timeout_s: float, what: str, tick: Any = None) -> None:
        """Pumps the link until ``predicate()`` is true, calling ``tick()`` every 50 ms.

        Raises:
            TimeoutError: naming ``what`` if it did not happen in time.
        """
        deadline = time.monotonic() + timeout_s
        while not predicate():
            reason = self.abort_reason() if self.abort_reason is not None else None
            if reason:
                raise TimeoutError(f"gave up waiting for {what}: {reason}")
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"timed out after {timeout_s:.0f} s waiting for {what} (mode {self.tel.mode})"
                )
            if tick is not None:
                tick()
            self.pump(0.05)

    def wait_healthy(self, timeout_s: float = 20.0) -> None:
        """Waits as MAVSDK's examples do: heartbeat, GPS/local position and pre-arm health, home."""

        def ok() -> bool:
            h = self.tel.sensors_health
            return (
                self.tel.last_heartbeat_wall_s > 0
                and bool(h & _HEALTH_GPS)
                and bool(h & _HEALTH_PREARM)
                and self.tel.home_received
            )

        self.wait(ok, timeout_s, "a healthy autopilot", tick=self._request_home)

    def _request_home(self) -> None:
        # MAVSDK asks for HOME_POSITION every 2 s until it has one.
        if not self.tel.home_received and int(time.monotonic() * 10) % 20 == 0:
            self.command_long(mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 242, wait_ack=False)

    def command_long(
        self, command: int, *params: float, wait_ack: bool = True, timeout_s: float = 3.0, tick: Any = None
    ) -> int | None:
        """Sends COMMAND_LONG to (1, 1), retrying like MAVSDK (0.5 s, 3 retries); returns the ACK result."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.acks.pop(command, None)
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        while True:
            now = time.monotonic()
            if now >= next_send:
                self.conn.mav.command_long_send(1, 1, command, 0, *p)
                next_send = now + 0.5
            if not wait_ack:
                return None
            if tick is not None:
                tick()
            self.pump(0.02)
            if command in self.acks:
                return self.acks[command]
            if now > deadline:
                return None

    def set_mode(self, main: int, sub: int = 0, tick: Any = None) -> int | None:
        """DO_SET_MODE with PX4's (main, sub) small-integer encoding."""
        base = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.tel.armed else 0
        )
        return self.command_long(mavutil.mavlink.MAV_CMD_DO_SET_MODE, base, main, sub, tick=tick)

    def arm(self, arm: bool = True, force: bool = False, tick: Any = None) -> int | None:
        """COMPONENT_ARM_DISARM; ``force`` sends PX4's magic 21196."""
        return self.command_long(
            mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
            1.0 if arm else 0.0,
            21196.0 if force else 0.0,
            tick=tick,
        )

    def send_attitude(self, roll_rad: float, pitch_rad: float, yaw_rad: float, thrust: float) -> None:
        """SET_ATTITUDE_TARGET with rates ignored (type_mask 7), q from NED Euler angles, as MAVSDK does."""
        cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
        cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
        cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
        q = [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
        self.conn.mav.set_attitude_target_send(self.time_boot_ms(), 1, 1, 7, q, 0.0, 0.0, 0.0, thrust)
