"""Throughput of the simulator and the rollout paths, this tree against a baseline revision, in one run.

Usage:
    .venv/bin/python benchmarks/bench_throughput.py [--baseline 41ba541] [--rounds 1]
        [--only sim,eval,dagger,dataset] [--eval-episodes 24] [--dagger-episodes 12] [--dataset-samples 2048]
        [--json out.json]

The baseline is the same code at another revision (default: the last commit before the analytic LiDAR
caster), exported with ``git archive`` into a temporary folder and imported from there (``PYTHONPATH``), with
this virtual environment. Each measurement runs in a fresh child process, baseline and this tree alternating
round by round, so a change in the machine's load hits both alike. What is measured (the same episodes and
seeds on both sides):

    sim       simulator real-time factor with the OS1-64 on (room, hover, 5 s of sim time), one core
    eval      evaluation episodes per minute: the shipped encoder and agent as deployed (guard and recovery
              on, no expert beside them) on test rooms, flown by the evaluation's pool (``RolloutPool``) on 2
              worker processes, after the pool has started
    dagger    DAgger labelled samples per second: expert beside the student, beta 0.5, 0.5 s mixing holds
              (``RolloutPool.fly``), train rooms, on 2 worker processes, after the pool has started
    dataset   CVAE dataset samples per second of shard generation on 2 workers (``generate_dataset``, the
              default corridor/room mix, 4 shards); the run's end-to-end rate with its start-up is printed too

For eval and dagger it also reports whether every episode ended the same way on both sides and how far the
paths drifted apart; for the dataset, whether the occupancy grids are identical. The first child of each kind
on each side is a warm-up (numba's caches, the OS page cache), not counted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

_ROOT = Path(__file__).resolve().parents[1]
_DEFAULT_BASELINE = "41ba541"
KINDS = ("sim", "eval", "dagger", "dataset")


# ---------------------------------------------------------------------------------------------- children
# Each runs with the tree under test first on sys.path and uses only APIs both revisions have.


def _child_sim(args: argparse.Namespace) -> dict[str, Any]:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    from sim_bridge.lidar import LidarConfig
    from sim_bridge.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(lidar=LidarConfig(), emit_lidar_packets=False))
    sim.reset("room", seed=1_100_000, airborne=True)
    hover = sim.hover_setpoint()
    sim.step(hover, duration_s=0.3)
    sim.take_lidar_frames()
    t0 = time.perf_counter()
    for _ in range(250):
        sim.step(hover, duration_s=0.02)
        sim.take_lidar_frames()
    wall = time.perf_counter() - t0
    return {"rate": 5.0 / wall, "unit": "x real time", "wall_s": wall}


def _child_eval(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from sim_bridge.worlds import make_world, seeds_for
    from training.agent.rollout import RolloutConfig, sample_episode
    from training.agent.rollout_pool import ModelFiles, RolloutPool

    # The harness's episodes (test rooms, the shipped agent as deployed: guard and recovery on, no expert beside
    # it), flown by the harness's pool; its per-run start-up (spawning, imports) is timed apart.
    specs = [
        sample_episode(make_world("room", seed), np.random.default_rng([0, 2, i]))
        for i, seed in enumerate(seeds_for("test", args.eval_episodes))
    ]
    models = ModelFiles.of(_ROOT / "onboard/models/encoder.onnx", _ROOT / "onboard/models/agent.onnx")
    with RolloutPool(RolloutConfig(), workers=2) as pool:
        t0 = time.perf_counter()
        pool.fly(models, specs[:2], 0.0, expert_alongside=False)
        start_up = time.perf_counter() - t0
        t0 = time.perf_counter()
        records = pool.fly(models, specs, 0.0, expert_alongside=False)
        wall = time.perf_counter() - t0
    return {
        "rate": 60.0 * len(records) / wall,
        "unit": "episodes/min",
        "wall_s": wall,
        "start_up_s": start_up,
        "outcomes": [r.outcome for r in records],
        "paths": [r.positions_enu_m.tolist() for r in records],
    }


def _child_dagger(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from sim_bridge.worlds import make_world, seeds_for
    from training.agent.rollout import RolloutConfig, sample_episode
    from training.agent.rollout_pool import ModelFiles, RolloutPool

    specs = [
        sample_episode(make_world("room", seed), np.random.default_rng([3, i]))
        for i, seed in enumerate(seeds_for("train", args.dagger_episodes))
    ]
    models = ModelFiles.of(_ROOT / "onboard/models/encoder.onnx", _ROOT / "onboard/models/agent.onnx")
    with RolloutPool(RolloutConfig(mix_hold_s=0.5), workers=2) as pool:
        # The pool's workers start (spawn, imports, model loading) on the first flight: not a labelling cost.
        pool.fly(models, specs[:2], 0.5)
        t0 = time.perf_counter()
        records = pool.fly(models, specs, 0.5)
        wall = time.perf_counter() - t0
    labels = sum(len(r.observations) for r in records)
    return {
        "rate": labels / wall,
        "unit": "labelled samples/s",
        "wall_s": wall,
        "outcomes": [r.outcome for r in records],
        "paths": [r.positions_enu_m.tolist() for r in records],
    }


def _child_dataset(args: argparse.Namespace) -> dict[str, Any]:
    import hashlib

    import numpy as np

    from training.dataset.generate import GenerationConfig
    from training.dataset.runner import generate_dataset

    shards = 4
    per_shard = max(1, args.dataset_samples // shards)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate_dataset(
            tmp,
            GenerationConfig(samples_per_shard=per_shard),
            {"train": shards},
            workers=2,
            progress=False,
            log=None,
        )
        wall = time.perf_counter() - t0
        manifest = json.loads((Path(tmp) / "manifest.json").read_text())
        shard_s = sum(rec["seconds"] for split in manifest["shards"].values() for rec in split.values())
        digest = hashlib.sha256()
        for path in sorted(Path(tmp).rglob("*.npy")):
            digest.update(np.load(path).tobytes())
    samples = shards * per_shard
    return {
        # Two workers generating shards: samples per second of shard generation, times the workers. The run's
        # start-up (spawning, imports, the code revision's torch import) is reported apart.
        "rate": 2 * samples / shard_s,
        "unit": "samples/s",
        "wall_s": wall,
        "end_to_end_rate": samples / wall,
        "data_sha256": digest.hexdigest(),
    }


_CHILDREN = {"sim": _child_sim, "eval": _child_eval, "dagger": _child_dagger, "dataset": _child_dataset}


# ---------------------------------------------------------------------------------------------- parent


def export_revision(revision: str, dest: Path) -> Path:
    """Writes the tracked files of ``revision`` into ``dest`` (``git archive``); returns ``dest``."""
    archive = dest.with_suffix(".tar")
    subprocess.run(
        ["git", "-C", str(_ROOT), "archive", "--format=tar", "-o", str(archive), revision], check=True
    )
    with tarfile.open(archive) as tar:
        tar.extractall(dest, filter="data")
    archive.unlink()
    return dest


def _run_child(tree: Path, kind: str, args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as handle:
        out = Path(handle.name)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        kind,
        "--child-json",
        str(out),
        "--eval-episodes",
        str(args.eval_episodes),
        "--dagger-episodes",
        str(args.dagger_episodes),
        "--dataset-samples",
        str(args.dataset_samples),
    ]
    subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
    result: dict[str, Any] = json.loads(out.read_text())
    out.unlink()
    return result


def _path_drift_m(a: list[list[list[float]]], b: list[list[list[float]]]) -> float:
    """Largest distance between the two sides' positions at the same tick, over the ticks both flew."""
    worst = 0.0
    for pa, pb in zip(a, b, strict=True):
        for qa, qb in zip(pa, pb, strict=False):
            worst = max(worst, sum((x - y) ** 2 for x, y in zip(qa, qb, strict=True)) ** 0.5)
    return worst


