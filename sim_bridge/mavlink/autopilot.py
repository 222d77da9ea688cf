"""The PX4 SITL MAVLink presentation: two UDP links that real PX4 clients cannot tell from PX4.

``MavlinkAutopilot.service()`` is called by the server loop every 1-4 ms. It reads every pending datagram
on both links (non-blocking), parses them robustly, applies signing, forwards the onboard computer's
traffic, handles the message, then sends every telemetry stream that is due at ``sim.time_s``.

Behaviour and values follow ``shared/reference/px4_mavlink.md``: HEARTBEAT encoding (section 2), stream
rates (3.1), SYS_STATUS health bits (3.3), commands and ACKs (4), offboard setpoints (5.1, 5.2) and
signing (6). The project is ENU/FLU inside; every NED/FRD value on the wire goes through
``sim_bridge.frames``.
"""

from __future__ import annotations

import logging
import math
import struct
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as M

from sim_bridge import frames
from sim_bridge.mavlink.config import MavlinkConfig, load_signing_key
from sim_bridge.mavlink.link import MavlinkLink, is_signed
from sim_bridge.px4.commander import (
    FORCE_MAGIC,
    Commander,
    CommandResult,
    MavResult,
    mode_from_base_mode,
)
from sim_bridge.px4.params import SPECS, ParamError, Params
from sim_bridge.state import AttitudeSetpoint, BodyRateSetpoint, PositionSetpoint, Setpoint, VehicleState

_LOG = logging.getLogger(__name__)

COMP_ID_ONBOARD_COMPUTER = 191
# Messages that must carry a valid signature on a link with a key (reference section 6, DESIGN.md): every
# message that commands, steers, reconfigures or re-keys the vehicle, handled here or not (an unhandled one is
# still counted as an attack rather than as an unknown message). Read-only requests (PARAM_REQUEST_*, PING,
# MISSION_REQUEST_LIST) may stay unsigned: their answers go to the authenticated peer, never to the requester.
_SIGNED_ONLY = frozenset(
    {
        M.MAVLINK_MSG_ID_COMMAND_LONG,
        M.MAVLINK_MSG_ID_COMMAND_INT,
        M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
        M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
        M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
        M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
        M.MAVLINK_MSG_ID_SET_MODE,
        M.MAVLINK_MSG_ID_PARAM_SET,
        M.MAVLINK_MSG_ID_PARAM_MAP_RC,
        M.MAVLINK_MSG_ID_MANUAL_CONTROL,
        M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE,
        M.MAVLINK_MSG_ID_MISSION_COUNT,
        M.MAVLINK_MSG_ID_MISSION_ITEM,
        M.MAVLINK_MSG_ID_MISSION_ITEM_INT,
        M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
        M.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
        M.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST,
        M.MAVLINK_MSG_ID_SET_HOME_POSITION,
        M.MAVLINK_MSG_ID_SET_GPS_GLOBAL_ORIGIN,
        M.MAVLINK_MSG_ID_SETUP_SIGNING,
    }
)
# Counter of each signature verdict (MavlinkLink.verify_signature); "signature_rejected" is their sum.
_SIGNATURE_COUNTERS = {
    "unsigned": "signature_unsigned",
    "bad_signature": "signature_bad",
    "replay": "signature_replay",
    "stale": "signature_stale",
}
# Known messages that need no answer from an autopilot (peers' heartbeats, telemetry, ACKs, RC).
_IGNORED = frozenset(
    {
        "HEARTBEAT",
        "SYSTEM_TIME",
        "STATUSTEXT",
        "NAMED_VALUE_FLOAT",
        "NAMED_VALUE_INT",
        "DEBUG_FLOAT_ARRAY",
        "DEBUG_VECT",
        "COMMAND_ACK",
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
        "REQUEST_DATA_STREAM",
        "RADIO_STATUS",
        "MISSION_ACK",
    }
)

# PX4 capability bits (mavlink_main.cpp send_autopilot_capabilities), without FTP: there is no MAVLink FTP.
AUTOPILOT_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | 256  # SET_ACTUATOR_TARGET (renamed RESERVED2 in current common.xml; PX4 still sets it)
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
# flight_sw_version = major << 24 | minor << 16 | patch << 8 | type (255 = FIRMWARE_VERSION_TYPE_OFFICIAL).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
# The "git hash" this SITL reports: 10 hex digits, as PX4 keeps only the first 5 bytes of its hash.
FLIGHT_SW_GIT_HASH = "4c5053494d"  # "LPSIM" in ASCII
# The vendor version PX4 reports unless a vendor release tag is set: none, 0.0.0.
FLIGHT_SW_VENDOR_VERSION = (0, 0, 0)


def _custom_version_bytes(git_hash: str, vendor: tuple[int, int, int] | None) -> list[int]:
    """PX4's uint8[8] *_custom_version: the git hash as a little-endian uint64, vendor in bytes 0-2.

    PX4 (mavlink_main.cpp send_autopilot_capabilities) parses the hash's first 16 hex digits into a uint64,
    masks it to its top 5 bytes and memcpy's it, then, for flight_custom_version only, overwrites bytes 0-2
    with the vendor version (patch, minor, major). MAVSDK's info plugin decodes exactly this layout (vendor
    major/minor/patch = bytes 2/1/0, git hash = the bytes read from the top), so any other content shows up
    there as a nonsense vendor version.
    """
    binary = int(git_hash.ljust(16, "0")[:16], 16) & 0xFFFF_FFFF_FF00_0000
    out = list(binary.to_bytes(8, "little"))
    if vendor is not None:
        major, minor, patch = vendor
        out[0:3] = [patch & 0xFF, minor & 0xFF, major & 0xFF]
    return out


# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR): what MAVSDK reads for health, plus the battery.
_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
_EXTENSION_USED = 0x80000000

# ATTITUDE_TARGET_TYPEMASK bits (reference 5.1); spelled out because older dialects lack THRUST_BODY_SET.
_ATT_IGNORE_ROLL_RATE = 1
_ATT_IGNORE_PITCH_RATE = 2
_ATT_IGNORE_YAW_RATE = 4
_ATT_THRUST_BODY_SET = 32
_ATT_IGNORE_THROTTLE = 64
_ATT_IGNORE_ATTITUDE = 128

_EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH
# Geomagnetic field at the PX4 SITL home (Zurich), NED, gauss.
_MAG_NED_GAUSS = np.array([0.216, 0.017, 0.421])
_UINT16_MAX = 0xFFFF
_INT16_MAX = 0x7FFF

# Default stream rates, Hz, by message name (reference 3.1: onboard mode; normal mode for the GCS link).
ONBOARD_RATES_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "HIGHRES_IMU": 50.0,
    "ALTITUDE": 10.0,
    "SCALED_PRESSURE": 1.0,
    "GLOBAL_POSITION_INT": 50.0,
    "HOME_POSITION": 0.5,
    "BATTERY_STATUS": 0.5,
    "TIMESYNC": 10.0,
    "ATTITUDE_TARGET": 10.0,
    "GPS_RAW_INT": 10.0,
    "VFR_HUD": 10.0,
    "SERVO_OUTPUT_RAW": 10.0,
    "SYSTEM_TIME": 1.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
}
GCS_RATES_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 15.0,
    "ATTITUDE_QUATERNION": 10.0,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 1.0,
    "HOME_POSITION": 0.5,
    "GPS_RAW_INT": 1.0,
    "BATTERY_STATUS": 0.5,
    "VFR_HUD": 4.0,
    "SYSTEM_TIME": 1.0,
    "ATTITUDE_TARGET": 2.0,
    "SERVO_OUTPUT_RAW": 1.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
}
GCS_SITL_EXTRAS_HZ: Mapping[str, float] = {
    "LOCAL_POSITION_NED": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ATTITUDE_TARGET": 50.0,
    "SERVO_OUTPUT_RAW": 50.0,
}


class BatteryLike(Protocol):
    """The battery figures the telemetry reports (``sim_bridge.px4.battery.Battery`` fits)."""

    @property
    def voltage_v(self) -> float: ...
    @property
    def current_a(self) -> float: ...
    @property
    def remaining_frac(self) -> float: ...
    @property
    def cell_voltages_v(self) -> Sequence[float]: ...


class SimLike(Protocol):
    """What the MAVLink layer reads from the simulator (``sim_bridge.simulator.Simulator`` fits)."""

    @property
    def time_s(self) -> float: ...
    @property
    def time_us(self) -> int: ...
    @property
    def params(self) -> Params: ...
    @property
    def commander(self) -> Commander: ...
    @property
    def estimated_state(self) -> VehicleState: ...
    @property
    def attitude_target(self) -> AttitudeSetpoint | None: ...
    @property
    def collective_thrust_norm(self) -> float: ...
    @property
    def motor_outputs(self) -> Any: ...
    @property
    def battery(self) -> BatteryLike: ...
    @property
    def home_enu_m(self) -> Any: ...
    def submit_setpoint(self, setpoint: Setpoint) -> None: ...


def _f(value: float) -> float:
    """Returns 0.0 for NaN/inf command params (MAVSDK sends NaN for "unset")."""
    return value if math.isfinite(value) else 0.0


def _int_param(value: float) -> int:
    return round(_f(value))


def _text(value: Any) -> str:
    if isinstance(value, bytes | bytearray):
        return value.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(value).split("\x00", 1)[0]


def int32_to_float_bytewise(value: int) -> float:
    """PX4's PARAM_VALUE encoding of an INT32: the int's bytes memcpy'd into the float field."""
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def float_to_int32_bytewise(value: float) -> int:
    """Decodes a bytewise-encoded INT32 from a PARAM_SET float field."""
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


