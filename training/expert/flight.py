"""Closed-loop expert flights in the in-process simulator, and the label-consistency measures.

A flight runs the expert on the true state at a fixed control rate (default 50 Hz, DESIGN.md), converts its
acceleration with the flying `onboard.control.accel_to_attitude` and submits the attitude setpoint to
`sim_bridge.Simulator`, exactly as the agent's commands are. An episode ends at the goal (within
``goal_radius_m``, thesis 4.5.4), at the first collision, or at the timeout (3 s per metre of spawn-goal
distance).

Label consistency (the thesis 4.6.1 problem, measured):

* ``flip_fraction``: the fraction of consecutive labels whose horizontal directions differ by more than
  90 deg (labels with under 0.1 m/s^2 of horizontal acceleration have no direction and are skipped);
* ``mean_angle_change_deg``: the mean of those angular changes;
* ``side_switch_fraction``: for each obstacle that blocks the spawn-goal line, the side of that line its
  route passes it on (left/right of the spawn -> goal direction), compared between consecutive labels: the
  fraction of consecutive pairs, with both sides defined, where it differs.

`label_along_line` labels the states a memoryless agent that averages left and right labels would visit: a
straight flight from the spawn towards the goal at cruise speed, stopped before the blocking obstacle.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import numpy.typing as npt

from onboard.control.accel_to_attitude import AttitudeParams, accel_to_attitude
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.state import AttitudeSetpoint
from sim_bridge.worlds import Solid, World, make_world, seeds_for
from training.console import line_buffered_stdout
from training.expert.expert import Expert, ExpertCommand, ExpertConfig
from training.rates import CONTROL_RATE_HZ

FloatArray = npt.NDArray[np.float64]

_MIN_HORIZONTAL_M_S2 = 0.1


# ---------------------------------------------------------------------------------------------- metrics


def horizontal_angle_changes_deg(accels_enu_m_s2: npt.ArrayLike) -> FloatArray:
    """Returns the angle (deg) between the horizontal directions of consecutive accelerations.

    Pairs where either label has less than 0.1 m/s^2 of horizontal acceleration are left out.

    Args:
        accels_enu_m_s2: (T, 3) accelerations in order.

    Returns:
        (M,) angles in [0, 180], M <= T - 1.
    """
    a = np.asarray(accels_enu_m_s2, dtype=np.float64).reshape(-1, 3)[:, :2]
    if len(a) < 2:
        return np.zeros(0)
    norm = np.linalg.norm(a, axis=1)
    ok = (norm[:-1] >= _MIN_HORIZONTAL_M_S2) & (norm[1:] >= _MIN_HORIZONTAL_M_S2)
    u = a / np.maximum(norm, 1e-12)[:, None]
    cos = np.clip(np.einsum("ij,ij->i", u[:-1], u[1:]), -1.0, 1.0)
    return np.degrees(np.arccos(cos[ok]))


def blocking_obstacles(
    world: World, spawn_enu_m: FloatArray, goal_enu_m: FloatArray, margin_m: float = 0.2
) -> list[Solid]:
    """Returns the obstacles that come within margin_m of the straight spawn-goal segment."""
    pts = np.linspace(spawn_enu_m, goal_enu_m, 200)
    return [o for o in world.obstacles if float(o.signed_distance(pts).min()) < margin_m]


def route_side(
    route_enu_m: npt.ArrayLike, obstacle: Solid, spawn_enu_m: FloatArray, goal_enu_m: FloatArray
) -> int:
    """Returns on which side of the spawn -> goal direction a route passes an obstacle.

    The route is followed to where its along-track coordinate (along spawn -> goal) reaches the obstacle
    centre's; the sign of its cross-track offset from the centre there is the side: +1 left, -1 right.

    Args:
        route_enu_m: (K, 3) route.
        obstacle: The obstacle.
        spawn_enu_m: Episode spawn (defines the reference direction with the goal).
        goal_enu_m: Episode goal.

    Returns:
        +1, -1, or 0 when the route does not reach the obstacle's along-track coordinate (already passed).
    """
    route = np.asarray(route_enu_m, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(goal_enu_m[:2] - spawn_enu_m[:2], dtype=np.float64)
    d /= max(float(np.linalg.norm(d)), 1e-12)
    n = np.array([-d[1], d[0]])
    c = np.asarray(obstacle.center_enu_m[:2])
    rel = route[:, :2] - c
    along = rel @ d
    cross = rel @ n
    for i in range(len(route) - 1):
        a0, a1 = along[i], along[i + 1]
        if (a0 <= 0.0 <= a1) or (a1 <= 0.0 <= a0):
            t = 0.0 if a1 == a0 else a0 / (a0 - a1)
            offset = cross[i] + t * (cross[i + 1] - cross[i])
            return 1 if offset > 0.0 else -1
    return 0


@dataclass(frozen=True)
class Consistency:
    """Label consistency over one sequence of labels (see the module docstring)."""

    labels: int
    flip_fraction: float
    mean_angle_change_deg: float
    side_switch_fraction: float
    side_pairs: int


def label_consistency(
    commands: Sequence[ExpertCommand],
    obstacles: Sequence[Solid],
    spawn_enu_m: FloatArray,
    goal_enu_m: FloatArray,
) -> Consistency:
    """Measures flips and side switches over a sequence of expert commands (valid ones only)."""
    valid = [c for c in commands if c.valid]
    angles = horizontal_angle_changes_deg(np.array([c.accel_enu_m_s2 for c in valid]).reshape(-1, 3))
    switches = pairs = 0
    for obstacle in obstacles:
        sides = [route_side(c.route_enu_m, obstacle, spawn_enu_m, goal_enu_m) for c in valid]
        for s0, s1 in itertools.pairwise(sides):
            if s0 and s1:
                pairs += 1
                switches += s0 != s1
    return Consistency(
        labels=len(valid),
        flip_fraction=float(np.mean(angles > 90.0)) if len(angles) else 0.0,
        mean_angle_change_deg=float(np.mean(angles)) if len(angles) else 0.0,
        side_switch_fraction=switches / pairs if pairs else 0.0,
        side_pairs=pairs,
    )


def label_along_line(
    expert: Expert,
    spawn_enu_m: FloatArray,
    goal_enu_m: FloatArray,
    speed_m_s: float = 1.5,
    rate_hz: float = 10.0,
    stop_clearance_m: float = 0.6,
    max_labels: int = 60,
) -> list[ExpertCommand]:
    """Labels the states of a straight flight from spawn towards goal, in order, replanning at each.

    The flight moves at ``speed_m_s`` along the spawn-goal line and stops where its clearance falls below
    ``stop_clearance_m`` (in front of the blocking obstacle), within 1 m of the goal, or after max_labels.

    Args:
        expert: The expert, reset to this goal; each state is labelled with `Expert.label`.
        spawn_enu_m: Start of the line.
        goal_enu_m: End of the line.
        speed_m_s: Speed of the labelled states (their velocity, along the line).
        rate_hz: Label rate.
        stop_clearance_m: Clearance at which the straight flight stops.
        max_labels: Most labels.

    Returns:
        The commands, one per state.
    """
    spawn = np.asarray(spawn_enu_m, dtype=np.float64)
    goal = np.asarray(goal_enu_m, dtype=np.float64)
    length = float(np.linalg.norm(goal - spawn))
    u = (goal - spawn) / length
    velocity = speed_m_s * u
    out: list[ExpertCommand] = []
    for k in range(max_labels):
        s = k * speed_m_s / rate_hz
        if s > length - 1.0:
            break
        p = spawn + s * u
        if float(expert.checker.clearance_m(p[None])[0]) < stop_clearance_m:
            break
        out.append(expert.label(p, velocity))
    return out


# ----------------------------------------------------------------------------------------- flights


@dataclass
class FlightResult:
    """Outcome of one closed-loop expert flight.

    Attributes:
        outcome: "goal", "collision", "timeout" or "no_path" (the expert never found a route).
        time_s: Sim time flown.
        timeout_s: The episode's time limit.
        distance_m: Spawn-goal distance.
        final_goal_distance_m: Distance to the goal at the end.
        min_clearance_m: Smallest clearance of the vehicle centre over the flight.
        collisions: Names of the geoms hit.
        plans: Fresh RRG plans made.
        replans: Replanning decisions (fresh plans plus kept routes).
        invalid_ticks: Ticks where the expert had no route (braking).
        planning_times_s: Wall-clock time of each fresh plan.
        consistency: Label consistency over the flight's replanning ticks (one label per replan).
        tick_consistency: Label consistency over every control tick (the labels a closed-loop DAgger
            iteration records, 50 Hz).
        positions_enu_m: (T, 3) positions at each control tick.
    """

    outcome: str
    time_s: float
    timeout_s: float
    distance_m: float
    final_goal_distance_m: float
    min_clearance_m: float
    collisions: list[str]
    plans: int
    replans: int
    invalid_ticks: int
    planning_times_s: list[float]
    consistency: Consistency
    tick_consistency: Consistency
    positions_enu_m: FloatArray = field(repr=False)


def fly_expert(
    world: World,
    spawn_enu_m: npt.ArrayLike,
    goal_enu_m: npt.ArrayLike,
    config: ExpertConfig | None = None,
    seed: int = 0,
    control_rate_hz: float = CONTROL_RATE_HZ,
    goal_radius_m: float = 1.0,
    timeout_s_per_m: float = 3.0,
    sim: Simulator | None = None,
) -> FlightResult:
    """Flies the expert from spawn to goal in the in-process simulator (no LiDAR).

    Args:
        world: The world.
        spawn_enu_m: (3,) spawn (airborne, hovering).
        goal_enu_m: (3,) goal.
        config: Expert parameters.
        seed: Seeds the simulator and the planner.
        control_rate_hz: Control tick rate.
        goal_radius_m: Goal reached within this distance (thesis 4.5.4: 1 m).
        timeout_s_per_m: Time limit per metre of spawn-goal distance (thesis 4.5.4: 3 s).
        sim: A simulator to reuse (must have been built without a LiDAR for speed); a new one otherwise.

    Returns:
        The flight's outcome and statistics.
    """
    spawn = np.asarray(spawn_enu_m, dtype=np.float64).reshape(3)
    goal = np.asarray(goal_enu_m, dtype=np.float64).reshape(3)
    sim = sim or Simulator(SimConfig(lidar=None))
    sim.reset(
        world, seed=seed, spawn_enu_m=(float(spawn[0]), float(spawn[1]), float(spawn[2])), airborne=True
    )
    params = AttitudeParams(hover_thrust_norm=float(sim.params["MPC_THR_HOVER"]))
    expert = Expert(world, goal, config, np.random.default_rng(seed))
    distance_m = float(np.linalg.norm(goal - spawn))
    timeout_s = timeout_s_per_m * distance_m
    dt = 1.0 / control_rate_hz
    yaw_enu_rad = 0.0  # reset() spawns at yaw 0; the heading is held (onboard YawMode.HOLD)
    t0 = sim.time_s
    positions: list[FloatArray] = []
    replan_cmds: list[ExpertCommand] = []
    tick_cmds: list[ExpertCommand] = []
    replans = invalid = 0
    min_clearance = math.inf
    outcome = "timeout"
    while True:
        state = sim.true_state
        p, v = state.position_enu_m, state.velocity_enu_m_s
        positions.append(p.copy())
        min_clearance = min(min_clearance, float(world.signed_distance(p)[0]))
        if sim.collisions:
            outcome = "collision"
            break
        if float(np.linalg.norm(goal - p)) <= goal_radius_m:
            outcome = "goal"
            break
        if sim.time_s - t0 >= timeout_s:
            break
        cmd = expert.act(p, v, sim.time_s - t0)
        tick_cmds.append(cmd)
        if cmd.replanned:
            replans += 1
            replan_cmds.append(cmd)
        if not cmd.valid:
            invalid += 1
        att = accel_to_attitude(cmd.accel_enu_m_s2, yaw_enu_rad, params)
        sim.step(AttitudeSetpoint(att.quat_enu_flu, att.thrust_norm), duration_s=dt)
    # A flight that timed out without ever having a route (all() of no plans is True) never had a path.
    if outcome == "timeout" and all(not r.success for r in expert.plans):
        outcome = "no_path"
    obstacles = blocking_obstacles(world, spawn, goal)
    return FlightResult(
        outcome=outcome,
        time_s=sim.time_s - t0,
        timeout_s=timeout_s,
        distance_m=distance_m,
        final_goal_distance_m=float(np.linalg.norm(goal - sim.true_state.position_enu_m)),
        min_clearance_m=min_clearance,
        collisions=[c.geom_name for c in sim.collisions],
        plans=len(expert.plans),
        replans=replans,
        invalid_ticks=invalid,
        planning_times_s=list(expert.planning_times_s),
        consistency=label_consistency(replan_cmds, obstacles, spawn, goal),
        tick_consistency=label_consistency(tick_cmds, obstacles, spawn, goal),
        positions_enu_m=np.asarray(positions),
    )


# ------------------------------------------------------------------------------------------ report


def _blocked_pairs(world: World, rng: np.random.Generator, n: int) -> list[tuple[FloatArray, FloatArray]]:
    """Draws n spawn-goal pairs (thesis 4.5.2 constraints) whose straight line an obstacle blocks."""
    out: list[tuple[FloatArray, FloatArray]] = []
    for _ in range(200 * n):
        spawn, goal = world.sample_spawn_goal(rng)
        if world.segment_blocked_by_obstacle(spawn, goal):
            out.append((spawn, goal))
            if len(out) == n:
                break
    return out


def evaluate(layouts: int, pairs_per_layout: int, split: str, seed: int) -> dict[str, object]:
    """Runs the consistency and closed-loop experiments on room layouts; returns a JSON-able report."""
    report: dict[str, object] = {"split": split, "layouts": layouts, "pairs_per_layout": pairs_per_layout}
    sim = Simulator(SimConfig(lidar=None))
    for commit in (False, True):
        config = ExpertConfig(commit=commit)
        line: list[Consistency] = []
        flights: list[FlightResult] = []
        label_times: list[float] = []
        for k, world_seed in enumerate(seeds_for(split, layouts)):
            world = make_world("room", world_seed)
            rng = np.random.default_rng([seed, k])
            for j, (spawn, goal) in enumerate(_blocked_pairs(world, rng, pairs_per_layout)):
                expert = Expert(world, goal, config, np.random.default_rng([seed, k, j]))
                cmds = label_along_line(expert, spawn, goal)
                line.append(label_consistency(cmds, blocking_obstacles(world, spawn, goal), spawn, goal))
                label_times += expert.planning_times_s
                flights.append(fly_expert(world, spawn, goal, config, seed=seed + 1000 * k + j, sim=sim))
        plan_times = [t for f in flights for t in f.planning_times_s]
        n = len(flights)
        outcomes = {
            o: sum(f.outcome == o for f in flights) for o in ("goal", "collision", "timeout", "no_path")
        }
        report["commit" if commit else "no_commit"] = {
            "along_line_labels": {
                "episodes": len(line),
                "labels": sum(c.labels for c in line),
                "flip_fraction_gt90": _weighted(line, "flip_fraction"),
                "mean_angle_change_deg": _weighted(line, "mean_angle_change_deg"),
                "side_switch_fraction": _pair_weighted(line),
                "planning_time_ms": _stats(label_times),
            },
            "closed_loop": {
                "episodes": n,
                "outcomes": outcomes,
                "success_rate": outcomes["goal"] / n if n else 0.0,
                "collision_rate": outcomes["collision"] / n if n else 0.0,
                "min_clearance_m": min((f.min_clearance_m for f in flights), default=math.nan),
                "mean_time_over_timeout": float(np.mean([f.time_s / f.timeout_s for f in flights]))
                if n
                else 0.0,
                "flip_fraction_gt90_at_replans": _weighted([f.consistency for f in flights], "flip_fraction"),
                "flip_fraction_gt90_per_tick": _weighted(
                    [f.tick_consistency for f in flights], "flip_fraction"
                ),
                "mean_angle_change_deg_per_tick": _weighted(
                    [f.tick_consistency for f in flights], "mean_angle_change_deg"
                ),
                "side_switch_fraction_at_replans": _pair_weighted([f.consistency for f in flights]),
                "plans": len(plan_times),
                "replans": sum(f.replans for f in flights),
                "planning_time_ms": _stats(plan_times),
                "failures": [
                    {k: v for k, v in asdict(f).items() if k != "positions_enu_m"}
                    for f in flights
                    if f.outcome != "goal"
                ],
            },
        }
    return report


def _weighted(items: Sequence[Consistency], name: str) -> float:
    total = sum(c.labels for c in items)
    return sum(getattr(c, name) * c.labels for c in items) / total if total else 0.0


def _pair_weighted(items: Sequence[Consistency]) -> float:
    pairs = sum(c.side_pairs for c in items)
    return sum(c.side_switch_fraction * c.side_pairs for c in items) / pairs if pairs else 0.0


def _stats(times_s: Sequence[float]) -> dict[str, float]:
    if not times_s:
        return {"n": 0, "mean": math.nan, "std": math.nan, "max": math.nan}
    t = 1e3 * np.asarray(times_s)
    return {"n": len(t), "mean": float(t.mean()), "std": float(t.std()), "max": float(t.max())}


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m training.expert.flight --layouts 10 --pairs 3 --split test``; prints JSON."""
    line_buffered_stdout()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--layouts", type=int, default=10)
    parser.add_argument("--pairs", type=int, default=3, help="blocked spawn-goal pairs per layout")
    parser.add_argument("--split", default="test", choices=["train", "val", "test"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    report = evaluate(args.layouts, args.pairs, args.split, args.seed)
    report["wall_time_s"] = time.perf_counter() - t0
    json.dump(report, sys.stdout, indent=2, default=float)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
