"""Wall-clock of an evaluation flown by 1 and by N worker processes (``latentpilot-evaluate --workers``).

Usage:
    .venv/bin/python benchmarks/bench_rollout_workers.py [--workers 2] [--episodes 8] [--rounds 2]
        [--encoder onboard/models/encoder.onnx] [--agent onboard/models/agent.onnx] [--json out.json]

The shipped encoder and agent fly ``--episodes`` test-layout room episodes as deployed (guard and recovery on,
no expert beside them), once per round with one process and once with ``--workers``, alternating which goes
first, each into a fresh directory (no resume). It reports each setting's median wall-clock, the ratio (the
speed-up) and whether every episode's outcome and path agreed (they must: an episode is a pure function of
its seeds). The speed-up includes the workers' start-up (spawned interpreters that import the stack and
compile nothing: numba's cache is on disk after the first run).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from training.evaluation.harness import EvalConfig, evaluate


def main() -> None:
    """Runs the benchmark and prints (optionally writes) the result."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--encoder", type=Path, default=Path("onboard/models/encoder.onnx"))
    ap.add_argument("--agent", type=Path, default=Path("onboard/models/agent.onnx"))
    ap.add_argument("--json", help="write the result here")
    args = ap.parse_args()

    walls: dict[int, list[float]] = {1: [], args.workers: []}
    reports: dict[int, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = (1, args.workers) if r % 2 == 0 else (args.workers, 1)
            for w in order:
                config = EvalConfig(
                    episodes_per_set=args.episodes, layouts_per_set=args.episodes, sets=("test",),
                    expert_alongside=False, workers=w,
                )  # fmt: skip
                t0 = time.perf_counter()
                reports[w] = evaluate(
                    "agent",
                    args.encoder,
                    Path(tmp) / f"r{r}_w{w}",
                    agent_path=args.agent,
                    config=config,
                    resume=False,
                )
                walls[w].append(time.perf_counter() - t0)
                print(f"round {r + 1}: {w} worker(s) {walls[w][-1]:.1f} s", flush=True)
    one, many = reports[1]["episodes"], reports[args.workers]["episodes"]
    same = all(
        a["outcome"] == b["outcome"] and a["positions_enu_m"] == b["positions_enu_m"]
        for a, b in zip(one, many, strict=True)
    )
    base, par = statistics.median(walls[1]), statistics.median(walls[args.workers])
    print(
        f"{args.episodes} episodes on {os.cpu_count()} cores: 1 worker {base:.1f} s, {args.workers} workers "
        f"{par:.1f} s (medians of {args.rounds}): x{base / par:.2f}; same outcomes and paths: {same}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"walls_s": walls, "speedup": base / par, "same_episodes": same}, f, indent=2)


if __name__ == "__main__":
    main()
