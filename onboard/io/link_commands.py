"""Commands in flight to the autopilot, on MAVSDK's policy: an attempt waits ``timeout_s`` for its COMMAND_ACK,
a command is sent at most ``attempts`` times (``confirmation`` counting the retries), an IN_PROGRESS ack
restarts the wait, and sending a command again while it is pending supersedes the older send (ACKs carry only
the command id, so the two cannot be told apart).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

from pymavlink.dialects.v20 import common as mavlink2

from onboard.io.link_types import CommandHandle, CommandState, LinkStats

__all__ = ["CommandTracker"]

_MAV_RESULT_IN_PROGRESS: Final = mavlink2.MAV_RESULT_IN_PROGRESS


class CommandTracker:
    """The pending commands of one link, keyed by (command id, target component)."""

    def __init__(
        self,
        timeout_s: float,
        attempts: int,
        stats: LinkStats,
        transmit: Callable[[CommandHandle, int], object],
    ) -> None:
        """Sets the policy.

        Args:
            timeout_s: Wait for an ACK per attempt.
            attempts: Sends of one command before it times out.
            stats: The link's counters (``commands_sent``, ``command_retries``, ``command_timeouts``,
                ``commands_superseded``).
            transmit: Sends one COMMAND_LONG for a handle with the given ``confirmation``.
        """
        self._timeout_s = timeout_s
        self._attempts = attempts
        self._stats = stats
        self._transmit_fn = transmit
        self.pending: dict[tuple[int, int], CommandHandle] = {}

    def start(self, handle: CommandHandle, now: float, finished: list[CommandHandle]) -> None:
        """Sends a new command, superseding a pending one with the same key (appended to ``finished``)."""
        key = (handle.command, handle.target_component)
        older = self.pending.pop(key, None)
        if older is not None:
            older.state = CommandState.SUPERSEDED
            older.done_monotonic_s = now
            self._stats.commands_superseded += 1
            finished.append(older)
        self.pending[key] = handle
        self._transmit(handle, now)

    def _transmit(self, handle: CommandHandle, now: float) -> None:
        self._transmit_fn(handle, min(handle.attempts, 255))
        handle.attempts += 1
        handle._last_sent_s = now
        self._stats.commands_sent += 1

    def service(self, now: float, finished: list[CommandHandle]) -> None:
        """Retransmits commands whose attempt timed out; those out of attempts time out into ``finished``."""
        for key, handle in list(self.pending.items()):
            if now - handle._last_sent_s < self._timeout_s:
                continue
            if handle.attempts < self._attempts:
                self._stats.command_retries += 1
                self._transmit(handle, now)
                continue
            handle.state = CommandState.TIMED_OUT
            handle.done_monotonic_s = now
            self._stats.command_timeouts += 1
            del self.pending[key]
            finished.append(handle)

    def on_ack(
        self,
        key: tuple[int, int],
        result: int,
        progress: int,
        now: float,
        finished: list[CommandHandle],
    ) -> None:
        """Takes a COMMAND_ACK for the command ``key``; a final one moves its handle into ``finished``."""
        handle = self.pending.get(key)
        if handle is None:
            return  # an ACK to a retry we already have the answer for, or to nothing we sent
        if result == _MAV_RESULT_IN_PROGRESS:
            handle.progress = int(progress)
            handle._last_sent_s = now  # IN_PROGRESS restarts the wait, as in MAVSDK
            return
        handle.result = int(result)
        handle.state = CommandState.ACKED
        handle.done_monotonic_s = now
        del self.pending[(handle.command, handle.target_component)]
        finished.append(handle)
