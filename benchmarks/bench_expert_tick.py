"""Per-tick cost of the privileged expert (`Expert.act`) in flight: route tracking, replans, fresh RRG plans.

Usage:
    .venv/bin/python benchmarks/bench_expert_tick.py [--room 4] [--baffles 2] [--beta 1.0]
        [--baseline-rev HEAD] [--json out.json]

Flies ``--room`` room and ``--baffles`` baffles validation-layout episodes with `RolloutEngine.fly` (the
shipped encoder and agent beside the expert; ``--beta 1``: the expert flies, ``--beta 0.5``: the DAgger
mixture, whose student drags the vehicle off the route and makes the expert replan more) and times every
`Expert.act` call. Printed: ms per tick (median, p99, mean) over all ticks and over the ticks that only
tracked the route, the ticks that replanned (a kept route or a fresh plan) and the fresh RRG plans.

``--baseline-rev REV`` also runs the same measurement on a ``git archive`` of REV (the whole tree of that
revision, in a temporary folder, in a child interpreter), on the same episodes; compare the two numbers of
one run only, and read them on a quiet machine: a shared one's load moves both.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from onboard.policy import load_models
from sim_bridge.worlds import make_world, seeds_for
from training.agent import rollout
from training.agent.rollout import EpisodeSpec, RolloutConfig, RolloutEngine, sample_episode
from training.expert import Expert, ExpertCommand, RRGPlanner

_ROOT = Path(__file__).resolve().parents[1]


@dataclass
class TickLog:
    """What every timed `Expert.act` call did and how long it took."""

    tick_s: list[float] = field(default_factory=list)
    replanned: list[bool] = field(default_factory=list)
    planned: list[bool] = field(default_factory=list)
    planning_s: list[float] = field(default_factory=list)


_LOG = TickLog()


class _TimedExpert(Expert):
    """The expert, with each `act` call timed into the module's log."""

    def act(
        self, position_enu_m: npt.ArrayLike, velocity_enu_m_s: npt.ArrayLike, time_s: float
    ) -> ExpertCommand:
        """Times `Expert.act`."""
        t0 = time.perf_counter()
        cmd = super().act(position_enu_m, velocity_enu_m_s, time_s)
        _LOG.tick_s.append(time.perf_counter() - t0)
        _LOG.replanned.append(cmd.replanned)
        _LOG.planned.append(cmd.planned)
        if cmd.planned:
            _LOG.planning_s.append(cmd.planning_time_s)
        return cmd


def episodes(room: int, baffles: int) -> list[EpisodeSpec]:
    """The benchmark's episodes: one per validation layout, each a pure function of its index."""
    specs = [
        sample_episode(make_world("room", seed), np.random.default_rng([7, i]))
        for i, seed in enumerate(seeds_for("val", room))
    ]
    specs += [
        sample_episode(make_world("baffles", seed), np.random.default_rng([8, i]))
        for i, seed in enumerate(seeds_for("val", baffles))
    ]
    return specs


def _ms(times_s: list[float]) -> dict[str, float]:
    if not times_s:
        return {
            "n": 0,
            "median": float("nan"),
            "p99": float("nan"),
            "mean": float("nan"),
            "max": float("nan"),
        }
    t = 1e3 * np.asarray(times_s)
    return {
        "n": len(t),
        "median": float(np.median(t)),
        "p99": float(np.percentile(t, 99)),
        "mean": float(t.mean()),
        "max": float(t.max()),
    }


