"""Benchmark: the in-process simulator's real-time factor, with and without the LiDAR, on one core.

Flies the same hover for the same sim time in one run: physics + control only; with the 10 Hz OS1-64 cast by
each ray caster (``mj_multiRay``, the reference, and the analytic caster of ``sim_bridge.raycast``); with ray
casting and Ouster packet building. The variants are interleaved repeat by repeat, so the ratios do not depend
on how fast or loaded the machine is. Pinned to one CPU core.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field

from configflags import add_config_flags, config_from_args, flag
from sim_bridge.lidar import LidarConfig
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.worlds import WORLD_KINDS


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run.

    Attributes:
        world: world kind flown.
        seed: world seed.
        sim_seconds: simulated seconds per variant and repeat.
        repeats: repeats of every variant (the table shows medians).
        cpu: core to pin to (-1: no pinning).
    """

    world: str = field(
        default="room",
        metadata=flag(choices=sorted(WORLD_KINDS), metavar="{" + ",".join(sorted(WORLD_KINDS)) + "}"),
    )
    seed: int = 1_100_000
    sim_seconds: float = 10.0
    repeats: int = 3
    cpu: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sim_seconds) and self.sim_seconds > 0):
            raise ValueError(f"sim_seconds must be a positive number, got {self.sim_seconds}")
        if self.repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {self.repeats}")


def _realtime_factor(cfg: SimConfig, world: str, seed: int, sim_seconds: float) -> float:
    sim = Simulator(cfg)
    sim.reset(world, seed=seed, airborne=True)
    hover = sim.hover_setpoint()
    sim.step(hover, duration_s=0.2)  # warm-up (numba, first frame)
    start = time.perf_counter()
    steps = round(sim_seconds / 0.02)
    for _ in range(steps):
        sim.step(hover, duration_s=0.02)
        sim.take_lidar_frames()
    wall = time.perf_counter() - start
    return steps * 0.02 / wall


def _bare_multiray_ms(world: str, seed: int, repeats: int = 20) -> float:
    """Returns the best time of one bare mj_multiRay over a whole 64 x 512 frame in this world (the floor)."""
    import mujoco
    import numpy as np

    sim = Simulator(SimConfig(lidar=LidarConfig(), emit_lidar_packets=False))
    sim.reset(world, seed=seed, airborne=True)
    m, d = sim.model, sim.data
    cfg = LidarConfig()
    alt = np.radians(cfg.altitude_angles_deg())
    az = np.linspace(0.0, 2.0 * np.pi, cfg.columns, endpoint=False)
    a, e = np.meshgrid(az, alt)
    vec = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1)
    n = cfg.beams * cfg.columns
    geomid = np.zeros(n, np.int32)
    dist = np.zeros(n)
    pnt = d.site_xpos[m.site("lidar").id].copy()
    body = m.body("quadrotor").id
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        mujoco.mj_multiRay(m, d, pnt, vec, None, 1, body, geomid, dist, None, n, cfg.max_range_m)
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-sim-bench`` (its flags: ``BenchConfig``'s fields)."""
    p = argparse.ArgumentParser(prog="latentpilot-sim-bench", description=__doc__)
    add_config_flags(p, BenchConfig)
    return p


def parse_args(argv: list[str] | None = None) -> BenchConfig:
    """Returns the benchmark's config from its command line (a bad value: one usage error, status 2)."""
    p = build_arg_parser()
    return config_from_args(p, p.parse_args(argv), BenchConfig())


def main(argv: list[str] | None = None) -> int:
    """Prints the real-time factors as a table and JSON; returns 0."""
    args = parse_args(argv)
    if args.cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})
    lidar = LidarConfig()
    variants = {
        "physics+control": SimConfig(lidar=None),
        "+ LiDAR, mj_multiRay": SimConfig(lidar=lidar, lidar_caster="mujoco"),
        "+ LiDAR, analytic": SimConfig(lidar=lidar, lidar_caster="analytic"),
        "+ LiDAR + packets, mj_multiRay": SimConfig(
            lidar=lidar, emit_lidar_packets=True, lidar_caster="mujoco"
        ),
        "+ LiDAR + packets, analytic": SimConfig(
            lidar=lidar, emit_lidar_packets=True, lidar_caster="analytic"
        ),
    }
    runs: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name, cfg in variants.items():
            runs[name].append(_realtime_factor(cfg, args.world, args.seed, args.sim_seconds))
    results = {name: statistics.median(values) for name, values in runs.items()}
    base = results["physics+control"]
    bare_ms = _bare_multiray_ms(args.world, args.seed)
    print(
        f"world={args.world} seed={args.seed} sim_seconds={args.sim_seconds} repeats={args.repeats} "
        f"(median), one core"
    )
    print(f"{'variant':<32}{'real-time factor':>18}{'vs physics only':>18}{'LiDAR ms/frame':>16}")
    lidar_ms: dict[str, float] = {}
    for name, rtf in results.items():
        # Wall time per sim second minus physics's, over the 10 frames of that second.
        extra = (
            "" if name == "physics+control" else f"{(1.0 / rtf - 1.0 / base) * 1e3 / lidar.rate_hz:>16.2f}"
        )
        if extra:
            lidar_ms[name] = (1.0 / rtf - 1.0 / base) * 1e3 / lidar.rate_hz
        print(f"{name:<32}{rtf:>17.1f}x{rtf / base:>17.2f}{extra}")
    print(
        f"bare mj_multiRay, one 64x512 frame: {bare_ms:.2f} ms -> at 10 Hz the LiDAR alone caps one core at "
        f"{1000.0 / (10 * bare_ms):.1f}x real time"
    )
    print(
        json.dumps(
            {
                "world": args.world,
                "realtime_factor": results,
                "lidar_ms_per_frame": lidar_ms,
                "bare_multiray_ms": bare_ms,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