def main(argv: list[str] | None = None) -> int:
    """Runs the comparison (or, with ``--child``, one measurement) and prints the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default=_DEFAULT_BASELINE, help="git revision to compare against")
    ap.add_argument("--rounds", type=int, default=1, help="measured rounds per side (after one warm-up)")
    ap.add_argument("--only", default=",".join(KINDS), help="comma-separated subset of " + ", ".join(KINDS))
    ap.add_argument("--eval-episodes", type=int, default=24)
    ap.add_argument("--dagger-episodes", type=int, default=12)
    ap.add_argument("--dataset-samples", type=int, default=2048)
    ap.add_argument("--json", help="write the result here")
    ap.add_argument("--child", choices=KINDS, help=argparse.SUPPRESS)
    ap.add_argument("--child-json", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        Path(args.child_json).write_text(json.dumps(_CHILDREN[args.child](args)))
        return 0

    kinds = [k for k in args.only.split(",") if k]
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown:
        ap.error(f"unknown measurement(s) {unknown}; choose from {KINDS}")
    head = subprocess.run(
        ["git", "-C", str(_ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    results: dict[str, dict[str, list[dict[str, Any]]]] = {k: {"baseline": [], "this": []} for k in kinds}
    with tempfile.TemporaryDirectory() as tmp:
        base_tree = export_revision(args.baseline, Path(tmp) / "baseline")
        sides = {"baseline": base_tree, "this": _ROOT}
        for kind in kinds:
            for tree in sides.values():
                _run_child(tree, kind, args)  # warm-up
            for r in range(args.rounds):
                order = ("baseline", "this") if r % 2 == 0 else ("this", "baseline")
                for side in order:
                    results[kind][side].append(_run_child(sides[side], kind, args))
                    last = results[kind][side][-1]
                    print(f"{kind:<8} {side:<9} {last['rate']:8.1f} {last['unit']}", flush=True)

    print(
        f"\nbaseline {args.baseline} against this tree (HEAD {head} + working tree), {os.cpu_count()} cores"
    )
    print(f"{'measure':<9}{'unit':<20}{'baseline':>10}{'this':>10}{'ratio':>8}  same episodes")
    summary: dict[str, Any] = {"baseline": args.baseline, "head": head, "cpus": os.cpu_count(), "rows": {}}
    for kind in kinds:
        base = statistics.median(r["rate"] for r in results[kind]["baseline"])
        this = statistics.median(r["rate"] for r in results[kind]["this"])
        first_b, first_t = results[kind]["baseline"][0], results[kind]["this"][0]
        same = ""
        if "outcomes" in first_b:
            agree = sum(a == b for a, b in zip(first_b["outcomes"], first_t["outcomes"], strict=True))
            drift = _path_drift_m(first_b["paths"], first_t["paths"])
            same = f"{agree}/{len(first_b['outcomes'])} outcomes, paths within {drift:.2g} m"
            if "start_up_s" in first_b:
                same += f"; pool start-up {first_b['start_up_s']:.1f} -> {first_t['start_up_s']:.1f} s"
        elif "data_sha256" in first_b:
            same = "identical grids" if first_b["data_sha256"] == first_t["data_sha256"] else "grids differ"
            e2e_b = statistics.median(r["end_to_end_rate"] for r in results[kind]["baseline"])
            e2e_t = statistics.median(r["end_to_end_rate"] for r in results[kind]["this"])
            same += f"; end to end with start-up {e2e_b:.1f} -> {e2e_t:.1f} samples/s"
        unit = first_b["unit"]
        print(f"{kind:<9}{unit:<20}{base:>10.1f}{this:>10.1f}{this / base:>7.2f}x  {same}")
        summary["rows"][kind] = {
            "unit": unit,
            "baseline": base,
            "this": this,
            "ratio": this / base,
            "same": same,
        }
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
