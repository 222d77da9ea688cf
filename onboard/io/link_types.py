"""What the autopilot link hands out: command handles, commands and mission messages addressed to us, the
result of one ``poll()`` and the link's counters (``onboard.io.autopilot_link`` re-exports all of them).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Final

from pymavlink.dialects.v20 import common as mavlink2

from onboard.messages import AttitudeSample, AutopilotStatus, ImuSample, PositionSample, StatusText

__all__ = [
    "MISSION_PROTOCOL_TYPES",
    "CommandHandle",
    "CommandState",
    "IncomingCommand",
    "IncomingMissionMessage",
    "LinkStats",
    "PollResult",
]

_MAV_RESULT_ACCEPTED: Final = mavlink2.MAV_RESULT_ACCEPTED


class CommandState(enum.Enum):
    """Life of a COMMAND_LONG sent to the autopilot."""

    PENDING = "pending"
    ACKED = "acked"  # a final COMMAND_ACK arrived; see CommandHandle.result
    TIMED_OUT = "timed_out"
    SUPERSEDED = "superseded"  # the same command was sent again before this one was answered


@dataclass
class CommandHandle:
    """A command in flight; ``poll()`` updates it. Compare ``result`` with ``mavlink2.MAV_RESULT_*``.

    Attributes:
        command: MAV_CMD id.
        params: The seven COMMAND_LONG parameters.
        target_component: Component the command was sent to.
        state: Where it stands.
        result: MAV_RESULT of the final ACK (None until acked).
        progress: Progress of the last IN_PROGRESS ack (0-100, 255 unknown).
        attempts: Times it was sent.
        sent_monotonic_s: Local time of the first send.
        done_monotonic_s: Local time it stopped being pending (None while pending).
    """

    command: int
    params: tuple[float, float, float, float, float, float, float]
    target_component: int
    state: CommandState = CommandState.PENDING
    result: int | None = None
    progress: int = 0
    attempts: int = 0
    sent_monotonic_s: float = 0.0
    done_monotonic_s: float | None = None
    _last_sent_s: float = field(default=0.0, repr=False)

    @property
    def done(self) -> bool:
        """True once acked, timed out or superseded."""
        return self.state is not CommandState.PENDING

    @property
    def accepted(self) -> bool:
        """True if the autopilot answered MAV_RESULT_ACCEPTED."""
        return self.state is CommandState.ACKED and self.result == _MAV_RESULT_ACCEPTED


@dataclass(frozen=True, slots=True)
class IncomingCommand:
    """A COMMAND_LONG / COMMAND_INT addressed to this component by the autopilot or an allowed GCS.

    Attributes:
        command: MAV_CMD id.
        params: param1..param7 (for COMMAND_INT, x and y are the raw integers as floats).
        source_system: Sender's system id (answer with ``send_command_ack`` to it).
        source_component: Sender's component id.
        received_monotonic_s: Local receive time.
        frame: The MAV_FRAME of a COMMAND_INT's x, y, z; None for a COMMAND_LONG (which has no frame field).
    """

    command: int
    params: tuple[float, ...]
    source_system: int
    source_component: int
    received_monotonic_s: float
    frame: int | None = None


# The mission protocol's messages a vehicle answers (upload, download, clear).
MISSION_PROTOCOL_TYPES: Final = frozenset(
    {
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_ACK",
        "MISSION_CLEAR_ALL",
    }
)


@dataclass(frozen=True, slots=True)
class IncomingMissionMessage:
    """A mission-protocol message addressed to this component by the autopilot or an allowed GCS.

    Attributes:
        msg: The pymavlink message (one of ``MISSION_PROTOCOL_TYPES``).
        source_system: Sender's system id (answers are addressed to it).
        source_component: Sender's component id.
        received_monotonic_s: Local receive time.
    """

    msg: Any
    source_system: int
    source_component: int
    received_monotonic_s: float


@dataclass
class PollResult:
    """Everything one ``poll()`` collected, oldest first in every list.

    Attributes:
        attitude: ATTITUDE_QUATERNION samples.
        position: LOCAL_POSITION_NED and ODOMETRY samples (see ``PositionSample.source``).
        imu: HIGHRES_IMU samples.
        status: The newest autopilot status if a HEARTBEAT or EXTENDED_SYS_STATE changed it, else None.
        status_texts: STATUSTEXTs from the autopilot.
        command_results: Commands that finished (acked, timed out, superseded) during this poll.
        incoming_commands: Commands addressed to us by allowed senders.
        mission_messages: Mission-protocol messages addressed to us by allowed senders.
    """

    attitude: list[AttitudeSample] = field(default_factory=list)
    position: list[PositionSample] = field(default_factory=list)
    imu: list[ImuSample] = field(default_factory=list)
    status: AutopilotStatus | None = None
    status_texts: list[StatusText] = field(default_factory=list)
    command_results: list[CommandHandle] = field(default_factory=list)
    incoming_commands: list[IncomingCommand] = field(default_factory=list)
    mission_messages: list[IncomingMissionMessage] = field(default_factory=list)

    def merge(self, newer: PollResult) -> None:
        """Appends a later result to this one (used to keep what blocking helpers read)."""
        self.attitude.extend(newer.attitude)
        self.position.extend(newer.position)
        self.imu.extend(newer.imu)
        if newer.status is not None:
            self.status = newer.status
        self.status_texts.extend(newer.status_texts)
        self.command_results.extend(newer.command_results)
        self.incoming_commands.extend(newer.incoming_commands)
        self.mission_messages.extend(newer.mission_messages)


@dataclass
class LinkStats:
    """Counters of the autopilot link.

    Attributes:
        received: MAVLink messages parsed (any source, including bad data).
        malformed: Bytes the parser could not turn into a message (bad CRC, bad prefix, unknown length...).
        bad_signature: Messages rejected by MAVLink 2 signing when a key is set: unsigned, wrongly signed or
            replayed (``replayed`` counts the last kind separately).
        replayed: Correctly signed messages rejected for their timestamp: not newer than the last one of their
            stream (a captured frame sent again), or a new stream more than a minute old.
        rejected_commands: COMMAND_LONG / COMMAND_INT addressed to this component by a sender that is neither
            the autopilot nor an allowed ground station (also counted in ``ignored_source``).
        rejected_mission_messages: Mission-protocol messages addressed to this component by such a sender (also
            counted in ``ignored_source``).
        ignored_source: Messages from a system/component other than the autopilot (and not an accepted
            command).
        not_for_us: Targeted messages (ACKs, commands) addressed to another system/component.
        non_finite: Telemetry dropped for NaN/inf (or a non-unit quaternion).
        unsupported_frame: ODOMETRY in a frame this link does not convert.
        link_errors: Exceptions while reading the connection (socket/serial errors).
        sent: Messages sent.
        send_errors: Sends that failed.
        heartbeats_sent: Own HEARTBEATs sent.
        rejected_setpoints: Setpoints not sent because they held non-finite numbers.
        thrust_clipped: Setpoints whose thrust was clipped into [0, 1].
        commands_sent: COMMAND_LONG transmissions, retries included.
        command_retries: Retransmissions after a 0.5 s timeout.
        command_timeouts: Commands that got no final ACK after all attempts.
        commands_superseded: Commands replaced by a newer send of the same command before an ACK.
    """

    received: int = 0
    malformed: int = 0
    bad_signature: int = 0
    replayed: int = 0
    rejected_commands: int = 0
    rejected_mission_messages: int = 0
    ignored_source: int = 0
    not_for_us: int = 0
    non_finite: int = 0
    unsupported_frame: int = 0
    link_errors: int = 0
    sent: int = 0
    send_errors: int = 0
    heartbeats_sent: int = 0
    rejected_setpoints: int = 0
    thrust_clipped: int = 0
    commands_sent: int = 0
    command_retries: int = 0
    command_timeouts: int = 0
    commands_superseded: int = 0
