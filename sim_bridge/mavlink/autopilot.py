"""The PX4 SITL MAVLink presentation: two UDP links that real PX4 clients cannot tell from PX4.

``MavlinkAutopilot.service()`` is called by the server loop every 1-4 ms. It reads every pending datagram
on both links (non-blocking), parses them robustly, applies signing, forwards the onboard computer's
traffic, handles the message, then sends every telemetry stream that is due at ``sim.time_s``.

Behaviour and values follow ``shared/reference/px4_mavlink.md``: HEARTBEAT encoding (section 2), stream
rates (3.1), SYS_STATUS health bits (3.3), commands and ACKs (4), offboard setpoints (5.1, 5.2) and
signing (6). The project is ENU/FLU inside; every NED/FRD value on the wire goes through
``sim_bridge.frames``.

The pieces: ``telemetry`` builds every message sent, ``streams`` holds their rates and schedule, ``setpoints``
decodes the offboard setpoints, ``param_encoding`` PX4's parameter wire format, ``ports`` what is read from
the simulator; this module receives, authenticates, forwards and dispatches, and runs the commands.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as M

from sim_bridge.mavlink.config import MavlinkConfig, load_signing_key
from sim_bridge.mavlink.link import MavlinkLink, is_signed
from sim_bridge.mavlink.param_encoding import (
    float_to_int32_bytewise,
    int32_to_float_bytewise,
    param_hash,
    param_is_int,
    param_value_message,
)
from sim_bridge.mavlink.ports import BatteryLike, SimLike
from sim_bridge.mavlink.setpoints import attitude_target_setpoint, position_target_setpoint
from sim_bridge.mavlink.streams import GCS_RATES_HZ, GCS_SITL_EXTRAS_HZ, ONBOARD_RATES_HZ, Stream, intervals
from sim_bridge.mavlink.telemetry import (
    AUTOPILOT_CAPABILITIES,
    FLIGHT_SW_GIT_HASH,
    FLIGHT_SW_VENDOR_VERSION,
    FLIGHT_SW_VERSION,
    Telemetry,
)
from sim_bridge.mavlink.wire import UINT16_MAX, int_param, text_field
from sim_bridge.px4.commander import FORCE_MAGIC, CommandResult, MavResult, mode_from_base_mode
from sim_bridge.px4.params import ParamError
from sim_bridge.state import Setpoint

__all__ = [
    "AUTOPILOT_CAPABILITIES",
    "COMP_ID_ONBOARD_COMPUTER",
    "FLIGHT_SW_GIT_HASH",
    "FLIGHT_SW_VENDOR_VERSION",
    "FLIGHT_SW_VERSION",
    "GCS_RATES_HZ",
    "GCS_SITL_EXTRAS_HZ",
    "ONBOARD_RATES_HZ",
    "BatteryLike",
    "MavlinkAutopilot",
    "SimLike",
    "float_to_int32_bytewise",
    "int32_to_float_bytewise",
]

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

# Commands whose only effect is a message sent after the ACK.
_REPLY_COMMANDS = {
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: "AUTOPILOT_VERSION",
    M.MAV_CMD_GET_HOME_POSITION: "HOME_POSITION",
    # Deprecated, but PX4 still maps it onto REQUEST_MESSAGE(FLIGHT_INFORMATION).
    M.MAV_CMD_REQUEST_FLIGHT_INFORMATION: "FLIGHT_INFORMATION",
}
# A command's result (a CommandResult or a MAV_RESULT) and the message to send after its ACK, if any.
_Outcome = tuple[CommandResult | int, str | None]
_CommandHandler = Callable[[MavlinkLink, tuple[float, ...], bool], _Outcome]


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
        self._telemetry = Telemetry(sim, cfg, self.counters)
        self._builders = self._telemetry.builders()
        self._commands: dict[int, _CommandHandler] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_NAV_LAND: self._cmd_land,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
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
        self._streams: dict[MavlinkLink, dict[str, Stream]] = {
            self.onboard: {n: Stream(i) for n, i in intervals(onboard_rates).items()}
        }
        if self.gcs is not None:
            self._streams[self.gcs] = {n: Stream(i) for n, i in intervals(gcs_rates).items()}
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
        if self._telemetry.geo_origin_enu_m is None:
            # The configured lat/lon/alt is where home is at boot; every other point maps flat-earth around it.
            self._telemetry.geo_origin_enu_m = np.array(self._sim.home_enu_m, dtype=np.float64)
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
        handler = self._commands.get(command)
        result: CommandResult | int
        follow_up: str | None
        if handler is not None:
            result, follow_up = handler(link, p, altitude_is_relative)
        elif command in _REPLY_COMMANDS:
            result, follow_up = MavResult.ACCEPTED, _REPLY_COMMANDS[command]
        else:
            self.counters["unsupported_cmd"] += 1
            result, follow_up = MavResult.UNSUPPORTED, None
        code = result.result if isinstance(result, CommandResult) else int(result)
        self._ack(link, msg, command, code)
        if follow_up == "MESSAGE_INTERVAL":
            self._send_message_interval(link, int_param(p[0]))
        elif follow_up is not None:
            built = self._builders[follow_up]()
            if built is not None:
                link.send(built)
        # Refusals show up as STATUSTEXT right away, as PX4's events do.
        self._send_events()

    # Each command handler returns (result, the message to send after the ACK or None).

    def _cmd_arm_disarm(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        cmdr, now = self._sim.commander, self._sim.time_s
        force = int_param(p[1]) == FORCE_MAGIC
        if p[0] == 1.0:
            return cmdr.arm(now, force=force), None
        if p[0] == 0.0:
            return cmdr.disarm(now, force=force), None
        return MavResult.DENIED, None

    def _cmd_set_mode(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        base = int_param(p[0]) & 0xFF
        if base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            # PX4 casts param2/param3 to uint8: the main and sub modes as small integers.
            main, sub = int_param(p[1]) & 0xFF, int_param(p[2]) & 0xFF
        else:
            main, sub = mode_from_base_mode(base)
        return self._sim.commander.set_mode(main, sub, self._sim.time_s), None

    def _cmd_takeoff(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        alt = p[6]
        above_home: float | None = None
        if math.isfinite(alt):
            above_home = alt if relative else alt - self._telemetry.home_alt_amsl_m()
        return self._sim.commander.takeoff(self._sim.time_s, above_home), None

    def _cmd_land(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        return self._sim.commander.land(self._sim.time_s), None

    def _cmd_rtl(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        return self._sim.commander.rtl(self._sim.time_s), None

    def _cmd_set_message_interval(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        return self._set_message_interval(link, int_param(p[0]), p[1]), None

    def _cmd_get_message_interval(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        if self._name_by_id.get(int_param(p[0])) is None:
            return MavResult.DENIED, None
        return MavResult.ACCEPTED, "MESSAGE_INTERVAL"

    def _cmd_request_message(self, link: MavlinkLink, p: tuple[float, ...], relative: bool) -> _Outcome:
        name = self._name_by_id.get(int_param(p[0]))
        return (MavResult.ACCEPTED if name is not None else MavResult.DENIED), name

    def _send_message_interval(self, link: MavlinkLink, msg_id: int) -> None:
        stream = self._streams[link].get(self._name_by_id[msg_id])
        interval_us = -1 if stream is None or stream.interval_s is None else round(stream.interval_s * 1e6)
        # SET_MESSAGE_INTERVAL takes any float; the reply's interval_us is an int32 (pack would raise).
        interval_us = min(interval_us, 0x7FFFFFFF)
        link.send(M.MAVLink_message_interval_message(msg_id, interval_us))

    def _set_message_interval(self, link: MavlinkLink, msg_id: int, interval_us: float) -> int:
        name = self._name_by_id.get(msg_id)
        if name is None or name in ("HEARTBEAT", "AUTOPILOT_VERSION"):
            # HEARTBEAT is a constant-rate stream on PX4; AUTOPILOT_VERSION is on request only.
            return MavResult.DENIED
        streams = self._streams[link]
        stream = streams.setdefault(name, Stream(None))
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
        self._submit(attitude_target_setpoint(msg))

    def _on_set_position_target_local_ned(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg) or int(self._sim.params["MAV_FWDEXTSP"]) != 1:
            return
        self._submit(position_target_setpoint(msg, self._sim.estimated_state.quat_enu_flu))

    def _submit(self, decoded: Setpoint | str) -> None:
        if isinstance(decoded, str):
            self.counters[decoded] += 1  # the decoder's reason for refusing it
            return
        self._sim.submit_setpoint(decoded)

    # ------------------------------------------------------------------ parameters

    def _param_value(self, name: str) -> M.MAVLink_message:
        return param_value_message(self._sim.params, name)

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
        name = text_field(msg.param_id)
        if name == "_HASH_CHECK":
            # QGC asks for PX4's parameter hash first; it caches parameters by it.
            link.send(
                M.MAVLink_param_value_message(
                    b"_HASH_CHECK",
                    int32_to_float_bytewise(param_hash(params)),
                    M.MAV_PARAM_TYPE_UINT32,
                    len(params),
                    UINT16_MAX,
                )
            )
            return
        if name not in set(params):
            self.counters["param_rejected"] += 1
            return
        link.send(self._param_value(name))

    def _on_param_set(self, link: MavlinkLink, msg: M.MAVLink_message) -> None:
        if not self._for_us(msg):
            return
        params = self._sim.params
        name = text_field(msg.param_id)
        if name not in set(params):
            # PX4 stays silent for an unknown name (it only logs).
            self.counters["param_rejected"] += 1
            return
        raw = float(msg.param_value)
        if param_is_int(name) and int(msg.param_type) != M.MAV_PARAM_TYPE_REAL32:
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
