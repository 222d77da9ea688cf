"""Mission metrics of flown episodes, overall and by difficulty: what a field reviewer asks after the goal rate.

Per episode, from its trajectory and its geometry (`training.evaluation.difficulty`: the shortest
collision-free path, "A*", at the airframe's bounding radius):

* mission progress: the share of the shortest way to the goal the flight covered,
  ``(A*(spawn -> goal) - A*(end -> goal)) / A*(spawn -> goal)`` clipped to [0, 1], and 1 for a goal. Geodesic,
  not Euclidean: a flight that went round a baffle towards its gap made progress even where it ended no nearer
  the goal in a straight line. The end's distance costs no second search (the goal's field holds every cell's).
* goal velocity: ``A* length / time to goal``, goal episodes only (FlightBench's average goal velocity): how
  fast the mission was done, not how fast the vehicle flew.
* path over A*: flown path length over the A* length, goal episodes only (1 flies the shortest way).
* time to goal: goal episodes only.

A metric that does not apply to an episode (goal velocity of a collision, progress towards a goal no path
reaches) is NaN, and the aggregates skip NaNs and say how many episodes they are over. `mission_table` gives the
mean and median of each over episodes, overall and per difficulty bin, as plain dicts for the report's JSON.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from sim_bridge.worlds import World
from training.evaluation.difficulty import (
    DIFFICULTY_BIN_EDGES,
    DIFFICULTY_BINS,
    DifficultySettings,
    difficulty_from_field,
    episode_altitude_m,
    goal_field,
    polyline_length_m,
)

UNKNOWN_BIN = "unknown"
"""The bin of an episode recorded without a difficulty (a report written before it)."""

MISSION_METRICS: tuple[tuple[str, str], ...] = (
    ("path_ratio", "path ratio"),
    ("mission_progress", "progress"),
    ("goal_velocity_m_s", "goal velocity [m/s]"),
    ("path_over_astar", "path / A*"),
    ("time_to_goal_s", "time to goal [s]"),
)
"""(key, title) of the aggregated metrics, in table order."""


def trajectory_length_m(positions_enu_m: npt.ArrayLike) -> float:
    """Flown path length: the summed distances between consecutive positions (0 for fewer than two)."""
    return polyline_length_m(np.asarray(positions_enu_m, dtype=np.float64).reshape(-1, 3))


def mission_progress(astar_length_m: float, remaining_m: float, reached: bool) -> float:
    """Share of the shortest way to the goal covered, in [0, 1].

    Args:
        astar_length_m: shortest path length from the spawn (``inf``: the goal is unreachable).
        remaining_m: shortest path length from where the episode ended.
        reached: whether the episode reached the goal.

    Returns:
        1 for a goal or a spawn on the goal; NaN for an unreachable goal not reached; else
        ``(astar_length_m - remaining_m) / astar_length_m`` clipped to [0, 1] (0 when it ended further away).
    """
    if reached or astar_length_m == 0.0:
        return 1.0
    if not math.isfinite(astar_length_m) or math.isnan(remaining_m):
        return math.nan
    return float(np.clip((astar_length_m - remaining_m) / astar_length_m, 0.0, 1.0))


def goal_velocity_m_s(astar_length_m: float, time_s: float, reached: bool) -> float:
    """FlightBench's average goal velocity: the A* length over the time to the goal; NaN unless reached."""
    if not reached or not math.isfinite(astar_length_m) or time_s <= 0.0:
        return math.nan
    return astar_length_m / time_s


def path_over_astar(path_length_m: float, astar_length_m: float, reached: bool) -> float:
    """Flown path length over the A* length (1 is the shortest way); NaN unless reached."""
    if not reached or not math.isfinite(astar_length_m) or astar_length_m <= 0.0:
        return math.nan
    return path_length_m / astar_length_m


def time_to_goal_s(time_s: float, reached: bool) -> float:
    """The episode's time where it reached the goal; NaN otherwise."""
    return time_s if reached else math.nan


