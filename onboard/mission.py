"""Mission goals: parsing them from the command line or a file, and stepping through them in flight.

A goal counts as reached within ``reach_radius_m`` (1 m, thesis 4.5.4: the goal sphere); the sequencer then
moves to the next one. After the last goal it either keeps commanding the last goal (the agent then holds
position there: "hover") or reports that the vehicle should land.

Goals are ENU positions in metres in the local frame of the state estimate. Files are JSON (``.json``) or TOML
(``.toml``; read with the standard library's tomllib, so no YAML dependency):

    goals = [[0.0, 6.0, 1.5], [2.0, 12.0, 1.5]]
    reach_radius_m = 1.0        # optional
    on_complete = "hover"       # optional: "hover" or "land"

A mission can carry a map (or one comes from ``--map``): the flyable bounds and keep-out boxes (known
obstacles, inflated as the operator sees fit), same frame. A goal outside the bounds or inside a keep-out box
is refused at start-up with a message that names the goal and the limit, before anything is armed:

    [map]
    bounds_enu_m = [[-9.5, -9.5, 0.5], [9.5, 9.5, 5.5]]
    keep_out = [{name = "pillar", min_enu_m = [-0.9, 3.1, 0.0], max_enu_m = [0.9, 4.9, 6.0]}]
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

OnComplete = Literal["hover", "land"]
ON_COMPLETE_CHOICES: tuple[str, ...] = ("hover", "land")
DEFAULT_REACH_RADIUS_M = 1.0

FloatArray = npt.NDArray[np.float64]


class MissionError(ValueError):
    """A goal list or mission file is malformed."""


def _goal(values: Sequence[Any], where: str) -> FloatArray:
    if len(values) != 3:
        raise MissionError(f"{where}: expected 3 coordinates (x, y, z), got {len(values)}")
    coords = []
    for axis, v in zip("xyz", values, strict=True):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MissionError(f"{where}: {axis} is not a number: {v!r}")
        # float(): a JSON integer too large for a float raises OverflowError, not a finite check's False.
        if not math.isfinite(_as_float(v)):
            raise MissionError(f"{where}: {axis} is not finite: {v!r}")
        coords.append(float(v))
    return np.array(coords)


def _as_float(v: int | float) -> float:
    """``float(v)``, with an integer too large for a float (JSON has no limit) as infinity."""
    try:
        return float(v)
    except OverflowError:
        return math.inf


def parse_goals(text: str) -> list[FloatArray]:
    """Parses goals written as ``"x,y,z;x,y,z"`` (ENU metres; spaces allowed, a trailing ';' ignored).

    Args:
        text: the goal string, e.g. from ``--goals``.

    Returns:
        The goals, in order, each a (3,) array.

    Raises:
        MissionError: empty list, a goal without exactly 3 numbers, or a non-finite number.
    """
    parts = [p.strip() for p in text.strip().split(";")]
    if parts and parts[-1] == "":
        parts.pop()
    if not any(parts):
        raise MissionError("no goals given (expected 'x,y,z;x,y,z')")
    goals = []
    for i, part in enumerate(parts):
        where = f"goal {i + 1} ({part!r})"
        if not part:
            raise MissionError(f"goal {i + 1}: empty (two ';' in a row?)")
        values: list[float] = []
        for token in part.split(","):
            try:
                values.append(float(token.strip()))
            except ValueError:
                raise MissionError(f"{where}: {token.strip()!r} is not a number") from None
        goals.append(_goal(values, where))
    return goals


@dataclass(frozen=True)
class KeepOut:
    """An axis-aligned box no goal may lie in (a known obstacle with its margin), ENU metres.

    Attributes:
        name: what it is, for messages.
        min_enu_m: lower corner.
        max_enu_m: upper corner.
    """

    name: str
    min_enu_m: FloatArray
    max_enu_m: FloatArray

    def contains(self, point_enu_m: FloatArray) -> bool:
        """True when the point lies inside the box or on its faces."""
        return bool(np.all(point_enu_m >= self.min_enu_m) and np.all(point_enu_m <= self.max_enu_m))


@dataclass(frozen=True)
class MissionMap:
    """What is known of the space before the flight: flyable bounds and keep-out boxes.

    Attributes:
        bounds_min_enu_m: lower corner of the flyable box (None: unbounded).
        bounds_max_enu_m: upper corner of the flyable box (None: unbounded).
        keep_out: boxes no goal may lie in.
    """

    bounds_min_enu_m: FloatArray | None = None
    bounds_max_enu_m: FloatArray | None = None
    keep_out: tuple[KeepOut, ...] = ()


def _corner_pair(value: object, where: str) -> tuple[FloatArray, FloatArray]:
    if not isinstance(value, list) or len(value) != 2 or not all(isinstance(v, list) for v in value):
        raise MissionError(f"{where}: expected [[x, y, z], [x, y, z]] (lower and upper corner)")
    lo, hi = _goal(value[0], f"{where}[0]"), _goal(value[1], f"{where}[1]")
    if not np.all(lo < hi):
        raise MissionError(
            f"{where}: the lower corner {lo.tolist()} must be below {hi.tolist()} on every axis"
        )
    return lo, hi


def map_from_dict(data: object, source: str = "map") -> MissionMap:
    """Validates a decoded map (``bounds_enu_m`` and/or ``keep_out``).

    Args:
        data: the decoded object/table.
        source: what to call it in error messages.

    Returns:
        The map.

    Raises:
        MissionError: naming the field.
    """
    if not isinstance(data, dict):
        raise MissionError(f"{source}: expected an object/table with 'bounds_enu_m' and/or 'keep_out'")
    unknown = sorted(set(data) - {"bounds_enu_m", "keep_out"})
    if unknown:
        raise MissionError(f"{source}: unknown field(s) {', '.join(map(repr, unknown))}")
    lo = hi = None
    if "bounds_enu_m" in data:
        lo, hi = _corner_pair(data["bounds_enu_m"], f"{source}: bounds_enu_m")
    raw = data.get("keep_out", [])
    if not isinstance(raw, list):
        raise MissionError(f"{source}: keep_out must be a list of {{name, min_enu_m, max_enu_m}}")
    boxes = []
    for i, box in enumerate(raw):
        where = f"{source}: keep_out[{i}]"
        if not isinstance(box, dict) or set(box) - {"name", "min_enu_m", "max_enu_m"}:
            raise MissionError(f"{where}: expected {{name, min_enu_m, max_enu_m}}")
        if "min_enu_m" not in box or "max_enu_m" not in box:
            raise MissionError(f"{where}: missing min_enu_m or max_enu_m")
        bmin, bmax = _corner_pair([box["min_enu_m"], box["max_enu_m"]], where)
        boxes.append(KeepOut(str(box.get("name", f"keep_out[{i}]")), bmin, bmax))
    return MissionMap(lo, hi, tuple(boxes))


def load_map(path: str | os.PathLike[str]) -> MissionMap:
    """Reads a map file (``.json`` or ``.toml``; see the module docstring).

    Raises:
        MissionError: unreadable file, unknown extension, syntax error, or invalid content.
    """
    return map_from_dict(_read_document(Path(path), "map"), str(path))


def _fmt(v: FloatArray) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in v) + ")"


def map_violation(goal_enu_m: npt.ArrayLike, mission_map: MissionMap) -> str | None:
    """Says why one goal breaks the map, or None when it lies inside the bounds and outside every keep-out box.

    Args:
        goal_enu_m: (3,) goal, ENU metres.
        mission_map: bounds and keep-out boxes.

    Returns:
        ``"(x, y, z) m is outside the map (x in [lo, hi], ...)"`` or ``"... is inside the obstacle ..."``;
        None when the goal is allowed.
    """
    goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(-1)
    lo, hi = mission_map.bounds_min_enu_m, mission_map.bounds_max_enu_m
    if lo is not None and hi is not None and not (np.all(goal >= lo) and np.all(goal <= hi)):
        limits = ", ".join(f"{a} in [{lo[k]:.2f}, {hi[k]:.2f}]" for k, a in enumerate("xyz"))
        return f"{_fmt(goal)} m is outside the map ({limits} m)"
    for box in mission_map.keep_out:
        if box.contains(goal):
            return (
                f"{_fmt(goal)} m is inside the obstacle {box.name!r} (keep-out box "
                f"{_fmt(box.min_enu_m)} to {_fmt(box.max_enu_m)} m)"
            )
    return None


def check_goals_in_map(goals: Sequence[FloatArray], mission_map: MissionMap) -> None:
    """Refuses goals the vehicle cannot or must not reach according to the map.

    Args:
        goals: the mission's goals, ENU metres.
        mission_map: bounds and keep-out boxes.

    Raises:
        MissionError: the first goal outside the bounds or inside a keep-out box, with the limit it breaks.
    """
    for i, g in enumerate(goals):
        why = map_violation(g, mission_map)
        if why is not None:
            raise MissionError(f"goal {i + 1} {why}; refusing it")


@dataclass(frozen=True)
class Mission:
    """A parsed mission.

    Attributes:
        goals: the goals in order, ENU metres.
        reach_radius_m: distance at which a goal counts as reached.
        on_complete: what to do after the last goal.
        map: bounds and keep-out boxes the goals were checked against, if the file had them.
    """

    goals: tuple[FloatArray, ...]
    reach_radius_m: float = DEFAULT_REACH_RADIUS_M
    on_complete: OnComplete = "hover"
    map: MissionMap | None = None


def mission_from_dict(data: object, source: str = "mission") -> Mission:
    """Validates a decoded mission (JSON object or TOML table).

    Args:
        data: the decoded document.
        source: what to call it in error messages.

    Returns:
        The mission.

    Raises:
        MissionError: naming the field.
    """
    if not isinstance(data, dict):
        raise MissionError(f"{source}: expected an object/table with 'goals'")
    unknown = sorted(set(data) - {"goals", "reach_radius_m", "on_complete", "map"})
    if unknown:
        raise MissionError(f"{source}: unknown field(s) {', '.join(map(repr, unknown))}")
    if "goals" not in data:
        raise MissionError(f"{source}: missing field 'goals'")
    raw_goals = data["goals"]
    if not isinstance(raw_goals, list) or not raw_goals:
        raise MissionError(f"{source}: 'goals' must be a non-empty list of [x, y, z]")
    goals = []
    for i, g in enumerate(raw_goals):
        if not isinstance(g, list):
            raise MissionError(f"{source}: goals[{i}] must be a list [x, y, z], got {g!r}")
        goals.append(_goal(g, f"{source}: goals[{i}]"))
    radius = data.get("reach_radius_m", DEFAULT_REACH_RADIUS_M)
    if (
        isinstance(radius, bool)
        or not isinstance(radius, int | float)
        or not (math.isfinite(_as_float(radius)) and radius > 0)
    ):
        raise MissionError(f"{source}: reach_radius_m must be a number > 0, got {radius!r}")
    on_complete = data.get("on_complete", "hover")
    if on_complete not in ON_COMPLETE_CHOICES:
        raise MissionError(
            f"{source}: on_complete must be one of {list(ON_COMPLETE_CHOICES)}, got {on_complete!r}"
        )
    mission_map = map_from_dict(data["map"], f"{source}: map") if "map" in data else None
    if mission_map is not None:
        check_goals_in_map(goals, mission_map)
    return Mission(goals=tuple(goals), reach_radius_m=float(radius), on_complete=on_complete, map=mission_map)


def load_mission(path: str | os.PathLike[str]) -> Mission:
    """Reads a mission file (``.json`` or ``.toml``).

    Args:
        path: the file.

    Returns:
        The mission.

    Raises:
        MissionError: unreadable file, unknown extension, syntax error, or invalid content.
    """
    p = Path(path)
    return mission_from_dict(_read_document(p), str(p))


def _read_document(p: Path, kind: str = "mission") -> object:
    suffix = p.suffix.lower()
    if suffix not in (".json", ".toml"):
        raise MissionError(f"{p}: {kind} files must be .json or .toml")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise MissionError(f"{p}: cannot read: {e}") from e
    try:
        data: object = json.loads(text) if suffix == ".json" else tomllib.loads(text)
    # ValueError also covers an integer past Python's int-string digit limit; RecursionError deep nesting.
    except (ValueError, RecursionError) as e:
        raise MissionError(f"{p}: not valid {suffix[1:].upper()}: {e}") from e
    return data


@dataclass(frozen=True)
class GoalUpdate:
    """What the sequencer says after a position update.

    Attributes:
        goal_enu_m: the goal to fly to now (after the last one: the last goal, to hold position there).
        index: index of that goal.
        done: all goals reached.
        reached_now: this update reached at least one goal.
        land: done and the mission ends with landing (the caller asks the autopilot to land).
    """

    goal_enu_m: FloatArray
    index: int
    done: bool
    reached_now: bool
    land: bool


class GoalSequencer:
    """Steps through goals as the vehicle reaches them.

    Args:
        goals: at least one (3,) ENU goal.
        reach_radius_m: 3D distance at which a goal counts as reached.
        on_complete: "hover" (keep the last goal) or "land".
    """

    def __init__(
        self,
        goals: Sequence[npt.ArrayLike],
        reach_radius_m: float = DEFAULT_REACH_RADIUS_M,
        on_complete: OnComplete = "hover",
    ) -> None:
        self._goals = self._checked(goals)
        if not (math.isfinite(reach_radius_m) and reach_radius_m > 0):
            raise MissionError(f"reach_radius_m must be > 0, got {reach_radius_m}")
        if on_complete not in ON_COMPLETE_CHOICES:
            raise MissionError(f"on_complete must be one of {list(ON_COMPLETE_CHOICES)}, got {on_complete!r}")
        self._radius = float(reach_radius_m)
        self._on_complete = on_complete
        self._index = 0
        self._done = False

    @staticmethod
    def _checked(goals: Sequence[npt.ArrayLike]) -> list[FloatArray]:
        if len(goals) == 0:
            raise MissionError("GoalSequencer needs at least one goal")
        return [
            _goal(np.asarray(g, dtype=np.float64).reshape(-1).tolist(), f"goal {i + 1}")
            for i, g in enumerate(goals)
        ]

    def replace(self, goals: Sequence[npt.ArrayLike]) -> None:
        """Replaces every goal (in flight: a new goal or mission from the ground station) and starts over.

        The reach radius and the end behaviour stay as configured; the first new goal becomes the current one
        and ``done`` is cleared. Nothing changes when the new goals are refused.

        Args:
            goals: at least one (3,) ENU goal, metres.

        Raises:
            MissionError: no goals, a goal without exactly 3 numbers, or a non-finite number.
        """
        new = self._checked(goals)
        self._goals = new
        self._index = 0
        self._done = False

    @property
    def goals_enu_m(self) -> list[FloatArray]:
        """Every goal in order, reached ones included (copies)."""
        return [g.copy() for g in self._goals]

    @classmethod
    def from_mission(cls, mission: Mission) -> GoalSequencer:
        """Returns a sequencer for a parsed mission."""
        return cls(mission.goals, mission.reach_radius_m, mission.on_complete)

    def __len__(self) -> int:
        """Number of goals in the mission."""
        return len(self._goals)

    @property
    def index(self) -> int:
        """Index of the current goal."""
        return self._index

    @property
    def done(self) -> bool:
        """Whether every goal has been reached."""
        return self._done

    @property
    def goal_enu_m(self) -> FloatArray:
        """The current goal (a copy)."""
        return self._goals[self._index].copy()

    def update(self, position_enu_m: npt.ArrayLike) -> GoalUpdate:
        """Advances past every goal within the reach radius of the position and returns the current goal.

        Several goals can be passed in one update if they lie within the radius of the same point. A
        non-finite position (a broken estimate) advances nothing; the caller's safety logic handles the
        estimate.

        Args:
            position_enu_m: (3,) vehicle position, ENU metres.

        Returns:
            The current goal and the done / land flags.
        """
        pos = np.asarray(position_enu_m, dtype=np.float64).reshape(-1)
        reached_now = False
        if pos.shape == (3,) and bool(np.all(np.isfinite(pos))):
            while not self._done and float(np.linalg.norm(self._goals[self._index] - pos)) <= self._radius:
                reached_now = True
                if self._index + 1 < len(self._goals):
                    self._index += 1
                else:
                    self._done = True
        return GoalUpdate(
            goal_enu_m=self._goals[self._index].copy(),
            index=self._index,
            done=self._done,
            reached_now=reached_now,
            land=self._done and self._on_complete == "land",
        )
