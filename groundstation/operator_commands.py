"""The operator's command vocabulary: the names ``latentpilot-gcs`` sends, the keys of the live view, the
scripted ``--command`` syntax (``NAME[:E,N,U[;E,N,U]][@T]``) and a command in flight with its outcome.
``groundstation.monitor`` re-exports every name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from groundstation.mission_client import MissionUploadHandle
from groundstation.px4 import result_name

if TYPE_CHECKING:
    from groundstation.monitor import Monitor

__all__ = [
    "COMMANDS",
    "GOAL_COMMANDS",
    "KEYS",
    "CommandHandle",
    "CommandScript",
    "ScriptedCommand",
    "parse_goal_list",
]

COMMANDS = ("arm", "disarm", "takeoff", "offboard", "hold", "land", "rtl")
# Scripted retasking of the onboard computer: NAME:E,N,U[;E,N,U...] (ENU metres).
GOAL_COMMANDS = ("goto", "mission")
KEYS: dict[str, str] = {
    "a": "arm",
    "D": "disarm",  # upper case: disarming in the air drops the vehicle, so no single lower-case slip
    "t": "takeoff",
    "o": "offboard",
    "h": "hold",
    "l": "land",
    "r": "rtl",
}
# MAV_RESULT_ACCEPTED
_MAV_RESULT_ACCEPTED = 0


def parse_goal_list(text: str) -> tuple[tuple[float, float, float], ...]:
    """Parses ``"E,N,U;E,N,U"`` (ENU metres; a trailing ';' ignored) as the scripted goto/mission take it.

    Raises:
        ValueError: no goal, a goal without exactly three numbers, or a number that is not finite.
    """
    parts = [part.strip() for part in text.strip().split(";")]
    if parts and parts[-1] == "":
        parts.pop()
    if not parts:
        raise ValueError("no goal given (expected E,N,U in metres, ';' between goals)")
    goals = []
    for i, part in enumerate(parts):
        try:
            values = [float(v) for v in part.split(",")]
        except ValueError:
            raise ValueError(f"goal {i + 1} ({part!r}): expected three numbers E,N,U in metres") from None
        if len(values) != 3:
            raise ValueError(
                f"goal {i + 1} ({part!r}): expected three numbers E,N,U in metres, got {len(values)}"
            )
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"goal {i + 1} ({part!r}): the numbers must be finite")
        goals.append((values[0], values[1], values[2]))
    return tuple(goals)


@dataclass
class CommandHandle:
    """One operator command in flight, and its outcome.

    Attributes:
        name: the operator's name for it ("arm", "offboard", ...).
        command: MAV_CMD id.
        params: the seven COMMAND_LONG parameters.
        max_attempts: sends before giving up without an ACK.
        attempts: sends so far.
        first_sent_s: local time of the first send (None before it).
        last_sent_s: local time of the latest send.
        result: MAV_RESULT of the final ACK, None while pending or after a timeout.
        progress: the latest IN_PROGRESS percentage.
        done: an ACK (other than IN_PROGRESS) came, or every attempt timed out.
        finished_s: local time it became done.
        target_component: where it goes (None: the configured autopilot component); its ACK must come from there.
        frame: MAV_FRAME of a COMMAND_INT (params 5 and 6 then are its integer x, y); None: a COMMAND_LONG.
        reason: the target's STATUSTEXT about it (the onboard computer says why it refused or what it took).
    """

    name: str
    command: int
    params: tuple[float, float, float, float, float, float, float]
    max_attempts: int = 3
    attempts: int = 0
    first_sent_s: float | None = None
    last_sent_s: float | None = None
    result: int | None = None
    progress: int = 0
    done: bool = False
    finished_s: float | None = None
    target_component: int | None = None
    frame: int | None = None
    reason: str = ""

    @property
    def accepted(self) -> bool:
        """True when the autopilot answered MAV_RESULT_ACCEPTED."""
        return self.done and self.result == _MAV_RESULT_ACCEPTED

    @property
    def result_name(self) -> str:
        """ "ACCEPTED", "DENIED", ..., "NO_ACK" after a timeout, "PENDING" before the end."""
        return "PENDING" if not self.done else result_name(self.result)

    def describe(self) -> str:
        """A line for the operator: ``arm: ACCEPTED (1 try, 0.03 s)``."""
        if not self.done:
            return f"{self.name}: pending (try {self.attempts}/{self.max_attempts})"
        took = (
            f", {self.finished_s - self.first_sent_s:.2f} s"
            if self.finished_s is not None and self.first_sent_s is not None
            else ""
        )
        tries = f"{self.attempts} {'try' if self.attempts == 1 else 'tries'}"
        return f"{self.name}: {self.result_name} ({tries}{took})" + (
            f": {self.reason}" if self.reason else ""
        )


@dataclass(frozen=True, slots=True)
class ScriptedCommand:
    """``NAME`` or ``NAME@T``: T seconds after the first autopilot heartbeat (else right after the previous).

    ``goto:E,N,U`` and ``mission:E,N,U;E,N,U`` carry their goals (ENU metres) in ``goals_enu_m``.
    """

    name: str
    at_s: float | None = None
    goals_enu_m: tuple[tuple[float, float, float], ...] = ()

    @staticmethod
    def parse(text: str) -> ScriptedCommand:
        """Parses ``arm``, ``land@15``, ``goto:0,4,1.5@20``, ``mission:2,2,1.5;-2,2,2``.

        Raises:
            ValueError: unknown command, bad goals or bad time.
        """
        name, sep, at = text.strip().partition("@")
        name, colon, args = name.strip().partition(":")
        name = name.strip().lower()
        goals: tuple[tuple[float, float, float], ...] = ()
        if name in GOAL_COMMANDS:
            if not colon:
                raise ValueError(
                    f"{name} needs goals: {name}:E,N,U" + (";E,N,U..." if name == "mission" else "")
                )
            goals = parse_goal_list(args)
            if name == "goto" and len(goals) != 1:
                raise ValueError(f"goto takes one goal E,N,U, got {len(goals)}; use mission: for several")
        elif name not in COMMANDS or colon:
            known = ", ".join((*COMMANDS, "goto:E,N,U", "mission:E,N,U;..."))
            raise ValueError(f"unknown command {text.strip()!r}; known: {known}")
        if not sep:
            return ScriptedCommand(name, None, goals)
        try:
            t = float(at)
        except ValueError:
            raise ValueError(f"command time must be a number of seconds, got {at!r}") from None
        if not (math.isfinite(t) and t >= 0):
            raise ValueError(f"command time must be >= 0 s, got {at!r}")
        return ScriptedCommand(name, t, goals)


@dataclass
class CommandScript:
    """Runs scripted commands in order; ``@T`` ones wait for T s after the first autopilot heartbeat."""

    items: list[ScriptedCommand]
    takeoff_alt_m: float | None = None
    current: CommandHandle | MissionUploadHandle | None = None
    done: list[CommandHandle | MissionUploadHandle] = field(default_factory=list)
    t0: float | None = None

    def step(self, mon: Monitor, now: float) -> None:
        if self.t0 is None:
            if mon.state.autopilot.last_heartbeat_s is None:
                return
            self.t0 = now
        if self.current is not None:
            if not self.current.done:
                return
            self.done.append(self.current)
            self.current = None
        if not self.items:
            return
        nxt = self.items[0]
        if nxt.at_s is not None and now - self.t0 < nxt.at_s:
            return
        self.items.pop(0)
        try:
            if nxt.name == "goto":
                self.current = mon.goto(nxt.goals_enu_m[0])
            elif nxt.name == "mission":
                self.current = mon.upload_mission(nxt.goals_enu_m)
            else:
                self.current = mon.command(nxt.name, self.takeoff_alt_m if nxt.name == "takeoff" else None)
        except ValueError as exc:
            mon._event(f"{nxt.name}: not sent: {exc}")

    @property
    def finished(self) -> bool:
        return not self.items and (self.current is None or self.current.done)

    @property
    def all_accepted(self) -> bool:
        handles = [*self.done, *([self.current] if self.current is not None else [])]
        return all(h.accepted for h in handles)