def episode_mission(
    world: World,
    spawn_enu_m: npt.ArrayLike,
    goal_enu_m: npt.ArrayLike,
    positions_enu_m: npt.ArrayLike,
    time_s: float,
    reached: bool,
    settings: DifficultySettings | None = None,
) -> dict[str, Any]:
    """The difficulty and mission fields of a flown episode (named as `harness.EpisodeResult` holds them).

    One search of the world's slice from the goal serves both the spawn's A* length and the end's.

    Args:
        world: the layout.
        spawn_enu_m: (3,) spawn.
        goal_enu_m: (3,) goal.
        positions_enu_m: (N, 3) flown positions; the last is where the episode ended (the spawn when empty).
        time_s: the episode's duration.
        reached: whether it reached the goal.
        settings: slice and search settings.

    Returns:
        ``astar_length_m``, ``path_ratio``, ``difficulty_bin``, ``line_blocked_fraction``,
        ``mission_progress`` and ``goal_velocity_m_s``; None for a metric that does not apply (NaN from the
        functions above), ``inf`` length and ratio for an unreachable goal.
    """
    s = settings or DifficultySettings()
    field = goal_field(world, goal_enu_m, episode_altitude_m(spawn_enu_m, goal_enu_m), s)
    difficulty = difficulty_from_field(field, world, spawn_enu_m, s)
    pos = np.asarray(positions_enu_m, dtype=np.float64).reshape(-1, 3)
    if reached:
        remaining_m = 0.0  # a goal's progress is 1 whatever the end's distance: no second path
    else:
        remaining_m = field.geodesic_m(pos[-1]) if len(pos) else difficulty.astar_length_m
    fields = {
        "astar_length_m": difficulty.astar_length_m,
        "path_ratio": difficulty.path_ratio,
        "difficulty_bin": difficulty.difficulty_bin,
        "line_blocked_fraction": difficulty.line_blocked_fraction,
        "mission_progress": mission_progress(difficulty.astar_length_m, remaining_m, reached),
        "goal_velocity_m_s": goal_velocity_m_s(difficulty.astar_length_m, time_s, reached),
    }
    # None, not NaN, for what does not apply: JSON null, and records that compare equal after a round trip.
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in fields.items()}


def _value(episode: Mapping[str, Any], key: str) -> float:
    """A metric of one episode's record (NaN where it does not apply or the record lacks it)."""

    def number(name: str) -> float:
        value = episode.get(name)
        return math.nan if value is None else float(value)

    reached = episode.get("outcome") == "goal"
    if key == "path_over_astar":
        return path_over_astar(number("path_length_m"), number("astar_length_m"), reached)
    if key == "time_to_goal_s":
        return time_to_goal_s(number("time_s"), reached)
    return number(key)


def _stats(values: Sequence[float]) -> dict[str, float | int]:
    """n, mean and median of the finite values (an unreachable goal's ``inf`` ratio is counted by its bin)."""
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    if not v.size:
        return {"n": 0, "mean": math.nan, "median": math.nan}
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v))}


def mission_summary(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Episodes, goals and the n / mean / median of each of `MISSION_METRICS` over episode records.

    Args:
        episodes: per-episode records as the report's JSON holds them (``harness.EpisodeResult`` fields).
    """
    n = len(episodes)
    goals = sum(e.get("outcome") == "goal" for e in episodes)
    out: dict[str, Any] = {"episodes": n, "goals": goals, "goal_rate": goals / n if n else math.nan}
    for key, _ in MISSION_METRICS:
        out[key] = _stats([_value(e, key) for e in episodes])
    return out


def mission_table(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """`mission_summary` over all the episodes and per difficulty bin.

    Returns:
        ``{"overall": summary, "by_difficulty": {bin: summary}}``: every bin of `DIFFICULTY_BINS`, then
        `UNREACHABLE_BIN` and `UNKNOWN_BIN` where an episode falls in them.
    """
    by_bin: dict[str, list[Mapping[str, Any]]] = {b: [] for b in DIFFICULTY_BINS}
    for e in episodes:
        by_bin.setdefault(str(e.get("difficulty_bin") or UNKNOWN_BIN), []).append(e)
    return {
        "overall": mission_summary(episodes),
        "by_difficulty": {b: mission_summary(group) for b, group in by_bin.items()},
    }


def bin_label(name: str) -> str:
    """A bin's name with its path-ratio range ("mild [1.05, 1.2)")."""
    if name not in DIFFICULTY_BINS:
        return name
    k = DIFFICULTY_BINS.index(name)
    upper = f"{DIFFICULTY_BIN_EDGES[k + 1]:g})" if k + 1 < len(DIFFICULTY_BIN_EDGES) else "inf)"
    return f"{name} [{DIFFICULTY_BIN_EDGES[k]:g}, {upper}"


def _cell(stats: Mapping[str, Any], digits: int) -> str:
    if not stats["n"]:
        return "-"
    return f"{stats['mean']:.{digits}f} ({stats['median']:.{digits}f})"


def mission_markdown(table: Mapping[str, Any]) -> list[str]:
    """`mission_table` as Markdown lines: one row overall, one per bin that holds episodes."""
    lines = [
        "Mission metrics by difficulty, mean (median): the path ratio is the shortest collision-free path at "
        "the airframe's bounding radius over the straight line; progress the share of that path covered (1 "
        "at the goal); goal velocity its length over the time to the goal, and path / A* the flown length "
        "over it (goal episodes).",
        "",
        "| difficulty | episodes | goals | " + " | ".join(title for _, title in MISSION_METRICS) + " |",
        "|---" * (3 + len(MISSION_METRICS)) + "|",
    ]
    rows = [("all", table["overall"])]
    rows += [(bin_label(b), s) for b, s in table["by_difficulty"].items() if s["episodes"]]
    for name, s in rows:
        cells = [_cell(s[key], 1 if key == "time_to_goal_s" else 2) for key, _ in MISSION_METRICS]
        lines.append(f"| {name} | {s['episodes']} | {s['goals']} | " + " | ".join(cells) + " |")
    return [*lines, ""]
