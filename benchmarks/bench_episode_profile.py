"""Where the wall clock of an in-process episode goes: each stage's share, for each LiDAR caster.

Usage:
    .venv/bin/python benchmarks/bench_episode_profile.py [--episodes 4] [--mode student|dagger]
        [--casters mujoco,analytic] [--cpu 0] [--json out.json]

Flies ``--episodes`` validation-layout room episodes with the shipped encoder and agent, as the evaluation
flies them (``student``: guard and recovery on, no expert beside them) or as DAgger labels them (``dagger``:
the expert beside the student, beta 0.5), once per caster on the same episodes and seeds, pinned to one core.
Stages are timed by wrapping the functions that do them (``mujoco.mj_step``, the LiDAR's ``advance``) and
from the per-scan and per-tick times the episode record already carries (TSDF, encoder, agent, expert):

    physics      MuJoCo's mj_step at 1 kHz
    px4 mimic    the rest of the simulator step: rate loop at 1 kHz, commander, attitude/position loops,
                 estimator at 250 Hz, drag, contacts
    lidar        ray casting and frame assembly (10 Hz, 32 packets a frame)
    tsdf         recentre + integrate + binarise (``PilotCore.integrate_scan``)
    encoder      the ONNX encoder, once a scan
    agent        observation + guard + recovery + ONNX agent + accel -> attitude, once a tick
    expert       the privileged expert's route tracking and replanning (dagger mode only)
    rest         everything else: the rollout loop, records, Python glue

Every episode must end the same way with both casters (printed). The wrapping costs about a microsecond per
mj_step call, inside "physics".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from onboard.policy import load_models
from sim_bridge.lidar import CasterName, SimulatedOusterLidar
from sim_bridge.simulator import Simulator
from sim_bridge.worlds import make_world, seeds_for
from training.agent.rollout import EpisodeRecord, EpisodeSpec, RolloutConfig, RolloutEngine, sample_episode

STAGES = ("physics", "px4 mimic", "lidar", "tsdf", "encoder", "agent", "expert", "rest")
_ROOT = Path(__file__).resolve().parents[1]


@dataclass
class StageTimes:
    """Seconds spent per stage over a set of episodes, and what they flew."""

    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    wall_s: float = 0.0
    sim_s: float = 0.0
    ticks: int = 0
    outcomes: list[str] = field(default_factory=list)

    def shares(self) -> dict[str, float]:
        """Each stage's fraction of the wall clock."""
        return {k: v / self.wall_s for k, v in self.seconds.items()} if self.wall_s > 0 else {}


