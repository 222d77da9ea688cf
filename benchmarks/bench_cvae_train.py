"""Timing of a CVAE training step per architecture, side by side, and of the per-epoch validation.

Usage:
    .venv/bin/python benchmarks/bench_cvae_train.py [--archs arch4,fold2d,fold2d_collision] [--rounds 5]
        [--steps 3] [--threads 2] [--val-grids 256] [--json out.json]
    .venv/bin/python benchmarks/bench_cvae_train.py --heap [--rounds 5]   # glibc malloc vs retained memory

Each measurement is a child process: one warm-up step (oneDNN picks its kernels per shape), then ``--steps``
timed steps of the training loop's own ``train_step`` (the loss of the recipe that trains the architecture:
thesis 60/40 weights for arch4 and fold2d, near weights and the inflated second head for fold2d_collision) on
one batch of 64 synthetic grids, and, if asked, one timed validation (``evaluate``: the posterior-mean loss,
the voxel metrics and the object recall) on ``--val-grids`` grids. Rounds alternate the kinds of child, so
that a change in the machine's load falls on all alike; the report gives each kind's median and its ratio to
the first kind's median, with the children's system CPU time (page faults are system time) and peak memory.

``--heap`` compares, for arch4, glibc's default malloc with ``training.heap.retain_freed_memory`` (the
setting is process-wide and cannot be undone, hence the child processes); every other run retains.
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

    from training.cvae.model import Cvae, CvaeConfig
    from training.cvae.train import ArrayDataset, TrainConfig, evaluate, synthetic_grids, train_step
    from training.heap import retain_freed_memory

    applied = retain_freed_memory() if args.retain else False
    torch.set_num_threads(args.threads)
    model_config = CvaeConfig.preset(args.arch)
    near_gain = 2.0 if model_config.outputs == 2 else 0.0
    config = TrainConfig(model=model_config, batch_size=64, seed=0, near_gain=near_gain)
    torch.manual_seed(config.seed)
    model = Cvae(config.model)
    channels_last = model_config.kind == "conv3d"  # what train() does
    if channels_last:
        model = model.to(memory_format=torch.channels_last_3d)  # type: ignore[call-overload]
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    grids, _ = synthetic_grids(config.batch_size, seed=1)
    x = torch.from_numpy(grids).unsqueeze(1).to(torch.float32)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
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
        evaluate(model, val, batch_size=64, channels_last=channels_last, inflation_m=config.inflation_m)
        val_ms = 1e3 * (time.perf_counter() - t0) / args.val_grids
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"applied": applied, "train_ms_per_grid": ms_per_grid, "sys_s_per_step": sys_s_per_step,
                      "val_ms_per_grid": val_ms, "peak_rss_mib": peak_mib,
                      "parameters": sum(p.numel() for p in model.parameters())}))  # fmt: skip


def main() -> None:
    """Runs the benchmark and prints (optionally writes) the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--archs", default="arch4,fold2d,fold2d_collision", help="comma-separated CVAE presets")
    ap.add_argument("--heap", action="store_true", help="arch4 with glibc's malloc against retained memory")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per child")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--val-grids", type=int, default=256, help="grids of the timed validation (0: none)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--retain", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--arch", default="arch4", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args)
        return

    common = ["--steps", str(args.steps), "--threads", str(args.threads), "--val-grids", str(args.val_grids)]
    if args.heap:
        kinds = {
            "arch4, glibc default": ["--arch", "arch4"],
            "arch4, retained": ["--arch", "arch4", "--retain"],
        }
    else:
        kinds = {name: ["--arch", name, "--retain"] for name in args.archs.split(",")}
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

    first = next(iter(kinds))
    print(f"\nCVAE training step, batch 64, {args.threads} threads; medians of {args.rounds} children "
          f"x {args.steps} steps; ratio = {first} / this")  # fmt: skip
    for kind in kinds:
        line = (f"  {kind:22s} {med(kind, 'train_ms_per_grid'):6.2f} ms/grid "
                f"(-> {med(kind, 'train_ms_per_grid') * 100:5.0f} s per 100 000-grid epoch, "
                f"x{med(first, 'train_ms_per_grid') / med(kind, 'train_ms_per_grid'):.2f}), "
                f"{int(med(kind, 'parameters')):8d} parameters, system CPU {med(kind, 'sys_s_per_step'):5.2f} s/step, "
                f"peak RSS {med(kind, 'peak_rss_mib'):5.0f} MiB")  # fmt: skip
        if args.val_grids > 0:
            line += f", validation {med(kind, 'val_ms_per_grid'):5.2f} ms/grid"
        print(line)
    if args.json:
        result = {
            "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
            "threads": args.threads,
            "rounds": args.rounds,
            "steps_per_child": args.steps,
            "runs": runs,
            "ratios": {k: med(first, "train_ms_per_grid") / med(k, "train_ms_per_grid") for k in kinds},
        }
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
