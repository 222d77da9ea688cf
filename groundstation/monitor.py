"""``latentpilot-gcs``: the operator's ground station on the GCS MAVLink port, as QGroundControl connects.

It listens on ``udpin:0.0.0.0:14550`` (the autopilot speaks first and the station answers to the address it
heard from), sends its own GCS HEARTBEAT (system 255, MAV_TYPE_GCS) at 1 Hz, feeds every message into
:class:`groundstation.state.GcsState`, records a standard .tlog (what it receives and what it sends, as
MAVProxy does), and sends operator commands to the autopilot (1, 1) as COMMAND_LONG with QGroundControl's
retry behaviour, reporting each COMMAND_ACK.

Use ``Monitor`` from Python (tests, the SITL demo) or the CLI (``groundstation.gcs_cli``; the command names,
keys and ``--command`` syntax are ``groundstation.operator_commands``')::

    latentpilot-gcs                                  # live terminal view; keys a/t/o/h/l/r, D disarm, q quit
    latentpilot-gcs --plain --duration 60 --tlog out/gcs/flight.tlog
    latentpilot-gcs --plain --command arm --command takeoff --command land@15 --duration 30
    latentpilot-gcs --plain --command goto:0,4,1.5@20 --command "mission:2,2,1.5;-2,2,2" --duration 60
    latentpilot-gcs --signing-key ~/.latentpilot/mavlink.key       # MAVLink 2 signing (file mode 600)

With a signing key every frame it sends is signed, and unsigned, wrongly signed or replayed frames are
dropped and counted (``Monitor.rejected_signature``); see ``groundstation.signing``.

Retasking the onboard computer in flight (README "Retasking in flight"): ``goto:E,N,U`` sends one goal as a
COMMAND_INT MAV_CMD_DO_REPOSITION in MAV_FRAME_LOCAL_NED (x, y as metres * 1e4) to component 191, and
``mission:E,N,U;E,N,U`` uploads a goal list to it with the MAVLink mission protocol (MISSION_COUNT, then a
MAV_CMD_NAV_WAYPOINT MISSION_ITEM_INT in MAV_FRAME_LOCAL_NED for each MISSION_REQUEST_INT, until MISSION_ACK).
Goals are ENU metres (east, north, up) in the vehicle's local frame, as ``latentpilot-onboard --goals`` takes
them. The result is the ACK, with the onboard computer's STATUSTEXT as its reason.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from configflags import flag
from groundstation.mission_client import (
    GCS_COMPONENT_ID,
    GCS_SYSTEM_ID,
    MissionUploader,
    MissionUploadHandle,
    local_ned_ints,
)
from groundstation.operator_commands import (
    COMMANDS,
    GOAL_COMMANDS,
    KEYS,
    CommandHandle,
    ScriptedCommand,
    parse_goal_list,
)
from groundstation.px4 import px4_mode_ids
from groundstation.signing import PinnedUdpPeer, SignatureChecker, load_signing_key, refresh_signing_clock
from groundstation.state import AUTOPILOT_COMPONENT, ONBOARD_COMPONENT, GcsState
from groundstation.tlog import TlogWriter

__all__ = [
    "COMMANDS",
    "GOAL_COMMANDS",
    "KEYS",
    "CommandHandle",
    "Monitor",
    "MonitorConfig",
    "ScriptedCommand",
    "build_arg_parser",
    "default_decoder_path",
    "main",
    "parse_goal_list",
]

M = mavutil.mavlink
_MAV_RESULT_IN_PROGRESS = 5
_RADIO_STATUS = 109


@dataclass
class MonitorConfig:
    """How the monitor connects and behaves.

    Attributes:
        url: pymavlink connection string (QGroundControl: ``udpin:0.0.0.0:14550``).
        tlog_path: where to record the .tlog (None: no recording).
        system_id: the vehicle's system id.
        target_component: the autopilot's component id (commands go there).
        heartbeat_rate_hz: our GCS HEARTBEAT rate (PX4 treats a silent GCS as lost after a few seconds).
        ack_timeout_s: wait per attempt before resending a command.
        command_attempts: sends per command before "NO_ACK" (QGroundControl retries 3 times).
        onboard_component: the onboard computer's component id (goto and mission uploads go there).
        mission_timeout_s: wait for each answer of a mission upload before resending, s (mavlink.io's default
            protocol timeout, 1.5 s).
        mission_retries: resends of one message of a mission upload before "NO_ACK" (mavlink.io: 5).
        record_sent: also record what we send (MAVProxy does), so the log shows the operator's commands.
        signing_key_path: MAVLink 2 signing key file (``groundstation.signing.load_signing_key``: mode 600,
            32 raw bytes or 64 hex digits); None: no signing.
    """

    url: str = field(
        default="udpin:0.0.0.0:14550",
        metadata=flag(
            help="pymavlink connection string (latentpilot-gcs: udpin:HOST:PORT from --host/--port)"
        ),
    )
    tlog_path: Path | None = None
    system_id: int = field(
        default=1,
        metadata=flag(name="--sysid", aliases=("--system-id",), metavar="SYSID", help="vehicle system id"),
    )
    target_component: int = AUTOPILOT_COMPONENT
    heartbeat_rate_hz: float = 1.0
    ack_timeout_s: float = 1.0
    command_attempts: int = 3
    onboard_component: int = ONBOARD_COMPONENT
    mission_timeout_s: float = 1.5
    mission_retries: int = 5
    record_sent: bool = True
    signing_key_path: Path | None = field(
        default=None,
        metadata=flag(
            name="--signing-key",
            metavar="SIGNING_KEY",
            help="MAVLink 2 signing key file (mode 600; 32 raw bytes or 64 hex digits); none: no signing",
        ),
    )


class Monitor:
    """The ground station's link: receive, record, keep the state, send heartbeats and commands.

    Not thread-safe: one thread calls :meth:`poll`, :meth:`command` and :meth:`wait`.

    Args:
        config: connection and behaviour.
        clock: local monotonic clock (ages, rates, retries).
        wall_clock: epoch clock for the tlog timestamps.
        decoder_latent_size: latent length to take from DEBUG_FLOAT_ARRAY (the decoder contract's).
    """

    def __init__(
        self,
        config: MonitorConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        latent_size: int = 50,
    ) -> None:
        self.config = config or MonitorConfig()
        self._clock = clock
        self._wall_clock = wall_clock
        self.state = GcsState(clock=clock, system_id=self.config.system_id, latent_size=latent_size)
        # The key is read before the socket opens: a bad key file refuses the start, with nothing bound.
        key = load_signing_key(self.config.signing_key_path) if self.config.signing_key_path else None
        self.conn: Any = mavutil.mavlink_connection(
            self.config.url,
            source_system=GCS_SYSTEM_ID,
            source_component=GCS_COMPONENT_ID,
            dialect="common",
            autoreconnect=True,
        )
        self.signing_enabled = key is not None
        self._signature_checker: SignatureChecker | None = None
        self._udp_peer: PinnedUdpPeer | None = None
        if key is not None:
            # Radios cannot sign; every other frame must carry a valid signature (PX4's rule).
            self.conn.setup_signing(
                key, sign_outgoing=True, allow_unsigned_callback=lambda _mav, msg_id: msg_id == _RADIO_STATUS
            )
            self._signature_checker = SignatureChecker(self.conn.mav, key)
            self.conn.mav.check_signature = self._signature_checker
            if isinstance(self.conn, mavutil.mavudp) and self.conn.udp_server:
                self._udp_peer = PinnedUdpPeer(self.conn)
        self.tlog = TlogWriter(self.config.tlog_path, wall_clock) if self.config.tlog_path else None
        self.pending: list[CommandHandle] = []
        self.history: list[CommandHandle] = []
        self._uploader = MissionUploader(
            self.conn.mav, self._send, self.config.system_id, lambda: self.peer_known, self._event
        )
        self.events: deque[tuple[float, str]] = deque(maxlen=200)
        self.on_event: Callable[[str], None] | None = None
        self.received = 0
        self.sent = 0
        self.rejected_signature = 0
        self.params: dict[str, float] = {}
        self._next_heartbeat_s = -math.inf
        self._closed = False

    # ------------------------------------------------------------------------------------------ the link

    @property
    def peer_known(self) -> bool:
        """True once the autopilot has spoken (a ``udpin`` link can only answer then)."""
        # pymavlink's udpin socket answers every address it has heard from; before that it has none.
        return self.received > 0 or not self.config.url.startswith("udpin")

    @property
    def replayed(self) -> int:
        """Correctly signed frames refused for an old timestamp (part of ``rejected_signature``)."""
        return 0 if self._signature_checker is None else self._signature_checker.replayed

    def _send(self, msg: Any) -> None:
        if self.signing_enabled:
            refresh_signing_clock(self.conn.mav)
        try:
            self.conn.mav.send(msg)
        except OSError as exc:
            # The link must survive a transient network error; it is reported, not raised.
            self._event(f"send failed: {exc}")
            return
        self.sent += 1
        if self.tlog is not None and self.config.record_sent:
            self.tlog.write(msg.get_msgbuf(), self._wall_clock())

    def poll(self, timeout_s: float = 0.0) -> int:
        """Handles every waiting message (waiting up to ``timeout_s`` for the first), heartbeats and retries.

        Returns:
            The number of messages received.
        """
        if self._closed:
            return 0
        deadline = self._clock() + max(0.0, timeout_s)
        while True:
            self._service()
            n = self._drain()
            remaining = deadline - self._clock()
            if n > 0 or remaining <= 0:
                self._service()
                return n
            # Wait in short slices so heartbeats and command retries keep their schedule.
            fd = getattr(self.conn, "fd", None)
            if fd is None:
                time.sleep(min(remaining, 0.01))
            else:
                with contextlib.suppress(OSError, ValueError):
                    select.select([fd], [], [], min(remaining, 0.05))

    def _drain(self, limit: int = 2000) -> int:
        n = 0
        # Bounded, so a flood cannot starve heartbeats and the display.
        for _ in range(limit):
            try:
                msgs = self._read()
            except OSError:
                # A UDP error (e.g. ICMP port unreachable echoed back) must not stop the station.
                return n
            if msgs is None:
                return n
            for msg in msgs:
                self._on_message(msg)
            n += len(msgs)
        return n

    def _read(self) -> list[Any] | None:
        """The messages of the next datagram (UDP) or the next message (a stream); None when nothing waits.

        Each UDP datagram is parsed from its first byte, and what is left at its end (a truncated frame) is
        dropped: pymavlink's own reader keeps it, and the false frame start it holds swallows the next
        datagrams (MAVLink senders never split a frame across datagrams).
        """
        conn = self.conn
        if not isinstance(conn, mavutil.mavudp):
            msg = conn.recv_msg()
            return None if msg is None else [msg]
        data = conn.recv()
        if not data:
            return None
        mav = conn.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # hostile bytes can make pymavlink raise more than MAVError
            msgs = []
            self.state.ignored_messages += 1
        if mav.buf_len() > 0:
            self.state.ignored_messages += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        for msg in msgs:
            conn.post_message(msg)
        return msgs

    def _on_message(self, msg: Any) -> None:
        if msg.get_type() == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.rejected_signature += 1
            return
        if (
            self._udp_peer is not None
            and getattr(msg, "_signed", False)
            and msg.get_srcSystem() == self.config.system_id
        ):
            self._udp_peer.authenticated()
        if msg.get_type() == "PARAM_VALUE" and msg.get_srcSystem() == self.config.system_id:
            name = (
                msg.param_id
                if isinstance(msg.param_id, str)
                else bytes(msg.param_id).decode("ascii", "replace")
            )
            self.params[name.split("\x00", 1)[0]] = float(msg.param_value)
        self.received += 1
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf(), self._wall_clock())
        now = self._clock()
        texts_before = self.state.statustext_count
        self.state.update(msg, now)
        if msg.get_type() == "COMMAND_ACK":
            self._on_ack(msg, now)
        elif msg.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            self._uploader.on_message(msg, now)
        new_texts = self.state.statustext_count - texts_before
        if new_texts > 0:
            self._take_reasons(list(self.state.statustexts)[-new_texts:], now)

    def _service(self) -> None:
        now = self._clock()
        if now >= self._next_heartbeat_s and self.peer_known:
            self._next_heartbeat_s = now + 1.0 / self.config.heartbeat_rate_hz
            self._send(
                self.conn.mav.heartbeat_encode(
                    M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
                )
            )
        for handle in list(self.pending):
            if handle.last_sent_s is None:
                if self.peer_known:
                    self._transmit(handle, now)
            elif now - handle.last_sent_s >= self.config.ack_timeout_s:
                if handle.attempts >= handle.max_attempts:
                    self._finish(handle, None, now)
                else:
                    self._transmit(handle, now)
        self._uploader.service(now)

    # ------------------------------------------------------------------------------------------ commands

    def command(self, name: str, altitude_m: float | None = None) -> CommandHandle:
        """Sends an operator command to the autopilot (non-blocking; :meth:`poll` drives it).

        Args:
            name: one of ``COMMANDS``: arm, disarm, takeoff, offboard (DO_SET_MODE OFFBOARD), hold
                (DO_SET_MODE AUTO.LOITER), land (NAV_LAND), rtl (NAV_RETURN_TO_LAUNCH).
            altitude_m: takeoff only: height above home; None lets the autopilot use MIS_TAKEOFF_ALT.

        Returns:
            The handle; ``done`` and ``result`` tell the outcome.

        Raises:
            ValueError: unknown command.
        """
        command, params = self._command_params(name.lower(), altitude_m)
        handle = CommandHandle(
            name.lower(), command, params, max_attempts=max(1, self.config.command_attempts)
        )
        # A newer request for the same MAV_CMD replaces the older one: its ACK could not be told apart.
        for old in [h for h in self.pending if h.command == command]:
            self._finish(old, None, self._clock(), superseded=True)
        self.pending.append(handle)
        self._event(f"{handle.name}: sending")
        self._service()
        return handle

    def goto(self, goal_enu_m: tuple[float, float, float]) -> CommandHandle:
        """Sends the onboard computer a new goal (non-blocking; :meth:`poll` drives it).

        A COMMAND_INT MAV_CMD_DO_REPOSITION in MAV_FRAME_LOCAL_NED to ``config.onboard_component``: x north and
        y east as metres * 1e4, z down in metres; speed -1 (default), yaw NaN (unchanged). The onboard computer
        replaces its remaining goals with it, or refuses it with the reason in a STATUSTEXT (``reason``).

        Args:
            goal_enu_m: (east, north, up) metres in the vehicle's local frame.

        Returns:
            The handle; ``done``, ``result`` and ``reason`` tell the outcome.

        Raises:
            ValueError: a coordinate that is not finite or does not fit the int32 fields.
        """
        if not all(math.isfinite(v) for v in goal_enu_m):
            raise ValueError(f"goal {goal_enu_m} m is not three finite numbers")
        x, y, z = local_ned_ints(goal_enu_m)
        handle = CommandHandle(
            "goto",
            M.MAV_CMD_DO_REPOSITION,
            (-1.0, 0.0, 0.0, math.nan, float(x), float(y), z),
            max_attempts=max(1, self.config.command_attempts),
            target_component=self.config.onboard_component,
            frame=M.MAV_FRAME_LOCAL_NED,
        )
        for old in [h for h in self.pending if h.command == handle.command]:
            self._finish(old, None, self._clock(), superseded=True)
        self.pending.append(handle)
        east, north, up = goal_enu_m
        self._event(f"goto: sending ({east:.2f}, {north:.2f}, {up:.2f}) m ENU")
        self._service()
        return handle

    def upload_mission(self, goals_enu_m: Sequence[tuple[float, float, float]]) -> MissionUploadHandle:
        """Uploads a goal list to the onboard computer with the mission protocol (non-blocking).

        MISSION_COUNT to ``config.onboard_component``, then a MAV_CMD_NAV_WAYPOINT MISSION_ITEM_INT in
        MAV_FRAME_LOCAL_NED for each MISSION_REQUEST_INT, until its MISSION_ACK. Without an answer within
        ``config.mission_timeout_s`` the last message is sent again, at most ``config.mission_retries`` times.
        A newer upload replaces one still running.

        Args:
            goals_enu_m: the goals, (east, north, up) metres in the vehicle's local frame.

        Returns:
            The handle; ``done``, ``result`` (MAV_MISSION_RESULT) and ``reason`` tell the outcome.

        Raises:
            ValueError: no goals, or a goal that is not finite or does not fit the int32 fields.
        """
        goals = tuple((float(e), float(n), float(u)) for e, n, u in goals_enu_m)
        if not goals:
            raise ValueError("a mission needs at least one goal")
        for g in goals:
            if not all(math.isfinite(v) for v in g):
                raise ValueError(f"goal {g} m is not three finite numbers")
            local_ned_ints(g)
        handle = MissionUploadHandle(
            goals,
            target_component=self.config.onboard_component,
            max_retries=max(0, self.config.mission_retries),
            timeout_s=self.config.mission_timeout_s,
        )
        self._uploader.start(handle, self._clock())
        self._event(f"mission: sending {len(goals)} goals")
        self._service()
        return handle

    def _take_reasons(self, texts: Sequence[Any], now: float) -> None:
        """Gives each goto/mission the onboard computer's STATUSTEXT about it (its reason for a refusal)."""
        recent = [h for h in self.history[-4:] if h.finished_s is not None and now - h.finished_s < 2.0]
        gotos = [h for h in (*self.pending, *recent) if h.command == M.MAV_CMD_DO_REPOSITION and not h.reason]
        up = self._uploader
        uploads = [u for u in (up.current, *up.finished[-2:]) if u is not None and not u.reason]
        uploads = [
            u for u in uploads if not u.done or (u.finished_s is not None and now - u.finished_s < 2.0)
        ]
        for text in texts:
            if text.component != self.config.onboard_component:
                continue
            if text.text.startswith("DO_REPOSITION ") and gotos:
                gotos[0].reason = text.text
            elif text.text.startswith(("mission upload ", "MISSION_CLEAR_ALL ")) and uploads:
                uploads[0].reason = text.text

    def _command_params(
        self, name: str, altitude_m: float | None
    ) -> tuple[int, tuple[float, float, float, float, float, float, float]]:
        nan = math.nan
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.state.armed else 0)
        if name == "arm":
            return M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        if name == "disarm":
            return M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        if name == "takeoff":
            # COMMAND_LONG takeoff altitude is AMSL (PX4); NaN asks for MIS_TAKEOFF_ALT above home.
            alt = nan
            if altitude_m is not None:
                if self.state.home_alt_amsl_m is None:
                    raise ValueError("takeoff altitude needs the home position, not received yet")
                alt = self.state.home_alt_amsl_m + float(altitude_m)
            return M.MAV_CMD_NAV_TAKEOFF, (-1.0, 0.0, 0.0, nan, nan, nan, alt)
        if name in ("offboard", "hold"):
            main, sub = px4_mode_ids("OFFBOARD" if name == "offboard" else "AUTO.LOITER")
            return M.MAV_CMD_DO_SET_MODE, (float(base), float(main), float(sub), 0.0, 0.0, 0.0, 0.0)
        if name == "land":
            return M.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, nan, nan, nan, nan)
        if name == "rtl":
            return M.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        raise ValueError(f"unknown command {name!r}; known: {', '.join(COMMANDS)}")

    def _transmit(self, handle: CommandHandle, now: float) -> None:
        target = self.config.target_component if handle.target_component is None else handle.target_component
        if handle.frame is not None:
            # COMMAND_INT has no confirmation field; x and y are its integer fields.
            p = handle.params
            msg = self.conn.mav.command_int_encode(
                self.config.system_id, target, handle.frame, handle.command, 0, 0,
                p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6],
            )  # fmt: skip
        else:
            # The confirmation field counts retransmissions (MAVLink command protocol).
            msg = self.conn.mav.command_long_encode(
                self.config.system_id,
                target,
                handle.command,
                min(handle.attempts, 255),
                *handle.params,
            )
        self._send(msg)
        handle.attempts += 1
        handle.last_sent_s = now
        if handle.first_sent_s is None:
            handle.first_sent_s = now

    def _on_ack(self, msg: Any, now: float) -> None:
        if msg.get_srcSystem() != self.config.system_id:
            return
        # PX4 addresses the ACK to the sender; 0 (broadcast) is accepted from older firmware.
        if int(getattr(msg, "target_system", 0)) not in (0, GCS_SYSTEM_ID):
            return
        for handle in self.pending:
            target = (
                self.config.target_component if handle.target_component is None else handle.target_component
            )
            # The component the command went to answers it (an ACK of the same MAV_CMD from another is not ours).
            if handle.command == int(msg.command) and msg.get_srcComponent() == target:
                if int(msg.result) == _MAV_RESULT_IN_PROGRESS:
                    handle.progress = int(getattr(msg, "progress", 0) or 0)
                    handle.last_sent_s = now  # the autopilot is working on it: do not resend
                    return
                self._finish(handle, int(msg.result), now)
                return

    def _finish(
        self, handle: CommandHandle, result: int | None, now: float, superseded: bool = False
    ) -> None:
        handle.result = result
        handle.done = True
        handle.finished_s = now
        if handle in self.pending:
            self.pending.remove(handle)
        self.history.append(handle)
        self._event(handle.describe() + (" (superseded)" if superseded else ""))

    def wait(self, handle: CommandHandle, timeout_s: float = 5.0) -> CommandHandle:
        """Polls until ``handle`` is done or ``timeout_s`` passes; returns it."""
        end = self._clock() + timeout_s
        while not handle.done and self._clock() < end:
            self.poll(0.05)
        return handle

    def read_param(self, name: str, timeout_s: float = 3.0) -> float | None:
        """Asks the autopilot for one parameter (PARAM_REQUEST_READ) and waits for its PARAM_VALUE.

        Returns:
            The value as the wire carries it (INT32 parameters are bytewise-encoded floats, as PX4 sends
            them), or None when no answer came within ``timeout_s``.
        """
        self.params.pop(name, None)
        end = self._clock() + timeout_s
        next_send = -math.inf
        while name not in self.params and self._clock() < end:
            if self._clock() >= next_send and self.peer_known:
                self._send(
                    self.conn.mav.param_request_read_encode(
                        self.config.system_id, self.config.target_component, name.encode("ascii"), -1
                    )
                )
                next_send = self._clock() + 0.5
            self.poll(0.05)
        return self.params.get(name)

    def run_command(
        self, name: str, timeout_s: float = 5.0, altitude_m: float | None = None
    ) -> CommandHandle:
        """Sends a command and waits for its outcome (the small blocking API for scripts and tests)."""
        return self.wait(self.command(name, altitude_m), timeout_s)

    def wait_for(self, predicate: Callable[[GcsState], bool], timeout_s: float) -> bool:
        """Polls until ``predicate(state)`` holds; returns whether it did within ``timeout_s``."""
        end = self._clock() + timeout_s
        while not predicate(self.state):
            if self._clock() >= end:
                return False
            self.poll(0.05)
        return True

    def _event(self, text: str) -> None:
        self.events.append((self._clock(), text))
        if self.on_event is not None:
            self.on_event(text)

    def close(self) -> None:
        """Closes the tlog and the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.tlog is not None:
            self.tlog.close()
        with contextlib.suppress(OSError):
            self.conn.close()

    def __enter__(self) -> Monitor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------- the CLI


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-gcs`` (``groundstation.gcs_cli``)."""
    from groundstation.gcs_cli import build_arg_parser as build

    return build()


def default_decoder_path() -> Path | None:
    """The shipped decoder, if installed (``groundstation.gcs_cli.default_decoder_path``)."""
    from groundstation.gcs_cli import default_decoder_path as find

    return find()


def main(argv: list[str] | None = None) -> int:
    """Runs ``latentpilot-gcs`` (``groundstation.gcs_cli.main``: the CLI imports this module, not the reverse)."""
    from groundstation.gcs_cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
