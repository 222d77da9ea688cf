"""Timing of a CVAE training step (architecture #4, batch 64) with glibc's default malloc and with
``training.heap.retain_freed_memory``, and of the per-epoch validation.

Usage:
    .venv/bin/python benchmarks/bench_cvae_train.py [--rounds 5] [--steps 3] [--threads 2] [--val-grids 256]
        [--json out.json]

The setting is process-wide and cannot be undone to glibc's start-up state, so each measurement is a child
process: one warm-up step (oneDNN picks its kernels per shape), then ``--steps`` timed steps of the training
loop's own step on one batch of synthetic grids, and, if asked, one timed validation (``evaluate``: the
posterior-mean loss, the voxel metrics and the object recall) on ``--val-grids`` grids. Rounds alternate the
two kinds of child, so that a change in the machine's load falls on both alike; the report gives each kind's
median and the ratio of the medians, with the children's system CPU time (page faults are system time) and
peak memory.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time


def _child(args: argparse.Namespace) -> None:
    import torch

    from training.cvae.model import Cvae
    from training.cvae.train import ArrayDataset, TrainConfig, evaluate, synthetic_grids, train_step
    from training.heap import retain_freed_memory

    applied = retain_freed_memory() if args.retain else False
    torch.set_num_threads(args.threads)
    config = TrainConfig(batch_size=64, seed=0)
    torch.manual_seed(config.seed)
    model = Cvae(config.model).to(memory_format=torch.channels_last_3d)  # type: ignore[call-overload]
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    grids, _ = synthetic_grids(config.batch_size, seed=1)
    x = (
        torch.from_numpy(grids)
        .unsqueeze(1)
        .to(torch.float32)
        .contiguous(memory_format=torch.channels_last_3d)
    )
    noise = torch.Generator().manual_seed(0)

    def step() -> None:
        train_step(model, optimizer, x, noise, config)

    step()
    t0 = time.perf_counter()
    sys0 = resource.getrusage(resource.RUSAGE_SELF).ru_stime
    for _ in range(args.steps):
        step()
    ms_per_grid = 1e3 * (time.perf_counter() - t0) / (args.steps * config.batch_size)
    sys_s_per_step = (resource.getrusage(resource.RUSAGE_SELF).ru_stime - sys0) / args.steps
    val_ms = None
    if args.val_grids > 0:
        val = ArrayDataset(*synthetic_grids(args.val_grids, seed=2))
        t0 = time.perf_counter()
        evaluate(model, val, batch_size=64, channels_last=True)
        val_ms = 1e3 * (time.perf_counter() - t0) / args.val_grids
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"applied": applied, "train_ms_per_grid": ms_per_grid, "sys_s_per_step": sys_s_per_step,
                      "val_ms_per_grid": val_ms, "peak_rss_mib": peak_mib}))  # fmt: skip


def main() -> None:
    """Runs the benchmark and prints (optionally writes) the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per child")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--val-grids", type=int, default=256, help="grids of the timed validation (0: none)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--retain", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args)
        return

    common = ["--steps", str(args.steps), "--threads", str(args.threads), "--val-grids", str(args.val_grids)]
    kinds = {"glibc default": [], "retain_freed_memory": ["--retain"]}
    runs: dict[str, list[dict[str, float]]] = {k: [] for k in kinds}
    for r in range(args.rounds):
        for kind, extra in kinds.items():
            cmd = [sys.executable, __file__, "--child", *common, *extra]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            runs[kind].append(json.loads(out.strip().splitlines()[-1]))
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(
            f"{k} {runs[k][-1]['train_ms_per_grid']:.2f} ms/grid" for k in kinds), flush=True)  # fmt: skip

    def med(kind: str, key: str) -> float:
        return statistics.median(float(run[key]) for run in runs[kind])

    base, new = "glibc default", "retain_freed_memory"
    print(f"\nCVAE arch4 training step, batch 64, {args.threads} threads; medians of {args.rounds} children "
          f"x {args.steps} steps")  # fmt: skip
    for kind in kinds:
        line = (f"  {kind:20s} {med(kind, 'train_ms_per_grid'):6.2f} ms/grid "
                f"(-> {med(kind, 'train_ms_per_grid') * 100:5.0f} s per 100 000-grid epoch), "
                f"system CPU {med(kind, 'sys_s_per_step'):5.2f} s/step, peak RSS {med(kind, 'peak_rss_mib'):5.0f} MiB")  # fmt: skip
        if args.val_grids > 0:
            line += f", validation {med(kind, 'val_ms_per_grid'):5.2f} ms/grid"
        print(line)
    ratio = med(base, "train_ms_per_grid") / med(new, "train_ms_per_grid")
    print(f"  training speed-up x{ratio:.2f}", end="")
    if args.val_grids > 0:
        print(f", validation speed-up x{med(base, 'val_ms_per_grid') / med(new, 'val_ms_per_grid'):.2f}")
    else:
        print()
    if args.json:
        result = {
            "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
            "threads": args.threads,
            "rounds": args.rounds,
            "steps_per_child": args.steps,
            "runs": runs,
            "training_speedup": ratio,
        }
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
