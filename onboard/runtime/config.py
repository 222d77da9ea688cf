"""What the flight loop is told (``RuntimeConfig``) and what it reports back (``RunSummary``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from configflags import flag
from onboard.contract_specs import CONTROL_RATE_HZ


@dataclass(frozen=True, slots=True)
class RuntimeConfig:
    """Behaviour of the flight loop.

    ``latentpilot-onboard`` derives its ``--startup``, ``--land``/``--no-land`` and ``--max-goal-range`` flags
    from these fields (``configflags``); the others have no flag.

    Attributes:
        rate_hz: control tick rate.
        startup: "auto" arms, takes off (PX4 Takeoff), streams, then switches to Offboard; "operator" waits
            for the operator to arm and take off, streams setpoints once airborne, and flies the mission when
            the operator switches to Offboard.
        land_at_end: ask the autopilot to land after the last goal (--no-land: hold there instead).
        hover_at_end_s: brake-and-hover this long at the last goal before Hold or Land.
        stale_lidar_s: no new latent for this long = stale LiDAR (DESIGN.md: 0.3 s).
        stale_state_s: no state for this long = stale state (DESIGN.md: 0.2 s).
        brake_before_hold_s: a fault lasting this long escalates from brake-and-hover to Hold.
        hold_before_land_s: a fault lasting this long in Hold escalates to Land.
        offboard_stream_s: setpoints streamed before requesting Offboard (PX4 needs a live stream).
        health_rate_hz: NAMED_VALUE_FLOAT health figures to the ground station.
        ready_timeout_s: give up (exit non-zero) when telemetry or LiDAR never arrives.
        heartbeat_gap_restart_s: a "disarmed" HEARTBEAT after a silence this long, following an "armed" one, is
            an autopilot restart (PX4 sends HEARTBEAT at 1 Hz).
        max_goal_range_m: a goal sent in flight (DO_REPOSITION, mission upload) farther than this from the
            vehicle is refused, m; such goals are also checked against the mission's map, when it has one.
    """

    rate_hz: float = CONTROL_RATE_HZ
    startup: Literal["auto", "operator"] = "auto"
    land_at_end: bool = field(default=True, metadata=flag(name="--land"))
    hover_at_end_s: float = 2.0
    stale_lidar_s: float = 0.3
    stale_state_s: float = 0.2
    brake_before_hold_s: float = 1.0
    hold_before_land_s: float = 5.0
    offboard_stream_s: float = 0.5
    health_rate_hz: float = 2.0
    ready_timeout_s: float = 30.0
    heartbeat_gap_restart_s: float = 2.5
    max_goal_range_m: float = field(default=50.0, metadata=flag(name="--max-goal-range", metavar="M"))

    def __post_init__(self) -> None:
        if not (1.0 <= self.rate_hz <= 500.0):
            raise ValueError(f"rate_hz must be in [1, 500], got {self.rate_hz}")
        if self.startup not in ("auto", "operator"):
            raise ValueError(f"startup must be 'auto' or 'operator', got {self.startup!r}")
        for name in (
            "stale_lidar_s",
            "stale_state_s",
            "brake_before_hold_s",
            "hold_before_land_s",
            "offboard_stream_s",
            "health_rate_hz",
            "ready_timeout_s",
            "heartbeat_gap_restart_s",
            "max_goal_range_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value}")


@dataclass
class RunSummary:
    """What the flight loop did, for the operator and for tests."""

    phase: str = ""
    ok: bool = False
    reason: str = ""
    goals_reached: int = 0
    goals_total: int = 0
    ticks: int = 0
    deadline_misses: int = 0
    scans_received: int = 0
    scans_integrated: int = 0
    scans_dropped_busy: int = 0
    scans_unregistered: int = 0
    fault_events: dict[str, int] = field(default_factory=dict)
    autopilot_restarts: int = 0
    lidar_stats: dict[str, int] = field(default_factory=dict)
    link_stats: dict[str, int] = field(default_factory=dict)
    brake_ticks: int = 0
    guarded_ticks: int = 0
    recovery_ticks: int = 0
    tick_errors: int = 0
    timings_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    warm_up_s: float = 0.0
    goals_retasked: int = (
        0  # in-flight goal changes accepted from the ground station (DO_REPOSITION, uploads)
    )
    # The flight recorder's counts (``onboard.recording.RecorderStats``) when one recorded; empty otherwise.
    recording: dict[str, Any] = field(default_factory=dict)
