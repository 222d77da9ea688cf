"""The RRG planner on true geometry: paths exist where they should, keep their margins, fail cleanly, repeat."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.worlds import Box, World, enclosure_walls, make_world, seeds_for
from sim_bridge.worlds.kinds import FIXTURE_INTERIOR_MAX_ENU_M, FIXTURE_INTERIOR_MIN_ENU_M
from training.expert.rrg import (
    ClearanceChecker,
    GroupedSignedDistance,
    PlanningError,
    PlanResult,
    RRGConfig,
    RRGGraph,
    RRGPlanner,
    path_length_m,
)
from training.expert.rrg_kernels import _connection_radius

START = np.array([0.0, 0.0, 1.5])


def _wall_with_gap(gap_lo_x: float, gap_hi_x: float, face_y: float = 3.0) -> World:
    """The 20 x 20 x 6 m fixture room crossed by a full-height wall at y = face_y with one opening in x."""
    lo, hi = FIXTURE_INTERIOR_MIN_ENU_M, FIXTURE_INTERIOR_MAX_ENU_M
    half_t, cz, hz = 0.1, 0.5 * hi[2], 0.5 * hi[2]
    west = Box(
        "wall_w", (0.5 * (lo[0] + gap_lo_x), face_y + half_t, cz), (0.5 * (gap_lo_x - lo[0]), half_t, hz)
    )
    east = Box(
        "wall_e", (0.5 * (gap_hi_x + hi[0]), face_y + half_t, cz), (0.5 * (hi[0] - gap_hi_x), half_t, hz)
    )
    return World("wall_gap", 0, lo, hi, enclosure_walls(lo, hi), (west, east), has_ceiling=True)


def _clearance_along(world: World, a: np.ndarray, b: np.ndarray, step_m: float = 0.01) -> float:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step_m)) + 1)
    pts = np.linspace(a, b, n)
    box = np.minimum(
        (pts - np.asarray(world.interior_min_enu_m)).min(axis=1),
        (np.asarray(world.interior_max_enu_m) - pts).min(axis=1),
    )
    return float(np.minimum(world.signed_distance(pts), box).min())


def _assert_edges_keep_margin(world: World, result: PlanResult, step_m: float) -> None:
    """Every graph edge and path segment is free with the margin (terminal allowances where relaxed)."""
    graph = result.graph
    assert graph is not None
    v = graph.vertices_enu_m
    terminals = {0: graph.start_clearance_m, graph.goal_index: graph.goal_clearance_m}
    assert len(graph.edges) > 0
    for i, j in graph.edges:
        margin = min(
            graph.margin_m, terminals.get(int(i), graph.margin_m), terminals.get(int(j), graph.margin_m)
        )
        assert world.segment_is_free(v[i], v[j], margin, step_m=step_m), (i, j)
        # Between the checked points the 1-Lipschitz signed distance loses at most half a step.
        assert _clearance_along(world, v[i], v[j]) >= margin - 0.5 * step_m - 1e-9
    path = result.path_enu_m
    for k in range(len(path) - 1):
        margin = graph.margin_m
        if k == 0:
            margin = min(margin, graph.start_clearance_m)
        if k == len(path) - 2:
            margin = min(margin, graph.goal_clearance_m)
        assert world.segment_is_free(path[k], path[k + 1], margin, step_m=step_m)


def test_thesis_margins_and_attempt_schedule() -> None:
    cfg = RRGConfig()
    # The sphere around size + size_extension ([0.7, 0.7, 0.2]) and around size ([0.4, 0.4, 0.2]).
    assert cfg.extended_margin_m == pytest.approx(0.7)
    assert cfg.base_margin_m == pytest.approx(0.4)
    assert cfg.max_attempts == 7
    assert [cfg.margin_for_attempt(a) for a in range(1, 8)] == pytest.approx([0.7] + [0.4] * 6)


@pytest.mark.parametrize("kind", ["room", "corridor", "pillar", "wall_ahead", "empty"])
def test_grouped_signed_distance_matches_world(kind: str) -> None:
    world = make_world(kind, 7)
    lo = np.asarray(world.interior_min_enu_m) - 1.0
    hi = np.asarray(world.interior_max_enu_m) + 1.0
    pts = np.random.default_rng(0).uniform(lo, hi, size=(4000, 3))
    np.testing.assert_allclose(
        GroupedSignedDistance(world.obstacle_primitives())(pts), world.signed_distance(pts), atol=1e-12
    )


def test_straight_line_when_free() -> None:
    world = make_world("empty", 0)
    goal = np.array([3.0, 5.0, 1.5])
    result = RRGPlanner(world).plan(START, goal, np.random.default_rng(0))
    assert result.success and result.straight and result.attempts == 1
    np.testing.assert_allclose(result.path_enu_m, [START, goal])
    assert result.margin_m == pytest.approx(0.7)


def test_pillar_path_goes_around_with_margin() -> None:
    world = make_world("pillar", 0)
    goal = np.array([0.0, 8.0, 1.5])
    result = RRGPlanner(world).plan(START, goal, np.random.default_rng(1))
    assert result.success and not result.straight and result.attempts == 1
    np.testing.assert_allclose(result.path_enu_m[0], START)
    np.testing.assert_allclose(result.path_enu_m[-1], goal)
    assert result.length_m == pytest.approx(path_length_m(result.path_enu_m))
    # Around a 0.5 m pillar with 0.7 m clearance: at least the tangent detour, and not a wild one.
    assert 8.0 < result.length_m < 1.3 * 8.0
    _assert_edges_keep_margin(world, result, RRGConfig().collision_step_m)
    # The path passes beside the pillar (0, 4) at the margin or more.
    clearance = min(
        _clearance_along(world, a, b)
        for a, b in zip(result.path_enu_m[:-1], result.path_enu_m[1:], strict=True)
    )
    assert clearance >= 0.7 - 0.05


def test_wall_opening_is_found_and_used() -> None:
    world = _wall_with_gap(1.5, 3.5)  # 2 m opening off the start-goal line
    goal = np.array([0.0, 7.0, 1.5])
    result = RRGPlanner(world).plan(START, goal, np.random.default_rng(2))
    assert result.success and result.attempts == 1 and result.margin_m == pytest.approx(0.7)
    _assert_edges_keep_margin(world, result, RRGConfig().collision_step_m)
    path = result.path_enu_m
    # Where the path crosses the wall's plane it is inside the opening, the margin away from its edges.
    k = int(np.argmax(path[:, 1] > 3.1))
    t = (3.1 - path[k - 1, 1]) / (path[k, 1] - path[k - 1, 1])
    x_cross = path[k - 1, 0] + t * (path[k, 0] - path[k - 1, 0])
    assert 1.5 + 0.65 <= x_cross <= 3.5 - 0.65


def test_narrow_opening_needs_the_smaller_margin() -> None:
    # 1.0 m: too narrow for 2 x 0.7 m, wide enough for 2 x 0.4 m, so attempt 1 fails and attempt 2 succeeds.
    world = _wall_with_gap(1.0, 2.0)  # off the start-goal line, so the straight line stays blocked
    cfg = RRGConfig(max_samples=300)
    result = RRGPlanner(world, cfg).plan(START, np.array([0.0, 6.0, 1.5]), np.random.default_rng(3))
    assert result.success
    assert result.attempts == 2 and result.margin_m == pytest.approx(0.4) and not result.straight
    assert result.samples > cfg.max_samples  # the first attempt used its whole budget
    _assert_edges_keep_margin(world, result, cfg.collision_step_m)


def test_no_path_through_a_closed_wall_fails_clearly_after_all_attempts() -> None:
    world = make_world("wall_ahead", 0)  # full width and height: no way through
    cfg = RRGConfig(min_samples=40, max_samples=120)
    result = RRGPlanner(world, cfg).plan(START, np.array([0.0, 6.0, 1.5]), np.random.default_rng(4))
    assert not result.success
    assert result.attempts == 7
    assert result.samples == 7 * 120
    assert result.path_enu_m.shape == (0, 3) and result.length_m == np.inf
    assert "after 7 attempts" in result.reason and "wall_ahead" in result.reason
    with pytest.raises(PlanningError, match="no path"):
        result.raise_for_failure()


def test_start_in_collision_fails_without_sampling() -> None:
    world = make_world("pillar", 0)
    result = RRGPlanner(world).plan([0.0, 4.0, 1.5], [0.0, 8.0, 1.5], np.random.default_rng(0))
    assert not result.success and result.samples == 0 and "in collision" in result.reason


def test_start_closer_than_margin_still_plans_leaving_the_surface() -> None:
    world = make_world("pillar", 0)
    start = np.array([0.0, 3.2, 1.5])  # 0.3 m from the pillar's face: inside the 0.7 m margin
    result = RRGPlanner(world).plan(start, [0.0, 8.0, 1.5], np.random.default_rng(5))
    assert result.success and result.attempts == 1
    graph = result.graph
    assert graph is not None and graph.start_clearance_m == pytest.approx(0.29)
    # The first segment never gets closer to the pillar than the start already is.
    assert _clearance_along(world, result.path_enu_m[0], result.path_enu_m[1]) >= 0.29 - 0.05
    _assert_edges_keep_margin(world, result, RRGConfig().collision_step_m)


@pytest.mark.parametrize("seed", list(seeds_for("train", 3)))
def test_room_layouts_blocked_pairs(seed: int) -> None:
    world = make_world("room", seed)
    rng = np.random.default_rng(seed)
    planner = RRGPlanner(world)
    planned = 0
    for _ in range(40):
        spawn, goal = world.sample_spawn_goal(rng)
        if not world.segment_blocked_by_obstacle(spawn, goal):
            continue
        result = planner.plan(spawn, goal, rng)
        assert result.success, result.reason
        assert not result.straight
        _assert_edges_keep_margin(world, result, RRGConfig().collision_step_m)
        planned += 1
        if planned == 2:
            break
    assert planned == 2


def test_deterministic_given_the_generator() -> None:
    world = make_world("room", seeds_for("test", 1)[0])
    spawn, goal = world.sample_spawn_goal(np.random.default_rng(11))
    planner = RRGPlanner(world)
    a = planner.plan(spawn, goal, np.random.default_rng(42))
    b = RRGPlanner(world).plan(spawn, goal, np.random.default_rng(42))
    c = planner.plan(spawn, goal, np.random.default_rng(43))
    assert a.success and b.success and c.success
    np.testing.assert_array_equal(a.path_enu_m, b.path_enu_m)
    if a.graph is not None:
        assert b.graph is not None and c.graph is not None
        np.testing.assert_array_equal(a.graph.vertices_enu_m, b.graph.vertices_enu_m)
        np.testing.assert_array_equal(a.graph.edges, b.graph.edges)
        assert not np.array_equal(a.graph.vertices_enu_m, c.graph.vertices_enu_m)


def test_a_detour_outside_the_padded_box_is_found_by_the_later_attempts() -> None:
    # The only opening is 12-14 m from the start-goal line, outside the 4 m padding of the sampling box.
    world = _wall_with_gap(-9.0, -7.0)
    start, goal = np.array([5.0, 0.0, 1.5]), np.array([5.0, 6.0, 1.5])
    boxed = RRGPlanner(world, RRGConfig(padded_attempts=7)).plan(start, goal, np.random.default_rng(5))
    assert not boxed.success and boxed.attempts == 7
    result = RRGPlanner(world).plan(start, goal, np.random.default_rng(5))
    assert result.success and result.attempts == 3  # 1 and 2 sample the padded box
    _assert_edges_keep_margin(world, result, RRGConfig().collision_step_m)
    crossing = result.path_enu_m[np.argmax(result.path_enu_m[:, 1] > 3.1)]
    assert crossing[0] < -6.0


def test_padded_attempts_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="padded_attempts"):
        RRGConfig(padded_attempts=-1)


# ----------------------------------------------- the kernels against the vectorised numpy formulation
#
# The kernels must give bit for bit what these numpy versions give (the expert's labels are what DAgger
# learns): the same signed distance, the same segment verdicts, the same graph from the same samples.


def _np_signed_distance(sdf: GroupedSignedDistance, pts: np.ndarray) -> np.ndarray:
    out = np.full(len(pts), np.inf)
    if len(sdf.floor_z):
        out = np.minimum(out, pts[:, 2] - sdf.floor_z.max())
    if len(sdf.boxes):
        b = sdf.boxes
        dx = pts[:, 0:1] - b[:, 0]
        dy = pts[:, 1:2] - b[:, 1]
        c, s = b[:, 6], b[:, 7]
        qx = np.abs(c * dx + s * dy) - b[:, 3]
        qy = np.abs(c * dy - s * dx) - b[:, 4]
        qz = np.abs(pts[:, 2:3] - b[:, 2]) - b[:, 5]
        inside = np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)
        qx, qy, qz = np.maximum(qx, 0.0), np.maximum(qy, 0.0), np.maximum(qz, 0.0)
        out = np.minimum(out, (np.sqrt(qx * qx + qy * qy + qz * qz) + inside).min(axis=1))
    if len(sdf.cylinders):
        cy = sdf.cylinders
        d_rad = np.hypot(pts[:, 0:1] - cy[:, 0], pts[:, 1:2] - cy[:, 1]) - cy[:, 3]
        d_ax = np.abs(pts[:, 2:3] - cy[:, 2]) - cy[:, 4]
        sd = np.hypot(np.maximum(d_rad, 0.0), np.maximum(d_ax, 0.0)) + np.minimum(
            np.maximum(d_rad, d_ax), 0.0
        )
        out = np.minimum(out, sd.min(axis=1))
    if len(sdf.spheres):
        sp = sdf.spheres
        sd = np.linalg.norm(pts[:, None, :] - sp[None, :, :3], axis=-1) - sp[None, :, 3]
        out = np.minimum(out, sd.min(axis=1))
    return out


def _np_clearance(checker: ClearanceChecker, pts: np.ndarray) -> np.ndarray:
    lo, hi = checker.geometry[0], checker.geometry[1]
    box = np.minimum((pts - lo).min(axis=1), (hi - pts).min(axis=1))
    return np.minimum(_np_signed_distance(checker._sdf, pts), box)


def _np_segments_free(
    checker: ClearanceChecker,
    a_enu_m: np.ndarray,
    b_enu_m: np.ndarray,
    margin_m: float,
    a_clearance_m: float | np.ndarray | None = None,
    b_clearance_m: float | np.ndarray | None = None,
) -> np.ndarray:
    b = np.asarray(b_enu_m, dtype=np.float64).reshape(-1, 3)
    a = np.broadcast_to(np.asarray(a_enu_m, dtype=np.float64).reshape(-1, 3), b.shape)
    m = len(b)
    if m == 0:
        return np.zeros(0, dtype=bool)
    lengths = np.linalg.norm(b - a, axis=1)
    counts = np.maximum(2, np.ceil(lengths / checker.step_m).astype(np.int64) + 1)
    seg = np.repeat(np.arange(m), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    t = (np.arange(len(seg)) - starts[seg]) / (counts[seg] - 1)
    pts = a[seg] + t[:, None] * (b - a)[seg]
    need = np.full(len(seg), float(margin_m))
    rate = checker.recovery_rate
    if a_clearance_m is not None:
        a_cl = np.broadcast_to(np.asarray(a_clearance_m, dtype=np.float64), (m,))
        need = np.minimum(need, a_cl[seg] + rate * t * lengths[seg])
    if b_clearance_m is not None:
        b_cl = np.broadcast_to(np.asarray(b_clearance_m, dtype=np.float64), (m,))
        need = np.minimum(need, b_cl[seg] + rate * (1.0 - t) * lengths[seg])
    return np.logical_and.reduceat(_np_clearance(checker, pts) >= need, starts)


def _np_grow(
    planner: RRGPlanner,
    start: np.ndarray,
    goal: np.ndarray,
    margin: float,
    start_cl: float,
    goal_cl: float,
    rng: np.random.Generator,
    whole: bool = False,
) -> tuple[RRGGraph, int]:
    """`RRGPlanner._grow` one sample at a time in numpy."""
    cfg, checker = planner.config, planner.checker
    lo, hi = planner._sampling_box(start, goal, margin, whole)
    volume = float(np.prod(np.maximum(hi - lo, 1e-9)))
    cap = cfg.max_samples + 1
    verts = np.empty((cap + 1, 3))
    verts[0] = start
    n = 1
    allowance = np.full(cap + 1, np.nan)
    allowance[0] = start_cl
    edges: list[tuple[int, int]] = []
    goal_index, drawn, free_fraction, gamma = -1, 0, -1.0, 0.0
    pool, pool_bias = np.zeros((0, 3)), np.zeros(0, dtype=bool)
    while drawn < cfg.max_samples:
        if goal_index >= 0 and drawn >= cfg.min_samples:
            break
        if len(pool) == 0:
            cand = rng.uniform(lo, hi, size=(cfg.sample_batch, 3))
            bias = rng.random(cfg.sample_batch) < cfg.goal_bias
            free = _np_clearance(checker, cand) >= margin
            if free_fraction < 0.0:
                free_fraction = max(float(free.mean()), 1.0 / cfg.sample_batch)
                mu_free = volume * free_fraction
                gamma_star = (
                    2.0 * (1.0 + 1.0 / 3) ** (1.0 / 3) * (mu_free / (4.0 / 3.0 * math.pi)) ** (1.0 / 3)
                )
                gamma = cfg.gamma_factor * gamma_star
            keep = free | bias
            drawn += cfg.sample_batch - int(keep.sum())
            pool, pool_bias = cand[keep], bias[keep]
            if len(pool) == 0:
                continue
        x_rand, is_bias = pool[0], bool(pool_bias[0])
        pool, pool_bias = pool[1:], pool_bias[1:]
        drawn += 1
        if is_bias:
            if goal_index >= 0:
                continue
            x_rand = goal
        d_rand = np.linalg.norm(verts[:n] - x_rand, axis=1)
        i_nearest = int(np.argmin(d_rand))
        dist = float(d_rand[i_nearest])
        if dist < 1e-9:
            continue
        reaches_goal = is_bias and dist <= cfg.steer_m
        if reaches_goal:
            x_new = goal
        else:
            x_new = verts[i_nearest] + (min(cfg.steer_m, dist) / dist) * (x_rand - verts[i_nearest])
        d_new = np.linalg.norm(verts[:n] - x_new, axis=1)
        radius = cfg.steer_m if n < 2 else min(gamma * (math.log(n) / n) ** (1.0 / 3), cfg.steer_m)
        near = np.flatnonzero(d_new <= radius)
        cand_idx = np.concatenate([[i_nearest], near[near != i_nearest]]).astype(np.int64)
        try_goal = goal_index < 0 and not reaches_goal and float(np.linalg.norm(goal - x_new)) <= cfg.steer_m
        ends, ends_cl = verts[cand_idx], allowance[cand_idx]
        if try_goal:
            ends, ends_cl = np.vstack([ends, goal]), np.append(ends_cl, goal_cl)
        new_cl = goal_cl if reaches_goal else np.nan
        ok = _np_segments_free(
            checker,
            np.broadcast_to(x_new, ends.shape),
            ends,
            margin,
            np.where(np.isnan(new_cl), margin, new_cl),
            np.where(np.isnan(ends_cl), margin, ends_cl),
        )
        if not ok[0]:
            continue
        j = n
        verts[j], allowance[j] = x_new, new_cl
        n += 1
        if reaches_goal:
            goal_index = j
        edges += [(int(k), j) for k, ok_k in zip(cand_idx, ok[: len(cand_idx)], strict=True) if ok_k]
        if try_goal and ok[-1]:
            verts[n], allowance[n], goal_index = goal, goal_cl, n
            edges.append((j, n))
            n += 1
    graph = RRGGraph(
        verts[:n].copy(),
        np.asarray(edges, dtype=np.int64).reshape(-1, 2),
        goal_index,
        margin,
        start_cl,
        goal_cl,
    )
    return graph, drawn


_KERNEL_WORLDS = [("room", 3), ("baffles", 5), ("corridor", 2), ("pillar", 0), ("wall_ahead", 0)]


@pytest.mark.parametrize(("kind", "seed"), _KERNEL_WORLDS)
def test_signed_distance_and_clearance_kernels_are_bit_identical_to_numpy(kind: str, seed: int) -> None:
    world = make_world(kind, seed)
    checker = ClearanceChecker(world, 0.1, 0.5)
    lo = np.asarray(world.interior_min_enu_m) - 0.5
    hi = np.asarray(world.interior_max_enu_m) + 0.5
    pts = np.random.default_rng(seed).uniform(lo, hi, size=(5000, 3))
    np.testing.assert_array_equal(checker._sdf(pts), _np_signed_distance(checker._sdf, pts))
    np.testing.assert_array_equal(checker.clearance_m(pts), _np_clearance(checker, pts))
    assert [checker.clearance_at_m(p) for p in pts[:300]] == _np_clearance(checker, pts[:300]).tolist()


@pytest.mark.parametrize(("kind", "seed"), _KERNEL_WORLDS)
def test_segment_kernel_is_bit_identical_to_numpy(kind: str, seed: int) -> None:
    world = make_world(kind, seed)
    checker = ClearanceChecker(world, 0.1, 0.5)
    lo, hi = np.asarray(world.interior_min_enu_m), np.asarray(world.interior_max_enu_m)
    rng = np.random.default_rng(seed)
    verdicts = []
    for trial in range(400):
        m = int(rng.integers(1, 25))
        a = rng.uniform(lo, hi, size=3) if trial % 2 else rng.uniform(lo, hi, size=(m, 3))
        b = (a + rng.normal(0.0, 1.5, size=(m, 3))).reshape(m, 3)
        margin = float(rng.choice([0.0, 0.3, 0.4, 0.7]))
        allowances: list[float | np.ndarray | None] = [
            None,
            float(rng.uniform(0.0, 1.0)),
            rng.uniform(0.0, 1.0, m),
        ]
        a_cl = allowances[int(rng.integers(3))]
        b_cl = allowances[int(rng.integers(3))]
        got = checker.segments_free(a, b, margin, a_cl, b_cl)
        np.testing.assert_array_equal(got, _np_segments_free(checker, a, b, margin, a_cl, b_cl))
        verdicts += got.tolist()
    # Both verdicts occur, or the comparison proves little.
    assert 0.1 < np.mean(verdicts) < 0.9
    same = rng.uniform(lo, hi, size=(4, 3))
    np.testing.assert_array_equal(
        checker.segments_free(same, same.copy(), 0.4, 0.2, 0.3),
        _np_segments_free(checker, same, same.copy(), 0.4, 0.2, 0.3),
    )
    assert checker.segments_free(same[0], np.zeros((0, 3)), 0.4).shape == (0,)


def test_connection_radius_kernel_is_python_s_formula() -> None:
    for gamma in (0.5, 3.7, 11.123456789, 25.0):
        radii = [_connection_radius(gamma, n, 1.5) for n in range(1, 3000)]
        assert radii == [
            1.5 if n < 2 else min(gamma * (math.log(n) / n) ** (1.0 / 3), 1.5) for n in range(1, 3000)
        ]


@pytest.mark.parametrize(("kind", "seed"), [("room", 3), ("baffles", 5), ("corridor", 2)])
def test_graph_growth_is_bit_identical_to_numpy(kind: str, seed: int) -> None:
    world = make_world(kind, seed)
    planner = RRGPlanner(world)
    rng = np.random.default_rng(seed)
    grown = 0
    for trial in range(30):
        start, goal = world.sample_spawn_goal(rng)
        s_cl, g_cl = planner.checker.clearance_m(np.stack([start, goal])).tolist()
        margin = 0.7 if trial % 2 else 0.4
        args = (start, goal, margin, min(margin, s_cl - 0.01), min(margin, g_cl - 0.01))
        whole = trial % 3 == 0
        graph, drawn = planner._grow(*args, np.random.default_rng(trial), whole)
        ref, ref_drawn = _np_grow(planner, *args, np.random.default_rng(trial), whole)
        assert drawn == ref_drawn and graph.goal_index == ref.goal_index
        np.testing.assert_array_equal(graph.vertices_enu_m, ref.vertices_enu_m)
        np.testing.assert_array_equal(graph.edges, ref.edges)
        assert graph.edges.dtype == ref.edges.dtype
        grown += 1
        if grown == 4:
            break
    assert grown == 4