def _rotate_to_body(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Expresses a world vector in the body frame of a body-to-world quaternion (R(q)^T v)."""
    w = float(q_wxyz[0])
    u = -np.asarray(q_wxyz[1:4], dtype=np.float64)  # the conjugate rotates world -> body
    uv = np.cross(u, v)
    return v + 2.0 * (w * uv + np.cross(u, uv))


def _euler_ned_frd(q: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX, rad) of a NED->FRD quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class _Stream:
    __slots__ = ("default_interval_s", "interval_s", "next_due_s")

    def __init__(self, interval_s: float | None) -> None:
        self.default_interval_s = interval_s
        self.interval_s = interval_s
        self.next_due_s = 0.0


def _intervals(rates_hz: Mapping[str, float]) -> dict[str, float | None]:
    return {name: (1.0 / hz if hz > 0.0 else None) for name, hz in rates_hz.items()}


class MavlinkAutopilot:
    """PX4's ``mavlink`` module for SITL instance 0: the onboard/API link and the GCS link.

    Args:
        sim: the simulator (see :class:`SimLike` for the attributes used).
        config: ports, ids, home, signing keys and rate overrides.
        onboard_link: an open link to use as the onboard link instead of the UDP one the config describes
            (a serial line: ``sim_bridge.mavlink.serial_link``); the autopilot owns it and closes it.

    Raises:
        OSError: a port cannot be bound, or a signing key file cannot be read or is too open.
        ValueError: a signing key file does not hold a 32-byte key, or a rate override names an unknown
            stream.
    """

    def __init__(
        self, sim: SimLike, config: MavlinkConfig | None = None, onboard_link: MavlinkLink | None = None
    ) -> None:
        self._sim = sim
        self._cfg = config or MavlinkConfig()
        cfg = self._cfg
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "received",
                "malformed",
                "unknown_msg",
                "unhandled_msg",
                "not_for_us",
                "unsupported_cmd",
                "signature_rejected",
                *_SIGNATURE_COUNTERS.values(),
                "forwarded",
                "sent",
                "send_errors",
                "invalid_setpoint",
                "ignored_setpoint",
                "param_rejected",
                "handler_error",
            ),
            0,
        )
        self._builders: dict[str, Callable[[], M.MAVLink_message | None]] = {
            "HEARTBEAT": self._heartbeat,
            "SYS_STATUS": self._sys_status,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "ATTITUDE": self._attitude,
            "ATTITUDE_QUATERNION": self._attitude_quaternion,
            "LOCAL_POSITION_NED": self._local_position_ned,
            "ODOMETRY": self._odometry,
            "HIGHRES_IMU": self._highres_imu,
            "ALTITUDE": self._altitude,
            "SCALED_PRESSURE": self._scaled_pressure,
            "GLOBAL_POSITION_INT": self._global_position_int,
            "HOME_POSITION": self._home_position,
            "BATTERY_STATUS": self._battery_status,
            "TIMESYNC": self._timesync_request,
            "ATTITUDE_TARGET": self._attitude_target,
            "GPS_RAW_INT": self._gps_raw_int,
            "VFR_HUD": self._vfr_hud,
            "SERVO_OUTPUT_RAW": self._servo_output_raw,
            "SYSTEM_TIME": self._system_time,
            "GPS_GLOBAL_ORIGIN": self._gps_global_origin,
            "AUTOPILOT_VERSION": self._autopilot_version,
            "FLIGHT_INFORMATION": self._flight_information,
        }
        self._name_by_id: dict[int, str] = {}
        for msg_id, cls in M.mavlink_map.items():
            if cls.msgname in self._builders:
                self._name_by_id[msg_id] = cls.msgname
        onboard_rates = dict(ONBOARD_RATES_HZ)
        onboard_rates.update(cfg.onboard_rates_hz)
        gcs_rates = dict(GCS_RATES_HZ)
        if cfg.gcs_sitl_extras:
            gcs_rates.update(GCS_SITL_EXTRAS_HZ)
        gcs_rates.update(cfg.gcs_rates_hz)
        for name in (*onboard_rates, *gcs_rates):
            if name not in self._builders:
                raise ValueError(f"unknown MAVLink stream {name!r}")

        onboard_key = load_signing_key(cfg.onboard_signing_key_path) if cfg.onboard_signing_key_path else None
        gcs_key = load_signing_key(cfg.gcs_signing_key_path) if cfg.gcs_signing_key_path else None
        self.onboard = onboard_link or MavlinkLink(
            "onboard",
            cfg.host,
            cfg.onboard_bind_port,
            cfg.onboard_remote_port,
            cfg.sysid,
            cfg.compid,
            onboard_key,
            link_id=0,
        )
        self.gcs: MavlinkLink | None = None
        if cfg.gcs_enabled:
            try:
                # One key on both links (the usual set-up: one key per vehicle) means one replay table: a
                # signed frame captured on one link must count as a replay on the other, not as a new stream.
                shared = gcs_key is not None and self.onboard.has_key(gcs_key)
                self.gcs = MavlinkLink(
                    "gcs",
                    cfg.host,
                    cfg.gcs_bind_port,
                    cfg.gcs_remote_port,
                    cfg.sysid,
                    cfg.compid,
                    gcs_key,
                    1,
                    stream_timestamps=self.onboard.stream_timestamps if shared else None,
                )
            except OSError:
                self.onboard.close()
                raise
        self._streams: dict[MavlinkLink, dict[str, _Stream]] = {
            self.onboard: {n: _Stream(i) for n, i in _intervals(onboard_rates).items()}
        }
        if self.gcs is not None:
            self._streams[self.gcs] = {n: _Stream(i) for n, i in _intervals(gcs_rates).items()}
        # The configured lat/lon/alt is where home is at boot; every other point maps flat-earth around it.
        self._geo_origin_enu_m: np.ndarray | None = None
        self._last_time_s = -math.inf
        self._statustext_id = 0
        self._cache: dict[str, M.MAVLink_message | None] = {}
        self._closed = False

    # ------------------------------------------------------------------ public API

    @property
    def links(self) -> list[MavlinkLink]:
        """The open links, onboard first."""
        return [self.onboard] if self.gcs is None else [self.onboard, self.gcs]

    def service(self) -> None:
        """Handles every pending datagram on both links, then sends the streams due at ``sim.time_s``."""
        if self._closed:
            return
        now_s = self._sim.time_s
        if self._geo_origin_enu_m is None:
            self._geo_origin_enu_m = np.array(self._sim.home_enu_m, dtype=np.float64)
        if now_s < self._last_time_s:
            # The simulator was reset: restart every schedule from the new time.
            for streams in self._streams.values():
                for stream in streams.values():
                    stream.next_due_s = now_s
        self._last_time_s = now_s
        self._cache = {}
        for link in self.links:
            link.refresh_signing_clock()
            for datagram in link.receive(self._cfg.max_datagrams_per_service):
                self._handle_datagram(link, datagram.data, datagram.source)
        self._send_events()
        self._send_due_streams(now_s)
        self.counters["sent"] = sum(link.sent for link in self.links)
        self.counters["send_errors"] = sum(link.send_errors for link in self.links)

    def close(self) -> None:
        """Closes both links (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for link in self.links:
            link.close()

    def stream_rate_hz(self, link: MavlinkLink, name: str) -> float:
        """Returns the current rate of a stream on a link (0 when off or unknown)."""
        stream = self._streams[link].get(name)
        if stream is None or stream.interval_s is None:
            return 0.0
        return 1.0 / stream.interval_s

    # ------------------------------------------------------------------ receiving

    def _handle_datagram(self, link: MavlinkLink, data: bytes, source: tuple[str, int]) -> None:
        msgs, extra_bad = link.parse(data)
        self.counters["malformed"] += extra_bad
        for msg in msgs:
            msg_type = msg.get_type()
            if msg_type == "BAD_DATA":
                self.counters["malformed"] += 1
                continue
            self.counters["received"] += 1
            if msg_type.startswith("UNKNOWN"):
                # Not in the dialect, so its CRC could not be checked: random bytes decode this way too.
                # Dropped, and never taken as a new peer address.
                self.counters["unknown_msg"] += 1
                continue
            msg_id = msg.get_msgId()
            authenticated = True
            if link.signing_enabled:
                verdict = link.verify_signature(msg) if is_signed(msg) else "unsigned"
                if verdict and (verdict != "unsigned" or msg_id in _SIGNED_ONLY):
                    self.counters["signature_rejected"] += 1
                    self.counters[_SIGNATURE_COUNTERS[verdict]] += 1
                    continue
                authenticated = not verdict
            if authenticated:
                # With a key, only a correctly signed sender may redirect the link's replies.
                link.peer = source
                # Only authenticated traffic is forwarded: an unsigned frame must not reach the other side
                # as if the autopilot had vouched for it.
                self._forward(link, msg)
            try:
                self._dispatch(link, msg)
            except Exception:
                # The flight loop never raises on input; a handler bug is counted and logged, not fatal.
                self.counters["handler_error"] += 1
                _LOG.exception("error handling %s on the %s link", msg_type, link.name)

    def _forward(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        """PX4 ``-f`` forwarding between the onboard computer (component 191) and the GCS."""
        if self.gcs is None:
            return
        if link is self.onboard and msg.get_srcComponent() == COMP_ID_ONBOARD_COMPUTER:
            if self.gcs.send_raw(msg.get_msgbuf()):
                self.counters["forwarded"] += 1
        elif (
            link is self.gcs
            and getattr(msg, "target_component", None) == COMP_ID_ONBOARD_COMPUTER
            and self.onboard.send_raw(msg.get_msgbuf())
        ):
            self.counters["forwarded"] += 1

    def _for_us(self, msg: M.MAVLink_message) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        ok = ts in (0, self._cfg.sysid) and tc in (0, self._cfg.compid)
        if not ok:
            self.counters["not_for_us"] += 1
        return bool(ok)

    def _dispatch(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        t = msg.get_type()
        if t in _IGNORED:
            return
        handler = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local_ned,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_COUNT": self._on_mission_count,
        }.get(t)
        if handler is None:
            self.counters["unhandled_msg"] += 1
            return
        handler(link, msg)

    # ------------------------------------------------------------------ commands

    def _ack(self, link: MavlinkLink, msg: M.MAVLink_message, command: int, result: int) -> None:
        # PX4 acknowledges to the sender (acknowledge(msg->sysid, msg->compid, ...)); MAVSDK drops others.
        link.send(
            M.MAVLink_command_ack_message(
                command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_command_long(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(link, msg, int(msg.command), params, altitude_is_relative=False)

    def _on_command_int(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        relative = msg.frame in (
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            M.MAV_FRAME_LOCAL_NED,
        )
        self._command(link, msg, int(msg.command), params, altitude_is_relative=relative)

    def _command(
        self,
        link: MavlinkLink,
        msg: M.MAVLink_message,
        command: int,
        p: tuple[float, ...],
        altitude_is_relative: bool,
    ) -> None:
        """Executes one command and ACKs it to its sender. Retries are idempotent (the commander is)."""
        sim, cmdr = self._sim, self._sim.commander
        now = sim.time_s
        result: CommandResult | int
        follow_up: str | None = None
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _int_param(p[1]) == FORCE_MAGIC
            if p[0] == 1.0:
                result = cmdr.arm(now, force=force)
            elif p[0] == 0.0:
                result = cmdr.disarm(now, force=force)
            else:
                result = MavResult.DENIED
        elif command == M.MAV_CMD_DO_SET_MODE:
            base = _int_param(p[0]) & 0xFF
            if base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                # PX4 casts param2/param3 to uint8: the main and sub modes as small integers.
                main, sub = _int_param(p[1]) & 0xFF, _int_param(p[2]) & 0xFF
            else:
                main, sub = mode_from_base_mode(base)
            result = cmdr.set_mode(main, sub, now)
        elif command == M.MAV_CMD_NAV_TAKEOFF:
            alt = p[6]
            above_home: float | None = None
            if math.isfinite(alt):
                above_home = alt if altitude_is_relative else alt - self._home_alt_amsl_m()
            result = cmdr.takeoff(now, above_home)
        elif command == M.MAV_CMD_NAV_LAND:
            result = cmdr.land(now)
        elif command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = cmdr.rtl(now)
        elif command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_message_interval(link, _int_param(p[0]), p[1])
        elif command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = self._name_by_id.get(_int_param(p[0]))
            result = MavResult.ACCEPTED
            follow_up = "MESSAGE_INTERVAL" if name is not None else None
            if name is None:
                result = MavResult.DENIED
        elif command == M.MAV_CMD_REQUEST_MESSAGE:
            name = self._name_by_id.get(_int_param(p[0]))
            result = MavResult.ACCEPTED if name is not None else MavResult.DENIED
            follow_up = name
        elif command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, follow_up = MavResult.ACCEPTED, "AUTOPILOT_VERSION"
        elif command == M.MAV_CMD_GET_HOME_POSITION:
            result, follow_up = MavResult.ACCEPTED, "HOME_POSITION"
        elif command == M.MAV_CMD_REQUEST_FLIGHT_INFORMATION:
            # Deprecated, but PX4 still maps it onto REQUEST_MESSAGE(FLIGHT_INFORMATION).
            result, follow_up = MavResult.ACCEPTED, "FLIGHT_INFORMATION"
        else:
            self.counters["unsupported_cmd"] += 1
            result = MavResult.UNSUPPORTED
        code = result.result if isinstance(result, CommandResult) else int(result)
        self._ack(link, msg, command, code)
        if follow_up == "MESSAGE_INTERVAL":
            name = self._name_by_id[_int_param(p[0])]
            stream = self._streams[link].get(name)
            interval_us = (
                -1 if stream is None or stream.interval_s is None else round(stream.interval_s * 1e6)
            )
            # SET_MESSAGE_INTERVAL takes any float; the reply's interval_us is an int32 (pack would raise).
            interval_us = min(interval_us, 0x7FFFFFFF)
            link.send(M.MAVLink_message_interval_message(_int_param(p[0]), interval_us))
        elif follow_up is not None:
            built = self._builders[follow_up]()
            if built is not None:
                link.send(built)
        # Refusals show up as STATUSTEXT right away, as PX4's events do.
        self._send_events()

    def _set_message_interval(self, link: MavlinkLink, msg_id: int, interval_us: float) -> int:
        name = self._name_by_id.get(msg_id)
        if name is None or name in ("HEARTBEAT", "AUTOPILOT_VERSION"):
            # HEARTBEAT is a constant-rate stream on PX4; AUTOPILOT_VERSION is on request only.
            return MavResult.DENIED
        streams = self._streams[link]
        stream = streams.setdefault(name, _Stream(None))
        if not math.isfinite(interval_us):
            return MavResult.DENIED
        if interval_us < 0.0:
            stream.interval_s = None
        elif interval_us == 0.0:
            stream.interval_s = stream.default_interval_s
        else:
            stream.interval_s = interval_us * 1e-6
        stream.next_due_s = self._sim.time_s
        return MavResult.ACCEPTED

    def _on_set_mode(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        # SET_MODE has no target_component; PX4 checks only the system id.
        if msg.target_system not in (0, self._cfg.sysid):
            self.counters["not_for_us"] += 1
            return
        # PX4 turns SET_MODE into DO_SET_MODE: param1 = base_mode, main/sub unpacked from custom_mode.
        cm = int(msg.custom_mode)
        params = (
            float(msg.base_mode),
            float((cm >> 16) & 0xFF),
            float((cm >> 24) & 0xFF),
            0.0,
            0.0,
            0.0,
            0.0,
        )
        self._command(link, msg, M.MAV_CMD_DO_SET_MODE, params, altitude_is_relative=False)

    # ------------------------------------------------------------------ offboard setpoints

    def _on_set_attitude_target(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg) or int(self._sim.params["MAV_FWDEXTSP"]) != 1:
            return
        mask = int(msg.type_mask)
        use_attitude = not mask & _ATT_IGNORE_ATTITUDE
        use_rates = not mask & _ATT_IGNORE_ROLL_RATE and not (mask & _ATT_IGNORE_PITCH_RATE)
        thrust_body_set = bool(mask & _ATT_THRUST_BODY_SET)
        ignore_throttle = bool(mask & _ATT_IGNORE_THROTTLE)
        # thrust_body is a MAVLink 2 extension some dialect versions (pymavlink 2.4.50's) lack.
        thrust_body = getattr(msg, "thrust_body", None)
        if thrust_body_set and use_attitude and thrust_body is not None and len(thrust_body) == 3:
            thrust = -float(thrust_body[2])  # FRD body z, up is negative
        elif ignore_throttle:
            # PX4 leaves the zero-initialised thrust in place when told to ignore the throttle.
            thrust = 0.0
        else:
            thrust = float(msg.thrust)
        if not math.isfinite(thrust):
            self.counters["invalid_setpoint"] += 1
            return
        # Multicopter thrust is not reversible: the allocator clips to [0, 1].
        thrust = min(max(thrust, 0.0), 1.0)
        setpoint: Setpoint
        if use_attitude:
            q_ned = np.array(msg.q, dtype=np.float64)
            norm = float(np.linalg.norm(q_ned)) if np.all(np.isfinite(q_ned)) else 0.0
            if norm < 1e-6:
                self.counters["invalid_setpoint"] += 1
                return
            yaw_rate_ff = math.nan
            if not mask & _ATT_IGNORE_YAW_RATE:
                # PX4 uses body_yaw_rate as the yaw feed-forward (NED, clockwise); ENU yaw is anticlockwise.
                yaw_rate_ff = -float(msg.body_yaw_rate)
                if not math.isfinite(yaw_rate_ff):
                    yaw_rate_ff = math.nan
            setpoint = AttitudeSetpoint(frames.quat_ned_frd_to_enu_flu(q_ned / norm), thrust, yaw_rate_ff)
        elif use_rates:
            rates_frd = np.array(
                [
                    math.nan if mask & _ATT_IGNORE_ROLL_RATE else msg.body_roll_rate,
                    math.nan if mask & _ATT_IGNORE_PITCH_RATE else msg.body_pitch_rate,
                    math.nan if mask & _ATT_IGNORE_YAW_RATE else msg.body_yaw_rate,
                ],
                dtype=np.float64,
            )
            if np.any(np.isinf(rates_frd)):
                self.counters["invalid_setpoint"] += 1
                return
            setpoint = BodyRateSetpoint(frames.vec_frd_to_flu(rates_frd), thrust)
        else:
            # Neither attitude nor roll+pitch rates: PX4 publishes nothing, not even proof of life.
            self.counters["ignored_setpoint"] += 1
            return
        self._sim.submit_setpoint(setpoint)

    def _on_set_position_target_local_ned(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg) or int(self._sim.params["MAV_FWDEXTSP"]) != 1:
            return
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)

        def pick(bit: int, value: float) -> float:
            return math.nan if mask & bit else float(value)

        pos_ned = np.array([pick(1, msg.x), pick(2, msg.y), pick(4, msg.z)])
        vel = np.array([pick(8, msg.vx), pick(16, msg.vy), pick(32, msg.vz)])
        acc = np.array([pick(64, msg.afx), pick(128, msg.afy), pick(256, msg.afz)])
        yaw_ned = pick(1024, msg.yaw)
        yaw_rate_ned = pick(2048, msg.yaw_rate)
        values = np.concatenate([pos_ned, vel, acc, [yaw_ned, yaw_rate_ned]])
        if np.any(np.isinf(values)):
            self.counters["invalid_setpoint"] += 1
            return
        if np.all(np.isnan(values)):
            self.counters["ignored_setpoint"] += 1
            return
        if frame == M.MAV_FRAME_BODY_NED:
            if not np.all(np.isnan(pos_ned)):
                self.counters["invalid_setpoint"] += 1  # body-frame positions: PX4 does not support them
                return
            # BODY_NED velocities/accelerations are heading-aligned (forward, right, down): rotate by yaw.
            q_ned = frames.quat_enu_flu_to_ned_frd(self._sim.estimated_state.quat_enu_flu)
            heading = _euler_ned_frd(q_ned)[2]
            c, s = math.cos(heading), math.sin(heading)
            vel = np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]])
            acc = np.array([c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2]])
        elif frame != M.MAV_FRAME_LOCAL_NED:
            self.counters["invalid_setpoint"] += 1
            return
        setpoint = PositionSetpoint(
            position_enu_m=frames.vec_ned_to_enu(pos_ned),
            velocity_enu_m_s=frames.vec_ned_to_enu(vel),
            accel_enu_m_s2=frames.vec_ned_to_enu(acc),
            yaw_enu_rad=frames.yaw_ned_to_enu(yaw_ned) if math.isfinite(yaw_ned) else math.nan,
            yaw_rate_enu_rad_s=-yaw_rate_ned if math.isfinite(yaw_rate_ned) else math.nan,
        )
        self._sim.submit_setpoint(setpoint)

    # ------------------------------------------------------------------ parameters

    def _param_value(self, name: str) -> M.MAVLink_message:
        params = self._sim.params
        spec_is_int = _param_is_int(name)
        value = params[name]
        if spec_is_int:
            wire_value = int32_to_float_bytewise(int(value))
            wire_type = M.MAV_PARAM_TYPE_INT32
        else:
            wire_value, wire_type = float(value), M.MAV_PARAM_TYPE_REAL32
        return M.MAVLink_param_value_message(
            name.encode("ascii"), wire_value, wire_type, len(params), params.index(name)
        )

    def _on_param_request_list(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        for name in list(self._sim.params):
            link.send(self._param_value(name))

    def _on_param_request_read(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        params = self._sim.params
        index = int(msg.param_index)
        if index >= 0:
            if index >= len(params):
                self.counters["param_rejected"] += 1
                return
            link.send(self._param_value(params.name_at(index)))
            return
        name = _text(msg.param_id)
        if name == "_HASH_CHECK":
            # QGC asks for PX4's parameter hash first; it caches parameters by it.
            link.send(
                M.MAVLink_param_value_message(
                    b"_HASH_CHECK",
                    int32_to_float_bytewise(self._param_hash()),
                    M.MAV_PARAM_TYPE_UINT32,
                    len(params),
                    _UINT16_MAX,
                )
            )
            return
        if name not in set(params):
            self.counters["param_rejected"] += 1
            return
        link.send(self._param_value(name))

    def _param_hash(self) -> int:
        crc = 0
        params = self._sim.params
        for name in params:
            crc = zlib.crc32(name.encode("ascii") + struct.pack("<f", params[name]), crc)
        return struct.unpack("<i", struct.pack("<I", crc & 0xFFFFFFFF))[0]

    def _on_param_set(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        params = self._sim.params
        name = _text(msg.param_id)
        if name not in set(params):
            # PX4 stays silent for an unknown name (it only logs).
            self.counters["param_rejected"] += 1
            return
        raw = float(msg.param_value)
        if _param_is_int(name) and int(msg.param_type) != M.MAV_PARAM_TYPE_REAL32:
            value = float(float_to_int32_bytewise(raw))
        else:
            value = raw
        try:
            params.set(name, value)
        except ParamError:
            # Out of range / non-finite: PX4 answers with the unchanged value so the client sees the refusal.
            self.counters["param_rejected"] += 1
        link.send(self._param_value(name))

    # ------------------------------------------------------------------ small protocols

    def _on_ping(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            # A ping request: echo it addressed to the sender (PX4 handle_message_ping).
            link.send(
                M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())
            )

    def _on_timesync(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if msg.tc1 == 0:
            link.send(M.MAVLink_timesync_message(self._sim.time_us * 1000, msg.ts1))

    def _on_mission_request_list(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        mission_type = int(getattr(msg, "mission_type", 0))
        link.send(
            M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type)
        )

    def _on_mission_clear_all(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        link.send(
            M.MAVLink_mission_ack_message(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                M.MAV_MISSION_ACCEPTED,
                int(getattr(msg, "mission_type", 0)),
            )
        )

    def _on_mission_count(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        # Empty uploads (QGC clearing fence/rally) succeed; there is no mission storage for real items.
        result = M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_UNSUPPORTED
        link.send(
            M.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), result, int(getattr(msg, "mission_type", 0))
            )
        )

    # ------------------------------------------------------------------ sending

    def _send_events(self) -> None:
        for severity, text in self._sim.commander.drain_events():
            for chunk in self._statustext(severity, text):
                for link in self.links:
                    link.send(chunk)

    def _statustext(self, severity: int, text: str) -> list[M.MAVLink_message]:
        data = text.encode("ascii", errors="replace")
        if len(data) <= 50:
            return [M.MAVLink_statustext_message(severity, data, 0, 0)]
        # MAVLink 2 chunking: same id, increasing chunk_seq; the last chunk is shorter than 50 bytes.
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [data[i : i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        return [
            M.MAVLink_statustext_message(severity, c, self._statustext_id, seq)
            for seq, c in enumerate(chunks)
        ]

    def _send_due_streams(self, now_s: float) -> None:
        for link, streams in self._streams.items():
            for name, stream in streams.items():
                interval = stream.interval_s
                if interval is None or now_s < stream.next_due_s:
                    continue
                stream.next_due_s += interval
                if stream.next_due_s <= now_s:
                    # Fell behind (a pause or a time jump): skip the missed sends instead of bursting them.
                    stream.next_due_s = now_s + interval
                if name not in self._cache:
                    self._cache[name] = self._builders[name]()
                built = self._cache[name]
                if built is not None:
                    link.send(built)

    # ------------------------------------------------------------------ message builders

    def _time_boot_ms(self) -> int:
        return int(self._sim.time_s * 1000.0) & 0xFFFFFFFF

    def _enu_to_geo(self, p_enu: np.ndarray) -> tuple[float, float, float]:
        """Flat-earth lat (deg), lon (deg), alt AMSL (m) of a world ENU point."""
        origin = self._geo_origin_enu_m if self._geo_origin_enu_m is not None else np.zeros(3)
        d = np.asarray(p_enu, dtype=np.float64) - origin
        lat0 = self._cfg.home_lat_deg
        lat = lat0 + math.degrees(float(d[1]) / _EARTH_RADIUS_M)
        lon = self._cfg.home_lon_deg + math.degrees(
            float(d[0]) / (_EARTH_RADIUS_M * math.cos(math.radians(lat0)))
        )
        return lat, lon, self._cfg.home_alt_amsl_m + float(d[2])

    def _home_alt_amsl_m(self) -> float:
        return self._enu_to_geo(np.asarray(self._sim.home_enu_m, dtype=np.float64))[2]

    def _heartbeat(self) -> M.MAVLink_message:
        c = self._sim.commander
        return M.MAVLink_heartbeat_message(
            int(self._sim.params["MAV_TYPE"]),
            M.MAV_AUTOPILOT_PX4,
            c.base_mode(),
            c.custom_mode(),
            c.system_status(),
            3,
        )

    def _sys_status(self) -> M.MAVLink_message:
        sim = self._sim
        present = _SENSORS | _PREARM | _EXTENSION_USED
        health = _SENSORS | _EXTENSION_USED
        if sim.commander.arming_check(sim.time_s).accepted:
            health |= _PREARM
        battery = sim.battery
        if battery.remaining_frac < sim.params["BAT_CRIT_THR"]:
            health &= ~M.MAV_SYS_STATUS_SENSOR_BATTERY
        errors = min(self.counters["malformed"], _UINT16_MAX)
        return M.MAVLink_sys_status_message(
            present,
            present,
            health,
            250,
            min(round(battery.voltage_v * 1000.0), _UINT16_MAX - 1),
            min(round(battery.current_a * 100.0), _INT16_MAX),
            round(battery.remaining_frac * 100.0),
            0,
            errors,
            0,
            0,
            0,
            0,
        )

    def _extended_sys_state(self) -> M.MAVLink_message:
        return M.MAVLink_extended_sys_state_message(
            M.MAV_VTOL_STATE_UNDEFINED, int(self._sim.commander.landed_state)
        )

    def _attitude(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        roll, pitch, yaw = _euler_ned_frd(frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu))
        w = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        return M.MAVLink_attitude_message(
            self._time_boot_ms(), roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2])
        )

    def _attitude_quaternion(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        q = frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu)
        w = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        return M.MAVLink_attitude_quaternion_message(
            self._time_boot_ms(),
            float(q[0]),
            float(q[1]),
            float(q[2]),
            float(q[3]),
            float(w[0]),
            float(w[1]),
            float(w[2]),
            [0.0, 0.0, 0.0, 0.0],
        )

    def _local_position_ned(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        p = frames.vec_enu_to_ned(est.position_enu_m)
        v = frames.vec_enu_to_ned(est.velocity_enu_m_s)
        return M.MAVLink_local_position_ned_message(
            self._time_boot_ms(), float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]), float(v[2])
        )

    def _odometry(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        p = frames.vec_enu_to_ned(est.position_enu_m)
        q = frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu)
        v_body = frames.vec_flu_to_frd(
            _rotate_to_body(np.asarray(est.quat_enu_flu), np.asarray(est.velocity_enu_m_s, dtype=np.float64))
        )
        w = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        unknown_cov = [math.nan] + [0.0] * 20
        return M.MAVLink_odometry_message(
            self._sim.time_us,
            M.MAV_FRAME_LOCAL_NED,
            M.MAV_FRAME_BODY_FRD,
            float(p[0]),
            float(p[1]),
            float(p[2]),
            [float(c) for c in q],
            float(v_body[0]),
            float(v_body[1]),
            float(v_body[2]),
            float(w[0]),
            float(w[1]),
            float(w[2]),
            unknown_cov,
            unknown_cov,
            0,
            M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            100,
        )

    def _highres_imu(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        acc = frames.vec_flu_to_frd(est.specific_force_flu_m_s2)
        gyro = frames.vec_flu_to_frd(est.angular_velocity_flu_rad_s)
        q_ned = frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu)
        mag = _rotate_to_body(q_ned, _MAG_NED_GAUSS)
        alt = self._enu_to_geo(np.asarray(est.position_enu_m))[2]
        pressure_hpa = _pressure_hpa(alt)
        return M.MAVLink_highres_imu_message(
            self._sim.time_us,
            float(acc[0]),
            float(acc[1]),
            float(acc[2]),
            float(gyro[0]),
            float(gyro[1]),
            float(gyro[2]),
            float(mag[0]),
            float(mag[1]),
            float(mag[2]),
            pressure_hpa,
            0.0,
            alt,
            25.0,
            0x1BFF,  # acc, gyro, mag, abs pressure, pressure alt, temperature
            0,
        )

    def _altitude(self) -> M.MAVLink_message:
        # As PX4's ALTITUDE stream: monotonic = barometric altitude, local = -z of the local frame, relative =
        # above home. No distance sensor or terrain estimate, so terrain and bottom clearance are unknown (NaN).
        sim = self._sim
        up_m = float(sim.estimated_state.position_enu_m[2])
        amsl = self._enu_to_geo(np.asarray(sim.estimated_state.position_enu_m))[2]
        return M.MAVLink_altitude_message(
            sim.time_us,
            amsl,
            amsl,
            up_m,
            up_m - float(np.asarray(sim.home_enu_m)[2]),
            math.nan,
            math.nan,
        )

    def _scaled_pressure(self) -> M.MAVLink_message:
        # The barometer HIGHRES_IMU reports; no airspeed sensor, so no differential pressure.
        amsl = self._enu_to_geo(np.asarray(self._sim.estimated_state.position_enu_m))[2]
        return M.MAVLink_scaled_pressure_message(self._time_boot_ms(), _pressure_hpa(amsl), 0.0, 2500, 0)

    def _global_position_int(self) -> M.MAVLink_message:
        sim = self._sim
        est = sim.estimated_state
        lat, lon, alt = self._enu_to_geo(np.asarray(est.position_enu_m))
        rel = float(est.position_enu_m[2]) - float(np.asarray(sim.home_enu_m)[2])
        v = frames.vec_enu_to_ned(est.velocity_enu_m_s)
        heading = _euler_ned_frd(frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu))[2]
        hdg_cdeg = round(math.degrees(heading) % 360.0 * 100.0) % 36000
        return M.MAVLink_global_position_int_message(
            self._time_boot_ms(),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            round(rel * 1000.0),
            _clip_i16(v[0] * 100.0),
            _clip_i16(v[1] * 100.0),
            _clip_i16(v[2] * 100.0),
            hdg_cdeg,
        )

    def _home_position(self) -> M.MAVLink_message:
        home = np.asarray(self._sim.home_enu_m, dtype=np.float64)
        lat, lon, alt = self._enu_to_geo(home)
        p = frames.vec_enu_to_ned(home)
        return M.MAVLink_home_position_message(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            float(p[0]),
            float(p[1]),
            float(p[2]),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._sim.time_us,
        )

    def _gps_global_origin(self) -> M.MAVLink_message:
        # The local NED frame's origin is the world ENU origin.
        lat, lon, alt = self._enu_to_geo(np.zeros(3))
        return M.MAVLink_gps_global_origin_message(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), self._sim.time_us
        )

    def _battery_status(self) -> M.MAVLink_message:
        battery = self._sim.battery
        params = self._sim.params
        cells = [min(round(v * 1000.0), _UINT16_MAX - 1) for v in battery.cell_voltages_v][:10]
        voltages = cells + [_UINT16_MAX] * (10 - len(cells))
        frac = battery.remaining_frac
        if frac < params["BAT_EMERGEN_THR"]:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        elif frac < params["BAT_CRIT_THR"]:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif frac < params["BAT_LOW_THR"]:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_OK
        consumed = getattr(battery, "consumed_mah", None)
        return M.MAVLink_battery_status_message(
            0,
            M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO,
            _INT16_MAX,
            voltages,
            min(round(battery.current_a * 100.0), _INT16_MAX),
            -1 if consumed is None else round(float(consumed)),
            -1,
            round(frac * 100.0),
            0,
            charge_state,
            [0, 0, 0, 0],
            0,
            0,
        )

    def _timesync_request(self) -> M.MAVLink_message:
        # PX4's TIMESYNC stream is a request: tc1 = 0, ts1 = own boot time in ns.
        return M.MAVLink_timesync_message(0, self._sim.time_us * 1000)

    def _attitude_target(self) -> M.MAVLink_message | None:
        target = self._sim.attitude_target
        if target is None:
            return None
        q = frames.quat_enu_flu_to_ned_frd(np.asarray(target.quat_enu_flu, dtype=np.float64))
        yaw_rate = target.yaw_rate_ff_rad_s
        mask = _ATT_IGNORE_ROLL_RATE | _ATT_IGNORE_PITCH_RATE
        if not math.isfinite(yaw_rate):
            mask |= _ATT_IGNORE_YAW_RATE
            yaw_rate = 0.0
        return M.MAVLink_attitude_target_message(
            self._time_boot_ms(),
            mask,
            [float(c) for c in q],
            0.0,
            0.0,
            -float(yaw_rate),
            float(target.thrust_norm),
        )

    def _gps_raw_int(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        lat, lon, alt = self._enu_to_geo(np.asarray(est.position_enu_m))
        v = frames.vec_enu_to_ned(est.velocity_enu_m_s)
        ground_speed = math.hypot(float(v[0]), float(v[1]))
        cog = round(math.degrees(math.atan2(float(v[1]), float(v[0]))) % 360.0 * 100.0) % 36000
        return M.MAVLink_gps_raw_int_message(
            self._sim.time_us,
            M.GPS_FIX_TYPE_3D_FIX,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            70,
            100,
            min(round(ground_speed * 100.0), _UINT16_MAX - 1),
            cog if ground_speed > 0.2 else _UINT16_MAX,
            16,
            round(alt * 1000.0),
            500,
            800,
            200,
            0,
            0,
        )

    def _vfr_hud(self) -> M.MAVLink_message:
        est = self._sim.estimated_state
        lat_lon_alt = self._enu_to_geo(np.asarray(est.position_enu_m))
        v = np.asarray(est.velocity_enu_m_s, dtype=np.float64)
        speed = math.hypot(float(v[0]), float(v[1]))
        heading = _euler_ned_frd(frames.quat_enu_flu_to_ned_frd(est.quat_enu_flu))[2]
        throttle = round(min(max(self._sim.collective_thrust_norm, 0.0), 1.0) * 100.0)
        return M.MAVLink_vfr_hud_message(
            speed, speed, round(math.degrees(heading) % 360.0) % 360, throttle, lat_lon_alt[2], float(v[2])
        )

    def _servo_output_raw(self) -> M.MAVLink_message:
        outputs = [float(x) for x in np.asarray(self._sim.motor_outputs, dtype=np.float64).reshape(-1)][:16]
        armed = self._sim.commander.armed
        pwm = [round(1000.0 + 1000.0 * min(max(o, 0.0), 1.0)) if armed else 900 for o in outputs]
        pwm += [0] * (16 - len(pwm))
        return M.MAVLink_servo_output_raw_message(self._sim.time_us & 0xFFFFFFFF, 0, *pwm)

    def _system_time(self) -> M.MAVLink_message:
        return M.MAVLink_system_time_message(int(time.time() * 1e6), self._time_boot_ms())

    def _autopilot_version(self) -> M.MAVLink_message:
        return M.MAVLink_autopilot_version_message(
            AUTOPILOT_CAPABILITIES,
            FLIGHT_SW_VERSION,
            FLIGHT_SW_VERSION,
            0,
            0,
            _custom_version_bytes(FLIGHT_SW_GIT_HASH, FLIGHT_SW_VENDOR_VERSION),
            _custom_version_bytes(FLIGHT_SW_GIT_HASH, None),
            [0] * 8,  # os_custom_version: the POSIX SITL build has no OS git hash
            0,
            0,
            0x4C50_5349_4D00_0001,  # a fixed, non-zero board uid ("LPSIM")
            [0] * 18,
        )

    def _flight_information(self) -> M.MAVLink_message:
        # As PX4's FLIGHT_INFORMATION stream: despite the *_utc names, the times are microseconds since boot
        # (vehicle_status.armed_time / takeoff_time), 0 while disarmed or not yet airborne. MAVSDK's info
        # plugin subtracts them from time_boot_ms for its durations since arming and takeoff.
        cmdr = self._sim.commander
        armed_s = cmdr.armed_time_s
        takeoff_s = cmdr.takeoff_time_s
        return M.MAVLink_flight_information_message(
            self._time_boot_ms(),
            0 if armed_s is None else round(armed_s * 1e6),
            0 if takeoff_s is None else round(takeoff_s * 1e6),
            0,  # flight_uuid: PX4's COM_FLIGHT_UUID, which this SITL does not keep
        )


def _pressure_hpa(altitude_amsl_m: float) -> float:
    """Static pressure of the ISA standard atmosphere at ``altitude_amsl_m`` (what a barometer reads)."""
    return float(1013.25 * (1.0 - 2.25577e-5 * altitude_amsl_m) ** 5.25588)


def _clip_i16(value: float) -> int:
    return max(-0x8000, min(_INT16_MAX, round(float(value))))


def _param_is_int(name: str) -> bool:
    spec = SPECS.get(name)
    return bool(spec is not None and spec.is_int)