def measure(room: int, baffles: int, beta: float, root: Path = _ROOT) -> dict[str, Any]:
    """Flies the episodes and returns the timing summary (JSON-able); the models come from ``root``."""
    policy = load_models(root / "onboard/models/encoder.onnx", root / "onboard/models/agent.onnx")
    engine = RolloutEngine(RolloutConfig(max_time_s=40.0))
    specs = episodes(room, baffles)
    # Numba compiles (or loads its cache) on the first calls: a warm-up episode and a plan in every episode's
    # layout (most spawn-goal lines are blocked, so the graph kernels run too) keep that out of the numbers.
    for spec in specs:
        RRGPlanner(spec.world).plan(spec.spawn_enu_m, spec.goal_enu_m, np.random.default_rng(0))
    # The engine builds each episode's expert from the rollout module's name: the timed one, for now.
    rollout.Expert = _TimedExpert  # type: ignore[misc]
    try:
        engine.fly(policy, specs[0], beta)
        for times in (_LOG.tick_s, _LOG.replanned, _LOG.planned, _LOG.planning_s):
            times.clear()
        outcomes = [engine.fly(policy, spec, beta).outcome for spec in specs]
    finally:
        rollout.Expert = Expert  # type: ignore[misc]
    ticks = np.asarray(_LOG.tick_s)
    replanned = np.asarray(_LOG.replanned, dtype=bool)
    return {
        "episodes": len(specs),
        "beta": beta,
        "outcomes": outcomes,
        "all_ticks_ms": _ms(ticks.tolist()),
        "tracking_ticks_ms": _ms(ticks[~replanned].tolist()),
        "replanning_ticks_ms": _ms(ticks[replanned].tolist()),
        "fresh_plans_ms": _ms(_LOG.planning_s),
        "expert_total_s": float(ticks.sum()),
    }


def _print(label: str, report: dict[str, Any]) -> None:
    print(f"== {label}: {report['episodes']} episodes, beta {report['beta']}, outcomes {report['outcomes']}")
    for key in ("all_ticks_ms", "tracking_ticks_ms", "replanning_ticks_ms", "fresh_plans_ms"):
        s = report[key]
        print(
            f"  {key:20s} n {s['n']:5d}  median {s['median']:7.3f}  p99 {s['p99']:8.3f}  "
            f"mean {s['mean']:7.3f}  max {s['max']:8.3f}"
        )
    print(f"  expert total {report['expert_total_s']:.3f} s")


def _baseline(rev: str, args: argparse.Namespace) -> dict[str, Any]:
    """Runs this script's measurement on a ``git archive`` of ``rev`` in a child interpreter."""
    with tempfile.TemporaryDirectory(prefix="bench_expert_tick_") as tmp:
        archive = subprocess.run(
            ["git", "-C", str(_ROOT), "archive", "--format=tar", rev], check=True, capture_output=True
        ).stdout
        tree = Path(tmp) / "tree"
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(tree, filter="data")
        out = Path(tmp) / "out.json"
        # This file, not the revision's copy (which may not exist), measures the revision's code.
        cmd = [sys.executable, str(Path(__file__).resolve()), "--room", str(args.room), "--baffles"]
        cmd += [str(args.baffles), "--beta", str(args.beta), "--json", str(out), "--child", str(tree)]
        env = {**os.environ, "PYTHONPATH": str(tree)}
        subprocess.run(cmd, check=True, cwd=tree, env=env)
        result: dict[str, Any] = json.loads(out.read_text())
        return result


def main() -> None:
    """Runs the benchmark and prints (and optionally writes) the summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--room", type=int, default=4, help="room episodes")
    parser.add_argument("--baffles", type=int, default=2, help="baffles episodes")
    parser.add_argument("--beta", type=float, default=1.0, help="probability that the expert's action flies")
    parser.add_argument("--baseline-rev", help="also measure this git revision (e.g. HEAD)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # set by --baseline-rev's child run
    args = parser.parse_args()
    results: dict[str, Any] = {}
    if args.child is not None:
        # The child must time the revision's expert, not the working tree's (PYTHONPATH comes first).
        imported = Path(sys.modules[Expert.__module__].__file__ or "").resolve()
        if not imported.is_relative_to(Path(args.child).resolve()):
            raise SystemExit(f"expected the expert from {args.child}, imported {imported}")
    if args.baseline_rev:
        results["baseline"] = _baseline(args.baseline_rev, args)
        _print(f"baseline {args.baseline_rev}", results["baseline"])
    root = Path(args.child) if args.child is not None else _ROOT
    results["current"] = measure(args.room, args.baffles, args.beta, root)
    if args.child is None:
        _print("working tree", results["current"])
    if args.baseline_rev:
        base, cur = results["baseline"]["all_ticks_ms"], results["current"]["all_ticks_ms"]
        speed_up = base["mean"] / cur["mean"], base["median"] / cur["median"]
        print(f"speed-up in ms per tick: mean {speed_up[0]:.2f}x, median {speed_up[1]:.2f}x")
    if args.json:
        args.json.write_text(json.dumps(results["current"] if args.child else results, indent=2))


if __name__ == "__main__":
    main()
