"""What the flight loop tells the operator: STATUSTEXT notes, NAMED_VALUE_FLOAT health figures, timings.

Notes (phase changes, faults, refusals) go to the log, the run's events, the flight recorder and, as
STATUSTEXT, to the ground station; none of them may stop the loop. The health figures go out at
``RuntimeConfig.health_rate_hz`` as NAMED_VALUE_FLOAT (names within MAVLink's 10 characters).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from onboard.estimation import EstimatedState
from onboard.mission import GoalSequencer
from onboard.recording.recorder import EventRecord
from onboard.runtime.config import RunSummary
from onboard.runtime.failsafe import Fault
from onboard.runtime.mav import SEV_CRITICAL
from onboard.runtime.perception_worker import PerceptionWorker
from onboard.runtime.ports import AutopilotPort, LidarPort, RecorderPort
from onboard.runtime.timing import TimingRing

_LOG = logging.getLogger("latentpilot.onboard")

# Samples behind the rolling latency health figures (tick_p50, tick_p99, s2l_p99).
_HEALTH_TICK_WINDOW = 500
_HEALTH_SCAN_WINDOW = 100
# Dropped-and-counted input figures (DESIGN.md: malformed packets are counted, never crash anything):
# health figure name -> counter of the LiDAR receiver / of the autopilot link.
_LIDAR_COUNTERS = (
    ("lid_size", "wrong_size"),
    ("lid_fid", "wrong_frame_id"),
    ("lid_dup", "duplicates"),
    ("lid_inc", "incomplete_frames"),
    ("lid_part", "frames_partial"),
)
_LINK_COUNTERS = (("mav_nonf", "non_finite"), ("mav_bad", "malformed"))


class HealthReporter:
    """The runtime's reports: notes, rate-limited error reports, the health figures and the loop's timings.

    Args:
        link: where STATUSTEXT and NAMED_VALUE_FLOAT go.
        lidar: the LiDAR receiver (its drop counters are health figures).
        summary: the run's summary (events, counters).
        goals: the mission's goals (index and distance figures).
        worker: the perception thread (latent age, scan counts, scan-to-latent latency).
        clock: monotonic clock.
        recorder: the flight recorder notes go to as well, if any.
        health_rate_hz: health figures per second.

    Attributes:
        time_origin_s: the run's start on ``clock``: recorder events are stamped relative to it.
        tick_s, jitter_s, record_s: the tick's duration, its start's lateness, and what recording it cost.
    """

    def __init__(
        self,
        link: AutopilotPort,
        lidar: LidarPort,
        summary: RunSummary,
        goals: GoalSequencer,
        worker: PerceptionWorker,
        clock: Callable[[], float],
        recorder: RecorderPort | None,
        health_rate_hz: float,
    ) -> None:
        self.link = link
        self.lidar = lidar
        self.summary = summary
        self.goals = goals
        self._worker = worker
        self._clock = clock
        self.recorder = recorder
        self._period_s = 1.0 / health_rate_hz
        self.time_origin_s = 0.0
        self._next_health_s = 0.0
        self._last_error = ""
        self._last_error_s = -math.inf
        self.tick_s = TimingRing()
        self.jitter_s = TimingRing()
        self.record_s = TimingRing()

    def note(self, text: str, severity: int) -> None:
        """Logs, records and sends a STATUSTEXT of this MAV_SEVERITY; never raises."""
        _LOG.info(text)
        self.summary.events.append(text)
        if self.recorder is not None:
            self.recorder.event(EventRecord(self._clock() - self.time_origin_s, text))
        try:
            self.link.send_statustext(severity, text[:200])
        except Exception:  # a report must never stop the loop (or the brake that follows it)
            _LOG.exception("STATUSTEXT not sent")

    def report_error(self, now: float, text: str, exc: Exception) -> None:
        """Logs and reports an unexpected exception: at once when new, then at most once a second."""
        if text == self._last_error and now - self._last_error_s < 1.0:
            return
        self._last_error, self._last_error_s = text, now
        _LOG.error(text, exc_info=exc)
        self.note(text, SEV_CRITICAL)

    def maybe_send_health(self, now: float, est: EstimatedState, fault: Fault) -> None:
        """Sends the health figures when they are due."""
        if now >= self._next_health_s:
            self._next_health_s = now + self._period_s
            self.send_health(now, est, fault)

    def send_health(self, now: float, est: EstimatedState, fault: Fault) -> None:
        """Sends every health figure as NAMED_VALUE_FLOAT."""
        for name, value in self.health_figures(now, est, fault).items():
            self.link.send_named_value_float(name, value)

    def health_figures(self, now: float, est: EstimatedState, fault: Fault) -> dict[str, float]:
        """The health figures by NAMED_VALUE_FLOAT name (-1 for an age or latency not known yet)."""
        lidar_age = now - self._worker.latent_time_s
        figures = {
            "lidar_age": lidar_age if math.isfinite(lidar_age) else -1.0,
            "state_age": est.age_s if math.isfinite(est.age_s) else -1.0,
            "dl_miss": float(self.summary.deadline_misses),
            "scans": float(self._worker.integrated),
            "fault": float(fault.value),
            "goal_idx": float(self.goals.index),
            # Rolling latency over the last ~10 s (500 ticks at 50 Hz, 100 scans at 10 Hz): an endurance run
            # sees latency drift from the GCS link, where the end-of-run summary has only whole-run figures.
            "tick_p50": self.tick_s.recent_percentile_ms(_HEALTH_TICK_WINDOW, 50.0),
            "tick_p99": self.tick_s.recent_percentile_ms(_HEALTH_TICK_WINDOW, 99.0),
            "s2l_p99": self._worker.scan_to_latent_s.recent_percentile_ms(_HEALTH_SCAN_WINDOW, 99.0),
            "ticks": float(self.summary.ticks),
            "guard": float(self.summary.guarded_ticks),
            "recover": float(self.summary.recovery_ticks),
        }
        if est.valid:
            figures["goal_dist"] = float(np.linalg.norm(self.goals.goal_enu_m - est.position_enu_m))
        lidar_stats = self.lidar.stats
        for name, attr in _LIDAR_COUNTERS:
            figures[name] = float(getattr(lidar_stats, attr))
        link_stats = self.link.stats
        for name, attr in _LINK_COUNTERS:
            figures[name] = float(getattr(link_stats, attr))
        return figures

    def timings_ms(self, agent_s: TimingRing) -> dict[str, dict[str, float]]:
        """The run's timing summaries, ms (``RunSummary.timings_ms``)."""
        timings = {
            "tick": self.tick_s.summary_ms(),
            "agent_and_convert": agent_s.summary_ms(),
            "tick_start_jitter": self.jitter_s.summary_ms(),
            "tsdf": self._worker.tsdf_s.summary_ms(),
            "encoder": self._worker.encode_s.summary_ms(),
            "scan_received_to_latent": self._worker.scan_to_latent_s.summary_ms(),
        }
        if self.recorder is not None:
            timings["recorder_tick"] = self.record_s.summary_ms()
        return timings
