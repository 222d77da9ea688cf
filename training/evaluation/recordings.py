"""Flight recordings of chosen evaluation episodes, in the onboard recorder's format (``latentpilot-view``).

An evaluated episode is a pure function of its seeds, so it can be flown again, in this process, with the
onboard flight recorder tapping the same core the pool's episode ran: every tick (the state the agent saw, its
observation, its command through the recovery and the guard, the setpoint) and every scan (points, TSDF,
latent). The re-flown outcome is checked against the evaluated one and the report says whether they agree.

Which episodes: ``"failures:N"`` (the first N episodes of each set that did not reach the goal), ``"all:N"``
(the first N of each set), or explicit ``"SET:INDEX"`` entries (``"test:17"``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.policy import InferenceError, Policy
from onboard.recording import EventRecord, FlightRecorder, RecorderConfig
from onboard.recording.taps import scan_record, static_info, tick_record
from sim_bridge.lidar import SimLidarFrame
from training.agent.rollout import EpisodeSpec, RolloutConfig, RolloutEngine

_SELECTOR = re.compile(r"^(?:(failures|all):(\d+)|(train|val|test):(\d+))$")


class RecordingSelectionError(ValueError):
    """A selector of episodes to record is malformed."""


@dataclass(frozen=True)
class RecordedEpisode:
    """One recording written.

    Attributes:
        set: layout set.
        index: episode index in the set.
        path: the ``.rrd`` file.
        outcome: the evaluated outcome.
        reflown_outcome: the outcome of the recorded flight (the same, for a deterministic episode).
        bytes: file size.
    """

    set: str
    index: int
    path: str
    outcome: str
    reflown_outcome: str
    bytes: int


def parse_selectors(selectors: Sequence[str]) -> list[tuple[str, int]]:
    """Validates selectors; returns (kind, number) pairs: kind is "failures", "all" or a set name.

    Raises:
        RecordingSelectionError: naming the selector.
    """
    parsed = []
    for text in selectors:
        m = _SELECTOR.match(text.strip())
        if m is None:
            raise RecordingSelectionError(
                f"episode selector {text!r}: expected failures:N, all:N or SET:INDEX (SET train, val or test)"
            )
        kind = m.group(1) or m.group(3)
        parsed.append((kind, int(m.group(2) or m.group(4))))
    return parsed


def choose(
    selectors: Sequence[tuple[str, int]], results: Sequence[Any], sets: Sequence[str], per_set: int
) -> list[int]:
    """Indices into ``results`` (ordered set by set, ``per_set`` each) that the selectors pick, in order."""
    chosen: list[int] = []
    for kind, n in selectors:
        for s_i, split in enumerate(sets):
            base = s_i * per_set
            if kind in ("failures", "all"):
                picked = [
                    base + e for e in range(per_set) if kind == "all" or results[base + e].outcome != "goal"
                ][:n]
            elif kind == split and n < per_set:
                picked = [base + n]
            else:
                picked = []
            chosen += [k for k in picked if k not in chosen]
    return chosen


def record_episode(
    rollout: RolloutConfig,
    policy: Policy,
    spec: EpisodeSpec,
    path: Path,
    title: str,
) -> tuple[str, int]:
    """Flies one episode again with the student (the agent through the core) and records it.

    Args:
        rollout: the evaluation's episode rules.
        policy: the models it flew.
        spec: the episode.
        path: the ``.rrd`` to write.
        title: the recording's name in the viewer.

    Returns:
        The re-flown outcome and the file's size in bytes.
    """
    engine = RolloutEngine(rollout)
    flight = engine.start(policy, spec)
    recorder = FlightRecorder(
        RecorderConfig(path, lossless=True, recording_name=title),
        static_info(flight.core, rollout.goal_radius_m, {"episode": title}),
    )
    recorder.start()
    try:

        def on_scan(frame: SimLidarFrame, position: np.ndarray, quat: np.ndarray, update: Any) -> None:
            # The frame ends at its last column; its middle is half a revolution earlier.
            t = flight.elapsed_s
            recorder.scan(
                scan_record(
                    t, frame.range_m_destaggered, flight.core, position, quat, update, with_voxels=True
                )
            )

        flight.scan_listener = on_scan
        goal = tuple(float(v) for v in flight.goal_enu_m)
        recorder.event(EventRecord(0.0, f"episode {title}: goal {goal} m ENU", (goal,)))  # type: ignore[arg-type]
        while (outcome := flight.begin_tick()) is None:
            seen = flight.seen
            action = None
            braking = False
            try:
                action = flight.student_action()
                command = action.command
            except InferenceError:
                command = flight.brake()
                braking = True
            recorder.tick(
                tick_record(
                    flight.elapsed_s,
                    "mission",
                    seen.position_enu_m,
                    seen.velocity_enu_m_s,
                    seen.quat_enu_flu,
                    0.0,
                    flight.goal_enu_m,
                    flight.core,
                    action,
                    command,
                    braking,
                    0,
                )
            )
            flight.apply(command)
        recorder.event(EventRecord(flight.elapsed_s, f"episode over: {outcome}"))
    finally:
        stats = recorder.close()
    if stats.writer_error:
        raise RuntimeError(f"recording {path}: {stats.writer_error}")
    return outcome, stats.bytes


def recordings_markdown(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The report's section listing the recordings (``RecordedEpisode`` rows) with their view commands."""
    lines = [
        "## Flight recordings",
        "",
        "Episodes flown again with the onboard flight recorder on (open one with the command beside it):",
        "",
        "| set | episode | outcome | re-flown | view |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['set']} | {r['index']} | {r['outcome']} | {r['reflown_outcome']} | "
            f"`latentpilot-view {r['path']}` |"
        )
    return [*lines, ""]