@contextmanager
def _timed(owner: Any, name: str, sink: list[float]) -> Iterator[None]:
    """Replaces ``owner.name`` by a wrapper that adds each call's duration to ``sink[0]``."""
    original = getattr(owner, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            sink[0] += time.perf_counter() - t0

    setattr(owner, name, wrapper)
    try:
        yield
    finally:
        setattr(owner, name, original)


def room_episodes(count: int, split: str = "val") -> list[EpisodeSpec]:
    """``count`` room episodes, one per layout of ``split``, each a pure function of its index."""
    return [
        sample_episode(make_world("room", seed), np.random.default_rng([7, i]))
        for i, seed in enumerate(seeds_for(split, count))
    ]


def profile_episodes(
    specs: Sequence[EpisodeSpec],
    encoder: Path,
    agent: Path,
    caster: CasterName = "auto",
    mode: str = "student",
    rollout: RolloutConfig | None = None,
) -> StageTimes:
    """Flies the episodes in one engine and returns the time per stage.

    Args:
        specs: the episodes.
        encoder: encoder ONNX file.
        agent: agent ONNX file.
        caster: the LiDAR caster.
        mode: "student" (``fly_student``, as evaluated) or "dagger" (``fly`` with beta 0.5, expert alongside).
        rollout: the episode rules (default: the evaluation's, guard and recovery on).
    """
    if mode not in ("student", "dagger"):
        raise ValueError(f"mode must be 'student' or 'dagger', got {mode!r}")
    base = RolloutEngine(rollout or RolloutConfig())
    engine = RolloutEngine(base.config, sim_config=replace(base.sim_config, lidar_caster=caster))
    policy = load_models(encoder, agent)
    out = StageTimes()
    step_s, physics_s, lidar_s = [0.0], [0.0], [0.0]
    records: list[EpisodeRecord] = []
    with (
        _timed(Simulator, "step", step_s),
        _timed(mujoco, "mj_step", physics_s),
        _timed(SimulatedOusterLidar, "advance", lidar_s),
    ):
        t0 = time.perf_counter()
        for spec in specs:
            if mode == "student":
                records.append(engine.fly_student(policy, spec))
            else:
                records.append(engine.fly(policy, spec, 0.5))
        out.wall_s = time.perf_counter() - t0
    out.seconds["physics"] = physics_s[0]
    out.seconds["lidar"] = lidar_s[0]
    out.seconds["px4 mimic"] = step_s[0] - physics_s[0] - lidar_s[0]
    out.seconds["tsdf"] = sum(sum(r.tsdf_s) for r in records)
    out.seconds["encoder"] = sum(sum(r.encode_s) for r in records)
    out.seconds["agent"] = sum(sum(r.agent_s) for r in records)
    out.seconds["expert"] = sum(sum(r.expert_tick_s) for r in records)
    out.seconds["rest"] = out.wall_s - sum(v for k, v in out.seconds.items() if k != "rest")
    out.sim_s = sum(r.time_s for r in records)
    out.ticks = sum(r.ticks for r in records)
    out.outcomes = [r.outcome for r in records]
    return out


def print_table(results: dict[str, StageTimes], write: Callable[[str], object] = print) -> None:
    """Prints ms per sim second and share of the wall clock for each stage and caster."""
    names = list(results)
    head = f"{'stage':<11}" + "".join(f"{n + ' ms/sim-s':>22}{'share':>8}" for n in names)
    write(head)
    for stage in STAGES:
        row = f"{stage:<11}"
        for n in names:
            r = results[n]
            row += f"{1e3 * r.seconds[stage] / max(r.sim_s, 1e-9):>22.2f}{100 * r.shares()[stage]:>7.1f}%"
        write(row)
    row = f"{'total':<11}"
    for n in names:
        r = results[n]
        row += f"{1e3 * r.wall_s / max(r.sim_s, 1e-9):>22.2f}{'':>8}"
    write(row)
    for n in names:
        r = results[n]
        write(
            f"{n}: {len(r.outcomes)} episodes, {r.sim_s:.1f} sim-s in {r.wall_s:.2f} s wall: {r.sim_s / r.wall_s:.1f}x real time"
        )


def main(argv: list[str] | None = None) -> int:
    """Runs the profile; returns 0, or 1 when the casters flew the episodes to different outcomes."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--mode", choices=("student", "dagger"), default="student")
    ap.add_argument("--casters", default="mujoco,analytic", help="comma-separated: mujoco, analytic, auto")
    ap.add_argument("--max-time-s", type=float, default=None, help="cap each episode's sim time (s)")
    ap.add_argument("--encoder", type=Path, default=_ROOT / "onboard/models/encoder.onnx")
    ap.add_argument("--agent", type=Path, default=_ROOT / "onboard/models/agent.onnx")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: no pinning)")
    ap.add_argument("--json", help="write the result here")
    args = ap.parse_args(argv)
    if args.cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})
    specs = room_episodes(args.episodes)
    rollout = RolloutConfig(max_time_s=args.max_time_s)
    # A first short flight compiles and loads everything, so neither caster's figures carry a start-up cost.
    profile_episodes(
        specs[:1], args.encoder, args.agent, "analytic", args.mode, replace(rollout, max_time_s=0.5)
    )
    results: dict[str, StageTimes] = {}
    for caster in args.casters.split(","):
        results[caster] = profile_episodes(specs, args.encoder, args.agent, caster, args.mode, rollout)
    print(f"{args.episodes} val room episodes, mode {args.mode}, one core")
    print_table(results)
    outcomes = {tuple(r.outcomes) for r in results.values()}
    same = len(outcomes) == 1
    print(f"same outcomes with every caster: {same} ({next(iter(results.values())).outcomes})")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    n: {"seconds": r.seconds, "wall_s": r.wall_s, "sim_s": r.sim_s, "outcomes": r.outcomes}
                    for n, r in results.items()
                },
                indent=2,
            )
        )
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
