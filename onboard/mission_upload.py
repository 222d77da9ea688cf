"""The MAVLink mission protocol, vehicle side, for the onboard computer's goals: upload and download.

Pure: messages in (pymavlink message objects and who sent them), messages out (pymavlink message objects to send,
and STATUSTEXT lines for the operator), time from an injectable clock. ``OnboardRuntime`` feeds it what
``AutopilotLink`` receives addressed to this component and sends what it returns; the link only filters
(addressed to component 191 exactly, from the autopilot or an allowed ground station) and sends.

Upload (mavlink.io, "Mission Protocol"): MISSION_COUNT -> MISSION_REQUEST_INT for seq 0 .. n-1, each answered by
a MISSION_ITEM_INT (the deprecated MISSION_ITEM is taken the same way, with float coordinates) -> MISSION_ACK.

* Only MAV_MISSION_TYPE_MISSION is taken; fence and rally plans get MAV_MISSION_UNSUPPORTED.
* Every item must be MAV_CMD_NAV_WAYPOINT (others: MAV_MISSION_UNSUPPORTED) in a frame ``onboard.goal_input``
  converts (others: MAV_MISSION_UNSUPPORTED_FRAME), and its goal must pass the runtime's checks (map, range:
  MAV_MISSION_INVALID; a coordinate not set or not finite: MAV_MISSION_INVALID_PARAM5_X / 6_Y / 7).
* A refused item ends the upload with that MISSION_ACK and a STATUSTEXT naming the item and the reason; the
  goals flown stay as they were (the spec's "errors are unrecoverable": both ends go idle).
* After the last item the whole list goes to the runtime, which may still refuse it for its phase (landing:
  MAV_MISSION_DENIED); otherwise it replaces the goals and the answer is MAV_MISSION_ACCEPTED.
* Out-of-sequence items are dropped (spec): a later item than the one expected makes the expected one be
  re-requested at once; an earlier one (a duplicate after one of our re-requests crossed it) is dropped quietly,
  since the request for the expected item is already out and its timeout covers a loss.
* Timeouts: the expected item is re-requested every ``item_timeout_s`` (the spec's recommended 250 ms for
  mission items), at most ``max_retries`` times (the spec's 5); then the upload is cancelled: MISSION_ACK
  MAV_MISSION_OPERATION_CANCELLED and a STATUSTEXT, goals unchanged.
* A new MISSION_COUNT from the same sender restarts its upload; one from another sender while an upload is
  running gets MAV_MISSION_DENIED. A duplicate of the last item after the final ACK gets that ACK again (the
  sender missed it).
* An empty upload (count 0) and MISSION_CLEAR_ALL would leave the vehicle without a goal: both are refused
  (MAV_MISSION_UNSUPPORTED, with the reason); a new mission or a DO_REPOSITION retasks it instead.

Download: MISSION_REQUEST_LIST -> MISSION_COUNT (every goal of the current list, reached ones included) ->
MISSION_REQUEST_INT / MISSION_REQUEST for each seq -> MISSION_ITEM_INT (MAV_CMD_NAV_WAYPOINT in
MAV_FRAME_LOCAL_NED, x and y as metres * 1e4; ``current`` marks the goal being flown) -> the GCS's MISSION_ACK.
The list is the one at the time of the MISSION_REQUEST_LIST, so a retask during the download cannot mix two.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from onboard import frames
from onboard.goal_input import LOCAL_INT_SCALE, FrameContext, GoalRefused, goal_from_position

FloatArray = npt.NDArray[np.float64]
Partner = tuple[int, int]  # (system id, component id) of the other end

# A few ground stations reading the list at once is plenty; the bound is what a peer can make us hold.
_MAX_DOWNLOADS = 8


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink2.enums[enum].get(int(value))
    return entry.name if entry is not None and not entry.name.endswith("ENUM_END") else f"{enum} {value}"


def mission_result_name(result: int) -> str:
    """``MAV_MISSION_ACCEPTED`` for 0 (the dialect's name; the number for an unknown value)."""
    return _enum_name("MAV_MISSION_RESULT", result)


@dataclass(frozen=True, slots=True)
class MissionProtocolConfig:
    """Timing and size of the mission protocol (mavlink.io's recommended defaults).

    Attributes:
        item_timeout_s: wait for a requested MISSION_ITEM_INT before requesting it again, s (spec: 250 ms).
        max_retries: re-requests of one item before the upload is cancelled (spec: 5).
        max_items: the longest mission taken; a longer one gets MAV_MISSION_NO_SPACE.
    """

    item_timeout_s: float = 0.25
    max_retries: int = 5
    max_items: int = 100

    def __post_init__(self) -> None:
        if not (math.isfinite(self.item_timeout_s) and self.item_timeout_s > 0):
            raise ValueError(f"item_timeout_s must be positive, got {self.item_timeout_s}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.max_items < 1:
            raise ValueError(f"max_items must be >= 1, got {self.max_items}")


class GoalAuthority(Protocol):
    """What the protocol asks of the runtime that owns the goals."""

    def frame_context(self) -> FrameContext:
        """The geodetic origin and home altitude known now (for global frames)."""
        ...

    def check_phase(self) -> None:
        """Raises ``GoalRefused`` when the flight's phase takes no new goals now."""
        ...

    def check_goal(self, goal_enu_m: FloatArray) -> None:
        """Raises ``GoalRefused`` for a goal outside the flight area or out of range."""
        ...

    def accept_goals(self, goals_enu_m: list[FloatArray]) -> None:
        """Makes the goals the ones flown (or raises ``GoalRefused``, changing nothing)."""
        ...

    def current_goals(self) -> tuple[list[FloatArray], int]:
        """The goal list flown now and the index of the current goal (for a download)."""
        ...


@dataclass
class MissionReply:
    """What to send for one input: STATUSTEXT lines first (so that a reason arrives before its ACK), then messages.

    Attributes:
        notes: lines for the operator (the caller sends them as STATUSTEXT warnings).
        messages: pymavlink messages, addressed to the partner, in the order to send.
    """

    notes: list[str] = field(default_factory=list)
    messages: list[Any] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.notes or self.messages)


@dataclass
class _Upload:
    partner: Partner
    count: int
    goals: list[FloatArray]
    requested_s: float
    retries: int = 0

    @property
    def expected(self) -> int:
        return len(self.goals)


class MissionServer:
    """The vehicle side of the mission protocol for this component's goals. Single-threaded.

    Args:
        authority: the runtime's goal checks and the goal list.
        config: timeouts, retries and the size limit.
        clock: monotonic clock, seconds (injectable for tests).
    """

    def __init__(
        self,
        authority: GoalAuthority,
        config: MissionProtocolConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.authority = authority
        self.config = config or MissionProtocolConfig()
        self._clock = clock
        self._upload: _Upload | None = None
        self._last_upload: tuple[Partner, int, int] | None = None  # partner, count, MISSION_ACK type sent
        self._downloads: dict[Partner, tuple[list[FloatArray], int]] = {}
        self.uploads_accepted = 0
        self.uploads_refused = 0
        self.uploads_timed_out = 0
        self.ignored = 0  # protocol messages that fit no transfer (an item with no upload running, ...)

    @property
    def busy(self) -> bool:
        """True while an upload is running."""
        return self._upload is not None

    # --- input ----------------------------------------------------------------------------------------

    def handle(self, msg: Any, source_system: int, source_component: int) -> MissionReply:
        """Takes one mission-protocol message addressed to this component and returns the answer.

        Args:
            msg: a pymavlink MISSION_COUNT, MISSION_ITEM_INT, MISSION_ITEM, MISSION_REQUEST_LIST,
                MISSION_REQUEST_INT, MISSION_REQUEST, MISSION_ACK or MISSION_CLEAR_ALL.
            source_system: its sender's system id.
            source_component: its sender's component id.

        Returns:
            What to send; empty when nothing is to be answered. Never raises for a message's content.
        """
        partner = (int(source_system), int(source_component))
        handler = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
        }.get(msg.get_type())
        if handler is None:
            self.ignored += 1
            return MissionReply()
        return handler(msg, partner)

    def service(self) -> MissionReply:
        """Re-requests an overdue item, or cancels the upload after the last retry. Call it every tick."""
        up = self._upload
        reply = MissionReply()
        if up is None or self._clock() - up.requested_s < self.config.item_timeout_s:
            return reply
        if up.retries < self.config.max_retries:
            up.retries += 1
            self._request(up, reply)
            return reply
        self._upload = None
        self.uploads_timed_out += 1
        reply.notes.append(
            f"mission upload from {up.partner[0]}/{up.partner[1]} cancelled: no item {up.expected} of {up.count} "
            f"after {1 + self.config.max_retries} requests; goals unchanged"
        )
        reply.messages.append(self._ack(up.partner, mavlink2.MAV_MISSION_OPERATION_CANCELLED))
        return reply

    # --- upload ---------------------------------------------------------------------------------------

    def _on_count(self, msg: Any, partner: Partner) -> MissionReply:
        reply = MissionReply()
        mission_type = int(getattr(msg, "mission_type", mavlink2.MAV_MISSION_TYPE_MISSION))
        count = int(msg.count)
        if mission_type != mavlink2.MAV_MISSION_TYPE_MISSION:
            return self._refuse(
                partner,
                mavlink2.MAV_MISSION_UNSUPPORTED,
                f"{_enum_name('MAV_MISSION_TYPE', mission_type)} is not kept here; only "
                "MAV_MISSION_TYPE_MISSION (goals)",
                mission_type,
            )
        up = self._upload
        if up is not None and up.partner != partner:
            return self._refuse(
                partner,
                mavlink2.MAV_MISSION_DENIED,
                f"an upload from {up.partner[0]}/{up.partner[1]} is running",
            )
        self._upload = None  # a new count from the same sender starts its upload afresh
        if count == 0:
            return self._refuse(
                partner,
                mavlink2.MAV_MISSION_UNSUPPORTED,
                "an empty mission would leave the vehicle without a goal; upload goals or send DO_REPOSITION",
            )
        if count > self.config.max_items:
            return self._refuse(
                partner,
                mavlink2.MAV_MISSION_NO_SPACE,
                f"{count} items, more than the {self.config.max_items} kept",
            )
        try:
            self.authority.check_phase()
        except GoalRefused as exc:
            return self._refuse(partner, exc.mission_result, exc.reason)
        self._last_upload = None
        self._upload = _Upload(partner, count, [], self._clock())
        self._request(self._upload, reply)
        return reply

    def _on_item(self, msg: Any, partner: Partner) -> MissionReply:
        reply = MissionReply()
        up = self._upload
        seq = int(msg.seq)
        if up is None or up.partner != partner:
            last = self._last_upload
            if up is None and last is not None and last[0] == partner and seq == last[1] - 1:
                # The sender did not get our final ACK and sends the last item again: the same answer.
                reply.messages.append(self._ack(partner, last[2]))
            else:
                self.ignored += 1
            return reply
        mission_type = int(getattr(msg, "mission_type", mavlink2.MAV_MISSION_TYPE_MISSION))
        if mission_type != mavlink2.MAV_MISSION_TYPE_MISSION:
            self._upload = None
            return self._refuse(
                partner,
                mavlink2.MAV_MISSION_UNSUPPORTED,
                f"item {seq} is {_enum_name('MAV_MISSION_TYPE', mission_type)} in a mission upload",
                mission_type,
            )
        if seq != up.expected:
            if seq > up.expected:
                self._request(up, reply)
            else:
                self.ignored += 1
            return reply
        where = f"item {seq} of {up.count}"
        command = int(msg.command)
        if command != mavlink2.MAV_CMD_NAV_WAYPOINT:
            self._upload = None
            return self._refuse(
                partner,
                mavlink2.MAV_MISSION_UNSUPPORTED,
                f"{where} is {_enum_name('MAV_CMD', command)}; only MAV_CMD_NAV_WAYPOINT is flown",
            )
        int_xy = msg.get_type() == "MISSION_ITEM_INT"
        try:
            goal = goal_from_position(
                int(msg.frame),
                float(msg.x),
                float(msg.y),
                float(msg.z),
                int_xy=int_xy,
                context=self.authority.frame_context(),
            )
            self.authority.check_goal(goal)
        except GoalRefused as exc:
            self._upload = None
            return self._refuse(partner, exc.mission_result, f"{where}: {exc.reason}")
        up.goals.append(goal)
        up.retries = 0
        if up.expected < up.count:
            self._request(up, reply)
            return reply
        self._upload = None
        try:
            self.authority.accept_goals(list(up.goals))
        except GoalRefused as exc:
            refused = self._refuse(partner, exc.mission_result, exc.reason)
            self._last_upload = (partner, up.count, exc.mission_result)
            return refused
        self.uploads_accepted += 1
        self._last_upload = (partner, up.count, mavlink2.MAV_MISSION_ACCEPTED)
        reply.messages.append(self._ack(partner, mavlink2.MAV_MISSION_ACCEPTED))
        return reply

    def _request(self, up: _Upload, reply: MissionReply) -> None:
        up.requested_s = self._clock()
        reply.messages.append(
            mavlink2.MAVLink_mission_request_int_message(
                up.partner[0], up.partner[1], up.expected, mavlink2.MAV_MISSION_TYPE_MISSION
            )
        )

    def _refuse(
        self,
        partner: Partner,
        result: int,
        reason: str,
        mission_type: int = mavlink2.MAV_MISSION_TYPE_MISSION,
    ) -> MissionReply:
        self.uploads_refused += 1
        return MissionReply(
            notes=[f"mission upload refused ({mission_result_name(result)}): {reason}"],
            messages=[self._ack(partner, result, mission_type)],
        )

    @staticmethod
    def _ack(partner: Partner, result: int, mission_type: int = mavlink2.MAV_MISSION_TYPE_MISSION) -> Any:
        return mavlink2.MAVLink_mission_ack_message(partner[0], partner[1], int(result), int(mission_type))

    def _on_ack(self, msg: Any, partner: Partner) -> MissionReply:
        up = self._upload
        if up is not None and up.partner == partner:
            # The sender cancels its upload (MAV_MISSION_OPERATION_CANCELLED, or any error): both ends go idle.
            self._upload = None
            return MissionReply(
                notes=[f"mission upload cancelled by {partner[0]}/{partner[1]}; goals unchanged"]
            )
        if self._downloads.pop(partner, None) is None:
            self.ignored += 1
        return MissionReply()

    def _on_clear_all(self, msg: Any, partner: Partner) -> MissionReply:
        mission_type = int(getattr(msg, "mission_type", mavlink2.MAV_MISSION_TYPE_MISSION))
        reply = self._refuse(
            partner,
            mavlink2.MAV_MISSION_UNSUPPORTED,
            "clearing would leave the vehicle without a goal; upload goals or send DO_REPOSITION",
            mission_type,
        )
        reply.notes[0] = reply.notes[0].replace("mission upload refused", "MISSION_CLEAR_ALL refused", 1)
        return reply

    # --- download -------------------------------------------------------------------------------------

    def _on_request_list(self, msg: Any, partner: Partner) -> MissionReply:
        mission_type = int(getattr(msg, "mission_type", mavlink2.MAV_MISSION_TYPE_MISSION))
        if mission_type != mavlink2.MAV_MISSION_TYPE_MISSION:
            # There is no fence or rally plan here: an empty one is the truth.
            count_msg = mavlink2.MAVLink_mission_count_message(partner[0], partner[1], 0, mission_type)
            return MissionReply(messages=[count_msg])
        goals, index = self.authority.current_goals()
        if partner not in self._downloads and len(self._downloads) >= _MAX_DOWNLOADS:
            self._downloads.pop(next(iter(self._downloads)))
        self._downloads[partner] = ([g.copy() for g in goals], index)
        return MissionReply(
            messages=[
                mavlink2.MAVLink_mission_count_message(partner[0], partner[1], len(goals), mission_type)
            ]
        )

    def _on_request(self, msg: Any, partner: Partner) -> MissionReply:
        mission_type = int(getattr(msg, "mission_type", mavlink2.MAV_MISSION_TYPE_MISSION))
        if mission_type != mavlink2.MAV_MISSION_TYPE_MISSION:
            return MissionReply(messages=[self._ack(partner, mavlink2.MAV_MISSION_UNSUPPORTED, mission_type)])
        snapshot = self._downloads.get(partner)
        goals, index = snapshot if snapshot is not None else self.authority.current_goals()
        seq = int(msg.seq)
        if not (0 <= seq < len(goals)):
            return MissionReply(messages=[self._ack(partner, mavlink2.MAV_MISSION_INVALID_SEQUENCE)])
        return MissionReply(messages=[mission_item_local_ned(partner, seq, goals[seq], current=seq == index)])


def mission_item_local_ned(
    partner: Partner, seq: int, goal_enu_m: Sequence[float] | FloatArray, current: bool
) -> Any:
    """A MAV_CMD_NAV_WAYPOINT MISSION_ITEM_INT for a goal, in MAV_FRAME_LOCAL_NED (x, y as metres * 1e4).

    Args:
        partner: (system, component) it is addressed to.
        seq: its sequence number.
        goal_enu_m: (3,) the goal, ENU metres.
        current: whether it is the goal flown now.

    Returns:
        The pymavlink message.
    """
    ned = frames.enu_to_ned(np.asarray(goal_enu_m, dtype=np.float64))
    return mavlink2.MAVLink_mission_item_int_message(
        partner[0],
        partner[1],
        int(seq),
        mavlink2.MAV_FRAME_LOCAL_NED,
        mavlink2.MAV_CMD_NAV_WAYPOINT,
        1 if current else 0,
        1,
        0.0,
        0.0,
        0.0,
        math.nan,
        round(float(ned[0]) * LOCAL_INT_SCALE),
        round(float(ned[1]) * LOCAL_INT_SCALE),
        float(ned[2]),
        mavlink2.MAV_MISSION_TYPE_MISSION,
    )


__all__ = [
    "GoalAuthority",
    "MissionProtocolConfig",
    "MissionReply",
    "MissionServer",
    "mission_item_local_ned",
    "mission_result_name",
]
