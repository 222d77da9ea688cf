"""How often the expert's planner finds a route from the states a student flies into, and at what cost.

Usage:
    .venv/bin/python benchmarks/bench_expert_plans.py [--world baffles] [--layouts 2] [--every 60]
        [--agent onboard/models/agent.onnx] [--json out.json]

The shipped agent flies one episode (alone, through the guard, 25 s at most) on each of the first ``--layouts``
train layouts; from every ``--every``-th position of its path the RRG plans to the episode's goal twice in the
same run, with the same generator seeds: once sampling only the padded box round start and goal on every
attempt (``padded_attempts=7``, the planner before the whole-interior attempts existed) and once with the
default configuration. Printed per layout and in total: plans that succeeded, mean seconds per plan, attempts
used; the ratio of the mean times is the speed-up of the default against the box-only planner.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from onboard.policy import load_models
from sim_bridge.worlds import WORLD_KINDS, make_world, seeds_for
from training.agent.rollout import RolloutConfig, RolloutEngine, sample_episode
from training.expert.rrg import RRGConfig, RRGPlanner

MODELS = Path(__file__).resolve().parent.parent / "onboard" / "models"
VARIANTS = {"box_only": RRGConfig(padded_attempts=7), "default": RRGConfig()}


def main() -> None:
    """Runs the benchmark and prints (and optionally writes) the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", choices=sorted(WORLD_KINDS), default="baffles")
    parser.add_argument("--layouts", type=int, default=2)
    parser.add_argument("--every", type=int, default=60, help="plan from every N-th control tick's position")
    parser.add_argument("--agent", type=Path, default=MODELS / "agent.onnx")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    policy = load_models(MODELS / "encoder.onnx", args.agent)
    # The student flies alone (no expert beside it): only its path is needed.
    engine = RolloutEngine(RolloutConfig(progress_recovery=False, max_time_s=25.0))
    rng = np.random.default_rng([7, 0])
    rows = []
    totals = {name: {"plans": 0, "ok": 0, "seconds": 0.0} for name in VARIANTS}
    for seed in seeds_for("train", args.layouts):
        spec = sample_episode(make_world(args.world, seed), rng)
        record = engine.fly_student(policy, spec)
        starts = record.positions_enu_m[: record.ticks][:: args.every]
        for name, config in VARIANTS.items():
            planner = RRGPlanner(spec.world, config)
            ok, attempts, t0 = 0, [], time.perf_counter()
            for i, start in enumerate(starts):
                result = planner.plan(start, spec.goal_enu_m, np.random.default_rng(i))
                ok += int(result.success)
                attempts.append(result.attempts)
            seconds = time.perf_counter() - t0
            totals[name]["plans"] += len(starts)
            totals[name]["ok"] += ok
            totals[name]["seconds"] += seconds
            row = {
                "layout_seed": seed,
                "variant": name,
                "plans": len(starts),
                "succeeded": ok,
                "mean_s_per_plan": seconds / len(starts),
                "attempts": attempts,
            }
            rows.append(row)
            print(
                f"layout {seed} {name:8s}: {ok}/{len(starts)} plans, {seconds / len(starts):.2f} s a plan, "
                f"attempts {attempts}",
                flush=True,
            )
    box, default = totals["box_only"], totals["default"]
    ratio = (box["seconds"] / box["plans"]) / (default["seconds"] / default["plans"])
    print(
        f"total: box-only {box['ok']}/{box['plans']}, default {default['ok']}/{default['plans']}; "
        f"mean time per plan box-only / default = {ratio:.1f}"
    )
    if args.json:
        args.json.write_text(
            json.dumps({"world": args.world, "rows": rows, "totals": totals, "ratio": ratio})
        )


if __name__ == "__main__":
    main()
