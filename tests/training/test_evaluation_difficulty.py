"""An episode's difficulty from its geometry (training/evaluation/difficulty.py): A* length, ratio, bins."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sim_bridge.worlds import (
    PILLAR_CENTER_XY_M,
    PILLAR_RADIUS_M,
    VEHICLE_BOUNDING_RADIUS_M,
    Box,
    World,
    enclosure_walls,
    make_world,
)
from training.evaluation.difficulty import (
    DIFFICULTY_BIN_EDGES,
    DIFFICULTY_BINS,
    UNREACHABLE_BIN,
    DifficultySettings,
    difficulty_bin,
    episode_difficulty,
    goal_field,
    polyline_length_m,
)

R = VEHICLE_BOUNDING_RADIUS_M
# One cell of the default 0.1 m slice: the slice's free cells may hold the path up to about a cell off the
# exact clearance boundary. The grid's own staircase, or a pulled path that cuts corners at the wrong places,
# is further off than this on both detours below (by 0.12 m on the wall's end).
CELL_M = 0.1

_LO, _HI = (-5.0, -5.0, 0.0), (5.0, 5.0, 3.0)


def _world(*obstacles: Box) -> World:
    return World("hand_built", 0, _LO, _HI, enclosure_walls(_LO, _HI), obstacles, has_ceiling=True)


def _gap_wall() -> World:
    """A wall across y = 0 (0.2 m thick) from the west wall to x = 1; the gap is x in [1, 5]."""
    return _world(Box("gap_wall", (-2.0, 0.0, 1.5), (3.0, 0.1, 1.5)))


def _tangent_and_arc_m(point: np.ndarray, centre: np.ndarray, radius_m: float) -> tuple[float, float]:
    """Tangent length from a point to a circle, and the tangent point's angle (counter-clockwise side)."""
    v = point - centre
    d = float(np.hypot(*v))
    return math.sqrt(d * d - radius_m * radius_m), math.atan2(v[1], v[0]) + math.acos(radius_m / d)


def test_in_an_empty_room_the_a_star_length_is_the_straight_line() -> None:
    world = make_world("empty", 0)
    spawn, goal = np.array([-3.3, -2.1, 1.5]), np.array([4.2, 3.7, 1.5])
    d = episode_difficulty(world, spawn, goal)
    assert d.straight_line_m == pytest.approx(math.hypot(7.5, 5.8))
    # Any-angle, not the grid's staircase (an 8-connected path would be 4 % longer on this heading).
    assert d.astar_length_m == pytest.approx(d.straight_line_m, abs=1e-9)
    assert d.path_ratio == pytest.approx(1.0) and d.difficulty_bin == "straight"
    assert d.line_blocked_fraction == 0.0
    # The nearest surface on the way is the floor or ceiling at 1.5 m; the walls are further: their distance.
    assert d.path_min_clearance_m > 4.0


def test_round_the_end_of_a_wall_the_a_star_length_is_the_hand_computed_detour() -> None:
    # From below the wall to above it, both on x = -3: round the wall's end at x = 1 keeping R clear.
    spawn, goal = np.array([-3.0, -3.0, 1.5]), np.array([-3.0, 3.0, 1.5])
    # Exact: tangent to the circle of radius R about the corner (1, -0.1), its arc to (1 + R, -0.1), 0.2 m up
    # the wall's end face, and the mirror image round (1, 0.1) to the goal.
    tangent_m, angle_rad = _tangent_and_arc_m(spawn[:2], np.array([1.0, -0.1]), R)
    exact_m = 2.0 * (tangent_m + (0.0 - angle_rad) * R) + 0.2
    assert exact_m == pytest.approx(10.64, abs=0.01)
    d = episode_difficulty(_gap_wall(), spawn, goal)
    assert d.astar_length_m == pytest.approx(exact_m, abs=CELL_M)
    assert d.path_ratio == pytest.approx(exact_m / 6.0, abs=CELL_M / 6.0) and d.difficulty_bin == "hard"
    # The straight line runs through the wall and its margin: 0.2 + 2 R of its 6 m, sampled.
    assert d.line_blocked_fraction == pytest.approx((0.2 + 2 * R) / 6.0, abs=0.02)
    # It goes round the wall's end, where it comes (nearly) as close as the margin.
    assert d.path_min_clearance_m == pytest.approx(R, abs=0.08)


def test_round_a_pillar_the_a_star_length_is_tangents_and_arc() -> None:
    world = make_world("pillar", 0)
    centre = np.asarray(PILLAR_CENTER_XY_M)
    spawn, goal = np.array([0.0, 0.0, 1.5]), np.array([0.0, 8.0, 1.5])
    inflated_m = PILLAR_RADIUS_M + R
    tangent_m, _ = _tangent_and_arc_m(spawn[:2], centre, inflated_m)
    exact_m = 2.0 * tangent_m + inflated_m * (math.pi - 2.0 * math.acos(inflated_m / 4.0))
    d = episode_difficulty(world, spawn, goal)
    assert d.astar_length_m == pytest.approx(exact_m, abs=CELL_M)
    assert d.astar_length_m > 8.0 and d.difficulty_bin == "straight"  # 8.16 m against 8 m: a brush past it


