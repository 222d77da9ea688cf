"""The expert: bounded commands, replanning schedule, commitment around a symmetric pillar, a closed-loop flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.worlds import PILLAR_CENTER_XY_M, make_world, seeds_for
from training.expert.expert import Expert, ExpertConfig
from training.expert.flight import (
    blocking_obstacles,
    fly_expert,
    horizontal_angle_changes_deg,
    label_along_line,
    label_consistency,
    route_side,
)
from training.expert.rrg import RRGConfig

SPAWN = np.array([0.0, 0.0, 1.5])
# The pillar fixture's pillar (r 0.5 m at (0, 4)) lies exactly on the spawn-goal line: both sides are equal.
GOAL = np.array([0.0, 8.0, 1.5])


def test_angle_changes_and_sides() -> None:
    a = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 5.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    # The vertical-only label has no horizontal direction: the pairs around it are left out.
    np.testing.assert_allclose(horizontal_angle_changes_deg(a), [90.0, 90.0])
    world = make_world("pillar", 0)
    pillar = world.obstacles[0]
    west = np.array([SPAWN, [-1.5, 4.0, 1.5], GOAL])
    east = np.array([SPAWN, [1.5, 4.0, 1.5], GOAL])
    assert route_side(west, pillar, SPAWN, GOAL) == 1  # left of the +y direction
    assert route_side(east, pillar, SPAWN, GOAL) == -1
    assert route_side(np.array([[0.0, 5.0, 1.5], GOAL]), pillar, SPAWN, GOAL) == 0  # already past it


def _labels(commit: bool, seed: int) -> tuple[Expert, list]:
    world = make_world("pillar", 0)
    expert = Expert(world, GOAL, ExpertConfig(commit=commit), np.random.default_rng(seed))
    return expert, label_along_line(expert, SPAWN, GOAL)


@pytest.mark.parametrize("seed", [0, 1])
def test_uncommitted_expert_flips_sides_committed_expert_does_not(seed: int) -> None:
    world = make_world("pillar", 0)
    obstacles = blocking_obstacles(world, SPAWN, GOAL)
    assert [o.name for o in obstacles] == ["pillar"]

    free_expert, free_cmds = _labels(commit=False, seed=seed)
    free = label_consistency(free_cmds, obstacles, SPAWN, GOAL)
    assert free.labels >= 15
    # Every label replanned from scratch: a new random graph each time picks a random side.
    assert len(free_expert.plans) == len(free_cmds)
    sides = {route_side(c.route_enu_m, obstacles[0], SPAWN, GOAL) for c in free_cmds}
    assert sides == {-1, 1}
    assert free.side_switch_fraction > 0.15
    assert free.flip_fraction > 0.15

    committed_expert, committed_cmds = _labels(commit=True, seed=seed)
    committed = label_consistency(committed_cmds, obstacles, SPAWN, GOAL)
    assert committed.labels == free.labels
    assert committed.side_switch_fraction == 0.0 and committed.side_pairs >= 10
    assert committed.flip_fraction == 0.0
    assert committed.mean_angle_change_deg < 15.0
    assert all(c.valid for c in committed_cmds)
    # Most replans keep the route without planning at all (it beats the straight-line bound).
    assert len(committed_expert.plans) < len(committed_cmds) // 2


def test_commitment_lets_go_when_the_route_is_no_longer_sensible() -> None:
    world = make_world("pillar", 0)
    expert = Expert(world, GOAL, ExpertConfig(commit=True), np.random.default_rng(3))
    first = expert.label(SPAWN, np.zeros(3))
    pillar = world.obstacles[0]
    side = route_side(first.route_enu_m, pillar, SPAWN, GOAL)
    assert side in (-1, 1)
    # Put the vehicle beside the pillar on the other side (left = -x for +y travel): going back around is
    # blocked by the pillar itself, so the route is invalid and a fresh plan on this side replaces it.
    beside = np.array([PILLAR_CENTER_XY_M[0] + 1.3 * side, PILLAR_CENTER_XY_M[1], 1.5])
    second = expert.label(beside, np.zeros(3))
    assert second.valid and second.planned and not second.kept_route
    assert route_side(second.route_enu_m, pillar, SPAWN, GOAL) == -side


def test_commands_are_bounded_and_point_along_the_route() -> None:
    world = make_world("empty", 0)
    cfg = ExpertConfig()
    goal = np.array([0.0, 6.0, 1.5])
    expert = Expert(world, goal, cfg, np.random.default_rng(0))
    cmd = expert.act(SPAWN, np.zeros(3), 0.0)
    assert cmd.valid and cmd.planned and cmd.replanned
    # At rest, far from the goal: full cruise speed wanted straight ahead, i.e. k_v * v_max = 3 m/s^2 along +y.
    np.testing.assert_allclose(
        cmd.accel_enu_m_s2, [0.0, cfg.velocity_gain_per_s * cfg.v_max_m_s, 0.0], atol=1e-9
    )
    rng = np.random.default_rng(1)
    for _ in range(50):
        v = rng.normal(0.0, 3.0, size=3)
        cmd = expert.act(SPAWN + rng.normal(0.0, 0.3, size=3), v, 0.1)
        assert np.linalg.norm(cmd.accel_enu_m_s2) <= cfg.a_max_m_s2 + 1e-9
    # Hovering on the goal: nothing to do.
    at_goal = expert.act(goal, np.zeros(3), 0.2)
    np.testing.assert_allclose(at_goal.accel_enu_m_s2, 0.0, atol=1e-9)


def test_replanning_schedule() -> None:
    world = make_world("pillar", 0)
    expert = Expert(world, GOAL, ExpertConfig(replan_period_s=0.5, commit=False), np.random.default_rng(0))
    assert expert.act(SPAWN, np.zeros(3), 0.0).replanned
    assert not expert.act(SPAWN, np.zeros(3), 0.25).replanned
    assert expert.act(SPAWN, np.zeros(3), 0.5).replanned
    assert len(expert.plans) == 2
    assert len(expert.planning_times_s) == 2 and all(t > 0.0 for t in expert.planning_times_s)


def test_no_route_brakes_and_flags_the_label_invalid() -> None:
    world = make_world("wall_ahead", 0)
    cfg = ExpertConfig(rrg=RRGConfig(min_samples=30, max_samples=60))
    expert = Expert(world, np.array([0.0, 6.0, 1.5]), cfg, np.random.default_rng(0))
    v = np.array([0.3, 1.0, 0.0])
    cmd = expert.label(SPAWN, v)
    assert not cmd.valid and cmd.planned
    np.testing.assert_allclose(cmd.accel_enu_m_s2, -cfg.velocity_gain_per_s * v)
    assert cmd.route_enu_m.shape == (0, 3)


@pytest.mark.parametrize("retry_s", [0.0, 0.3])
def test_no_route_retry_waits_on_the_callers_clock_before_planning_again(retry_s: float) -> None:
    # The goal sits behind a wall with no way round in this small planning budget: every plan fails.
    world = make_world("wall_ahead", 0)
    cfg = ExpertConfig(no_route_retry_s=retry_s, rrg=RRGConfig(min_samples=30, max_samples=60))
    expert = Expert(world, np.array([0.0, 6.0, 1.5]), cfg, np.random.default_rng(0))
    v = np.array([0.3, 1.0, 0.0])
    ticks_s = [0.02 * k for k in range(20)]  # 0.00 .. 0.38 s at 50 Hz
    cmds = [expert.act(SPAWN, v, t) for t in ticks_s]
    assert not any(c.valid for c in cmds)
    for c in cmds:
        np.testing.assert_allclose(c.accel_enu_m_s2, -cfg.velocity_gain_per_s * v)
    planned_at = [t for t, c in zip(ticks_s, cmds, strict=True) if c.planned]
    if retry_s == 0.0:
        assert planned_at == ticks_s  # the recorded runs' behaviour: a try at every call
    else:
        assert planned_at == [0.0, ticks_s[15]]  # 0.30 s: the first tick not before 0.0 + 0.3
    assert len(expert.plans) == len(planned_at)
    # A new episode forgets the wait.
    expert.reset(np.array([0.0, 6.0, 1.5]))
    assert expert.act(SPAWN, v, 0.04).planned
    # Labelling never waits.
    assert expert.label(SPAWN, v).planned


def test_no_route_retry_is_validated() -> None:
    with pytest.raises(ValueError, match="no_route_retry_s"):
        ExpertConfig(no_route_retry_s=-0.1)
    with pytest.raises(ValueError, match="no_route_retry_s"):
        ExpertConfig(no_route_retry_s=float("nan"))


def test_closed_loop_pillar_flight_reaches_goal_without_collision() -> None:
    world = make_world("pillar", 0)
    result = fly_expert(world, SPAWN, GOAL, ExpertConfig(commit=True), seed=5)
    assert result.outcome == "goal", result
    assert result.collisions == []
    assert result.time_s < result.timeout_s
    # The vehicle keeps well clear of the pillar (the route keeps 0.7 m; tracking costs a little).
    assert result.min_clearance_m > 0.4
    assert result.invalid_ticks == 0
    assert result.consistency.side_switch_fraction == 0.0
    # It flew around the pillar, not through it.
    near = result.positions_enu_m[np.abs(result.positions_enu_m[:, 1] - 4.0) < 0.2]
    assert len(near) and np.all(np.abs(near[:, 0]) > 0.9)


def test_closed_loop_room_test_layout_reaches_goal_without_collision() -> None:
    world = make_world("room", seeds_for("test", 1)[0])
    rng = np.random.default_rng(0)
    for _ in range(200):
        spawn, goal = world.sample_spawn_goal(rng)
        if world.segment_blocked_by_obstacle(spawn, goal):
            break
    else:  # pragma: no cover - most room lines are blocked by construction
        pytest.fail("no blocked spawn-goal pair")
    result = fly_expert(world, spawn, goal, ExpertConfig(commit=True), seed=1)
    assert result.outcome == "goal", result
    assert result.collisions == [] and result.min_clearance_m > 0.3
    assert result.plans >= 1 and all(t > 0.0 for t in result.planning_times_s)


def _np_track(
    expert: Expert, p: np.ndarray, v: np.ndarray
) -> tuple[int, tuple[np.ndarray, np.ndarray] | None]:
    """`Expert._track` in numpy, the reference of its kernel: (progress, (accel, target) or None)."""
    cfg, route = expert.config, expert._route
    assert route is not None
    a, b = route.points[route.segment : -1], route.points[route.segment + 1 :]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
    q = a + t[:, None] * ab
    i = int(np.argmin(np.linalg.norm(q - p, axis=1)))
    seg = route.segment + i
    sigma = float(route.cum_m[seg] + t[i] * math.sqrt(denom[i]))
    remaining_m = route.length_m - sigma + float(np.linalg.norm(q[i] - p))
    margin = route.margin_m
    start_cl = min(margin, float(expert.checker.clearance_m(p[None])[0]) - 0.01)
    if start_cl <= 0.0:
        return seg, None
    s = min(max(sigma + cfg.lookahead_m, 0.0), route.length_m)
    carrot_seg = int(np.clip(np.searchsorted(route.cum_m, s, side="right") - 1, 0, len(route.points) - 2))
    seg_len = route.cum_m[carrot_seg + 1] - route.cum_m[carrot_seg]
    tc = 0.0 if seg_len <= 0.0 else (s - route.cum_m[carrot_seg]) / seg_len
    carrot = route.points[carrot_seg] + tc * (route.points[carrot_seg + 1] - route.points[carrot_seg])
    ends = np.asarray([carrot] + ([route.points[seg + 1]] if carrot_seg != seg else []))
    at_goal = np.linalg.norm(ends - route.points[-1], axis=1) <= 1e-6
    ok = expert.checker.segments_free(
        p, ends, margin, start_cl, np.where(at_goal, route.goal_clearance_m, margin)
    )
    if not ok.any():
        return seg, None
    target = ends[int(np.argmax(ok))]
    offset = target - p
    dist = float(np.linalg.norm(offset))
    speed = min(cfg.v_max_m_s, math.sqrt(2.0 * cfg.goal_brake_accel_m_s2 * max(remaining_m, 0.0)))
    v_des = np.zeros(3) if dist < 1e-6 else speed * offset / dist
    accel = cfg.velocity_gain_per_s * (v_des - v)
    norm = float(np.linalg.norm(accel))
    return seg, (accel * (cfg.a_max_m_s2 / norm) if norm > cfg.a_max_m_s2 else accel, target)


@pytest.mark.parametrize(("kind", "seed"), [("room", 3), ("room", 8), ("baffles", 5)])
def test_tracking_kernel_is_bit_identical_to_numpy(kind: str, seed: int) -> None:
    world = make_world(kind, seed)
    rng = np.random.default_rng(seed)
    outcomes = {"valid": 0, "invalid": 0}
    for _ in range(3):
        spawn, goal = world.sample_spawn_goal(rng)
        expert = Expert(world, goal, rng=np.random.default_rng(seed))
        assert expert.act(spawn, np.zeros(3), 0.0).valid
        route = expert._route
        assert route is not None
        for _ in range(150):
            k = int(rng.integers(len(route.points) - 1))
            along = route.points[k] + rng.uniform() * (route.points[k + 1] - route.points[k])
            p = along + rng.normal(0.0, 0.4, 3)
            v = rng.normal(0.0, 1.0, 3)
            route.segment = int(rng.integers(k + 1))
            seg_ref, ref = _np_track(expert, p, v)
            got = expert._track(p, v)
            assert route.segment == seg_ref
            assert (got is None) == (ref is None)
            if got is not None and ref is not None:
                np.testing.assert_array_equal(got[0], ref[0])
                np.testing.assert_array_equal(got[1], ref[1])
            outcomes["valid" if got is not None else "invalid"] += 1
    assert outcomes["valid"] > 100
