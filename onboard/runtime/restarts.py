"""Noticing that the autopilot rebooted under the runtime (docs/reliability.md, "Fault injection")."""

from __future__ import annotations

import math

from onboard.messages import AutopilotStatus


class RestartDetector:
    """Tells an autopilot reboot from the estimator's clock resets and from the HEARTBEAT.

    Two signs, either enough: the autopilot's boot clock went back (the estimator counts its resets), or a
    HEARTBEAT after a silence longer than ``heartbeat_gap_s`` says "disarmed" where the one before said "armed"
    (a rebooted autopilot's first HEARTBEAT can come before the first timestamped sample that shows the reset).

    Args:
        heartbeat_gap_s: the silence, seconds, after which a "disarmed" HEARTBEAT is a reboot.
    """

    def __init__(self, heartbeat_gap_s: float) -> None:
        self.heartbeat_gap_s = heartbeat_gap_s
        self.clock_resets = 0  # the estimator's count at the last check
        self._last_heartbeat_s = math.inf
        self._last_heartbeat_armed = False

    def check(self, clock_resets: int, status: AutopilotStatus | None) -> bool:
        """Whether the autopilot restarted since the last check.

        Args:
            clock_resets: the estimator's count of autopilot clock resets.
            status: the link's newest HEARTBEAT state (None before the first).
        """
        clock_went_back = clock_resets != self.clock_resets
        self.clock_resets = clock_resets
        rebooted_quiet = False
        if status is not None:
            hb_s = status.heartbeat_monotonic_s
            gap_s = hb_s - self._last_heartbeat_s
            rebooted_quiet = gap_s > self.heartbeat_gap_s and not status.armed and self._last_heartbeat_armed
            if hb_s != self._last_heartbeat_s:
                self._last_heartbeat_s = hb_s
                self._last_heartbeat_armed = status.armed
        return clock_went_back or rebooted_quiet
