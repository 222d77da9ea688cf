"""``latentpilot-gcs``: the operator's ground station on the GCS MAVLink port, as QGroundControl connects.

It listens on ``udpin:0.0.0.0:14550`` (the autopilot speaks first and the station answers to the address it
heard from), sends its own GCS HEARTBEAT (system 255, MAV_TYPE_GCS) at 1 Hz, feeds every message into
:class:`groundstation.state.GcsState`, records a standard .tlog (what it receives and what it sends, as
MAVProxy does), and sends operator commands to the autopilot (1, 1) as COMMAND_LONG with QGroundControl's
retry behaviour, reporting each COMMAND_ACK.

Use ``Monitor`` from Python (tests, the SITL demo) or the CLI::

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
import importlib.util
import math
import os
import select
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from groundstation.mission_client import (
    GCS_COMPONENT_ID,
    GCS_SYSTEM_ID,
    MissionUploader,
    MissionUploadHandle,
    local_ned_ints,
)
from groundstation.px4 import px4_mode_ids, result_name
from groundstation.signing import PinnedUdpPeer, SignatureChecker, load_signing_key, refresh_signing_clock
from groundstation.state import AUTOPILOT_COMPONENT, ONBOARD_COMPONENT, GcsState
from groundstation.tlog import TlogWriter

M = mavutil.mavlink
COMMANDS = ("arm", "disarm", "takeoff", "offboard", "hold", "land", "rtl")
# Scripted retasking of the onboard computer: NAME:E,N,U[;E,N,U...] (ENU metres).
GOAL_COMMANDS = ("goto", "mission")
KEYS: dict[str, str] = {
    "a": "arm",
    "D": "disarm",  # upper case: disarming in the air drops the vehicle, so no single lower-case slip
    "t": "takeoff",
    "o": "offboard",
    "h": "hold",
    "l": "land",
    "r": "rtl",
}
_MAV_RESULT_IN_PROGRESS = 5
_RADIO_STATUS = 109


def parse_goal_list(text: str) -> tuple[tuple[float, float, float], ...]:
    """Parses ``"E,N,U;E,N,U"`` (ENU metres; a trailing ';' ignored) as the scripted goto/mission take it.

    Raises:
        ValueError: no goal, a goal without exactly three numbers, or a number that is not finite.
    """
    parts = [part.strip() for part in text.strip().split(";")]
    if parts and parts[-1] == "":
        parts.pop()
    if not parts:
        raise ValueError("no goal given (expected E,N,U in metres, ';' between goals)")
    goals = []
    for i, part in enumerate(parts):
        try:
            values = [float(v) for v in part.split(",")]
        except ValueError:
            raise ValueError(f"goal {i + 1} ({part!r}): expected three numbers E,N,U in metres") from None
        if len(values) != 3:
            raise ValueError(
                f"goal {i + 1} ({part!r}): expected three numbers E,N,U in metres, got {len(values)}"
            )
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"goal {i + 1} ({part!r}): the numbers must be finite")
        goals.append((values[0], values[1], values[2]))
    return tuple(goals)


@dataclass
class CommandHandle:
    """One operator command in flight, and its outcome.

    Attributes:
        name: the operator's name for it ("arm", "offboard", ...).
        command: MAV_CMD id.
        params: the seven COMMAND_LONG parameters.
        max_attempts: sends before giving up without an ACK.
        attempts: sends so far.
        first_sent_s: local time of the first send (None before it).
        last_sent_s: local time of the latest send.
        result: MAV_RESULT of the final ACK, None while pending or after a timeout.
        progress: the latest IN_PROGRESS percentage.
        done: an ACK (other than IN_PROGRESS) came, or every attempt timed out.
        finished_s: local time it became done.
        target_component: where it goes (None: the configured autopilot component); its ACK must come from there.
        frame: MAV_FRAME of a COMMAND_INT (params 5 and 6 then are its integer x, y); None: a COMMAND_LONG.
        reason: the target's STATUSTEXT about it (the onboard computer says why it refused or what it took).
    """

    name: str
    command: int
    params: tuple[float, float, float, float, float, float, float]
    max_attempts: int = 3
    attempts: int = 0
    first_sent_s: float | None = None
    last_sent_s: float | None = None
    result: int | None = None
    progress: int = 0
    done: bool = False
    finished_s: float | None = None
    target_component: int | None = None
    frame: int | None = None
    reason: str = ""

    @property
    def accepted(self) -> bool:
        """True when the autopilot answered MAV_RESULT_ACCEPTED."""
        return self.done and self.result == M.MAV_RESULT_ACCEPTED

    @property
    def result_name(self) -> str:
        """ "ACCEPTED", "DENIED", ..., "NO_ACK" after a timeout, "PENDING" before the end."""
        return "PENDING" if not self.done else result_name(self.result)

    def describe(self) -> str:
        """A line for the operator: ``arm: ACCEPTED (1 try, 0.03 s)``."""
        if not self.done:
            return f"{self.name}: pending (try {self.attempts}/{self.max_attempts})"
        took = (
            f", {self.finished_s - self.first_sent_s:.2f} s"
            if self.finished_s is not None and self.first_sent_s is not None
            else ""
        )
        tries = f"{self.attempts} {'try' if self.attempts == 1 else 'tries'}"
        return f"{self.name}: {self.result_name} ({tries}{took})" + (
            f": {self.reason}" if self.reason else ""
        )


@dataclass(frozen=True, slots=True)
class ScriptedCommand:
    """``NAME`` or ``NAME@T``: T seconds after the first autopilot heartbeat (else right after the previous).

    ``goto:E,N,U`` and ``mission:E,N,U;E,N,U`` carry their goals (ENU metres) in ``goals_enu_m``.
    """

    name: str
    at_s: float | None = None
    goals_enu_m: tuple[tuple[float, float, float], ...] = ()

    @staticmethod
    def parse(text: str) -> ScriptedCommand:
        """Parses ``arm``, ``land@15``, ``goto:0,4,1.5@20``, ``mission:2,2,1.5;-2,2,2``.

        Raises:
            ValueError: unknown command, bad goals or bad time.
        """
        name, sep, at = text.strip().partition("@")
        name, colon, args = name.strip().partition(":")
        name = name.strip().lower()
        goals: tuple[tuple[float, float, float], ...] = ()
        if name in GOAL_COMMANDS:
            if not colon:
                raise ValueError(
                    f"{name} needs goals: {name}:E,N,U" + (";E,N,U..." if name == "mission" else "")
                )
            goals = parse_goal_list(args)
            if name == "goto" and len(goals) != 1:
                raise ValueError(f"goto takes one goal E,N,U, got {len(goals)}; use mission: for several")
        elif name not in COMMANDS or colon:
            known = ", ".join((*COMMANDS, "goto:E,N,U", "mission:E,N,U;..."))
            raise ValueError(f"unknown command {text.strip()!r}; known: {known}")
        if not sep:
            return ScriptedCommand(name, None, goals)
        try:
            t = float(at)
        except ValueError:
            raise ValueError(f"command time must be a number of seconds, got {at!r}") from None
        if not (math.isfinite(t) and t >= 0):
            raise ValueError(f"command time must be >= 0 s, got {at!r}")
        return ScriptedCommand(name, t, goals)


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

    url: str = "udpin:0.0.0.0:14550"
    tlog_path: Path | None = None
    system_id: int = 1
    target_component: int = AUTOPILOT_COMPONENT
    heartbeat_rate_hz: float = 1.0
    ack_timeout_s: float = 1.0
    command_attempts: int = 3
    onboard_component: int = ONBOARD_COMPONENT
    mission_timeout_s: float = 1.5
    mission_retries: int = 5
    record_sent: bool = True
    signing_key_path: Path | None = None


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


@dataclass
class _Script:
    """Runs scripted commands in order; ``@T`` ones wait for T s after the first autopilot heartbeat."""

    items: list[ScriptedCommand]
    takeoff_alt_m: float | None = None
    current: CommandHandle | MissionUploadHandle | None = None
    done: list[CommandHandle | MissionUploadHandle] = field(default_factory=list)
    t0: float | None = None

    def step(self, mon: Monitor, now: float) -> None:
        if self.t0 is None:
            if mon.state.autopilot.last_heartbeat_s is None:
                return
            self.t0 = now
        if self.current is not None:
            if not self.current.done:
                return
            self.done.append(self.current)
            self.current = None
        if not self.items:
            return
        nxt = self.items[0]
        if nxt.at_s is not None and now - self.t0 < nxt.at_s:
            return
        self.items.pop(0)
        try:
            if nxt.name == "goto":
                self.current = mon.goto(nxt.goals_enu_m[0])
            elif nxt.name == "mission":
                self.current = mon.upload_mission(nxt.goals_enu_m)
            else:
                self.current = mon.command(nxt.name, self.takeoff_alt_m if nxt.name == "takeoff" else None)
        except ValueError as exc:
            mon._event(f"{nxt.name}: not sent: {exc}")

    @property
    def finished(self) -> bool:
        return not self.items and (self.current is None or self.current.done)

    @property
    def all_accepted(self) -> bool:
        handles = [*self.done, *([self.current] if self.current is not None else [])]
        return all(h.accepted for h in handles)


@contextlib.contextmanager
def _cbreak(stream: TextIO) -> Iterator[int | None]:
    """Puts a TTY into cbreak mode (single key presses, no echo) and restores it; yields its fd or None."""
    if not stream.isatty():
        yield None
        return
    try:
        import termios
        import tty
    except ImportError:  # not POSIX: no key commands, the view still runs
        yield None
        return
    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield fd
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _read_keys(fd: int | None) -> str:
    if fd is None:
        return ""
    ready, _, _ = select.select([fd], [], [], 0)
    return os.read(fd, 32).decode("utf-8", "ignore") if ready else ""


def default_decoder_path() -> Path | None:
    """The shipped decoder (``onboard/models/decoder.onnx`` of this distribution), if installed.

    Located with ``importlib.util.find_spec`` so the onboard package is not imported (its dependencies are not
    the ground station's).
    """
    spec = importlib.util.find_spec("onboard")
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        p = Path(location) / "models" / "decoder.onnx"
        if p.is_file():
            return p
    return None


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-gcs``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-gcs",
        description=(
            "Ground station on the GCS MAVLink port (as QGroundControl connects): live view of the autopilot "
            "and the onboard computer, the decoded latent, a .tlog recording and operator commands."
        ),
        epilog="keys in the live view: a arm, t takeoff, o offboard, h hold, l land, r rtl, D disarm, "
        "v max/slab view, q quit",
    )
    p.add_argument("--url", default=None, help="pymavlink connection (default udpin:0.0.0.0:PORT)")
    p.add_argument("--port", type=int, default=14550, help="GCS UDP port to listen on (default 14550)")
    p.add_argument("--host", default="0.0.0.0", help="address to listen on (default 0.0.0.0)")
    p.add_argument(
        "--tlog", type=Path, default=None, help="record to this .tlog (default out/gcs/<time>.tlog)"
    )
    p.add_argument("--no-tlog", action="store_true", help="do not record")
    p.add_argument(
        "--decoder", type=Path, default=None, help="decoder.onnx (default: the shipped one if any)"
    )
    p.add_argument(
        "--view", choices=("max", "slab"), default="max", help="latent top view: max over z or slab"
    )
    p.add_argument("--plain", action="store_true", help="a text line per second instead of the live view")
    p.add_argument("--duration", type=float, default=None, help="exit after this many seconds")
    p.add_argument(
        "--command",
        action="append",
        default=[],
        metavar="NAME[:E,N,U[;E,N,U]][@T]",
        help=f"operator command to send ({', '.join(COMMANDS)}); @T: T s after the first heartbeat; repeatable. "
        "Retasking the onboard computer (component 191) in flight: goto:E,N,U sends one goal, E,N,U = east, "
        "north, up in metres in the vehicle's local frame (as latentpilot-onboard --goals), as COMMAND_INT "
        "MAV_CMD_DO_REPOSITION in MAV_FRAME_LOCAL_NED; mission:E,N,U;E,N,U uploads a goal list with the MAVLink "
        "mission protocol (MAV_CMD_NAV_WAYPOINT items, MAV_FRAME_LOCAL_NED). Each prints ACCEPTED or the refusal "
        "(DENIED, TEMPORARILY_REJECTED; INVALID, UNSUPPORTED, ... for a mission) with the onboard computer's "
        "reason, e.g. a goal outside its map or too far; quote a mission for the shell (';')",
    )
    p.add_argument(
        "--takeoff-alt", type=float, default=None, help="takeoff height above home (default MIS_TAKEOFF_ALT)"
    )
    p.add_argument("--sysid", type=int, default=1, help="vehicle system id (default 1)")
    p.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        help="MAVLink 2 signing key file (mode 600; 32 raw bytes or 64 hex digits); default: no signing",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs the ground station until q, Ctrl-C, SIGTERM or ``--duration``.

    Returns:
        0; 1 when a scripted command was not accepted, or (with ``--duration``) no autopilot was ever heard;
        2 for bad arguments or an unusable decoder.
    """
    from groundstation import display

    args = build_arg_parser().parse_args(argv)
    try:
        script = _Script([ScriptedCommand.parse(c) for c in args.command], args.takeoff_alt)
    except ValueError as exc:
        print(f"latentpilot-gcs: {exc}", file=sys.stderr)
        return 2
    decoder = None
    decoder_path = args.decoder or default_decoder_path()
    if decoder_path is not None:
        from groundstation.latent_view import DecoderError, LatentDecoder

        try:
            decoder = LatentDecoder(decoder_path)
        except DecoderError as exc:
            print(f"latentpilot-gcs: {exc}", file=sys.stderr)
            return 2
    tlog = None
    if not args.no_tlog:
        tlog = args.tlog or Path("out/gcs") / time.strftime("flight-%Y%m%d-%H%M%S.tlog")
    cfg = MonitorConfig(
        url=args.url or f"udpin:{args.host}:{args.port}",
        tlog_path=tlog,
        system_id=args.sysid,
        signing_key_path=args.signing_key,
    )
    try:
        mon = Monitor(cfg, latent_size=decoder.info.latent_size if decoder else 50)
    except (PermissionError, ValueError) as exc:
        # The loader's messages name the file and the problem, never the key.
        print(f"latentpilot-gcs: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        what = "signing key" if args.signing_key and exc.filename == str(args.signing_key) else cfg.url
        print(f"latentpilot-gcs: cannot open {what}: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    out = sys.stdout
    interactive = not args.plain and out.isatty()
    start = time.monotonic()
    view = display.LatentCache(decoder, args.view)
    try:
        if interactive:
            display.run_dashboard(mon, view, script.step, stop, args.duration, _read_keys, _cbreak)
        else:
            mon.on_event = lambda text: print(f"[gcs] {text}", file=out, flush=True)
            next_line = start
            printed_texts = 0
            while not stop.is_set():
                now = time.monotonic()
                if args.duration is not None and now - start >= args.duration:
                    break
                mon.poll(0.05)
                script.step(mon, now)
                new_texts = mon.state.statustext_count - printed_texts
                if new_texts > 0:
                    for st in list(mon.state.statustexts)[-new_texts:]:
                        print(display.statustext_line(st), file=out, flush=True)
                    printed_texts = mon.state.statustext_count
                if now >= next_line:
                    next_line += 1.0
                    print(display.plain_line(mon.state, now - start, view, now), file=out, flush=True)
    finally:
        for signum, handler in old.items():
            signal.signal(signum, handler)
        mon.close()
    heard = mon.state.autopilot.last_heartbeat_s is not None
    summary = (
        f"[gcs] done: {mon.received} messages received, {mon.sent} sent"
        + (
            f", {mon.rejected_signature} rejected by signing ({mon.replayed} replayed)"
            if mon.signing_enabled
            else ""
        )
        + (f", tlog {tlog} ({mon.tlog.frames if mon.tlog else 0} frames)" if tlog else "")
    )
    print(summary, file=out, flush=True)
    for h in [*script.done, *([script.current] if script.current else [])]:
        print(f"[gcs] command {h.describe()}", file=out, flush=True)
    if script.items or not script.all_accepted:
        print("[gcs] FAILED: not every scripted command was accepted", file=out, flush=True)
        return 1
    if args.duration is not None and not heard:
        print(f"[gcs] FAILED: no autopilot heartbeat on {cfg.url}", file=out, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
