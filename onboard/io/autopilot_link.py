"""MAVLink 2 link between the onboard runtime (component 191) and a PX4-style autopilot.

Everything that crosses this module is converted at the boundary: telemetry arrives in NED/FRD and leaves
``poll()`` as ENU/FLU samples (``onboard.messages``) through ``onboard.frames``; setpoints are sent exactly as
given (``send_attitude_target`` takes the MAVLink NED -> FRD quaternion; the caller converts with
``onboard.frames.quat_enu_flu_to_ned_frd``).

Who is listened to (``shared/reference/px4_mavlink.md`` sections 1-4):

* Telemetry, HEARTBEAT, STATUSTEXT and COMMAND_ACK are taken only from the configured autopilot
  ``(autopilot_sysid, autopilot_compid)``; everything else (other vehicles, cameras, the GCS traffic PX4
  forwards) is counted in ``stats.ignored_source``. A COMMAND_ACK addressed to another component is counted in
  ``stats.not_for_us`` (MAVSDK does the same).
* COMMAND_LONG / COMMAND_INT addressed to this component (or broadcast) are queued in
  ``PollResult.incoming_commands`` when they come from the autopilot or a ground station whose system id is in
  ``allowed_gcs_sysids``; the application answers them with ``send_command_ack``.
* Mission-protocol messages (MISSION_COUNT, MISSION_ITEM_INT, MISSION_REQUEST_LIST, ...) addressed to this
  component exactly (a mission for component 0 or the autopilot is not ours to answer) from the same senders are
  queued in ``PollResult.mission_messages``; ``onboard.mission_upload`` answers them and ``send_mission_message``
  sends the answers. Refused senders are counted in ``stats.rejected_mission_messages`` (and ``ignored_source``).
* The autopilot's GPS_GLOBAL_ORIGIN and HOME_POSITION set ``global_origin`` and ``home_alt_amsl_m`` (for goals
  sent in global frames).
* Non-finite telemetry (NaN/inf in a field the sample needs) is dropped and counted, never passed on.

Time: every sample carries the autopilot's own timestamp (``time_boot_ms`` / ``time_usec``, seconds since
the autopilot booted) and the local ``time.monotonic()`` at which it was read; ``onboard.estimation`` maps one
onto the other. Commands follow MAVSDK's policy: 0.5 s per attempt, 3 attempts, IN_PROGRESS extends the wait.
Nothing here blocks except ``wait`` and ``wait_for_heartbeat``, which are meant for start-up.

The parts, one job each (this module re-exports their public names): ``link_types`` (handles, poll results,
counters), ``link_telemetry`` (NED/FRD messages -> ENU/FLU samples), ``link_commands`` (retries, timeouts,
ACKs), ``link_statustext`` (chunking), ``link_signing`` (key file, signature check, pinned UDP peer),
``px4_modes`` (the PX4 mode table).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, ClassVar, Final

import numpy as np
import numpy.typing as npt
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from onboard.io import link_telemetry
from onboard.io.link_commands import CommandTracker
from onboard.io.link_signing import (
    PinnedUdpPeer,
    SignatureCheck,
    allow_unsigned,
    load_signing_key,
    signing_timestamp_now,
)
from onboard.io.link_statustext import STATUSTEXT_LEN, StatusTextAssembler, split_statustext
from onboard.io.link_types import (
    MISSION_PROTOCOL_TYPES,
    CommandHandle,
    CommandState,
    IncomingCommand,
    IncomingMissionMessage,
    LinkStats,
    PollResult,
)
from onboard.io.px4_modes import PX4_MODES, px4_custom_mode, px4_mode_name
from onboard.messages import AutopilotStatus, GeodeticOrigin

__all__ = [
    "MISSION_PROTOCOL_TYPES",
    "PX4_MODES",
    "AutopilotLink",
    "CommandHandle",
    "CommandState",
    "IncomingCommand",
    "IncomingMissionMessage",
    "LinkStats",
    "PollResult",
    "load_signing_key",
    "px4_custom_mode",
    "px4_mode_name",
]

MAV_COMP_ID_ONBOARD_COMPUTER: Final = 191
MAV_COMP_ID_AUTOPILOT1: Final = 1
# QGroundControl / MAVProxy (255) and MAVSDK (245) use these system ids by default.
DEFAULT_GCS_SYSIDS: Final = (255, 245)

# PX4's magic number for a forced arm/disarm (skip pre-arm checks / disarm in the air).
_FORCE_ARM_MAGIC: Final = 21196.0
_NAMED_VALUE_NAME_LEN: Final = 10
_DEBUG_FLOAT_ARRAY_LEN: Final = 58
_HEARTBEAT_PERIOD_S: Final = 1.0
# ATTITUDE_TARGET_TYPEMASK bits.
_IGNORE_BODY_RATES: Final = 1 | 2 | 4
_IGNORE_ROLL_PITCH_RATES: Final = 1 | 2
_MAX_MESSAGES_PER_POLL: Final = 2000


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class AutopilotLink:
    """The onboard computer's MAVLink connection to the autopilot. Single-threaded: one loop calls it."""

    def __init__(
        self,
        url: str = "udpin:0.0.0.0:14540",
        sysid: int = 1,
        compid: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        autopilot_sysid: int = 1,
        autopilot_compid: int = MAV_COMP_ID_AUTOPILOT1,
        signing_key_path: str | os.PathLike[str] | None = None,
        allowed_gcs_sysids: Iterable[int] = DEFAULT_GCS_SYSIDS,
        *,
        allowed_gcs_compids: Iterable[int] | None = None,
        baud: int = 921600,
        command_timeout_s: float = 0.5,
        command_attempts: int = 3,
        heartbeat_period_s: float = _HEARTBEAT_PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Opens the connection (it does not wait for the autopilot; see ``wait_for_heartbeat``).

        Args:
            url: pymavlink connection string: ``udpin:HOST:PORT`` (PX4 SITL's API link sends to 14540),
                ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, or a serial device ``/dev/ttyUSB0,921600``.
            sysid: Our system id (the vehicle's, as a companion computer).
            compid: Our component id (191, MAV_COMP_ID_ONBOARD_COMPUTER).
            autopilot_sysid: The autopilot's system id.
            autopilot_compid: The autopilot's component id.
            signing_key_path: File with the MAVLink 2 signing key (see ``load_signing_key``); None: no
                signing. With a key, outgoing messages are signed and unsigned/badly signed incoming ones are
                rejected.
            allowed_gcs_sysids: Ground-station system ids whose commands to this component are accepted.
            allowed_gcs_compids: If given, only these components of those systems (QGroundControl, MAVProxy
                and MAVSDK use 190); None: any component.
            baud: Serial baud rate when ``url`` is a device without ``,baud``.
            command_timeout_s: Wait for an ACK per attempt.
            command_attempts: Sends of one command before it times out.
            heartbeat_period_s: Period of our HEARTBEAT.
            clock: Monotonic clock (seconds); injectable for tests.

        Raises:
            OSError: If the connection cannot be opened.
            ValueError, PermissionError: From ``load_signing_key``.
        """
        if command_attempts < 1 or command_timeout_s <= 0.0:
            raise ValueError("need command_attempts >= 1 and command_timeout_s > 0")
        self.sysid = sysid
        self.compid = compid
        self.autopilot_sysid = autopilot_sysid
        self.autopilot_compid = autopilot_compid
        self.allowed_gcs_sysids = frozenset(allowed_gcs_sysids)
        self.allowed_gcs_compids = None if allowed_gcs_compids is None else frozenset(allowed_gcs_compids)
        self.stats = LinkStats()
        self.status: AutopilotStatus | None = None
        self.signing_enabled = False
        self._clock = clock
        self._heartbeat_period_s = heartbeat_period_s
        self._start_s = clock()
        self._next_heartbeat_s = self._start_s
        self._system_status = mavlink2.MAV_STATE_ACTIVE
        self._commands = CommandTracker(
            command_timeout_s, command_attempts, self.stats, self._send_command_long
        )
        self._backlog = PollResult()
        self._landed_state = mavlink2.MAV_LANDED_STATE_UNDEFINED
        self._heartbeat: tuple[int, int, int, float] | None = None  # base_mode, custom_mode, status, time
        self._statustext = StatusTextAssembler()
        # The assembler's own dict (never rebound), named as the fuzz targets read it.
        self._text_chunks = self._statustext.chunks
        self._text_id = 0
        self.global_origin: GeodeticOrigin | None = None
        self.home_alt_amsl_m: float | None = None

        key = load_signing_key(signing_key_path) if signing_key_path is not None else None
        conn: Any = mavutil.mavlink_connection(
            url, baud=baud, source_system=sysid, source_component=compid, use_native=False
        )
        # Speak MAVLink 2 from the first byte without touching pymavlink's process-wide dialect (the MAVLINK20
        # environment variable): a v2 parser also reads v1 frames, and first_byte=False stops mavutil from
        # swapping the parser back.
        conn.mav = mavlink2.MAVLink(conn, srcSystem=sysid, srcComponent=compid, use_native=False)
        conn.mav.robust_parsing = True
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False
        self._conn = conn
        self._mav: mavlink2.MAVLink = conn.mav
        self._udp_peer: PinnedUdpPeer | None = None
        if key is not None:
            conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=allow_unsigned)
            # Replaces pymavlink's check, which lets a forged frame move a stream's timestamp on.
            setattr(self._mav, "check_signature", SignatureCheck(key, self._mav, self.stats))  # noqa: B010
            self.signing_enabled = True
            if isinstance(conn, mavutil.mavudp) and conn.udp_server:
                self._udp_peer = PinnedUdpPeer(conn)

    # ------------------------------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Closes the connection (idempotent)."""
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None

    def __enter__(self) -> AutopilotLink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Bound (host, port) of a UDP connection (useful with port 0), None for serial/TCP or when closed."""
        port: Any = getattr(self._conn, "port", None)
        if port is None or not hasattr(port, "getsockname"):
            return None
        try:
            host, number = port.getsockname()[:2]
        except OSError:
            return None
        return str(host), int(number)

    def _is_signed_autopilot_frame(self, msg: Any) -> bool:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        return bool(getattr(msg, "_signed", False)) and src == (self.autopilot_sysid, self.autopilot_compid)

    def _now(self) -> float:
        return self._clock()

    def _time_boot_ms(self) -> int:
        return int((self._now() - self._start_s) * 1000.0) & 0xFFFFFFFF

    # ------------------------------------------------------------------------------------------ receiving

    def poll(self) -> PollResult:
        """Reads every pending message, sends a HEARTBEAT when due and services command retries/timeouts.

        Returns:
            What arrived since the last poll (including what a blocking helper read in between).
        """
        result = self._backlog
        self._backlog = PollResult()
        result.merge(self._poll_once())
        return result

    def _receive(self, conn: Any) -> Iterator[Any]:
        """Yields the waiting messages, at most ``_MAX_MESSAGES_PER_POLL`` (a flood cannot stall the loop).

        UDP is parsed one datagram at a time, each from its first byte: a MAVLink sender never splits a frame
        across datagrams, so bytes left over at a datagram's end are a truncated frame (counted as
        malformed and dropped). pymavlink's own UDP reader keeps them, and the false frame start they hold
        then swallows the next datagrams, which a junk datagram per tick could do for ever (found by
        fuzzing). Serial and TCP links are byte streams and stay with pymavlink's reader.
        """
        budget = _MAX_MESSAGES_PER_POLL
        mav = self._mav
        stream = not isinstance(conn, mavutil.mavudp)
        while budget > 0:
            try:
                data = conn.recv_msg() if stream else conn.recv()
            except Exception:  # pymavlink raises many exception types on I/O and parse trouble
                self.stats.link_errors += 1
                return
            if data is None or (not stream and not data):
                return
            if stream:
                budget -= 1
                yield data  # already a message: pymavlink's reader parsed it
                continue
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # hostile bytes can make pymavlink raise more than MAVError
                msgs = []
                self.stats.malformed += 1
            if mav.buf_len() > 0:
                self.stats.malformed += 1
            # The next datagram starts with a clean parser (as sim_bridge's links do).
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
            mav.have_prefix_error = False
            budget -= max(1, len(msgs))
            for msg in msgs:
                conn.post_message(msg)  # what recv_msg does: per-type bookkeeping, sequence tracking
                yield msg

    def _poll_once(self) -> PollResult:
        result = PollResult()
        conn = self._conn
        if conn is None:
            return result
        for msg in self._receive(conn):
            self.stats.received += 1
            if self._udp_peer is not None and self._is_signed_autopilot_frame(msg):
                self._udp_peer.authenticated()
            try:
                self._handle(msg, self._now(), result)
            except (ValueError, TypeError, AttributeError, OverflowError):
                # A message with fields we cannot interpret is malformed; the loop keeps running.
                self.stats.malformed += 1
        now = self._now()
        if now >= self._next_heartbeat_s:
            self.send_heartbeat()
            # Re-anchor rather than accumulate, so a stalled loop does not burst heartbeats afterwards.
            self._next_heartbeat_s = max(self._next_heartbeat_s + self._heartbeat_period_s, now)
        self._commands.service(now, result.command_results)
        self._statustext.expire(now, result.status_texts)
        return result

    def _handle(self, msg: Any, now: float, result: PollResult) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.stats.bad_signature += 1
            else:
                self.stats.malformed += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._handle_incoming_command(msg, src, now, result)
            return
        if mtype in MISSION_PROTOCOL_TYPES:
            self._handle_mission_message(msg, src, now, result)
            return
        if src != (self.autopilot_sysid, self.autopilot_compid):
            self.stats.ignored_source += 1
            return
        handler = self._handlers.get(mtype)
        if handler is not None:
            handler(self, msg, now, result)

    def _addressed_to_us(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, self.compid)

    def _handle_incoming_command(
        self, msg: Any, src: tuple[int, int], now: float, result: PollResult
    ) -> None:
        if not self._addressed_to_us(msg.target_system, msg.target_component):
            self.stats.not_for_us += 1
            return
        if not self._allowed_sender(src):
            self.stats.ignored_source += 1
            self.stats.rejected_commands += 1
            return
        frame: int | None = None
        if msg.get_type() == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        else:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            frame = int(msg.frame)
        result.incoming_commands.append(
            IncomingCommand(int(msg.command), tuple(float(p) for p in params), src[0], src[1], now, frame)
        )

    def _allowed_sender(self, src: tuple[int, int]) -> bool:
        """The autopilot, or a ground station in ``allowed_gcs_sysids`` (and ``allowed_gcs_compids``)."""
        from_autopilot = src == (self.autopilot_sysid, self.autopilot_compid)
        from_gcs = src[0] in self.allowed_gcs_sysids and (
            self.allowed_gcs_compids is None or src[1] in self.allowed_gcs_compids
        )
        return from_autopilot or from_gcs

    def _handle_mission_message(self, msg: Any, src: tuple[int, int], now: float, result: PollResult) -> None:
        # Exactly this component: a mission for component 0 (broadcast) or the autopilot is the autopilot's.
        if msg.target_system not in (0, self.sysid) or msg.target_component != self.compid:
            self.stats.not_for_us += 1
            return
        if not self._allowed_sender(src):
            self.stats.ignored_source += 1
            self.stats.rejected_mission_messages += 1
            return
        result.mission_messages.append(IncomingMissionMessage(msg, src[0], src[1], now))

    def _on_gps_global_origin(self, msg: Any, now: float, result: PollResult) -> None:
        origin = link_telemetry.global_origin(msg, self.stats)
        if origin is not None:
            self.global_origin = origin

    def _on_home_position(self, msg: Any, now: float, result: PollResult) -> None:
        alt_m = link_telemetry.home_alt_amsl_m(msg, self.stats)
        if alt_m is not None:
            self.home_alt_amsl_m = alt_m

    def _on_heartbeat(self, msg: Any, now: float, result: PollResult) -> None:
        self._heartbeat = (int(msg.base_mode), int(msg.custom_mode), int(msg.system_status), now)
        self._publish_status(result)

    def _on_extended_sys_state(self, msg: Any, now: float, result: PollResult) -> None:
        self._landed_state = int(msg.landed_state)
        self._publish_status(result)

    def _publish_status(self, result: PollResult) -> None:
        if self._heartbeat is None:
            return
        base_mode, custom_mode, system_status, hb_time = self._heartbeat
        custom = bool(base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        self.status = AutopilotStatus(
            armed=bool(base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
            custom_mode=custom_mode,
            mode_name=px4_mode_name(custom_mode) if custom else "UNKNOWN",
            system_status=system_status,
            landed_state=self._landed_state,
            heartbeat_monotonic_s=hb_time,
        )
        result.status = self.status

    def _on_attitude_quaternion(self, msg: Any, now: float, result: PollResult) -> None:
        sample = link_telemetry.attitude_sample(msg, now, self.stats)
        if sample is not None:
            result.attitude.append(sample)

    def _on_local_position_ned(self, msg: Any, now: float, result: PollResult) -> None:
        sample = link_telemetry.local_position_sample(msg, now, self.stats)
        if sample is not None:
            result.position.append(sample)

    def _on_odometry(self, msg: Any, now: float, result: PollResult) -> None:
        sample = link_telemetry.odometry_sample(msg, now, self.stats)
        if sample is not None:
            result.position.append(sample)

    def _on_highres_imu(self, msg: Any, now: float, result: PollResult) -> None:
        sample = link_telemetry.imu_sample(msg, now, self.stats)
        if sample is not None:
            result.imu.append(sample)

    def _on_statustext(self, msg: Any, now: float, result: PollResult) -> None:
        self._statustext.add(msg, now, result.status_texts)

    def _on_command_ack(self, msg: Any, now: float, result: PollResult) -> None:
        target_system = int(getattr(msg, "target_system", 0))
        target_component = int(getattr(msg, "target_component", 0))
        if not self._addressed_to_us(target_system, target_component):
            self.stats.not_for_us += 1
            return
        key = (int(msg.command), self.autopilot_compid)
        self._commands.on_ack(key, msg.result, msg.progress, now, result.command_results)

    _handlers: ClassVar[dict[str, Callable[[AutopilotLink, Any, float, PollResult], None]]] = {
        "HEARTBEAT": _on_heartbeat,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "ATTITUDE_QUATERNION": _on_attitude_quaternion,
        "LOCAL_POSITION_NED": _on_local_position_ned,
        "ODOMETRY": _on_odometry,
        "HIGHRES_IMU": _on_highres_imu,
        "STATUSTEXT": _on_statustext,
        "COMMAND_ACK": _on_command_ack,
        "GPS_GLOBAL_ORIGIN": _on_gps_global_origin,
        "HOME_POSITION": _on_home_position,
    }

    # ------------------------------------------------------------------------------------------ sending

    def _send(self, fn: Callable[..., None], *args: Any) -> bool:
        if self._conn is None:
            self.stats.send_errors += 1
            return False
        if self.signing_enabled:
            # pymavlink only adds 1 per frame sent; a link that waited long for its autopilot would otherwise
            # sign with timestamps over a minute old, which the autopilot rejects for a new stream.
            self._mav.signing.timestamp = max(int(self._mav.signing.timestamp), signing_timestamp_now())
        try:
            fn(*args)
        except (OSError, ValueError, TypeError, OverflowError):
            # Serial write errors, or a field pymavlink cannot pack; the caller sees False.
            self.stats.send_errors += 1
            return False
        self.stats.sent += 1
        return True

    def set_system_status(self, mav_state: int) -> None:
        """Sets the ``system_status`` our HEARTBEAT reports (MAV_STATE_ACTIVE by default).

        Args:
            mav_state: e.g. ``mavlink2.MAV_STATE_CRITICAL`` while the safety layer holds a brake setpoint.
        """
        self._system_status = int(mav_state)

    def send_heartbeat(self) -> bool:
        """Sends our HEARTBEAT now (``poll`` does it at 1 Hz). Returns False if the send failed."""
        ok = self._send(
            self._mav.heartbeat_send,
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
            0,
            0,
            self._system_status,
        )
        if ok:
            self.stats.heartbeats_sent += 1
        return ok

    def send_attitude_target(
        self,
        q_ned_frd: npt.ArrayLike,
        thrust: float,
        body_yaw_rate_frd_rad_s: float | None = None,
        type_mask: int | None = None,
    ) -> bool:
        """Sends SET_ATTITUDE_TARGET to the autopilot.

        Args:
            q_ned_frd: (w, x, y, z) attitude setpoint rotating FRD body vectors into NED (absolute yaw).
            thrust: Collective thrust, normalized 0..1 (clipped into that range and counted).
            body_yaw_rate_frd_rad_s: Yaw-rate feed-forward about body z (down); None to ignore the rates.
            type_mask: ATTITUDE_TARGET_TYPEMASK; default 7 (ignore all rates) without a yaw rate, 3 with one.

        Returns:
            True if sent. False (nothing sent, counted in ``rejected_setpoints``) if any number is non-finite
            or the quaternion has (near) zero norm.
        """
        q = np.asarray(q_ned_frd, dtype=np.float64).reshape(-1)
        yaw_rate = 0.0 if body_yaw_rate_frd_rad_s is None else float(body_yaw_rate_frd_rad_s)
        norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if q.shape != (4,) or not (np.all(np.isfinite(q)) and _finite(thrust, yaw_rate)) or norm < 1e-6:
            self.stats.rejected_setpoints += 1
            return False
        clipped = min(1.0, max(0.0, float(thrust)))
        if clipped != thrust:
            self.stats.thrust_clipped += 1
        if type_mask is None:
            type_mask = _IGNORE_BODY_RATES if body_yaw_rate_frd_rad_s is None else _IGNORE_ROLL_PITCH_RATES
        return self._send(
            self._mav.set_attitude_target_send,
            self._time_boot_ms(),
            self.autopilot_sysid,
            self.autopilot_compid,
            int(type_mask),
            [float(v) for v in q / norm],
            0.0,
            0.0,
            yaw_rate,
            clipped,
        )

    def send_statustext(self, severity: int, text: str) -> bool:
        """Sends a STATUSTEXT; text longer than 50 characters goes out in MAVLink 2 chunks.

        Args:
            severity: MAV_SEVERITY (0 emergency ... 7 debug).
            text: Message; non-ASCII characters are replaced by '?'.

        Returns:
            True if every chunk was sent.
        """
        data = text.encode("ascii", "replace")
        if len(data) < STATUSTEXT_LEN:
            return self._send(self._mav.statustext_send, int(severity), data, 0, 0)
        self._text_id = self._text_id % 65535 + 1
        ok = True
        for seq, chunk in enumerate(split_statustext(data)):
            ok &= self._send(self._mav.statustext_send, int(severity), chunk, self._text_id, seq)
        return ok

    def send_named_value_float(self, name: str, value: float) -> bool:
        """Sends NAMED_VALUE_FLOAT (health figures for the ground station).

        Args:
            name: At most 10 ASCII characters.
            value: The value (NaN allowed: "unknown").

        Returns:
            True if sent.

        Raises:
            ValueError: If the name is longer than 10 characters or not ASCII.
        """
        raw = name.encode("ascii")
        if len(raw) > _NAMED_VALUE_NAME_LEN:
            raise ValueError(f"NAMED_VALUE_FLOAT name {name!r} is longer than {_NAMED_VALUE_NAME_LEN}")
        return self._send(self._mav.named_value_float_send, self._time_boot_ms(), raw, float(value))

    def send_debug_float_array(
        self, array_id: int, name: str, values: Sequence[float] | npt.ArrayLike
    ) -> bool:
        """Sends DEBUG_FLOAT_ARRAY (the latent vector: 50 floats of the 58 the message carries).

        Unused trailing slots are zero, which MAVLink 2 payload truncation drops from the wire.

        Args:
            array_id: Identifies the array to the receiver (uint16).
            name: At most 10 ASCII characters.
            values: Up to 58 floats.

        Returns:
            True if sent.

        Raises:
            ValueError: If there are more than 58 values or the name is too long.
        """
        data = np.asarray(values, dtype=np.float32).reshape(-1)
        if data.shape[0] > _DEBUG_FLOAT_ARRAY_LEN:
            raise ValueError(f"DEBUG_FLOAT_ARRAY carries at most {_DEBUG_FLOAT_ARRAY_LEN} values")
        raw = name.encode("ascii")
        if len(raw) > _NAMED_VALUE_NAME_LEN:
            raise ValueError(f"DEBUG_FLOAT_ARRAY name {name!r} is longer than {_NAMED_VALUE_NAME_LEN}")
        padded = [0.0] * _DEBUG_FLOAT_ARRAY_LEN
        padded[: data.shape[0]] = [float(v) for v in data]
        time_usec = int((self._now() - self._start_s) * 1e6)
        return self._send(self._mav.debug_float_array_send, time_usec, raw, int(array_id) & 0xFFFF, padded)

    def send_mission_message(self, msg: Any) -> bool:
        """Sends a mission-protocol message built by ``onboard.mission_upload`` (already addressed).

        Args:
            msg: A pymavlink message object (MISSION_REQUEST_INT, MISSION_ACK, MISSION_COUNT, MISSION_ITEM_INT).

        Returns:
            True if sent.
        """
        return self._send(self._mav.send, msg)

    def send_command_ack(
        self, command: IncomingCommand, result: int, progress: int = 0, result_param2: int = 0
    ) -> bool:
        """Answers a command addressed to us (``PollResult.incoming_commands``).

        Args:
            command: The command being answered.
            result: MAV_RESULT.
            progress: Progress for IN_PROGRESS answers.
            result_param2: Command-specific extra result.

        Returns:
            True if sent.
        """
        return self._send(
            self._mav.command_ack_send,
            command.command,
            int(result),
            int(progress),
            int(result_param2),
            command.source_system,
            command.source_component,
        )

    # ------------------------------------------------------------------------------------------ commands

    def send_command(
        self, command: int, *params: float, target_component: int | None = None
    ) -> CommandHandle:
        """Sends COMMAND_LONG to the autopilot and tracks its ACK; returns at once.

        ``poll()`` collects the ACK, retransmits after ``command_timeout_s`` (incrementing ``confirmation``)
        and gives up after ``command_attempts`` sends. Sending the same command again while one is pending
        supersedes the older one (ACKs carry only the command id, so the two cannot be told apart).

        Args:
            command: MAV_CMD id.
            *params: Up to seven parameters; missing ones are 0.
            target_component: Defaults to the autopilot component.

        Returns:
            The handle ``poll()`` updates.

        Raises:
            ValueError: If more than seven parameters are given.
        """
        if len(params) > 7:
            raise ValueError("COMMAND_LONG has seven parameters")
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        target = self.autopilot_compid if target_component is None else target_component
        now = self._now()
        handle = CommandHandle(
            command=int(command),
            params=(p[0], p[1], p[2], p[3], p[4], p[5], p[6]),
            target_component=target,
            sent_monotonic_s=now,
        )
        self._commands.start(handle, now, self._backlog.command_results)
        return handle

    def _send_command_long(self, handle: CommandHandle, confirmation: int) -> bool:
        return self._send(
            self._mav.command_long_send,
            self.autopilot_sysid,
            handle.target_component,
            handle.command,
            confirmation,
            *handle.params,
        )

    def arm(self, force: bool = False) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM, arm (``force`` skips PX4's pre-arm checks)."""
        return self.send_command(
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, _FORCE_ARM_MAGIC if force else 0.0
        )

    def disarm(self, force: bool = False) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM, disarm (``force`` disarms even in the air: a kill)."""
        return self.send_command(
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, _FORCE_ARM_MAGIC if force else 0.0
        )

    def set_mode(self, main_mode: int, sub_mode: int = 0) -> CommandHandle:
        """MAV_CMD_DO_SET_MODE with PX4's encoding: param2 = main mode, param3 = sub mode (not packed).

        Args:
            main_mode: PX4 main mode (e.g. 6 OFFBOARD, 4 AUTO).
            sub_mode: PX4 sub mode (e.g. 3 LOITER with AUTO).

        Returns:
            The command handle.
        """
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.status is not None and self.status.armed:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED  # as MAVSDK sends it; PX4 ignores the bit
        nan = math.nan
        return self.send_command(
            mavlink2.MAV_CMD_DO_SET_MODE,
            float(base_mode),
            float(main_mode),
            float(sub_mode),
            nan,
            nan,
            nan,
            nan,
        )

    def set_mode_name(self, mode_name: str) -> CommandHandle:
        """``set_mode`` by PX4 name, e.g. ``"OFFBOARD"`` or ``"AUTO.LOITER"``.

        Raises:
            ValueError: If the name is not a PX4 mode (see ``PX4_MODES``).
        """
        try:
            main, sub = PX4_MODES[mode_name]
        except KeyError:
            raise ValueError(f"unknown PX4 mode {mode_name!r}; known: {sorted(PX4_MODES)}") from None
        return self.set_mode(main, sub)

    def hold(self) -> CommandHandle:
        """Switches to Hold (AUTO.LOITER)."""
        return self.set_mode(*PX4_MODES["AUTO.LOITER"])

    def takeoff(self, altitude_amsl_m: float = math.nan) -> CommandHandle:
        """MAV_CMD_NAV_TAKEOFF; with the default NaN PX4 climbs to MIS_TAKEOFF_ALT (as MAVSDK sends it)."""
        nan = math.nan
        return self.send_command(mavlink2.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, altitude_amsl_m)

    def land(self) -> CommandHandle:
        """MAV_CMD_NAV_LAND at the current position (all parameters NaN = unset, for PX4)."""
        nan = math.nan
        return self.send_command(mavlink2.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan)

    # ------------------------------------------------------------------------------------------ blocking

    def wait(self, handle: CommandHandle, poll_interval_s: float = 0.005) -> CommandHandle:
        """Blocks (polling) until ``handle`` is done; for start-up, not for the control loop.

        What the polls read is kept and returned by the next ``poll()``. The wait is bounded by the command
        policy (attempts x timeout, longer only while the autopilot reports IN_PROGRESS).

        Args:
            handle: A handle from ``send_command`` or a helper.
            poll_interval_s: Sleep between polls.

        Returns:
            The same handle, done.
        """
        while not handle.done and self._conn is not None:
            self._backlog.merge(self._poll_once())
            if not handle.done:
                time.sleep(poll_interval_s)
        return handle

    def wait_for_heartbeat(self, timeout_s: float, poll_interval_s: float = 0.01) -> AutopilotStatus | None:
        """Blocks until a HEARTBEAT from the autopilot arrives (start-up), keeping what it reads for ``poll``.

        Args:
            timeout_s: Give up after this long.
            poll_interval_s: Sleep between polls.

        Returns:
            The autopilot status, or None on timeout.
        """
        deadline = self._now() + timeout_s
        while self._conn is not None:
            part = self._poll_once()
            self._backlog.merge(part)
            if self.status is not None:
                return self.status
            if self._now() >= deadline:
                return None
            time.sleep(poll_interval_s)
        return None
