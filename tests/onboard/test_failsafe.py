"""FailsafeEscalation on its own: brake -> Hold -> Land, its timing, what each stage commands, and recovery.

The escalation is driven tick by tick with a fake clock (plain floats) and a recording ``FailsafeActions``; each
test states what the autopilot and the operator would see: the brakes, the Hold and Land requests and the
STATUSTEXT notes, in order. The same behaviour through the whole runtime (with the real core) is in
``test_runtime.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.estimation import EstimatedState
from onboard.runtime.failsafe import FailsafeActions, FailsafeEscalation, Fault
from onboard.runtime.mav import SEV_CRITICAL, SEV_NOTICE, SEV_WARNING

T0 = 5000.0  # a monotonic clock is never 0 at start
DT = 0.02  # 50 Hz ticks
BRAKE_BEFORE_HOLD_S = 1.0
HOLD_BEFORE_LAND_S = 5.0
EST = EstimatedState(
    np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.01, True
)

Call = tuple[object, ...]


class RecordingActions:
    """What the escalation commands, in order: ("note", text, severity), ("brake", est), ("reset_memory",),
    ("hold", now_s, why), ("land", now_s, why)."""

    def __init__(self) -> None:
        self.calls: list[Call] = []

    def note(self, text: str, severity: int) -> None:
        self.calls.append(("note", text, severity))

    def brake(self, est: EstimatedState | None) -> None:
        self.calls.append(("brake", est))

    def reset_memory(self) -> None:
        self.calls.append(("reset_memory",))

    def request_hold(self, now_s: float, why: str) -> None:
        self.calls.append(("hold", now_s, why))

    def request_land(self, now_s: float, why: str) -> None:
        self.calls.append(("land", now_s, why))

    def kinds(self) -> list[object]:
        return [c[0] for c in self.calls]

    def of(self, kind: str) -> list[Call]:
        return [c for c in self.calls if c[0] == kind]

    def notes(self) -> list[tuple[object, object]]:
        return [(c[1], c[2]) for c in self.calls if c[0] == "note"]


def _actions_are_failsafe_actions() -> FailsafeActions:
    """Never called: mypy checks that the recording fake offers what the escalation commands through."""
    return RecordingActions()


def escalation() -> tuple[FailsafeEscalation, RecordingActions]:
    actions = RecordingActions()
    return FailsafeEscalation(BRAKE_BEFORE_HOLD_S, HOLD_BEFORE_LAND_S, actions), actions


def ticks(start_s: float, seconds: float) -> list[float]:
    """The tick times from ``start_s`` (included) for ``seconds``."""
    return [start_s + k * DT for k in range(round(seconds / DT))]


# --- stage 1: brake ---------------------------------------------------------------------------------------


def test_the_first_faulty_tick_reports_clears_the_memory_and_brakes() -> None:
    fs, actions = escalation()
    fs.on_fault(T0, Fault.LIDAR_STALE, EST, may_hold=True)
    assert actions.calls == [
        ("note", "brake-and-hover: LIDAR_STALE", SEV_WARNING),
        ("reset_memory",),
        ("brake", EST),
    ]
    assert fs.fault is Fault.LIDAR_STALE and fs.since_s == T0 and fs.braking
    assert fs.counts == {"LIDAR_STALE": 1}


def test_a_lasting_fault_brakes_every_tick_and_reports_once() -> None:
    fs, actions = escalation()
    for t in ticks(T0, 0.5):
        fs.on_fault(t, Fault.STATE_STALE, None, may_hold=True)
    assert actions.of("brake") == [("brake", None)] * 25
    assert len(actions.of("note")) == 1 and len(actions.of("reset_memory")) == 1
    assert not actions.of("hold")


def test_a_new_flag_in_an_episode_is_reported_and_counted_without_a_new_episode() -> None:
    fs, actions = escalation()
    fs.on_fault(T0, Fault.LIDAR_STALE, EST, may_hold=True)
    fs.on_fault(T0 + DT, Fault.LIDAR_STALE | Fault.NON_FINITE, EST, may_hold=True)
    assert actions.notes()[-1] == ("brake-and-hover: LIDAR_STALE|NON_FINITE", SEV_WARNING)
    assert fs.counts == {"LIDAR_STALE": 1, "NON_FINITE": 1}
    assert len(actions.of("reset_memory")) == 1  # the memory was cleared when the episode began, only
    assert fs.since_s == T0  # the episode, and its Hold timer, go on


# --- stage 2: Hold -------------------------------------------------------------------------------------------


def test_hold_is_asked_for_once_on_the_first_tick_after_brake_before_hold_s() -> None:
    fs, actions = escalation()
    asked_at: list[float] = []
    for t in ticks(T0, 3.0):
        n = len(actions.of("hold"))
        fs.on_fault(t, Fault.LIDAR_STALE, EST, may_hold=not asked_at)
        if len(actions.of("hold")) > n:
            asked_at.append(t)
    assert len(asked_at) == 1
    # Strictly after the limit: the first tick whose fault has lasted longer than brake_before_hold_s.
    assert asked_at[0] - T0 > BRAKE_BEFORE_HOLD_S
    assert asked_at[0] - T0 <= BRAKE_BEFORE_HOLD_S + DT + 1e-9
    assert actions.of("hold") == [("hold", asked_at[0], "LIDAR_STALE")]


def test_the_hold_tick_brakes_then_reports_then_asks_for_hold() -> None:
    fs, actions = escalation()
    fs.on_fault(T0, Fault.INFERENCE, EST, may_hold=True)
    actions.calls.clear()
    t_hold = T0 + BRAKE_BEFORE_HOLD_S + DT
    fs.on_fault(t_hold, Fault.INFERENCE, EST, may_hold=True)
    assert actions.calls == [
        ("brake", EST),
        ("note", "fault persists (INFERENCE): asking for Hold", SEV_CRITICAL),
        ("hold", t_hold, "INFERENCE"),
    ]
    # The timer starts again at the Hold request: a later brake episode in a new phase is timed afresh.
    assert fs.since_s == t_hold


def test_no_hold_where_the_phase_does_not_allow_it_however_long_the_fault() -> None:
    fs, actions = escalation()
    for t in ticks(T0, 10.0):
        fs.on_fault(t, Fault.LIDAR_STALE, EST, may_hold=False)
    assert not actions.of("hold") and not actions.of("land")
    assert len(actions.of("brake")) == 500


def test_recovery_ends_the_episode_and_the_next_fault_is_timed_from_its_own_start() -> None:
    fs, actions = escalation()
    for t in ticks(T0, 0.9):
        fs.on_fault(t, Fault.LIDAR_STALE, EST, may_hold=True)
    fs.on_good_inputs()
    assert actions.notes()[-1] == ("inputs recovered", SEV_NOTICE)
    assert fs.fault is Fault.NONE and fs.since_s is None and not fs.braking
    # A second fault right away: a new episode (reported, memory cleared), whose 0.9 s do not add to the first's.
    t1 = T0 + 0.9
    for t in ticks(t1, 0.9):
        fs.on_fault(t, Fault.LIDAR_STALE, EST, may_hold=True)
    assert not actions.of("hold")
    assert len(actions.of("reset_memory")) == 2 and fs.counts == {"LIDAR_STALE": 2}
    for t in ticks(t1 + 0.9, 0.2):
        fs.on_fault(t, Fault.LIDAR_STALE, EST, may_hold=True)
    assert len(actions.of("hold")) == 1 and float(str(actions.of("hold")[0][1])) - t1 > BRAKE_BEFORE_HOLD_S


def test_good_inputs_outside_an_episode_command_nothing() -> None:
    fs, actions = escalation()
    for _ in range(10):
        fs.on_good_inputs()
    assert actions.calls == []


# --- stage 3: Land from the failsafe Hold -------------------------------------------------------------------


def in_hold() -> tuple[FailsafeEscalation, RecordingActions, float]:
    """An escalation that has just asked for Hold (and entered the Hold phase); returns the time of it."""
    fs, actions = escalation()
    t = T0
    while not actions.of("hold"):
        fs.on_fault(t, Fault.LIDAR_STALE, EST, may_hold=True)
        t += DT
    fs.phase_changed()
    actions.calls.clear()
    return fs, actions, t


def test_bad_inputs_in_hold_land_once_after_hold_before_land_s_and_never_brake() -> None:
    fs, actions, t_hold = in_hold()
    landed_at: list[float] = []
    for t in ticks(t_hold, 8.0):
        if landed_at:
            break
        fs.hold_inputs_bad(t, Fault.LIDAR_STALE)
        if actions.of("land"):
            landed_at.append(t)
    assert len(landed_at) == 1
    assert HOLD_BEFORE_LAND_S < landed_at[0] - t_hold <= HOLD_BEFORE_LAND_S + DT + 1e-9
    assert actions.calls == [
        ("note", "fault persists in Hold (LIDAR_STALE): landing", SEV_CRITICAL),
        ("land", landed_at[0], "fault persisted"),
    ]  # no setpoint in Hold while the inputs are bad: PX4 refuses an Offboard switch without a stream


def test_good_inputs_in_hold_restart_the_land_timer() -> None:
    fs, actions, t_hold = in_hold()
    for t in ticks(t_hold, 4.0):
        fs.hold_inputs_bad(t, Fault.LIDAR_STALE)
    fs.hold_inputs_good()
    t1 = t_hold + 4.0
    for t in ticks(t1, 4.0):
        fs.hold_inputs_bad(t, Fault.LIDAR_STALE)
    assert not actions.of("land")  # 8 s of bad inputs, but never 5 s in a row
    for t in ticks(t1 + 4.0, 1.1):
        fs.hold_inputs_bad(t, Fault.LIDAR_STALE)
        if actions.of("land"):
            break  # the runtime is in FAILSAFE_LAND now: no more Hold ticks
    assert (
        actions.of("land") == [("land", t, "fault persisted")] and t - (t1 + 4.0) > HOLD_BEFORE_LAND_S - 4.0
    )


def test_a_phase_change_restarts_the_land_timer() -> None:
    fs, actions, t_hold = in_hold()
    for t in ticks(t_hold, 4.0):
        fs.hold_inputs_bad(t, Fault.LIDAR_STALE)
    fs.phase_changed()
    for t in ticks(t_hold + 4.0, 4.0):
        fs.hold_inputs_bad(t, Fault.LIDAR_STALE)
    assert not actions.of("land")


def test_recovered_inputs_in_hold_let_the_setpoints_stream_reported_once() -> None:
    fs, actions, t_hold = in_hold()
    fs.hold_inputs_bad(t_hold, Fault.LIDAR_STALE)
    for _ in range(5):
        fs.hold_inputs_good()
        fs.hold_may_stream()
    assert actions.calls == [
        ("note", "inputs recovered in Hold: switch to Offboard to resume the mission", SEV_NOTICE)
    ]
    # The episode that led to the Hold is over: the resumed mission starts with a clean slate.
    assert fs.fault is Fault.NONE and not fs.braking
    # Bad again, then good again: reported again.
    fs.hold_inputs_bad(t_hold + 1.0, Fault.STATE_STALE)
    fs.hold_inputs_good()
    fs.hold_may_stream()
    assert len(actions.of("note")) == 2


def test_a_failing_agent_in_hold_is_reported_once_per_fault_and_never_lands() -> None:
    fs, actions, t_hold = in_hold()
    for _ in ticks(t_hold, 10.0):
        fs.hold_inputs_good()
        fs.hold_agent_fails(Fault.INFERENCE)
    assert actions.calls == [("note", "agent fails in Hold (INFERENCE): not streaming", SEV_WARNING)]
    fs.hold_agent_fails(Fault.NON_FINITE)
    assert actions.notes()[-1] == ("agent fails in Hold (NON_FINITE): not streaming", SEV_WARNING)
    assert not actions.of("land") and not actions.of("brake")
    # Once the agent works again, the stream resumes (reported).
    fs.hold_may_stream()
    assert actions.notes()[-1][0] == "inputs recovered in Hold: switch to Offboard to resume the mission"


@pytest.mark.parametrize("fault", [f for f in Fault if f is not Fault.NONE])
def test_every_fault_flag_escalates_alike(fault: Fault) -> None:
    fs, actions = escalation()
    for t in ticks(T0, BRAKE_BEFORE_HOLD_S + 2 * DT):
        fs.on_fault(t, fault, EST, may_hold=True)
    assert actions.of("hold") and fs.counts == {fault.name: 1}
    assert math.isfinite(fs.since_s or math.nan)
