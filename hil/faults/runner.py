"""Runs fault scenarios on one shared SITL stack and writes the JSON + Markdown report.

``latentpilot-fault-report`` (all scenarios, or those named) is the command; ``run_campaign`` is what the
tests call. The start-up refusals run first, on the ground, against the running SITL; then one onboard
runtime takes off and flies a long back-and-forth mission that the in-flight scenarios interrupt one after
the other (each waits until the vehicle flies the mission again, acting as the operator where the documented
behaviour needs one: the Offboard switch after a Hold, MAV_CMD_MISSION_START after an autopilot restart).
Collisions are read from the simulators' logs after they stop and attributed to scenarios by sim time.

The stack runs at a raised priority where permitted (root or CAP_SYS_NICE), as hil/pin.py suggests for
real-time processes on a shared bench machine: niceness -5 for the proxies, the observer and the onboard
runtime, -10 for the SITL, and the same for their sessions' scheduler autogroups (which is what counts on a
kernel with ``sched_autogroup_enabled``: CPU time is shared between sessions first). The SITL must keep real
time for the onboard clock mapping to hold; every result records how fast its clock actually ran and the
load average. The command's settings are ``FaultReportConfig``'s fields (its flags derived from them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from configflags import add_config_flags, config_from_args, flag
from hil.faults.scenarios import SCENARIOS, SCENARIOS_BY_NAME, ScenarioResult
from hil.faults.stack import Stack, StackConfig, autogroup_nice, set_autogroup_nice

# Below this SITL speed (autopilot seconds per wall second) a failure says more about the machine than the
# product: the onboard clock mapping assumes a real-time autopilot (onboard/estimation.py).
SLOW_SITL_FACTOR = 0.9


@dataclass(frozen=True)
class FaultReportConfig:
    """One fault campaign (``latentpilot-fault-report``'s flags, but ``--list``; ``run_campaign``'s defaults).

    Attributes:
        only: run only these scenarios, space-separated, in the registry's order.
        out: directory for the logs, models, summaries and the report.
        nice: niceness increment of the stack while it runs, where permitted (0: unchanged).
        budget_s: no scenario starts after this much campaign time; the ones left are reported as not run,
            s (none: no limit).
    """

    only: tuple[str, ...] | None = field(
        default=None, metadata=flag(nargs="+", metavar="NAME", show=lambda _: "all")
    )
    out: Path = Path("out/faults")
    nice: int = -5
    budget_s: float | None = None


_DEFAULTS = FaultReportConfig()


def _raise_priority(increment: int) -> int | None:
    """Adds ``increment`` to this thread's niceness (inherited by the threads and processes it starts next).

    Returns:
        The niceness before, to restore; None when unchanged (zero increment, or not permitted).
    """
    if increment == 0:
        return None
    before = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, before + increment)
    except PermissionError:
        return None
    return before


def run_campaign(
    names: Iterable[str] | None = _DEFAULTS.only,
    out: Path = _DEFAULTS.out,
    nice: int = _DEFAULTS.nice,
    budget_s: float | None = _DEFAULTS.budget_s,
) -> list[ScenarioResult]:
    """Runs the named scenarios (all when None) in the registry's order and returns their results.

    Never raises for a failing scenario: its result says what failed. Every process is stopped at the end.

    Args:
        names: scenario names (None: all).
        out: logs, models and summaries.
        nice: niceness increment of the stack (the proxies, the observer and, inherited, the SITL and the
            onboard runtime; also of this session's autogroup) while the campaign runs; ignored where not
            permitted. The SITL and onboard priorities are ``StackConfig.sim_nice`` and ``onboard_nice``.
        budget_s: no scenario starts after this many seconds of campaign (each is bounded by its own
            deadlines, a few minutes at most); the ones left are reported as not run, so a machine too slow
            for the campaign yields a report rather than a killed test session. None: no limit.
    """
    wanted = list(SCENARIOS_BY_NAME) if names is None else list(names)
    unknown = [n for n in wanted if n not in SCENARIOS_BY_NAME]
    if unknown:
        raise ValueError(f"unknown scenario(s) {unknown}; known: {sorted(SCENARIOS_BY_NAME)}")
    order = [s for s in SCENARIOS if s.name in wanted]
    # Before the stack exists: its threads and processes inherit the priority.
    niceness_before = _raise_priority(nice)
    group_before = autogroup_nice(os.getpid()) if niceness_before is not None else None
    if group_before is not None:
        set_autogroup_nice(os.getpid(), group_before + nice)
    priority = f"niceness {os.getpriority(os.PRIO_PROCESS, 0)}, autogroup {autogroup_nice(os.getpid())}"
    if niceness_before is None and nice != 0:
        priority += f" (raising the priority by {-nice} not permitted)"
    results: list[ScenarioResult] = []
    try:
        stack = Stack(StackConfig(out=out, sim_nice=nice, onboard_nice=nice))
        try:
            t_start = time.monotonic()
            stack.start_sim()
            for sc in order:
                t0 = time.monotonic()
                if budget_s is not None and t0 - t_start > budget_s:
                    res = ScenarioResult(sc.name, sc.group, sc.fault, sc.expected)
                    res.outcome = f"not run: the campaign's {budget_s:.0f} s were spent"
                    res.checks["scenario ran"] = False
                    results.append(res.finish())
                    print(f"SKIP {sc.name}: {res.outcome}", flush=True)
                    continue
                try:
                    res = sc.run(stack, sc)
                except Exception as exc:  # a harness error is a failed scenario, not a lost campaign
                    res = ScenarioResult(sc.name, sc.group, sc.fault, sc.expected)
                    res.outcome = f"harness error: {type(exc).__name__}: {exc}"
                    res.checks["scenario ran"] = False
                    res.finish()
                t1 = time.monotonic()
                _environment(stack, res, t0, t1, priority)
                if not res.command:
                    res.command = f"latentpilot-fault-report --only {sc.name}"
                results.append(res)
                print(f"{'PASS' if res.passed else 'FAIL'} {sc.name}: {res.outcome}", flush=True)
        finally:
            stack.close()
    finally:
        if niceness_before is not None:
            os.setpriority(os.PRIO_PROCESS, 0, niceness_before)  # raising niceness is always permitted
        if group_before is not None:
            set_autogroup_nice(os.getpid(), group_before)
    _attribute_collisions(stack, results)
    return results


def _environment(stack: Stack, res: ScenarioResult, t0: float, t1: float, priority: str) -> None:
    """Notes what the machine did to the run: wall time, SITL speed, load, and why an onboard run ended."""
    res.sim_realtime = stack.observer.realtime_factor(t0, t1)
    load = os.getloadavg()[0]
    res.load_avg = round(load, 1)
    res.notes.append(f"wall {t1 - t0:.1f} s; load average {load:.1f}; stack {priority}")
    if res.sim_realtime is not None and res.sim_realtime < SLOW_SITL_FACTOR and not res.passed:
        res.notes.append(
            f"the SITL ran at {res.sim_realtime:.2f}x real time: the onboard runtime sees every autopilot "
            "sample as old (stale state), so this failure may be the machine's load"
        )
    ended = stack.onboard_exit_reasons()
    if ended:
        res.notes.append("onboard runtime ended: " + "; ".join(ended))


def _attribute_collisions(stack: Stack, results: list[ScenarioResult]) -> None:
    collisions = stack.collisions()
    counts = stack.sim_logged_counts()
    for res in results:
        if res.boot_window_s is None:
            # Start-up refusals: never armed, so nothing can have been hit.
            res.collisions = 0 if res.checks.get("never armed") else res.collisions
            continue
        sim_index, start, end = res.boot_window_s
        if counts[sim_index] is None:
            continue  # that simulator did not log its collisions: unknown, not zero
        res.collisions = sum(1 for i, t, _ in collisions if i == sim_index and start - 0.5 <= t <= end + 0.5)
        res.checks["no collision"] = res.collisions == 0
        res.finish()


def write_report(results: list[ScenarioResult], out: Path) -> tuple[Path, Path]:
    """Writes ``faults.json`` and ``faults.md`` (the docs/reliability.md table) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    js = out / "faults.json"
    js.write_text(json.dumps([asdict(r) for r in results], indent=2))
    md = out / "faults.md"
    md.write_text(markdown_table(results))
    return js, md


def _s(v: float | None) -> str:
    return "—" if v is None else f"{v:.2f}"


def markdown_table(results: list[ScenarioResult]) -> str:
    """One row per scenario: fault, expected, outcome, detect / safe / recover times, collisions, command."""
    lines = [
        "| scenario | fault | expected | outcome | detect s | safe state s | recover s | collisions | max tilt deg "
        "| SITL x real time | pass | reproduce |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        coll = "?" if r.collisions is None else str(r.collisions)
        lines.append(
            f"| `{r.name}` | {r.fault} | {r.expected} | {r.outcome} | {_s(r.detect_s)} | {_s(r.safe_s)} | "
            f"{_s(r.recover_s)} | {coll} | {_s(r.max_tilt_deg)} | {_s(r.sim_realtime)} | "
            f"{'yes' if r.passed else '**no**'} | `{r.command}` |"
        )
    return "\n".join(lines) + "\n"


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the parser of ``latentpilot-fault-report`` (the settings' flags from ``FaultReportConfig``)."""
    p = argparse.ArgumentParser(prog="latentpilot-fault-report", description=__doc__)
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    add_config_flags(p, FaultReportConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    """``latentpilot-fault-report``: runs the scenarios, prints the table, exits 0 when all passed."""
    parser = build_arg_parser()
    args = parser.parse_args(argv)
    if args.list:
        for sc in SCENARIOS:
            print(f"{sc.name:24s} {sc.group:8s} {sc.fault} -> {sc.expected}")
        return 0
    config = config_from_args(parser, args, base=FaultReportConfig())
    try:
        results = run_campaign(config.only, config.out, config.nice, config.budget_s)
    except ValueError as exc:
        print(f"latentpilot-fault-report: {exc}", file=sys.stderr)
        return 2
    js, md = write_report(results, config.out)
    print(md.read_text())
    print(f"report: {md} and {js}")
    return 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
