"""What the operator knows about the vehicle: a pure state model fed MAVLink messages, no I/O.

``GcsState.update(msg, now)`` takes any parsed pymavlink message (live or replayed from a tlog) and the local
monotonic time it arrived; every age and rate is computed against an injected clock, so tests drive it with
scripted messages at known times. Only the watched system (default 1) counts: the autopilot is component 1,
the onboard computer component 191 (MAV_COMP_ID_ONBOARD_COMPUTER), whose messages PX4 forwards to the GCS link.

Frames: the wire is NED / FRD (PX4); the model keeps the NED values it was given and offers ENU views, the
project's frame (DESIGN.md), for display.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from groundstation.px4 import LANDED_STATE_NAMES, px4_mode_name

AUTOPILOT_COMPONENT = 1
ONBOARD_COMPONENT = 191
# DEBUG_FLOAT_ARRAY array_id and name the onboard runtime gives the latent vector.
LATENT_ARRAY_ID = 1
LATENT_ARRAY_NAME = "latent"
# NAMED_VALUE_FLOAT names the onboard runtime reports (onboard/runtime/health.py ``HealthReporter``).
HEALTH_NAMES = ("lidar_age", "state_age", "dl_miss", "scans", "fault", "goal_idx", "goal_dist")
# MAVLink 2 STATUSTEXT carries 50 characters; a shorter chunk is the last of a chunked text.
_STATUSTEXT_LEN = 50
# chunk_seq is a uint8, so no genuine text has more chunks; a few texts in flight at once is plenty. Both bound
# what a peer streaming full-length chunks can make the station hold.
_STATUSTEXT_MAX_CHUNKS = 256
_STATUSTEXT_MAX_OPEN = 16
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAV_AUTOPILOT_INVALID = 8


def _text(value: Any) -> str:
    """Returns a MAVLink char[] field as str (pymavlink gives str or bytes, NUL-padded)."""
    if isinstance(value, bytes | bytearray):
        value = bytes(value).decode("utf-8", "replace")
    return str(value).split("\x00", 1)[0]


@dataclass
class LinkState:
    """Heartbeats of one MAVLink component.

    Attributes:
        component: the component id watched.
        last_heartbeat_s: local time of the newest HEARTBEAT (None before the first).
        heartbeats: HEARTBEATs received.
        messages: any messages received from this component.
        mav_type: MAV_TYPE of the newest HEARTBEAT.
        autopilot: MAV_AUTOPILOT of the newest HEARTBEAT.
        system_status: MAV_STATE of the newest HEARTBEAT.
    """

    component: int
    last_heartbeat_s: float | None = None
    heartbeats: int = 0
    messages: int = 0
    mav_type: int = -1
    autopilot: int = -1
    system_status: int = -1

    def age_s(self, now: float) -> float:
        """Seconds since the newest HEARTBEAT (inf before the first)."""
        return math.inf if self.last_heartbeat_s is None else max(0.0, now - self.last_heartbeat_s)

    def connected(self, now: float, timeout_s: float) -> bool:
        """True while heartbeats keep coming (QGroundControl calls a link lost after a few silent seconds)."""
        return self.age_s(now) <= timeout_s


@dataclass(frozen=True, slots=True)
class StatusText:
    """One (reassembled) STATUSTEXT.

    Attributes:
        time_s: local arrival time of its last chunk.
        component: sender component (1 autopilot, 191 onboard).
        severity: MAV_SEVERITY.
        text: the message.
    """

    time_s: float
    component: int
    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class HealthValue:
    """One NAMED_VALUE_FLOAT as last received."""

    value: float
    time_s: float
    time_boot_ms: int


@dataclass
class GcsState:
    """The ground station's picture of one vehicle, updated message by message.

    Args:
        clock: monotonic clock used when ``update`` is called without ``now``.
        system_id: the vehicle's MAVLink system id.
        link_timeout_s: a component is "lost" after this long without a HEARTBEAT.
        setpoint_window_s: length of the sliding window of the ATTITUDE_TARGET rate.
        latent_size: how many of DEBUG_FLOAT_ARRAY's 58 floats are the latent (the decoder contract's size).
        statustext_max: STATUSTEXTs kept (oldest dropped).
    """

    clock: Callable[[], float] = time.monotonic
    system_id: int = 1
    link_timeout_s: float = 3.0
    setpoint_window_s: float = 1.0
    latent_size: int = 50
    statustext_max: int = 200

    autopilot: LinkState = field(default_factory=lambda: LinkState(AUTOPILOT_COMPONENT))
    onboard: LinkState = field(default_factory=lambda: LinkState(ONBOARD_COMPONENT))
    custom_mode: int | None = None
    base_mode: int = 0
    armed: bool = False
    landed_state: int = 0
    position_ned_m: npt.NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    velocity_ned_m_s: npt.NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    position_time_s: float | None = None
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    yaw_rad: float = math.nan
    battery_voltage_v: float = math.nan
    battery_current_a: float = math.nan
    battery_remaining_pct: float = math.nan
    home_alt_amsl_m: float | None = None
    health: dict[str, HealthValue] = field(default_factory=dict)
    statustexts: deque[StatusText] = field(default_factory=deque)
    statustext_count: int = 0
    latent: npt.NDArray[np.float32] | None = None
    latent_time_s: float | None = None
    latents_received: int = 0
    message_counts: dict[str, int] = field(default_factory=dict)
    ignored_messages: int = 0
    _setpoint_times: deque[float] = field(default_factory=deque, repr=False)
    _text_chunks: dict[tuple[int, int], tuple[int, list[str]]] = field(default_factory=dict, repr=False)

    # ---------------------------------------------------------------------------------------- updates

    def update(self, msg: Any, now: float | None = None) -> None:
        """Folds one parsed MAVLink message into the state.

        Args:
            msg: a pymavlink message (``get_type``, ``get_srcSystem``, ``get_srcComponent`` and its fields).
            now: local monotonic arrival time; ``clock()`` when None.
        """
        t = self.clock() if now is None else float(now)
        kind = msg.get_type()
        if kind == "BAD_DATA" or msg.get_srcSystem() != self.system_id:
            self.ignored_messages += 1
            return
        self.message_counts[kind] = self.message_counts.get(kind, 0) + 1
        comp = msg.get_srcComponent()
        if comp == AUTOPILOT_COMPONENT:
            self.autopilot.messages += 1
        elif comp == ONBOARD_COMPONENT:
            self.onboard.messages += 1
        handler = _HANDLERS.get(kind)
        if handler is not None:
            handler(self, msg, comp, t)

    def _on_heartbeat(self, msg: Any, comp: int, t: float) -> None:
        link = {AUTOPILOT_COMPONENT: self.autopilot, ONBOARD_COMPONENT: self.onboard}.get(comp)
        if link is None:
            return
        link.last_heartbeat_s = t
        link.heartbeats += 1
        link.mav_type = int(msg.type)
        link.autopilot = int(msg.autopilot)
        link.system_status = int(msg.system_status)
        # Only the autopilot's heartbeat says the vehicle's mode; the onboard one is MAV_AUTOPILOT_INVALID.
        if comp == AUTOPILOT_COMPONENT and int(msg.autopilot) != _MAV_AUTOPILOT_INVALID:
            self.custom_mode = int(msg.custom_mode)
            self.base_mode = int(msg.base_mode)
            self.armed = bool(self.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)

    def _on_extended_sys_state(self, msg: Any, comp: int, t: float) -> None:
        if comp == AUTOPILOT_COMPONENT:
            self.landed_state = int(msg.landed_state)

    def _on_local_position_ned(self, msg: Any, comp: int, t: float) -> None:
        if comp != AUTOPILOT_COMPONENT:
            return
        self.position_ned_m = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        self.velocity_ned_m_s = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        self.position_time_s = t

    def _on_attitude(self, msg: Any, comp: int, t: float) -> None:
        if comp == AUTOPILOT_COMPONENT:
            self.roll_rad, self.pitch_rad, self.yaw_rad = float(msg.roll), float(msg.pitch), float(msg.yaw)

    def _on_sys_status(self, msg: Any, comp: int, t: float) -> None:
        if comp != AUTOPILOT_COMPONENT:
            return
        # MAVLink's "unknown" sentinels: voltage UINT16_MAX, current -1, remaining -1.
        self.battery_voltage_v = math.nan if msg.voltage_battery == 0xFFFF else msg.voltage_battery / 1000.0
        self.battery_current_a = math.nan if msg.current_battery < 0 else msg.current_battery / 100.0
        self.battery_remaining_pct = math.nan if msg.battery_remaining < 0 else float(msg.battery_remaining)

    def _on_battery_status(self, msg: Any, comp: int, t: float) -> None:
        if comp != AUTOPILOT_COMPONENT:
            return
        cells = [v for v in msg.voltages if v != 0xFFFF]
        if cells:
            self.battery_voltage_v = sum(cells) / 1000.0
        if msg.current_battery >= 0:
            self.battery_current_a = msg.current_battery / 100.0
        if msg.battery_remaining >= 0:
            self.battery_remaining_pct = float(msg.battery_remaining)

    def _on_home_position(self, msg: Any, comp: int, t: float) -> None:
        if comp == AUTOPILOT_COMPONENT:
            self.home_alt_amsl_m = msg.altitude / 1000.0

    def _on_attitude_target(self, msg: Any, comp: int, t: float) -> None:
        if comp != AUTOPILOT_COMPONENT:
            return
        self._setpoint_times.append(t)
        self._trim_setpoints(t)

    def _on_named_value_float(self, msg: Any, comp: int, t: float) -> None:
        if comp == ONBOARD_COMPONENT:
            self.health[_text(msg.name)] = HealthValue(float(msg.value), t, int(msg.time_boot_ms))

    def _on_statustext(self, msg: Any, comp: int, t: float) -> None:
        text = _text(msg.text)
        chunk_id = int(getattr(msg, "id", 0) or 0)
        if chunk_id == 0:
            self._add_text(StatusText(t, comp, int(msg.severity), text))
            return
        key = (comp, chunk_id)
        if key not in self._text_chunks and len(self._text_chunks) >= _STATUSTEXT_MAX_OPEN:
            # The oldest unfinished text is shown as it stands rather than kept forever.
            oldest = next(iter(self._text_chunks))
            old_severity, old_parts = self._text_chunks.pop(oldest)
            self._add_text(StatusText(t, oldest[0], old_severity, "".join(old_parts)))
        severity, parts = self._text_chunks.get(key, (int(msg.severity), []))
        parts.append(text)
        if len(text) < _STATUSTEXT_LEN or len(parts) >= _STATUSTEXT_MAX_CHUNKS:
            # The short chunk closes the text (MAVLink 2 chunking).
            self._text_chunks.pop(key, None)
            self._add_text(StatusText(t, comp, severity, "".join(parts)))
        else:
            self._text_chunks[key] = (severity, parts)

    def _add_text(self, text: StatusText) -> None:
        self.statustexts.append(text)
        self.statustext_count += 1
        while len(self.statustexts) > self.statustext_max:
            self.statustexts.popleft()

    def _on_debug_float_array(self, msg: Any, comp: int, t: float) -> None:
        if comp != ONBOARD_COMPONENT or int(msg.array_id) != LATENT_ARRAY_ID:
            return
        # MAVLink 2 drops trailing zero bytes; pymavlink pads them back, so data always has 58 floats.
        data = np.asarray(msg.data, dtype=np.float32)
        if data.shape[0] < self.latent_size:
            return
        self.latent = data[: self.latent_size].copy()
        self.latent_time_s = t
        self.latents_received += 1

    # -------------------------------------------------------------------------------------------- views

    def _trim_setpoints(self, now: float) -> None:
        while self._setpoint_times and self._setpoint_times[0] <= now - self.setpoint_window_s:
            self._setpoint_times.popleft()

    def setpoint_rate_hz(self, now: float | None = None) -> float:
        """ATTITUDE_TARGET messages per second over the last ``setpoint_window_s`` (a sliding window)."""
        t = self.clock() if now is None else float(now)
        self._trim_setpoints(t)
        return sum(1 for s in self._setpoint_times if s <= t) / self.setpoint_window_s

    @property
    def mode(self) -> str:
        """The decoded PX4 mode ("OFFBOARD", "AUTO.LOITER", ...), "" before the first heartbeat."""
        return "" if self.custom_mode is None else px4_mode_name(self.custom_mode)

    @property
    def landed_state_name(self) -> str:
        """MAV_LANDED_STATE as a name ("ON_GROUND", "IN_AIR", ...)."""
        return LANDED_STATE_NAMES.get(self.landed_state, f"STATE{self.landed_state}")

    @property
    def position_enu_m(self) -> npt.NDArray[np.float64]:
        """Position in the project's ENU frame (east, north, up), NaN before the first LOCAL_POSITION_NED."""
        n, e, d = self.position_ned_m
        return np.array([e, n, -d])

    @property
    def velocity_enu_m_s(self) -> npt.NDArray[np.float64]:
        """Velocity, ENU."""
        n, e, d = self.velocity_ned_m_s
        return np.array([e, n, -d])

    @property
    def altitude_m(self) -> float:
        """Height above the local origin (up), m."""
        return float(-self.position_ned_m[2])

    @property
    def speed_m_s(self) -> float:
        """Ground-frame speed, m/s."""
        return float(np.linalg.norm(self.velocity_ned_m_s))

    def health_value(self, name: str) -> float:
        """The newest value of an onboard health figure, NaN if never received."""
        h = self.health.get(name)
        return math.nan if h is None else h.value

    def health_age_s(self, name: str, now: float | None = None) -> float:
        """Seconds since a health figure last arrived (inf if never)."""
        h = self.health.get(name)
        t = self.clock() if now is None else float(now)
        return math.inf if h is None else max(0.0, t - h.time_s)

    @property
    def goal_index(self) -> int | None:
        """The onboard mission's current goal index (from NAMED_VALUE_FLOAT goal_idx), None if unknown."""
        v = self.health_value("goal_idx")
        return None if not math.isfinite(v) else round(v)

    @property
    def goal_distance_m(self) -> float:
        """Distance to the current goal reported by the onboard computer (NaN if unknown)."""
        return self.health_value("goal_dist")

    def latent_age_s(self, now: float | None = None) -> float:
        """Seconds since the newest latent arrived (inf if none)."""
        t = self.clock() if now is None else float(now)
        return math.inf if self.latent_time_s is None else max(0.0, t - self.latent_time_s)

    def autopilot_connected(self, now: float | None = None) -> bool:
        """True while the autopilot's heartbeats arrive."""
        return self.autopilot.connected(self.clock() if now is None else now, self.link_timeout_s)

    def onboard_connected(self, now: float | None = None) -> bool:
        """True while the onboard computer's heartbeats arrive."""
        return self.onboard.connected(self.clock() if now is None else now, self.link_timeout_s)


_HANDLERS: dict[str, Callable[[GcsState, Any, int, float], None]] = {
    "HEARTBEAT": GcsState._on_heartbeat,
    "EXTENDED_SYS_STATE": GcsState._on_extended_sys_state,
    "LOCAL_POSITION_NED": GcsState._on_local_position_ned,
    "ATTITUDE": GcsState._on_attitude,
    "SYS_STATUS": GcsState._on_sys_status,
    "BATTERY_STATUS": GcsState._on_battery_status,
    "HOME_POSITION": GcsState._on_home_position,
    "ATTITUDE_TARGET": GcsState._on_attitude_target,
    "NAMED_VALUE_FLOAT": GcsState._on_named_value_float,
    "STATUSTEXT": GcsState._on_statustext,
    "DEBUG_FLOAT_ARRAY": GcsState._on_debug_float_array,
}