def test_a_blocked_or_enclosed_goal_is_unreachable() -> None:
    world = make_world("pillar", 0)
    spawn = np.array([0.0, 0.0, 1.5])
    surface_y_m = PILLAR_CENTER_XY_M[1] - PILLAR_RADIUS_M
    for goal_y_m in (PILLAR_CENTER_XY_M[1], surface_y_m - 0.5 * R):  # inside it, and within the margin
        d = episode_difficulty(world, spawn, np.array([0.0, goal_y_m, 1.5]))
        assert math.isinf(d.astar_length_m) and math.isinf(d.path_ratio)
        assert d.difficulty_bin == UNREACHABLE_BIN
        assert math.isnan(d.path_mean_clearance_m) and math.isnan(d.path_min_clearance_m)
        assert d.line_blocked_fraction > 0.0
    # A free goal inside a closed square: nothing reaches it.
    ring = [
        Box("ring_s", (2.0, 1.0, 1.5), (1.2, 0.1, 1.5)),
        Box("ring_n", (2.0, 3.0, 1.5), (1.2, 0.1, 1.5)),
        Box("ring_w", (1.0, 2.0, 1.5), (0.1, 1.2, 1.5)),
        Box("ring_e", (3.0, 2.0, 1.5), (0.1, 1.2, 1.5)),
    ]
    enclosed = episode_difficulty(_world(*ring), np.array([-3.0, -3.0, 1.5]), np.array([2.0, 2.0, 1.5]))
    assert enclosed.difficulty_bin == UNREACHABLE_BIN and math.isinf(enclosed.path_ratio)
    # ... while from inside the square it is the straight line.
    inside = episode_difficulty(_world(*ring), np.array([1.6, 1.6, 1.5]), np.array([2.4, 2.4, 1.5]))
    assert inside.astar_length_m == pytest.approx(math.hypot(0.8, 0.8))


def test_the_goal_field_serves_any_start_and_snaps_one_off_the_free_cells() -> None:
    world = _gap_wall()
    goal = np.array([-3.0, 3.0, 1.5])
    field = goal_field(world, goal, 1.5, DifficultySettings())
    spawn = np.array([-3.0, -3.0, 1.5])
    assert field.geodesic_m(spawn) == episode_difficulty(world, spawn, goal).astar_length_m
    # Just past the wall's end, half the way round: the rest is the mirrored half of the detour.
    half = field.geodesic_m(np.array([1.0 + R + 0.05, 0.0, 1.5]))
    assert 5.0 < half < 0.5 * field.geodesic_m(spawn) + CELL_M
    # A start touching the wall (after a collision) is closer than the margin: it steps out, then goes round.
    touching = np.array([-3.0, -0.1 - 0.15, 1.5])
    assert not world.is_free(touching, R)[0]
    path = field.path_xy_m(touching)
    assert path is not None
    np.testing.assert_allclose(path[0], touching[:2])
    np.testing.assert_allclose(path[-1], goal[:2])
    assert polyline_length_m(path) > 8.0  # round the wall's end at x = 1, not through the wall
    # The path keeps the margin (less the slice's half cell) everywhere after the first step out.
    pts = np.vstack([p + np.linspace(0, 1, 50)[:, None] * (q - p) for p, q in itertools.pairwise(path[1:])])
    clearance = world.signed_distance(np.column_stack([pts, np.full(len(pts), 1.5)]))
    assert clearance.min() >= R - 0.075


def test_the_difficulty_bins_and_their_edges() -> None:
    assert len(DIFFICULTY_BIN_EDGES) == len(DIFFICULTY_BINS) and list(DIFFICULTY_BIN_EDGES) == sorted(
        DIFFICULTY_BIN_EDGES
    )
    cases = {
        1.0: "straight",
        1.0499: "straight",
        1.05: "mild",
        1.1999: "mild",
        1.2: "detour",
        1.4999: "detour",
        1.5: "hard",
        40.0: "hard",
        math.inf: UNREACHABLE_BIN,
    }
    assert {r: difficulty_bin(r) for r in cases} == cases
    for bad in (math.nan, 0.9):
        with pytest.raises(ValueError, match="path ratio"):
            difficulty_bin(bad)


def test_on_baffles_layouts_the_path_is_never_shorter_than_the_line_and_often_much_longer() -> None:
    from training.agent.rollout import sample_episode

    world = make_world("baffles", 1_000_000)
    ratios = []
    for e in range(3):
        spec = sample_episode(world, np.random.default_rng([0, 1, e]))
        d = episode_difficulty(world, spec.spawn_enu_m, spec.goal_enu_m)
        assert d.astar_length_m >= d.straight_line_m - 1e-9
        ratios.append(d.path_ratio)
    # Baffles: a goal beyond a baffle is reached through its gap at one end, metres off the line.
    assert max(ratios) > 1.2
