"""``latentpilot-endurance``: a long SITL flight over many goals, watched for slow failure.

Starts ``latentpilot-sim`` and ``latentpilot-onboard`` as processes with the fault campaign's stack
(hil/faults/stack.py: free loopback ports, the raised priority of the SITL and the onboard runtime where
permitted, the ground-station observer; its fault proxies stay transparent) and flies a back-and-forth mission
of many goals (``--no-land``) for ``--duration-s``. Every ``--sample-s`` it records:

* the resident memory (``/proc/PID/status`` VmRSS) of the onboard runtime and of the SITL;
* the onboard health figures on the GCS link (NAMED_VALUE_FLOAT, onboard/runtime/health.py ``HealthReporter``):
  ``tick_p50`` / ``tick_p99`` (tick compute time over the last 500 ticks, ms), ``s2l_p99`` (scan received to
  latent published over the last 100 scans, ms), ``dl_miss`` (missed deadlines so far), ``ticks``,
  ``goal_idx`` (goals reached so far);
* the autopilot mode, how fast the SITL's clock runs against the wall clock, and the load average.

At the end it stops the onboard runtime (which writes its ``--summary-json``) and the SITL (which writes its
own, with the collisions), then writes ``endurance.json``, ``endurance.md`` (a table per ``--window-s``) and
``endurance.png`` (memory and latency over time) into ``--out``. Passes (exit 0) when:

* missed deadlines <= ``--max-miss-fraction`` of the ticks (default 0.1 %);
* the onboard runtime's RSS grows slower than ``--max-rss-slope-mib-h`` after ``--warmup-s`` (linear fit);
* the tick p99 of the last window is not above the first window's by more than
  max(``--p99-margin-ms``, ``--p99-margin-fraction`` x first);
* no collision, every process up to the end, and at least one goal reached in every full window.

Exit 1 otherwise (also when interrupted); 2 when the stack could not start. Every process is stopped on exit,
SIGTERM and Ctrl-C.

    latentpilot-endurance --duration-s 1800 --out out/endurance
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Literal

import numpy as np

from configflags import add_config_flags, config_from_args
from hil.faults.runner import _raise_priority
from hil.faults.stack import (
    _ONBOARD_STARTUP_PHASES,
    SimRun,
    Stack,
    StackConfig,
    autogroup_nice,
    set_autogroup_nice,
)
from hil.sim_demo import prepare_models
from onboard.io.px4_modes import PX4_MODES

# One leg of the fault campaign's mission in the pillar fixture (ENU m from home; clear of the pillar's
# keep-out box): the vehicle flies it back and forth.
PILLAR_LEG = ("6,0,1.5", "-6,0,1.5")
# A 12 m leg takes well over this at the agent's speeds: goals for the whole duration, never a finished mission.
MIN_LEG_S = 2.0
# NAMED_VALUE_FLOAT figures sampled from the onboard runtime.
HEALTH_NAMES = ("tick_p50", "tick_p99", "s2l_p99", "dl_miss", "ticks", "goal_idx")


@dataclass(frozen=True)
class EnduranceConfig:
    """One endurance flight and the criteria it is judged by (``latentpilot-endurance``'s flags).

    Attributes:
        duration_s: flight time after the onboard start, s.
        sample_s: sampling period, s.
        window_s: report window, s.
        warmup_s: samples before this are left out of fits, s.
        seed: world and noise seed.
        agent: the agent that flies: the shipped one (a test double where none ships) or the analytic test double.
        out: logs, models and the report.
        nice: niceness increment of the stack (where permitted).
        start_timeout_s: time to get the mission under way, s.
        max_miss_fraction: missed deadlines / ticks budget.
        max_rss_slope_mib_h: onboard RSS growth bound, MiB/h.
        p99_margin_ms: allowed rise of the tick p99, ms.
        p99_margin_fraction: allowed rise of the tick p99, of the first window's.
    """

    duration_s: float = 1800.0
    sample_s: float = 10.0
    window_s: float = 300.0
    warmup_s: float = 120.0
    seed: int = 0
    agent: Literal["shipped", "test-double"] = "shipped"
    out: Path = Path("out/endurance")
    nice: int = -5
    start_timeout_s: float = 90.0
    max_miss_fraction: float = 0.001
    max_rss_slope_mib_h: float = 10.0
    p99_margin_ms: float = 2.0
    p99_margin_fraction: float = 0.5

    def __post_init__(self) -> None:
        """Refuses durations that are not positive."""
        if self.duration_s <= 0 or self.sample_s <= 0 or self.window_s <= 0:
            raise ValueError("durations must be positive")


@dataclass
class EnduranceSample:
    """One sample; ``t_s`` from the start of the flight (the onboard runtime's start), wall clock."""

    t_s: float
    onboard_rss_mib: float | None
    sim_rss_mib: float | None
    tick_p50_ms: float | None
    tick_p99_ms: float | None
    scan_to_latent_p99_ms: float | None
    deadline_misses: float | None
    ticks: float | None
    goals_reached: float | None
    mode: str
    sim_realtime: float | None
    load_avg: float


@dataclass
class WindowStats:
    """Figures of one window of the flight (latencies aggregate the runtime's rolling 10 s figures)."""

    start_min: float
    end_min: float
    samples: int
    tick_p50_ms: float | None  # median of the 10 s p50s
    tick_p99_ms: float | None  # mean of the 10 s p99s (the window's p99 when the 10 s blocks tile it)
    tick_p99_max_ms: float | None  # worst 10 s p99
    scan_to_latent_p99_ms: float | None
    deadline_misses: int | None
    ticks: int | None
    goals_reached: int | None
    onboard_rss_mib: float | None  # last sample of the window
    sim_rss_mib: float | None
    collisions: int = 0
    offboard_pct: float | None = None  # of the window's samples, taken in OFFBOARD


@dataclass
class EnduranceReport:
    """Everything ``endurance.json`` holds."""

    command: str
    duration_s: float
    flown_s: float = 0.0
    world: str = "pillar"
    models: str = ""
    priority: str = ""
    criteria: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, bool] = field(default_factory=dict)
    passed: bool = False
    interrupted: bool = False
    ticks: int | None = None
    deadline_misses: int | None = None
    miss_fraction: float | None = None
    goals_reached: int | None = None
    collisions: int | None = None
    onboard_rss_slope_mib_h: float | None = None
    sim_rss_slope_mib_h: float | None = None
    tick_p99_slope_ms_h: float | None = None
    first_window_p99_ref_ms: float | None = None  # the first window's tick p99 after the warm-up
    onboard_exit: str = ""
    collision_times_s: list[float] = field(default_factory=list)  # flight time of each collision
    holds: int = 0  # failsafe Holds (AUTO.LOITER) after the mission was under way
    operator_switches: int = 0  # Offboard switches sent as the operator to resume after a Hold
    offboard_fraction: float | None = None  # of the samples, taken in OFFBOARD
    onboard_summary: dict[str, Any] = field(default_factory=dict)
    windows: list[WindowStats] = field(default_factory=list)
    samples: list[EnduranceSample] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def rss_mib(pid: int) -> float | None:
    """Resident set size of ``pid`` from ``/proc/PID/status`` (VmRSS), MiB; None when the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def mission_goals(duration_s: float) -> str:
    """Back-and-forth goals on the pillar leg, more than ``duration_s`` can fly (so it never ends early)."""
    n = int(duration_s / MIN_LEG_S) + 10
    return ";".join(PILLAR_LEG[i % 2] for i in range(n))


def slope_per_hour(t_s: list[float], values: list[float | None]) -> float | None:
    """Least-squares slope of ``values`` over ``t_s``, per hour; None with fewer than 3 points."""
    pts = [(t, v) for t, v in zip(t_s, values, strict=True) if v is not None and math.isfinite(v)]
    if len(pts) < 3 or pts[-1][0] - pts[0][0] <= 0:
        return None
    t = np.array([p[0] for p in pts]) / 3600.0
    v = np.array([p[1] for p in pts])
    return float(np.polyfit(t, v, 1)[0])


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) or v < 0 else float(v)


def windows(
    samples: list[EnduranceSample], window_s: float, collisions_t_s: list[float] | None = None
) -> list[WindowStats]:
    """Groups ``samples`` into windows of ``window_s`` from the start of the flight.

    Counters (missed deadlines, ticks, goals) are differences from the last sample before the window, zero
    before the first window.
    """
    out: list[WindowStats] = []
    if not samples:
        return out
    end_s = samples[-1].t_s
    n = max(1, math.ceil(end_s / window_s - 1e-9))
    if n > 1 and end_s - (n - 1) * window_s < 0.1 * window_s:
        # The sample taken as the flight ends falls just past the last full window: it belongs to it, not
        # to a window of its own (which would make one 10 s figure "the last window").
        n -= 1
    prev: EnduranceSample | None = None
    for k in range(n):
        lo, hi = k * window_s, (k + 1) * window_s
        inside = [s for s in samples if lo <= s.t_s < hi or (k == n - 1 and s.t_s >= lo)]
        if not inside:
            continue
        p50 = [v for s in inside if (v := _num(s.tick_p50_ms)) is not None]
        p99 = [v for s in inside if (v := _num(s.tick_p99_ms)) is not None]
        s2l = [v for s in inside if (v := _num(s.scan_to_latent_p99_ms)) is not None]
        last = inside[-1]

        def delta(attr: str, last: EnduranceSample = last, prev: EnduranceSample | None = prev) -> int | None:
            now = getattr(last, attr)
            before = 0.0 if prev is None else getattr(prev, attr)
            if now is None or before is None or not math.isfinite(now) or not math.isfinite(before):
                return None
            return round(now - before)

        out.append(
            WindowStats(
                start_min=lo / 60.0,
                end_min=(end_s if k == n - 1 else hi) / 60.0,
                samples=len(inside),
                tick_p50_ms=float(np.median(p50)) if p50 else None,
                tick_p99_ms=float(np.mean(p99)) if p99 else None,
                tick_p99_max_ms=max(p99) if p99 else None,
                scan_to_latent_p99_ms=float(np.mean(s2l)) if s2l else None,
                deadline_misses=delta("deadline_misses"),
                ticks=delta("ticks"),
                goals_reached=delta("goals_reached"),
                onboard_rss_mib=last.onboard_rss_mib,
                sim_rss_mib=last.sim_rss_mib,
                collisions=sum(1 for t in collisions_t_s or [] if lo <= t < hi),
                offboard_pct=100.0 * sum(1 for x in inside if x.mode == "OFFBOARD") / len(inside),
            )
        )
        prev = last
    return out


class _Interrupted(Exception):
    """SIGTERM or Ctrl-C: stop the flight and report what was flown."""


def _on_signal(signum: int, _frame: FrameType | None) -> None:
    raise _Interrupted(f"signal {signum}")


def fly(config: EnduranceConfig, command: str) -> EnduranceReport:
    """Runs the stack for ``config.duration_s`` and returns the report (every process stopped)."""
    out: Path = config.out
    out.mkdir(parents=True, exist_ok=True)
    report = EnduranceReport(command=command, duration_s=config.duration_s, world="pillar")
    report.criteria = _criteria(config)
    # Before the stack exists: its threads and processes inherit the priority (as the fault campaign does).
    niceness_before, group_before = _raise_stack_priority(config.nice, report)
    stack: Stack | None = None
    collisions_t_s: list[float] = []
    try:
        stack = Stack(
            StackConfig(
                world="pillar",
                seed=config.seed,
                goals=mission_goals(config.duration_s),
                out=out,
                sim_nice=config.nice,
                onboard_nice=config.nice,
            )
        )
        encoder, agent, decoder, report.models = _models(out, config.agent)
        sim = stack.start_sim()
        summary_path = out / "onboard_summary.json"
        summary_path.unlink(missing_ok=True)
        launch = stack.onboard_launch(encoder=encoder, agent=agent, decoder=decoder, summary=summary_path)
        onboard = stack.start_onboard(launch)
        t0 = time.monotonic()
        under_way_t = _fly_loop(stack, onboard, sim.proc, config, report, t0)
        report.flown_s = time.monotonic() - t0
        with stack.observer._lock:  # the observer's own record of mode changes
            changes = list(stack.observer.modes)
        report.holds = sum(1 for t, m, _ in changes if m == "AUTO.LOITER" and t > under_way_t)
        # A second Ctrl-C must not cut the shutdown short: the summary and the collisions come from it.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        report.checks["processes up to the end"] = onboard.poll() is None and sim.proc.poll() is None
        _shut_down(stack, sim, summary_path, report)
        collisions_t_s = _collision_times(stack, t0)
    finally:
        if stack is not None:
            stack.close()
        if niceness_before is not None:
            os.setpriority(os.PRIO_PROCESS, 0, niceness_before)  # raising niceness is always permitted
        if group_before is not None:
            set_autogroup_nice(os.getpid(), group_before)
    report.collision_times_s = collisions_t_s
    analyse(report, config, collisions_t_s)
    return report


def _raise_stack_priority(nice: int, report: EnduranceReport) -> tuple[int | None, int | None]:
    """Raises this process's priority and its autogroup's by ``nice`` where permitted; what to restore."""
    niceness_before = _raise_priority(nice)
    group_before = autogroup_nice(os.getpid()) if niceness_before is not None else None
    if group_before is not None:
        set_autogroup_nice(os.getpid(), group_before + nice)
    report.priority = (
        f"niceness {os.getpriority(os.PRIO_PROCESS, 0)}, autogroup {autogroup_nice(os.getpid())}"
    )
    if niceness_before is None and nice != 0:
        report.priority += f" (raising the priority by {-nice} not permitted)"
    return niceness_before, group_before


def _models(out: Path, which_agent: str) -> tuple[Path, Path, Path, str]:
    """(encoder, agent, decoder, description) as ``prepare_models``, the agent per ``--agent``."""
    encoder, agent, decoder, models = prepare_models(out)
    if which_agent == "test-double":
        # Endurance watches the runtime (memory, latency, deadlines), not the policy: the analytic go-to-goal
        # agent flies the same mission every time, so a collision of the learned agent cannot end the run.
        from onboard.testing_models import build_go_to_goal_agent

        agent = out / "models" / "agent_test_double.onnx"
        agent.parent.mkdir(parents=True, exist_ok=True)
        build_go_to_goal_agent(agent)
        models = models.replace("agent.onnx shipped", "agent.onnx test double (--agent)")
    return encoder, agent, decoder, models


def _fly_loop(
    stack: Stack,
    onboard: subprocess.Popen[bytes],
    sim: subprocess.Popen[bytes],
    config: EnduranceConfig,
    report: EnduranceReport,
    t0: float,
) -> float:
    """Samples the flight until ``config.duration_s``, a process's end or an interruption (noted in ``report``).

    Returns:
        The time the mission was under way in Offboard (monotonic; inf when interrupted before).
    """
    next_sample = t0
    under_way_t = math.inf
    try:
        if not stack.ensure_mission(config.start_timeout_s):
            report.notes.append(
                f"the mission was not under way in Offboard after {config.start_timeout_s:.0f} s"
            )
        under_way_t = time.monotonic()
        last_switch = -math.inf
        while True:
            now = time.monotonic()
            if _hovers_in_hold(stack) and now - last_switch > 1.0:
                # The documented recovery needs an operator (the runtime never takes the vehicle back
                # from Hold itself): act as one, as the fault campaign does, so one overrun does not
                # end the flight. Holds and switches are counted and reported.
                stack.observer.set_mode(*PX4_MODES["OFFBOARD"])
                last_switch = now
                report.operator_switches += 1
            if now >= next_sample:
                report.samples.append(_sample(stack, onboard.pid, sim.pid, t0, now))
                _print_sample(report.samples[-1])
                # On the grid from t0, but never a burst of catch-up samples after a slow start.
                next_sample += config.sample_s * max(1, math.ceil((now - next_sample) / config.sample_s))
            if now - t0 >= config.duration_s:
                break
            if onboard.poll() is not None or sim.poll() is not None:
                who = "onboard runtime" if onboard.poll() is not None else "SITL"
                report.notes.append(f"the {who} ended after {(now - t0):.0f} s")
                report.samples.append(_sample(stack, onboard.pid, sim.pid, t0, now))
                break
            time.sleep(min(0.5, max(0.0, next_sample - time.monotonic())))
    except _Interrupted as exc:
        report.interrupted = True
        report.notes.append(f"interrupted ({exc}) after {time.monotonic() - t0:.0f} s")
    return under_way_t


def _hovers_in_hold(stack: Stack) -> bool:
    """Airborne in Hold after a failsafe, outside the runtime's own start-up: an operator would resume."""
    obs = stack.observer
    return (
        obs.armed
        and obs.landed_state == 2
        and obs.mode == "AUTO.LOITER"
        and obs.onboard_phase not in _ONBOARD_STARTUP_PHASES
    )


def _print_sample(last: EnduranceSample) -> None:
    print(
        f"[{last.t_s / 60:5.1f} min] rss onboard {last.onboard_rss_mib} MiB sim "
        f"{last.sim_rss_mib} MiB; tick p99 {last.tick_p99_ms} ms; misses "
        f"{last.deadline_misses}; goals {last.goals_reached}; {last.mode}",
        flush=True,
    )


def _shut_down(stack: Stack, sim: SimRun, summary_path: Path, report: EnduranceReport) -> None:
    """Stops the onboard runtime and the SITL and reads what they wrote at shutdown into ``report``."""
    stack.stop_onboard()
    reasons = stack.onboard_exit_reasons()
    report.onboard_exit = "; ".join(reasons)
    stack.stop_sim(sim)
    if summary_path.exists():
        report.onboard_summary = json.loads(summary_path.read_text())
    report.collisions = sum(1 for i, _, _ in stack.collisions() if i == 0)
    counts = stack.sim_logged_counts()
    if counts and counts[0] is None:
        report.collisions = None
        report.notes.append("the SITL wrote no summary (no clean shutdown)")


def reanalyse(path: Path, config: EnduranceConfig) -> EnduranceReport:
    """Rebuilds a report from a written ``endurance.json`` with this run's windows and criteria.

    What was measured (samples, the onboard summary, collisions, notes) is kept; the windows, fits and checks
    are computed again, so criteria or window sizes can change without flying again.
    """
    doc = json.loads(path.read_text())
    report = EnduranceReport(command=doc["command"], duration_s=doc["duration_s"])
    for key in (
        "flown_s",
        "world",
        "models",
        "priority",
        "interrupted",
        "collisions",
        "onboard_exit",
        "holds",
        "operator_switches",
    ):
        setattr(report, key, doc.get(key, getattr(report, key)))
    report.onboard_summary = doc.get("onboard_summary", {})
    report.collision_times_s = list(doc.get("collision_times_s", []))
    report.notes = list(doc.get("notes", []))
    report.samples = [EnduranceSample(**x) for x in doc["samples"]]
    report.checks["processes up to the end"] = bool(doc.get("checks", {}).get("processes up to the end"))
    report.criteria = _criteria(config)
    analyse(report, config, report.collision_times_s)
    return report


def _criteria(config: EnduranceConfig) -> dict[str, Any]:
    return {
        "max_miss_fraction": config.max_miss_fraction,
        "max_onboard_rss_slope_mib_h": config.max_rss_slope_mib_h,
        "warmup_s": config.warmup_s,
        "window_s": config.window_s,
        "p99_margin_ms": config.p99_margin_ms,
        "p99_margin_fraction": config.p99_margin_fraction,
        "max_collisions": 0,
        "min_goals_per_full_window": 1,
    }


def _sample(stack: Stack, onboard_pid: int, sim_pid: int, t0: float, now: float) -> EnduranceSample:
    obs = stack.observer

    def fig(name: str) -> float | None:
        v = obs.counter(name)
        return None if math.isnan(v) else v

    rt = obs.realtime_factor(now - 10.0, now)
    return EnduranceSample(
        t_s=round(now - t0, 2),
        onboard_rss_mib=rss_mib(onboard_pid),
        sim_rss_mib=rss_mib(sim_pid),
        tick_p50_ms=fig("tick_p50"),
        tick_p99_ms=fig("tick_p99"),
        scan_to_latent_p99_ms=fig("s2l_p99"),
        deadline_misses=fig("dl_miss"),
        ticks=fig("ticks"),
        goals_reached=fig("goal_idx"),
        mode=obs.mode,
        sim_realtime=None if rt is None else round(rt, 3),
        load_avg=round(os.getloadavg()[0], 2),
    )


def _collision_times(stack: Stack, t0: float) -> list[float]:
    """Flight time (s from ``t0``) of each collision of the first SITL, from its sim time via its clock."""
    with stack.observer._lock:  # the observer's own record of (local time, autopilot boot time)
        clock = list(stack.observer.boot_clock)
    hits = [t for i, t, _ in stack.collisions() if i == 0]
    if not hits or len(clock) < 2:
        return []
    local = np.array([c[0] for c in clock])
    boot = np.array([c[1] for c in clock])
    return [float(np.interp(t, boot, local) - t0) for t in hits]


def analyse(report: EnduranceReport, config: EnduranceConfig, collisions_t_s: list[float]) -> None:
    """Windows, fits and the pass/fail checks of ``report`` (in place)."""
    s = report.samples
    summ = report.onboard_summary
    last = next((x for x in reversed(s) if x.ticks is not None), None)
    report.ticks = int(summ["ticks"]) if "ticks" in summ else (int(last.ticks or 0) if last else None)
    if "deadline_misses" in summ:
        report.deadline_misses = int(summ["deadline_misses"])
    elif last is not None and last.deadline_misses is not None:
        report.deadline_misses = int(last.deadline_misses)
    if report.ticks and report.deadline_misses is not None:
        report.miss_fraction = report.deadline_misses / report.ticks
    report.goals_reached = (
        int(summ["goals_reached"])
        if "goals_reached" in summ
        else (int(last.goals_reached or 0) if last and last.goals_reached is not None else None)
    )
    report.windows = windows(s, config.window_s, collisions_t_s)
    if s:
        report.offboard_fraction = sum(1 for x in s if x.mode == "OFFBOARD") / len(s)
    warm = [x for x in s if x.t_s >= config.warmup_s]
    t = [x.t_s for x in warm]
    report.onboard_rss_slope_mib_h = slope_per_hour(t, [x.onboard_rss_mib for x in warm])
    report.sim_rss_slope_mib_h = slope_per_hour(t, [x.sim_rss_mib for x in warm])
    report.tick_p99_slope_ms_h = slope_per_hour(t, [_num(x.tick_p99_ms) for x in warm])

    c = report.checks
    c["onboard summary read"] = bool(summ)
    c["missed deadlines within budget"] = (
        report.miss_fraction is not None and report.miss_fraction <= config.max_miss_fraction
    )
    c["onboard RSS slope within bound"] = (
        report.onboard_rss_slope_mib_h is not None
        and report.onboard_rss_slope_mib_h < config.max_rss_slope_mib_h
    )
    # The first window's reference leaves out the warm-up (take-off, first scans): a start-up transient
    # must not make a later rise look small.
    ref = [
        v
        for x in s
        if x.t_s < config.window_s and x.t_s >= config.warmup_s
        if (v := _num(x.tick_p99_ms)) is not None
    ]
    first = float(np.mean(ref)) if ref else (report.windows[0].tick_p99_ms if report.windows else None)
    report.first_window_p99_ref_ms = first
    final = report.windows[-1].tick_p99_ms if report.windows else None
    if first is not None and final is not None:
        margin = max(config.p99_margin_ms, config.p99_margin_fraction * first)
        c["tick p99 of the last window within margin of the first"] = final <= first + margin
    else:
        c["tick p99 of the last window within margin of the first"] = False
    c["no collision"] = report.collisions == 0
    full = [w for w in report.windows if (w.end_min - w.start_min) * 60.0 >= config.window_s - 1e-6]
    c["goals reached in every full window"] = bool(report.goals_reached) and all(
        (w.goals_reached or 0) >= 1 for w in full
    )
    c["not interrupted"] = not report.interrupted
    report.passed = all(c.values())


def _f(v: float | int | None, fmt: str = ".2f") -> str:
    return "—" if v is None else format(v, fmt)


def markdown(report: EnduranceReport) -> str:
    """The per-window table, the fits and the checks."""
    lines = [
        f"Endurance: {report.flown_s / 60:.1f} min flown of {report.duration_s / 60:.1f} min; "
        f"models: {report.models}; stack {report.priority}",
        "",
        "| window min | tick p50 ms | tick p99 ms | worst 10 s tick p99 ms | scan->latent p99 ms "
        "| missed deadlines | ticks | goals | onboard RSS MiB | SITL RSS MiB | collisions | in OFFBOARD |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for w in report.windows:
        lines.append(
            f"| {w.start_min:.1f}-{w.end_min:.1f} | {_f(w.tick_p50_ms)} | {_f(w.tick_p99_ms)} | "
            f"{_f(w.tick_p99_max_ms)} | {_f(w.scan_to_latent_p99_ms, '.1f')} | {_f(w.deadline_misses, 'd')} | "
            f"{_f(w.ticks, 'd')} | {_f(w.goals_reached, 'd')} | {_f(w.onboard_rss_mib, '.1f')} | "
            f"{_f(w.sim_rss_mib, '.1f')} | {w.collisions} | {_f(w.offboard_pct, '.0f')} % |"
        )
    mf = "—" if report.miss_fraction is None else f"{100 * report.miss_fraction:.3f} %"
    lines += [
        "",
        f"* ticks {_f(report.ticks, 'd')}, missed deadlines {_f(report.deadline_misses, 'd')} ({mf}; "
        f"budget {100 * report.criteria.get('max_miss_fraction', 0):.2f} %)",
        f"* goals reached {_f(report.goals_reached, 'd')}; collisions {_f(report.collisions, 'd')}; failsafe "
        f"Holds {report.holds} (operator Offboard switches sent {report.operator_switches}); samples in "
        f"OFFBOARD {_f(None if report.offboard_fraction is None else 100 * report.offboard_fraction, '.1f')} %",
        f"* RSS slope after {report.criteria.get('warmup_s', 0):.0f} s: onboard "
        f"{_f(report.onboard_rss_slope_mib_h)} MiB/h (bound {report.criteria.get('max_onboard_rss_slope_mib_h')}"
        f" MiB/h), SITL {_f(report.sim_rss_slope_mib_h)} MiB/h (not a criterion)",
        f"* tick p99 slope {_f(report.tick_p99_slope_ms_h)} ms/h; first window after the warm-up "
        f"{_f(report.first_window_p99_ref_ms)} ms, last window "
        f"{_f(report.windows[-1].tick_p99_ms if report.windows else None)} ms (allowed rise: max("
        f"{report.criteria.get('p99_margin_ms')} ms, {report.criteria.get('p99_margin_fraction')} x first))",
        "",
        "| check | pass |",
        "|---|---|",
        *(f"| {k} | {'yes' if v else '**no**'} |" for k, v in report.checks.items()),
        "",
        f"**{'PASS' if report.passed else 'FAIL'}** — `{report.command}`",
    ]
    if report.notes:
        lines += ["", *(f"* note: {n}" for n in report.notes)]
    return "\n".join(lines) + "\n"


def plot(report: EnduranceReport, path: Path) -> None:
    """RSS (top) and latency (bottom) over the flight, to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")  # no display on a bench machine
    import matplotlib.pyplot as plt

    s = report.samples
    t = [x.t_s / 60.0 for x in s]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)

    def series(attr: str) -> list[float]:
        return [math.nan if (v := _num(getattr(x, attr))) is None else v for x in s]

    ax1.plot(t, series("onboard_rss_mib"), label="onboard RSS")
    ax1.plot(t, series("sim_rss_mib"), label="SITL RSS")
    ax1.set_ylabel("MiB")
    ax1.legend(loc="best")
    ax1.grid(True, alpha=0.3)
    ax2.plot(t, series("tick_p50_ms"), label="tick p50 (10 s)")
    ax2.plot(t, series("tick_p99_ms"), label="tick p99 (10 s)")
    ax2.plot(t, series("scan_to_latent_p99_ms"), label="scan->latent p99 (10 s)")
    ax2.set_ylabel("ms")
    ax2.set_yscale("log")
    ax2.set_xlabel("flight time, min")
    ax2.legend(loc="best")
    ax2.grid(True, alpha=0.3)
    fig.suptitle(f"latentpilot endurance: {'PASS' if report.passed else 'FAIL'}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(report: EnduranceReport, out: Path) -> tuple[Path, Path, Path]:
    """Writes ``endurance.json``, ``endurance.md`` and ``endurance.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    js, md, png = out / "endurance.json", out / "endurance.md", out / "endurance.png"
    js.write_text(json.dumps(asdict(report), indent=2))
    md.write_text(markdown(report))
    plot(report, png)
    return js, md, png


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the parser of ``latentpilot-endurance`` (the settings' flags from ``EnduranceConfig``)."""
    p = argparse.ArgumentParser(
        prog="latentpilot-endurance",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_flags(p, EnduranceConfig)
    p.add_argument(
        "--reanalyse",
        type=Path,
        default=None,
        metavar="JSON",
        help="fly nothing: recompute windows, fits and checks of a written endurance.json into --out",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs the endurance flight; 0 on pass, 1 on fail or interruption, 2 when the stack could not start."""
    parser = build_arg_parser()
    args = parser.parse_args(argv)
    config = config_from_args(parser, args, base=EnduranceConfig())
    command = "latentpilot-endurance " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.reanalyse is not None:
        try:
            report = reanalyse(args.reanalyse, config)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"latentpilot-endurance: cannot reanalyse {args.reanalyse}: {exc!r}", file=sys.stderr)
            return 2
        js, md, png = write_report(report, config.out)
        print(md.read_text())
        print(f"report: {md}, {js}, {png}")
        return 0 if report.passed else 1
    old = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        report = fly(config, command.strip())
    except _Interrupted:
        print("latentpilot-endurance: interrupted while starting", file=sys.stderr)
        return 1
    except RuntimeError as exc:
        print(f"latentpilot-endurance: {exc}", file=sys.stderr)
        return 2
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    js, md, png = write_report(report, config.out)
    print(md.read_text())
    print(f"report: {md}, {js}, {png}")
    return 0 if report.passed else 1


if __name__ == "__main__":
    sys.exit(main())
