"""The simulator's run summary: what a harness needs to know about a SITL run once it is over.

``latentpilot-sim --summary-json PATH`` writes one at shutdown (also when a harness stops it with SIGTERM), as
``latentpilot-onboard --summary-json`` does for the onboard runtime. Harnesses read it with
``read_sim_summary`` instead of parsing the simulator's log, whose wording is for people.

The file is JSON: a schema version, the run's timing figures, the collisions (time, what was hit, where, how
fast), the simulated autopilot's mode changes and its MAVLink counters. Times are simulation seconds; positions
are ENU metres in the world frame.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

SUMMARY_SCHEMA = 1
"""Bumped when a field changes meaning or goes away; readers refuse other versions."""


class SimSummaryError(ValueError):
    """A summary file is missing, unreadable or not a summary this code understands."""


@dataclass(frozen=True)
class SimCollision:
    """The vehicle touched something (``sim_bridge.simulator.CollisionEvent``, as written to the file)."""

    t_s: float
    geom: str
    pos_enu_m: tuple[float, float, float]
    speed_m_s: float


@dataclass(frozen=True)
class ModeChange:
    """The simulated autopilot entered a flight mode (PX4's name for it) at sim time ``t_s``."""

    t_s: float
    mode: str


@dataclass(frozen=True)
class SimSummary:
    """One SITL run, as the simulator saw it.

    Attributes:
        sim_time_s: simulated time flown.
        wall_s: wall-clock time of the run.
        real_time_factor: ``sim_time_s / wall_s``.
        max_lag_s: the largest lag of simulated time behind the wall clock's schedule.
        lidar_packets: LiDAR packets sent.
        collision_count: collisions (the length of ``collisions``).
        collisions: every collision, in time order.
        modes: the autopilot's mode changes, in time order (the boot mode first).
        counters: the autopilot link's counters (packets received, dropped, malformed, commands, ...).
    """

    sim_time_s: float
    wall_s: float
    real_time_factor: float
    max_lag_s: float
    lidar_packets: int
    collision_count: int
    collisions: tuple[SimCollision, ...] = ()
    modes: tuple[ModeChange, ...] = ()
    counters: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.collision_count != len(self.collisions):
            raise ValueError(
                f"collision_count {self.collision_count} != {len(self.collisions)} collisions listed"
            )

    def to_json(self) -> dict[str, Any]:
        """The summary as the JSON object the file holds (with its schema version)."""
        return {"schema": SUMMARY_SCHEMA, **asdict(self)}

    @classmethod
    def from_json(cls, obj: object) -> SimSummary:
        """Parses ``to_json``'s output.

        Raises:
            SimSummaryError: ``obj`` is not a summary of this schema.
        """
        if not isinstance(obj, dict):
            raise SimSummaryError(f"a summary is a JSON object, got {type(obj).__name__}")
        if obj.get("schema") != SUMMARY_SCHEMA:
            raise SimSummaryError(f"summary schema {obj.get('schema')!r}, this code reads {SUMMARY_SCHEMA}")
        try:
            collisions = tuple(
                SimCollision(
                    t_s=float(c["t_s"]),
                    geom=str(c["geom"]),
                    pos_enu_m=(float(c["pos_enu_m"][0]), float(c["pos_enu_m"][1]), float(c["pos_enu_m"][2])),
                    speed_m_s=float(c["speed_m_s"]),
                )
                for c in obj["collisions"]
            )
            modes = tuple(ModeChange(t_s=float(m["t_s"]), mode=str(m["mode"])) for m in obj["modes"])
            return cls(
                sim_time_s=float(obj["sim_time_s"]),
                wall_s=float(obj["wall_s"]),
                real_time_factor=float(obj["real_time_factor"]),
                max_lag_s=float(obj["max_lag_s"]),
                lidar_packets=int(obj["lidar_packets"]),
                collision_count=int(obj["collision_count"]),
                collisions=collisions,
                modes=modes,
                counters={str(k): int(v) for k, v in dict(obj["counters"]).items()},
            )
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise SimSummaryError(f"malformed summary: {exc!r}") from exc


def write_sim_summary(path: str | os.PathLike[str], summary: SimSummary) -> None:
    """Writes ``summary`` to ``path`` atomically (a reader never sees a torn file); creates the directory."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(summary.to_json(), f, indent=2)
            f.write("\n")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_sim_summary(path: str | os.PathLike[str]) -> SimSummary:
    """Reads a summary written by ``write_sim_summary``.

    Raises:
        SimSummaryError: the file is missing, is not JSON, or is not a summary of this schema.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SimSummaryError(f"no simulator summary at {p}: {exc.strerror}") from exc
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SimSummaryError(f"{p} is not JSON: {exc}") from exc
    try:
        return SimSummary.from_json(obj)
    except SimSummaryError as exc:
        raise SimSummaryError(f"{p}: {exc}") from exc
