"""The ground station's mission upload to the onboard computer: handles, the protocol's client side, encodings.

``latentpilot-gcs`` (``groundstation.monitor``) uploads a goal list with the MAVLink mission protocol:
MISSION_COUNT to the onboard component, a MAV_CMD_NAV_WAYPOINT MISSION_ITEM_INT in MAV_FRAME_LOCAL_NED for each
MISSION_REQUEST_INT, until the MISSION_ACK; without an answer within the timeout the last message is sent again,
a bounded number of times.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from groundstation.state import ONBOARD_COMPONENT

M = mavutil.mavlink
# The ground station's own ids (groundstation.monitor sends with them; the vehicle's answers address them).
GCS_SYSTEM_ID = 255
# MAV_COMP_ID_MISSIONPLANNER: the component id QGroundControl and MAVProxy use.
GCS_COMPONENT_ID = 190
# MAVLink's integer encoding of local x, y (COMMAND_INT, MISSION_ITEM_INT): metres * 1e4.
_LOCAL_INT_SCALE = 1e4
_INT32_LIMIT = 2**31 - 1


def local_ned_ints(goal_enu_m: tuple[float, float, float]) -> tuple[int, int, float]:
    """(x, y, z) of an ENU goal in MAV_FRAME_LOCAL_NED for integer fields: north, east * 1e4, and down in metres.

    Raises:
        ValueError: a coordinate too large for an int32 field.
    """
    east, north, up = goal_enu_m
    x, y = round(north * _LOCAL_INT_SCALE), round(east * _LOCAL_INT_SCALE)
    if not (abs(x) < _INT32_LIMIT and abs(y) < _INT32_LIMIT):
        raise ValueError(f"goal {goal_enu_m} m is too far for MAVLink's local int32 fields (214 km)")
    return x, y, -float(up)


def mission_result_name(result: int | None) -> str:
    """``ACCEPTED``, ``INVALID``, ... for a MAV_MISSION_RESULT; ``NO_ACK`` for None (timed out)."""
    if result is None:
        return "NO_ACK"
    entry = mavlink2.enums["MAV_MISSION_RESULT"].get(int(result))
    if entry is None or entry.name.endswith("ENUM_END"):
        return f"MAV_MISSION_RESULT {result}"
    return entry.name.removeprefix("MAV_MISSION_")


@dataclass
class MissionUploadHandle:
    """A mission upload to the onboard computer in flight, and its outcome (the MISSION_ACK).

    Attributes:
        goals_enu_m: the goals, ENU metres (east, north, up) in the vehicle's local frame.
        target_component: the component that takes the mission (191, the onboard computer).
        max_retries: resends of the last message when nothing answers within the timeout.
        timeout_s: wait for the next MISSION_REQUEST_INT or the MISSION_ACK, s.
        name: "mission".
        retries: resends so far (of the MISSION_COUNT, or of the item last requested).
        items_sent: MISSION_ITEM_INTs sent, re-sends included.
        first_sent_s: local time the MISSION_COUNT was first sent (None before it).
        last_sent_s: local time of the latest send.
        last_item: the item last requested (None before the first request).
        result: MAV_MISSION_RESULT of the MISSION_ACK; None while pending or after a timeout.
        done: the ACK came, or the retries ran out.
        finished_s: local time it became done.
        reason: the onboard computer's STATUSTEXT about the upload.
    """

    goals_enu_m: tuple[tuple[float, float, float], ...]
    target_component: int = ONBOARD_COMPONENT
    max_retries: int = 5
    timeout_s: float = 1.5
    name: str = "mission"
    retries: int = 0
    items_sent: int = 0
    first_sent_s: float | None = None
    last_sent_s: float | None = None
    last_item: int | None = None
    result: int | None = None
    done: bool = False
    finished_s: float | None = None
    reason: str = ""

    @property
    def accepted(self) -> bool:
        """True when the vehicle answered MAV_MISSION_ACCEPTED."""
        return self.done and self.result == mavlink2.MAV_MISSION_ACCEPTED

    @property
    def result_name(self) -> str:
        """``ACCEPTED``, ``INVALID``, ... (MAV_MISSION_RESULT), ``NO_ACK`` after a timeout, ``PENDING`` before."""
        return "PENDING" if not self.done else mission_result_name(self.result)

    def describe(self) -> str:
        """A line for the operator: ``mission: ACCEPTED (3 goals, 0.21 s)``, with the reason when there is one."""
        n = len(self.goals_enu_m)
        what = f"{n} goal{'s' if n != 1 else ''}"
        if not self.done:
            return f"{self.name}: pending ({what}, {self.items_sent} items sent)"
        took = (
            f", {self.finished_s - self.first_sent_s:.2f} s"
            if self.finished_s is not None and self.first_sent_s is not None
            else ""
        )
        return f"{self.name}: {self.result_name} ({what}{took})" + (f": {self.reason}" if self.reason else "")


class MissionUploader:
    """The ground station's side of the MAVLink mission protocol (upload), one upload at a time.

    Args:
        mav: pymavlink's MAVLink object of the connection (its ``*_encode`` methods).
        send: sends one encoded message.
        system_id: the vehicle's system id.
        peer_known: whether the vehicle's address is known yet (nothing is sent before).
        event: reports a finished upload to the operator.
    """

    def __init__(
        self,
        mav: Any,
        send: Callable[[Any], None],
        system_id: int,
        peer_known: Callable[[], bool],
        event: Callable[[str], None],
    ) -> None:
        self._mav = mav
        self._send = send
        self._system_id = system_id
        self._peer_known = peer_known
        self._event = event
        self.current: MissionUploadHandle | None = None
        self.finished: list[MissionUploadHandle] = []

    def start(self, handle: MissionUploadHandle, now: float) -> None:
        """Makes ``handle`` the running upload (one still running is superseded); ``service`` sends it."""
        if self.current is not None and not self.current.done:
            self.finish(self.current, None, now, "superseded by a newer upload")
        self.current = handle

    def _send_mission_count(self, handle: MissionUploadHandle, now: float) -> None:
        self._send(
            self._mav.mission_count_encode(
                self._system_id,
                handle.target_component,
                len(handle.goals_enu_m),
                M.MAV_MISSION_TYPE_MISSION,
            )
        )
        handle.last_sent_s = now
        if handle.first_sent_s is None:
            handle.first_sent_s = now

    def _send_mission_item(self, handle: MissionUploadHandle, seq: int, now: float) -> None:
        x, y, z = local_ned_ints(handle.goals_enu_m[seq])
        self._send(
            self._mav.mission_item_int_encode(
                self._system_id,
                handle.target_component,
                seq,
                M.MAV_FRAME_LOCAL_NED,
                M.MAV_CMD_NAV_WAYPOINT,
                0,
                1,
                0.0,
                0.0,
                0.0,
                math.nan,
                x,
                y,
                z,
                M.MAV_MISSION_TYPE_MISSION,
            )
        )
        handle.items_sent += 1
        handle.last_item = seq
        handle.last_sent_s = now

    def service(self, now: float) -> None:
        """Sends the MISSION_COUNT of a new upload, or resends after a timeout, or gives up."""
        up = self.current
        if up is None or up.done or not self._peer_known():
            return
        if up.last_sent_s is None:
            self._send_mission_count(up, now)
            return
        if now - up.last_sent_s < up.timeout_s:
            return
        if up.retries >= up.max_retries:
            self.finish(up, None, now)
            return
        up.retries += 1
        if up.last_item is None:
            self._send_mission_count(up, now)
        else:
            self._send_mission_item(up, up.last_item, now)

    def on_message(self, msg: Any, now: float) -> None:
        """Takes a MISSION_REQUEST(_INT) or MISSION_ACK from the vehicle."""
        up = self.current
        if up is None or up.done:
            return
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (self._system_id, up.target_component):
            return
        if (int(msg.target_system), int(msg.target_component)) != (GCS_SYSTEM_ID, GCS_COMPONENT_ID):
            return
        if int(getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)) != M.MAV_MISSION_TYPE_MISSION:
            return
        if msg.get_type() == "MISSION_ACK":
            self.finish(up, int(msg.type), now)
            return
        seq = int(msg.seq)
        if 0 <= seq < len(up.goals_enu_m):
            self._send_mission_item(up, seq, now)

    def finish(self, handle: MissionUploadHandle, result: int | None, now: float, why: str = "") -> None:
        """Ends an upload with a MAV_MISSION_RESULT (None: no answer) and reports it."""
        handle.result = result
        handle.done = True
        handle.finished_s = now
        if why and not handle.reason:
            handle.reason = why
        self.finished.append(handle)
        self._event(handle.describe())
